"""Truth value and robustness of an MTL formula on a sampled trajectory (samples t = 0..N).

This is the ground truth the MILP encoder is tested against, so it follows
FORMAT.md's definitions literally, node by node (it does *not* go through NNF).
With ``[a, b]`` the interval in whole steps (``Interval.steps(dt)``) and
``W(t) = {s : t+a <= s <= min(t+b, N)}`` the part of the window that exists:

* ``NAME``        label[t]  (inside the region at t, boundary included)
* ``X p``         p[t+1]; false at t = N
* ``F[a,b] p``    some s in W(t) has p[s]  (false when W(t) is empty)
* ``G[a,b] p``    b finite: t+b <= N and p[s] for all s in [t+a, t+b];
                  b = inf:  p[s] for all s in [t+a, N] (true when t+a > N)
* ``p U[a,b] q``  some s in W(t) has q[s] and p on every sample of [t, s-1]
* ``p R[a,b] q``  ``!(!p U[a,b] !q)``: every s in W(t) has q[s] or p somewhere in [t, s-1]
* ``HorizonEnds(w, k)``  t + w/dt + k > N

Robustness (quantitative semantics; atoms are signed distances in metres, >= 0
inside): ``!`` negates, ``&`` = min, ``|`` = max, ``p -> q`` = max(-p, q), ``X p`` =
p[t+1] (-inf at N), ``F`` = max over W(t) (-inf when empty), ``G`` finite = min over
[t+a, t+b] but -inf when t+b > N, ``G`` inf = min over [t+a, N] (+inf when empty),
``p U q`` = max_{s in W(t)} min(q[s], min_{[t, s-1]} p) (min over nothing = +inf),
``p R q`` = min_{s in W(t)} max(q[s], max_{[t, s-1]} p) (= -U(-p, -q)), constants and
``HorizonEnds`` are +-inf.  By induction, robustness > 0 implies the formula holds and
robustness < 0 implies it does not, when labels = (margins >= 0).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

import numpy as np

from .syntax import (
    Always,
    And,
    Atom,
    Const,
    Eventually,
    Formula,
    HorizonEnds,
    Implies,
    MTLError,
    Next,
    Not,
    Or,
    Release,
    Until,
    atoms,
    whole_steps,
)

__all__ = ["satisfaction", "holds", "robustness"]


# --------------------------------------------------------------------------- input checking


def _traces(
    formula: Formula,
    traces: Mapping[str, object],
    horizon: int | None,
    what: str,
    convert: Callable[[str, np.ndarray], np.ndarray],
) -> tuple[dict[str, np.ndarray], int]:
    """Validated 1-D arrays of the formula's atoms and their common length n = N + 1 (the
    arrays of other names are not read: a formula over a few of many regions reads a few)."""
    if not isinstance(formula, Formula):
        raise MTLError(f"expected a Formula, got {type(formula).__name__} (use parse() on text)")
    needed = atoms(formula)
    arrays: dict[str, np.ndarray] = {}
    lengths: dict[int, str] = {}
    # a formula without atoms reads the number of samples off any trace
    for name in sorted(needed & traces.keys()) or list(traces)[:1]:
        arr = np.asarray(traces[name])
        if arr.ndim != 1:
            raise MTLError(f"{what} of {name!r} must be a 1-D array (one value per sample), got shape {arr.shape}")
        if name in needed:
            arrays[name] = convert(name, arr)
        lengths.setdefault(len(arr), name)
    if len(lengths) > 1:
        detail = ", ".join(f"{name!r} has {n}" for n, name in sorted(lengths.items()))
        raise MTLError(f"all {what} arrays must have the same length (N + 1 samples): {detail}")
    if horizon is not None:
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 0:
            raise MTLError(f"horizon must be an int N >= 0, got {horizon!r}")
        if lengths and next(iter(lengths)) != horizon + 1:
            raise MTLError(f"{what} arrays have {next(iter(lengths))} samples "
                           f"but horizon N = {horizon} needs {horizon + 1}")
        n = int(horizon) + 1
    elif lengths:
        n = next(iter(lengths))
    else:
        raise MTLError(f"no {what} given, so the number of samples is unknown: pass horizon=N")
    if n < 1:
        raise MTLError(f"{what} arrays are empty: need at least one sample")
    missing = sorted(needed - arrays.keys())
    if missing:
        have = ", ".join(sorted(traces)) or "none"
        raise MTLError(f"no {what} for atom(s) {', '.join(missing)} (given: {have})")
    return arrays, n


def _as_bool(name: str, arr: np.ndarray) -> np.ndarray:
    if arr.dtype == bool:
        return arr.astype(bool, copy=True)
    if np.issubdtype(arr.dtype, np.integer) and np.isin(arr, (0, 1)).all():
        return arr.astype(bool)
    raise MTLError(f"labels of {name!r} must be booleans (inside the region at each sample), got dtype {arr.dtype}")


def _as_float(name: str, arr: np.ndarray) -> np.ndarray:
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise MTLError(f"margins of {name!r} must be real numbers (signed distance, m), got dtype {arr.dtype}")
    out = arr.astype(float)
    if np.isnan(out).any():
        raise MTLError(f"margins of {name!r} contain NaN")
    return out


def _windows(n: int, a: int, b: int | None, last: int) -> tuple[np.ndarray, np.ndarray]:
    """[lo, hi] = [t+a, min(t+b, N)] for t = 0..n-1 (empty where lo > hi)."""
    t = np.arange(n)
    return t + a, np.full(n, last) if b is None else np.minimum(t + b, last)


def _count(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Number of True in p[lo..hi] for each pair (0 where lo > hi)."""
    c = np.concatenate([[0], np.cumsum(p, dtype=np.int64)])
    lo_c = np.clip(lo, 0, p.size)
    hi_c = np.clip(hi + 1, 0, p.size)
    return np.where(hi_c > lo_c, c[hi_c] - c[lo_c], 0)


