"""Task-structure lower bounds: branch and bound on the dwell times of the obstacle-free relaxation.

The big-M MILP's LP relaxation says almost nothing about *when* the tasks are done (root bound
~0 while plans cost ~9 on the double integrator), so the solvers cannot prove a gap. This module
computes a lower bound that *is* valid for the exact MILP, from the task structure alone.

**The relaxation.** Take the top-level conjuncts of the NNF specification that are dwell tasks

    F[a,b] G[c1,c2] R      (R a static region; ``F[a,b] R`` is the case c1 = c2 = 0; an end
                            in R, ``F G R``, is the one-sample task at N)

i.e. "for some start s in [a, b] (steps), the position is in R at the c2 - c1 + 1 consecutive
samples s + c1 .. s + c2", and drop every other conjunct (the obstacles ``G !O``, orderings
``!B U A``, ...). Dropping conjuncts of a conjunction only enlarges the feasible set, and a
non-convex R is replaced by its convex hull, which contains it; what is left is a relaxation of
the planning problem, so its optimum is a lower bound on the MILP's optimum (which plans inside
the same polygons with the solver margins, i.e. on a subset). What remains is *which dwell
starts*: for fixed starts s_i the relaxation is a linear program (dynamics, state and input
bounds, workspace, loop, |u| <= S, cost sum w . S, and H_i p(t) <= k_i on the dwell samples).

**Branch and bound on boxes of starts.** A node fixes a box s_i in [lo_i, hi_i] for every task.
Its LP keeps, for task i with dwell length L_i (samples s .. s + L_i - 1):

* the samples hi_i .. lo_i + L_i - 1 that every start of the box covers: H_i p(t) <= k_i;
* for the other samples t of lo_i .. hi_i + L_i - 1, whose distance to the dwell is at most
  delta(t) = max(t - (lo_i + L_i - 1), hi_i - t) steps: h . p(t) <= k + sum_a |h_a| r_a(delta),
  where r_a(k) is the largest change of the position coordinate a over k steps of any
  trajectory within the state and input bounds (an LP per k, :func:`reach_table`).

Every trajectory whose starts lie in the box satisfies these rows, so the node's LP value is a
lower bound over the box. If the node's LP trajectory already dwells in every R_i with a start
in its box, it is feasible for the relaxation and its value is the box's optimum (a leaf);
otherwise the box of a violated task is split in two (:func:`_branch`: the task farthest from
dwelling, split after the start that comes closest). Best-first order: the smallest open
bound is the global lower bound, and the search stops when it is within ``gap`` of the best
leaf. Boxes of disjoint regions that overlap in time make the LP
infeasible and are pruned. The LPs are small (the trajectory only); a child's LP is re-solved
by HiGHS's dual simplex from its parent's basis (a few bounds differ), with devex pricing
(ws2-quadrotor-phi3: 30.6 -> 9.8 iterations and 0.85 -> 0.47 ms per LP, against a restart
from the last LP solved with the default pricing). Two reformulations make them cheaper without
changing them: |u| of a signed input is u+ + u- (two bounded columns instead of two rows per
step), and when every dwell piece and the workspace have axis-aligned faces (x <= c, y >= c, ...:
the shared scenarios) the dwell rows, the workspace rows and the obstacle sides are bounds of
the position columns, so that a node changes column bounds and the LP keeps only the dynamics
rows (ws1-quadrotor-phi1: 3.7 -> 1.3 ms per LP, 1.6 -> 1.1 s for the bound). The LP then
separates into independent blocks (the quadrotor's x, y and z chains), each its own HiGHS
instance re-solved only when its bounds changed, and the block LPs already solved are kept by
their bounds, since a block's bounds recur in many nodes (:class:`_BlockLp`).

A mirror symmetry of the relaxation (:mod:`encoders.bounds.symmetry`) lets the search keep only
the boxes where a task's dwell comes before its image's, half of them.
With ``workers`` = K > 1 the boxes are expanded (branched, their children's LPs solved) by K
processes: this one and K - 1 workers (:mod:`encoders.bounds.workers`).

The bound covers full-horizon problems (start 0, no window, no reference tail) of LTI models
with at least one dwell task on a static region; :func:`task_relaxation` raises
:class:`NotApplicable` (saying why) otherwise. The piecewise-affine car is not covered.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import heapq
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.sparse as sp

from encoders.mtl.nnf import to_nnf
from encoders.mtl.syntax import Always, And, Atom, Eventually, Formula, Not, Until
from encoders.encoding.problem import PlanningProblem
from encoders.regions import ConvexPiece

__all__ = [
    "TaskBoundSearch",
    "add_cost_cut",
    "NotApplicable",
    "DwellTask",
    "TaskRelaxation",
    "TaskBound",
    "task_relaxation",
    "reach_table",
    "task_bound",
    "trajectory_at_starts",
    "encoding_options",
]

#: LP feasibility tolerance used to accept an LP trajectory as dwelling in a region (metres)
DWELL_TOL = 1e-6
#: the bound reported is lowered by this relative amount (LP round-off); it stays valid
BOUND_SAFETY = 1e-7
#: memory for the memo of block LP solutions (bytes, about: the solutions themselves)
MEMO_BYTES = 64e6
#: with workers > 1, the search starts its worker processes once it has run this long (s). A
#: worker takes about 0.5 s of a core to start; with K processes on K cores it starts on a core
#: the search leaves idle, so only the smallest searches (done in a fraction of a second) are
#: spared it (ws2-quadrotor-phi3 with 1.5 s: 14.4-14.6 s, with 0.25 s: 14.0-14.1 s, before
#: the warm starts from the parent's basis)
PARALLEL_AFTER = 0.25
#: seconds a warm-started block LP may take before it is solved again from scratch. From its
#: parent's basis with devex pricing, HiGHS once took 8.0 s (76 iterations, status unknown) on
#: an LP that its other solves finish in 2-340 iterations, under 0.04 s (the manager's 93-step
#: plan of the ws1 mission: a 3.6 s bound search ran 9.9 s)
WARM_LP_TIME = 0.5
#: seconds this process waits for a worker's expansion when it does not expand boxes itself
EXPAND_WAIT = 0.05
#: relative bound difference within which a process is given a box it solved over the smallest
AFFINITY = 0.02
#: how many entries after the smallest :func:`pick_own` looks at
OWN_SCAN = 8
#: the owner (:func:`pick_own`) of the boxes whose LPs the search's own process solved
HERE = -1
#: LP bases kept for the open boxes whose LPs this process solved (ws2-quadrotor-phi3: 2.2 KB each)
BASES_KEPT = 20_000
#: memory for the open boxes (bytes, about: each keeps its LP trajectory); the search stops
#: with the bound so far (status ``limit``) rather than grow past it
OPEN_BYTES = 1e9


class NotApplicable(ValueError):
    """The task-structure bound does not cover this problem (the message says why)."""


@dataclass(frozen=True)
class DwellTask:
    """``F[a,b] G[c1,c2] R``: the samples s+c1 .. s+c2 are in R for some s in [a, b].

    Stored with the dwell's own first sample: ``first`` .. ``last`` are the possible first
    dwell samples (a + c1 .. b + c1, capped so that the dwell ends by the horizon), ``length``
    the number of dwell samples (c2 - c1 + 1), ``piece`` the convex set used (R itself when
    convex, else its convex hull)."""

    region: str
    length: int
    first: int
    last: int
    piece: ConvexPiece
    formula: Formula
    virtual: bool = False  # the touch of an until's right-hand side, not a task of its own


@dataclass
class TaskRelaxation:
    """The obstacle-free relaxation of a problem: its dwell tasks and what was dropped."""

    problem: PlanningProblem
    tasks: list[DwellTask]
    dropped: list[Formula]
    #: (i, j, g): the first dwell sample of task j is at least g after that of task i
    orders: list[tuple[int, int, int]] = field(default_factory=list)


@dataclass
class TaskBound:
    """Result of :func:`task_bound`.

    ``bound``: a lower bound on the optimum of the exact problem (valid whatever ``status``).
    ``relaxed_objective``: cost of the best trajectory of the relaxation found (None if none),
    with its ``states`` (N+1, n), ``inputs`` (N, m) and dwell ``starts`` (first dwell sample per
    task, in the order of ``tasks``). ``status``: ``optimal`` (bound within the gap of the
    relaxation's best), ``infeasible`` (the relaxation has no solution: neither has the
    problem), ``limit`` (time or node limit). ``nodes``: boxes explored, ``lps``: LPs solved.
    """

    bound: float
    status: str
    relaxed_objective: float | None
    states: np.ndarray | None
    inputs: np.ndarray | None
    starts: list[int] | None
    tasks: list[DwellTask]
    nodes: int
    lps: int
    root_bound: float
    time: float
    dropped: list[str] = field(default_factory=list)

    @property
    def gap(self) -> float | None:
        if self.relaxed_objective is None:
            return None
        diff = max(self.relaxed_objective - self.bound, 0.0)
        return 0.0 if diff <= 1e-12 else diff / max(abs(self.relaxed_objective), 1e-12)


def add_cost_cut(model, bound: float) -> None:
    """Add the row ``c . x + c0 >= bound`` to a :class:`~encoders.milp.model.MilpModel` (valid when
    ``bound`` is a lower bound on its optimum; +inf makes the model infeasible)."""
    c = model.objective
    nz = np.flatnonzero(c)
    if math.isinf(bound) and bound > 0:
        col = np.zeros((1, 1), dtype=np.int64)
        model.add_rows(col, np.zeros((1, 1)), lo=1.0, name="task_bound_infeasible")
        return
    if nz.size == 0 or not math.isfinite(bound):
        return
    model.add_rows(nz[None, :], c[nz][None, :], lo=bound - model.objective_offset, name="task_bound_cut")


# --------------------------------------------------------------------------- the relaxation


def _dwell_of(f: Formula, dt: float, horizon: int) -> tuple[str, int, int, int] | None:
    """(region, dwell length, first, last possible first dwell sample) of a dwell task."""
    if not isinstance(f, Eventually):
        return None
    a, b = f.interval.steps(dt)
    arg = f.arg
    if isinstance(arg, Atom):
        c1 = c2 = 0
        name = arg.name
    elif isinstance(arg, Always) and isinstance(arg.arg, Atom):
        c1, c2 = arg.interval.steps(dt)
        name = arg.arg.name
        if c2 is None:
            # F[a,b] G[c1,inf] R: some s in [a, b] (s <= N) has R at every sample from s + c1
            # to N. When even the latest s leaves sample N in that range, R holds at N: the
            # one-sample task at N (an end at the rally point, "F G RALLY"); otherwise G may
            # hold vacuously (s + c1 > N) and there is no task
            latest = horizon if b is None else min(b, horizon)
            if a > horizon or latest + c1 > horizon:
                return None
            return name, 1, horizon, horizon
    else:
        return None
    last_start = horizon - c2 if b is None else min(b, horizon - c2)
    return name, c2 - c1 + 1, a + c1, last_start + c1


def task_relaxation(problem: PlanningProblem) -> TaskRelaxation:
    """The dwell tasks of ``problem`` (see the module docstring); raises NotApplicable."""
    if problem.start != 0 or problem.end != problem.horizon or problem.tail_positions is not None:
        raise NotApplicable("the task bound covers full-horizon problems only (start 0, no window)")
    if not problem.vehicle.is_lti:
        raise NotApplicable(f"the task bound needs a linear time-invariant model; "
                            f"{problem.vehicle.name} is piecewise affine")
    nnf = to_nnf(problem.spec)
    conjuncts = list(nnf.args) if isinstance(nnf, And) else [nnf]
    tasks: list[DwellTask] = []
    dropped: list[Formula] = []
    untils: list[Until] = []
    for c in conjuncts:
        d = _dwell_of(c, problem.dt, problem.horizon)
        if d is None or problem.regions[d[0]].is_moving:
            if isinstance(c, Until):
                untils.append(c)
            dropped.append(c)
            continue
        name, length, first, last = d
        tasks.append(DwellTask(name, length, max(first, 0), last, _convex(problem.regions[name]), c))
    if not tasks:
        raise NotApplicable("the specification has no top-level dwell task F[a,b] G[c,d] R on a static region")
    orders: list[tuple[int, int, int]] = []
    for u in untils:
        _until_orders(problem, u, tasks, orders)
    return TaskRelaxation(problem, tasks, dropped, orders)


def _convex(region) -> ConvexPiece:
    """The region itself when convex, else its convex hull (which contains it)."""
    if len(region.pieces) == 1:
        return region.pieces[0]
    return ConvexPiece.from_vertices(np.asarray(region.polygon.convex_hull.exterior.coords)[:-1])


def _until_orders(problem: PlanningProblem, u: Until, tasks: list[DwellTask],
                  orders: list[tuple[int, int, int]]) -> None:
    """``(!B1 & ... & !Bk) U[a,b] A`` (A static): some sample tau in [a, b] has A and no B_j
    before tau, so a dwell in B_j starts at tau or later (after tau when B_j and A are
    disjoint). Adds the touch of A as a virtual one-sample task and those orders."""
    if not isinstance(u.right, Atom) or problem.regions[u.right.name].is_moving:
        return
    left = u.left.args if isinstance(u.left, And) else (u.left,)
    avoided = {f.arg.name for f in left if isinstance(f, Not) and isinstance(f.arg, Atom)}
    targets = [j for j, t in enumerate(tasks) if t.region in avoided and not t.virtual]
    if not targets:
        return
    a, b = u.interval.steps(problem.dt)
    last = problem.horizon if b is None else min(b, problem.horizon)
    region = problem.regions[u.right.name]
    tasks.append(DwellTask(u.right.name, 1, a, last, _convex(region), u, virtual=True))
    tau = len(tasks) - 1
    for j in targets:
        other = problem.regions[tasks[j].region]
        g = 0 if (other.is_moving or region.polygon.intersects(other.polygon)) else 1
        orders.append((tau, j, g))


# --------------------------------------------------------------------------- LP plumbing


_BANNER_SHOWN = False


def _highs():
    """A silent HiGHS instance (highspy). HiGHS prints its banner on the process's standard
    output at the first construction, which would end up in the bench's markdown table: the
    file descriptor is pointed at /dev/null for that one call."""
    global _BANNER_SHOWN
    import os  # noqa: PLC0415
    import sys  # noqa: PLC0415

    try:
        import highspy  # noqa: PLC0415 - optional heavy import
    except ImportError:  # pragma: no cover - a dependency of the project
        raise NotApplicable("the task bound needs the highspy package (pip install highspy)") from None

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
    # the dual steepest-edge weights of the default would be computed afresh, at more than the
    # few iterations left cost (ws2-quadrotor-phi3: 0.75 -> 0.47 ms per LP, 8.9 -> 9.8 iterations)
    h.setOptionValue("simplex_dual_edge_weight_strategy", 1)
    return highspy, h


class _Lp:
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
        self.changes = 0  # bound changes so far (a block of a _BlockLp is re-solved after one)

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


class _BlockLp:
    """An LP that separates into independent blocks, solved block by block.

    When no row couples two groups of columns (``A`` block diagonal after a permutation), the
    LP min c.x s.t. lo <= A x <= hi, lb <= x <= ub is the sum of one LP per block: its optimum
    is the sum of theirs, and it is infeasible iff one of them is. With axis-aligned pieces the
    hover quadrotor's task relaxation splits into its x, y and z chains: the z block never
    changes (solved once), and an obstacle side, a bound on x or on y, re-solves one block.
    Same interface as :class:`_Lp` (``set_rows``, ``set_cols``, ``solve``, ``solves``)."""

    def __init__(self, c, A: sp.csr_matrix, lo, hi, lb, ub):
        self._args = (c, A, lo, hi, lb, ub)  # to rebuild it in another process (pickle)
        c, lo, hi = (np.asarray(v, dtype=float) for v in (c, lo, hi))
        lb, ub = np.asarray(lb, dtype=float), np.asarray(ub, dtype=float)
        count, label = _components(A)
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
        self.blocks: list[_Lp] = []
        for b in range(count):
            cols = np.flatnonzero(label == b)
            rows = np.flatnonzero(row_block == b)
            self.local_row[rows] = np.arange(rows.size)
            self.local_col[cols] = np.arange(cols.size)
            self.cols.append(cols)
            self.blocks.append(_Lp(c[cols], A[rows][:, cols], lo[rows], hi[rows], lb[cols], ub[cols]))
        self._splits: dict = {}
        self.last: list[tuple | None] = [None] * count
        self.seen = [-1] * count  # each block's change count at its last solve
        # the block LPs solved so far, by their bounds (least recently used dropped first): a
        # block's bounds recur in many nodes (an obstacle side on y leaves the x block as it
        # was in the parent, whose LP was since replaced by others); ws2-quadrotor-phi3: 38 %
        # of the block LPs, bound 57 -> 42 s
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
        """(status, objective, x) as :meth:`_Lp.solve`, over all blocks."""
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
        for lp, basis in zip(self.blocks, bases):
            if basis is not None:
                lp.h.setBasis(basis)


class _Rows:
    def __init__(self) -> None:
        self.r: list[np.ndarray] = []
        self.c: list[np.ndarray] = []
        self.v: list[np.ndarray] = []
        self.lo: list[np.ndarray] = []
        self.hi: list[np.ndarray] = []
        self.n = 0

    def add(self, cols: np.ndarray, coefs: np.ndarray, lo, hi) -> np.ndarray:
        cols = np.atleast_2d(cols)
        coefs = np.broadcast_to(np.atleast_2d(coefs), cols.shape)
        R = cols.shape[0]
        self.r.append(np.repeat(np.arange(self.n, self.n + R), cols.shape[1]))
        self.c.append(cols.ravel())
        self.v.append(coefs.ravel())
        self.lo.append(np.broadcast_to(np.asarray(lo, dtype=float), (R,)))
        self.hi.append(np.broadcast_to(np.asarray(hi, dtype=float), (R,)))
        idx = np.arange(self.n, self.n + R)
        self.n += R
        return idx

    def matrix(self, n_cols: int):
        r = np.concatenate(self.r)
        c = np.concatenate(self.c)
        v = np.concatenate(self.v)
        keep = v != 0
        A = sp.csr_matrix((v[keep], (r[keep], c[keep])), shape=(self.n, n_cols))
        return A, np.concatenate(self.lo), np.concatenate(self.hi)


def _trajectory_rows(vehicle, N: int, rows: _Rows, x0: np.ndarray | None):
    """Columns and dynamics rows of x(0..N), u(0..N-1); returns (X, U, lb, ub, n_cols)."""
    n, m = vehicle.n_states, vehicle.n_inputs
    mode = vehicle.modes[0]
    X = np.arange((N + 1) * n).reshape(N + 1, n)
    U = (N + 1) * n + np.arange(N * m).reshape(N, m)
    lb = np.concatenate([np.tile(vehicle.state_lower, N + 1), np.tile(vehicle.input_lower, N)])
    ub = np.concatenate([np.tile(vehicle.state_upper, N + 1), np.tile(vehicle.input_upper, N)])
    if x0 is not None:
        lb[X[0]] = ub[X[0]] = x0
    if N > 0:
        cols = np.concatenate([X[1:][:, :, None], np.broadcast_to(X[:-1][:, None, :], (N, n, n)),
                               np.broadcast_to(U[:, None, :], (N, n, m))], axis=2).reshape(N * n, -1)
        coefs = np.broadcast_to(np.concatenate([np.ones((n, 1)), -mode.A, -mode.B], axis=1),
                                (N, n, 1 + n + m)).reshape(N * n, -1)
        rhs = np.tile(mode.c, N)
        rows.add(cols, coefs, rhs, rhs)
    return X, U, lb, ub, (N + 1) * n + N * m


#: reach tables computed in this process, by vehicle data and number of steps (a planner that
#: replans, the bench and the tests ask for the same vehicle again and again)
_REACH_CACHE: dict[tuple, np.ndarray] = {}
_REACH_CACHE_SIZE = 32


def _vehicle_key(vehicle, steps: int) -> tuple:
    mode = vehicle.modes[0]
    arrays = (mode.A, mode.B, mode.c, vehicle.state_lower, vehicle.state_upper,
              vehicle.input_lower, vehicle.input_upper)
    return (steps, tuple(vehicle.position_index)) + tuple(np.asarray(a, dtype=float).tobytes() for a in arrays)


def _displacement_lp(vehicle, steps: int):
    """(X, A, lo, hi, lb, ub): the rows and bounds of a ``steps``-step trajectory from any
    state within the bounds, the positions free but p(0) = 0 (so p(k) is the displacement);
    X (steps+1, n) its state columns."""
    rows = _Rows()
    X, _, lb, ub, n_cols = _trajectory_rows(vehicle, steps, rows, None)
    for a in vehicle.position_index:
        lb[X[:, a]] = -np.inf
        ub[X[:, a]] = np.inf
        lb[X[0, a]] = ub[X[0, a]] = 0.0
    A, lo, hi = rows.matrix(n_cols)
    return X, A, lo, hi, lb, ub


def reach_table(vehicle, steps: int) -> np.ndarray:
    """r[a, k] (a = x, y; k = 0..steps): the largest |p_a(t + k) - p_a(t)| over k-step
    trajectories of ``vehicle`` that keep every sample within the state bounds and every input
    within the input bounds (any start state within the bounds; positions unbounded). inf where
    unbounded.

    One LP per (axis, k, sign): max +-p_a(k) s.t. p_a(0) = 0 on a ``steps``-step trajectory,
    re-solved with a new cost. Only the block of the LP that holds p_a is solved (columns not
    linked to it by a row cannot change its optimum: the hover quadrotor's x chain is a third
    of its state), and when that block is symmetric (x feasible iff -x feasible: bounds and
    rows symmetric about 0) the minimum is minus the maximum, so one sign is enough. Cached per
    vehicle data in the process (read-only copies)."""
    key = _vehicle_key(vehicle, steps)
    if key in _REACH_CACHE:
        return _REACH_CACHE[key].copy()
    r = np.zeros((2, steps + 1))
    if steps == 0:
        return r
    X, A, lo, hi, lb, ub = _displacement_lp(vehicle, steps)
    ix, iy = vehicle.position_index
    _, label = _components(A)
    A = A.tocsr()
    for axis, a in enumerate((ix, iy)):
        cols = np.flatnonzero(label == label[X[0, a]])
        sub = A[:, cols]
        keep = np.flatnonzero(np.diff(sub.tocsr().indptr))  # the rows of this block
        sub = sub[keep]
        rlo, rhi, clb, cub = lo[keep], hi[keep], lb[cols], ub[cols]
        symmetric = bool(np.array_equal(rlo, -rhi) and np.array_equal(clb, -cub))
        lp = _Lp(np.zeros(cols.size), sub, rlo, rhi, clb, cub)
        where = {int(c): i for i, c in enumerate(cols)}
        for k in range(1, steps + 1):
            best = 0.0
            for sign in ((1.0,) if symmetric else (1.0, -1.0)):
                c = np.zeros(cols.size)
                c[where[int(X[k, a])]] = -sign  # minimise -sign * p_a(k)
                lp.set_cost(c)
                status, val, _ = lp.solve()
                if status == "optimal":
                    best = max(best, -val)
                else:  # unbounded (or numerical trouble): no reach bound
                    best = math.inf
                    break
            r[axis, k] = best
            if not math.isfinite(best):
                r[axis, k:] = math.inf
                break
    # a k-step displacement is at most the sum of shorter ones: keep r subadditive-monotone
    r = np.maximum.accumulate(r, axis=1)
    if len(_REACH_CACHE) >= _REACH_CACHE_SIZE:
        _REACH_CACHE.pop(next(iter(_REACH_CACHE)))
    _REACH_CACHE[key] = r
    return r.copy()


def _components(A: sp.csr_matrix) -> tuple[int, np.ndarray]:
    """(count, label per column): the connected components of the columns of ``A``, two
    columns being connected when a row has both."""
    from scipy.sparse.csgraph import connected_components  # noqa: PLC0415

    n = A.shape[1]
    pattern = sp.csr_matrix((np.ones(A.nnz), A.indices, A.indptr), shape=A.shape) if sp.isspmatrix_csr(A) \
        else sp.csr_matrix(A != 0, dtype=float)
    return connected_components(sp.csr_matrix(pattern.T @ pattern, shape=(n, n)), directed=False)


# --------------------------------------------------------------------------- branch and bound


def _axis_faces(H: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(axis, scale) per face when every face of H is axis-aligned (h = scale * e_axis),
    else None."""
    H = np.asarray(H, dtype=float)
    zero = np.abs(H) <= 1e-12 * np.max(np.abs(H), initial=1.0)
    if not np.all(zero.sum(axis=1) == 1):
        return None
    axis = np.argmin(zero, axis=1)
    return axis, H[np.arange(H.shape[0]), axis]


