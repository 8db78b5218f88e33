"""MILP with quantised continuous variables -> pure integer program, and back (cvxpy style).

CP-SAT solves integer programs only. When every variable x_j of a :class:`MilpModel` has a
known quantum q_j (``MilpModel.quanta``; integer variables have q_j = 1) the model restricted
to the grid x_j = q_j X_j, X_j integer, is written exactly as an integer program:

* **bounds**: ceil(lb_j / q_j) <= X_j <= floor(ub_j / q_j) (a value within ``tol`` of a grid
  point counts as on it). An infinite bound is replaced by +-``max_bound`` (CP-SAT needs finite
  domains; default 2**40 grid steps, i.e. 1.1e9 m on a 1 mm grid). A fixed variable whose
  value is off its grid, or a box holding no grid point, raises :class:`IntegerizeError`.
* **rows**: lo_i <= sum_j a_ij x_j <= hi_i becomes lo_i <= sum_j c_ij X_j <= hi_i with
  c_ij = a_ij q_j. Let m_i = min_j |c_ij|. Any s > 0 making every s c_ij an integer has
  s m_i = k integral, so the smallest such s is k / m_i for the smallest k with every
  k c_ij / m_i within ``tol`` (relative) of an integer: the lcm of the denominators of the
  ratios c_ij / m_i as fractions (continued fractions, cf. ``Fraction.limit_denominator``),
  if it is at most ``max_denominator``. The row is then, exactly,

      ceil(s lo_i) <= sum_j round(s c_ij) X_j <= floor(s hi_i)

  (valid because the middle is an integer). An equality row whose s lo_i is not an integer
  has no grid solution and raises :class:`IntegerizeError`, as does an equality row with no
  such k (both name the row block).
* **inexact inequality rows** (e.g. a coefficient sqrt(2)) get a conservative inner
  approximation: with S = R_i / m_i, R_i = max(``approx_resolution``, min(sum_j max|X_j|,
  2**52 / sum_j (|c_ij| / m_i) max|X_j|)) (so that the tightening is about one grid step of
  the smallest term, while the activity stays below 2**53), the
  coefficients are c'_ij = round(S c_ij) and, with e_ij = S c_ij - c'_ij and the box
  L <= X <= U,

      ceil(S lo_i - min_box e.X) <= sum_j c'_ij X_j <= floor(S hi_i - max_box e.X),

  where max_box e.X = sum_j max(e_ij L_j, e_ij U_j) (min likewise): every integer point of the
  new row satisfies the original row. Its indices are in ``IntegerModel.approximate_rows``.
* **objective**: c_j q_j, scaled by the smallest s_obj (found as for a row) making it
  integral; if there is none it is kept as floats scaled so that its smallest coefficient is 1
  (CP-SAT then scales it itself, which affects optimality only, never feasibility). The
  original objective is int_objective / s_obj + c0.
* **overflow**: CP-SAT's MIP front end rescales (inexactly) any row whose largest possible
  activity sum_j |c'_ij| max(|L_j|, |U_j|) exceeds 2**53 (``mip_max_activity_exponent``), so
  such a row (big-M rows with huge M) raises :class:`IntegerizeError` naming its block.

The integer model has the same variables in the same order (blocks keep their names), so
``invert(X) = q * round(X)``. Grid caveat: optimality, bounds and infeasibility of the integer
model are those of the model *restricted to the grid*; any grid point it returns is feasible
for the original model (exactly for exact rows, conservatively for approximated ones).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from encoders.milp.model import MilpModel

#: default cap on |X_j| (grid steps) for variables with an infinite bound
MAX_BOUND = 2**40
#: CP-SAT's MIP front end rescales rows whose activity may exceed 2**53
MAX_ACTIVITY = 2.0**53


class IntegerizeError(ValueError):
    """The model cannot be written exactly as an integer program; the message says where."""


@dataclass
class IntegerModel:
    """The integer program of a quantised MILP and the map back (see the module docstring)."""

    model: MilpModel  # pure integer: every variable integer, integral coefficients and bounds
    quanta: np.ndarray  # x = quanta * X
    row_scale: np.ndarray  # s_i: integer row i = s_i * original row i (approximately if approximated)
    objective_scale: float  # integer objective = objective_scale * (c . x)
    objective_offset: float  # c0 of the original model
    approximate_rows: np.ndarray  # indices of the rows replaced by an inner approximation
    capped: np.ndarray  # indices of variables whose infinite bound was replaced by max_bound

    @property
    def exact(self) -> bool:
        """True when every row is exact (no inner approximation)."""
        return self.approximate_rows.size == 0

    def invert(self, X: np.ndarray) -> np.ndarray:
        """The original-units point x = q * round(X) of an integer solution X."""
        return self.quanta * np.round(np.asarray(X, dtype=float))

    def to_integer(self, x: np.ndarray) -> np.ndarray:
        """The nearest grid point of an original-units point (NaN kept), clipped to the bounds."""
        X = np.asarray(x, dtype=float) / self.quanta
        finite = np.isfinite(X)
        out = np.full_like(X, np.nan)
        out[finite] = np.clip(
            np.round(X[finite]), self.model.lower_bounds[finite], self.model.upper_bounds[finite]
        )
        return out

    def objective_to_integer(self, value: float | None) -> float | None:
        """An original-units objective value (e.g. a limit) in the integer model's units."""
        if value is None or not math.isfinite(value):
            return value
        return (value - self.objective_offset) * self.objective_scale

    def objective_to_original(self, value: float | None) -> float | None:
        """An integer-model objective value (or bound) in the original units."""
        if value is None or not math.isfinite(value):
            return value
        return value / self.objective_scale + self.objective_offset


