"""The exact unicycle's start: a bound valid for the model, a cost cut, and a first plan.

For an encoding over the unicycle's arc lattice (:mod:`encoders.encoding.arc_lattice`),
:func:`arc_tube_start` (tried first)

1. drives the task route with turns on the spot
   (:func:`encoders.heuristics.stop_turn_go.stop_turn_go_plan`, milliseconds), kept when it
   fits the horizon and meets the specification;
2. encodes the problem again over a tube of headings about that plan (``heading_guide``):
   the plan is one of its solutions, completed by the spec's binaries and the speeds with its
   edges fixed (:func:`completed_hint`), and the hint of the MILP that improves it;
3. computes the bound of the exact model, as below, for that encoding.

When that start does not apply, :func:`arc_first_hint`

1. computes the task bound of the chord relaxation
   (:func:`encoders.bounds.chord_relaxation.chord_task_bound`, the speed part of the cost) plus
   the least turning of every plan (:func:`encoders.bounds.heading_turns.turn_lower_bound`, the
   turning part), a lower bound valid for the exact unicycle, kept as ``Encoding.model_bound``
   (the plan file's ``bound``) and added to the lattice MILP as the row cost >= bound (valid for
   the lattice too, a subset of the model);
2. plans the lattice leg by leg (:func:`encoders.heuristics.arc_legs.leg_plan`) between the
   dwell starts of slower point vehicles (:func:`encoders.bounds.chord_relaxation.slow_task_plan`,
   timings that leave the unicycle time to turn) and of the relaxation, while the budget
   lasts, and returns the cheapest, completed, as a hint of the full MILP.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from encoders.bounds.chord_relaxation import chord_task_bound, slow_task_plan
from encoders.bounds.decomposition import add_cost_cut
from encoders.bounds.heading_turns import turn_lower_bound
from encoders.bounds.relaxation import NotApplicable
from encoders.encoding.encoder import Encoding, encode
from encoders.heuristics.arc_legs import leg_plan
from encoders.heuristics.stop_turn_go import stop_turn_go_plan
from encoders.mtl import holds
from encoders.regions import labels
from encoders.solvers.backends import SolveSettings, get_backend

#: share of the budget for the chord relaxation's bound
BOUND_SHARE = 0.3
#: clearances (m) of the routes driven with turns on the spot that the tube start tries, after
#: the encoding's own, until one fits the horizon and meets the specification
ROUTE_CLEARANCES = (0.05, 0.1, 0.2)
#: seconds at most for the slow point vehicle's dwell starts
STARTS_TIME = 3.0
#: the point vehicles whose dwell starts are tried, by their speed's share of the unicycle's
#: (1.0: the chord relaxation of the bound itself), while the budget lasts; the cheapest plan wins
SPEED_SCALES = (0.6, 0.8, 1.0, 0.45, 0.7)
#: seconds at most per leg plan, and kept for completing the hint
ATTEMPT_TIME = 20.0
RESERVE = 2.0
#: the solver of the legs' MILPs, whatever the plan's backend: on ws1-unicycle-phi1 and the test
#: scenarios HiGHS finds a leg's first lattice plan in about a second where SCIP takes ten and
#: more (and SCIP's time there depends on the order of the model's rows), but on
#: ws2-unicycle-phi3 only SCIP found the legs (docs/benchmarks.md, the unicycle's legs)
LEG_BACKEND = "highs"


def arc_tube_start(enc: Encoding, budget: float) -> tuple[Encoding, np.ndarray] | None:
    """(the MILP of a tube of headings about the route driven with turns on the spot, its
    complete hint) for the problem of ``enc`` (the module docstring's tube start), or None when
    that plan does not fit the horizon or fails the monitor; the chord bound, when it applies,
    is the new encoding's ``model_bound`` and its cost cut."""
    t0 = time.perf_counter()
    p = enc.problem
    own = enc.options.clearance
    for clearance in sorted({own, *(c for c in ROUTE_CLEARANCES if c > own)}):
        # a route farther from the obstacles can be quicker (a moving one passed sooner)
        plan = stop_turn_go_plan(p, dataclasses.replace(enc.options, clearance=clearance), max_steps=p.horizon)
        if plan is None:
            continue
        X, U = plan
        pad = p.horizon - U.shape[0]
        X = np.vstack([X, np.repeat(X[-1:], pad, axis=0)])
        U = np.vstack([U, np.zeros((pad, U.shape[1]))])
        if holds(p.spec, labels(p.regions, X[:, :2], p.dt), p.dt):
            break
    else:
        enc.notes.append("no route driven with turns on the spot meets the specification within the horizon")
        return None
    tube = encode(dataclasses.replace(p, heading_guide=X[:, 2].copy()), enc.options)
    tube.notes = list(enc.notes) + [f"route driven with turns on the spot: cost "
                                    f"{float(np.sum(np.abs(U) @ p.weights)):.6g} "
                                    f"({time.perf_counter() - t0:.2f} s); MILP over a tube of headings about it"]
    _model_bound(tube, max(BOUND_SHARE * budget, 0.5))
    hint = completed_hint(tube, tube.hint_from(X, U), get_backend(LEG_BACKEND),
                          max(0.25 * (budget - (time.perf_counter() - t0)), 1.0))
    return tube, hint


def _model_bound(enc: Encoding, time_limit: float):
    """The bound of the exact model as ``enc.model_bound`` and its cost cut (noted): the chord
    relaxation's task bound (the speed part of the cost) plus w2 / dt times the least turning
    of :func:`encoders.bounds.heading_turns.turn_lower_bound` (the turning part); the chord
    bound's result, or None when it does not apply."""
    try:
        tb = chord_task_bound(enc.problem, time_limit=time_limit)
    except (NotApplicable, ValueError) as exc:
        enc.notes.append(f"chord bound not applicable: {exc}")
        return None
    turns = turn_lower_bound(enc.problem)
    turning = float(enc.problem.weights[1]) * turns / enc.problem.dt
    bound = float(tb.bound) + turning
    enc.model_bound = bound
    add_cost_cut(enc.model, bound)
    enc.notes.append(f"chord bound {tb.bound:.6g} ({tb.status}, {tb.nodes} boxes, {tb.time:.2f} s) + turning "
                     f"{turning:.6g} (at least {turns:.4g} rad) = {bound:.6g}")
    return tb


def arc_first_hint(enc: Encoding, backend: str, budget: float) -> np.ndarray | None:
    """A hint for ``enc``'s lattice MILP within ``budget`` seconds (module docstring), or None;
    sets ``enc.model_bound`` and the cost cut when the bound applies, and notes what was done."""
    t0 = time.perf_counter()
    tb = _model_bound(enc, max(BOUND_SHARE * budget, 0.5))
    if tb is None:
        return None
    plan, best = None, math.inf
    weights = enc.problem.weights
    for scale in SPEED_SCALES:
        left = budget - (time.perf_counter() - t0) - RESERVE
        if left <= 0.5:
            break
        src = tb if scale == 1.0 else slow_task_plan(enc.problem, min(STARTS_TIME, left / 4), scale)
        if src.starts is None:
            continue
        dwells = [(task.region, int(s), int(task.length)) for task, s in zip(src.tasks, src.starts, strict=False)]
        t1 = time.perf_counter()
        left = budget - (t1 - t0) - RESERVE
        found = leg_plan(enc.problem, dwells, get_backend(LEG_BACKEND), max(min(left, ATTEMPT_TIME), 0.5), enc.options)
        cost = math.inf if found is None else float(np.sum(np.abs(found[1]) @ weights))
        enc.notes.append(f"leg plan at the dwell starts {src.starts} (speed scale {scale:g}): "
                         + ("none" if found is None else f"{cost:.6g}") + f" ({time.perf_counter() - t1:.2f} s)")
        if cost < best:
            plan, best = found, cost
    if plan is None:
        return None
    hint = np.full(enc.model.num_variables, np.nan)
    if not enc.lattice.hint(hint, *plan):
        return None
    return completed_hint(enc, hint, get_backend(backend), max(budget - (time.perf_counter() - t0), 2.0))


def completed_hint(enc: Encoding, hint: np.ndarray, backend, time_limit: float) -> np.ndarray:
    """A complete solution of ``enc``'s MILP with the lattice's edges fixed to ``hint``'s (the
    spec's and obstacles' binaries solved for), or ``hint`` itself when there is none."""
    m = enc.model
    y = enc.lattice.y
    lo, hi = m.lower_bounds[y].copy(), m.upper_bounds[y].copy()
    m.set_bounds(y, hint[y], hint[y])
    try:
        res = backend.solve(m, SolveSettings(time_limit=time_limit, relative_gap=0.01, threads=2))
    finally:
        m.set_bounds(y, lo, hi)
    return np.asarray(res.x, dtype=float) if res.has_solution else hint
