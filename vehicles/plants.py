"""Nonlinear plants for closed-loop simulation (the "real" vehicle the plans are flown on).

A plant advances a state under an input held constant (zero-order hold) for ``dt`` seconds:
``plant.step(x, u, dt) -> x_next``, with ``x`` and ``u`` in the planning model's order and
units (``plant.state_names``, ``plant.input_names`` equal the model's).

- :class:`QuadrotorPlant`: the seed paper's Newton-Euler rigid body,

      ξ' = v,   v' = -g e3 + (F/m) R e3,   R' = R Ω^,   Ω' = J^-1 (-Ω × JΩ + u),

  with F = thrust + m g (the model's input is F - m g), u = (torque_x, torque_y, u3), u3 = 0,
  J = diag(Jx, Jy, Jz). The 12-state body (R integrated as a matrix, re-orthonormalized after
  every step) is integrated by classical RK4 with substeps of at most ``max_substep`` s and at
  least ``min_substeps`` per call. ``step`` takes and returns the model's 10 states
  (x y z vx vy vz phi theta p q, angles as Z-Y-X Euler angles of R = Rz(psi) Ry(theta) Rx(phi));
  each call starts from yaw psi = 0 and yaw rate r = 0 (the yaw the model fixes at 0) and
  drops psi, r at the end. :meth:`QuadrotorPlant.step_full` carries all 12 states for
  simulations that want to see the yaw drift.
- :class:`UnicyclePlant`: the exact unicycle x' = u1 cos θ, y' = u1 sin θ, θ' = u2 in closed
  form for constant inputs (no integration error); θ is not wrapped. The plant of both the
  ``car`` (whose planning model is a linearization of it) and the ``unicycle`` (exact).
- :class:`DoubleIntegratorPlant`: the exact point mass at any ``dt``.
- :class:`DiscreteModelPlant`: a discrete model used as its own plant (``linear``); ``dt`` must
  equal the model's step.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from vehicles.base import G
from vehicles.car import INPUT_NAMES as CAR_INPUTS
from vehicles.car import STATE_NAMES as CAR_STATES
from vehicles.double_integrator import INPUT_NAMES as DI_INPUTS
from vehicles.double_integrator import STATE_NAMES as DI_STATES
from vehicles.double_integrator import discrete_matrices as di_matrices
from vehicles.quadrotor import INPUT_NAMES as QUAD_INPUTS
from vehicles.quadrotor import STATE_NAMES as QUAD_STATES

if TYPE_CHECKING:  # pragma: no cover
    from vehicles.base import VehicleModel


@runtime_checkable
class Plant(Protocol):
    """A simulation plant: ``step(x, u, dt)`` holds ``u`` constant for ``dt`` seconds."""

    state_names: tuple[str, ...]
    input_names: tuple[str, ...]

    def step(self, x: Sequence[float], u: Sequence[float], dt: float) -> np.ndarray: ...


def _vector(v: Sequence[float], size: int, name: str) -> np.ndarray:
    arr = np.asarray(v, dtype=float)
    if arr.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {arr.shape}")
    return arr


def _check_dt(dt: float) -> float:
    dt = float(dt)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive finite number of seconds, got {dt}")
    return dt


def rk4(f: Callable[[np.ndarray], np.ndarray], s: np.ndarray, dt: float, n: int) -> np.ndarray:
    """``n`` classical Runge-Kutta steps of ``s' = f(s)`` over a total time ``dt``."""
    h = dt / n
    for _ in range(n):
        k1 = f(s)
        k2 = f(s + 0.5 * h * k1)
        k3 = f(s + 0.5 * h * k2)
        k4 = f(s + h * k3)
        s = s + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return s


def simulate(plant: Plant, x0: Sequence[float], U: Sequence[Sequence[float]],
             dt: float) -> np.ndarray:
    """States x(0..T) as rows, shape (T+1, n), under inputs ``U`` (T rows) each held ``dt``."""
    X = [np.asarray(x0, dtype=float)]
    for u in np.asarray(U, dtype=float).reshape(-1, len(plant.input_names)):
        X.append(plant.step(X[-1], u, dt))
    return np.array(X)


