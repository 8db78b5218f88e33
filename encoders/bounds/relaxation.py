"""The obstacle-free task relaxation of a planning problem, and its LP over a box of dwell starts.

**The relaxation.** Take the top-level conjuncts of the NNF specification that are dwell tasks

    F[a,b] G[c1,c2] R      (R a static region; ``F[a,b] R`` is the case c1 = c2 = 0; an end
                            in R, ``F G R``, is the one-sample task at N)

i.e. "for some start s in [a, b] (steps), the position is in R at the c2 - c1 + 1 consecutive
samples s + c1 .. s + c2", and drop every other conjunct (the obstacles ``G !O``, orderings
``!B U A``, ...). Dropping conjuncts of a conjunction only enlarges the feasible set, and a
non-convex R is replaced by its convex hull, which contains it; what is left is a relaxation of
the planning problem, so its optimum is a lower bound on the MILP's optimum (which plans inside
the same polygons with the solver margins, i.e. on a subset). An until ``(!B U[a,b] A)`` whose
A is static is kept as an order: B's dwell starts no earlier than A's touch, a virtual
one-sample task (:func:`task_relaxation`). What remains is *which dwell starts*: for fixed
starts s_i the relaxation is a linear program (dynamics, state and input bounds, workspace,
loop, |u| <= S, cost sum w . S, and H_i p(t) <= k_i on the dwell samples).

**The LP of a box of starts** (:class:`BoxLp`). A box fixes s_i in [lo_i, hi_i] for every task.
Its LP keeps, for task i with dwell length L_i (samples s .. s + L_i - 1):

* the samples hi_i .. lo_i + L_i - 1 that every start of the box covers: H_i p(t) <= k_i;
* for the other samples t of lo_i .. hi_i + L_i - 1, whose distance to the dwell is at most
  delta(t) = max(t - (lo_i + L_i - 1), hi_i - t) steps: h . p(t) <= k + sum_a |h_a| r_a(delta),
  where r_a(k) is the largest change of the position coordinate a over k steps of any
  trajectory within the state and input bounds (an LP per k, :func:`reach_table`).

Every trajectory whose starts lie in the box satisfies these rows, so the box's LP value is a
lower bound over the box. An obstacle side (both ends of a segment beyond one face of an always
avoided region, each at its own time) adds the rows h . p(t) >= k + clearance at those samples.

Two reformulations make the LP cheaper without changing it: |u| of a signed input is u+ + u-
(two bounded columns instead of two rows per step), and when every dwell piece and the
workspace have axis-aligned faces (x <= c, y >= c, ...: the shared scenarios) the dwell rows,
the workspace rows and the obstacle sides are bounds of the position columns, so that a box
changes column bounds and the LP keeps only the dynamics rows. The LP then separates into
independent blocks (the quadrotor's x, y and z chains), solved by :class:`~encoders.bounds.block_lp.BlockLp`.

The relaxation covers full-horizon problems (start 0, no window, no reference tail) of LTI
models with at least one dwell task on a static region; :func:`task_relaxation` raises
:class:`NotApplicable` (saying why) otherwise. The piecewise-affine car is not covered.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from encoders.bounds.block_lp import BlockLp, column_components
from encoders.encoding.problem import PlanningProblem
from encoders.mtl.nnf import to_nnf
from encoders.mtl.syntax import Always, And, Atom, Eventually, Formula, Not, Until
from encoders.regions import ConvexPiece
from encoders.solvers.highs_lp import Lp

__all__ = ["NotApplicable", "DwellTask", "TaskRelaxation", "task_relaxation", "reach_table", "BoxLp", "DWELL_TOL"]

#: LP feasibility tolerance used to accept an LP trajectory as dwelling in a region (metres)
DWELL_TOL = 1e-6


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


# --------------------------------------------------------------------------- the reach LPs


class _Rows:
    """Sparse rows lo <= A x <= hi, added block by block (:meth:`add`), built at the end (:meth:`matrix`)."""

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
    _, label = column_components(A)
    A = A.tocsr()
    for axis, a in enumerate((ix, iy)):
        cols = np.flatnonzero(label == label[X[0, a]])
        sub = A[:, cols]
        keep = np.flatnonzero(np.diff(sub.tocsr().indptr))  # the rows of this block
        sub = sub[keep]
        rlo, rhi, clb, cub = lo[keep], hi[keep], lb[cols], ub[cols]
        symmetric = bool(np.array_equal(rlo, -rhi) and np.array_equal(clb, -cub))
        lp = Lp(np.zeros(cols.size), sub, rlo, rhi, clb, cub)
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


# --------------------------------------------------------------------------- the LP of a box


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


class BoxLp:
    """The relaxation's LP over a box of dwell starts (module docstring), set box after box
    (:meth:`solve_box`) in one :class:`~encoders.bounds.block_lp.BlockLp`; in row mode (faces
    not axis-aligned) with one row block per (task, sample, face) for the dwell rows.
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
        # node changes column bounds instead of rows (half the rows, fewer LP iterations; the
        # same LP)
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
        self.lp = BlockLp(cost, A, lo, hi, lb, ub)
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
        for o, (_, times, _h, k, idx) in enumerate(self.obstacles):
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

