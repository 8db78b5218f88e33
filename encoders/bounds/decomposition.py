"""Proving the optimum with the task-structure bound: relax, restrict, then the full MILP.

The optimum of these missions is decided by the order and the timing of the dwell tasks far
more than by the obstacles: on the shared scenarios the obstacle-free relaxation of
:mod:`encoders.bounds.relaxation` has (within the solver gap) the optimum of the full problem, because
an equally cheap trajectory goes around the obstacles. :func:`solve_with_task_bound` uses that:

1. **Bound.** ``LB`` = :func:`encoders.bounds.search.task_bound` (branch and bound on the dwell starts
   of the obstacle-free relaxation; valid for the exact MILP). Infeasible relaxation: the
   problem is infeasible (the MILP plans inside the same polygons, with margins).
2. **Restricted MILP.** The full encoding plus hard rows that put the dwells at the starts of
   the relaxation's best trajectory (inside each region's convex piece with the encoder's
   margins, :func:`restrict_to_starts`) and, first, also both ends of every segment beyond the
   face of each always-avoided region that this trajectory clears most
   (:func:`restrict_to_sides`: what is left is almost an LP, a fraction of a second), with
   that trajectory as a partial hint. When the search stopped with a trajectory that still
   cuts through an obstacle (ws2: its obstacle branching takes long), the sides are those of
   the relaxation's optimum at the same starts, past every obstacle
   (:func:`encoders.bounds.search.trajectory_at_starts`: a short search, after which the MILP is
   almost an LP, where the starts alone leave the sides to the solver). If that fails or is not
   within the gap, the dwell starts alone (the obstacle choices are left to the solver),
   unless the bound at those starts shows that they cannot do better. The solver stops at the first
   plan within the gap of the bound (``objective_limit``). Its plan is a plan of the full MILP
   (the same variables, fewer rows), of cost ``UB``.
3. If (UB - LB) / UB <= gap the plan is proven optimal within the gap. Otherwise the full MILP
   is solved with the valid cut ``cost >= LB`` (its root bound is LB instead of ~0) and the
   restricted plan as a complete hint, for the time that is left.

The result is a :class:`~encoders.solvers.backends.SolveResult` of the caller's encoding (the plan
vector has its variable layout), with ``bound`` = the best valid bound found and a message that
says which step decided it.

The bound also serves on its own as a cut (:func:`add_cost_cut`): for a lower bound LB on the
optimum, the row ``c . x + c0 >= LB`` removes no optimal plan and lifts the MILP's root bound
from ~0 to LB. :func:`encode_with_task_bound` is the encoding with the option
``EncoderOptions.task_bound == "cut"`` applied: the encoding layer only writes the MILP, the
bound's search is decided here.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from encoders.bounds.relaxation import NotApplicable
from encoders.bounds.search import TaskBound, TaskBoundSearch, encoding_options, task_bound, trajectory_at_starts
from encoders.encoding.context import SOLVER_MARGIN
from encoders.encoding.encoder import Encoding, encode
from encoders.encoding.problem import EncoderOptions, PlanningProblem
from encoders.heuristics.side_search import FEASIBILITY_TOL, restrict_to_sides
from encoders.milp.model import MilpModel
from encoders.solvers.backends import Backend, Progress, SolveResult, SolveSettings, relative_gap

__all__ = ["BOUND_GAP_SHARE", "solve_with_task_bound", "restrict_to_starts", "restrict_to_sides", "add_cost_cut",
           "bound_target", "encode_with_task_bound"]

#: the bound's search stops at this share of the requested gap, leaving the plan room (it
#: costs a little more than the relaxation's best when the obstacles bind)
BOUND_GAP_SHARE = 0.75
#: seconds for the relaxation's trajectory at the starts of a search that stopped early
#: (:func:`encoders.bounds.search.trajectory_at_starts`), whose obstacle sides restrict the MILP
STARTS_TIME = 2.0
# FEASIBILITY_TOL (from side_search): the largest violation of the caller's MILP tolerated for a restricted plan


def add_cost_cut(model: MilpModel, bound: float) -> None:
    """Add the row ``c . x + c0 >= bound`` (cost >= bound) to ``model`` (valid when ``bound`` is a
    lower bound on its optimum; +inf makes the model infeasible, -inf or a constant cost adds
    nothing)."""
    c = model.objective
    nz = np.flatnonzero(c)
    if math.isinf(bound) and bound > 0:
        col = np.zeros((1, 1), dtype=np.int64)
        model.add_rows(col, np.zeros((1, 1)), lo=1.0, name="task_bound_infeasible")
        return
    if nz.size == 0 or not math.isfinite(bound):
        return
    model.add_rows(nz[None, :], c[nz][None, :], lo=bound - model.objective_offset, name="task_bound_cut")


def encode_with_task_bound(problem: PlanningProblem, options: EncoderOptions | None = None) -> Encoding:
    """:func:`~encoders.encoding.encoder.encode`, and with ``options.task_bound == "cut"`` the task
    bound of ``problem`` (searched for at most ``options.task_bound_time`` s) added as the row
    cost >= bound: ``Encoding.task_bound`` is the :class:`~encoders.bounds.search.TaskBound`,
    ``Encoding.notes`` say what was done, ``build_time`` includes the search. A relaxation without
    a solution adds an infeasible reason; a problem the bound does not cover keeps its MILP
    with a note saying why."""
    t0 = time.perf_counter()
    enc = encode(problem, options)
    if enc.options.task_bound != "cut":
        return enc
    try:
        # only the bound is used here: the obstacle branching may take the whole time (there is
        # no restricted MILP waiting for an early trajectory, as in the decomposition)
        tb = task_bound(problem, time_limit=enc.options.task_bound_time, obstacle_time=enc.options.task_bound_time,
                        **encoding_options(enc.options))
    except NotApplicable as exc:
        enc.notes.append(f"task bound not applicable: {exc}")
    else:
        if tb.status == "infeasible":
            enc.infeasible_reasons.append("the obstacle-free relaxation of the tasks has no solution")
        add_cost_cut(enc.model, tb.bound)
        enc.task_bound = tb
        enc.notes.append(f"task bound cut: cost >= {tb.bound:.6g} ({tb.status}, {tb.nodes} boxes, {tb.time:.2f} s)")
    enc.build_time = time.perf_counter() - t0
    return enc


def restrict_to_starts(encoding: Encoding, tb: TaskBound) -> None:
    """Hard rows: the dwell of task i at samples starts[i] .. starts[i] + length - 1, inside its
    convex piece with the encoder's margins (the same rows the encoder writes for ``R``)."""
    ctx_margin = max(encoding.options.inset, SOLVER_MARGIN)
    p = encoding.problem
    ix, iy = p.vehicle.position_index
    for task, s in zip(tb.tasks, tb.starts or [], strict=False):
        times = np.arange(s, s + task.length)
        times = times[times > p.start]  # the initial sample is data
        if times.size == 0:
            continue
        region = p.regions[task.region]
        if len(region.pieces) != 1:
            continue  # a non-convex region: the relaxation used its hull; leave it to the MILP
        H, k = region.pieces[0].H, region.pieces[0].k
        P = encoding.states[times - p.start][:, [ix, iy]]
        F = H.shape[0]
        encoding.model.add_rows(np.repeat(P, F, axis=0), np.tile(H, (times.size, 1)),
                                hi=np.tile(k - ctx_margin, times.size), name=f"restrict_{task.region}")