def _face_bounds(H: np.ndarray, ub: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) (T, 2) of the position equivalent to H p(t) <= ub(t) (T, F), for
    axis-aligned faces: a face scale * p_a <= u is p_a <= u / scale or p_a >= u / scale."""
    axis, scale = _axis_faces(H)
    T = ub.shape[0]
    lo = np.full((T, 2), -np.inf)
    hi = np.full((T, 2), np.inf)
    with np.errstate(invalid="ignore"):
        val = ub / scale[None, :]
    for f in range(H.shape[0]):
        a = axis[f]
        if scale[f] > 0:
            hi[:, a] = np.minimum(hi[:, a], val[:, f])
        else:
            lo[:, a] = np.maximum(lo[:, a], val[:, f])
    return lo, hi


class _Relaxed:
    """The relaxation's LP with one row block per (task, sample, face) for the dwell rows.
    ``avoided``: the always avoided regions to branch on (name -> window of samples, as
    :func:`encoders.encoding.safety.always_avoided`; None: no obstacle branching)."""

    def __init__(self, relax: TaskRelaxation, avoided: dict[str, tuple[int, int]] | None = None,
                 intersample: bool = True, clearance: float = 0.0):
        p = relax.problem
        v = p.vehicle
        N = p.horizon
        self.N = N
        self.tasks = relax.tasks
        m = v.n_inputs
        rows = _Rows()
        x0 = np.asarray(p.initial_state, dtype=float)
        X, U, lb, ub, n_cols = _trajectory_rows(v, N, rows, x0)
        w = p.weights
        cost = np.zeros(n_cols)
        # |u_j| of a signed input: u_j = u+ - u- with u+, u- >= 0 and the cost w (u+ + u-);
        # the column of u_j is u+ and a new column u- gets the opposite coefficients (no rows,
        # where S >= +-u_j would take two per step)
        split: list[tuple[int, np.ndarray]] = []  # (input, its u- columns)
        lower, upper = v.input_lower, v.input_upper
        for j in range(m):
            if w[j] == 0:
                continue
            cost[U[:, j]] += w[j]
            if lower[j] >= 0:
                continue
            neg = n_cols + np.arange(N)
            n_cols += N
            split.append((j, neg))
            lb[U[:, j]], ub[U[:, j]] = max(lower[j], 0.0), max(upper[j], 0.0)
            lb = np.concatenate([lb, np.full(N, max(-upper[j], 0.0))])
            ub = np.concatenate([ub, np.full(N, max(-lower[j], 0.0))])
            cost = np.concatenate([cost, np.full(N, w[j])])
        self.split = split
        ix, iy = v.position_index
        P = X[:, [ix, iy]]
        self.P = P
        self.X, self.U = X, U
        # axis-aligned dwell pieces and workspace (every face x <= c, x >= c, y <= c or y >= c,
        # as on the shared scenarios): their rows are bounds of the position columns, and a
        # node changes column bounds instead of rows (half the rows, ~2x fewer LP iterations
        # costs; the same LP)
        pieces = [t.piece for t in self.tasks] + (list(p.workspace.pieces) if p.workspace is not None else [])
        self.axis = all(_axis_faces(pc.H) is not None for pc in pieces)
        self.pos_lb = np.full((N + 1, 2), -np.inf)
        self.pos_ub = np.full((N + 1, 2), np.inf)
        self.pos_lb[0] = self.pos_ub[0] = x0[[ix, iy]]
        if p.workspace is not None:
            (piece,) = p.workspace.pieces
            F = piece.H.shape[0]
            if self.axis:
                lo_ws, hi_ws = _face_bounds(piece.H, np.broadcast_to(piece.k, (N, F)))
                self.pos_lb[1:] = np.maximum(self.pos_lb[1:], lo_ws)
                self.pos_ub[1:] = np.minimum(self.pos_ub[1:], hi_ws)
            else:
                rows.add(np.repeat(P[1:], F, axis=0), np.tile(piece.H, (N, 1)), -np.inf, np.tile(piece.k, N))
        if p.loop:
            target = x0[[ix, iy]] if p.loop_position is None else np.asarray(p.loop_position, dtype=float)
            rows.add(P[N][:, None], np.ones((2, 1)), target, target)
        # dwell rows, all free at first: (task, t, face)
        self.dwell_rows: list[np.ndarray] = []
        for task in (() if self.axis else self.tasks):
            F = task.piece.H.shape[0]
            idx = rows.add(np.repeat(P, F, axis=0), np.tile(task.piece.H, (N + 1, 1)), -np.inf, np.inf)
            self.dwell_rows.append(idx.reshape(N + 1, F))
        # obstacle rows, all free at first: per (region piece) a (T, F) block over its window
        self.obstacles: list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self.intersample = intersample  # obstacle branching on segments (else on samples)
        if avoided:
            for name, (first, last) in avoided.items():
                region = p.regions[name]
                times = np.arange(max(first, 1), min(last, N) + 1)
                if times.size == 0:
                    continue
                for piece in region.pieces:
                    F = piece.H.shape[0]
                    off = (times[:, None] * p.dt) * region.velocity[None, :]
                    # beyond a face means at least ``clearance`` beyond it, as in the encoding
                    k = piece.k[None, :] + off @ piece.H.T + clearance  # (T, F)
                    if self.axis and _axis_faces(piece.H) is not None:
                        idx = None  # a side is a bound of a position column
                    else:
                        idx = rows.add(np.repeat(P[times], F, axis=0), np.tile(piece.H, (times.size, 1)),
                                       -np.inf, np.inf).reshape(times.size, F)
                    self.obstacles.append((name, times, piece.H, k, idx))
        A, lo, hi = rows.matrix(n_cols)
        if split:  # the u- columns: minus the u+ columns (dynamics rows only)
            A = A.tocsc()
            first = n_cols - sum(neg.size for _, neg in split)
            A = sp.hstack([A[:, :first]] + [-A[:, U[:, j]] for j, _ in split], format="csr")
        if self.axis:
            lb[P], ub[P] = self.pos_lb, self.pos_ub
        self.lp = _BlockLp(cost, A, lo, hi, lb, ub)
        self._box_cache: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._obstacle_faces = [_axis_faces(H) for _, _, H, _, _ in self.obstacles]
        self.reach = reach_table(v, N)
        self.n_cols = n_cols

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_box_cache"] = {}  # rebuilt on demand
        return state

    def inputs(self, x: np.ndarray) -> np.ndarray:
        """The inputs (N, m) of an LP solution (u = u+ - u- for the split ones)."""
        u = x[self.U].copy()
        for j, neg in self.split:
            u[:, j] -= x[neg]
        return u

    def box_rows(self, i: int, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
        """Task i's dwell rows and their upper bounds for starts in [lo, hi] (row mode)."""
        return self.dwell_rows[i].ravel(), self.box_bounds(i, lo, hi).ravel()

    def box_bounds(self, i: int, lo: int, hi: int) -> np.ndarray:
        """Upper bounds (N+1, F) of task i's dwell rows H p(t) <= ub(t) for starts in [lo, hi]."""
        task = self.tasks[i]
        H, k = task.piece.H, task.piece.k
        L = task.length
        t = np.arange(self.N + 1)
        inside = (t >= lo) & (t <= hi + L - 1)
        delta = np.maximum(np.maximum(t - (lo + L - 1), hi - t), 0)
        delta = np.minimum(delta, self.N)
        slack = np.abs(H[:, 0])[None, :] * self.reach[0, delta][:, None] + \
            np.abs(H[:, 1])[None, :] * self.reach[1, delta][:, None]
        with np.errstate(invalid="ignore"):
            ub = k[None, :] + slack
        return np.where(inside[:, None] & np.isfinite(ub), ub, np.inf)

    def solve_box(self, boxes, sides=()) -> tuple[str, float | None, np.ndarray | None]:
        """The node LP: dwell rows of the boxes, and ``sides`` = ((obstacle, segment, face),
        ...): both ends of that segment of the obstacle piece's window beyond that face (each
        at its own time; :meth:`worst_collision`)."""
        if self.axis:
            plo, phi = self.pos_lb.copy(), self.pos_ub.copy()
            for i, (lo, hi) in enumerate(boxes):
                key = (i, lo, hi)
                got = self._box_cache.get(key)
                if got is None:  # boxes recur in many nodes: their bounds are kept
                    got = self._box_cache[key] = _face_bounds(self.tasks[i].piece.H, self.box_bounds(i, lo, hi))
                np.maximum(plo, got[0], out=plo)
                np.minimum(phi, got[1], out=phi)
            for o, j, f in sides:  # both ends beyond face f: scale * p_a >= k, a bound on p_a
                _, times, H, k, idx = self.obstacles[o]
                if idx is None:
                    axis, scale = self._obstacle_faces[o]
                    for ti in self.ends(times.size, j):
                        t, a, v = times[ti], axis[f], k[ti, f] / scale[f]
                        if scale[f] > 0:
                            plo[t, a] = max(plo[t, a], v)
                        else:
                            phi[t, a] = min(phi[t, a], v)
            if np.any(plo > phi + 1e-9):  # two boxes (or a box and the start) disagree
                self.lp.solves += 1
                return "infeasible", None, None
            self.lp.set_cols(self.P.ravel(), plo.ravel(), np.maximum(phi, plo).ravel())
        for i, (lo, hi) in enumerate(() if self.axis else boxes):
            idx, ub = self.box_rows(i, lo, hi)
            self.lp.set_rows(idx, np.full(idx.size, -np.inf), ub)
        for o, (_, times, H, k, idx) in enumerate(self.obstacles):
            if idx is None:
                continue
            lo = np.full(k.shape, -np.inf)
            for oo, j, f in sides:
                if oo == o:
                    for ti in self.ends(times.size, j):
                        lo[ti, f] = k[ti, f]
            self.lp.set_rows(idx.ravel(), lo.ravel(), np.full(idx.size, np.inf))
        return self.lp.solve()

    def worst_collision(self, x: np.ndarray) -> tuple[int, int] | None:
        """(obstacle piece, segment) where the LP trajectory cuts deepest into an always avoided
        region, or None when it avoids them on every segment. Segment j of a piece's window
        joins its samples j and j + 1 (a one-sample window has the one segment (0, 0)), and a
        segment avoids the piece when both ends lie beyond one face (each at its own time), as
        the encoding asks (``intersample``): depth = -max_f min(h_f p(a) - k_f(a), h_f p(b) - k_f(b)).
        Without ``intersample`` the segments are the samples themselves."""
        pos = x[self.P]
        worst, where = DWELL_TOL, None
        for o, (_, times, H, k, _) in enumerate(self.obstacles):
            clear = pos[times] @ H.T - k  # (T, F): > 0 beyond that face
            if self.intersample and times.size > 1:
                clear = np.minimum(clear[:-1], clear[1:])
            depth = -np.max(clear, axis=1)  # > 0: no face separates the segment
            j = int(np.argmax(depth))
            if depth[j] > worst:
                worst, where = depth[j], (o, j)
        return where

    def ends(self, T: int, j: int) -> tuple[int, ...]:
        """The sample indices of segment j of a T-sample obstacle window."""
        return (j, j + 1) if self.intersample and T > 1 else (j,)

    def dwell_start(self, x: np.ndarray, i: int, lo: int, hi: int) -> int | None:
        """The first start s in [lo, hi] from which the trajectory ``x`` dwells in task i's
        piece (samples s .. s + L - 1, all within the horizon), or None."""
        task = self.tasks[i]
        inside = np.all(x[self.P] @ task.piece.H.T <= task.piece.k + DWELL_TOL, axis=1)
        L = task.length
        for s in range(lo, min(hi, self.N - L + 1) + 1):
            if inside[s : s + L].all():
                return s
        return None


