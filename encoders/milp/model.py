"""A mixed-integer linear program in sparse array form, built block by block.

The model is

    minimise    c^T x + c0
    subject to  lo <= A x <= hi          (rows)
                lb <= x <= ub            (columns)
                x_j integer for j in J

and is assembled with array-level calls only: a block of variables is one call returning an
index array of any shape, and a block of rows is one call taking a (R, K) array of column
indices and a (R, K) array of coefficients (row r is sum_k coefs[r, k] * x[cols[r, k]]).
Nothing here knows about formulas, regions or vehicles; the encoder writes into it and the
backends read from it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

INF = float("inf")


def _flat_like(values: float | np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Values given as a scalar or as an array of any shape with the right size, flattened."""
    arr = np.asarray(values, dtype=float)
    return np.broadcast_to(arr, shape) if arr.ndim == 0 else arr.reshape(shape)


@dataclass
class _VarBlock:
    name: str
    start: int
    shape: tuple[int, ...]
    integer: bool


@dataclass
class _RowBlock:
    name: str
    start: int
    count: int


@dataclass
class MilpModel:
    """A MILP under construction; see the module docstring for the form."""

    name: str = "model"
    _lb: list[np.ndarray] = field(default_factory=list)
    _ub: list[np.ndarray] = field(default_factory=list)
    _int: list[np.ndarray] = field(default_factory=list)
    _quantum: list[np.ndarray] = field(default_factory=list)
    _var_blocks: list[_VarBlock] = field(default_factory=list)
    _n_vars: int = 0
    _rows: list[np.ndarray] = field(default_factory=list)
    _cols: list[np.ndarray] = field(default_factory=list)
    _vals: list[np.ndarray] = field(default_factory=list)
    _row_lo: list[np.ndarray] = field(default_factory=list)
    _row_hi: list[np.ndarray] = field(default_factory=list)
    _row_blocks: list[_RowBlock] = field(default_factory=list)
    _n_rows: int = 0
    _obj_cols: list[np.ndarray] = field(default_factory=list)
    _obj_vals: list[np.ndarray] = field(default_factory=list)
    objective_offset: float = 0.0
    _cache: dict = field(default_factory=dict)

    # ---------------------------------------------------------------- variables
    def add_variables(
        self,
        shape: int | tuple[int, ...],
        lb: float | np.ndarray = 0.0,
        ub: float | np.ndarray = INF,
        integer: bool = False,
        name: str = "x",
        quantum: float | np.ndarray = np.nan,
    ) -> np.ndarray:
        """Add a block of variables; returns their indices as an int array of ``shape``.

        ``quantum``: for a continuous variable, a step q such that the model stays exact when
        the variable is restricted to integer multiples of q (NaN: not known). Integer
        variables have quantum 1. Integer-only backends (CP-SAT) use it; others ignore it.
        """
        shape = (shape,) if isinstance(shape, int) else tuple(shape)
        n = int(np.prod(shape)) if shape else 1
        lb_arr = np.broadcast_to(np.asarray(lb, dtype=float), shape).reshape(-1).copy()
        ub_arr = np.broadcast_to(np.asarray(ub, dtype=float), shape).reshape(-1).copy()
        if np.any(lb_arr > ub_arr + 1e-12):
            raise ValueError(f"variable block {name!r}: a lower bound exceeds its upper bound")
        idx = np.arange(self._n_vars, self._n_vars + n, dtype=np.int64).reshape(shape)
        self._lb.append(lb_arr)
        self._ub.append(ub_arr)
        self._int.append(np.full(n, integer, dtype=bool))
        q = 1.0 if integer else quantum
        self._quantum.append(np.broadcast_to(np.asarray(q, dtype=float), shape).reshape(-1).copy())
        self._var_blocks.append(_VarBlock(name, self._n_vars, shape, integer))
        self._n_vars += n
        self._cache.clear()
        return idx

    def add_binaries(self, shape: int | tuple[int, ...], name: str = "b") -> np.ndarray:
        """Add a block of 0/1 variables."""
        return self.add_variables(shape, 0.0, 1.0, integer=True, name=name)

    # --------------------------------------------------------------------- rows
    def add_rows(
        self,
        cols: np.ndarray,
        coefs: np.ndarray,
        lo: float | np.ndarray = -INF,
        hi: float | np.ndarray = INF,
        name: str = "row",
    ) -> np.ndarray:
        """Add rows ``lo[r] <= sum_k coefs[r, k] * x[cols[r, k]] <= hi[r]``.

        ``cols`` and ``coefs`` are broadcast against each other to shape (R, K); a 1-D pair is
        one term per row. Zero coefficients are dropped; repeated columns in a row are summed.
        Returns the row indices.
        """
        cols = np.asarray(cols, dtype=np.int64)
        coefs = np.asarray(coefs, dtype=float)
        if cols.ndim == 1:
            cols = cols[:, None]
        if coefs.ndim == 1:
            coefs = coefs[:, None]
        cols, coefs = np.broadcast_arrays(cols, coefs)
        n_rows = cols.shape[0]
        if n_rows == 0:
            return np.zeros(0, dtype=np.int64)
        lo_arr = np.broadcast_to(np.asarray(lo, dtype=float), (n_rows,)).copy()
        hi_arr = np.broadcast_to(np.asarray(hi, dtype=float), (n_rows,)).copy()
        if np.any(cols >= self._n_vars) or np.any(cols < 0):
            raise ValueError(f"row block {name!r} refers to a variable that does not exist")
        rows = np.repeat(np.arange(self._n_rows, self._n_rows + n_rows), cols.shape[1])
        flat_vals = coefs.reshape(-1)
        keep = flat_vals != 0.0
        self._rows.append(rows[keep])
        self._cols.append(cols.reshape(-1)[keep])
        self._vals.append(flat_vals[keep])
        self._row_lo.append(lo_arr)
        self._row_hi.append(hi_arr)
        self._row_blocks.append(_RowBlock(name, self._n_rows, n_rows))
        idx = np.arange(self._n_rows, self._n_rows + n_rows, dtype=np.int64)
        self._n_rows += n_rows
        self._cache.clear()
        return idx

    def add_objective(self, cols: np.ndarray, coefs: np.ndarray | float) -> None:
        """Add ``sum coefs * x[cols]`` to the objective (minimised)."""
        cols = np.asarray(cols, dtype=np.int64).reshape(-1)
        coefs = np.broadcast_to(np.asarray(coefs, dtype=float), cols.shape).reshape(-1)
        self._obj_cols.append(cols)
        self._obj_vals.append(coefs.copy())
        self._cache.clear()

    # ------------------------------------------------------------- modification
    def _flat(self, key: str, parts: list[np.ndarray], dtype=float) -> np.ndarray:
        if key not in self._cache:
            arr = np.concatenate(parts) if parts else np.zeros(0, dtype=dtype)
            parts.clear()
            parts.append(arr)
            self._cache[key] = arr
        return self._cache[key]

    def set_bounds(self, idx: np.ndarray, lb: float | np.ndarray, ub: float | np.ndarray) -> None:
        """Overwrite the bounds of existing variables (used to fix values, e.g. in tests)."""
        lbs = self.lower_bounds
        ubs = self.upper_bounds
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        lbs[idx] = _flat_like(lb, idx.shape)
        ubs[idx] = _flat_like(ub, idx.shape)

    def fix(self, idx: np.ndarray, values: np.ndarray | float) -> None:
        """Fix variables to values: lb = ub = value."""
        self.set_bounds(idx, values, values)

    # ----------------------------------------------------------------- queries
    @property
    def num_variables(self) -> int:
        return self._n_vars

    @property
    def num_constraints(self) -> int:
        return self._n_rows

    @property
    def lower_bounds(self) -> np.ndarray:
        return self._flat("lb", self._lb)

    @property
    def upper_bounds(self) -> np.ndarray:
        return self._flat("ub", self._ub)

    @property
    def integrality(self) -> np.ndarray:
        return self._flat("int", self._int, dtype=bool).astype(bool)

    @property
    def quanta(self) -> np.ndarray:
        """Per variable: its quantum (see add_variables), NaN where unknown."""
        return self._flat("quantum", self._quantum)

    def set_quanta(self, idx: np.ndarray, quantum: float | np.ndarray) -> None:
        q = self.quanta
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        q[idx] = _flat_like(quantum, idx.shape)

    @property
    def num_binaries(self) -> int:
        return int(np.count_nonzero(self.integrality))

    @property
    def num_continuous(self) -> int:
        return self._n_vars - self.num_binaries

    @property
    def row_lower(self) -> np.ndarray:
        return self._flat("rlo", self._row_lo)

    @property
    def row_upper(self) -> np.ndarray:
        return self._flat("rhi", self._row_hi)

    @property
    def objective(self) -> np.ndarray:
        """The dense objective vector c."""
        if "c" not in self._cache:
            c = np.zeros(self._n_vars)
            for cols, vals in zip(self._obj_cols, self._obj_vals):
                np.add.at(c, cols, vals)
            self._cache["c"] = c
        return self._cache["c"]

    @property
    def matrix(self) -> sp.csr_matrix:
        """The constraint matrix A as CSR (duplicates summed)."""
        if "A" not in self._cache:
            rows = self._flat("rows", self._rows, dtype=np.int64)
            cols = self._flat("cols", self._cols, dtype=np.int64)
            vals = self._flat("vals", self._vals)
            a = sp.coo_matrix((vals, (rows, cols)), shape=(self._n_rows, self._n_vars)).tocsr()
            a.sum_duplicates()
            a.eliminate_zeros()
            self._cache["A"] = a
        return self._cache["A"]

    def objective_value(self, x: np.ndarray) -> float:
        return float(self.objective @ x + self.objective_offset)

    def violation(self, x: np.ndarray) -> float:
        """Largest violation of any row, bound or integrality by the point x."""
        ax = self.matrix @ x
        worst = max(
            float(np.max(self.row_lower - ax, initial=0.0)),
            float(np.max(ax - self.row_upper, initial=0.0)),
            float(np.max(self.lower_bounds - x, initial=0.0)),
            float(np.max(x - self.upper_bounds, initial=0.0)),
        )
        ints = self.integrality
        if np.any(ints):
            worst = max(worst, float(np.max(np.abs(x[ints] - np.round(x[ints])))))
        return worst

    def row_block_names(self) -> list[tuple[str, int, int]]:
        """(name, first row, count) of every row block, for diagnostics."""
        return [(b.name, b.start, b.count) for b in self._row_blocks]

    def variable_block_names(self) -> list[tuple[str, int, tuple[int, ...], bool]]:
        return [(b.name, b.start, b.shape, b.integer) for b in self._var_blocks]

    def summary(self) -> dict[str, int]:
        """Sizes in the plan file's ``model`` form."""
        return {
            "binaries": self.num_binaries,
            "continuous": self.num_continuous,
            "constraints": self.num_constraints,
        }
