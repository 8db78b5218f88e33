"""The seed paper's encoding (Section III-B), kept as the reference (``--encoding paper``).

Every halfspace {p : h . p <= k} of every convex piece of every region named by the formula
gets a binary z per sample with both directions of the equivalence (eq. 5 of the paper):

    h . p(t) <= k + M (1 - z)          h . p(t) >= k - M z + eps

with M from the workspace's bounding box. Every subformula phi and sample t gets a continuous
P_t^phi in [0, 1] equal to its truth value:

    !p        P = 1 - P^p
    &_i p_i   P <= P^{p_i},  P >= 1 - m + sum_i P^{p_i}
    |_i p_i   P >= P^{p_i},  P <= sum_i P^{p_i}
    F[a,b] p  P >= P_tau^p,  P <= sum_tau P_tau^p          over the window
    G[a,b] p  P <= P_tau^p,  P >= sum_tau P_tau^p - (|W| - 1)
    p U[a,b] q   a_tj <= P_j^q, a_tj <= P_k^p (t <= k < j), a_tj >= P_j^q + sum_k P_k^p - (j - t),
                 P <= sum_j a_tj,  P >= a_tj
    p R[a,b] q = !(!p U[a,b] !q),  X p: P_t = P_{t+1}

and P_0^phi = 1 for the specification. Windows are clipped at N as FORMAT.md says (the paper
only writes t <= N - t2): a window that is empty makes F and U false and G[a,inf] true; G with
a finite b is false where t + b > N; X is false at N.
"""

from __future__ import annotations

import numpy as np

from encoders.encoding.context import SOLVER_MARGIN, ModelContext
from encoders.encoding.problem import EncodingError
from encoders.mtl.syntax import (
    Always,
    And,
    Atom,
    Const,
    Eventually,
    Formula,
    HorizonEnds,
    Implies,
    Next,
    Not,
    Or,
    Release,
    Until,
)


