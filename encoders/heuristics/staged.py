"""Task-by-task first plans: the tasks of a specification one at a time, each a small MILP.

The full MILP asks the solver to decide the order and the timing of every task at once, and
its LP relaxation says almost nothing about either (the root bound is near 0): open solvers can
spend minutes without a first solution (the car) or find a poor one. A plan that does the
tasks in sequence is much easier: each *stage* is the same encoding with one task left open.

The specification's top-level conjuncts (negation normal form) are split into *tasks*
(``F[a,b] phi`` with phi of bounded reach e, :func:`formula_reach`), and the rest (safety
``G`` parts, orderings ``U``...). A stage starts at the sample s reached so far with the state
there (earlier samples are history, fixed data) and plans a window s .. s + W for

    rest & (tasks done so far) & F[a, b'] phi_j,     b' = min(b, (s + W) dt - e),

so that the next task phi_j is over inside the window (the samples after the window are the
encoder's optimistic tail). The stage's trajectory is kept up to the first sample at which the
task holds on the prefix (:func:`_completion`), and the next stage starts there. A last stage
plans the rest with every task done. Two window policies share these pieces:

- :func:`staged_plan` (the mission manager's first plan): the nearest task first, its window
  estimated from the straight-line distance and grown by half until the stage is feasible,
  margins growing stage by stage, a last stage that may end at rest (:func:`rest_at_end`);
  it chooses the horizon N itself.
- :func:`windowed_sequential_plan` (the car guide's surrogate plan): the smallest window of
  every open task (doubling, then bisection), the task done earliest first, depth-first
  backtracking over the others, within the problem's own horizon.

The labels with margins (:func:`margin_labels`) let a stage be cut only where its task holds
with the encoder's inset, as the full encoding would ask.

Why one module of over 700 lines: both policies share the stage pieces (the split, the cut,
the margins, the stage problem), and :func:`staged_plan`'s route pieces (transit goals, lazy
obstacles, the stop at a window's end) are its own steps, read with it; the route itself is
:mod:`encoders.heuristics.task_route`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import shapely

from encoders.encoding.encoder import encode
from encoders.encoding.problem import EncoderOptions, PlanningProblem
from encoders.encoding.static_truth import literal_key, map_literals
from encoders.heuristics.task_route import TaskRoute, avoided_regions, nearest_target, route_of
from encoders.mtl import atoms, holds, parse
from encoders.mtl.nnf import to_nnf
from encoders.mtl.syntax import (
    Always,
    And,
    Atom,
    Const,
    Eventually,
    Formula,
    HorizonEnds,
    Implies,
    Interval,
    Next,
    Not,
    Or,
    Release,
    Until,
    children,
)
from encoders.regions import Region, labels
from encoders.solvers.backends import Backend, SolveSettings, get_backend
from vehicles.base import VehicleModel

log = logging.getLogger(__name__)

__all__ = [
    "staged_plan",
    "windowed_sequential_plan",
    "rest_at_end",
    "top_speed",
    "split_tasks",
    "formula_reach",
    "spec_literals",
    "relabel_literals",
    "margin_labels",
]


# ----------------------------------------------------------------------------- the specification's parts
def split_tasks(spec: Formula) -> tuple[list[Formula], list[Formula]]:
    """(tasks, others): top-level conjuncts of the NNF spec that are ``F`` formulas, the rest."""
    nnf = to_nnf(spec)
    conjuncts = list(nnf.args) if isinstance(nnf, And) else [nnf]
    tasks = [c for c in conjuncts if isinstance(c, Eventually)]
    others = [c for c in conjuncts if not isinstance(c, Eventually)]
    return tasks, others


def _conj(parts: list[Formula]) -> Formula:
    """The conjunction of ``parts`` (true for none)."""
    if not parts:
        return Const(True)
    return parts[0] if len(parts) == 1 else And(tuple(parts))


def formula_reach(f: Formula, dt: float) -> float:
    """Seconds after the evaluation time that the truth of ``f`` can depend on (inf if unbounded).

    reach(atom) = reach(const) = 0, reach(!p) = reach(p), reach(p & q) = reach(p | q) =
    reach(p -> q) = max, reach(F[a,b] p) = reach(G[a,b] p) = b + reach(p),
    reach(X p) = dt + reach(p) (X p at t is decided by the sample t + 1, dt later),
    reach(p U[a,b] q) = reach(p R[a,b] q) = b + max(reach(p), reach(q)).
    """
    if isinstance(f, (Atom, Const, HorizonEnds)):
        return 0.0
    if isinstance(f, Not):
        return formula_reach(f.arg, dt)
    if isinstance(f, (And, Or)):
        return max(formula_reach(a, dt) for a in f.args)
    if isinstance(f, Implies):
        return max(formula_reach(f.left, dt), formula_reach(f.right, dt))
    if isinstance(f, (Eventually, Always)):
        return f.interval.hi + formula_reach(f.arg, dt)
    if isinstance(f, Next):
        return dt + formula_reach(f.arg, dt)
    if isinstance(f, (Until, Release)):
        return f.interval.hi + max(formula_reach(f.left, dt), formula_reach(f.right, dt))
    return float("inf")


def _decided_by(task: Eventually, last: float) -> Eventually | None:
    """``task`` = F[a,b] p with its window cut to F[a, min(b, last)] (p must start by ``last``
    seconds), or None when that window is empty."""
    if last < task.interval.lo:
        return None
    return Eventually(task.arg, Interval(task.interval.lo, min(task.interval.hi, last)))


def _task_within(task: Eventually, last: int, dt: float) -> Eventually | None:
    """``task`` = F[a,b] p restricted so that p is decided by sample ``last``: F[a,b'] p with
    b' = min(b, last dt - reach(p)); None when that window is empty or unbounded."""
    r = formula_reach(task.arg, dt)
    if not np.isfinite(r):
        return None
    return _decided_by(task, (last - int(round(r / dt))) * dt)


def _distance(regions: Mapping[str, Region], task: Formula, pos: np.ndarray, t: float) -> float:
    """Distance (m) from ``pos`` to the nearest region ``task`` names, at time ``t`` (0 for none)."""
    p = shapely.Point(pos)
    return min((regions[n].polygon_at(t).distance(p) for n in atoms(task) if n in regions), default=0.0)


# ----------------------------------------------------------------------------- labels with margins
def spec_literals(spec: Formula) -> set[tuple[bool, str]]:
    """(positive, region name) of every literal (A or !A) of an NNF formula."""
    out: set[tuple[bool, str]] = set()

    def visit(f: Formula) -> None:
        if isinstance(f, Atom):
            out.add((True, f.name))
        elif isinstance(f, Not) and isinstance(f.arg, Atom):
            out.add((False, f.arg.name))
        else:
            for c in children(f):
                visit(c)

    visit(spec)
    return out


def relabel_literals(spec: Formula) -> Formula:
    """The NNF ``spec`` with every literal L replaced by the atom ``in_<L>`` (``in_A``,
    ``in_not_A``), to be evaluated on :func:`margin_labels`."""
    return map_literals(spec, lambda lit: Atom("in_" + literal_key(lit)))


def margin_labels(spec: Formula, regions: Mapping[str, Region], positions: np.ndarray, dt: float, inset: float,
                  clearance: float) -> dict[str, np.ndarray]:
    """Labels of the literals of the NNF ``spec`` that hold with margins on ``positions``.

    ``in_R`` is True at t when positions[t] is at least ``inset`` inside one convex piece of
    R(t) (every face of the piece), ``in_not_R`` when it is at least ``clearance`` beyond some
    face of every piece of R(t). An NNF formula is monotone in its literals, so if
    :func:`relabel_literals` (spec) holds on these labels, the spec holds on every trajectory
    on which each of these true literals holds (in particular on ``positions`` itself).
    """
    times = np.arange(positions.shape[0]) * dt
    out: dict[str, np.ndarray] = {}
    for positive, name in spec_literals(spec):
        region = regions[name]
        deep = np.full(times.size, -np.inf)
        beyond = np.full(times.size, np.inf)
        for piece in region.pieces:
            k = piece.k[None, :] + (times[:, None] * region.velocity[None, :]) @ piece.H.T
            m = positions @ piece.H.T - k  # > 0 beyond face
            deep = np.maximum(deep, (-m).min(axis=1))
            beyond = np.minimum(beyond, m.max(axis=1))
        if positive:
            out["in_" + name] = deep >= inset
        else:
            out["in_not_" + name] = beyond >= clearance
    return out


def _completion(problem: PlanningProblem, task: Formula, history_states: np.ndarray, stage_states: np.ndarray,
                s: int, options: EncoderOptions | None = None) -> int | None:
    """First sample c >= s at which ``task`` holds on the trajectory (history, then the stage)
    truncated at c; None when it does not hold on the whole of it.

    "Holds" with the encoder's margins of ``options`` (see :func:`margin_labels`): with an
    inset, a dwell counts only from the samples planned that deep inside, so the stage is not
    cut before the dwell the MILP planned (the full encoding, with the same inset, would
    reject a plan cut earlier). Without options, the plain monitor."""
    ix, iy = problem.vehicle.position_index
    full = np.vstack([history_states, stage_states])[:, [ix, iy]]
    inset = options.inset if options is not None else 0.0
    clearance = options.clearance if options is not None else 0.0
    dt = problem.dt
    if inset == 0.0 and clearance == 0.0:
        formula, lab = task, labels(problem.regions, full, dt)
    else:  # (a sample's label does not depend on the samples after it: computed once)
        nnf = to_nnf(task)
        formula = relabel_literals(nnf)
        lab = margin_labels(nnf, problem.regions, full, dt, inset - 1e-7, max(clearance - 1e-7, 1e-7))

    def holds_until(c: int, first: int = 0) -> bool:
        return holds(formula, {k: v[first: c + 1] for k, v in lab.items()}, dt)

    if holds_until(s):
        return s
    # F[0, inf) phi holds on 0..c but not on 0..s iff phi holds at some t >= s - reach: the
    # samples before that are not needed (nor the cost of the monitor on them)
    first = 0
    r = formula_reach(task.arg, dt) if isinstance(task, Eventually) else math.inf
    if isinstance(task, Eventually) and task.interval.lo == 0 and not math.isfinite(task.interval.hi) \
            and math.isfinite(r):
        first = max(0, s - int(math.ceil(r / dt)) - 1)
    for c in range(s + 1, full.shape[0]):
        if holds_until(c, first):
            return c
    return None


# ----------------------------------------------------------------------------- one stage
def _stage_problem(problem: PlanningProblem, states: np.ndarray, s: int, spec: Formula,
                   **fields: Any) -> PlanningProblem:
    """``problem`` planned from sample ``s`` of ``states`` (earlier samples history) for
    ``spec``; ``fields`` set more of the problem (horizon, window end, tail, ...)."""
    ix, iy = problem.vehicle.position_index
    values: dict[str, Any] = dict(initial_state=states[s], spec=spec, start=s,
                                  history=states[:s, [ix, iy]] if s > 0 else None, window_end=None,
                                  loop_position=None, tail_positions=None, terminal_state=None)
    values.update(fields)
    return dataclasses.replace(problem, **values)


def _solve_stage(enc: Any, backend: Backend, settings: SolveSettings) -> tuple[np.ndarray, np.ndarray] | None:
    """(states, inputs) of the stage MILP ``enc`` solved with ``settings``, or None."""
    res = backend.solve(enc.model, settings)
    if not res.has_solution:
        return None
    tr = enc.decode(res.x)
    return tr.states, tr.inputs


# ----------------------------------------------------------------------------- the route
#: steps of the longest transit window (the route's long segments are cut into pieces of
#: TRANSIT_STEPS steps at the planning speed)
TRANSIT_STEPS = 30
#: the last transit stage of a leg ends this many steps (at the transit speed) before the
#: task's target point
APPROACH_STEPS = 6
#: share of the top speed a transit window is planned for (the rest of the window brakes)
TRANSIT_SPEED = 0.8
#: share of a transit window kept (the rest, the stop at its goal, is only its proof of safety)
TRANSIT_KEEP = 0.6
#: metres added to the flight clearance around the route's corners
ROUTE_CLEARANCE = 0.05


def _route(problem: PlanningProblem, tasks: list[Eventually], ends: list[Eventually], start: np.ndarray,
           options: EncoderOptions, speed: float, n_stages: int, time_limit: float) -> TaskRoute | None:
    """The route of the tasks (:func:`encoders.heuristics.task_route.route_of`) to the end
    region's target point, around the avoided obstacles grown by the largest stage clearance."""
    regions = problem.regions
    end_names = [n for f in ends for n in sorted(atoms(f)) if n in regions and not regions[n].is_moving]
    end_point = nearest_target(regions, end_names, start, options.inset)
    clearance = options.clearance + (n_stages + 1) * 1e-4 + ROUTE_CLEARANCE
    try:
        return route_of(regions, problem.workspace, problem.spec, tasks, start, end_point, clearance=clearance,
                        speed=speed, inset=options.inset, time_limit=time_limit,
                        dwell=[formula_reach(t.arg, problem.dt) for t in tasks])
    except Exception:  # a route is a help: the nearest-first order stands without it
        log.debug("no route", exc_info=True)
        return None


#: solver settings of a stage MILP (few binaries once the far obstacles are left out: SCIP's
#: root cuts and presolve cost more than the search, docs/benchmarks.md)
STAGE_EFFORT: dict[str, dict[str, str]] = {"scip": {"cuts": "off", "presolve": "off", "heuristics": "off"}}

#: an obstacle farther than this share of the stage's straight line (and LAZY_DISTANCE m) from
#: it is left out of the stage MILP until the plan comes near it
LAZY_SHARE = 0.3
LAZY_DISTANCE = 1.0


def _lazy_obstacles(regions: Mapping[str, Region], avoided: set[str], here: np.ndarray, goal: np.ndarray | None,
                    clearance: float) -> frozenset[str]:
    """The static avoided regions a stage from ``here`` to ``goal`` leaves out at first: those
    farther than clearance + max(LAZY_DISTANCE, LAZY_SHARE |goal - here|) from the segment."""
    if goal is None or not avoided:
        return frozenset()
    seg = shapely.LineString([tuple(here), tuple(goal)]) if np.any(here != goal) else shapely.Point(tuple(here))
    reach = clearance + max(LAZY_DISTANCE, LAZY_SHARE * float(np.linalg.norm(goal - here)))
    return frozenset(n for n in avoided if regions[n].polygon.distance(seg) > reach)


def _without_obstacles(parts: list[Formula], names: frozenset[str]) -> list[Formula]:
    """``parts`` (NNF) with the literals !O of the regions ``names`` made true: a relaxation."""
    if not names:
        return parts
    drop = lambda lit: Const(True) if isinstance(lit, Not) and lit.arg.name in names else lit  # noqa: E731
    return [map_literals(p, drop) for p in parts]


def _too_close(regions: Mapping[str, Region], names: frozenset[str], positions: np.ndarray, clearance: float
               ) -> set[str]:
    """The regions of ``names`` (static) that a sample of ``positions`` is not ``clearance``
    beyond some face of every convex piece of, or a segment between samples passes nearer
    than ``clearance`` to: what the stage's encoding would have forbidden."""
    out = set()
    segs = shapely.linestrings(np.stack([positions[:-1], positions[1:]], axis=1)) if len(positions) > 1 else None
    for n in names:
        region = regions[n]
        beyond = np.full(len(positions), np.inf)
        for piece in region.pieces:
            beyond = np.minimum(beyond, (positions @ piece.H.T - piece.k[None, :]).max(axis=1))
        if np.any(beyond < clearance) or (segs is not None and
                                          np.any(shapely.distance(region.polygon, segs) < clearance)):
            out.add(n)
    return out


def _goal(regions: Mapping[str, Region], task: Formula, here: np.ndarray) -> np.ndarray | None:
    """Where a task stage heads: the target point of the task's region nearest ``here``."""
    return nearest_target(regions, [n for n in atoms(task) if n in regions and not regions[n].is_moving], here)


def _waypoints(leg: np.ndarray, chunk: float, approach: float) -> list[np.ndarray]:
    """The goals of the transit stages along ``leg`` (a polyline whose last point is the
    task's target): its inner corners, points every ``chunk`` metres on long segments, and
    the point ``approach`` metres before the target when the last segment is longer than
    twice that (the task stage covers the rest, so its window, and its binaries of the
    dwell's start, stay few). A leg of one short segment has no transit."""
    out: list[np.ndarray] = []
    for k in range(len(leg) - 1):
        a, b = leg[k], leg[k + 1]
        length = float(np.linalg.norm(b - a))
        last = k + 1 == len(leg) - 1
        if last:
            if length <= 2 * approach:  # a short last segment: the task stage flies it
                break
            b = a + (b - a) * (1.0 - approach / length)
            length -= approach
        n = int(math.floor(length / chunk))
        out += [a + (b - a) * (i / (n + 1)) for i in range(1, n + 1)]
        out.append(b)
    return out


# ----------------------------------------------------------------------------- the manager's staged plan
def staged_plan(problem: PlanningProblem, options: EncoderOptions, backend: str, *, stage_time: float = 3.0,
                deadline: float | None = None, speed_fraction: float = 0.5,
                rest: Callable[[np.ndarray], np.ndarray | None] | None = None,
                max_horizon: int | None = None, use_route: bool = True, route_time: float | None = None
                ) -> tuple[np.ndarray, np.ndarray] | None:
    """A plan that does the tasks one at a time: states (N+1, n) and inputs (N, m), N chosen here.

    ``problem`` is a full-horizon problem (start 0); its horizon only sets the default longest
    plan. The tasks (module docstring) are those ``F[a,b] phi`` with phi of finite reach e
    (e.g. ``F G[0,d] T``); ``F`` of an unbounded phi (e.g. ``F G RALLY``) are *end conditions*.
    Stage j plans a window s..s+W for the nearest task not yet done (by the distance to its
    region at time s dt); W starts at the straight-line estimate (distance / (speed_fraction *
    top speed) + e, in steps, + 2) and grows by half until the stage is feasible. The stage's
    trajectory is kept up to the first sample c at which the task holds on the prefix, and the
    next stage starts at c + 1 (sample c stays history, so the next stage does not re-impose
    the margins on a sample the solver put on their edge). Stage j's margins (inset and
    clearance) are the options' plus (J - j) 1e-4 m, J the number of stages, so that each
    stage's fixed first sample lies strictly inside the next stage's, smaller, margins. A last
    stage plans ``rest & tasks & end conditions``, its window grown until feasible, and ends
    in the state ``rest(position)`` when that gives one (e.g. at rest in the end region); N is
    its end. None when a stage stays infeasible (its end beyond ``max_horizon``, default 4 x
    the problem's horizon + 8) or the ``deadline`` (time.monotonic()) passes. The plan
    satisfies the specification with the options' margins (each stage's monitor-checked
    prefix does) -- the caller verifies it.
    """
    be = get_backend(backend)
    stage_effort = STAGE_EFFORT.get(be.name, {})
    lp_backend = get_backend("highs")
    model, dt, regions = problem.vehicle, problem.dt, problem.regions
    nnf = to_nnf(problem.spec)
    conjuncts = list(nnf.args) if isinstance(nnf, And) else [nnf]
    tasks = [c for c in conjuncts if isinstance(c, Eventually) and math.isfinite(formula_reach(c.arg, dt))]
    ends = [c for c in conjuncts if isinstance(c, Eventually) and not math.isfinite(formula_reach(c.arg, dt))]
    rest_parts = [c for c in conjuncts if not isinstance(c, Eventually)]
    ix, iy = model.position_index
    n_stages = len(tasks) + 1
    limit = int(max_horizon) if max_horizon is not None else 4 * problem.horizon + 8
    X = np.zeros((limit + 2, model.n_states))
    U = np.zeros((limit + 1, model.n_inputs))
    lo, hi = np.asarray(model.state_lower, float), np.asarray(model.state_upper, float)
    X[0] = np.clip(np.asarray(problem.initial_state, dtype=float), lo, hi)
    speed = speed_fraction * top_speed(model)
    names = list(model.state_names)
    stop = stop_state(model, float(X[0][names.index("z")]) if "z" in names else 0.0)
    avoided = {n for n in avoided_regions(problem.spec) if n in regions and not regions[n].is_moving}

    def distance(f: Formula, s: int) -> float:
        return _distance(regions, f, X[s, [ix, iy]], s * dt)

    def solve(parts: list, s: int, end: int, j: int, terminal: np.ndarray | None = None,
              goal: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
        """The stage MILP of ``parts`` over s..end; with a ``goal``, the static obstacles far
        from the segment to it are left out and added back when the plan comes near them
        (:func:`_lazy_obstacles`, :func:`_too_close`)."""
        bump = (n_stages - j) * 1e-4
        opts = dataclasses.replace(options, inset=options.inset + bump, clearance=options.clearance + bump)
        x0 = np.clip(X[s], lo, hi)
        extra = {} if terminal is None else {"tail_positions": np.zeros((0, 2)), "terminal_state": terminal}
        left_out = _lazy_obstacles(regions, avoided, X[s, [ix, iy]], goal, opts.clearance)
        while True:
            staged_parts = _without_obstacles(parts, left_out)
            try:
                enc = encode(_stage_problem(problem, X, s, _conj(staged_parts), horizon=end, initial_state=x0,
                                            **extra), opts)
            except Exception:  # a stage that cannot be encoded is a failed stage
                log.debug("stage encoding failed", exc_info=True)
                return None
            if enc.infeasible_reasons:
                return None
            tl = stage_time if deadline is None else min(stage_time, deadline - time.monotonic())
            if tl <= 0.05:
                return None
            stage_be = be if enc.model.num_binaries > 0 else lp_backend  # (an open-field transit: an LP)
            out = _solve_stage(enc, stage_be, SolveSettings(time_limit=tl, relative_gap=0.2, threads=1, callbacks=False,
                                                      **stage_effort))
            if out is None or not left_out:  # (a relaxation without a plan: none with every obstacle)
                return out
            near = _too_close(regions, left_out, out[0][:, [ix, iy]], opts.clearance)
            if not near:
                return out
            left_out = left_out - near

    def transit(s: int, goal: np.ndarray, j: int) -> int:
        """Stages towards ``goal`` (a point of the route), each window ending at rest there; the
        first TRANSIT_KEEP of each kept. The new current sample (``s`` when none is feasible)."""
        dist = float(np.linalg.norm(X[s, [ix, iy]] - goal))
        w = int(math.ceil(dist / cruise / dt)) + 4
        while w <= limit - s:
            if deadline is not None and time.monotonic() >= deadline:
                return s
            term = stop.copy()
            term[ix], term[iy] = goal
            leg = solve(rest_parts + done, s, s + w, j, term, goal)
            if leg is not None:
                st, inp = leg
                c = s + max(1, int(TRANSIT_KEEP * w))
                X[s:c + 1], U[s:c] = st[: c - s + 1], inp[: c - s]
                return c
            w = int(w * 1.5) + 1
        return s

    route = None
    if use_route and tasks and stop is not None:
        rt = route_time if route_time is not None else min(0.2 + 0.02 * len(tasks), 2.0)
        route = _route(problem, tasks, ends, X[0, [ix, iy]], options, speed, n_stages, rt)
    rank = {id(tasks[i]): r for r, i in enumerate(route.order)} if route is not None else {}
    cruise = TRANSIT_SPEED * top_speed(model)
    chunk = cruise * dt * TRANSIT_STEPS
    approach = cruise * dt * APPROACH_STEPS

    s, done, todo = 0, [], list(tasks)
    j = 0
    while todo:
        todo.sort(key=lambda f: (rank.get(id(f), math.inf), distance(f, s)))
        if route is not None and rank.get(id(todo[0])) == len(done):  # on the route: its corners first
            for goal in _waypoints(route.legs[len(done)], chunk, approach):
                s = transit(s, goal, j)
        progressed = False
        for task in todo:
            e = formula_reach(task.arg, dt)
            w = int(math.ceil((distance(task, s) / speed + e) / dt)) + 2
            stage = None
            while stage is None and w <= limit - s:
                if deadline is not None and time.monotonic() >= deadline:
                    return None
                end = s + w
                bounded = _decided_by(task, end * dt - e)
                if bounded is not None:
                    stage = solve(rest_parts + done + [bounded], s, end, j, stop, _goal(regions, task, X[s, [ix, iy]]))
                if stage is None:
                    w = int(w * 1.5) + 1
            if stage is None:
                continue
            st, inp = stage
            c = _completion(problem, task, X[:s], st, s)
            if c is None:
                continue
            c1 = min(c + 1, s + len(st) - 1)
            X[s:c1 + 1] = st[: c1 - s + 1]
            U[s:c1] = inp[: c1 - s]
            s = c1
            done.append(task)
            todo.remove(task)
            j += 1
            progressed = True
            break
        if not progressed:
            return None
    # the last stage: every task done (history), the end conditions
    if route is not None and len(route.legs) > len(tasks):
        for goal in _waypoints(route.legs[-1], chunk, approach):
            s = transit(s, goal, n_stages)
    target = [n for f in ends for n in atoms(f) if n in regions]
    p = shapely.Point(X[s, [ix, iy]])
    dist = min((regions[n].polygon.distance(p) for n in target), default=0.0)
    w = int(math.ceil(dist / speed / dt)) + 3
    terminal = rest(X[s, [ix, iy]]) if rest is not None else None
    while w <= limit - s:
        if deadline is not None and time.monotonic() >= deadline:
            return None
        final = solve(rest_parts + done + ends, s, s + w, n_stages, terminal,
                      None if terminal is None else terminal[[ix, iy]])
        if final is not None:
            st, inp = final
            X[s:s + w + 1], U[s:s + w] = st, inp
            return X[:s + w + 1].copy(), U[:s + w].copy()
        w = int(w * 1.5) + 1
    return None


def top_speed(model: VehicleModel) -> float:
    """Largest speed along one axis the model allows (m/s); 1 when unbounded."""
    names = list(model.state_names)
    speeds = [min(abs(model.state_lower[names.index(v)]), abs(model.state_upper[names.index(v)]))
              for v in ("vx", "vy") if v in names]
    if not speeds and "speed" in model.input_names:
        speeds.append(abs(model.input_upper[list(model.input_names).index("speed")]))
    v = min(speeds) if speeds else math.inf
    return v if math.isfinite(v) and v > 0 else 1.0


def stop_state(vehicle: VehicleModel, altitude: float) -> np.ndarray | None:
    """The state at rest anywhere: velocities, tilts and rates 0, z = ``altitude``, the
    position free (NaN, see ``PlanningProblem.terminal_state``); None for a model without
    velocity states (the car and the unicycle stop by themselves)."""
    names = list(vehicle.state_names)
    if "vx" not in names or "vy" not in names:
        return None
    x = np.zeros(len(names))
    if "z" in names:
        x[names.index("z")] = altitude
    x = np.clip(x, np.asarray(vehicle.state_lower, float), np.asarray(vehicle.state_upper, float))
    ix, iy = vehicle.position_index
    x[ix] = x[iy] = np.nan
    return x


def rest_at_end(vehicle: VehicleModel, regions: Mapping[str, Region], end_region: str | None, altitude: float
                ) -> Callable[[np.ndarray], np.ndarray | None]:
    """``rest(position)``: the state at rest (velocities, tilts, rates 0) at the centroid of the
    static end region nearest ``position``, at ``altitude`` (z); None for a model without
    velocity states (the car stops by itself) or without an end region. ``end_region``: a
    formula over the names of ``regions`` (e.g. ``HOME | R1``)."""
    ends: list[Region] = []
    stop = stop_state(vehicle, altitude)
    if end_region and stop is not None:
        try:
            ends = [regions[n] for n in sorted(atoms(parse(end_region)))
                    if n in regions and not regions[n].is_moving]
        except Exception:  # no stop then
            ends = []
    ix, iy = vehicle.position_index
    lo, hi = np.asarray(vehicle.state_lower, float), np.asarray(vehicle.state_upper, float)

    def rest(position: np.ndarray) -> np.ndarray | None:
        if not ends:
            return None
        p = shapely.Point(float(position[0]), float(position[1]))
        r = min(ends, key=lambda r: r.polygon.distance(p))
        c = r.polygon.centroid
        x = stop.copy()
        x[ix], x[iy] = c.x, c.y
        return np.clip(x, lo, hi)

    return rest


# ----------------------------------------------------------------------------- the windowed sequential plan
def _window_stage(problem, parts, s, window, states, backend, options, time_limit):
    """Plan samples s .. s + window (optimistic beyond); (states, inputs) or None."""
    ix, iy = problem.vehicle.position_index
    sub = _stage_problem(problem, states, s, _conj(parts), window_end=min(s + window, problem.horizon),
                         loop_position=states[0, [ix, iy]] if problem.loop else None)
    enc = encode(sub, options)
    if enc.infeasible_reasons or time_limit <= 0:
        return None
    return _solve_stage(enc, backend, SolveSettings(time_limit=time_limit, stop_at_first=True, threads=1))


def windowed_sequential_plan(
    problem: PlanningProblem,
    backend: Backend,
    options: EncoderOptions,
    time_budget: float = 60.0,
    stage_time: float = 3.0,
    log: Callable[[str], None] | None = None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """The tasks in sequence, every stage MILP covering only the samples it needs.

    Stage j plans from the sample s reached so far over a window s .. s + H only (samples
    after it are the encoder's optimistic tail), with the task restricted to be decided
    inside the window (:func:`_task_within`), so the stage MILP has the variables of H steps,
    not of the whole rest of the horizon. H is the smallest window with a plan (doubling
    4, 8, 16, ... then bisection; a stage that times out counts as "no plan"). Every open
    task gets its smallest window, capped by the best one found so far, and the task that is
    done earliest goes first (the others are tried in that order when the rest of the plan
    fails: depth-first backtracking). The last stage plans s .. N with the specification
    minus the tasks. Returns states (N+1, n) and inputs (N, m) for samples 0..N, or None.
    Only full-horizon problems (start 0, no window end) are planned.
    """
    if problem.start != 0 or problem.end != problem.horizon:
        return None
    deadline = time.perf_counter() + time_budget
    left = lambda: deadline - time.perf_counter()  # noqa: E731
    say = log or (lambda msg: None)
    tasks, others = split_tasks(problem.spec)
    N, dt = problem.horizon, problem.dt
    model = problem.vehicle
    states0 = np.zeros((N + 1, model.n_states))
    inputs0 = np.zeros((N, model.n_inputs))
    states0[0] = problem.initial_state

    def probe(task, parts, s, H, states):
        bt = _task_within(task, s + H, dt)
        if bt is None:
            return None
        return _window_stage(problem, parts + [bt], s, H, states, backend, options, min(stage_time, left()))

    def refine(task, parts, s, states, lo, best):
        """Bisection on (lo, best window]: the smallest window with a plan."""
        hi = best[0]
        while hi - lo > 1 and left() > 0:
            mid = (lo + hi) // 2
            sol = probe(task, parts, s, mid, states)
            if sol is not None:
                hi, best = mid, (mid, sol)
            else:
                lo = mid
        return best

    def windows(tasks_, parts, s, states):
        """Doubling in lockstep over the tasks: at the first H where some task has a plan,
        the smallest window of each such task (bisection); the others are left out."""
        found = {}
        H, lo = 4, 0
        while not found and left() > 0:
            Hc = min(H, N - s)
            for task in tasks_:
                sol = probe(task, parts, s, Hc, states)
                if sol is not None:
                    found[task] = (Hc, sol)
            if Hc >= N - s:
                break
            lo, H = Hc, 2 * H
        return {task: refine(task, parts, s, states, lo, best) for task, best in found.items()}

    def plan_from(states, inputs, s, done, todo):
        if left() <= 0:
            return None
        if not todo:
            sol = _window_stage(problem, others + done, s, N - s, states, backend, options,
                                min(max(stage_time, 10.0), left()))
            if sol is None:
                say(f"last stage from t={s * dt:g} s failed")
                return None
            states, inputs = states.copy(), inputs.copy()
            states[s:], inputs[s:] = sol
            return states, inputs
        pos = states[s, list(model.position_index)]
        rest = sorted(todo, key=lambda f: _distance(problem.regions, f, pos, s * dt))
        while rest and left() > 0:
            candidates = []
            for task, (_, (st, inp)) in windows(rest, others + done, s, states).items():
                trial = states.copy()
                trial[s : s + st.shape[0]] = st
                c = _completion(problem, task, trial[:s], trial[s : s + st.shape[0]], s, options)
                if c is not None:
                    candidates.append((c, task, st, inp))
            if not candidates:
                return None
            candidates.sort(key=lambda z: z[0])
            for c, task, st, inp in candidates:
                say(f"task {task}: t={s * dt:g} s .. {c * dt:g} s")
                S, Ui = states.copy(), inputs.copy()
                S[s : c + 1] = st[: c - s + 1]
                Ui[s:c] = inp[: c - s]
                out = plan_from(S, Ui, c, done + [task], [t for t in todo if t is not task])
                if out is not None:
                    return out
                say(f"backtrack: {task} at t={s * dt:g} s")
            # every early task led to a dead end: try the tasks that needed longer windows
            tried = {id(z[1]) for z in candidates}
            rest = [t for t in rest if id(t) not in tried]
        return None

    return plan_from(states0, inputs0, 0, [], list(tasks))