def _dwell_violation(rel: _Relaxed, x: np.ndarray, j: int, lo: int, hi: int) -> np.ndarray:
    """For each start s of [lo, hi]: how far (metres, >= 0) the LP trajectory is from dwelling
    in task j's piece from s on (the largest face violation over the dwell samples)."""
    task = rel.tasks[j]
    m = np.max(x[rel.P] @ task.piece.H.T - task.piece.k, axis=1)
    L = task.length
    return np.array([max(float(m[s : s + L].max()), 0.0) for s in range(lo, hi + 1)])


def _branch(rel: _Relaxed, x: np.ndarray, boxes, violated: list[int]) -> tuple[int, int]:
    """(task, split sample): the violated task whose trajectory is farthest from dwelling with
    any start of its box, split after the start that comes closest (kept within the middle
    half of the box, so that both children shrink). Measured against "widest box, split in the
    middle": 271 vs 338 boxes (ws1-quadrotor-phi1), 232 vs 651 (phi2), 530 vs 632 (DI)."""
    viol = {j: _dwell_violation(rel, x, j, *boxes[j]) for j in violated}
    i = max(violated, key=lambda j: (float(viol[j].min()), -j))
    lo, hi = boxes[i]
    mid = (lo + hi) // 2
    if hi - lo >= 3:
        best = lo + int(np.argmin(viol[i]))
        q = (hi - lo + 1) // 4
        mid = min(max(best, lo + q), hi - 1 - q)
    return i, mid