def _window(t: int, a: int, b: int | None, last: int) -> tuple[int, int]:
    """[lo, hi] = [t+a, min(t+b, N)] (empty when lo > hi)."""
    return t + a, last if b is None else min(t + b, last)


# --------------------------------------------------------------------------- Boolean semantics


def satisfaction(
    formula: Formula, labels: Mapping[str, np.ndarray], dt: float, *, horizon: int | None = None
) -> np.ndarray:
    """Truth value of ``formula`` at every sample t = 0..N (bool array of length N + 1).

    ``labels[name][t]`` is True when the position at t is in region ``name``.  All
    arrays must have the same length N + 1; ``horizon=N`` is needed only when no
    labels are given.  Raises MTLError for a missing atom, unequal lengths, or a
    bound that is not a whole number of steps of ``dt``.
    """
    whole_steps(0.0, dt)  # validates dt
    arrays, n = _traces(formula, labels, horizon, "labels", _as_bool)
    return _Boolean(arrays, n, dt).eval(formula).copy()


def holds(formula: Formula, labels: Mapping[str, np.ndarray], dt: float, *, horizon: int | None = None) -> bool:
    """True when ``formula`` holds at t = 0 (``satisfaction(...)[0]``)."""
    return bool(satisfaction(formula, labels, dt, horizon=horizon)[0])


class _Boolean:
    def __init__(self, arrays: dict[str, np.ndarray], n: int, dt: float) -> None:
        self.arrays, self.n, self.last, self.dt = arrays, n, n - 1, dt
        self.memo: dict[int, tuple[Formula, np.ndarray]] = {}

    def eval(self, f: Formula) -> np.ndarray:
        hit = self.memo.get(id(f))
        if hit is None:
            hit = (f, self._eval(f))
            self.memo[id(f)] = hit  # keep f alive so its id stays unique
        return hit[1]

    def _eval(self, f: Formula) -> np.ndarray:
        n, last = self.n, self.last
        if isinstance(f, Const):
            return np.full(n, f.value, dtype=bool)
        if isinstance(f, Atom):
            return self.arrays[f.name]
        if isinstance(f, HorizonEnds):
            return np.arange(n) + f.offset(self.dt) > last
        if isinstance(f, Not):
            return ~self.eval(f.arg)
        if isinstance(f, And):
            return np.logical_and.reduce([self.eval(a) for a in f.args])
        if isinstance(f, Or):
            return np.logical_or.reduce([self.eval(a) for a in f.args])
        if isinstance(f, Implies):
            return ~self.eval(f.left) | self.eval(f.right)
        if isinstance(f, Next):
            p = self.eval(f.arg)
            out = np.zeros(n, dtype=bool)
            out[:-1] = p[1:]
            return out
        if isinstance(f, Eventually):  # some p in [t+a, min(t+b, N)] (prefix sums)
            p = self.eval(f.arg)
            a, b = f.interval.steps(self.dt)
            lo, hi = _windows(n, a, b, last)
            return (lo <= hi) & (_count(p, lo, hi) > 0)
        if isinstance(f, Always):
            p = self.eval(f.arg)
            a, b = f.interval.steps(self.dt)
            lo, hi = _windows(n, a, b, last)
            bad = _count(~p, lo, hi)
            if b is None:
                return bad == 0  # vacuously true once t + a > N
            return (np.arange(n) + b <= last) & (bad == 0)
        if isinstance(f, Until):
            a, b = f.interval.steps(self.dt)
            return self._until(self.eval(f.left), self.eval(f.right), a, b)
        if isinstance(f, Release):
            a, b = f.interval.steps(self.dt)
            return ~self._until(~self.eval(f.left), ~self.eval(f.right), a, b)
        raise MTLError(f"not an MTL formula: {f!r}")

    def _until(self, p: np.ndarray, q: np.ndarray, a: int, b: int | None) -> np.ndarray:
        """Some s in [t+a, min(t+b, N)] with q(s) and p on [t, s-1]: s <= the first sample
        >= t where p fails (prefix sums of q over [t+a, min(hi, that sample)])."""
        n = self.n
        lo, hi = _windows(n, a, b, self.last)
        fails = np.where(~p, np.arange(n), n)
        first_fail = np.minimum.accumulate(fails[::-1])[::-1]
        hi = np.minimum(hi, first_fail)
        return (lo <= hi) & (_count(q, lo, hi) > 0)


