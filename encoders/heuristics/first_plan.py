"""A fast heuristic first plan: the tasks one at a time, then a complete hint for the solver.

The full MILP asks the solver to decide the order and the timing of every task at once, and
its LP relaxation says almost nothing about either (the root bound is near 0): open solvers can
spend minutes without a first solution (the car) or find a poor one. A plan that does the
tasks in sequence is much easier: each stage is the same encoding with *one* task left open.

Stage j plans a short window from the state reached so far (earlier samples are history),
with the specification made of every conjunct that is not a task (the safety ``G`` parts,
orderings ``U``...), the tasks already done (satisfied by the history, so free), and the next
task ``F[a,b] phi`` with b cut so that phi is over by the end of the window (so the task must
be done in it: the samples after the window are an optimistic tail). The window starts short
and doubles until the stage is feasible, so tasks are done early and stages stay small. The
next task is the nearest not-yet-done one (by the distance to its region) among those whose
stage is feasible. The stage's trajectory is kept up to the first sample at which the task
holds on the prefix (its dwell done), and the next stage starts there. A last stage with the
whole specification plans the rest of the horizon. The concatenation satisfies the
specification (the last stage's monitor says so); fixing its states and inputs in the full
encoding and solving the rest (a near-trivial MILP) yields a complete assignment of every
variable, binaries included, which is handed to the solver as a hint.
"""

from __future__ import annotations

import numpy as np

from encoders.solvers.backends import Backend, SolveSettings
from encoders.encoding.encoder import Encoding, encode
from encoders.mtl import holds
from encoders.mtl.nnf import to_nnf
from encoders.mtl.syntax import And, Eventually, Formula, atoms
from encoders.encoding.problem import EncoderOptions, PlanningProblem
from encoders.regions import labels


def split_tasks(spec: Formula) -> tuple[list[Formula], list[Formula]]:
    """(tasks, others): top-level conjuncts of the NNF spec that are ``F`` formulas, the rest."""
    nnf = to_nnf(spec)
    conjuncts = list(nnf.args) if isinstance(nnf, And) else [nnf]
    tasks = [c for c in conjuncts if isinstance(c, Eventually)]
    others = [c for c in conjuncts if not isinstance(c, Eventually)]
    return tasks, others


def _conj(parts: list[Formula]) -> Formula:
    from encoders.mtl.syntax import Const

    if not parts:
        return Const(True)
    return parts[0] if len(parts) == 1 else And(tuple(parts))


def sequential_plan(
    problem: PlanningProblem,
    backend: Backend,
    options: EncoderOptions,
    stage_time: float = 5.0,
    first_window: int = 8,
) -> tuple[np.ndarray, np.ndarray] | None:
    """States (N+1, n) and inputs (N, m) of a plan that does the tasks in sequence, or None."""
    tasks, others = split_tasks(problem.spec)
    if len(tasks) < 2:
        return None
    N, dt = problem.horizon, problem.dt
    model = problem.vehicle
    ix, iy = model.position_index
    states = np.zeros((N + 1, model.n_states))
    inputs = np.zeros((N, model.n_inputs))
    states[0] = problem.initial_state
    s = 0
    done: list[Formula] = []
    todo = list(tasks)
    while todo:
        pos = states[s, [ix, iy]]
        todo.sort(key=lambda f: _distance(problem, f, pos, s * dt))
        for task in todo:
            stage = None
            length = first_window
            while stage is None and length < 2 * (N - s):
                end = min(s + length, N)
                bounded = _within(task, end * dt, dt)
                if bounded is not None:
                    stage = _stage(problem, others + done + [bounded], s, end, states, backend, options, stage_time)
                length *= 2
            if stage is None:
                continue
            st, inp = stage
            c = _completion(problem, task, states[:s], st, s, options)
            if c is None:
                continue
            states[s : c + 1] = st[: c - s + 1]
            inputs[s:c] = inp[: c - s]
            s = c
            done.append(task)
            todo.remove(task)
            break
        else:
            return None
    final = _stage(problem, others + done, s, N, states, backend, options, stage_time)
    if final is None:
        return None
    states[s:], inputs[s:] = final
    return states, inputs


