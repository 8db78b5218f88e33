"""Mirror symmetry of a task relaxation, to halve the task bound's search.

Let g be the reflection of the plane about the vertical line x = c (or the horizontal line
y = c), and S the matching reflection of the vehicle: the states and inputs of the position
coordinate's chain (the states and inputs linked to it through A and B) change sign, the
coordinate itself is mapped to 2c - x. S is a symmetry of the relaxation of
:mod:`encoders.bounds.relaxation` when

* the dynamics commute with it: the chain does not reach the other coordinate, its affine term
  is 0 and the coordinate is a pure integrator (column A[:, x] = e_x), so S of a trajectory is
  a trajectory;
* it keeps the bounds (those of the chain's other states and inputs are symmetric, lo = -hi),
  the initial state (on the line, the chain's other states 0) and the loop target; the cost
  sum w |u| is unchanged by sign flips;
* it maps the workspace onto itself, every dwell task onto a task (pi: the image of its piece,
  same dwell length and window), the orders (i, j, gap) onto orders, and the static always
  avoided regions onto such regions (same window).

Then S maps every trajectory of the relaxation to one of the same cost whose dwell starts of
task pi(i) are those of task i. For a task a with pi(a) = b != a, the dwells in a and b of a
trajectory cannot overlap when the pieces are disjoint, so either the trajectory or its image
starts a's dwell at least L_a samples before b's: the order (a, b, L_a) (0 when the pieces
touch) keeps the relaxation's optimum and removes half of the start boxes.

A *moving* avoided region without a mirror image (ws2's M1, which crosses diagonally) is
dropped from the relaxation instead, which only enlarges it: the bound stays valid, and where
that region binds it is weaker. A static one without an image means no symmetry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely.affinity
from shapely.geometry import Polygon

from encoders.encoding.problem import PlanningProblem

__all__ = ["Mirror", "find_mirror"]

#: tolerance of the comparisons (metres, and of matrix entries)
TOL = 1e-9


@dataclass(frozen=True)
class Mirror:
    """A reflection about ``axis`` (0: the line x = ``line``, 1: y = ``line``) that maps the
    relaxation onto itself: task i onto task ``tasks[i]``; ``order`` = (a, b, gap) is the
    order it allows (a's dwell starts at least ``gap`` samples before b's), ``dropped`` the
    moving avoided regions it has no image for (left out of the relaxation)."""

    axis: int
    line: float
    tasks: tuple[int, ...]
    order: tuple[int, int, int]
    dropped: tuple[str, ...]


def _reflect(poly: Polygon, axis: int, line: float) -> Polygon:
    if axis == 0:
        return shapely.affinity.scale(poly, xfact=-1.0, yfact=1.0, origin=(line, 0.0))
    return shapely.affinity.scale(poly, xfact=1.0, yfact=-1.0, origin=(0.0, line))


def _same(a: Polygon, b: Polygon) -> bool:
    return a.symmetric_difference(b).area <= TOL * max(a.area, b.area, 1.0)


def _chain(A: np.ndarray, B: np.ndarray, start: int) -> tuple[np.ndarray, np.ndarray]:
    """(states, inputs) linked to state ``start`` through the nonzeros of A and B."""
    n, m = B.shape
    adj = np.zeros((n + m, n + m), dtype=bool)
    adj[:n, :n] = np.abs(A) > TOL
    adj[:n, n:] = np.abs(B) > TOL
    adj = adj | adj.T
    seen = np.zeros(n + m, dtype=bool)
    seen[start] = True
    stack = [start]
    while stack:
        i = stack.pop()
        for j in np.flatnonzero(adj[i] & ~seen):
            seen[j] = True
            stack.append(int(j))
    return seen[:n], seen[n:]


def _vehicle_line(problem: PlanningProblem, axis: int) -> float | None:
    """The line c of a reflection of the vehicle about the position coordinate ``axis``
    (through the initial position), or None when the dynamics, bounds or start are not
    symmetric under it."""
    v = problem.vehicle
    if not v.is_lti:
        return None
    mode = v.modes[0]
    A, B, c = np.asarray(mode.A), np.asarray(mode.B), np.asarray(mode.c)
    ix, other = v.position_index[axis], v.position_index[1 - axis]
    states, inputs = _chain(A, B, ix)
    if states[other]:
        return None
    e = np.zeros(A.shape[0])
    e[ix] = 1.0
    if np.any(np.abs(A[:, ix] - e) > TOL) or np.any(np.abs(c[states]) > TOL):
        return None
    x0 = np.asarray(problem.initial_state, dtype=float)
    line = float(x0[ix])
    rest = states.copy()
    rest[ix] = False
    if np.any(np.abs(x0[rest]) > TOL):
        return None
    lo, hi = v.state_lower, v.state_upper
    with np.errstate(invalid="ignore"):  # -inf + inf is nan: unbounded both ways, symmetric
        if np.any(np.abs(lo[rest] + hi[rest]) > TOL):
            return None
    if np.isfinite(lo[ix]) or np.isfinite(hi[ix]):
        if abs((lo[ix] + hi[ix]) - 2.0 * line) > TOL:
            return None
    ulo, uhi = v.input_lower, v.input_upper
    with np.errstate(invalid="ignore"):
        sym = (ulo[inputs] == -uhi[inputs]) | (np.abs(ulo[inputs] + uhi[inputs]) <= TOL)
    if not np.all(sym):
        return None
    if problem.loop and problem.loop_position is not None:
        if abs(float(np.asarray(problem.loop_position, dtype=float)[axis]) - line) > TOL:
            return None
    return line


def find_mirror(relax, avoided: dict[str, tuple[int, int]] | None = None) -> Mirror | None:
    """A mirror symmetry of the task relaxation ``relax`` (:class:`encoders.bounds.relaxation.TaskRelaxation`)
    with the always avoided regions ``avoided`` (name -> window, as
    :func:`encoders.encoding.safety.always_avoided`; None or empty: no obstacles), or None."""
    problem = relax.problem
    avoided = avoided or {}
    tasks = relax.tasks
    for axis in (0, 1):
        line = _vehicle_line(problem, axis)
        if line is None:
            continue
        if problem.workspace is not None:
            ws = problem.workspace.polygon
            if not _same(_reflect(ws, axis, line), ws):
                continue
        polys = [problem.regions[t.region].polygon.convex_hull for t in tasks]
        images = [_reflect(p, axis, line) for p in polys]
        pi: list[int] = []
        for i, t in enumerate(tasks):
            match = [j for j, u in enumerate(tasks)
                     if (u.length, u.first, u.last, u.virtual) == (t.length, t.first, t.last, t.virtual)
                     and _same(images[i], polys[j])]
            if not match:
                break
            pi.append(match[0])
        if len(pi) != len(tasks) or len(set(pi)) != len(pi):
            continue
        if {(pi[i], pi[j], g) for i, j, g in relax.orders} != set(relax.orders):
            continue
        dropped: list[str] = []
        ok = True
        for name, window in avoided.items():
            region = problem.regions[name]
            vel = np.array(region.velocity, dtype=float)
            vel[axis] = -vel[axis]
            image = _reflect(region.polygon, axis, line)
            mapped = any(w == window and np.allclose(problem.regions[o].velocity, vel, atol=TOL)
                         and _same(image, problem.regions[o].polygon) for o, w in avoided.items())
            if not mapped:
                if not region.is_moving:
                    ok = False
                    break
                dropped.append(name)
        if not ok:
            continue
        moved = [i for i in range(len(tasks)) if pi[i] != i]
        if not moved:
            continue
        a = moved[0]
        b = pi[a]
        gap = tasks[a].length if polys[a].disjoint(polys[b]) else 0
        return Mirror(axis=axis, line=line, tasks=tuple(pi), order=(a, b, gap), dropped=tuple(dropped))
    return None
