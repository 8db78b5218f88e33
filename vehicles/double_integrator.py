"""Double integrator: a planar point mass, exact zero-order hold.

States (in order): x y vx vy. Inputs (in order): ax ay (m/s^2). With the acceleration held
constant over a step of length dt (FORMAT.md):

    x(t+1)  = x + dt vx + dt^2/2 ax,    y(t+1)  = y + dt vy + dt^2/2 ay,
    vx(t+1) = vx + dt ax,               vy(t+1) = vy + dt ay.

Config keys: optional ``bounds`` with optional ``velocity`` (|vx|, |vy|) and ``acceleration``
(|ax|, |ay|); each one magnitude for both axes or (extension) a list [x-axis, y-axis].
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from vehicles.base import AffineMode, VehicleModel, check_keys, check_mapping, magnitudes

STATE_NAMES = ("x", "y", "vx", "vy")
INPUT_NAMES = ("ax", "ay")
CONFIG_KEYS = ("model", "initial_state", "bounds")
BOUND_KEYS = ("velocity", "acceleration")


def discrete_matrices(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Ad, Bd)`` of the exact ZOH discretization at step ``dt`` (module docstring)."""
    Ad = np.eye(4)
    Ad[0, 2] = Ad[1, 3] = dt
    Bd = np.array([[dt * dt / 2, 0.0], [0.0, dt * dt / 2], [dt, 0.0], [0.0, dt]])
    return Ad, Bd


def from_config(cfg: Mapping, dt: float) -> VehicleModel:
    """Build the double integrator from a scenario's ``vehicle`` mapping."""
    check_keys(cfg, "", CONFIG_KEYS)
    bounds = check_mapping(cfg.get("bounds"), "bounds", allow_none=True)
    check_keys(bounds, "bounds", BOUND_KEYS)
    s_lo, s_hi = np.full(4, -math.inf), np.full(4, math.inf)
    u_lo, u_hi = np.full(2, -math.inf), np.full(2, math.inf)
    if "velocity" in bounds:
        v = magnitudes(bounds["velocity"], "bounds.velocity", 2, "vx, vy")
        s_lo[2:], s_hi[2:] = -v, v
    if "acceleration" in bounds:
        a = magnitudes(bounds["acceleration"], "bounds.acceleration", 2, "ax, ay")
        u_lo, u_hi = -a, a
    Ad, Bd = discrete_matrices(dt)
    return VehicleModel(
        name="double_integrator", dt=dt, state_names=STATE_NAMES, input_names=INPUT_NAMES,
        position_index=(0, 1), state_lower=s_lo, state_upper=s_hi,
        input_lower=u_lo, input_upper=u_hi, modes=(AffineMode(Ad, Bd, np.zeros(4)),),
    )
