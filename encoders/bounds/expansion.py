"""Expanding one open box of the task bound's branch and bound: branch it, solve its children's LPs.

An open box (bound v, LP trajectory x) of dwell starts s_i in [lo_i, hi_i] is expanded
(:meth:`Expander.expand`) in one of three ways:

* **a task not done**: some task i has no start s in its box from which x dwells in R_i.
  Its box is split in two, [lo_i, m] and [m + 1, hi_i] (:func:`_branch`: the task farthest
  from dwelling with any start of its box, split after the start that comes closest, kept
  within the middle half so that both children shrink), and each child is tightened by the
  orders s_j >= s_i + g (:meth:`Expander.propagate`; an empty box is dropped);
* **every task done, an avoided region cut**: with obstacle branching, the segment that cuts
  deepest into an always-avoided region's convex piece (F faces) gives F children, each with
  both ends of that segment beyond one face;
* **a leaf**: x does every task and avoids the regions, so it is a trajectory of the
  relaxation and v is the box's optimum.

Each child's LP is a relaxation of its part of the parent's box, so its value is at least the
parent's (kept as max(child, parent)); children not below the best leaf are pruned. Only
round-off can leave a box that cannot be split (one start and the dwell still not met, or the
same side twice): its bound is kept as a floor of the search. A child's LP starts from its
parent's basis, which only the process that solved the parent has (:func:`pick_own` gives each
process, among the boxes near the smallest, the ones it solved).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

import numpy as np

from encoders.bounds.relaxation import BoxLp

__all__ = ["Expander", "Expansion", "pick_own", "HERE", "AFFINITY", "OWN_SCAN", "BASES_KEPT"]

#: relative bound difference within which a process is given a box it solved over the smallest
AFFINITY = 0.02
#: how many entries after the smallest :func:`pick_own` looks at
OWN_SCAN = 8
#: the owner (:func:`pick_own`) of the boxes whose LPs the search's own process solved
HERE = -1
#: LP bases kept for the open boxes whose LPs this process solved (a few KB each)
BASES_KEPT = 20_000


def _dwell_violation(rel: BoxLp, x: np.ndarray, j: int, lo: int, hi: int) -> np.ndarray:
    """For each start s of [lo, hi]: how far (metres, >= 0) the LP trajectory is from dwelling
    in task j's piece from s on (the largest face violation over the dwell samples)."""
    task = rel.tasks[j]
    m = np.max(x[rel.P] @ task.piece.H.T - task.piece.k, axis=1)
    L = task.length
    return np.array([max(float(m[s : s + L].max()), 0.0) for s in range(lo, hi + 1)])


def _branch(rel: BoxLp, x: np.ndarray, boxes, violated: list[int]) -> tuple[int, int]:
    """(task, split sample): the violated task whose trajectory is farthest from dwelling with
    any start of its box, split after the start that comes closest (kept within the middle
    half of the box, so that both children shrink): fewer boxes than splitting the widest box
    in the middle, since the split follows where the trajectory fails."""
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


class Expander:
    """The step of the branch and bound that costs: branch an open box and solve the LPs of its
    children. Holds the relaxation's LP, the orders between dwell starts and the LP bases of
    the boxes it solved (:attr:`bases`); it pickles (the LP is rebuilt cold, without bases),
    so that worker processes can expand boxes too (:mod:`encoders.bounds.workers`)."""

    def __init__(self, rel: BoxLp, orders: list[tuple[int, int, int]]) -> None:
        self.rel = rel
        self.orders = orders
        #: (boxes, sides) -> the LP bases of a box whose LP this process solved: its children
        #: start from them (a few dual simplex iterations instead of a restart from the last LP
        #: solved, with the devex pricing of :mod:`encoders.bounds.block_lp`)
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