@dataclass
class Expansion:
    """What expanding one open box gave. ``kind``: ``children`` (``children`` to push, each
    (bound, boxes, sides, x)), ``leaf`` (its LP trajectory does every task and avoids the
    obstacles: a trajectory of the relaxation) or ``floor`` (round-off left it unresolved: its
    bound is kept as a floor). ``free``: it does every task, obstacles aside. ``starts``: its
    dwell starts (None for a task not done). ``lps``: the LPs solved for it in another
    process (0 when counted by the caller's own LP)."""

    kind: str
    starts: list
    free: bool = False
    children: list = field(default_factory=list)
    lps: int = 0
    worker: int | None = None  # the worker process that solved the children's LPs


def pick_own(heap: list, owner: dict, me: int) -> int:
    """Which entry of the heap (of open boxes) the process ``me`` should expand: the smallest,
    unless one of the next :data:`OWN_SCAN` in line is within :data:`AFFINITY` of it and had
    its LP solved by ``me`` (``owner``: box counter -> process), whose children then start
    from its basis (:attr:`Expander.bases`) and whose memo has its blocks."""
    if owner.get(heap[0][1]) == me:
        return 0
    top = heap[0][0]
    for i in range(1, min(OWN_SCAN + 1, len(heap))):
        if owner.get(heap[i][1]) == me and heap[i][0] <= top + AFFINITY * abs(top):
            return i
    return 0


