"""The default temporal encoding: by polarity, with binaries only at disjunctions.

The formula is in negation normal form, so every subformula occurs positively and only one
direction of each equivalence is needed: an *enabling literal* e (an affine expression of
binaries, or the constant 1) is attached to each request "phi at sample t", and the encoding
guarantees  e = 1  =>  phi holds at t.

* ``p & q`` forwards e to both children (no variable at all);
* ``p | q`` and ``F[a,b] p`` create one binary per option that is still possible at that
  sample (see :mod:`encoders.encoding.static_truth`): sum d <= 1 and sum d >= e, and forward d_j to option j;
  a certain option makes the request free, no possible option forbids e;
* ``G[a,b] p`` forwards e to p at every sample of the window (e <= 0 when t + b > N);
* ``p U[a,b] q``: one binary c_s per candidate end s; q at s gets c_s and p at k gets
  sum_{s > k} c_s (which is 0 or 1, as the c_s of one request are exclusive);
* ``p R[a,b] q``: one binary per release sample k (p holds at k) plus one for "never"; q at s
  gets never + sum_{k >= s} r_k;
* ``X p`` shifts; constants and ``HorizonEnds`` are known at each t;
* a literal ``A`` (inside a convex piece) is the face rows a . p <= b enabled by e; a
  non-convex region is a disjunction of its pieces; ``!A`` is, for each convex piece, a
  disjunction over the faces that can be crossed: a . p >= b + clearance enabled by d_f.

Requests are processed top-down in topological order of the formula DAG (equal subformulas
are one node), so every (subformula, sample) is encoded once: requests for the same sample
whose enables come from one exclusive selector are merged into the sum of the distinct
binaries; otherwise a continuous z in [0, 1] with z >= e_j is created.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from encoders.encoding.context import SOLVER_MARGIN, ModelContext
from encoders.encoding.problem import EncodingError
from encoders.encoding.static_truth import StaticTruth
from encoders.milp.linarray import LinArray
from encoders.mtl.syntax import (
    Always,
    And,
    Atom,
    Const,
    Eventually,
    Formula,
    HorizonEnds,
    Next,
    Not,
    Or,
    Release,
    Until,
    children,
)


@dataclass
class _Request:
    times: np.ndarray  # (T,) int
    enable: LinArray  # (T,)
    group: np.ndarray  # (T,) int: exclusive group of the enable, -1 if none


def topological(root: Formula) -> list[Formula]:
    """Nodes of the formula DAG, every parent before its children."""
    order: list[Formula] = []
    seen: set[Formula] = set()

    def visit(f: Formula) -> None:
        if f in seen:
            return
        seen.add(f)
        for c in children(f):
            visit(c)
        order.append(f)

    visit(root)
    return order[::-1]


class PolarityEncoder:
    """Encodes an NNF formula into ``ctx.model``; see the module docstring."""

    def __init__(self, ctx: ModelContext, static: StaticTruth, skip_literals: dict[str, np.ndarray] | None = None):
        self.ctx = ctx
        self.static = static
        self.model = ctx.model
        self.N = ctx.horizon
        self.dt = ctx.dt
        self.requests: dict[Formula, list[_Request]] = defaultdict(list)
        self._group = 0
        # literal -> bool array over samples where its rows are emitted elsewhere (inter-sample)
        self.skip_literals = skip_literals or {}

    def new_groups(self, count: int) -> np.ndarray:
        g = np.arange(self._group, self._group + count)
        self._group += count
        return g

    def request(self, f: Formula, times: np.ndarray, enable: LinArray, group: np.ndarray) -> None:
        if len(times):
            self.requests[f].append(_Request(np.asarray(times, dtype=np.int64), enable, np.asarray(group)))

    def encode(self, root: Formula) -> None:
        self.request(root, np.array([0]), LinArray.constant(1, 1.0), np.array([-1]))
        for node in topological(root):
            reqs = self.requests.pop(node, [])
            if not reqs:
                continue
            times, enable, group = self._merge(reqs)
            keep = ~(enable.is_constant & (enable.const <= 0.0))
            if not np.any(keep):
                continue
            times, enable, group = times[keep], enable.take(keep), group[keep]
            # certain requests need nothing; impossible ones forbid their enable
            poss = self.static.possible(node)[times]
            cert = self.static.certain(node)[times]
            if np.any(~poss):
                self.ctx.forbid(enable.take(~poss), f"{node} cannot hold at t={times[~poss][0] * self.dt:g} s")
            live = poss & ~cert
            if not np.any(live):
                continue
            self._encode_node(node, times[live], enable.take(live), group[live])

    # ----------------------------------------------------------------- merging
    def _merge(self, reqs: list[_Request]) -> tuple[np.ndarray, LinArray, np.ndarray]:
        times = np.concatenate([r.times for r in reqs])
        enable = LinArray.concat([r.enable for r in reqs])
        group = np.concatenate([r.group for r in reqs])
        uniq, inverse, counts = np.unique(times, return_inverse=True, return_counts=True)
        if np.all(counts == 1):
            order = np.argsort(times)
            return times[order], enable.take(order), group[order]
        out_const = np.zeros(uniq.size)
        out_terms: list[tuple[list[int], list[float]]] = []
        out_group = np.full(uniq.size, -1)
        order = np.argsort(inverse, kind="stable")
        bounds = np.concatenate([[0], np.cumsum(counts)])
        z_rows: list[tuple[int, int]] = []  # (output index, entry index) for z >= e rows
        for u in range(uniq.size):
            entries = order[bounds[u] : bounds[u + 1]]
            if entries.size == 1:
                e = entries[0]
                out_const[u] = enable.const[e]
                nz = enable.coefs[e] != 0
                out_terms.append((list(enable.cols[e][nz]), list(enable.coefs[e][nz])))
                out_group[u] = group[e]
                continue
            consts = enable.const[entries]
            if np.any(enable.is_constant[entries] & (consts >= 1.0)):
                out_const[u] = 1.0
                out_terms.append(([], []))
                continue
            g = group[entries]
            pure = np.all(consts == 0.0) and np.all((enable.coefs[entries] == 0) | (enable.coefs[entries] == 1))
            if pure and g[0] >= 0 and np.all(g == g[0]):
                cols = sorted(set(enable.cols[entries][enable.coefs[entries] == 1].tolist()))
                out_terms.append((cols, [1.0] * len(cols)))
                out_group[u] = g[0]
                continue
            out_terms.append(([-1], [1.0]))  # placeholder for z
            z_rows.extend((u, e) for e in entries)
        # create the merged z variables
        need_z = [u for u, (c, _) in enumerate(out_terms) if c == [-1]]
        if need_z:
            z = self.model.add_variables(len(need_z), 0.0, 1.0, name="merge", quantum=1.0)
            zmap = dict(zip(need_z, z.tolist()))
            for u in need_z:
                out_terms[u] = ([zmap[u]], [1.0])
            ent = np.array([e for _, e in z_rows])
            zc = np.array([zmap[u] for u, _ in z_rows])[:, None]
            sub = enable.take(ent)
            # z - e >= 0  <=>  z - sum coef var >= const
            self.model.add_rows(np.hstack([zc, sub.cols]), np.hstack([np.ones((len(ent), 1)), -sub.coefs]),
                                lo=sub.const, name="merge_ge")
        width = max((len(c) for c, _ in out_terms), default=0)
        cols = np.zeros((uniq.size, width), dtype=np.int64)
        coefs = np.zeros((uniq.size, width))
        for u, (c, v) in enumerate(out_terms):
            cols[u, : len(c)] = c
            coefs[u, : len(v)] = v
        return uniq, LinArray(out_const, cols, coefs), out_group

    # ---------------------------------------------------------------- operators
    def _encode_node(self, node: Formula, times: np.ndarray, en: LinArray, group: np.ndarray) -> None:
        if isinstance(node, Atom):
            self._inside(node, times, en, group)
        elif isinstance(node, Not):
            if not isinstance(node.arg, Atom):
                raise EncodingError(f"formula not in negation normal form at {node}")
            self._outside(node.arg, times, en)
        elif isinstance(node, And):
            for c in node.args:
                self.request(c, times, en, group)
        elif isinstance(node, Or):
            self._choice(times, en, group, [(c, times) for c in node.args], "or")
        elif isinstance(node, Eventually):
            a, b = node.interval.steps(self.dt)
            self._eventually(node.arg, a, b, times, en, group)
        elif isinstance(node, Always):
            a, b = node.interval.steps(self.dt)
            self._always(node.arg, a, b, times, en, group)
        elif isinstance(node, Until):
            a, b = node.interval.steps(self.dt)
            self._until(node, a, b, times, en, group)
        elif isinstance(node, Release):
            a, b = node.interval.steps(self.dt)
            self._release(node, a, b, times, en)
        elif isinstance(node, Next):
            self.request(node.arg, times + 1, en, group)  # t = N was ruled out statically
        elif isinstance(node, (Const, HorizonEnds)):
            pass  # constants are fully decided by the static analysis
        else:
            raise EncodingError(f"cannot encode {type(node).__name__}")

    def _window(self, t: int, a: int, b: int | None) -> np.ndarray:
        hi = self.N if b is None else min(t + b, self.N)
        return np.arange(t + a, hi + 1)

    def _choice(self, times: np.ndarray, en: LinArray, group: np.ndarray, options_per: list, name: str) -> None:
        """Disjunction: for each request i, one of the options (formula, time) must hold."""
        # options_per: list of (formula, times array aligned with requests)
        opts_f, opts_t, opts_i = [], [], []
        for f, ts in options_per:
            for i, t in enumerate(ts):
                opts_f.append(f)
                opts_t.append(int(t))
                opts_i.append(i)
        self._disjunction(times, en, group, opts_f, np.array(opts_t), np.array(opts_i), name)

    def _disjunction(self, times, en, group, opts_f, opts_t, opts_i, name) -> None:
        """Generic selector over options (formula opts_f[j] at sample opts_t[j]) of request opts_i[j]."""
        if not len(opts_f):
            self.ctx.forbid(en, f"no option for {name}")
            return
        possible = np.array([self.static.possible(f)[t] for f, t in zip(opts_f, opts_t)])
        certain = np.array([self.static.certain(f)[t] for f, t in zip(opts_f, opts_t)])
        done = np.zeros(len(times), dtype=bool)
        done[opts_i[certain]] = True
        keep = possible & ~done[opts_i]
        n_opts = np.bincount(opts_i[keep], minlength=len(times))
        none = (n_opts == 0) & ~done
        if np.any(none):
            self.ctx.forbid(en.take(none), f"no option of {name} can hold")
        single = keep & (n_opts[opts_i] == 1)
        multi = keep & (n_opts[opts_i] > 1)
        for j in np.flatnonzero(single):
            i = opts_i[j]
            self.request(opts_f[j], np.array([opts_t[j]]), en.take(np.array([i])), group[[i]])
        if np.any(multi):
            idx = np.flatnonzero(multi)
            d = self.ctx.selector(idx.size, en, opts_i[idx], name)
            groups = self.new_groups(len(times))
            by_formula: dict[Formula, list[int]] = defaultdict(list)
            for k, j in enumerate(idx):
                by_formula[opts_f[j]].append(k)
            for f, ks in by_formula.items():
                ks = np.array(ks)
                self.request(f, opts_t[idx[ks]], LinArray.of_vars(d[ks]), groups[opts_i[idx[ks]]])

    def _eventually(self, arg, a, b, times, en, group) -> None:
        opts_f, opts_t, opts_i = [], [], []
        for i, t in enumerate(times):
            for s in self._window(int(t), a, b):
                opts_f.append(arg)
                opts_t.append(int(s))
                opts_i.append(i)
        self._disjunction(
            times, en, group, opts_f, np.array(opts_t, dtype=np.int64), np.array(opts_i, dtype=np.int64), "eventually"
        )

    def _always(self, arg, a, b, times, en, group) -> None:
        for i, t in enumerate(times):
            w = self._window(int(t), a, b)
            if w.size:
                self.request(arg, w, en.take(np.full(w.size, i)), np.full(w.size, group[i]))

    def _until(self, node: Until, a, b, times, en, group) -> None:
        p, q = node.left, node.right
        poss_q = self.static.possible(q)
        cert_q = self.static.certain(q)
        poss_p = self.static.possible(p)
        cert_p = self.static.certain(p)
        for i, t in enumerate(times):
            t = int(t)
            e_i = en.take(np.array([i]))
            w = self._window(t, a, b)
            # candidate end s: q possible at s and p possible on t..s-1
            prefix_ok = np.array([np.all(poss_p[t:s]) for s in w], dtype=bool)
            cand = w[poss_q[w] & prefix_ok]
            if cand.size == 0:
                self.ctx.forbid(e_i, f"{node} cannot hold")
                continue
            if any(cert_q[s] and np.all(cert_p[t:s]) for s in cand):
                continue
            if cand.size == 1:
                s = int(cand[0])
                self.request(q, np.array([s]), e_i, group[[i]])
                if s > t:
                    self.request(p, np.arange(t, s), e_i.take(np.zeros(s - t, dtype=int)), np.full(s - t, group[i]))
                continue
            cvars = self.ctx.selector(cand.size, e_i, np.zeros(cand.size, dtype=np.int64), "until")
            g = self.new_groups(1)[0]
            self.request(q, cand, LinArray.of_vars(cvars), np.full(cand.size, g))
            ks = np.arange(t, int(cand[-1]))
            if ks.size:
                # enable of p at k: sum of c_s with s > k
                mask = cand[None, :] > ks[:, None]
                cols = np.where(mask, cvars[None, :], 0)
                self.request(p, ks, LinArray(np.zeros(ks.size), cols, mask.astype(float)), np.full(ks.size, g))

    def _release(self, node: Release, a, b, times, en) -> None:
        p, q = node.left, node.right
        poss_p = self.static.possible(p)
        for i, t in enumerate(times):
            t = int(t)
            e_i = en.take(np.array([i]))
            w = self._window(t, a, b)
            if w.size == 0:
                continue  # nothing to guard: holds
            last = int(w[-1])
            # release samples k in [t, last-1] where p may hold; option "never" = -1
            ks = np.array([k for k in range(t, last) if poss_p[k]], dtype=np.int64)
            if ks.size == 0:
                self.request(q, w, e_i.take(np.zeros(w.size, dtype=int)), np.full(w.size, -1))
                continue
            r = self.ctx.selector(ks.size + 1, e_i, np.zeros(ks.size + 1, dtype=np.int64), "release")
            never, rk = r[0], r[1:]
            g = self.new_groups(1)[0]
            self.request(p, ks, LinArray.of_vars(rk), np.full(ks.size, g))
            # q at s: never + sum_{k >= s} r_k
            mask = ks[None, :] >= w[:, None]
            cols = np.hstack([np.full((w.size, 1), never), np.where(mask, rk[None, :], 0)])
            coefs = np.hstack([np.ones((w.size, 1)), mask.astype(float)])
            self.request(q, w, LinArray(np.zeros(w.size), cols, coefs), np.full(w.size, g))

    # ----------------------------------------------------------------- literals
    def _inside(self, atom: Atom, times, en, group) -> None:
        region = self.ctx.problem.regions[atom.name]
        inwin = (times > self.ctx.start) & (times <= self.ctx.end)
        times, en, group = times[inwin], en.take(inwin), group[inwin]
        if times.size == 0:
            return
        if len(region.pieces) == 1:
            self._piece_rows(region, 0, times, en)
            return
        # a disjunction over the convex pieces
        opts_i = np.repeat(np.arange(times.size), len(region.pieces))
        opts_p = np.tile(np.arange(len(region.pieces)), times.size)
        possible = np.array([self._piece_possible(region, p, times[i]) for i, p in zip(opts_i, opts_p)])
        n_opts = np.bincount(opts_i[possible], minlength=times.size)
        if np.any(n_opts == 0):
            self.ctx.forbid(en.take(n_opts == 0), f"{atom.name} cannot be reached")
        single = possible & (n_opts[opts_i] == 1)
        for j in np.flatnonzero(single):
            self._piece_rows(region, opts_p[j], times[[opts_i[j]]], en.take(np.array([opts_i[j]])))
        multi = np.flatnonzero(possible & (n_opts[opts_i] > 1))
        if multi.size:
            d = self.ctx.selector(multi.size, en, opts_i[multi], f"piece_{atom.name}")
            for k, j in enumerate(multi):
                self._piece_rows(region, opts_p[j], times[[opts_i[j]]], LinArray.of_vars(d[[k]]))

    def _piece_possible(self, region, piece_idx, t) -> bool:
        piece = region.pieces_at(t * self.dt)[piece_idx]
        lo, hi = self.ctx.position_box(np.array([t]))
        # box meets the piece iff no face separates them
        low = np.where(piece.H > 0, piece.H * lo, piece.H * hi).sum(axis=1)
        return bool(np.all(low <= piece.k - self.ctx.options.inset + 1e-9))

    def _piece_rows(self, region, piece_idx: int, times: np.ndarray, en: LinArray) -> None:
        H = region.pieces[piece_idx].H
        k0 = region.pieces[piece_idx].k
        F = H.shape[0]
        off = (times[:, None] * self.dt) * region.velocity[None, :]  # (T, 2)
        k = k0[None, :] + off @ H.T - max(self.ctx.options.inset, SOLVER_MARGIN)  # (T, F)
        ts = np.repeat(times, F)
        a = np.tile(H, (times.size, 1))
        self.ctx.enabled_halfspaces(ts, a, k.reshape(-1), en.take(np.repeat(np.arange(times.size), F)),
                                    f"in_{region.name}")

    def _outside(self, atom: Atom, times, en) -> None:
        region = self.ctx.problem.regions[atom.name]
        inwin = (times > self.ctx.start) & (times <= self.ctx.end)
        skip = self.skip_literals.get(atom.name)
        if skip is not None:
            inwin &= ~(skip[times] & en.is_constant & (en.const >= 1.0))
        times, en = times[inwin], en.take(inwin)
        if times.size == 0:
            return
        eps = self.ctx.options.clearance
        for piece in region.pieces:
            off = (times[:, None] * self.dt) * region.velocity[None, :]
            k = piece.k[None, :] + off @ piece.H.T  # (T, F)
            lo, hi = self.ctx.position_box(times)
            # face f can be crossed at t iff min over the box of h . p <= ... i.e. max(h.p) >= k + eps
            top = np.where(piece.H[None] > 0, piece.H[None] * hi[:, None], piece.H[None] * lo[:, None]).sum(axis=2)
            can = top >= k + eps - 1e-9  # (T, F)
            opts_i, opts_f = np.nonzero(can)
            n_opts = can.sum(axis=1)
            if np.any(n_opts == 0):
                self.ctx.forbid(en.take(n_opts == 0), f"cannot stay out of {atom.name}")
            one = np.flatnonzero(n_opts == 1)
            if one.size:
                f = np.argmax(can[one], axis=1)
                self.ctx.enabled_halfspaces(times[one], -piece.H[f], -(k[one, f] + eps), en.take(one),
                                            f"out_{atom.name}")
            many = n_opts[opts_i] > 1
            if np.any(many):
                oi, of = opts_i[many], opts_f[many]
                d = self.ctx.selector(oi.size, en, oi, f"face_{atom.name}")
                self.ctx.enabled_halfspaces(times[oi], -piece.H[of], -(k[oi, of] + eps), LinArray.of_vars(d),
                                            f"out_{atom.name}")
