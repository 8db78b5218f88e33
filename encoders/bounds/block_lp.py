"""The block LPs of the task bound: HiGHS instances re-solved after a few bound changes.

Every LP of the branch and bound is ``min c.x s.t. lo <= A x <= hi, lb <= x <= ub`` over one
trajectory, and the LP of a child box differs from its parent's in a few bounds.
:class:`~encoders.solvers.highs_lp.Lp` keeps one such LP in a HiGHS instance, so that a
re-solve starts from the last basis.

**Blocks.** When no row couples two groups of columns (``A`` block diagonal after a
permutation; the groups are the connected components of the graph whose edges join the columns
of a row, :func:`column_components`), the LP is the sum of one LP per block: its optimum is the
sum of theirs, and it is infeasible iff one of them is. :class:`BlockLp` solves block by block,
re-solves only the blocks whose bounds changed, and remembers the block LPs already solved by a
digest of their bounds (the same bounds are the same LP, with the same optimum), since a block's
bounds recur in many nodes.

**Warm start.** :meth:`BlockLp.bases` are the bases of the blocks' last solutions and
:meth:`BlockLp.warm` starts the next solve from them (a child box from its parent's). A warm run
that ends in an unclear state, or takes too long, is repeated from scratch without a time
limit (:data:`~encoders.solvers.highs_lp.WARM_LP_TIME`), so the answer does not depend on the
start.
"""

from __future__ import annotations

import collections
import hashlib

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from encoders.solvers.highs_lp import Lp

__all__ = ["BlockLp", "column_components", "MEMO_BYTES"]

#: memory for the memo of block LP solutions (bytes, about: the solutions themselves)
MEMO_BYTES = 64e6


class _Memo:
    """The block LPs solved so far, by block and bounds (a digest of them), least recently used
    dropped first."""

    def __init__(self, count: int, entries: int) -> None:
        self.blocks = [collections.OrderedDict() for _ in range(count)]
        self.entries = entries
        self.hits = 0

    def get(self, b: int, key: bytes):
        got = self.blocks[b].get(key)
        if got is not None:
            self.blocks[b].move_to_end(key)
            self.hits += 1
        return got

    def put(self, b: int, key: bytes, value) -> None:
        memo = self.blocks[b]
        memo[key] = value
        if len(memo) > self.entries:
            memo.popitem(last=False)