def _pop(heap: list, i: int):
    """Remove and return entry i of the heap (0: the smallest)."""
    if i == 0:
        return heapq.heappop(heap)
    last = heap.pop()
    if i == len(heap):
        return last
    got, heap[i] = heap[i], last
    heapq._siftup(heap, i)  # noqa: SLF001 - the standard library's own re-heapify of one entry
    heapq._siftdown(heap, 0, i)  # noqa: SLF001
    return got


class Expander:
    """The step of the branch and bound that costs: branch an open box and solve the LPs of its
    children. Holds the relaxation's LP, the orders between dwell starts and the LP bases of
    the boxes it solved (:attr:`bases`); it pickles (the LP is rebuilt cold, without bases),
    so that worker processes can expand boxes too (:mod:`encoders.bounds.workers`)."""

    def __init__(self, rel: _Relaxed, orders: list[tuple[int, int, int]]) -> None:
        self.rel = rel
        self.orders = orders
        #: (boxes, sides) -> the LP bases of a box whose LP this process solved: its children
        #: start from them (ws2-quadrotor-phi3: 30.6 -> 9.8 dual simplex iterations per LP, with
        #: the devex pricing of :func:`_highs`)
        self.bases: collections.OrderedDict = collections.OrderedDict()

    def __getstate__(self):
        state = dict(self.__dict__)
        state["bases"] = collections.OrderedDict()  # HiGHS bases of this process's instances
        return state

    def _keep(self, key, bases: tuple) -> None:
        self.bases[key] = bases
        if len(self.bases) > BASES_KEPT:
            self.bases.popitem(last=False)

    def propagate(self, boxes):
        """Tighten the boxes by the orders s_j >= s_i + g to a fixpoint; None when empty."""
        b = [list(x) for x in boxes]
        for _ in range(len(b) + 1):
            changed = False
            for i, j, g in self.orders:
                if b[j][0] < b[i][0] + g:
                    b[j][0] = b[i][0] + g
                    changed = True
                if b[i][1] > b[j][1] - g:
                    b[i][1] = b[j][1] - g
                    changed = True
            if any(lo > hi for lo, hi in b):
                return None
            if not changed:
                break
        return tuple(tuple(x) for x in b)

    def expand(self, val: float, boxes, sides, x: np.ndarray, best: float | None) -> Expansion:
        """Expand the open box (boxes, sides) of bound ``val`` and LP trajectory ``x``: a
        violated task's box is split in two (:func:`_branch`); a trajectory that does every
        task but cuts into an avoided region gets one child per face of that piece; children
        at least ``best`` (the best leaf's value) are pruned."""
        rel = self.rel
        bases = self.bases.pop((boxes, sides), None)  # its own, kept when this process solved it
        starts = [rel.dwell_start(x, i, lo, hi) for i, (lo, hi) in enumerate(boxes)]
        violated = [i for i, s in enumerate(starts) if s is None]
        children: list[tuple[tuple, tuple]] = []
        free = False
        if violated:
            i, mid = _branch(rel, x, boxes, violated)
            lo, hi = boxes[i]
            if lo == hi:  # the rows force the dwell: only round-off gets here; keep its bound
                return Expansion("floor", starts)
            for child in ((lo, mid), (mid + 1, hi)):
                b = list(boxes)
                b[i] = child
                b = self.propagate(tuple(b))
                if b is not None:
                    children.append((b, sides))
        else:
            hit = rel.worst_collision(x) if rel.obstacles else None
            if hit is None:
                return Expansion("leaf", starts)
            free = True
            o, j = hit
            if any(oo == o and jj == j for oo, jj, _ in sides):  # round-off: keep its bound
                return Expansion("floor", starts, free=True)
            F = rel.obstacles[o][2].shape[0]
            children = [(boxes, sides + ((o, j, f),)) for f in range(F)]
        out = Expansion("children", starts, free=free)
        for b, sd in children:
            if bases is not None:  # from the parent's basis, else from the last LP solved
                rel.lp.warm(bases)
            status, v2, x2 = rel.solve_box(b, sd)
            if status == "optimal" and (best is None or v2 < best):
                out.children.append((max(v2, val), b, sd, x2))
                self._keep((b, sd), rel.lp.bases())
            elif status == "error":  # numerical trouble: keep the box with its parent's bound
                out.children.append((val, b, sd, x))
        return out


