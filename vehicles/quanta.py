"""Grids on which a model's discrete dynamics are exact in integers (for integer-only solvers).

If every state and input is restricted to integer multiples of its quantum, x = q_x X and
u = q_u U, the step x(t+1) = A x + B u + c becomes, row r divided by q_x[r],

    X'_r = sum_j A_rj (q_x[j] / q_x[r]) X_j + sum_l B_rl (q_u[l] / q_x[r]) U_l + c_r / q_x[r],

which is an integer equation when all those ratios are integers. For the double integrator
(exact zero-order hold at dt) choose a velocity quantum q_v; then q_a = q_v / dt and
q_x = dt q_v / 2 give  X' = X + 2 V + A_acc  and  V' = V + A_acc.  A `linear` model with integer
A, B and c takes one quantum for every state and input.
"""

from __future__ import annotations

import numpy as np

from vehicles.base import VehicleModel

#: position resolution asked for, metres
POSITION_QUANTUM = 1e-3


def integer_quanta(model: VehicleModel) -> tuple[np.ndarray, np.ndarray] | None:
    """(state quanta, input quanta) on which the model is exact in integers, or None."""
    if model.name == "double_integrator":
        q_v = 2.0 * POSITION_QUANTUM / model.dt
        q_a = q_v / model.dt
        q_x = np.array([POSITION_QUANTUM, POSITION_QUANTUM, q_v, q_v])
        return q_x, np.array([q_a, q_a])
    if model.name == "linear" and model.is_lti:
        mode = model.modes[0]
        q = POSITION_QUANTUM
        integral = lambda a: np.all(np.abs(a - np.round(a)) < 1e-12)  # noqa: E731
        if integral(mode.A) and integral(mode.B) and integral(mode.c / q):
            return np.full(model.n_states, q), np.full(model.n_inputs, q)
    return None