def bound_target(bound: float, gap: float) -> float | None:
    """The largest objective whose gap to ``bound`` is at most ``gap``: bound / (1 - gap)."""
    if not math.isfinite(bound) or bound < 0:
        return None
    return bound / (1.0 - gap) if gap < 1 else None


def _solve(backend: Backend, model, settings: SolveSettings) -> SolveResult:
    """backend.solve, without ``objective_limit`` where the solver refuses it (MathOpt's HiGHS
    rejects it on integer problems)."""
    if settings.objective_limit is not None and backend.name == "highs":
        settings = dataclasses.replace(settings, objective_limit=None)
    return backend.solve(model, settings)


def _hint(encoding: Encoding, tb: TaskBound) -> np.ndarray | None:
    if tb.states is None:
        return None
    return encoding.hint_from(tb.states, tb.inputs)


def _within(x, obj: float, bound: float, gap: float) -> bool:
    g = relative_gap(obj if x is not None else None, bound)
    return x is not None and g is not None and g <= gap


def _restricted(encoding: Encoding, backend: Backend, settings: SolveSettings, tb: TaskBound, plain,
                gap: float, left, notes: list[str]) -> tuple[np.ndarray | None, float]:
    """Step 2: the MILP restricted to ``tb``'s dwell starts and obstacle sides, then (when that
    has no plan within the gap of the bound) to its starts alone; (plan, cost) or (None, inf)."""
    if tb.starts is None:
        return None, math.inf
    fallback: tuple[np.ndarray | None, float] = (None, math.inf)
    passing = tb.states  # the trajectory whose obstacle sides are taken
    at_starts = None  # a lower bound on the MILP restricted to the starts alone, when known
    if tb.relaxed_objective is None and tb.states is not None and left() > 0:
        # the search stopped with a trajectory that still cuts through an obstacle: the
        # relaxation's best one at the same starts, past every obstacle, gives the sides
        try:
            at = trajectory_at_starts(encoding.problem, tb.starts, time_limit=min(STARTS_TIME, left()),
                                      **encoding_options(encoding.options))
        except NotApplicable:
            at = None
        if at is not None and at.relaxed_objective is not None:
            passing = at.states
            at_starts = at.bound if at.status == "optimal" else None
            notes.append(f"obstacle sides of the relaxation at those starts ({at.nodes} boxes, {at.time:.2f} s)")
    for sides in (True, False):
        if left() <= 0:
            break
        restricted = encode(encoding.problem, plain)
        if restricted.model.num_variables != encoding.model.num_variables:
            break
        restrict_to_starts(restricted, tb)
        if sides:
            restrict_to_sides(restricted, passing)
        what = "restricted MILP at the relaxation's starts" + (" and obstacle sides" if sides else "")
        # any plan within the gap of the bound proves the optimum: stop at the first one
        rs = dataclasses.replace(settings, time_limit=max(left(), 0.01), hint=_hint(restricted, tb),
                                 relative_gap=gap / 2, stop_at_first=False, progress=None,
                                 objective_limit=bound_target(tb.bound, gap))
        r = _solve(backend, restricted.model, rs)
        if r.has_solution and encoding.model.violation(r.x) <= FEASIBILITY_TOL:
            obj = encoding.model.objective_value(r.x)
            notes.append(f"{what}: {obj:.6g} ({r.status}, {r.solve_time:.2f} s)")
            # the starts alone cannot do better than the gap when their bound is that close
            if not sides or _within(r.x, obj, tb.bound, gap) or \
                    (at_starts is not None and _within(r.x, obj, at_starts, gap)):
                return (r.x, obj) if obj < fallback[1] else fallback
            fallback = (r.x, obj)  # not good enough: let the starts-only restriction try
        else:
            notes.append(f"{what}: no plan ({r.status}, {r.solve_time:.2f} s)")
    return fallback


