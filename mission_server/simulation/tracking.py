"""Tracking controller: feedforward of the planned input plus LQR feedback on the state error.

At sample k, with the plan's state x_p(k) and input u_p(k) and the measured state x,

    u = clip( u_p(k) + K_j (x_p(k) - x),  u_min, u_max ),    j = mode_of(x_p(k)),

where K_j is the discrete-time LQR gain of the model's affine mode j,

    P_j = A_j' P_j A_j - A_j' P_j B_j (R + B_j' P_j B_j)^-1 B_j' P_j A_j + Q   (DARE),
    K_j = (R + B_j' P_j B_j)^-1 B_j' P_j A_j.

The affine term c_j drops out of the error dynamics: e = x - x_p obeys
e(k+1) = A_j e(k) + B_j (u - u_p) = (A_j - B_j K_j) e(k) as long as no input is clipped, so
on the planning model itself with no disturbance e stays 0 and u = u_p exactly. For the car
(one mode per linearization heading) the mode is the one of the *planned* state, the
linearization the plan itself was made with.

Weights (Bryson's rule: each entry is 1 / (acceptable magnitude)^2):

* Q: planar and vertical position states (x, y, z) get ``1 / position_tolerance^2`` with
  ``position_tolerance`` = 0.1 m by default, the margin the closed loop plans with (the
  encoder's ``inset`` / ``clearance``), so the position error is what the gain fights hardest;
  every other state gets ``1 / s^2`` with s half the width of its bound box when it is finite
  (velocity, angles, angular rates, the car's heading range), else 1.
* R: ``1 / r^2`` with r half the width of the input's bound box when finite (thrust, torques,
  accelerations, speed, turn rate), else 1.

The exact unicycle has no affine modes: its gain is the LQR gain of the exact step's
linearization about the planned state and input, (A, B) = the Jacobians of
:func:`vehicles.unicycle.arc_step` (central differences), with the planned speed raised to at
least ``UNICYCLE_NOMINAL_SPEED`` (at zero speed, a turn on the spot, the sideways error cannot
be steered within the step and the pair is not stabilizable).

A mode whose (A, B) is not stabilizable (the DARE has no stabilizing solution; only possible
for a user's ``linear`` model) gets K = 0, i.e. pure feedforward, and is listed in
``TrackingController.unstabilizable``.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from vehicles.base import VehicleModel
from vehicles.unicycle import arc_step

__all__ = ["TrackingController", "bryson_weights", "lqr_gain"]

#: state names treated as positions (weighted by the position tolerance)
POSITION_STATES = ("x", "y", "z")
#: m/s: the least speed the unicycle's linearization is taken at (module docstring)
UNICYCLE_NOMINAL_SPEED = 1.0


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The discrete LQR gain K (m x n) of x+ = A x + B u with stage cost x'Qx + u'Ru.

    Raises ``np.linalg.LinAlgError`` (or ValueError) when the DARE has no stabilizing solution.
    """
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    S = R + B.T @ P @ B
    K = np.linalg.solve(S, B.T @ P @ A)
    if not np.all(np.isfinite(K)):
        raise np.linalg.LinAlgError("the LQR gain is not finite")
    rho = max(abs(np.linalg.eigvals(A - B @ K)))
    if rho >= 1.0:
        raise np.linalg.LinAlgError(f"the closed loop is not stable (spectral radius {rho:.4g})")
    return K


def _half_width(lo: float, hi: float) -> float | None:
    if math.isfinite(lo) and math.isfinite(hi) and hi > lo:
        return 0.5 * (hi - lo)
    return None


