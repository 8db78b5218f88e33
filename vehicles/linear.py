"""Linear: a user-given discrete-time LTI model ``x(t+1) = A x(t) + B u(t)``.

States are named ``s0 .. s{n-1}`` and inputs ``u0 .. u{m-1}``; the scenario's
``initial_state`` for this model is a list of n numbers (FORMAT.md).

Config keys:

- ``A``: n×n list of rows of numbers (discrete time, n >= 2);
- ``B``: n×m list of rows (m >= 1);
- ``position``: [ix, iy], two distinct state indices in 0..n-1 (the planar position);
- ``state_bounds`` (optional): n rows, each [lo, hi] or null; a null lo / hi means
  unbounded on that side (``.inf`` works too); a null key means no bounds at all;
- ``input_bounds`` (optional): the same with m rows.

Every shape error names the key and gives the expected and the actual shape.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from typing import Any

import numpy as np

from vehicles.base import AffineMode, ModelConfigError, VehicleModel, check_keys, describe, interval, real

CONFIG_KEYS = ("model", "initial_state", "A", "B", "position", "state_bounds", "input_bounds")


def _matrix(value: Any, key: str, rows: int | None, cols: int | None, what: str) -> np.ndarray:
    """A list of ``rows`` lists of ``cols`` numbers (None: any size, consistent)."""
    if not isinstance(value, (list, tuple)) or not value:
        raise ModelConfigError(key, f"expected {what} as a non-empty list of rows, "
                                    f"got {describe(value)}")
    if rows is not None and len(value) != rows:
        raise ModelConfigError(key, f"expected {what}, got {len(value)} row(s)")
    for i, row in enumerate(value):
        if not isinstance(row, (list, tuple)):
            raise ModelConfigError(f"{key}[{i}]", f"expected a row (list of numbers) of "
                                                  f"{what}, got {describe(row)}")
    lengths = [len(row) for row in value]
    want = cols if cols is not None else lengths[0]
    if want < 1 or any(n != want for n in lengths):
        raise ModelConfigError(key, f"expected {what}, got rows of lengths {lengths}")
    return np.array([[real(v, f"{key}[{i}][{j}]") for j, v in enumerate(row)]
                     for i, row in enumerate(value)])


def _bounds(value: Any, key: str, rows: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.full(rows, -math.inf), np.full(rows, math.inf)
    if value is None:
        return lo, hi
    if not isinstance(value, (list, tuple)) or len(value) != rows:
        got = f"{len(value)} row(s)" if isinstance(value, (list, tuple)) else describe(value)
        raise ModelConfigError(key, f"expected {rows} rows ({what}), each [lo, hi] or null, "
                                    f"got {got}")
    for i, row in enumerate(value):
        lo[i], hi[i] = interval(row, f"{key}[{i}]", allow_null=True)
    return lo, hi


def from_config(cfg: Mapping, dt: float) -> VehicleModel:
    """Build the linear model from a scenario's ``vehicle`` mapping (module docstring)."""
    check_keys(cfg, "", CONFIG_KEYS, required=("A", "B", "position"))
    A_cfg = cfg["A"]
    n = len(A_cfg) if isinstance(A_cfg, (list, tuple)) else None
    A = _matrix(A_cfg, "A", n, n, f"an n×n matrix (n = {n} rows)" if n else "an n×n matrix")
    if n < 2:
        raise ModelConfigError("A", f"needs at least 2 states (x and y), got n = {n}")
    B_cfg = cfg["B"]
    B = _matrix(B_cfg, "B", n, None, f"an n×m matrix with n = {n} rows (as A)")
    m = B.shape[1]

    pos = cfg["position"]
    if (not isinstance(pos, (list, tuple)) or len(pos) != 2 or any(
            isinstance(i, bool) or not isinstance(i, numbers.Integral) for i in pos)):
        raise ModelConfigError("position", f"expected [ix, iy], two state indices, "
                                           f"got {describe(pos)}")
    ix, iy = int(pos[0]), int(pos[1])
    if not (0 <= ix < n and 0 <= iy < n) or ix == iy:
        raise ModelConfigError("position", f"expected two distinct indices in 0..{n - 1}, "
                                           f"got [{ix}, {iy}]")
    s_lo, s_hi = _bounds(cfg.get("state_bounds"), "state_bounds", n, f"n = {n} states")
    u_lo, u_hi = _bounds(cfg.get("input_bounds"), "input_bounds", m, f"m = {m} inputs")
    return VehicleModel(
        name="linear", dt=dt,
        state_names=tuple(f"s{i}" for i in range(n)),
        input_names=tuple(f"u{j}" for j in range(m)),
        position_index=(ix, iy), state_lower=s_lo, state_upper=s_hi,
        input_lower=u_lo, input_upper=u_hi, modes=(AffineMode(A, B, np.zeros(n)),),
    )