def _distance(problem: PlanningProblem, task: Formula, pos: np.ndarray, t: float) -> float:
    import shapely

    names = [n for n in atoms(task) if n in problem.regions]
    if not names:
        return 0.0
    p = shapely.Point(pos)
    return min(problem.regions[n].polygon_at(t).distance(p) for n in names)


def _within(task: Eventually, end_time: float, dt: float) -> Eventually | None:
    """``task`` with its window cut so that its argument is over by ``end_time``, or None."""
    from encoders.mtl.syntax import Interval

    last = end_time - formula_extent(task.arg, dt)
    if last < task.interval.lo:
        return None
    return Eventually(task.arg, Interval(task.interval.lo, min(task.interval.hi, last)))


def formula_extent(f: Formula, dt: float) -> float:
    """How far into the future (seconds) the truth of f at t depends on the trajectory."""
    from encoders.mtl.syntax import Always, Next, Release, Until, children

    own = 0.0
    if isinstance(f, (Eventually, Always, Until, Release)):
        own = f.interval.hi
    elif isinstance(f, Next):
        own = dt
    sub = max((formula_extent(c, dt) for c in children(f)), default=0.0)
    return own + sub


def _stage(problem, parts, s, end, states, backend, options, stage_time):
    ix, iy = problem.vehicle.position_index
    sub = PlanningProblem(
        vehicle=problem.vehicle,
        horizon=problem.horizon,
        initial_state=states[s],
        spec=_conj(parts),
        regions=problem.regions,
        workspace=problem.workspace,
        cost_weights=problem.cost_weights,
        loop=problem.loop,
        start=s,
        window_end=end,
        history=states[:s, [ix, iy]] if s > 0 else None,
        loop_position=states[0, [ix, iy]] if problem.loop else None,
    )
    enc = encode(sub, options)
    if enc.infeasible_reasons:
        return None
    res = backend.solve(enc.model, SolveSettings(time_limit=stage_time, relative_gap=0.2, threads=1))
    if not res.has_solution:
        return None
    tr = enc.decode(res.x)
    return tr.states, tr.inputs


def _completion(problem, task, history_states, stage_states, s, options: EncoderOptions | None = None) -> int | None:
    """First sample c >= s at which ``task`` holds on the trajectory truncated at c.

    "Holds" with the encoder's margins of ``options`` (see :func:`margin_labels`): with an
    inset, a dwell counts only from the samples planned that deep inside, so the stage is not
    cut before the dwell the MILP planned (the full encoding, with the same inset, would
    reject a plan cut earlier)."""
    ix, iy = problem.vehicle.position_index
    full = np.vstack([history_states, stage_states])[:, [ix, iy]]
    inset = options.inset if options is not None else 0.0
    clearance = options.clearance if options is not None else 0.0
    nnf = to_nnf(task)
    relabelled = relabel_literals(nnf)
    for c in range(s, problem.horizon + 1):
        if inset == 0.0 and clearance == 0.0:
            ok = holds(task, labels(problem.regions, full[: c + 1], problem.dt), problem.dt)
        else:
            lab = margin_labels(nnf, problem.regions, full[: c + 1], problem.dt, inset - 1e-7,
                                max(clearance - 1e-7, 1e-7))
            ok = holds(relabelled, lab, problem.dt)
        if ok:
            return c
    return None


def spec_literals(spec: Formula) -> set[tuple[bool, str]]:
    """(positive, region name) of every literal (A or !A) of an NNF formula."""
    from encoders.mtl.syntax import Atom, Not, children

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
    from encoders.mtl.syntax import Atom
    from encoders.encoding.static_truth import literal_key, map_literals

    return map_literals(spec, lambda lit: Atom("in_" + literal_key(lit)))