def task_bound(
    problem: PlanningProblem,
    gap: float = 0.005,
    time_limit: float = 60.0,
    node_limit: int = 200_000,
    relaxation: TaskRelaxation | None = None,
    obstacles: bool = False,
    obstacle_time: float | None = None,
    intersample: bool = True,
    clearance: float = 0.0,
) -> TaskBound:
    """Lower bound on the optimum of ``problem`` by branch and bound on the dwell starts of its
    obstacle-free relaxation (module docstring). Raises NotApplicable when not covered.

    ``gap``: stop when the smallest open bound is within this relative gap of the best
    trajectory of the relaxation; ``time_limit`` seconds and ``node_limit`` boxes cap the search,
    as does the memory of the open boxes (:data:`OPEN_BYTES`; the bound is then the smallest
    open one, still valid). ``obstacles``: also branch on the
    regions the specification always avoids: once a node's trajectory does every task, the
    segment between two samples that cuts deepest into such a region is given one child per
    face of its convex piece (both ends beyond that face, each at its own time: the encoding's
    inter-sample rows; with ``intersample`` False, as for an encoding without them, the sample
    deepest inside), so the relaxation keeps the obstacle avoidance too (a tighter bound, more
    nodes; segments from the first sample after the start, a subset of the encoding's).
    ``clearance`` (metres): an obstacle side means at least this far beyond the face, as in
    the encoding (:attr:`EncoderOptions.clearance <encoders.encoding.problem.EncoderOptions>`), so the
    bound is the encoded problem's; a face whose far side leaves the workspace by then (the walls
    along the workspace's edge in ws2) gives an infeasible child without an LP.
    ``obstacle_time``: with ``obstacles``, the seconds the search may go on after the first trajectory that does every
    task (obstacles aside) without finding one that also avoids them (default: as long as it took
    to find that first one, at least 1 s); it then stops with status ``limit``, the smallest open bound,
    and that first trajectory (its starts and states; ``relaxed_objective`` None) for the
    restriction of :mod:`encoders.bounds.decomposition`: when obstacles split the workspace into
    corridors (ws2) the branching takes long, and the bound so far is still valid;
    :class:`TaskBoundSearch` can then go on from where it stopped."""
    search = TaskBoundSearch(problem, gap=gap, node_limit=node_limit, relaxation=relaxation,
                             obstacles=obstacles, intersample=intersample, clearance=clearance)
    # the time limit covers building the relaxation too (0.14 s for the manager's 93-step plans)
    return search.run(max(time_limit - search.t_spent, 0.01), obstacle_time)


