"""The exact unicycle as a graph of convex sets: an arc lattice whose every integer point drives.

The encoder restricts the unicycle (:mod:`vehicles.unicycle`) to a lattice of exact motions.
With K headings theta_k = 2 pi k / K (lattice step D = 2 pi / K) and J = floor(w dt / D) turns
per step (w the turn-rate bound; J D < pi), a step from heading theta_k turns by j D,
j = -J..J, at a constant speed s, which is the exact arc with u1 = s, u2 = j D / dt. Its
displacement is linear in s:

    p(t+1) - p(t) = dt s g_{k,j},   g_{k,0} = e_k = (cos theta_k, sin theta_k),
    g_{k,j} = (sin(theta_k + j D) - sin theta_k, cos theta_k - cos(theta_k + j D)) / (j D).

The graph has a node (t, k) per sample and lattice heading and an edge (t, k, j) per motion, from
(t, k) to (t + 1, k + j mod K). Each edge has a binary y, its own speed s in [s_lo y, s_hi y]
and its own copy q of the position at its tail (q in y times the workspace: the perspective of
the workspace). Flow conservation at every node: the y entering equal the y leaving, and the
positions carried in (q + dt s g) equal the copies leaving. The sample position p(t) is the
sum of the copies leaving layer t; the inputs are u1(t) = sum s, u2(t) = sum (j D / dt) y and
theta(t+1) = theta(t) + dt u2(t). At an integer point exactly one edge per step is used and all
others carry zero, so the states are exactly those of the unicycle under those inputs; in the
LP relaxation motion is still paid for, since every metre travelled needs speed on some edge.

The arc of an edge with turn phi = j D != 0 lies in the triangle of its tail, its head and its
apex, the intersection of the tangents at both ends, at tail + dt s tan(phi/2)/phi e_k
(|phi| < pi). The workspace (convex) rows are written per edge at those three points (scaled
by y), so every arc stays in the workspace. For the regions the specification always avoids,
:func:`add_arc_clearance` keeps the tail, head and apex of each step beyond one face of each
convex piece (one binary per crossable face and step, as for the straight segments of
:mod:`encoders.encoding.safety`), so the triangle and the arc miss the piece. A moving piece
is cleared at the later of its two positions' face offsets over the step (the face's offset is
linear in time, so every point of the triangle beyond the larger offset is beyond the face at
every instant of the step): conservative by at most |h . v| dt.

Cost, exact: sum_t w1 |u1(t)| + w2 |u2(t)| = sum over edges of w1 s + w2 |j| D / dt y (per-edge
absolute speeds when reverse speeds are allowed).

A start heading off the lattice: the first step turns from the exact start heading onto each
lattice heading within w dt (an exact arc too); from then on the lattice.

A tube about a plan (``PlanningProblem.heading_guide``, headings g(t) of a plan over the
window): the nodes of sample t are the headings g(t) + i D, i = -R..R (R = TUBE_SPREAD), unwrapped,
and an edge joins two nodes of consecutive samples whose headings differ by at most w dt (the
turn of its arc). The guide's own plan is the path i = 0 (its turns are within w dt), so a
window about the current plan always has that plan among its solutions, and its hint drives the
solver from the start (the receding windows and the improvement of a first plan that turns on
the spot, :mod:`encoders.heuristics.stop_turn_go`, whose headings are on no fixed lattice). With
a terminal heading (``terminal_state``) the nodes that cannot reach it are left out. The lattice is a
subset of the unicycle's motions, so the MILP's bound holds for the lattice only (a
``subset_bound``, FORMAT.md), not for the exact model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from encoders.encoding.problem import EncodingError
from encoders.milp.linarray import LinArray
from vehicles.unicycle import UnicycleModel, arc_step

#: radians: a start heading this close to a lattice heading starts on the lattice
ON_LATTICE_TOL = 1e-9
#: lattice steps either side of a guide's heading in a tube (module docstring)
TUBE_SPREAD = 2


def is_arc_model(vehicle) -> bool:
    """True for the exact unicycle, which this module encodes."""
    return isinstance(vehicle, UnicycleModel)


def lattice_turns(turn_rate: float, dt: float, headings: int) -> int:
    """J = floor(turn_rate dt / D), D = 2 pi / K, and at most the largest J with J D < pi."""
    D = 2.0 * math.pi / headings
    J = math.floor(turn_rate * dt / D + 1e-9) if math.isfinite(turn_rate) else headings
    return max(0, min(J, math.ceil(headings / 2) - 1))


def unicycle_boxes(vehicle, x0: np.ndarray, steps: int, pos_box) -> tuple[np.ndarray, np.ndarray]:
    """State boxes (steps + 1, 3) every exact unicycle trajectory from ``x0`` stays in: the
    position within t dt max|u1| of the start (and in ``pos_box``), theta within t dt w."""
    speed = max(abs(vehicle.input_lower[0]), abs(vehicle.input_upper[0]))
    turn = vehicle.input_upper[1]
    t = np.arange(steps + 1, dtype=float)
    with np.errstate(invalid="ignore"):
        r = np.where(t > 0, t * vehicle.dt * speed, 0.0)
        rt = np.where(t > 0, t * vehicle.dt * turn, 0.0)
    lo = np.stack([x0[0] - r, x0[1] - r, x0[2] - rt], axis=1)
    hi = np.stack([x0[0] + r, x0[1] + r, x0[2] + rt], axis=1)
    if pos_box is not None:
        lo[1:, :2] = np.maximum(lo[1:, :2], pos_box[0])
        hi[1:, :2] = np.minimum(hi[1:, :2], pos_box[1])
        hi = np.maximum(hi, lo)
    return lo, hi


@dataclass
class Edges:
    """The lattice's edges: step (relative), tail and head node, tail heading, turn."""

    step: np.ndarray
    tail: np.ndarray
    head: np.ndarray
    alpha: np.ndarray
    phi: np.ndarray

    @property
    def chord(self) -> np.ndarray:
        """g (E, 2): the head's displacement per unit of dt s."""
        a, f = self.alpha, self.phi
        straight = np.abs(f) < 1e-12
        safe = np.where(straight, 1.0, f)
        gx = np.where(straight, np.cos(a), (np.sin(a + f) - np.sin(a)) / safe)
        gy = np.where(straight, np.sin(a), (np.cos(a) - np.cos(a + f)) / safe)
        return np.stack([gx, gy], axis=1)

    @property
    def apex(self) -> np.ndarray:
        """(E, 2): the apex's displacement per unit of dt s (0 for a straight edge)."""
        f = self.phi
        straight = np.abs(f) < 1e-12
        scale = np.where(straight, 0.0, np.tan(f / 2.0) / np.where(straight, 1.0, f))
        return scale[:, None] * np.stack([np.cos(self.alpha), np.sin(self.alpha)], axis=1)


