"""Task-structure lower bounds: best-first branch and bound on the dwell starts of the relaxation.

The big-M MILP's LP relaxation says almost nothing about *when* the tasks are done (its root
bound is ~0 while plans cost ~9 on the double integrator), so the solvers cannot prove a gap.
This module computes a lower bound that *is* valid for the exact MILP, from the task structure
alone: the optimum of the obstacle-free relaxation of :mod:`encoders.bounds.relaxation`, over
all dwell starts.

**The bound.** The root box holds every task's possible starts [first_i, last_i]. The open
boxes form a tree whose leaves cover the root box, each with the value of its LP
(:class:`~encoders.bounds.relaxation.BoxLp`), a lower bound on the relaxation over that box, and
children are at least their parent (:mod:`encoders.bounds.expansion`). Hence

    LB = min(smallest open bound, best leaf, floors)

is a lower bound on the relaxation's optimum and so on the MILP's, at every moment of the
search, and it only rises. The search pops the smallest open bound and expands it (best
first); it stops when the best leaf is within ``gap`` of the smallest open bound (status
``optimal``), when the relaxation has no leaf at all (``infeasible``: neither has the MILP),
or at a time, node or memory limit (``limit``, with the LB so far). Boxes of disjoint regions
that overlap in time make the LP infeasible and are pruned. The bound reported is lowered by
:data:`BOUND_SAFETY` relatively, for the LPs' round-off.

A mirror symmetry of the relaxation (:mod:`encoders.bounds.symmetry`) lets the search keep only
the boxes where a task's dwell comes before its image's, half of them. With ``workers`` = K > 1
the boxes are expanded by K processes: this one and K - 1 workers (:mod:`encoders.bounds.workers`);
every box below the optimum has to be expanded whatever the order, so the bound is the same
(within the gap) and only the order of the boxes may change.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from encoders.bounds.expansion import HERE, Expander, Expansion, pick_own
from encoders.bounds.relaxation import BoxLp, DwellTask, TaskRelaxation, task_relaxation
from encoders.bounds.symmetry import find_mirror
from encoders.bounds.workers import ExpansionPool
from encoders.encoding.problem import PlanningProblem
from encoders.encoding.safety import always_avoided
from encoders.mtl.nnf import to_nnf

__all__ = ["TaskBoundSearch", "TaskBound", "task_bound", "trajectory_at_starts", "encoding_options"]

#: the bound reported is lowered by this relative amount (LP round-off); it stays valid
BOUND_SAFETY = 1e-7
#: with workers > 1, the search starts its worker processes once it has run this long (s). A
#: worker takes a fraction of a second of a core to start; with K processes on K cores it starts
#: on a core the search leaves idle, so only the smallest searches (done in a fraction of a
#: second) are spared it
PARALLEL_AFTER = 0.25
#: seconds this process waits for a worker's expansion when it does not expand boxes itself
EXPAND_WAIT = 0.05
#: memory for the open boxes (bytes, about: each keeps its LP trajectory); the search stops
#: with the bound so far (status ``limit``) rather than grow past it
OPEN_BYTES = 1e9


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
    # the time limit covers building the relaxation too (its reach LPs grow with the horizon)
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
    still cuts through one (with the starts fixed, few boxes: far quicker than leaving the sides
    to a MILP restricted to the starts alone). Its bound holds for those starts only."""
    relax = relaxation or task_relaxation(problem)
    if starts is None or len(starts) != len(relax.tasks):
        raise ValueError(f"expected {len(relax.tasks)} dwell starts, got {starts!r}")
    tasks = [dataclasses.replace(t, first=int(s), last=int(s)) for t, s in zip(relax.tasks, starts, strict=False)]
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
    (the same bound); the moving avoided regions it has no image for are left out (listed in
    ``dropped``), the bound stays valid. ``mirror`` is the symmetry used, or None. ``workers``
    = K > 1: once a run has taken :data:`PARALLEL_AFTER` s, K - 1 worker processes
    (:mod:`encoders.bounds.workers`) expand boxes beside this one; the bound is the same
    (within the gap), the order of the boxes and so their count may differ a little from run
    to run. With :attr:`expand_here` False this process only keeps the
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
        avoided = always_avoided(to_nnf(problem.spec), problem.dt, problem.horizon) if obstacles else {}
        self.mirror = find_mirror(relax, avoided) if symmetry else None
        skip = frozenset(self.mirror.dropped) if self.mirror is not None else frozenset()
        kept = {name: window for name, window in avoided.items() if name not in skip}  # a relaxation still
        self.rel = BoxLp(relax, avoided=kept if obstacles else None, intersample=intersample,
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
                         inputs=inputs, starts=starts, tasks=self.tasks, nodes=self.nodes,
                         lps=rel.lp.solves + self.lps_elsewhere,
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


def _pop(heap: list, i: int):
    """Remove and return entry i of the heap (0: the smallest)."""
    if i == 0:
        return heapq.heappop(heap)
    last = heap.pop()
    if i == len(heap):
        return last
    got, heap[i] = heap[i], last
    heapq._siftup(heap, i)  # the standard library's own re-heapify of one entry
    heapq._siftdown(heap, 0, i)
    return got