def trajectory_at_starts(problem: PlanningProblem, starts, time_limit: float = 2.0,
                         relaxation: TaskRelaxation | None = None, obstacles: bool = True,
                         intersample: bool = True, clearance: float = 0.0) -> TaskBound:
    """The relaxation's optimum with every dwell fixed at its start in ``starts`` (first dwell
    samples, as :attr:`TaskBound.starts`), the always avoided regions branched on (all of
    them: no symmetry, which would leave the moving ones out) to the end or ``time_limit``
    seconds. Its trajectory (``states``, when ``relaxed_objective`` is not None) does the tasks
    at those starts and passes every obstacle: the sides that the restricted MILP of
    :mod:`encoders.bounds.decomposition` needs when the search stopped with a trajectory that
    still cuts through one (ws2-quadrotor-phi3: 10 boxes, against a 2.6 s SCIP solve of the
    MILP restricted to the starts alone). Its bound holds for those starts only."""
    relax = relaxation or task_relaxation(problem)
    if starts is None or len(starts) != len(relax.tasks):
        raise ValueError(f"expected {len(relax.tasks)} dwell starts, got {starts!r}")
    tasks = [dataclasses.replace(t, first=int(s), last=int(s)) for t, s in zip(relax.tasks, starts)]
    fixed = dataclasses.replace(relax, tasks=tasks)
    return TaskBoundSearch(problem, gap=0.0, relaxation=fixed, obstacles=obstacles, intersample=intersample,
                           clearance=clearance, symmetry=False).run(time_limit, obstacle_time=math.inf)


def encoding_options(options) -> dict:
    """The keyword arguments of :func:`task_bound` and :class:`TaskBoundSearch` that follow an
    encoding's :class:`~encoders.encoding.problem.EncoderOptions`: obstacle branching
    (``task_obstacles``), inter-sample segments and the clearance, so that the bound is that of
    the MILP so encoded."""
    return {"obstacles": options.task_obstacles, "intersample": options.intersample,
            "clearance": options.clearance}


def _check_seconds(name: str, value, optional: bool = False) -> None:
    if optional and value is None:
        return
    if isinstance(value, bool) or not (isinstance(value, (int, float)) and value > 0):
        raise ValueError(f"{name} must be a positive number of seconds, got {value!r}")