def build_edges(theta0: float, steps: int, headings: int, turns: int, turn_reach: float) -> tuple[Edges, int]:
    """Edges of the lattice over ``steps`` steps from heading ``theta0``; (edges, node count).

    Node 0 is the start; nodes (t, k) for t >= 1 are numbered as they are reached. From an
    on-lattice start the first step takes the J turns either way; from an off-lattice one it
    turns onto every lattice heading within ``turn_reach`` radians.
    """
    D = 2.0 * math.pi / headings
    k0 = round(theta0 / D)
    on_lattice = abs(theta0 - k0 * D) <= ON_LATTICE_TOL
    ids: dict[tuple[int, int], int] = {}
    step, tail, head, alpha, phi = [], [], [], [], []

    def node(t: int, k: int) -> int:
        return ids.setdefault((t, k % headings), len(ids) + 1)

    if on_lattice:
        first = [(j * D, k0 + j) for j in range(-turns, turns + 1)]
    else:
        first = []
        for k in range(headings):
            f = (k * D - theta0 + math.pi) % (2.0 * math.pi) - math.pi
            if abs(f) <= turn_reach + 1e-12 and abs(f) < math.pi:
                first.append((f, k))
    for f, k in first:
        step.append(0), tail.append(0), head.append(node(1, k)), alpha.append(theta0), phi.append(f)
    frontier = sorted({k % headings for _, k in first})
    for t in range(1, steps):
        nxt = set()
        for k in frontier:
            n = ids[(t, k)]
            for j in range(-turns, turns + 1):
                step.append(t), tail.append(n), head.append(node(t + 1, k + j))
                alpha.append(k * D), phi.append(j * D)
                nxt.add((k + j) % headings)
        frontier = sorted(nxt)
    edges = Edges(np.array(step, dtype=np.int64), np.array(tail, dtype=np.int64), np.array(head, dtype=np.int64),
                  np.array(alpha, dtype=float), np.array(phi, dtype=float))
    return edges, len(ids) + 1


