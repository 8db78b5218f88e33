"""Vehicle models in the form the MILP encoder needs: names, bounds, affine modes.

A model is a discrete-time piecewise-affine system

    x(t+1) = A_k x(t) + B_k u(t) + c_k,   k = mode_of(x(t)),

with box bounds ``state_lower <= x <= state_upper`` and ``input_lower <= u <= input_upper``
(``-inf`` / ``inf`` where a side is unbounded). A linear time-invariant model has exactly one
mode. A model with several modes selects them by one state, ``x[mode_state]``: mode k drives
the step when ``mode_lower[k] <= x[mode_state] <= mode_upper[k]``. The intervals are sorted
and tile ``[mode_lower[0], mode_upper[-1]]`` without gaps (``mode_upper[k] == mode_lower[k+1]``);
on a shared end point the lower-numbered mode is chosen, and a value outside the tiled range
is driven by the nearest end mode (the mode whose interval is closest).

This module also holds :func:`zoh`, the exact zero-order-hold discretization of a
continuous-time affine system, and the small validators that the model modules use to turn
a scenario's ``vehicle`` mapping into a model while raising :class:`ModelConfigError` with
the offending key.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np
import scipy.linalg

#: Gravitational acceleration used by every model (m/s^2), as in the seed paper.
G = 9.81


class ModelConfigError(ValueError):
    """A vehicle block of a scenario is invalid.

    ``key`` is the dotted path of the offending entry relative to the ``vehicle`` mapping
    (``"mass"``, ``"bounds.speed"``, ``"A"``; list items as ``"state_bounds[2]"``), and
    ``message`` says what was expected and what was found.
    """

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        self.message = message
        super().__init__(f"{key}: {message}")

    def __reduce__(self):  # keep the two attributes through pickling (multiprocessing)
        return (type(self), (self.key, self.message))


def _frozen_array(value: Any, name: str, ndim: int) -> np.ndarray:
    arr = np.array(value, dtype=float)  # always a copy
    if arr.ndim != ndim:
        raise ValueError(f"{name} must be a {ndim}-d array, got shape {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class AffineMode:
    """One discrete-time affine dynamics ``x(t+1) = A x(t) + B u(t) + c``.

    ``A`` is n×n, ``B`` is n×m, ``c`` has length n. Arrays are stored as read-only copies.
    """

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray

    def __post_init__(self) -> None:
        A = _frozen_array(self.A, "A", 2)
        B = _frozen_array(self.B, "B", 2)
        c = _frozen_array(self.c, "c", 1)
        n = A.shape[0]
        if A.shape != (n, n):
            raise ValueError(f"A must be square, got shape {A.shape}")
        if B.shape[0] != n:
            raise ValueError(f"B must have {n} rows (like A), got shape {B.shape}")
        if c.shape != (n,):
            raise ValueError(f"c must have length {n}, got shape {c.shape}")
        for name, arr in (("A", A), ("B", B), ("c", c)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} has non-finite entries")
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "c", c)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``A x + B u + c``."""
        return self.A @ x + self.B @ u + self.c