class TaskBoundSearch:
    """The branch and bound of :func:`task_bound`, resumable: :meth:`run` searches for at most
    ``time_limit`` seconds and returns the :class:`TaskBound` so far; a later :meth:`run`
    goes on with the same tree (the bound only rises, the best trajectory only improves).
    The arguments are those of :func:`task_bound`, and ``symmetry`` (default on): when a
    mirror symmetry maps the relaxation onto itself (:func:`encoders.bounds.symmetry.find_mirror`:
    ws2's left-right one) the search keeps the order it allows, which halves the start boxes
    (ws2-quadrotor-phi3: 13,211 -> 6,578 boxes, 39 -> 22.6 s, the same bound); the moving
    avoided regions it has no image for are left out (listed in ``dropped``), the bound stays
    valid. ``mirror`` is the symmetry used, or None. ``workers`` = K > 1: once a run has
    taken :data:`PARALLEL_AFTER` s, K - 1 worker processes (:mod:`encoders.bounds.workers`)
    expand boxes beside this one; the bound is the same (within the gap), the order of the
    boxes and so their count may differ a little from run to run (ws2-quadrotor-phi3: 13.6 ->
    9-9.7 s on two cores). With :attr:`expand_here` False this process only keeps the
    workers supplied (the decomposition sets it while it solves a MILP beside the search).
    :meth:`close` stops them (done at the end
    of the search, and when the search is garbage collected)."""

    def __init__(self, problem: PlanningProblem, gap: float = 0.005, node_limit: int = 200_000,
                 relaxation: TaskRelaxation | None = None, obstacles: bool = False,
                 intersample: bool = True, clearance: float = 0.0, symmetry: bool = True,
                 workers: int = 1) -> None:
        if not (isinstance(gap, (int, float)) and 0 <= gap < 1):
            raise ValueError(f"gap must be a relative gap in [0, 1), got {gap!r}")
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be a positive number of processes, got {workers!r}")
        self.workers = workers
        self.t_spent = 0.0
        t0 = time.perf_counter()
        self.gap = gap
        self.node_limit = node_limit
        relax = relaxation or task_relaxation(problem)
        if not (isinstance(clearance, (int, float)) and clearance >= 0):
            raise ValueError(f"clearance must be >= 0 metres, got {clearance!r}")
        # a mirror symmetry of the relaxation: the order it allows halves the start boxes
        from encoders.encoding.safety import always_avoided  # noqa: PLC0415
        from encoders.bounds.symmetry import find_mirror  # noqa: PLC0415

        avoided = always_avoided(to_nnf(problem.spec), problem.dt, problem.horizon) if obstacles else {}
        self.mirror = find_mirror(relax, avoided) if symmetry else None
        skip = frozenset(self.mirror.dropped) if self.mirror is not None else frozenset()
        kept = {name: window for name, window in avoided.items() if name not in skip}  # a relaxation still
        self.rel = _Relaxed(relax, avoided=kept if obstacles else None, intersample=intersample,
                            clearance=float(clearance))
        self.open_limit = max(100, int(OPEN_BYTES / (8 * self.rel.n_cols + 400)))
        self.tasks = relax.tasks
        self.orders = list(relax.orders) + ([self.mirror.order] if self.mirror is not None else [])
        self.expander = Expander(self.rel, self.orders)
        self._pool = None  # the worker processes (encoders.bounds.workers), once started
        #: with worker processes up, this process expands boxes too (False: it only keeps them
        #: supplied, leaving its core to whatever else runs, e.g. a MILP solve)
        self.expand_here = True
        self.lps_elsewhere = 0  # LPs solved by the workers
        self._interrupted = False  # interrupt(): the run under way stops
        self._owner: dict[int, int] = {}  # open box (its counter) -> the worker that solved its LP
        self._free_at = math.inf  # (s into a run) when the obstacle branching gives up
        self._t_run = t0
        self.dropped = [str(f) for f in relax.dropped] + \
            [f"G !{name} (no mirror image: left out for the mirror symmetry)" for name in sorted(skip)]
        self.heap: list = []
        self.counter = 0
        self.best = None  # (value, x, starts)
        self.free = None  # the first node doing every task with obstacles aside
        self.nodes = 0
        self.floor = math.inf  # bounds of boxes left unresolved (numerical trouble): still count
        self.root_bound = math.inf
        self.done: TaskBound | None = None  # the final answer once the search has ended
        #: called with the smallest open bound (valid so far) at most every ``progress_every`` s
        self.progress: Callable[[float], None] | None = None
        self.progress_every = 0.5
        root = self._propagate(tuple((t.first, t.last) for t in self.tasks))
        if root is None or any(lo > hi for lo, hi in root):
            self.done = self._result(math.inf, "infeasible")
        else:
            status, val, x = self.rel.solve_box(root)
            if status == "infeasible":
                self.nodes = 1
                self.done = self._result(math.inf, "infeasible")
            elif status != "optimal":
                self.root_bound = 0.0
                self.nodes = 1
                self.done = self._result(0.0, "limit")
            else:
                self.root_bound = val
                self.heap = [(val, 0, root, (), x)]
                self.counter = 1
        self.t_spent += time.perf_counter() - t0

    def _propagate(self, boxes):
        return self.expander.propagate(boxes)

    def _result(self, bound: float, status: str, spent: float = 0.0) -> TaskBound:
        rel, best = self.rel, self.best
        val, x, starts = best if best is not None else (None, None, None)
        if best is None and self.free is not None:  # obstacles aside only: its trajectory, no value
            _, x, starts = self.free
        states = inputs = None
        if x is not None:
            states = x[rel.X]
            inputs = rel.inputs(x)
        if math.isfinite(bound):
            bound = bound - BOUND_SAFETY * max(abs(bound), 1e-9)
        return TaskBound(bound=bound, status=status, relaxed_objective=val, states=states,
                         inputs=inputs, starts=starts, tasks=self.tasks, nodes=self.nodes, lps=rel.lp.solves + self.lps_elsewhere,
                         root_bound=self.root_bound, time=self.t_spent + spent, dropped=self.dropped)

    def run(self, time_limit: float = 60.0, obstacle_time: float | None = None) -> TaskBound:
        """Search for at most ``time_limit`` s more (see :func:`task_bound` for
        ``obstacle_time``, which counts from the first trajectory doing every task, obstacles
        aside, found by this run, or from this run's start when an earlier run found it)."""
        _check_seconds("time_limit", time_limit)
        _check_seconds("obstacle_time", obstacle_time, optional=True)
        if self.done is not None:
            return self.done
        t0 = time.perf_counter()
        self._free_at = math.inf
        if self.free is not None and self.best is None:
            self._free_at = obstacle_time if obstacle_time is not None else math.inf
        try:
            out = self._search(t0, time_limit, obstacle_time)
        finally:
            self.t_spent += time.perf_counter() - t0
            self._interrupted = False
        if self.done is not None:
            self.close()
        return out

    def interrupt(self) -> None:
        """Make the :meth:`run` under way (or the next one) stop soon with status ``limit``, as
        at its time limit (for a caller in another thread)."""
        self._interrupted = True

    def close(self) -> None:
        """Stop the worker processes, if any (the search goes on in this process)."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def _pool_up(self):
        """The worker pool once it is up, else None; it is started (``workers`` - 1 processes)
        when the search has run :data:`PARALLEL_AFTER` s with ``workers`` > 1. A pool that
        failed gives its boxes back and the search goes on in this process alone."""
        pool = self._pool
        if pool is None:
            if self.workers > 1 and self.t_spent + time.perf_counter() - self._t_run >= PARALLEL_AFTER:
                from encoders.bounds.workers import ExpansionPool  # noqa: PLC0415

                self._pool = ExpansionPool(self.expander, self.workers - 1)
            return None
        if pool.failed:  # a worker died or could not start: its boxes go back, the search goes on here
            for node in pool.take_back():
                heapq.heappush(self.heap, node)
                self.nodes -= 1
            self.close()
            self.workers = 1
            return None
        return pool if pool.ready() else None

    def _search(self, t0: float, time_limit: float, obstacle_time: float | None) -> TaskBound:
        """Best-first: pop the smallest open bound and expand it. With worker processes, this
        process keeps each of them :data:`encoders.bounds.workers.DEPTH` boxes ahead, expands
        the next box itself meanwhile, and takes their expansions in between its own; the
        bound so far is the smallest of the open and the outstanding boxes."""
        gap, heap = self.gap, self.heap
        reported = time.perf_counter()
        self._t_run = t0
        stop = None
        while True:
            pool = self._pool_up()
            best = self.best
            cut = best[0] if best is not None else None
            stop = None
            if heap:
                val = heap[0][0]
                if self.progress is not None and time.perf_counter() - reported >= self.progress_every:
                    reported = time.perf_counter()  # the best leaf bounds its own part of the tree
                    low = min(val, pool.lowest() if pool is not None else math.inf, self.floor,
                              cut if cut is not None else math.inf)
                    self.progress(low - BOUND_SAFETY * max(abs(low), 1e-9))
                now = time.perf_counter() - t0
                if best is not None and best[0] - val <= gap * abs(best[0]):
                    stop = "gap"
                elif now > time_limit or self.nodes >= self.node_limit or len(heap) > self.open_limit or \
                        (best is None and now > self._free_at) or self._interrupted:
                    stop = "limit"
            busy = pool is not None and pool.busy()
            if stop is None and heap:
                if pool is not None and pool.room():  # keep the workers supplied first
                    pool.submit(self._take(pool.pick(heap, self._owner)), cut)
                    continue
                got = pool.collect(timeout=0.0 if self.expand_here else EXPAND_WAIT) if busy else []
                if got or (busy and not self.expand_here):
                    for node, out in got:
                        self._apply(node, out, t0, obstacle_time)
                    continue
                # and expand the next box here
                node = self._take(pick_own(heap, self._owner, HERE) if pool is not None else 0)
                val, _, boxes, sides, x = node
                out = self.expander.expand(val, boxes, sides, x, cut)
                if pool is not None:
                    out.worker = HERE
                self._apply(node, out, t0, obstacle_time)
                continue
            if busy:  # stopping, or nothing open: the outstanding boxes are taken in first
                for node, out in pool.collect():
                    self._apply(node, out, t0, obstacle_time)
                continue
            if stop == "limit":
                now = time.perf_counter() - t0
                val = heap[0][0]
                lowest = min(val, self.best[0]) if self.best is not None else val
                return self._result(min(lowest, self.floor), "limit", now)
            break
        spent = time.perf_counter() - t0
        if self.best is None:
            if math.isfinite(self.floor):
                self.done = self._result(self.floor, "limit", spent)
            else:
                self.done = self._result(math.inf, "infeasible", spent)
            return self.done
        lowest = min(heap[0][0], self.best[0]) if heap else self.best[0]
        status = "optimal" if self.floor >= lowest else "limit"
        out = self._result(min(lowest, self.floor), status, spent)
        if status == "optimal" or not heap:
            self.done = out
        return out

    def _take(self, i: int):
        """Remove open box i from the heap to expand it (counted; its owner forgotten)."""
        node = _pop(self.heap, i)
        self._owner.pop(node[1], None)
        self.nodes += 1
        return node

    def _apply(self, node, out: Expansion, t0: float, obstacle_time: float | None) -> None:
        """Take in the expansion of an open box: a leaf may be the best trajectory, a floor is
        kept, children go on the heap (those not below the best leaf are pruned)."""
        val, _, boxes, sides, x = node
        self.lps_elsewhere += out.lps
        worker = out.worker
        if out.free and self.free is None:
            self.free = (val, x, out.starts)
            spent = time.perf_counter() - t0
            self._free_at = spent + (obstacle_time if obstacle_time is not None
                                     else max(1.0, self.t_spent + spent))
        if out.kind == "floor":
            self.floor = min(self.floor, val)
        elif out.kind == "leaf":
            if self.best is None or val < self.best[0]:
                self.best = (val, x, out.starts)
        else:
            for v, b, sd, x2 in out.children:
                if self.best is None or v < self.best[0]:
                    self.counter += 1
                    heapq.heappush(self.heap, (v, self.counter, b, sd, x2))
                    if worker is not None:
                        self._owner[self.counter] = worker