def _block_of(blocks: list[tuple], index: int) -> str:
    """Name of the block (name, start, count-or-shape, ...) holding ``index``."""
    for b in blocks:
        n = b[2] if isinstance(b[2], int) else int(np.prod(b[2]))
        if b[1] <= index < b[1] + n:
            return b[0]
    return "?"


def _near_int(v: np.ndarray, tol: float) -> np.ndarray:
    return np.abs(v - np.round(v)) <= tol * np.maximum(1.0, np.abs(v))


def _ceil(v: np.ndarray, tol: float) -> np.ndarray:
    return np.where(_near_int(v, tol), np.round(v), np.ceil(v))


def _floor(v: np.ndarray, tol: float) -> np.ndarray:
    return np.where(_near_int(v, tol), np.round(v), np.floor(v))


def _denominators(x: np.ndarray, max_denominator: int, tol: float) -> np.ndarray:
    """Per x >= 1, the denominator of its first continued-fraction convergent p/d with
    |x - p/d| <= tol x, or 0 when every such d exceeds ``max_denominator``."""
    out = np.zeros(x.size, dtype=np.int64)
    todo = np.arange(x.size)
    y = x.astype(float).copy()
    h1, h2 = np.ones(x.size), np.zeros(x.size)  # numerators p_{n-1}, p_{n-2}
    k1, k2 = np.zeros(x.size), np.ones(x.size)  # denominators
    while todo.size:
        a = np.floor(y[todo])
        h = a * h1[todo] + h2[todo]
        k = a * k1[todo] + k2[todo]
        close = np.abs(x[todo] - h / k) <= tol * x[todo]
        out[todo[close & (k <= max_denominator)]] = k[close & (k <= max_denominator)].astype(np.int64)
        frac = y[todo] - a
        go = ~close & (k <= max_denominator) & (frac > 0)
        h2[todo], h1[todo] = h1[todo], h
        k2[todo], k1[todo] = k1[todo], k
        with np.errstate(divide="ignore"):
            y[todo] = np.where(frac > 0, 1.0 / np.where(frac > 0, frac, 1.0), 0.0)
        todo = todo[go]
    return out