def euler_to_matrix(phi: float, theta: float, psi: float = 0.0) -> np.ndarray:
    """Body-to-earth rotation R = Rz(psi) Ry(theta) Rx(phi) (Z-Y-X Euler angles)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return np.array([
        [cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
        [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
        [-st, ct * sf, ct * cf],
    ])


def matrix_to_euler(R: np.ndarray) -> tuple[float, float, float]:
    """``(phi, theta, psi)`` of R = Rz(psi) Ry(theta) Rx(phi), theta in [-pi/2, pi/2]."""
    theta = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    phi = math.atan2(R[2, 1], R[2, 2])
    psi = math.atan2(R[1, 0], R[0, 0])
    return phi, theta, psi


class QuadrotorPlant:
    """The Newton-Euler quadrotor of the seed paper (see the module docstring)."""

    state_names = QUAD_STATES
    input_names = QUAD_INPUTS
    full_state_names = ("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r")

    def __init__(self, mass: float, inertia: Sequence[float], g: float = G,
                 max_substep: float = 0.01, min_substeps: int = 20) -> None:
        self.mass = float(mass)
        self.inertia = np.array(inertia, dtype=float)
        if self.mass <= 0 or self.inertia.shape != (3,) or np.any(self.inertia <= 0):
            raise ValueError("mass must be > 0 and inertia three positive numbers")
        self.g = float(g)
        self.max_substep = float(max_substep)
        self.min_substeps = int(min_substeps)

    def _derivative(self, s: np.ndarray, F: float, torque: np.ndarray) -> np.ndarray:
        # s = [ξ (3), v (3), R row-major (9), Ω (3)]; written with scalars for speed
        r = s[6:15]
        p, q, w = s[15], s[16], s[17]
        jx, jy, jz = self.inertia
        a = F / self.mass
        return np.array([
            s[3], s[4], s[5],
            a * r[2], a * r[5], a * r[8] - self.g,            # (F/m) R e3 - g e3
            r[1] * w - r[2] * q, r[2] * p - r[0] * w, r[0] * q - r[1] * p,  # R Ω^ (row 1)
            r[4] * w - r[5] * q, r[5] * p - r[3] * w, r[3] * q - r[4] * p,  # row 2
            r[7] * w - r[8] * q, r[8] * p - r[6] * w, r[6] * q - r[7] * p,  # row 3
            ((jy - jz) * q * w + torque[0]) / jx,              # J^-1 (-Ω × JΩ + u)
            ((jz - jx) * w * p + torque[1]) / jy,
            ((jx - jy) * p * q + torque[2]) / jz,
        ])

    def step_full(self, x: Sequence[float], u: Sequence[float], dt: float,
                  u3: float = 0.0) -> np.ndarray:
        """Advance the 12-state body (``full_state_names``) under (thrust, u1, u2) and yaw
        torque ``u3`` held for ``dt`` s."""
        x = _vector(x, 12, "x")
        u = _vector(u, 3, "u")
        dt = _check_dt(dt)
        s = np.concatenate([x[0:6], euler_to_matrix(x[6], x[7], x[8]).ravel(), x[9:12]])
        F = u[0] + self.mass * self.g
        torque = np.array([u[1], u[2], float(u3)])
        n = max(self.min_substeps, math.ceil(dt / self.max_substep))
        s = rk4(lambda z: self._derivative(z, F, torque), s, dt, n)
        U_, _, Vt = np.linalg.svd(s[6:15].reshape(3, 3))  # nearest rotation matrix
        phi, theta, psi = matrix_to_euler(U_ @ Vt)
        return np.concatenate([s[0:6], [phi, theta, psi], s[15:18]])

    def step(self, x: Sequence[float], u: Sequence[float], dt: float) -> np.ndarray:
        """Advance the model's 10 states, starting from psi = r = 0 (module docstring)."""
        x = _vector(x, 10, "x")
        full = np.concatenate([x[0:8], [0.0], x[8:10], [0.0]])
        out = self.step_full(full, u, dt)
        return np.concatenate([out[0:8], out[9:11]])


class UnicyclePlant:
    """The exact unicycle; for constant (u1, u2) over dt, with w = u2 dt,

        x += u1 dt cos(θ + w/2) sinc(w/2),  y += u1 dt sin(θ + w/2) sinc(w/2),  θ += w,

    where sinc(a) = sin(a)/a (1 at a = 0): the arc of a circle, or a segment when u2 = 0.
    """

    state_names = CAR_STATES
    input_names = CAR_INPUTS

    def step(self, x: Sequence[float], u: Sequence[float], dt: float) -> np.ndarray:
        x = _vector(x, 3, "x")
        u = _vector(u, 2, "u")
        dt = _check_dt(dt)
        w = u[1] * dt
        chord = u[0] * dt * np.sinc(w / (2.0 * math.pi))  # np.sinc(t) = sin(pi t)/(pi t)
        mid = x[2] + w / 2.0
        return np.array([x[0] + chord * math.cos(mid), x[1] + chord * math.sin(mid), x[2] + w])


class DoubleIntegratorPlant:
    """The exact point mass (x y vx vy; ax ay) for any ``dt``."""

    state_names = DI_STATES
    input_names = DI_INPUTS

    def step(self, x: Sequence[float], u: Sequence[float], dt: float) -> np.ndarray:
        x = _vector(x, 4, "x")
        u = _vector(u, 2, "u")
        Ad, Bd = di_matrices(_check_dt(dt))
        return Ad @ x + Bd @ u


class DiscreteModelPlant:
    """A discrete-time model used as its own plant; only its own step ``model.dt`` exists."""

    def __init__(self, model: VehicleModel) -> None:
        self.model = model
        self.state_names = model.state_names
        self.input_names = model.input_names

    def step(self, x: Sequence[float], u: Sequence[float], dt: float) -> np.ndarray:
        dt = _check_dt(dt)
        if not math.isclose(dt, self.model.dt, rel_tol=1e-9, abs_tol=0.0):
            raise ValueError(f"the {self.model.name} model is discrete with step "
                             f"{self.model.dt} s; cannot step it by {dt} s")
        return self.model.step(x, u)


def plant_for(model: VehicleModel) -> Plant:
    """The nonlinear plant matching ``model`` (by ``model.name``)."""
    if model.name == "quadrotor":
        return QuadrotorPlant(model.extras["mass"], model.extras["inertia"],
                              g=model.extras.get("g", G))
    if model.name in ("car", "unicycle"):
        return UnicyclePlant()
    if model.name == "double_integrator":
        return DoubleIntegratorPlant()
    return DiscreteModelPlant(model)