def build_tube_edges(theta0: float, guide: np.ndarray, spread: int, D: float, turn_reach: float,
                     terminal: float | None = None) -> tuple[Edges, int]:
    """Edges of the tube of headings about ``guide`` (steps + 1,) from heading ``theta0``
    (module docstring); (edges, node count), node 0 the start. ``terminal``: the heading the
    last sample must have (nodes that cannot reach it are left out)."""
    g = np.asarray(guide, dtype=float)
    W = g.size - 1
    offsets = np.arange(-spread, spread + 1) * D
    layers = [np.array([float(theta0)])] + [g[t] + offsets for t in range(1, W + 1)]
    tol = 1e-9
    # reach[t][a, b]: node a of sample t can turn onto node b of sample t + 1 within the step
    reach = [np.abs(layers[t + 1][None, :] - layers[t][:, None]) <= turn_reach + tol for t in range(W)]
    alive = [np.ones(layer.size, bool) for layer in layers]
    if terminal is not None and math.isfinite(terminal):
        alive[W] = np.abs(layers[W] - terminal) <= tol
    for t in range(W - 1, -1, -1):  # backward: a node lives when an edge reaches a living node
        alive[t] = np.any(reach[t] & alive[t + 1][None, :], axis=1)
    forward = [np.zeros(layer.size, bool) for layer in layers]
    forward[0][:] = alive[0]
    ids: dict[tuple[int, int], int] = {(0, 0): 0}
    step, tail, head, alpha, phi = [], [], [], [], []
    for t in range(W):
        for a in np.flatnonzero(forward[t]):
            for b in np.flatnonzero(reach[t][a] & alive[t + 1]):
                forward[t + 1][b] = True
                h = ids.setdefault((t + 1, int(b)), len(ids))
                step.append(t), tail.append(ids[(t, int(a))]), head.append(h)
                alpha.append(layers[t][a]), phi.append(layers[t + 1][b] - layers[t][a])
    edges = Edges(np.array(step, dtype=np.int64), np.array(tail, dtype=np.int64), np.array(head, dtype=np.int64),
                  np.array(alpha, dtype=float), np.array(phi, dtype=float))
    return edges, len(ids)


def _padded(groups: list[list[int]]) -> tuple[np.ndarray, np.ndarray]:
    """(index array (G, width) padded with 0, mask) of variable-length groups."""
    width = max((len(g) for g in groups), default=0)
    idx = np.zeros((len(groups), max(width, 1)), dtype=np.int64)
    mask = np.zeros_like(idx, dtype=bool)
    for i, g in enumerate(groups):
        idx[i, : len(g)] = g
        mask[i, : len(g)] = True
    return idx, mask