def bryson_weights(model: VehicleModel, position_tolerance: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """(Q, R) by Bryson's rule, as in the module docstring."""
    if not (position_tolerance > 0 and math.isfinite(position_tolerance)):
        raise ValueError(f"position_tolerance must be a positive number of metres, got {position_tolerance!r}")
    ix, iy = model.position_index
    q = np.ones(model.n_states)
    for i, name in enumerate(model.state_names):
        if i in (ix, iy) or name in POSITION_STATES:
            q[i] = 1.0 / position_tolerance**2
        else:
            s = _half_width(model.state_lower[i], model.state_upper[i])
            q[i] = 1.0 if s is None else 1.0 / s**2
    r = np.ones(model.n_inputs)
    for j in range(model.n_inputs):
        s = _half_width(model.input_lower[j], model.input_upper[j])
        r[j] = 1.0 if s is None else 1.0 / s**2
    return np.diag(q), np.diag(r)


class TrackingController:
    """u = clip(u_plan + K (x_plan - x)) with per-mode LQR gains (see the module docstring).

    ``Q``, ``R`` default to :func:`bryson_weights`. ``gains[j]`` is the gain of mode j.
    """

    def __init__(
        self,
        model: VehicleModel,
        Q: np.ndarray | None = None,
        R: np.ndarray | None = None,
        position_tolerance: float = 0.1,
    ) -> None:
        self.model = model
        Qd, Rd = bryson_weights(model, position_tolerance)
        self.Q = Qd if Q is None else np.asarray(Q, dtype=float)
        self.R = Rd if R is None else np.asarray(R, dtype=float)
        n, m = model.n_states, model.n_inputs
        if self.Q.shape != (n, n) or self.R.shape != (m, m):
            raise ValueError(f"Q must be {n}x{n} and R {m}x{m}, got {self.Q.shape} and {self.R.shape}")
        self.unstabilizable: list[int] = []
        gains = []
        for j, mode in enumerate(model.modes):
            try:
                gains.append(lqr_gain(mode.A, mode.B, self.Q, self.R))
            except (np.linalg.LinAlgError, ValueError):
                gains.append(np.zeros((m, n)))
                self.unstabilizable.append(j)
        self.gains: tuple[np.ndarray, ...] = tuple(gains)
        self.lower = np.asarray(model.input_lower, dtype=float)
        self.upper = np.asarray(model.input_upper, dtype=float)

    def gain_for(self, x_plan: np.ndarray, u_plan: np.ndarray | None = None) -> np.ndarray:
        """The gain of the mode of the planned state (the exact unicycle: of its linearization
        about the planned state and input, module docstring)."""
        if not self.model.modes:
            return self._unicycle_gain(np.asarray(x_plan, float), np.zeros(2) if u_plan is None else u_plan)
        return self.gains[self.model.mode_of(x_plan)]

    def _unicycle_gain(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        dt = self.model.dt
        v = max(float(u[0]), min(UNICYCLE_NOMINAL_SPEED, float(self.upper[0])))
        u = np.array([v, float(u[1])])
        h = 1e-6
        A = np.column_stack([(arc_step(x + h * e, u, dt) - arc_step(x - h * e, u, dt)) / (2 * h) for e in np.eye(3)])
        B = np.column_stack([(arc_step(x, u + h * e, dt) - arc_step(x, u - h * e, dt)) / (2 * h) for e in np.eye(2)])
        try:
            return lqr_gain(A, B, self.Q, self.R)
        except (np.linalg.LinAlgError, ValueError):
            return np.zeros((2, 3))

    def control(self, x: np.ndarray, x_plan: np.ndarray, u_plan: np.ndarray) -> np.ndarray:
        """The input to apply at the measured state ``x``, tracking (``x_plan``, ``u_plan``)."""
        x = np.asarray(x, dtype=float)
        x_plan = np.asarray(x_plan, dtype=float)
        u_plan = np.asarray(u_plan, dtype=float)
        if x.shape != (self.model.n_states,) or x_plan.shape != x.shape:
            raise ValueError(f"states must have shape ({self.model.n_states},)")
        if u_plan.shape != (self.model.n_inputs,):
            raise ValueError(f"u_plan must have shape ({self.model.n_inputs},)")
        u = u_plan + self.gain_for(x_plan, u_plan) @ (x_plan - x)
        return np.clip(u, self.lower, self.upper)

    __call__ = control
