"""Car: the seed paper's unicycle, linearized about several headings (piecewise affine).

States (in order): x y theta. Inputs (in order): ``speed`` (the paper's u1, m/s) and
``turn_rate`` (the paper's u2, rad/s). Nonlinear model (seed paper eq. (car)):

    x' = u1 cos(theta),  y' = u1 sin(theta),  theta' = u2.

Linearization with its affine term about (theta_hat, u1_hat, u2_hat = 0) (paper, III-A.2):

    ẋ ≈ f(x̂, û) + A (x - x̂) + B (u - û) = A x + B u + c,
    A = [[0, 0, -u1_hat sin th], [0, 0, u1_hat cos th], [0, 0, 0]],
    B = [[cos th, 0], [sin th, 0], [0, 1]],
    c = f(x̂, û) - A x̂ - B û = (u1_hat th sin th, -u1_hat th cos th, 0),

exact at theta = theta_hat with u1 = u1_hat (for any u2 = 0 step), discretized exactly by
zero-order hold of the affine system. ``u1_hat`` is the config key ``nominal_speed``.

Modes. With K = ``headings`` the headings are theta_hat_k = 2 pi k / K and mode k covers
theta in [theta_hat_k - pi/K, theta_hat_k + pi/K], so the mode of a state is the heading
closest to its theta (FORMAT.md). theta is not wrapped in a linear model, so by default
k = -K..K (2K + 1 modes) and theta is bounded to [-2 pi - pi/K, 2 pi + pi/K]: any heading
reachable from an initial theta in [-pi, pi] within one turn either way has a mode.

Config keys: ``headings`` (integer K >= 1), ``nominal_speed`` (m/s), optional ``bounds`` with
optional ``speed`` [lo, hi] (u1) and ``turn_rate`` (|u2|), and the extension key
``theta_range`` [lo, hi] (radians, lo < hi): theta is bounded to this range instead, only the
modes whose interval overlaps it are kept, and the outer intervals are clipped to it
(e.g. [-3.1416, 3.1416] with K = 8 keeps the 9 headings -pi..pi).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from vehicles.base import (
    ModelConfigError,
    VehicleModel,
    check_keys,
    check_mapping,
    integer,
    interval,
    magnitude,
    real,
    zoh,
)

STATE_NAMES = ("x", "y", "theta")
INPUT_NAMES = ("speed", "turn_rate")
CONFIG_KEYS = ("model", "initial_state", "headings", "nominal_speed", "bounds", "theta_range")
BOUND_KEYS = ("speed", "turn_rate")
#: refuse theta ranges that would create more modes than this
MAX_MODES = 1000


def continuous_affine(theta_hat: float, speed_hat: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(A, B, c)`` of the unicycle linearized about heading ``theta_hat``, speed
    ``speed_hat``, turn rate 0: ``ẋ ≈ A x + B u + c`` (see the module docstring)."""
    # round-off of sin/cos at multiples of pi/2 (sin(2 pi) = -2.4e-16) snapped to exact 0
    s, co = (0.0 if abs(v) < 1e-15 else v for v in (math.sin(theta_hat), math.cos(theta_hat)))
    A = np.array([[0.0, 0.0, -speed_hat * s],
                  [0.0, 0.0, speed_hat * co],
                  [0.0, 0.0, 0.0]])
    B = np.array([[co, 0.0], [s, 0.0], [0.0, 1.0]])
    c = np.array([speed_hat * theta_hat * s, -speed_hat * theta_hat * co, 0.0])
    return A, B, c


def heading_modes(n_headings: int, theta_range: tuple[float, float] | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(headings, lower, upper)``: the headings 2 pi k / K whose interval
    [heading - pi/K, heading + pi/K] overlaps ``theta_range`` (default
    [-2 pi - pi/K, 2 pi + pi/K], i.e. k = -K..K), with the outer intervals clipped to it."""
    K = n_headings
    width = 2.0 * math.pi / K
    if theta_range is None:
        theta_range = (-2.0 * math.pi - width / 2, 2.0 * math.pi + width / 2)
    lo, hi = theta_range
    tol = 1e-9 * width
    if (hi - lo) / width + 2 > MAX_MODES:
        raise ValueError(f"theta range [{lo}, {hi}] needs about {(hi - lo) / width:.0f} modes "
                         f"(max {MAX_MODES})")
    ks = [k for k in range(math.floor(lo / width) - 2, math.ceil(hi / width) + 3)
          if min((k + 0.5) * width, hi) - max((k - 0.5) * width, lo) > tol]
    headings = np.array([k * width for k in ks])
    bounds = np.array([lo] + [(k + 0.5) * width for k in ks[:-1]] + [hi])
    return headings, bounds[:-1].copy(), bounds[1:].copy()


def from_config(cfg: Mapping, dt: float) -> VehicleModel:
    """Build the car model from a scenario's ``vehicle`` mapping (see module docstring)."""
    check_keys(cfg, "", CONFIG_KEYS, required=("headings", "nominal_speed"))
    K = integer(cfg["headings"], "headings", 1)
    speed_hat = real(cfg["nominal_speed"], "nominal_speed")
    theta_range = None
    if "theta_range" in cfg:
        lo, hi = interval(cfg["theta_range"], "theta_range")
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo >= hi:
            raise ModelConfigError("theta_range", f"expected finite [lo, hi] with lo < hi "
                                                  f"(radians), got [{lo}, {hi}]")
        theta_range = (lo, hi)
    try:
        headings, lower, upper = heading_modes(K, theta_range)
    except ValueError as exc:
        raise ModelConfigError("theta_range", str(exc)) from None

    bounds = check_mapping(cfg.get("bounds"), "bounds", allow_none=True)
    check_keys(bounds, "bounds", BOUND_KEYS)
    u_lo = np.full(2, -math.inf)
    u_hi = np.full(2, math.inf)
    if "speed" in bounds:
        u_lo[0], u_hi[0] = interval(bounds["speed"], "bounds.speed")
    if "turn_rate" in bounds:
        w = magnitude(bounds["turn_rate"], "bounds.turn_rate")
        u_lo[1], u_hi[1] = -w, w

    modes = []
    for th in headings:
        A, B, c = continuous_affine(float(th), speed_hat)
        modes.append(zoh(A, B, dt, c=c))
    return VehicleModel(
        name="car", dt=dt, state_names=STATE_NAMES, input_names=INPUT_NAMES,
        position_index=(0, 1),
        state_lower=np.array([-math.inf, -math.inf, lower[0]]),
        state_upper=np.array([math.inf, math.inf, upper[-1]]),
        input_lower=u_lo, input_upper=u_hi, modes=tuple(modes),
        mode_state=2, mode_lower=lower, mode_upper=upper,
        extras={"headings": tuple(float(h) for h in headings), "n_headings": K,
                "nominal_speed": speed_hat},
    )
