"""One LP kept in a HiGHS instance (highspy) and re-solved after bound changes.

``min c.x s.t. lo <= A x <= hi, lb <= x <= ub``: :class:`Lp` passes it to HiGHS once; after
``set_rows`` / ``set_cols`` / ``set_cost`` a solve starts from the last basis (dual simplex
with devex pricing: once a basis is set, the dual steepest-edge weights of HiGHS's default
would be computed afresh, at more cost than the few iterations left). A warm run that ends in
an unclear state, or takes more than :data:`WARM_LP_TIME` s, is repeated from scratch without a
time limit, so the answer does not depend on the start. Used by the task bound's branch and
bound (:mod:`encoders.bounds.block_lp`) and the lattice dive (:mod:`encoders.heuristics.arc_legs`).
"""

from __future__ import annotations

import math
import os
import sys

import highspy
import numpy as np
import scipy.sparse as sp

__all__ = ["Lp", "WARM_LP_TIME"]

#: seconds a warm-started LP may take before it is solved again from scratch: from its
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
        """Change the bounds of the rows ``idx`` (only those that differ are sent)."""
        self._set_bounds(self.row_lo, self.row_hi, self.h.changeRowsBounds, idx, lo, hi)

    def set_cols(self, idx: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> None:
        """Change the bounds of the columns ``idx`` (only those that differ are sent)."""
        self._set_bounds(self.col_lb, self.col_ub, self.h.changeColsBounds, idx, lb, ub)

    def _set_bounds(self, low: np.ndarray, high: np.ndarray, send, idx: np.ndarray, lo: np.ndarray,
                    hi: np.ndarray) -> None:
        """Send HiGHS (``send``: changeRowsBounds or changeColsBounds) the bounds of ``idx`` that
        differ from the ones kept in ``low`` / ``high``, and keep the new ones."""
        if self.inf != math.inf:  # HiGHS's infinity is inf (kHighsInf): nothing to map
            lo = np.where(np.isfinite(lo), lo, -self.inf)
            hi = np.where(np.isfinite(hi), hi, self.inf)
        changed = (low[idx] != lo) | (high[idx] != hi)
        if np.any(changed):
            i = idx[changed].astype(np.int32)
            send(i.size, i, lo[changed], hi[changed])
            self.changes += 1
            low[idx] = lo
            high[idx] = hi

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