def margin_labels(spec: Formula, regions, positions: np.ndarray, dt: float, inset: float,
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


def complete_hint(encoding: Encoding, backend: Backend, states: np.ndarray, inputs: np.ndarray,
                  time_limit: float = 10.0) -> tuple[np.ndarray, float] | None:
    """Every variable of ``encoding`` for the given trajectory (binaries included), and its cost."""
    model = encoding.model
    lb, ub = model.lower_bounds.copy(), model.upper_bounds.copy()
    model.fix(encoding.states, states)
    model.fix(encoding.inputs, inputs)
    try:
        res = backend.solve(model, SolveSettings(time_limit=time_limit, relative_gap=1e-4, threads=1))
    finally:
        model.set_bounds(np.arange(model.num_variables), lb, ub)
    if not res.has_solution:
        return None
    return res.x, float(res.objective)


# ------------------------------------------------------------------ windowed sequential plan
def formula_reach(f: Formula, dt: float) -> float:
    """Seconds after the evaluation time that the truth of ``f`` can depend on (inf if unbounded).

    reach(atom) = reach(const) = 0, reach(!p) = reach(p), reach(p & q) = reach(p | q) = max,
    reach(F[a,b] p) = reach(G[a,b] p) = b + reach(p), reach(X p) = dt + reach(p),
    reach(p U[a,b] q) = reach(p R[a,b] q) = b + max(reach(p), reach(q)).
    """
    from encoders.mtl.syntax import (Always, Atom, Const, HorizonEnds, Next, Not, Or,
                                     Release, Until)

    if isinstance(f, (Atom, Const, HorizonEnds)):
        return 0.0
    if isinstance(f, Not):
        return formula_reach(f.arg, dt)
    if isinstance(f, (And, Or)):
        return max(formula_reach(a, dt) for a in f.args)
    if isinstance(f, (Eventually, Always)):
        return f.interval.hi + formula_reach(f.arg, dt)
    if isinstance(f, Next):
        return dt + formula_reach(f.arg, dt)
    if isinstance(f, (Until, Release)):
        return f.interval.hi + max(formula_reach(f.left, dt), formula_reach(f.right, dt))
    return float("inf")


def _task_within(task: Eventually, last: int, dt: float) -> Eventually | None:
    """``task`` = F[a,b] p restricted so that p is decided by sample ``last``: F[a,b'] p with
    b' = min(b, last dt - reach(p)); None when that window is empty or unbounded."""
    from encoders.mtl.syntax import Interval

    r = formula_reach(task.arg, dt)
    if not np.isfinite(r):
        return None
    hi_steps = last - int(round(r / dt))
    hi = min(task.interval.hi, hi_steps * dt)
    if hi < task.interval.lo:
        return None
    return Eventually(task.arg, Interval(task.interval.lo, hi))


def _window_stage(problem, parts, s, window, states, backend, options, time_limit):
    """Plan samples s .. s + window (optimistic beyond); (states, inputs) or None."""
    ix, iy = problem.vehicle.position_index
    sub = PlanningProblem(
        vehicle=problem.vehicle,
        horizon=problem.horizon,
        initial_state=states[s],
        spec=_conj(parts),
        regions=problem.regions,
        workspace=problem.workspace,
        cost_weights=problem.cost_weights,
        loop=problem.loop,
        start=s,
        history=states[:s, [ix, iy]] if s > 0 else None,
        window_end=min(s + window, problem.horizon),
        loop_position=states[0, [ix, iy]] if problem.loop else None,
    )
    enc = encode(sub, options)
    if enc.infeasible_reasons or time_limit <= 0:
        return None
    res = backend.solve(enc.model, SolveSettings(time_limit=time_limit, stop_at_first=True, threads=1))
    if not res.has_solution:
        return None
    tr = enc.decode(res.x)
    return tr.states, tr.inputs


def windowed_sequential_plan(
    problem: PlanningProblem,
    backend: Backend,
    options: EncoderOptions,
    time_budget: float = 60.0,
    stage_time: float = 3.0,
    log=None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Like :func:`sequential_plan`, but every stage MILP covers only the samples it needs.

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
    import time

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
        rest = sorted(todo, key=lambda f: _distance(problem, f, pos, s * dt))
        while rest and left() > 0:
            candidates = []
            for task, (H, (st, inp)) in windows(rest, others + done, s, states).items():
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
                S, I = states.copy(), inputs.copy()
                S[s : c + 1] = st[: c - s + 1]
                I[s:c] = inp[: c - s]
                out = plan_from(S, I, c, done + [task], [t for t in todo if t is not task])
                if out is not None:
                    return out
                say(f"backtrack: {task} at t={s * dt:g} s")
            # every early task led to a dead end: try the tasks that needed longer windows
            tried = {id(z[1]) for z in candidates}
            rest = [t for t in rest if id(t) not in tried]
        return None

    return plan_from(states0, inputs0, 0, [], list(tasks))
