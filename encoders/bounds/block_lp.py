"""The block LPs of the task bound: HiGHS instances re-solved after a few bound changes.

Every LP of the branch and bound is ``min c.x s.t. lo <= A x <= hi, lb <= x <= ub`` over one
trajectory, and the LP of a child box differs from its parent's in a few bounds. :class:`Lp`
keeps one such LP in a HiGHS instance, so that a re-solve starts from the last basis (dual
simplex with devex pricing: once a basis is set, the dual steepest-edge weights of HiGHS's
default would be computed afresh, at more cost than the few iterations left).

**Blocks.** When no row couples two groups of columns (``A`` block diagonal after a
permutation; the groups are the connected components of the graph whose edges join the columns
of a row, :func:`column_components`), the LP is the sum of one LP per block: its optimum is the
sum of theirs, and it is infeasible iff one of them is. :class:`BlockLp` solves block by block,
re-solves only the blocks whose bounds changed, and remembers the block LPs already solved by a
digest of their bounds (the same bounds are the same LP, with the same optimum), since a block's
bounds recur in many nodes.

**Warm start.** :meth:`BlockLp.bases` are the bases of the blocks' last solutions and
:meth:`BlockLp.warm` starts the next solve from them (a child box from its parent's). A warm run
that ends in an unclear state, or takes more than :data:`WARM_LP_TIME` s, is repeated from
scratch without a time limit, so the answer does not depend on the start.
"""

from __future__ import annotations

import collections
import hashlib
import math
import os
import sys

import highspy
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

__all__ = ["Lp", "BlockLp", "column_components", "MEMO_BYTES", "WARM_LP_TIME"]

#: memory for the memo of block LP solutions (bytes, about: the solutions themselves)
MEMO_BYTES = 64e6
#: seconds a warm-started block LP may take before it is solved again from scratch: from its
#: parent's basis with devex pricing HiGHS can, rarely, wander for far longer than a cold
#: solve of the same LP takes (and end in an unknown state), so a warm run gets this much
WARM_LP_TIME = 0.5


_BANNER_SHOWN = False


def _highs():
    """A silent HiGHS instance (highspy). HiGHS prints its banner on the process's standard
    output at the first construction, which would end up in the bench's markdown table: the
    file descriptor is pointed at /dev/null for that one call."""
    global _BANNER_SHOWN
    if _BANNER_SHOWN:
        h = highspy.Highs()
    else:
        sys.stdout.flush()
        saved = os.dup(1)
        try:
            with open(os.devnull, "w") as null:
                os.dup2(null.fileno(), 1)
                h = highspy.Highs()
        finally:
            os.dup2(saved, 1)
            os.close(saved)
        _BANNER_SHOWN = True
    h.setOptionValue("output_flag", False)
    h.setOptionValue("threads", 1)
    # devex pricing: a child box's LP starts from its parent's basis (setBasis), after which
    # the dual steepest-edge weights of the default would be computed afresh, at more cost than
    # the few iterations left
    h.setOptionValue("simplex_dual_edge_weight_strategy", 1)
    return highspy, h


class Lp:
    """min c.x s.t. lo <= A x <= hi, lb <= x <= ub, kept in one HiGHS instance (warm starts)."""

    def __init__(self, c, A: sp.csr_matrix, lo, hi, lb, ub):
        self.highspy, self.h = _highs()
        inf = self.highspy.kHighsInf
        lp = self.highspy.HighsLp()
        lp.num_col_ = A.shape[1]
        lp.num_row_ = A.shape[0]
        lp.col_cost_ = np.asarray(c, dtype=float)
        lp.col_lower_ = np.where(np.isfinite(lb), lb, -inf)
        lp.col_upper_ = np.where(np.isfinite(ub), ub, inf)
        lp.row_lower_ = np.where(np.isfinite(lo), lo, -inf)
        lp.row_upper_ = np.where(np.isfinite(hi), hi, inf)
        csc = A.tocsc()
        lp.a_matrix_.format_ = self.highspy.MatrixFormat.kColwise
        lp.a_matrix_.start_ = csc.indptr.astype(np.int32)
        lp.a_matrix_.index_ = csc.indices.astype(np.int32)
        lp.a_matrix_.value_ = csc.data.astype(float)
        self.h.passModel(lp)
        self.inf = inf
        self.row_lo = np.where(np.isfinite(lo), lo, -inf).astype(float)
        self.row_hi = np.where(np.isfinite(hi), hi, inf).astype(float)
        self.col_lb = np.asarray(lp.col_lower_, dtype=float).copy()
        self.col_ub = np.asarray(lp.col_upper_, dtype=float).copy()
        self.solves = 0
        self.changes = 0  # bound changes so far (a block of a BlockLp is re-solved after one)

    def set_rows(self, idx: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        if self.inf != math.inf:  # HiGHS's infinity is inf (kHighsInf): nothing to map
            lo = np.where(np.isfinite(lo), lo, -self.inf)
            hi = np.where(np.isfinite(hi), hi, self.inf)
        changed = (self.row_lo[idx] != lo) | (self.row_hi[idx] != hi)
        if np.any(changed):
            i = idx[changed].astype(np.int32)
            self.h.changeRowsBounds(i.size, i, lo[changed], hi[changed])
            self.changes += 1
            self.row_lo[idx] = lo
            self.row_hi[idx] = hi

    def set_cols(self, idx: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> None:
        """Change the bounds of the columns ``idx`` (only those that differ are sent)."""
        if self.inf != math.inf:
            lb = np.where(np.isfinite(lb), lb, -self.inf)
            ub = np.where(np.isfinite(ub), ub, self.inf)
        changed = (self.col_lb[idx] != lb) | (self.col_ub[idx] != ub)
        if np.any(changed):
            i = idx[changed].astype(np.int32)
            self.h.changeColsBounds(i.size, i, lb[changed], ub[changed])
            self.changes += 1
            self.col_lb[idx] = lb
            self.col_ub[idx] = ub

    def set_cost(self, c: np.ndarray) -> None:
        idx = np.arange(c.size, dtype=np.int32)
        self.h.changeColsCost(c.size, idx, np.asarray(c, dtype=float))

    def solve(self) -> tuple[str, float | None, np.ndarray | None]:
        """(status, objective, x): ``optimal``, ``infeasible`` or ``error``. A warm-started run
        that ends in any other state (HiGHS reports ``kUnknown`` now and then after many bound
        changes, or cannot tell infeasible from unbounded) or takes more than
        :data:`WARM_LP_TIME` s is repeated from scratch, without a time limit."""
        self.solves += 1
        ms = self.highspy.HighsModelStatus
        for attempt in range(2):
            if attempt:
                self.h.clearSolver()
            # HiGHS's time limit counts the instance's whole run time, hence the offset
            self.h.setOptionValue("time_limit", self.h.getRunTime() + WARM_LP_TIME if not attempt else self.inf)
            self.h.run()
            status = self.h.getModelStatus()
            if status == ms.kOptimal:
                x = np.asarray(self.h.getSolution().col_value)
                return "optimal", float(self.h.getObjectiveValue()), x
            if status == ms.kInfeasible:
                return "infeasible", None, None
        return "error", None, None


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