def smallest_integer_scale(
    coefs: sp.csr_matrix, max_denominator: int = 1000, tol: float = 1e-9
) -> np.ndarray:
    """Per row i, the smallest s_i > 0 with every s_i c_ij within ``tol`` of an integer.

    Any such s_i has s_i m_i = k integral (m_i = min_j |c_ij|), and k must be a multiple of
    the denominator of every ratio |c_ij| / m_i (its first continued-fraction convergent
    within relative ``tol``), so s_i = lcm of those denominators / m_i, kept when
    k <= ``max_denominator``; NaN where there is none, 1 for an empty row.
    """
    coefs = sp.csr_matrix(coefs)
    coefs.sort_indices()
    n_rows = coefs.shape[0]
    lengths = np.diff(coefs.indptr)
    absval = np.abs(coefs.data)
    scale = np.ones(n_rows)
    nonempty = lengths > 0
    if not np.any(nonempty):
        return scale
    row_of = np.repeat(np.arange(n_rows), lengths)
    m = np.full(n_rows, np.inf)
    np.minimum.at(m, row_of, absval)
    ratio = absval / m[row_of]
    den = _denominators(ratio, max_denominator, tol)
    starts = coefs.indptr[:-1][nonempty]
    k = np.zeros(n_rows, dtype=np.int64)
    k[nonempty] = np.lcm.reduceat(np.maximum(den, 1), starts)
    failed = np.zeros(n_rows, dtype=bool)
    failed[row_of[den == 0]] = True
    failed |= (k > max_denominator) | (k <= 0)  # k <= 0: the lcm overflowed int64
    kk = np.where(failed, 1, k)
    bad = ~_near_int(kk[row_of] * ratio, tol)
    failed[row_of[bad]] = True
    scale[nonempty] = np.where(failed[nonempty], np.nan, k[nonempty] / m[nonempty])
    return scale


