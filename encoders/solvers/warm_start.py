"""A complete, feasible starting point for a MILP from a partial one (a warm start).

A receding-horizon window is re-encoded at every tick, but the current plan already says what
its continuous trajectory (states, inputs) should roughly be. Handing only those values to the
solver leaves it to find the binaries itself (SCIP's completion of a partial solution), which
often fails within a short deadline, and fails outright when the partial point is slightly
infeasible (the measured state is not the plan's). :func:`complete_point` does the completion
in two small solves:

1. **Discrete choices of the partial point.** Every column the partial point gives is fixed to
   its value (clipped into its bounds); columns named in ``relax`` (e.g. the initial state,
   where the plan and the measurement differ) first get their bounds widened to contain the
   given value. What is left is a problem in the integer variables (and the auxiliary
   continuous ones) that presolve nearly always settles at once: a first feasible solution
   gives the integer values y* consistent with the partial trajectory.
2. **The best continuous point for those choices.** With the integers fixed to y* and every
   bound restored, the rest is a linear program, min c^T x s.t. lo <= A x <= hi,
   lb <= x <= ub, x_J = y*, solved exactly (HiGHS). Its solution is a feasible point of the
   MILP itself (checked: largest violation of rows, bounds and integrality at most
   ``tolerance``), at least as cheap as the partial point whenever that one was feasible.

The point is then a full solution hint: the solver starts with it as its incumbent. Nothing
is cached between calls, so a point never outlives the model it was made for.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from encoders.milp.model import MilpModel
from encoders.solvers.backends import BackendError, SolveSettings, get_backend, polish_continuous

#: largest violation of the model accepted for a completed point
FEASIBILITY_TOLERANCE = 1e-6


@dataclass(frozen=True)
class WarmStart:
    """A feasible point ``x`` of a model, its objective, and the seconds it took."""

    x: np.ndarray
    objective: float
    seconds: float


def complete_point(
    model: MilpModel,
    partial: np.ndarray,
    *,
    relax: np.ndarray | None = None,
    time_limit: float = 0.1,
    backend: str = "scip",
    tolerance: float = FEASIBILITY_TOLERANCE,
) -> WarmStart | None:
    """A feasible point of ``model`` that keeps the discrete choices of ``partial``, or None.

    ``partial``: one value per variable, NaN where not given. ``relax``: columns whose bounds
    are widened to contain the given value for step 1 only (see the module docstring).
    ``time_limit``: seconds for step 1. ``backend``: the MILP solver of step 1. None when no
    integer assignment is consistent with the fixed values, when a solve fails, or when the
    final point violates the model by more than ``tolerance``. The model is left as it was.
    """
    t0 = time.perf_counter()
    partial = np.asarray(partial, dtype=float)
    if partial.shape != (model.num_variables,):
        raise ValueError(f"the partial point has {partial.size} values, the model {model.num_variables} variables")
    lb0 = model.lower_bounds.copy()
    ub0 = model.upper_bounds.copy()
    ints = model.integrality
    given = np.flatnonzero(np.isfinite(partial))
    lb, ub = lb0.copy(), ub0.copy()
    if relax is not None:
        cols = np.asarray(relax, dtype=np.int64).reshape(-1)
        cols = cols[np.isfinite(partial[cols])]
        lb[cols] = np.minimum(lb[cols], partial[cols])
        ub[cols] = np.maximum(ub[cols], partial[cols])
    values = np.clip(partial[given], lb[given], ub[given])
    lb[given] = values
    ub[given] = values
    everything = np.arange(model.num_variables)
    try:
        if np.any(ints):
            model.set_bounds(everything, lb, ub)
            try:
                first = get_backend(backend).solve(model, SolveSettings(
                    time_limit=time_limit, stop_at_first=True, threads=1, callbacks=False, relative_gap=1.0,
                ))
            finally:
                model.set_bounds(everything, lb0, ub0)
            if not first.has_solution:
                return None
            start = first.x
        else:
            start = np.where(np.isfinite(partial), partial, 0.0)
        x = polish_continuous(model, start, time_limit=max(2.0 * time_limit, 0.1))
    except BackendError:
        return None
    if x is None or model.violation(x) > tolerance:
        return None
    return WarmStart(x=x, objective=model.objective_value(x), seconds=time.perf_counter() - t0)