class ArcLattice:
    """The lattice's variables and rows in a :class:`~encoders.encoding.context.ModelContext`.

    ``ctx`` must have created the states X and inputs U (its dynamics are these rows);
    ``margin`` (metres) tightens the workspace rows as the context does.
    """

    def __init__(self, ctx, margin: float) -> None:
        v = ctx.vehicle
        self.ctx = ctx
        self.dt = dt = ctx.dt
        self.steps = W = ctx.end - ctx.start
        self.s_lo, self.s_hi = float(v.input_lower[0]), float(v.input_upper[0])
        w = float(v.input_upper[1])
        if not (math.isfinite(self.s_lo) and math.isfinite(self.s_hi) and math.isfinite(w)):
            raise EncodingError("the unicycle's arc lattice needs finite bounds on the speed and the turn rate "
                                "(vehicle.bounds.speed and vehicle.bounds.turn_rate)")
        self.headings = K = v.lattice_headings
        self.turns = J = lattice_turns(w, dt, K)
        self.x0 = x0 = np.asarray(ctx.problem.initial_state, dtype=float)
        guide = ctx.problem.heading_guide
        if guide is not None:
            term = ctx.problem.terminal_state
            term_heading = None if term is None or not np.isfinite(term[2]) else float(term[2])
            self.edges, n_nodes = build_tube_edges(float(x0[2]), guide, TUBE_SPREAD, 2.0 * math.pi / K, w * dt,
                                                   term_heading)
        else:
            self.edges, n_nodes = build_edges(float(x0[2]), W, K, J, w * dt)
        if guide is not None and not all(np.any(self.edges.step == t) for t in range(W)):
            raise EncodingError("no path of the heading tube about the guide reaches the terminal heading "
                                f"(start heading {x0[2]:.4g} rad, turns of at most {w * dt:g} rad per step)")
        if self.edges.step.size == 0 or not np.any(self.edges.step == 0):
            raise EncodingError(f"no lattice heading (K = {K}) is within the first step's turn of {w * dt:g} rad "
                                "from the start heading: use more lattice_headings")
        E = self.edges.step.size
        m = ctx.model
        g = self.edges.chord
        a = self.edges.apex
        st = self.edges.step
        self.y = m.add_binaries(E, name="arc_y")
        self.s = m.add_variables(E, min(self.s_lo, 0.0), max(self.s_hi, 0.0), name="arc_s")
        box_lo, box_hi = ctx.pos_lo[st], ctx.pos_hi[st]
        self.q = m.add_variables((E, 2), np.minimum(box_lo, 0.0), np.maximum(box_hi, 0.0), name="arc_q")
        y, s, q = self.y, self.s, self.q
        # speed in [s_lo y, s_hi y]
        m.add_rows(np.stack([s, y], 1), np.array([[1.0, -self.s_hi]]), hi=0.0, name="arc_speed_hi")
        m.add_rows(np.stack([s, y], 1), np.array([[1.0, -self.s_lo]]), lo=0.0, name="arc_speed_lo")
        # heading flow and position copies: out of the start = 1 (copies = x0 y), in = out elsewhere
        first = np.flatnonzero(st == 0)
        m.add_rows(y[first][None, :], np.ones((1, first.size)), 1.0, 1.0, name="arc_flow_start")
        for i in range(2):
            m.add_rows(np.stack([q[first, i], y[first]], 1), np.array([[1.0, -x0[i]]]), 0.0, 0.0, name="arc_copy_start")
        inner = np.arange(1, n_nodes)
        ins = [[] for _ in range(n_nodes)]
        outs = [[] for _ in range(n_nodes)]
        for e in range(E):
            ins[self.edges.head[e]].append(e)
            outs[self.edges.tail[e]].append(e)
        inner = np.array([n for n in inner if outs[n]], dtype=np.int64)
        if inner.size:
            ei, mi = _padded([ins[n] for n in inner])
            eo, mo = _padded([outs[n] for n in inner])
            m.add_rows(np.hstack([y[ei], y[eo]]), np.hstack([mi.astype(float), -mo.astype(float)]), 0.0, 0.0,
                       name="arc_flow")
            for i in range(2):
                cols = np.hstack([q[ei, i], s[ei], q[eo, i]])
                coefs = np.hstack([mi.astype(float), np.where(mi, dt * g[ei, i], 0.0), -mo.astype(float)])
                m.add_rows(cols, coefs, 0.0, 0.0, name="arc_copy_flow")
        # sample positions, inputs and heading
        X, U = ctx.X, ctx.U
        by_step = [np.flatnonzero(st == t) for t in range(W)]
        es, ms = _padded([list(e) for e in by_step])
        msf = ms.astype(float)
        for i in range(2):
            m.add_rows(np.hstack([X[:W, [i]], q[es, i]]), np.hstack([np.ones((W, 1)), -msf]), 0.0, 0.0,
                       name="arc_position")
            last = es[-1][ms[-1]]
            m.add_rows(np.concatenate([[X[W, i]], q[last, i], s[last]])[None, :],
                       np.concatenate([[1.0], -np.ones(last.size), -dt * g[last, i]])[None, :], 0.0, 0.0,
                       name="arc_position_end")
        m.add_rows(np.hstack([U[:, [0]], s[es]]), np.hstack([np.ones((W, 1)), -msf]), 0.0, 0.0, name="arc_u1")
        m.add_rows(np.hstack([U[:, [1]], y[es]]), np.hstack([np.ones((W, 1)), -msf * self.edges.phi[es] / dt]),
                   0.0, 0.0, name="arc_u2")
        m.add_rows(np.stack([X[1:, 2], X[:-1, 2], U[:, 1]], 1), np.array([[1.0, -1.0, -dt]]), 0.0, 0.0,
                   name="arc_theta")
        # apex of each step's arc (the tail for a straight step): Z = p + sum dt a s
        reach = dt * max(abs(self.s_lo), abs(self.s_hi)) * np.max(np.abs(a), axis=0)
        zlo, zhi = ctx.pos_lo[:W] - reach, ctx.pos_hi[:W] + reach
        self.Z = m.add_variables((W, 2), zlo, zhi, name="arc_apex")
        self.apex_lo, self.apex_hi = zlo, zhi
        for i in range(2):
            m.add_rows(np.hstack([self.Z[:, [i]], X[:W, [i]], s[es]]),
                       np.hstack([np.ones((W, 1)), -np.ones((W, 1)), -np.where(ms, dt * a[es, i], 0.0)]),
                       0.0, 0.0, name="arc_apex")
        self._workspace_rows(margin, g, a)

    def _workspace_rows(self, margin: float, g: np.ndarray, a: np.ndarray) -> None:
        """H (q + dt c s) <= (k - margin) y per edge, at its tail (c = 0, after the start), head
        (c = g) and apex (c = a, turning edges)."""
        ws = self.ctx.problem.workspace
        if ws is None:
            return
        (piece,) = ws.pieces
        H, k = piece.H, piece.k - margin
        F = H.shape[0]
        y, s, q = self.y, self.s, self.q
        E = y.size
        for which, c, keep in (("tail", np.zeros_like(g), self.edges.step > 0), ("head", g, np.ones(E, bool)),
                               ("apex", a, np.abs(self.edges.phi) > 1e-12)):
            e = np.flatnonzero(keep)
            if e.size == 0:
                continue
            cols = np.repeat(np.stack([q[e, 0], q[e, 1], s[e], y[e]], 1), F, axis=0)
            hc = (c[e] @ H.T).reshape(-1)  # (e, f) -> h_f . c_e
            coefs = np.column_stack([np.tile(H[:, 0], e.size), np.tile(H[:, 1], e.size),
                                     self.dt * hc, -np.tile(k, e.size)])
            self.ctx.model.add_rows(cols, coefs, hi=0.0, name=f"arc_workspace_{which}")

    # ------------------------------------------------------------------ cost
    def add_cost(self, weights: np.ndarray) -> None:
        """sum over edges of w1 |s| + w2 |phi| / dt y (see the module docstring)."""
        m = self.ctx.model
        w1, w2 = float(weights[0]), float(weights[1])
        if w1 != 0:
            if self.s_lo >= 0:
                m.add_objective(self.s, w1)
            else:
                big = max(abs(self.s_lo), abs(self.s_hi))
                A = m.add_variables(self.s.size, 0.0, big, name="arc_abs_s")
                m.add_rows(np.stack([A, self.s], 1), np.array([[1.0, -1.0]]), lo=0.0, name="arc_abs_pos")
                m.add_rows(np.stack([A, self.s], 1), np.array([[1.0, 1.0]]), lo=0.0, name="arc_abs_neg")
                m.add_objective(A, w1)
        if w2 != 0:
            m.add_objective(self.y, w2 * np.abs(self.edges.phi) / self.dt)

    def hint(self, hint: np.ndarray, states: np.ndarray, inputs: np.ndarray) -> bool:
        """Fill ``hint`` (a solution vector, NaN = free) with the lattice's variables of the plan
        ``states`` (W+1, 3), ``inputs`` (W, 2) of this window; False (``hint`` unchanged) when
        a step is not one of the lattice's edges."""
        X, U = np.asarray(states, dtype=float), np.asarray(inputs, dtype=float)
        W, E = self.steps, self.y.size
        y, sv = np.zeros(E), np.zeros(E)
        q = np.zeros((E, 2))
        for t in range(W):
            e = np.flatnonzero(self.edges.step == t)
            turn = np.abs(self.edges.phi[e] - U[t, 1] * self.dt)
            head = np.abs(np.angle(np.exp(1j * (self.edges.alpha[e] - X[t, 2]))))
            ok = e[(turn < 1e-6) & (head < 1e-6)]
            if ok.size == 0:
                return False
            y[ok[0]], sv[ok[0]], q[ok[0]] = 1.0, U[t, 0], X[t, :2]
        hint[self.y], hint[self.s], hint[self.q] = y, sv, q
        ahead = np.zeros((W, 2))
        np.add.at(ahead, self.edges.step, self.dt * sv[:, None] * self.edges.apex)
        hint[self.Z] = X[:W, :2] + ahead
        hint[self.ctx.X] = X
        hint[self.ctx.U] = U
        return True

    # ---------------------------------------------------------------- decode
    def decode(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """(states (W+1, 3), inputs (W, 2), largest position difference to the MILP's): per
        step the edge with the largest y, its turn exactly, the step's speed clipped to the
        bounds, integrated exactly from the initial state."""
        x = np.asarray(x, dtype=float)
        W = self.steps
        yv, sv = x[self.y], x[self.s]
        inputs = np.zeros((W, 2))
        for t in range(W):
            e = np.flatnonzero(self.edges.step == t)
            best = e[np.argmax(yv[e])]
            inputs[t, 0] = min(max(float(np.sum(sv[e])), self.s_lo), self.s_hi)
            inputs[t, 1] = self.edges.phi[best] / self.dt
        states = np.empty((W + 1, 3))
        states[0] = self.x0
        for t in range(W):
            states[t + 1] = arc_step(states[t], inputs[t], self.dt)
        milp = x[self.ctx.X[:, :2]]
        return states, inputs, float(np.max(np.abs(milp - states[:, :2])))


def _enabled(ctx, P: np.ndarray, lo: np.ndarray, hi: np.ndarray, a: np.ndarray, b: np.ndarray,
             en: LinArray, name: str) -> None:
    """Rows "en[i] = 1 implies a[i] . P[i] <= b[i]" with the tightest M over the box [lo, hi]
    (rows the box makes redundant are dropped), as the context's enabled halfspaces."""
    top = np.where(a > 0, a * hi, a * lo).sum(axis=1)
    big = top - b
    keep = big > 1e-9
    if not np.any(keep):
        return
    P, a, b, big = P[keep], a[keep], b[keep], big[keep]
    en = en.take(keep)
    hard = en.is_constant & (en.const >= 1.0)
    cols = np.hstack([P, en.cols])
    coefs = np.hstack([a, big[:, None] * en.coefs])
    rhs = np.where(hard, b, b + big * (1.0 - en.const))
    ctx.model.add_rows(cols, coefs, hi=rhs, name=name)


def add_arc_clearance(ctx, avoided: dict[str, tuple[int, int]]) -> dict[str, np.ndarray]:
    """Arc rows for every avoided region (module docstring); per region, the samples covered."""
    lat: ArcLattice = ctx.lattice
    covered: dict[str, np.ndarray] = {}
    eps = ctx.options.clearance
    dt = ctx.dt
    for name, (first, last) in avoided.items():
        region = ctx.problem.regions[name]
        s0, s1 = max(first, ctx.start), min(last, ctx.end)
        if s1 <= s0:
            continue
        seg = np.arange(s0, s1)
        mask = np.zeros(ctx.horizon + 1, dtype=bool)
        mask[s0 : s1 + 1] = True
        covered[name] = mask
        rel = seg - ctx.start
        points = [  # (columns, box lo, box hi) of tail, head, apex per step
            (ctx.position_cols(seg), *ctx.position_box(seg)),
            (ctx.position_cols(seg + 1), *ctx.position_box(seg + 1)),
            (lat.Z[rel], lat.apex_lo[rel], lat.apex_hi[rel]),
        ]
        for piece in region.pieces:
            H = piece.H
            k0 = piece.k[None, :] + ((seg[:, None] * dt) * region.velocity[None, :]) @ H.T
            k1 = piece.k[None, :] + (((seg[:, None] + 1) * dt) * region.velocity[None, :]) @ H.T
            kk = np.maximum(k0, k1) + eps  # beyond face f: h_f . p >= kk over the whole step
            can = np.ones_like(kk, dtype=bool)
            sure = np.ones_like(kk, dtype=bool)
            for _, lo, hi in points:
                top = np.where(H[None] > 0, H[None] * hi[:, None], H[None] * lo[:, None]).sum(axis=2)
                bot = np.where(H[None] > 0, H[None] * lo[:, None], H[None] * hi[:, None]).sum(axis=2)
                can &= top >= kk - 1e-9
                sure &= bot >= kk
            done = np.any(sure, axis=1)
            can &= ~done[:, None]
            n_opts = can.sum(axis=1)
            ones = LinArray.constant(seg.size, 1.0)
            impossible = (n_opts == 0) & ~done
            if np.any(impossible):
                ctx.forbid(ones.take(impossible), f"the arc after t={seg[impossible][0] * dt:g} s cannot avoid {name}")
            single = np.flatnonzero(n_opts == 1)
            oi, of = np.nonzero(can & (n_opts[:, None] > 1))
            choices = []
            if single.size:
                choices.append((single, np.argmax(can[single], axis=1), ones.take(single)))
            if oi.size:
                d = ctx.selector(oi.size, ones, oi, f"arcface_{name}")
                choices.append((oi, of, LinArray.of_vars(d)))
            for i, f, en in choices:
                for cols, lo, hi in points:
                    _enabled(ctx, cols[i], lo[i], hi[i], -H[f], -kk[i, f], en, f"arc_{name}")
    return covered