def integerize(
    model: MilpModel,
    *,
    max_denominator: int = 1000,
    approx_resolution: float = 1000.0,
    max_bound: float = MAX_BOUND,
    max_activity: float = MAX_ACTIVITY,
    tol: float = 1e-9,
) -> IntegerModel:
    """The pure integer program of ``model`` on its quantum grid (module docstring).

    Raises :class:`IntegerizeError` when a variable has no known quantum, a fixed value or a
    box misses the grid, an equality row cannot be made integral, or a row could overflow.
    """
    var_blocks = model.variable_block_names()
    row_blocks = model.row_block_names()
    ints = model.integrality
    q = model.quanta.copy()
    q[ints & ~np.isfinite(q)] = 1.0
    bad = np.flatnonzero(~(np.isfinite(q) & (q > 0)))
    if bad.size:
        raise IntegerizeError(
            f"variable block {_block_of(var_blocks, int(bad[0]))!r} has no known quantum: "
            "CP-SAT cannot solve this model exactly"
        )

    # ------------------------------------------------------------------ bounds
    lb = model.lower_bounds / q
    ub = model.upper_bounds / q
    capped = np.flatnonzero(~np.isfinite(lb) | ~np.isfinite(ub) | (np.abs(lb) > max_bound) | (np.abs(ub) > max_bound))
    with np.errstate(invalid="ignore"):
        L = np.clip(_ceil(lb, tol), -max_bound, max_bound)
        U = np.clip(_floor(ub, tol), -max_bound, max_bound)
    fixed = model.lower_bounds == model.upper_bounds
    with np.errstate(invalid="ignore"):
        off = np.flatnonzero(fixed & ~_near_int(lb, tol))
    if off.size:
        j = int(off[0])
        raise IntegerizeError(
            f"variable block {_block_of(var_blocks, j)!r} fixes a variable to "
            f"{model.lower_bounds[j]:g}, not a multiple of its quantum {q[j]:g}: "
            "CP-SAT cannot solve this model exactly"
        )
    empty = np.flatnonzero(L > U)
    if empty.size:
        j = int(empty[0])
        raise IntegerizeError(
            f"variable block {_block_of(var_blocks, j)!r}: the interval "
            f"[{model.lower_bounds[j]:g}, {model.upper_bounds[j]:g}] holds no multiple of the "
            f"quantum {q[j]:g}"
        )
    absmax = np.maximum(np.abs(L), np.abs(U))

    # -------------------------------------------------------------------- rows
    C = sp.csr_matrix(model.matrix @ sp.diags(q))
    C.sort_indices()
    lo, hi = model.row_lower, model.row_upper
    n_rows = C.shape[0]
    scale = smallest_integer_scale(C, max_denominator, tol)
    exact = np.isfinite(scale)
    equality = lo == hi
    bad = np.flatnonzero(~exact & equality)
    if bad.size:
        raise IntegerizeError(
            f"row block {_block_of(row_blocks, int(bad[0]))!r}: an equality row whose "
            "coefficients times the quanta cannot be scaled to integers; CP-SAT cannot solve "
            "this model exactly"
        )
    lengths = np.diff(C.indptr)
    row_of = np.repeat(np.arange(n_rows), lengths)
    approx = np.flatnonzero(~exact)
    if approx.size:
        m = np.full(n_rows, np.inf)
        np.minimum.at(m, row_of, np.abs(C.data))
        reach = np.bincount(row_of, weights=absmax[C.indices], minlength=n_rows)
        # activity of the scaled row ~ R * w_i; keep it within half the overflow limit
        w = np.bincount(row_of, weights=np.abs(C.data) * absmax[C.indices], minlength=n_rows) / m
        fit = 0.5 * max_activity / np.maximum(w, 1.0)
        res = np.maximum(approx_resolution, np.minimum(reach, fit))
        scale[approx] = res[approx] / m[approx]
    scaled = C.data * scale[row_of]
    new_data = np.round(scaled)
    err = np.where(exact[row_of], 0.0, scaled - new_data)
    e_max = np.bincount(row_of, weights=np.maximum(err * L[C.indices], err * U[C.indices]), minlength=n_rows)
    e_min = np.bincount(row_of, weights=np.minimum(err * L[C.indices], err * U[C.indices]), minlength=n_rows)
    with np.errstate(invalid="ignore"):
        new_lo = _ceil(lo * scale - e_min, tol)
        new_hi = _floor(hi * scale - e_max, tol)
    off = np.flatnonzero(equality & exact & (new_lo > new_hi))
    if off.size:
        i = int(off[0])
        raise IntegerizeError(
            f"row block {_block_of(row_blocks, i)!r}: an equality row's right-hand side "
            f"{lo[i]:g} is off the grid of its variables' quanta: CP-SAT cannot solve this "
            "model exactly"
        )
    activity = np.bincount(row_of, weights=np.abs(new_data) * absmax[C.indices], minlength=n_rows)
    over = np.flatnonzero(activity > max_activity)
    if over.size:
        i = int(over[0])
        raise IntegerizeError(
            f"row block {_block_of(row_blocks, i)!r}: the integer row's activity can reach "
            f"{activity[i]:.3g} > 2**53 (huge big-M or bounds): CP-SAT would rescale it "
            "inexactly"
        )

    # --------------------------------------------------------------- objective
    c = model.objective * q
    nz = np.flatnonzero(c)
    obj_scale = 1.0
    if nz.size:
        s = smallest_integer_scale(sp.csr_matrix(c[nz][None, :]), max_denominator, tol)[0]
        if np.isfinite(s):
            obj_scale = float(s)
            c_int = np.round(c[nz] * s)
        else:
            obj_scale = 1.0 / float(np.min(np.abs(c[nz])))
            c_int = c[nz] * obj_scale
        if float(np.abs(c_int) @ absmax[nz]) > max_activity:
            raise IntegerizeError(
                "the objective's range exceeds 2**53 on the integer grid: CP-SAT would rescale "
                "it inexactly"
            )

    # ------------------------------------------------------------------ build
    out = MilpModel(name=f"{model.name}_int")
    for name, start, shape, _ in var_blocks:
        count = int(np.prod(shape)) if shape else 1
        sl = slice(start, start + count)
        out.add_variables(shape, L[sl].reshape(shape), U[sl].reshape(shape), integer=True, name=name)
    C_new = sp.csr_matrix((new_data, C.indices, C.indptr), shape=C.shape)
    for name, start, count in row_blocks:
        block = C_new[start : start + count]
        width = max(int(np.diff(block.indptr).max(initial=0)), 1)
        cols = np.zeros((count, width), dtype=np.int64)
        vals = np.zeros((count, width))
        blens = np.diff(block.indptr)
        pos = np.arange(block.nnz) - np.repeat(block.indptr[:-1], blens)
        rr = np.repeat(np.arange(count), blens)
        cols[rr, pos] = block.indices
        vals[rr, pos] = block.data
        out.add_rows(cols, vals, new_lo[start : start + count], new_hi[start : start + count], name=name)
    if nz.size:
        out.add_objective(nz, c_int)
    return IntegerModel(
        model=out,
        quanta=q,
        row_scale=scale,
        objective_scale=obj_scale,
        objective_offset=float(model.objective_offset),
        approximate_rows=approx,
        capped=capped,
    )


__all__ = ["IntegerModel", "IntegerizeError", "integerize", "smallest_integer_scale", "MAX_BOUND"]
