"""Improving a plan by its obstacle sides: a large-neighbourhood search, then the full MILP.

A plan x of an encoding passes every always-avoided obstacle on some side. Fix those sides
(:func:`restrict_to_sides`: both ends of every segment beyond the face that the plan clears
most) and the MILP keeps only its task binaries (which sample is in which area when, in what
order): a small MILP, with the plan itself as a feasible hint. Its
optimum is at least as cheap as the plan, and its trajectory clears other faces where it moved,
so the next round restricts to those:

    x_0 = the plan,  x_{r+1} = argmin { c . x : x feasible for the MILP, sides(x) = sides(x_r) },

until the cost falls by less than ``MIN_GAIN`` (relative) in a round, or the time is up. Every
x_r is a plan of the full MILP (the same variables, more rows). The full MILP then starts from
the best x_r as a complete hint for the time that is left (:func:`solve_near`).

Measured on the demo's mission (workspace 1, quadrotor, 53 steps of 1 s, 0.2 m margins), from the
staged first plan of cost 0.0456: rounds of 0.0121, 0.00983 and 0.00956 (SCIP, one thread,
1.5-3 s each, 6.3 s in all); the full MILP from the staged plan as hint found no plan in 15 s,
and from the last round's plan it found 0.00759 in 10 s more.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from encoders.encoding.encoder import Encoding, encode
from encoders.solvers.backends import Backend, SolveResult, SolveSettings, relative_gap

__all__ = ["MIN_GAIN", "SideSearch", "improve_by_sides", "restrict_to_sides", "solve_near"]

#: a round that lowers the cost by less than this share ends the search
MIN_GAIN = 1e-3
#: largest violation of the full MILP accepted for a plan of a restricted one (here and in
#: :mod:`encoders.bounds.decomposition`)
FEASIBILITY_TOL = 1e-6
#: share of the time limit the rounds may take in :func:`solve_near` (the full MILP has the rest)
ROUNDS_SHARE = 0.6


def restrict_to_sides(encoding: Encoding, states: np.ndarray) -> None:
    """Hard rows: for every region the spec always avoids and each convex piece of it, both
    ends of every segment of its window beyond the one face that the trajectory ``states``
    (N+1, n) clears most on that segment, by the encoder's clearance (for a moving region,
    each end at its own time). With the dwell starts fixed as well, what is left of the MILP
    is an LP in all but name: a plan of the full MILP near the given trajectory."""
    p = encoding.problem
    ix, iy = p.vehicle.position_index
    pos = np.asarray(states, dtype=float)[:, [ix, iy]]
    eps = encoding.options.clearance
    for name, (first, last) in encoding.avoided.items():
        region = p.regions[name]
        lo, hi = max(first, p.start), min(last, p.end)
        if hi <= lo:
            continue
        seg = np.arange(lo, hi)  # segments seg -> seg + 1
        for piece in region.pieces:
            k0 = piece.k[None, :] + ((seg[:, None] * p.dt) * region.velocity[None, :]) @ piece.H.T
            k1 = piece.k[None, :] + (((seg + 1)[:, None] * p.dt) * region.velocity[None, :]) @ piece.H.T
            clear = np.minimum(pos[seg] @ piece.H.T - k0, pos[seg + 1] @ piece.H.T - k1)  # (S, F)
            f = np.argmax(clear, axis=1)
            for ends, k in ((seg, k0), (seg + 1, k1)):
                keep = ends > p.start  # the initial sample is data
                if not np.any(keep):
                    continue
                P = encoding.states[ends[keep] - p.start][:, [ix, iy]]
                H = piece.H[f[keep]]
                encoding.model.add_rows(P, H, lo=k[keep, f[keep]] + eps, name=f"side_{name}")


@dataclass
class SideSearch:
    """The best plan known (``x``: a round's, or the complete hint it started from; None: none),
    its cost, the rounds solved, the seconds in all and to the first plan of a round that
    lowered the cost (``first``, None without one), and one note per round."""

    x: np.ndarray | None
    objective: float
    rounds: int
    time: float
    first: float | None
    notes: list[str]


def improve_by_sides(encoding: Encoding, backend: Backend, settings: SolveSettings, states: np.ndarray,
                     hint: np.ndarray | None = None, *, time_limit: float, bound: float | None = None
                     ) -> SideSearch:
    """The rounds of the module docstring, from the trajectory ``states`` ((N+1, n), a plan of
    ``encoding``'s problem), with ``hint`` (a full or partial point of ``encoding.model``) as
    the first round's hint. Stops early when a plan is within ``settings.relative_gap`` of
    ``bound`` (a valid lower bound, when known). The restricted MILPs are built from
    ``encoding.problem`` and ``encoding.options`` without a task bound (rows added to
    ``encoding.model`` since, such as a cost cut, are not in them; the plans are checked
    against ``encoding.model``)."""
    t0 = time.perf_counter()
    left = lambda: time_limit - (time.perf_counter() - t0)  # noqa: E731
    gap = settings.relative_gap
    best_x: np.ndarray | None = None
    best = math.inf
    notes: list[str] = []
    sides_of = np.asarray(states, dtype=float)
    rounds = 0
    first: float | None = None
    options = dataclasses.replace(encoding.options, task_bound="off")  # the restriction's MILP only
    if hint is not None and not np.any(np.isnan(hint)) and encoding.model.violation(hint) <= FEASIBILITY_TOL:
        # a complete plan: it is the best so far, and a round must beat it
        best_x, best = np.asarray(hint, dtype=float), encoding.model.objective_value(hint)
    while left() > 0.05:
        restricted = encode(encoding.problem, options)
        if restricted.model.num_variables != encoding.model.num_variables:
            notes.append("sides: the restricted MILP has other variables (not searched)")
            break
        restrict_to_sides(restricted, sides_of)
        rs = dataclasses.replace(settings, time_limit=max(left(), 0.05), hint=hint, stop_at_first=False,
                                 progress=None, objective_limit=None, callbacks=False)
        r = backend.solve(restricted.model, rs)
        rounds += 1
        ok = r.has_solution and encoding.model.violation(r.x) <= FEASIBILITY_TOL
        if not ok:
            notes.append(f"sides round {rounds}: no plan ({r.status}, {r.solve_time:.2f} s)")
            break
        obj = encoding.model.objective_value(r.x)
        notes.append(f"sides round {rounds}: {obj:.6g} ({r.status}, {r.solve_time:.2f} s)")
        gain = (best - obj) / max(abs(best), 1e-12) if math.isfinite(best) else math.inf
        if obj < best:
            best_x, best = np.asarray(r.x, dtype=float), obj
            first = first if first is not None else time.perf_counter() - t0
        g = relative_gap(best, bound) if bound is not None else None
        if gain < MIN_GAIN or (g is not None and g <= gap):
            break
        sides_of = encoding.decode(best_x).states
        hint = best_x
    return SideSearch(best_x, best, rounds, time.perf_counter() - t0, first, notes)


def solve_near(encoding: Encoding, backend: Backend, settings: SolveSettings, states: np.ndarray,
               hint: np.ndarray | None = None, *, bound: float | None = None) -> SolveResult:
    """Solve ``encoding``'s MILP starting near the plan ``states``: the side rounds of the
    module docstring for at most :data:`ROUNDS_SHARE` of ``settings.time_limit``, then (unless a
    round's plan is within the gap of ``bound``) the full MILP with the best round's plan as
    a complete hint (``hint`` when no round found one) for the time that is left. The result
    is that of ``encoding.model``, with ``bound`` the best valid bound known."""
    t0 = time.perf_counter()
    limit = settings.time_limit if settings.time_limit is not None else math.inf
    left = lambda: limit - (time.perf_counter() - t0)  # noqa: E731
    ls = improve_by_sides(encoding, backend, settings, states, hint, time_limit=ROUNDS_SHARE * limit, bound=bound)
    notes = list(ls.notes)
    g = relative_gap(ls.objective, bound) if ls.x is not None and bound is not None else None
    if (g is not None and g <= settings.relative_gap) or left() < 0.5:
        status = "optimal" if g is not None and g <= settings.relative_gap else (
            "feasible" if ls.x is not None else "unknown")
        return SolveResult(status=status, x=ls.x, objective=ls.objective if ls.x is not None else None,
                           bound=bound, solve_time=time.perf_counter() - t0, backend=backend.name,
                           message="; ".join(notes), time_to_first=ls.first)
    fs = dataclasses.replace(settings, time_limit=left(), hint=ls.x if ls.x is not None else hint)
    r = backend.solve(encoding.model, fs)
    notes.append(f"full MILP from the best round's plan: {r.status} ({r.solve_time:.2f} s)")
    x, obj = ls.x, ls.objective
    if r.has_solution and encoding.model.violation(r.x) <= FEASIBILITY_TOL:
        obj_r = encoding.model.objective_value(r.x)
        if obj_r < obj:
            x, obj = np.asarray(r.x, dtype=float), obj_r
    final_bound = r.bound if bound is None else (bound if r.bound is None else max(bound, r.bound))
    if x is None:
        status = "infeasible" if r.status == "infeasible" else "unknown"
    else:
        gg = relative_gap(obj, final_bound)
        # the solver's proof covers this plan when it is no worse than the solver's own
        proven = r.status == "optimal" and r.objective is not None and \
            obj <= r.objective + settings.relative_gap * abs(r.objective) + 1e-9
        status = "optimal" if proven or (gg is not None and gg <= settings.relative_gap) else "feasible"
    first = ls.first if ls.x is not None else (
        ls.time + r.time_to_first if r.has_solution and r.time_to_first is not None else None)
    return SolveResult(status=status, x=x, objective=None if x is None else obj, bound=final_bound,
                       solve_time=time.perf_counter() - t0, backend=backend.name, message="; ".join(notes),
                       time_to_first=first)
