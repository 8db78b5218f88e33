"""A fast heuristic first plan: the tasks one at a time, then a complete hint for the solver.

The full MILP asks the solver to decide the order and the timing of every task at once, and
its LP relaxation says almost nothing about either (the root bound is near 0): open solvers can
spend minutes without a first solution (the car) or find a poor one. A plan that does the
tasks in sequence is much easier: each stage is the same encoding with *one* task left open.

Stage j plans from the state reached so far (earlier samples are history), with the
specification made of every conjunct that is not a task (the safety ``G`` parts, orderings
``U``...), the tasks already done (satisfied by the history, so free), and the next task. The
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

from encoders.backends import Backend, SolveSettings
from encoders.encoder import Encoding, encode
from encoders.mtl import holds
from encoders.mtl.nnf import to_nnf
from encoders.mtl.syntax import And, Eventually, Formula, atoms
from encoders.problem import EncoderOptions, PlanningProblem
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
            stage = _stage(problem, others + done + [task], s, states, backend, options, stage_time)
            if stage is None:
                continue
            st, inp = stage
            c = _completion(problem, task, states[:s], st, s)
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
    final = _stage(problem, others + done, s, states, backend, options, stage_time)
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


def _stage(problem, parts, s, states, backend, options, stage_time):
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


def _completion(problem, task, history_states, stage_states, s) -> int | None:
    """First sample c >= s at which ``task`` holds on the trajectory truncated at c."""
    ix, iy = problem.vehicle.position_index
    full = np.vstack([history_states, stage_states])[:, [ix, iy]]
    for c in range(s, problem.horizon + 1):
        if holds(task, labels(problem.regions, full[: c + 1], problem.dt), problem.dt):
            return c
    return None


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
