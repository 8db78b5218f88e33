"""A complete hint from a trajectory: every variable of an encoding, binaries included.

A heuristic plan gives the states and inputs only. Fixing them in the full encoding leaves a
near-trivial MILP (the binaries and auxiliaries follow from the trajectory); its solution is a
complete assignment that a solver accepts as a starting incumbent.
"""

from __future__ import annotations

import numpy as np

from encoders.encoding.encoder import Encoding
from encoders.solvers.backends import Backend, SolveSettings

__all__ = ["complete_hint"]


def complete_hint(encoding: Encoding, backend: Backend, states: np.ndarray, inputs: np.ndarray,
                  time_limit: float = 10.0) -> tuple[np.ndarray, float] | None:
    """Every variable of ``encoding`` for the given trajectory (binaries included), and its cost;
    None when the trajectory has no completion (the solve found none within ``time_limit``)."""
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