class BlockLp:
    """An LP that separates into independent blocks, solved block by block.

    When no row couples two groups of columns (``A`` block diagonal after a permutation), the
    LP min c.x s.t. lo <= A x <= hi, lb <= x <= ub is the sum of one LP per block: its optimum
    is the sum of theirs, and it is infeasible iff one of them is. With axis-aligned pieces the
    hover quadrotor's task relaxation splits into its x, y and z chains: the z block never
    changes (solved once), and an obstacle side, a bound on x or on y, re-solves one block.
    Same interface as :class:`Lp` (``set_rows``, ``set_cols``, ``solve``, ``solves``)."""

    def __init__(self, c, A: sp.csr_matrix, lo, hi, lb, ub):
        self._args = (c, A, lo, hi, lb, ub)  # to rebuild it in another process (pickle)
        c, lo, hi = (np.asarray(v, dtype=float) for v in (c, lo, hi))
        lb, ub = np.asarray(lb, dtype=float), np.asarray(ub, dtype=float)
        count, label = column_components(A)
        A = A.tocsr()
        # a row lies in the block of its columns; a row without any is 0 in [lo, hi]
        row_block = np.full(A.shape[0], -1)
        nz = np.flatnonzero(np.diff(A.indptr))
        row_block[nz] = label[A.indices[A.indptr[nz]]]
        empty = row_block < 0
        self.infeasible = bool(np.any(empty & ((lo > 1e-9) | (hi < -1e-9))))
        self.row_block, self.col_block = row_block, label
        self.local_row = np.full(A.shape[0], -1)
        self.local_col = np.full(A.shape[1], -1)
        self.n = A.shape[1]
        self.cols: list[np.ndarray] = []
        self.blocks: list[Lp] = []
        for b in range(count):
            cols = np.flatnonzero(label == b)
            rows = np.flatnonzero(row_block == b)
            self.local_row[rows] = np.arange(rows.size)
            self.local_col[cols] = np.arange(cols.size)
            self.cols.append(cols)
            self.blocks.append(Lp(c[cols], A[rows][:, cols], lo[rows], hi[rows], lb[cols], ub[cols]))
        self._splits: dict = {}
        self.last: list[tuple | None] = [None] * count
        self.seen = [-1] * count  # each block's change count at its last solve
        # the block LPs solved so far, by their bounds (least recently used dropped first): a
        # block's bounds recur in many nodes (an obstacle side on y leaves the x block as it
        # was in the parent, whose LP was since replaced by others)
        self.memo = _Memo(count, int(MEMO_BYTES / (8 * max(self.n, 1))))
        self.solves = 0

    def __getstate__(self):
        """Pickled as the LP it was built from (HiGHS instances do not pickle): the copy starts
        cold, its own memo empty."""
        return self._args

    def __setstate__(self, args) -> None:
        self.__init__(*args)

    def _split(self, which: np.ndarray, idx: np.ndarray) -> list:
        """[(block, mask of idx in it), ...]; kept per index array (the search sets the same
        position columns again and again)."""
        key = (which is self.row_block, idx.tobytes())
        got = self._splits.get(key)
        if got is None:
            blk = which[idx]
            got = self._splits[key] = [(b, blk == b) for b in np.unique(blk) if b >= 0]
            if len(self._splits) > 64:
                self._splits.pop(next(iter(self._splits)))
        return got

    def set_rows(self, idx: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        idx, lo, hi = np.asarray(idx), np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
        for b, sel in self._split(self.row_block, idx):
            self.blocks[b].set_rows(self.local_row[idx[sel]], lo[sel], hi[sel])

    def set_cols(self, idx: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> None:
        idx, lb, ub = np.asarray(idx), np.asarray(lb, dtype=float), np.asarray(ub, dtype=float)
        for b, sel in self._split(self.col_block, idx):
            self.blocks[b].set_cols(self.local_col[idx[sel]], lb[sel], ub[sel])

    def _solve_block(self, b: int) -> tuple[str, float | None, np.ndarray | None, object]:
        """Block b's LP at its current bounds, (status, objective, x, basis: None unless
        optimal): from the memo when these bounds were seen before (the same LP, so the same
        optimum), else solved by HiGHS and remembered."""
        lp = self.blocks[b]
        key = hashlib.blake2b(b"".join(v.tobytes() for v in (lp.col_lb, lp.col_ub, lp.row_lo, lp.row_hi)),
                              digest_size=16).digest()
        got = self.memo.get(b, key)
        if got is None:
            got = lp.solve()
            got = got + (lp.h.getBasis() if got[0] == "optimal" else None,)
            if got[0] != "error":  # numerical trouble: another basis may do better next time
                self.memo.put(b, key, got)
        return got

    def solve(self) -> tuple[str, float | None, np.ndarray | None]:
        """(status, objective, x) as :meth:`Lp.solve`, over all blocks."""
        self.solves += 1
        if self.infeasible:
            return "infeasible", None, None
        x = np.zeros(self.n)
        total = 0.0
        for b, lp in enumerate(self.blocks):
            if self.last[b] is None or self.seen[b] != lp.changes:
                self.last[b] = self._solve_block(b)
                self.seen[b] = lp.changes
            status, val, xb, _ = self.last[b]
            if status != "optimal":
                return status, None, None
            total += val
            x[self.cols[b]] = xb
        return "optimal", total, x

    def bases(self) -> tuple:
        """The HiGHS bases of the blocks' solutions of the last :meth:`solve` (optimal): the
        start for an LP that differs from it in a few bounds (a child box). They belong to
        this process's HiGHS instances and do not pickle."""
        return tuple(last[3] if last is not None else None for last in self.last)

    def warm(self, bases: tuple) -> None:
        """Start the next solve of each block from its basis in ``bases`` (from :meth:`bases`)."""
        for lp, basis in zip(self.blocks, bases, strict=False):
            if basis is not None:
                lp.h.setBasis(basis)



def column_components(A: sp.csr_matrix) -> tuple[int, np.ndarray]:
    """(count, label per column): the connected components of the columns of ``A``, two
    columns being connected when a row has both."""
    n = A.shape[1]
    pattern = sp.csr_matrix((np.ones(A.nnz), A.indices, A.indptr), shape=A.shape) if sp.isspmatrix_csr(A) \
        else sp.csr_matrix(A != 0, dtype=float)
    return connected_components(sp.csr_matrix(pattern.T @ pattern, shape=(n, n)), directed=False)