class PaperEncoder:
    """Both-direction encoding of an arbitrary (non-NNF) formula into ``ctx.model``."""

    def __init__(self, ctx: ModelContext):
        if ctx.start != 0 or ctx.end != ctx.horizon:
            raise EncodingError("the paper encoding plans the whole horizon only (no receding window)")
        self.ctx = ctx
        self.model = ctx.model
        self.N = ctx.horizon
        self.dt = ctx.dt
        self.cache: dict[Formula, np.ndarray] = {}
        self._rows: list[tuple[list[int], list[float], float, float]] = []
        ws = ctx.problem.workspace
        if ws is not None:
            x0, y0, x1, y1 = ws.polygon.bounds
            self.box = (np.array([x0, y0]), np.array([x1, y1]))
        else:
            self.box = (ctx.pos_lo.min(axis=0), ctx.pos_hi.max(axis=0))

    def encode(self, spec: Formula) -> None:
        P = self.truth(spec)
        # a row, not a bound: the bound of P_0 may already say the formula cannot hold
        self._row([P[0]], [1.0], 1.0, np.inf)
        self._flush()

    # ------------------------------------------------------------------ rows
    def _row(self, cols: list[int], coefs: list[float], lo: float, hi: float) -> None:
        self._rows.append((cols, coefs, lo, hi))

    def _flush(self) -> None:
        if not self._rows:
            return
        width = max(len(c) for c, _, _, _ in self._rows)
        R = len(self._rows)
        cols = np.zeros((R, width), dtype=np.int64)
        coefs = np.zeros((R, width))
        lo = np.empty(R)
        hi = np.empty(R)
        for r, (c, v, a, b) in enumerate(self._rows):
            cols[r, : len(c)] = c
            coefs[r, : len(v)] = v
            lo[r], hi[r] = a, b
        self.model.add_rows(cols, coefs, lo, hi, name="paper")
        self._rows.clear()

    def _vars(self, name: str) -> np.ndarray:
        return self.model.add_variables(self.N + 1, 0.0, 1.0, name=name, quantum=1.0)

    def _const(self, value: float) -> np.ndarray:
        return self.model.add_variables(self.N + 1, value, value, name="const", quantum=1.0)

    # ----------------------------------------------------------------- truth
    def truth(self, f: Formula) -> np.ndarray:
        """Indices of P_t^f, t = 0..N."""
        if f in self.cache:
            return self.cache[f]
        if isinstance(f, Const):
            P = self._const(1.0 if f.value else 0.0)
        elif isinstance(f, HorizonEnds):
            k = f.offset(self.dt)
            P = self._vars("hz")
            vals = (np.arange(self.N + 1) + k > self.N).astype(float)
            self.model.set_bounds(P, vals, vals)
        elif isinstance(f, Atom):
            P = self._atom(f.name)
        elif isinstance(f, Not):
            C = self.truth(f.arg)
            P = self._vars("not")
            for t in range(self.N + 1):
                self._row([P[t], C[t]], [1.0, 1.0], 1.0, 1.0)
        elif isinstance(f, Implies):
            P = self.truth(Or((Not(f.left), f.right)))
        elif isinstance(f, And):
            P = self._conj([self.truth(a) for a in f.args])
        elif isinstance(f, Or):
            P = self._disj([self.truth(a) for a in f.args])
        elif isinstance(f, Eventually):
            P = self._eventually(f)
        elif isinstance(f, Always):
            P = self._always(f)
        elif isinstance(f, Until):
            P = self._until(self.truth(f.left), self.truth(f.right), f.interval)
        elif isinstance(f, Release):
            P = self.truth(Not(Until(Not(f.left), Not(f.right), f.interval)))
        elif isinstance(f, Next):
            C = self.truth(f.arg)
            P = self._vars("next")
            for t in range(self.N):
                self._row([P[t], C[t + 1]], [1.0, -1.0], 0.0, 0.0)
            self.model.set_bounds(P[[self.N]], 0.0, 0.0)
        else:
            raise EncodingError(f"cannot encode {type(f).__name__}")
        self.cache[f] = P
        return P

    def _conj(self, children: list[np.ndarray]) -> np.ndarray:
        P = self._vars("and")
        m = len(children)
        for t in range(self.N + 1):
            for C in children:
                self._row([P[t], C[t]], [1.0, -1.0], -np.inf, 0.0)
            self._row([P[t]] + [C[t] for C in children], [1.0] + [-1.0] * m, 1.0 - m, np.inf)
        return P

    def _disj(self, children: list[np.ndarray]) -> np.ndarray:
        P = self._vars("or")
        for t in range(self.N + 1):
            for C in children:
                self._row([P[t], C[t]], [1.0, -1.0], 0.0, np.inf)
            self._row([P[t]] + [C[t] for C in children], [1.0] + [-1.0] * len(children), -np.inf, 0.0)
        return P

    def _window(self, t: int, a: int, b: int | None) -> range:
        hi = self.N if b is None else min(t + b, self.N)
        return range(t + a, hi + 1)

    def _eventually(self, f: Eventually) -> np.ndarray:
        a, b = f.interval.steps(self.dt)
        C = self.truth(f.arg)
        P = self._vars("F")
        for t in range(self.N + 1):
            w = list(self._window(t, a, b))
            if not w:
                self.model.set_bounds(P[[t]], 0.0, 0.0)
                continue
            for tau in w:
                self._row([P[t], C[tau]], [1.0, -1.0], 0.0, np.inf)
            self._row([P[t]] + [C[tau] for tau in w], [1.0] + [-1.0] * len(w), -np.inf, 0.0)
        return P

    def _always(self, f: Always) -> np.ndarray:
        a, b = f.interval.steps(self.dt)
        C = self.truth(f.arg)
        P = self._vars("G")
        for t in range(self.N + 1):
            if b is not None and t + b > self.N:
                self.model.set_bounds(P[[t]], 0.0, 0.0)
                continue
            w = list(self._window(t, a, b))
            if not w:
                self.model.set_bounds(P[[t]], 1.0, 1.0)
                continue
            for tau in w:
                self._row([P[t], C[tau]], [1.0, -1.0], -np.inf, 0.0)
            self._row([P[t]] + [C[tau] for tau in w], [1.0] + [-1.0] * len(w), 1.0 - len(w), np.inf)
        return P

    def _until(self, Pp: np.ndarray, Pq: np.ndarray, interval) -> np.ndarray:
        a, b = interval.steps(self.dt)
        P = self._vars("U")
        for t in range(self.N + 1):
            w = list(self._window(t, a, b))
            if not w:
                self.model.set_bounds(P[[t]], 0.0, 0.0)
                continue
            A = self.model.add_variables(len(w), 0.0, 1.0, name="until_a", quantum=1.0)
            for idx, j in enumerate(w):
                self._row([A[idx], Pq[j]], [1.0, -1.0], -np.inf, 0.0)
                for k in range(t, j):
                    self._row([A[idx], Pp[k]], [1.0, -1.0], -np.inf, 0.0)
                ks = list(range(t, j))
                self._row([A[idx], Pq[j]] + [Pp[k] for k in ks], [1.0, -1.0] + [-1.0] * len(ks), -float(j - t), np.inf)
                self._row([P[t], A[idx]], [1.0, -1.0], 0.0, np.inf)
            self._row([P[t]] + list(A), [1.0] + [-1.0] * len(w), -np.inf, 0.0)
        return P

    # ----------------------------------------------------------------- atoms
    def _atom(self, name: str) -> np.ndarray:
        region = self.ctx.problem.regions[name]
        pieces = [self._piece(region, i) for i in range(len(region.pieces))]
        return pieces[0] if len(pieces) == 1 else self._disj(pieces)

    def _piece(self, region, idx: int) -> np.ndarray:
        piece = region.pieces[idx]
        H, k0 = piece.H, piece.k
        F = H.shape[0]
        eps = self.ctx.options.clearance
        times = np.arange(self.N + 1)
        Z = self.model.add_binaries((self.N + 1, F), name=f"z_{region.name}")
        k = k0[None, :] + ((times[:, None] * self.dt) * region.velocity[None, :]) @ H.T  # (T, F)
        lo, hi = self.box
        top = np.where(H > 0, H * hi, H * lo).sum(axis=1)[None, :]
        bot = np.where(H > 0, H * lo, H * hi).sum(axis=1)[None, :]
        M1 = np.maximum(top - k, 0.0) + 1.0
        M2 = np.maximum(k + eps - bot, 0.0) + 1.0
        P = self.ctx.position_cols(times)  # (T, 2)
        cols = np.concatenate([np.repeat(P[:, None, :], F, axis=1), Z[:, :, None]], axis=2).reshape(-1, 3)
        Hr = np.broadcast_to(H[None], (self.N + 1, F, 2))
        # h . p + M1 z <= k + M1 (k tightened by the solver margin, see encoders.encoding.context)
        self.model.add_rows(
            cols, np.concatenate([Hr, M1[..., None]], axis=2).reshape(-1, 3),
            hi=(k - SOLVER_MARGIN + M1).ravel(), name="paper_in",
        )
        # h . p + M2 z >= k + eps
        self.model.add_rows(cols, np.concatenate([Hr, M2[..., None]], axis=2).reshape(-1, 3), lo=(k + eps).ravel(),
                            name="paper_out")
        return self._conj([Z[:, f] for f in range(F)])
