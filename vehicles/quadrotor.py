"""Quadrotor: the seed paper's hover linearization (yaw fixed at 0), exact ZOH at dt.

States (in order): x y z vx vy vz phi theta p q  (earth-frame position and velocity, roll,
pitch, body roll and pitch rates). Inputs (in order):

- ``thrust``   = F - m g, total lift minus the hover lift (N); the paper's F shifted so that
  hover is u = 0 (FORMAT.md: "inputs F - m g, u1, u2");
- ``torque_x`` = the paper's u1, torque about the body x axis (roll, N m);
- ``torque_y`` = the paper's u2, torque about the body y axis (pitch, N m).

Continuous model (seed paper Section III-A.1, linearized Newton-Euler about hover with
R = Rz(psi) Ry(theta) Rx(phi), psi = 0, g = 9.81):

    d/dt (x, y, z) = (vx, vy, vz)
    d/dt vx = g theta          (R e3 ≈ (theta, -phi, 1) for small angles)
    d/dt vy = -g phi
    d/dt vz = (F - m g) / m
    d/dt phi = p,  d/dt theta = q
    d/dt p = u1 / Jx,  d/dt q = u2 / Jy

discretized exactly by zero-order hold (:func:`vehicles.base.zoh`).

Config keys (the ``vehicle`` mapping): ``mass`` (kg, > 0), ``inertia`` [Jx, Jy, Jz]
(kg m^2, > 0; Jz is used by the nonlinear plant only), optional ``bounds`` with optional
``z`` [lo, hi], ``velocity`` (|vx|, |vy|, |vz|), ``angle`` (|phi|, |theta|), ``angular_rate``
(|p|, |q|), ``thrust`` (|F - m g|), ``torque`` (|u1|, |u2|). A missing bound is no bound.
Extension: ``velocity``, ``angle``, ``angular_rate`` and ``torque`` also accept a list with
one magnitude per component. x and y are not bounded here (the workspace polygon bounds them).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from vehicles.base import (
    G,
    ModelConfigError,
    VehicleModel,
    check_keys,
    check_mapping,
    describe,
    interval,
    magnitude,
    magnitudes,
    positive,
    zoh,
)

STATE_NAMES = ("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "p", "q")
INPUT_NAMES = ("thrust", "torque_x", "torque_y")
CONFIG_KEYS = ("model", "initial_state", "mass", "inertia", "bounds")
BOUND_KEYS = ("z", "velocity", "angle", "angular_rate", "thrust", "torque")


def continuous_matrices(mass: float, inertia: tuple[float, float, float],
                        g: float = G) -> tuple[np.ndarray, np.ndarray]:
    """The paper's continuous-time hover linearization ``ẋ = A x + B u`` (10 states, 3 inputs)."""
    jx, jy = float(inertia[0]), float(inertia[1])
    A = np.zeros((10, 10))
    A[0:3, 3:6] = np.eye(3)  # position' = velocity
    A[3, 7] = g              # vx' = g theta
    A[4, 6] = -g             # vy' = -g phi
    A[6, 8] = 1.0            # phi' = p
    A[7, 9] = 1.0            # theta' = q
    B = np.zeros((10, 3))
    B[5, 0] = 1.0 / mass     # vz' = (F - m g) / m
    B[8, 1] = 1.0 / jx       # p' = u1 / Jx
    B[9, 2] = 1.0 / jy       # q' = u2 / Jy
    return A, B


def from_config(cfg: Mapping, dt: float) -> VehicleModel:
    """Build the quadrotor model from a scenario's ``vehicle`` mapping (see module docstring)."""
    check_keys(cfg, "", CONFIG_KEYS, required=("mass", "inertia"))
    mass = positive(cfg["mass"], "mass")
    inertia_cfg = cfg["inertia"]
    if not isinstance(inertia_cfg, (list, tuple)) or len(inertia_cfg) != 3:
        raise ModelConfigError("inertia", f"expected [Jx, Jy, Jz] (3 numbers), "
                                          f"got {describe(inertia_cfg)}")
    inertia = tuple(positive(v, f"inertia[{i}]") for i, v in enumerate(inertia_cfg))

    bounds = check_mapping(cfg.get("bounds"), "bounds", allow_none=True)
    check_keys(bounds, "bounds", BOUND_KEYS)
    inf = math.inf
    s_lo = np.full(10, -inf)
    s_hi = np.full(10, inf)
    u_lo = np.full(3, -inf)
    u_hi = np.full(3, inf)
    if "z" in bounds:
        s_lo[2], s_hi[2] = interval(bounds["z"], "bounds.z")
    for key, idx, what in (("velocity", [3, 4, 5], "vx, vy, vz"),
                           ("angle", [6, 7], "phi, theta"),
                           ("angular_rate", [8, 9], "p, q")):
        if key in bounds:
            mags = magnitudes(bounds[key], f"bounds.{key}", len(idx), what)
            s_lo[idx], s_hi[idx] = -mags, mags
    if "thrust" in bounds:
        t = magnitude(bounds["thrust"], "bounds.thrust")
        u_lo[0], u_hi[0] = -t, t
    if "torque" in bounds:
        mags = magnitudes(bounds["torque"], "bounds.torque", 2, "u1, u2")
        u_lo[1:], u_hi[1:] = -mags, mags

    A, B = continuous_matrices(mass, inertia)
    return VehicleModel(
        name="quadrotor", dt=dt, state_names=STATE_NAMES, input_names=INPUT_NAMES,
        position_index=(0, 1), state_lower=s_lo, state_upper=s_hi,
        input_lower=u_lo, input_upper=u_hi, modes=(zoh(A, B, dt),),
        extras={"mass": mass, "inertia": inertia, "g": G, "hover_thrust": mass * G},
    )