def zoh(A: np.ndarray, B: np.ndarray, dt: float, c: np.ndarray | None = None) -> AffineMode:
    """Exact zero-order-hold discretization of ``ẋ = A x + B u + c`` at step ``dt``.

    With u held constant over [0, dt], x(dt) = Ad x(0) + Bd u + cd where

        expm(dt · [[A, B, c], [0, 0, 0]]) = [[Ad, Bd, cd], [0, I, 0], [0, 0, 1]]

    (the augmented matrix treats u and the constant 1 as extra states with zero derivative).
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    n, m = B.shape
    if A.shape != (n, n):
        raise ValueError(f"A must be {n}x{n} (B has {n} rows), got {A.shape}")
    if not (isinstance(dt, numbers.Real) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive finite number, got {dt!r}")
    M = np.zeros((n + m + 1, n + m + 1))
    M[:n, :n] = A
    M[:n, n : n + m] = B
    if c is not None:
        M[:n, -1] = np.asarray(c, dtype=float)
    E = scipy.linalg.expm(M * dt)
    cd = E[:n, -1] if c is not None else np.zeros(n)
    return AffineMode(A=E[:n, :n], B=E[:n, n : n + m], c=cd)


@dataclass(frozen=True, eq=False)
class VehicleModel:
    """A discrete-time (piecewise-)affine vehicle model; see the module docstring.

    ``extras`` holds model parameters (``mass``, ``inertia``, ``headings``, ...), read-only.
    """

    name: str
    dt: float
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    position_index: tuple[int, int]
    state_lower: np.ndarray
    state_upper: np.ndarray
    input_lower: np.ndarray
    input_upper: np.ndarray
    modes: tuple[AffineMode, ...]
    mode_state: int | None = None
    mode_lower: np.ndarray | None = None
    mode_upper: np.ndarray | None = None
    extras: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        if not (isinstance(self.dt, numbers.Real) and math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be a positive finite number, got {self.dt!r}")
        set_("dt", float(self.dt))
        set_("state_names", tuple(self.state_names))
        set_("input_names", tuple(self.input_names))
        n, m = len(self.state_names), len(self.input_names)
        for what, names in (("state", self.state_names), ("input", self.input_names)):
            if len(set(names)) != len(names):
                raise ValueError(f"{what} names must be unique, got {names}")
        pos = tuple(int(i) for i in self.position_index)
        if len(pos) != 2 or pos[0] == pos[1] or not all(0 <= i < n for i in pos):
            raise ValueError(f"position_index must be two distinct state indices, got {pos}")
        set_("position_index", pos)
        for attr, size in (("state_lower", n), ("state_upper", n),
                           ("input_lower", m), ("input_upper", m)):
            arr = _frozen_array(getattr(self, attr), attr, 1)
            if arr.shape != (size,) or np.any(np.isnan(arr)):
                raise ValueError(f"{attr} must be {size} numbers (±inf allowed), got {arr}")
            set_(attr, arr)
        for lo, hi in (("state_lower", "state_upper"), ("input_lower", "input_upper")):
            if np.any(getattr(self, lo) > getattr(self, hi)):
                raise ValueError(f"{lo} exceeds {hi} somewhere")
        modes = tuple(self.modes)
        if not modes:
            raise ValueError("a model needs at least one mode")
        for k, mode in enumerate(modes):
            if mode.A.shape != (n, n) or mode.B.shape != (n, m):
                raise ValueError(
                    f"mode {k}: A must be {n}x{n} and B {n}x{m}, "
                    f"got {mode.A.shape} and {mode.B.shape}")
        set_("modes", modes)
        if len(modes) > 1 or self.mode_state is not None:
            if self.mode_state is None or not 0 <= int(self.mode_state) < n:
                raise ValueError(f"mode_state must be a state index, got {self.mode_state}")
            set_("mode_state", int(self.mode_state))
            lower = _frozen_array(self.mode_lower, "mode_lower", 1)
            upper = _frozen_array(self.mode_upper, "mode_upper", 1)
            if lower.shape != (len(modes),) or upper.shape != (len(modes),):
                raise ValueError("mode_lower and mode_upper need one entry per mode")
            if np.any(lower > upper) or np.any(lower[1:] != upper[:-1]):
                raise ValueError("mode intervals must be sorted and tile a range without gaps")
            set_("mode_lower", lower)
            set_("mode_upper", upper)
        elif self.mode_lower is not None or self.mode_upper is not None:
            raise ValueError("mode_lower/mode_upper need mode_state")
        set_("extras", MappingProxyType(dict(self.extras)))

    # ---- sizes and names -------------------------------------------------------------
    @property
    def n_states(self) -> int:
        return len(self.state_names)

    @property
    def n_inputs(self) -> int:
        return len(self.input_names)

    @property
    def n_modes(self) -> int:
        return len(self.modes)

    @property
    def is_lti(self) -> bool:
        """True when one affine mode drives every step."""
        return len(self.modes) == 1

    def state_index(self, name: str) -> int:
        """Index of the state called ``name``; KeyError listing the names otherwise."""
        try:
            return self.state_names.index(name)
        except ValueError:
            raise KeyError(f"{self.name} has no state {name!r}; states are "
                           f"{', '.join(self.state_names)}") from None

    def input_index(self, name: str) -> int:
        """Index of the input called ``name``; KeyError listing the names otherwise."""
        try:
            return self.input_names.index(name)
        except ValueError:
            raise KeyError(f"{self.name} has no input {name!r}; inputs are "
                           f"{', '.join(self.input_names)}") from None

    def state_dict(self, x: Sequence[float]) -> dict[str, float]:
        """``{state name: value}`` for one state vector."""
        x = self._vector(x, self.n_states, "x")
        return {k: float(v) for k, v in zip(self.state_names, x)}

    def input_dict(self, u: Sequence[float]) -> dict[str, float]:
        """``{input name: value}`` for one input vector."""
        u = self._vector(u, self.n_inputs, "u")
        return {k: float(v) for k, v in zip(self.input_names, u)}

    # ---- dynamics --------------------------------------------------------------------
    def mode_of(self, x: Sequence[float]) -> int:
        """Index of the mode that drives the step from ``x`` (see the module docstring)."""
        if self.mode_state is None:
            return 0
        v = float(np.asarray(x, dtype=float)[self.mode_state])
        if math.isnan(v):
            raise ValueError(f"{self.state_names[self.mode_state]} is NaN")
        inside = np.flatnonzero((self.mode_lower <= v) & (v <= self.mode_upper))
        if inside.size:
            return int(inside[0])
        return 0 if v < self.mode_lower[0] else len(self.modes) - 1

    def step(self, x: Sequence[float], u: Sequence[float]) -> np.ndarray:
        """One discrete step ``A_k x + B_k u + c_k`` with ``k = mode_of(x)``."""
        x = self._vector(x, self.n_states, "x")
        u = self._vector(u, self.n_inputs, "u")
        return self.modes[self.mode_of(x)].step(x, u)

    def simulate(self, x0: Sequence[float], U: Sequence[Sequence[float]]) -> np.ndarray:
        """States x(0..T) as rows, shape (T+1, n), under inputs U of shape (T, m)."""
        x = self._vector(x0, self.n_states, "x0")
        U = np.asarray(U, dtype=float)
        if U.size == 0:
            U = U.reshape(0, self.n_inputs)
        if U.ndim != 2 or U.shape[1] != self.n_inputs:
            raise ValueError(f"U must have shape (T, {self.n_inputs}), got {U.shape}")
        X = np.empty((U.shape[0] + 1, self.n_states))
        X[0] = x
        for t, u in enumerate(U):
            X[t + 1] = self.modes[self.mode_of(X[t])].step(X[t], u)
        return X

    @staticmethod
    def _vector(v: Sequence[float], size: int, name: str) -> np.ndarray:
        arr = np.asarray(v, dtype=float)
        if arr.shape != (size,):
            raise ValueError(f"{name} must have shape ({size},), got {arr.shape}")
        return arr


# ---- validators for the scenario's vehicle mapping ------------------------------------
# Each takes the value and its dotted key, returns the parsed value or raises
# ModelConfigError(key, message) with what was expected and what was found.

def join_key(prefix: str, key: str) -> str:
    """``"bounds" + "speed" -> "bounds.speed"``; an empty prefix gives ``key``."""
    return f"{prefix}.{key}" if prefix else key


def describe(value: Any) -> str:
    """Short description of a config value for error messages."""
    if isinstance(value, (list, tuple)):
        return f"a list of length {len(value)}"
    if isinstance(value, Mapping):
        return "a mapping"
    return f"{type(value).__name__} {value!r}"


def check_mapping(value: Any, key: str, *, allow_none: bool = False) -> Mapping:
    """``value`` must be a mapping (``None`` gives an empty one when ``allow_none``)."""
    if value is None and allow_none:
        return {}
    if not isinstance(value, Mapping):
        raise ModelConfigError(key, f"expected a mapping, got {describe(value)}")
    return value


def check_keys(cfg: Mapping, prefix: str, allowed: Iterable[str],
               required: Iterable[str] = ()) -> None:
    """Every key of ``cfg`` is in ``allowed`` and every ``required`` key is present."""
    allowed = tuple(allowed)
    for k in cfg:
        if k not in allowed:
            raise ModelConfigError(join_key(prefix, str(k)),
                                   f"unknown key; allowed here: {', '.join(allowed)}")
    for k in required:
        if k not in cfg:
            raise ModelConfigError(join_key(prefix, k), "required key is missing")


def real(value: Any, key: str, *, finite: bool = True) -> float:
    """A real number (bool and numeric strings refused); ±inf only when not ``finite``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        hint = ""
        if isinstance(value, str):
            try:
                float(value)
                hint = (" (YAML reads a number like 1e-3 without a decimal point as text;"
                        " write 1.0e-3)")
            except ValueError:
                pass
        raise ModelConfigError(key, f"expected a number, got {describe(value)}{hint}")
    v = float(value)
    if math.isnan(v) or (finite and math.isinf(v)):
        raise ModelConfigError(key, f"expected a finite number, got {v}")
    return v