# --------------------------------------------------------------------------- robustness


def robustness(
    formula: Formula, margins: Mapping[str, np.ndarray], dt: float, *, horizon: int | None = None
) -> np.ndarray:
    """Robustness of ``formula`` at every sample t = 0..N (float array, may hold +-inf).

    ``margins[name][t]`` is the signed distance (m) of the position at t to region
    ``name``'s boundary, >= 0 inside.  ``rho[t] > 0`` implies the formula holds at t
    and ``rho[t] < 0`` that it does not (labels = margins >= 0).
    """
    whole_steps(0.0, dt)
    arrays, n = _traces(formula, margins, horizon, "margins", _as_float)
    return _Robust(arrays, n, dt).eval(formula).copy()


class _Robust:
    def __init__(self, arrays: dict[str, np.ndarray], n: int, dt: float) -> None:
        self.arrays, self.n, self.last, self.dt = arrays, n, n - 1, dt
        self.memo: dict[int, tuple[Formula, np.ndarray]] = {}

    def eval(self, f: Formula) -> np.ndarray:
        hit = self.memo.get(id(f))
        if hit is None:
            hit = (f, self._eval(f))
            self.memo[id(f)] = hit
        return hit[1]

    def _eval(self, f: Formula) -> np.ndarray:
        n, last, inf = self.n, self.last, math.inf
        if isinstance(f, Const):
            return np.full(n, inf if f.value else -inf)
        if isinstance(f, Atom):
            return self.arrays[f.name]
        if isinstance(f, HorizonEnds):
            return np.where(np.arange(n) + f.offset(self.dt) > last, inf, -inf)
        if isinstance(f, Not):
            return -self.eval(f.arg)
        if isinstance(f, And):
            return np.minimum.reduce([self.eval(a) for a in f.args])
        if isinstance(f, Or):
            return np.maximum.reduce([self.eval(a) for a in f.args])
        if isinstance(f, Implies):
            return np.maximum(-self.eval(f.left), self.eval(f.right))
        if isinstance(f, Next):
            p = self.eval(f.arg)
            out = np.full(n, -inf)
            out[:-1] = p[1:]
            return out
        if isinstance(f, Eventually):
            p = self.eval(f.arg)
            a, b = f.interval.steps(self.dt)
            out = np.full(n, -inf)
            for t in range(n):
                lo, hi = _window(t, a, b, last)
                if lo <= hi:
                    out[t] = p[lo : hi + 1].max()
            return out
        if isinstance(f, Always):
            p = self.eval(f.arg)
            a, b = f.interval.steps(self.dt)
            out = np.full(n, -inf)
            for t in range(n):
                if b is None:
                    out[t] = p[t + a :].min() if t + a <= last else inf
                elif t + b <= last:
                    out[t] = p[t + a : t + b + 1].min()
            return out
        if isinstance(f, Until):
            a, b = f.interval.steps(self.dt)
            return self._until(self.eval(f.left), self.eval(f.right), a, b)
        if isinstance(f, Release):
            a, b = f.interval.steps(self.dt)
            return -self._until(-self.eval(f.left), -self.eval(f.right), a, b)
        raise MTLError(f"not an MTL formula: {f!r}")

    def _until(self, p: np.ndarray, q: np.ndarray, a: int, b: int | None) -> np.ndarray:
        """max over s in W(t) of min(q[s], min(p[t..s-1]))."""
        out = np.full(self.n, -math.inf)
        for t in range(self.n):
            lo, hi = _window(t, a, b, self.last)
            best, prefix = -math.inf, math.inf  # prefix = min of p over [t, s-1]
            for s in range(t, hi + 1):
                if s >= lo:
                    best = max(best, min(q[s], prefix))
                prefix = min(prefix, p[s])
            out[t] = best
        return out
