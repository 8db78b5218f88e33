"""Unicycle: the exact kinematic unicycle, inputs held over each step (the vehicle drives arcs).

States (in order): x y theta. Inputs (in order): ``speed`` (u1, m/s) and ``turn_rate``
(u2, rad/s). Continuous model

    x' = u1 cos(theta),  y' = u1 sin(theta),  theta' = u2,

with both inputs constant over a step of ``dt`` s and integrated exactly (:func:`arc_step`):
theta(t+1) = theta + dt u2 and, for u2 != 0,

    x(t+1) = x + (u1/u2) (sin theta(t+1) - sin theta),
    y(t+1) = y - (u1/u2) (cos theta(t+1) - cos theta),

a straight step for u2 = 0. Between two samples the vehicle is on that arc. theta is not
wrapped. There is no linearization: the model is not affine, so :class:`UnicycleModel` has no
affine modes (``n_modes == 0``) and its :meth:`~UnicycleModel.step` is the exact arc; an
encoder must restrict itself to exact motions (e.g. a heading lattice of arcs).

Config keys: optional ``bounds`` with optional ``speed`` [lo, hi] (u1) and ``turn_rate``
(|u2|), and the extension key ``lattice_headings`` (integer K >= 1, default
:data:`DEFAULT_LATTICE_HEADINGS`): not part of the dynamics, the number of evenly spaced
headings 2 pi k / K of the arc lattice the MILP encoder searches
(:mod:`encoders.encoding.arc_lattice`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from vehicles.base import (
    AffineMode,
    ModelConfigError,
    VehicleModel,
    check_keys,
    check_mapping,
    integer,
    interval,
    magnitude,
)

STATE_NAMES = ("x", "y", "theta")
INPUT_NAMES = ("speed", "turn_rate")
CONFIG_KEYS = ("model", "initial_state", "bounds", "lattice_headings")
BOUND_KEYS = ("speed", "turn_rate")
DEFAULT_LATTICE_HEADINGS = 16
#: refuse lattices larger than this (the encoding has K (2J + 1) edges per step)
MAX_LATTICE_HEADINGS = 720


def arc_step(x: Sequence[float], u: Sequence[float], dt: float) -> np.ndarray:
    """The exact unicycle step from state ``x`` under inputs ``u`` held for ``dt`` seconds.

    Written with the chord: the displacement is u1 dt sinc(w/2) (cos, sin)(theta + w/2),
    w = u2 dt, sinc(a) = sin(a)/a, equal to the (u1/u2) form of the module docstring and
    well conditioned for small turns.
    """
    x = np.asarray(x, dtype=float)
    w = float(u[1]) * dt
    half = 0.5 * w
    sinc = 1.0 - half * half / 6.0 if abs(half) < 1e-4 else math.sin(half) / half
    chord = float(u[0]) * dt * sinc
    mid = x[2] + half
    return np.array([x[0] + chord * math.cos(mid), x[1] + chord * math.sin(mid), x[2] + w])


def arc_inputs(states: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(u1 (N,), u2 (N,)): the inputs whose arcs (:func:`arc_step`) join consecutive
    ``states`` (N+1, 3) of an exact plan: u2 = (theta(t+1) - theta(t)) / dt and, from the chord
    c = |p(t+1) - p(t)| = u1 dt sinc(u2 dt / 2), u1 = c / (dt sinc) (u1 >= 0: a plan without
    reverse speeds); a speed below 1e-9 m/s is 0 (a turn on the spot)."""
    X = np.asarray(states, dtype=float)
    u2 = np.diff(X[:, 2]) / dt
    chord = np.linalg.norm(np.diff(X[:, :2], axis=0), axis=1)
    u1 = chord / (dt * np.sinc(u2 * dt / (2.0 * math.pi)))  # np.sinc(t) = sin(pi t) / (pi t)
    return np.where(u1 < 1e-9, 0.0, u1), u2


@dataclass(frozen=True, eq=False)
class UnicycleModel(VehicleModel):
    """The exact unicycle as a :class:`~vehicles.base.VehicleModel` without affine modes.

    ``step`` and ``simulate`` integrate the arcs exactly; ``modes`` is empty, so ``is_lti`` is
    False and ``n_modes`` is 0 (code that needs affine dynamics must not use this model).
    """

    modes: tuple[AffineMode, ...] = ()

    def __post_init__(self) -> None:
        # the base class validates names and bounds and needs one affine mode to do so: a
        # placeholder for the validation only, removed afterwards (the model has none)
        n, m = len(self.state_names), len(self.input_names)
        object.__setattr__(self, "modes", (AffineMode(np.eye(n), np.zeros((n, m)), np.zeros(n)),))
        super().__post_init__()
        object.__setattr__(self, "modes", ())

    def mode_of(self, x: Sequence[float]) -> int:
        raise TypeError("the unicycle has no affine modes")

    def step(self, x: Sequence[float], u: Sequence[float]) -> np.ndarray:
        """One exact step (:func:`arc_step`) of ``dt`` seconds."""
        return arc_step(self._vector(x, 3, "x"), self._vector(u, 2, "u"), self.dt)

    def simulate(self, x0: Sequence[float], U: Sequence[Sequence[float]]) -> np.ndarray:
        """States x(0..T) as rows under inputs U (T rows), each held for ``dt``."""
        U = np.asarray(U, dtype=float).reshape(-1, 2)
        X = np.empty((U.shape[0] + 1, 3))
        X[0] = self._vector(x0, 3, "x0")
        for t, u in enumerate(U):
            X[t + 1] = arc_step(X[t], u, self.dt)
        return X

    @property
    def lattice_headings(self) -> int:
        return int(self.extras["lattice_headings"])


def from_config(cfg: Mapping, dt: float) -> UnicycleModel:
    """Build the unicycle from a scenario's ``vehicle`` mapping (see the module docstring)."""
    check_keys(cfg, "", CONFIG_KEYS)
    K = DEFAULT_LATTICE_HEADINGS
    if "lattice_headings" in cfg:
        K = integer(cfg["lattice_headings"], "lattice_headings", 1)
        if K > MAX_LATTICE_HEADINGS:
            raise ModelConfigError("lattice_headings", f"at most {MAX_LATTICE_HEADINGS} headings, got {K}")
    bounds = check_mapping(cfg.get("bounds"), "bounds", allow_none=True)
    check_keys(bounds, "bounds", BOUND_KEYS)
    u_lo = np.full(2, -math.inf)
    u_hi = np.full(2, math.inf)
    if "speed" in bounds:
        u_lo[0], u_hi[0] = interval(bounds["speed"], "bounds.speed")
    if "turn_rate" in bounds:
        w = magnitude(bounds["turn_rate"], "bounds.turn_rate")
        u_lo[1], u_hi[1] = -w, w
    return UnicycleModel(
        name="unicycle", dt=dt, state_names=STATE_NAMES, input_names=INPUT_NAMES,
        position_index=(0, 1),
        state_lower=np.full(3, -math.inf), state_upper=np.full(3, math.inf),
        input_lower=u_lo, input_upper=u_hi,
        extras={"lattice_headings": K},
    )
