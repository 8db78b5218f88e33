"""A lower bound on the turning of every exact unicycle plan: the headings its legs must pass.

The exact unicycle (FORMAT.md ``unicycle``) with speeds u1 >= 0 moves, over any time
interval, by a displacement in the cone of the headings it had meanwhile; its heading theta(t)
is continuous (theta(t+1) = theta(t) + dt u2, linear within a step, a turn on the spot
included). Take a plan that does the dwell tasks ``F[a,b] G[0,d] R_i`` of the specification in
some order pi, each in its region R_pi(i): leg i runs from the last dwell sample in R_pi(i-1)
(for i = 1: the start p0) to the first dwell sample in R_pi(i), so its displacement lies in
the directions

    Psi_i = { arg(q - p) : p in R_pi(i-1), q in R_pi(i) },

an arc of width < pi when the two convex regions are disjoint (the directions of the convex
set R_pi(i) - R_pi(i-1) seen from the origin; all directions when it holds the origin). If the
headings of leg i span an arc of width < pi, the displacement's direction lies in it, and by
continuity the heading *passes* a direction psi_i of Psi_i during the leg; otherwise the leg
alone turns by at least pi. So the total variation of theta is at least

    T = min over orders pi of  min over psi_i in Psi_i  sum_i |wrap(psi_i - psi_(i-1))|,
    psi_0 = theta(0),

with, per leg, the alternative "turn pi, end anywhere". The minimum over psi is that of a sum
of absolute differences with interval constraints on a circle: its optimum has every psi_i at
an arc end or at the start heading, up to a multiple of pi, so a dynamic programme over those
candidate angles gives T exactly (not an estimate). Every order is tried (precedences and
deadlines are left out: a relaxation), up to MAX_TASKS tasks.

The turning part of the cost is sum_t w2 |u2(t)| = w2 TV(theta) / dt >= w2 T / dt; the speed part
is bounded by the chord relaxation (:mod:`encoders.bounds.chord_relaxation`, which prices
turns at 0), so their sum is a lower bound for the exact model. Not applicable (0): reverse
speeds (u1 < 0 turns the displacement), a task region that moves or is not a plain atom, more
than MAX_TASKS tasks.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np
from shapely.geometry import Polygon

from encoders.encoding.problem import PlanningProblem
from encoders.mtl.nnf import to_nnf
from encoders.mtl.syntax import Always, And, Atom, Eventually

__all__ = ["turn_lower_bound", "leg_arcs", "least_turning"]

#: every order of up to this many tasks is tried (8! = 40320 orders of a small DP)
MAX_TASKS = 7
TWO_PI = 2.0 * math.pi
#: radians: the arcs are widened by this much (the bound stays valid under rounding)
ANGLE_TOL = 1e-9


def _wrap(a: float) -> float:
    return (a + math.pi) % TWO_PI - math.pi


def _arc_of(points: np.ndarray) -> tuple[float, float] | None:
    """(start, width) of the smallest arc holding the directions of ``points`` (k, 2) seen
    from the origin, or None when they surround it (a width >= pi or the origin inside)."""
    ang = np.sort(np.mod(np.arctan2(points[:, 1], points[:, 0]), TWO_PI))
    gaps = np.diff(np.concatenate([ang, [ang[0] + TWO_PI]]))
    j = int(np.argmax(gaps))
    width = TWO_PI - float(gaps[j])
    if width >= math.pi - 1e-12:
        return None
    return float(ang[(j + 1) % ang.size]), width


def leg_arcs(start: np.ndarray, regions: Sequence[Polygon]) -> list[tuple[float, float] | None]:
    """Psi_i of the module docstring for the legs start -> regions[0] -> regions[1] ...: (arc
    start, width), or None (every direction)."""
    out: list[tuple[float, float] | None] = []
    prev_pts = np.asarray(start, dtype=float).reshape(1, 2)
    for poly in regions:
        q = np.asarray(poly.convex_hull.exterior.coords[:-1], dtype=float)
        # the vertex differences span R_i - R_(i-1); their directions fit an arc < pi exactly
        # when the difference set misses the origin (else every direction is possible)
        diff = (q[:, None, :] - prev_pts[None, :, :]).reshape(-1, 2)
        out.append(None if np.any(np.linalg.norm(diff, axis=1) < 1e-12) else _arc_of(diff))
        prev_pts = q
    return out


def _in_arc(a: float, arc: tuple[float, float] | None) -> bool:
    if arc is None:
        return True
    return (a - arc[0] + ANGLE_TOL) % TWO_PI <= arc[1] + 2 * ANGLE_TOL


def least_turning(theta0: float, arcs: Sequence[tuple[float, float] | None]) -> float:
    """min sum_i |wrap(psi_i - psi_(i-1))| over psi_i in arcs[i] (None: any), psi_0 = theta0,
    each leg alternatively turning pi and ending anywhere (module docstring): exact, over the
    candidate angles (arc ends and theta0, and those plus pi)."""
    base = [theta0] + [a for arc in arcs if arc is not None for a in (arc[0], arc[0] + arc[1])]
    cand = np.mod(np.array(base + [b + math.pi for b in base]), TWO_PI)
    best = {float(np.mod(theta0, TWO_PI)): 0.0}
    for arc in arcs:
        floor = min(best.values()) + math.pi  # the leg turns by pi at least, ending anywhere
        nxt: dict[float, float] = {}
        for c in cand:
            c = float(c)
            v = floor
            if _in_arc(c, arc):
                v = min(v, min(f + abs(_wrap(c - p)) for p, f in best.items()))
            nxt[c] = v
        best = nxt
    return max(min(best.values()), 0.0)


def _dwell_regions(problem: PlanningProblem) -> list[Polygon] | None:
    """The regions of the dwell tasks F[a,b] G[0,d] NAME (and of F G NAME ends), or None when a
    task is of another form or its region moves."""
    nnf = to_nnf(problem.spec)
    parts = list(nnf.args) if isinstance(nnf, And) else [nnf]
    out = []
    for f in parts:
        if not isinstance(f, Eventually):
            continue
        g = f.arg
        if isinstance(g, Always):
            g = g.arg
        if not isinstance(g, Atom):
            return None
        region = problem.regions.get(g.name)
        if region is None or region.is_moving or len(region.pieces) != 1:
            return None
        out.append(region.polygon)
    return out


def turn_lower_bound(problem: PlanningProblem) -> float:
    """T of the module docstring (radians) for an exact unicycle ``problem``; 0 when it does
    not apply."""
    v = problem.vehicle
    if float(v.input_lower[0]) < 0 or problem.start != 0:
        return 0.0
    regions = _dwell_regions(problem)
    if not regions or len(regions) > MAX_TASKS:
        return 0.0
    x0 = np.asarray(problem.initial_state, dtype=float)
    best = math.inf
    for order in itertools.permutations(range(len(regions))):
        arcs = leg_arcs(x0[:2], [regions[i] for i in order])
        best = min(best, least_turning(float(x0[2]), arcs))
        if best <= 0.0:
            break
    return 0.0 if not math.isfinite(best) else best
