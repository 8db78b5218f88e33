"""Inter-sample safety for the regions the specification always avoids.

The sampled semantics only looks at x(0..N): a fast vehicle could cut the corner of an
obstacle between two samples. For every region O that a top-level conjunct ``G[a,b] !O`` of
the (NNF) specification avoids, each segment between consecutive samples s, s+1 of the window
is kept clear by requiring both ends beyond the *same* face f of each convex piece of O:

    h_f . p(s)   >= k_f(s)   + eps
    h_f . p(s+1) >= k_f(s+1) + eps        (for a moving O, each end at its own time)

with one binary per crossable face and segment, sum_f d_f >= 1. For a static piece the segment
lies in the open halfspace, so it misses the piece. For a piece moving at constant velocity v,
in the piece's own frame the vehicle moves along the segment from p(s) - v s dt to
p(s+1) - v (s+1) dt, whose ends are beyond the fixed face, so the whole relative segment is:
the straight-line motion between the samples never touches the moving obstacle either. These
constraints imply the sampled ones, which the temporal encoding then skips.
"""

from __future__ import annotations

import numpy as np

from encoders.encoding.context import ModelContext
from encoders.milp.linarray import LinArray
from encoders.mtl.syntax import Always, And, Atom, Formula, Not


def always_avoided(spec: Formula, dt: float, horizon: int) -> dict[str, tuple[int, int]]:
    """Regions avoided by a top-level ``G[a,b]`` conjunct: name -> (first, last) sample."""
    conjuncts = spec.args if isinstance(spec, And) else (spec,)
    out: dict[str, tuple[int, int]] = {}
    for c in conjuncts:
        if not isinstance(c, Always):
            continue
        a, b = c.interval.steps(dt)
        last = horizon if b is None else b
        if last > horizon:
            continue  # G cannot hold at all; the temporal encoding says so
        body = c.arg.args if isinstance(c.arg, And) else (c.arg,)
        for lit in body:
            if isinstance(lit, Not) and isinstance(lit.arg, Atom):
                name = lit.arg.name
                lo, hi = out.get(name, (a, last))
                # merge overlapping windows conservatively: keep the union only if they touch
                if name in out and (a > hi + 1 or last < lo - 1):
                    continue
                out[name] = (min(lo, a), max(hi, last))
    return out


def add_intersample_constraints(
    ctx: ModelContext, avoided: dict[str, tuple[int, int]]
) -> dict[str, np.ndarray]:
    """Segment constraints for every avoided region; returns, per region, the samples covered."""
    covered: dict[str, np.ndarray] = {}
    eps = ctx.options.clearance
    dt = ctx.dt
    for name, (first, last) in avoided.items():
        region = ctx.problem.regions[name]
        s0 = max(first, ctx.start)
        s1 = min(last, ctx.end)
        if s1 <= s0:
            continue
        seg = np.arange(s0, s1)  # segment (s, s+1)
        mask = np.zeros(ctx.horizon + 1, dtype=bool)
        mask[s0 : s1 + 1] = True
        covered[name] = mask
        lo0, hi0 = ctx.position_box(seg)
        lo1, hi1 = ctx.position_box(seg + 1)
        for piece in region.pieces:
            H = piece.H
            k0 = piece.k[None, :] + ((seg[:, None] * dt) * region.velocity[None, :]) @ H.T
            k1 = piece.k[None, :] + (((seg[:, None] + 1) * dt) * region.velocity[None, :]) @ H.T
            top0 = np.where(H[None] > 0, H[None] * hi0[:, None], H[None] * lo0[:, None]).sum(axis=2)
            top1 = np.where(H[None] > 0, H[None] * hi1[:, None], H[None] * lo1[:, None]).sum(axis=2)
            bot0 = np.where(H[None] > 0, H[None] * lo0[:, None], H[None] * hi0[:, None]).sum(axis=2)
            bot1 = np.where(H[None] > 0, H[None] * lo1[:, None], H[None] * hi1[:, None]).sum(axis=2)
            can = (top0 >= k0 + eps - 1e-9) & (top1 >= k1 + eps - 1e-9)
            sure = (bot0 >= k0 + eps) & (bot1 >= k1 + eps)
            done = np.any(sure, axis=1)
            can &= ~done[:, None]
            n_opts = can.sum(axis=1)
            ones = LinArray.constant(seg.size, 1.0)
            impossible = (n_opts == 0) & ~done
            if np.any(impossible):
                ctx.forbid(ones.take(impossible),
                           f"the segment after t={seg[impossible][0] * dt:g} s cannot avoid {name}")
            single = np.flatnonzero(n_opts == 1)
            if single.size:
                f = np.argmax(can[single], axis=1)
                en = ones.take(single)
                ctx.enabled_halfspaces(seg[single], -H[f], -(k0[single, f] + eps), en, f"seg_{name}")
                ctx.enabled_halfspaces(seg[single] + 1, -H[f], -(k1[single, f] + eps), en, f"seg_{name}")
            oi, of = np.nonzero(can & (n_opts[:, None] > 1))
            if oi.size:
                d = ctx.selector(oi.size, ones, oi, f"segface_{name}")
                en = LinArray.of_vars(d)
                ctx.enabled_halfspaces(seg[oi], -H[of], -(k0[oi, of] + eps), en, f"seg_{name}")
                ctx.enabled_halfspaces(seg[oi] + 1, -H[of], -(k1[oi, of] + eps), en, f"seg_{name}")
    return covered