def positive(value: Any, key: str) -> float:
    """A finite number > 0."""
    v = real(value, key)
    if v <= 0:
        raise ModelConfigError(key, f"must be positive, got {v}")
    return v


def magnitude(value: Any, key: str) -> float:
    """A bound on an absolute value: a number >= 0 (``.inf`` means unbounded)."""
    v = real(value, key, finite=False)
    if v < 0:
        raise ModelConfigError(key, f"is a bound on an absolute value, must be >= 0, got {v}")
    return v


def magnitudes(value: Any, key: str, count: int, what: str) -> np.ndarray:
    """One magnitude for all of ``count`` components, or a list of ``count`` magnitudes."""
    if isinstance(value, (list, tuple)):
        if len(value) != count:
            raise ModelConfigError(
                key, f"expected one number or a list of {count} ({what}), "
                     f"got a list of length {len(value)}")
        return np.array([magnitude(v, f"{key}[{i}]") for i, v in enumerate(value)])
    return np.full(count, magnitude(value, key))


def integer(value: Any, key: str, minimum: int) -> int:
    """An integer >= ``minimum`` (bool and floats refused, 8.0 accepted)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or (
            isinstance(value, float) and not value.is_integer()):
        raise ModelConfigError(key, f"expected an integer, got {describe(value)}")
    v = int(value)
    if v < minimum:
        raise ModelConfigError(key, f"must be >= {minimum}, got {v}")
    return v


def interval(value: Any, key: str, *, allow_null: bool = False) -> tuple[float, float]:
    """``[lo, hi]`` with lo <= hi (±inf allowed). With ``allow_null`` a null entry means
    unbounded on that side and a null ``value`` means unbounded on both."""
    if value is None and allow_null:
        return (-math.inf, math.inf)
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ModelConfigError(key, f"expected [lo, hi], got {describe(value)}")
    out = []
    for side, v, default in (("lo", value[0], -math.inf), ("hi", value[1], math.inf)):
        if v is None and allow_null:
            out.append(default)
        else:
            out.append(real(v, f"{key}[{0 if side == 'lo' else 1}]", finite=False))
    lo, hi = out
    if lo > hi:
        raise ModelConfigError(key, f"lower bound {lo} exceeds upper bound {hi}")
    return lo, hi


def check_dt(dt: Any) -> float:
    """The scenario step: a positive finite number (ValueError otherwise; not a vehicle key)."""
    if isinstance(dt, bool) or not isinstance(dt, numbers.Real) or not (
            math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
    return float(dt)