def solve_with_task_bound(
    encoding: Encoding,
    backend: Backend,
    settings: SolveSettings,
    bound_share: float = 0.5,
    bound_gap_share: float = BOUND_GAP_SHARE,
) -> tuple[SolveResult, TaskBound | None]:
    """Solve ``encoding``'s MILP by the three steps of the module docstring.

    ``settings.time_limit`` is the budget of the whole; the bound gets at most ``bound_share``
    of it and stops at ``bound_gap_share`` of the requested gap (so that the plan, which costs
    a little more than the relaxation's best when the obstacles bind, has room). Returns the result
    and the task bound (None when the bound does not apply: then the MILP is solved as usual).
    """
    t0 = time.perf_counter()
    limit = settings.time_limit if settings.time_limit is not None else math.inf
    left = lambda: limit - (time.perf_counter() - t0)  # noqa: E731
    gap = settings.relative_gap
    plain = dataclasses.replace(encoding.options, task_bound="off")
    share = max(min(bound_share * limit, limit), 0.1) if math.isfinite(limit) else 3600.0
    try:
        search = TaskBoundSearch(encoding.problem, gap=bound_gap_share * gap, workers=max(settings.threads, 1),
                                 **encoding_options(encoding.options))
    except NotApplicable as exc:
        res = backend.solve(encoding.model, settings)
        res.message = f"task bound not applicable ({exc}); " + res.message
        return res, None
    best_seen = [None]  # the best plan's cost so far, for the progress reports

    def report(bound: float | None, incumbent: float | None = None) -> None:
        if incumbent is not None:
            best_seen[0] = incumbent if best_seen[0] is None else min(best_seen[0], incumbent)
        if settings.progress is not None:
            settings.progress(Progress(time.perf_counter() - t0, best_seen[0], bound))

    search.progress = report
    with contextlib.closing(search):  # its worker processes, if any, end with the solve
        tb = search.run(max(share - search.t_spent, 0.01))
        notes = [f"task bound {tb.bound:.6g} ({tb.status}, {tb.nodes} boxes, {tb.lps} LPs, {tb.time:.2f} s)"]
        if tb.status == "infeasible":
            return SolveResult(status="infeasible", x=None, objective=None, bound=None,
                               solve_time=time.perf_counter() - t0, backend=backend.name,
                               message="; ".join(notes + ["the obstacle-free relaxation has no solution"])), tb
        # step 2b (below) begins now when the search has worker processes: the obstacle branching
        # stopped early (its first trajectory still hit an obstacle), and it goes on with the same
        # tree for the rest of the bound's share in the workers while this process solves step 2
        more = share - tb.time
        go_on = tb.status == "limit" and tb.relaxed_objective is None and more > 0.5 and left() > 0.5
        ahead = None  # that search's Future
        if go_on and search.workers > 1:
            search.expand_here = False  # its workers search; this process solves the MILP
            background = ThreadPoolExecutor(1, thread_name_prefix="task-bound-search")
            ahead = background.submit(search.run, min(more, left()), obstacle_time=math.inf)
            background.shutdown(wait=False)  # its one thread ends with that run
        # step 2: the MILP restricted to the relaxation's dwell starts (first also to the sides of
        # the obstacles that its trajectory passes on: nearly an LP), with that trajectory as a hint
        try:
            best_x, best_obj = _restricted(encoding, backend, settings, tb, plain, gap, left, notes)
        except BaseException:
            if ahead is not None:  # the search is not needed now, and its workers are about to close
                search.interrupt()
                ahead.exception()  # waits for it, without raising what it raised
            raise
        search.expand_here = True
        first: float | None = time.perf_counter() - t0 if best_x is not None else None
        report(tb.bound, best_obj if best_x is not None else None)
        # step 2b: go on with the search (already going when it has workers), then restrict to the
        # new best trajectory (where the obstacles split the workspace into corridors, as in ws2)
        if go_on and not _within(best_x, best_obj, tb.bound, gap):
            tb = ahead.result() if ahead is not None else search.run(min(more, left()), obstacle_time=math.inf)
            notes.append(f"task bound continued: {tb.bound:.6g} ({tb.status}, {tb.nodes} boxes, {tb.time:.2f} s)")
            if tb.relaxed_objective is not None and tb.starts is not None:
                x2, obj2 = _restricted(encoding, backend, settings, tb, plain, gap, left, notes)
                if x2 is not None and obj2 < best_obj:
                    best_x, best_obj = x2, obj2
                    first = first if first is not None else time.perf_counter() - t0
            report(tb.bound, best_obj if best_x is not None else None)
        elif ahead is not None:  # the restricted plan is within the gap already: the search is not needed
            search.interrupt()
            ahead.result()
        bound = tb.bound
        if _within(best_x, best_obj, bound, gap):
            notes.append("proven by the task bound")
            return SolveResult(status="optimal", x=best_x, objective=best_obj, bound=bound,
                               solve_time=time.perf_counter() - t0, backend=backend.name,
                               message="; ".join(notes), time_to_first=first, first_x=best_x), tb
        # step 3: the full MILP with the bound as a cut and the plan as a hint
        if left() <= 0:
            status = "feasible" if best_x is not None else "unknown"
            return SolveResult(status=status, x=best_x, objective=best_obj if best_x is not None else None,
                               bound=bound, solve_time=time.perf_counter() - t0, backend=backend.name,
                               message="; ".join(notes + ["time limit"]), time_to_first=first,
                               first_x=best_x), tb
        full = encode(encoding.problem, plain)
        add_cost_cut(full.model, bound)
        fs = dataclasses.replace(settings, time_limit=max(left(), 0.01),
                                 hint=best_x if best_x is not None else
                                 (settings.hint if settings.hint is not None else _hint(full, tb)))
        t_full = time.perf_counter() - t0
        if settings.progress is not None:  # on the clock of the whole, with the bound and plan so far
            def full_progress(p: Progress) -> None:
                inc = p.incumbent if best_x is None or p.incumbent is None else min(p.incumbent, best_obj)
                settings.progress(Progress(t_full + p.elapsed, inc if inc is not None else best_seen[0],
                                           bound if p.bound is None else max(p.bound, bound)))

            fs = dataclasses.replace(fs, progress=full_progress)
        r = _solve(backend, full.model, fs)
        final_bound = bound if r.bound is None else max(bound, r.bound)
        x, obj = best_x, best_obj
        if r.has_solution and r.x.shape[0] >= encoding.model.num_variables:
            xr = r.x[: encoding.model.num_variables]
            if encoding.model.violation(xr) <= FEASIBILITY_TOL and encoding.model.objective_value(xr) < obj:
                x, obj = xr, encoding.model.objective_value(xr)
                if first is None:  # the full MILP's first incumbent (not kept: first_x stays None)
                    first = t_full + (r.time_to_first if r.time_to_first is not None else r.solve_time)
        notes.append(f"full MILP with the cut cost >= bound: {r.status} ({r.solve_time:.2f} s)")
        if r.status == "infeasible" and x is None:
            status = "infeasible"
        elif x is None:
            status = "unknown"
        else:
            gg = relative_gap(obj, final_bound)
            status = "optimal" if (gg is not None and gg <= gap) or r.status == "optimal" else "feasible"
        return SolveResult(status=status, x=x, objective=None if x is None else obj, bound=final_bound,
                           solve_time=time.perf_counter() - t0, backend=backend.name,
                           message="; ".join(notes), time_to_first=first,
                           first_x=best_x), tb
