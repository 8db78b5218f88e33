"""The task bound's worker processes (encoders.bounds.workers): the same bound as the search in
one process, a fallback to that search when a worker cannot start or dies, no process left
behind, and the decomposition that searches on while it solves the restricted MILP."""

from __future__ import annotations

import pickle
import sys
import time

import numpy as np
import pytest

import encoders.bounds.search as bounds
from encoders.bounds.decomposition import solve_with_task_bound
from encoders.encoding.encoder import encode
from encoders.encoding.problem import EncoderOptions
from encoders.solvers.backends import SolveSettings, get_backend
from tests.test_bench_prove import _walled

KW = dict(gap=0.0, obstacles=True, clearance=1e-3)


def _with_pool_up(problem, monkeypatch, workers: int = 2) -> bounds.TaskBoundSearch:
    """A search whose worker processes are started and ready (before most of its boxes)."""
    monkeypatch.setattr(bounds, "PARALLEL_AFTER", 0.0)
    search = bounds.TaskBoundSearch(problem, workers=workers, **KW)
    search.run(1e-6, obstacle_time=60)  # a node or so, and the pool is started
    assert search._pool is not None
    deadline = time.monotonic() + 60
    while not (search._pool.ready() or search._pool.failed) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert search._pool.ready(), search._pool.message
    return search


def test_the_expander_pickles_with_a_cold_lp(tmp_path):
    """What a worker gets: the relaxation's LP rebuilt from its data, which solves a box to the
    same value as the original."""
    search = bounds.TaskBoundSearch(_walled(tmp_path), **KW)
    copy = pickle.loads(pickle.dumps(search.expander))
    assert copy.rel.lp is not search.rel.lp and copy.rel.lp.memo.hits == 0
    root = search._propagate(tuple((t.first, t.last) for t in search.tasks))
    a, b = search.rel.solve_box(root), copy.rel.solve_box(root)
    assert a[0] == b[0] == "optimal" and a[1] == pytest.approx(b[1], rel=1e-9)


def test_children_from_the_parents_basis_have_the_values_of_a_cold_solve(tmp_path):
    """The warm start changes where the dual simplex starts, not the LP: a box expanded from
    its parent's basis, and the same box by a cold copy (no bases, fresh HiGHS instances),
    give the same children with the same values."""
    search = bounds.TaskBoundSearch(_walled(tmp_path), **KW)
    search.run(60, obstacle_time=60)
    warm = search.expander
    assert warm.bases  # the search kept the bases of the open boxes it solved
    node = next(n for n in search.heap if (n[2], n[3]) in warm.bases)
    cold = pickle.loads(pickle.dumps(warm))
    assert not cold.bases
    val, _, boxes, sides, x = node
    a = warm.expand(val, boxes, sides, x, None)
    b = cold.expand(val, boxes, sides, x, None)
    assert a.kind == b.kind and len(a.children) == len(b.children)
    for ca, cb in zip(a.children, b.children):
        assert ca[1:3] == cb[1:3] and ca[0] == pytest.approx(cb[0], rel=1e-7, abs=1e-9)


def test_workers_give_the_bound_of_the_search_in_one_process(tmp_path, monkeypatch):
    problem = _walled(tmp_path)
    alone = bounds.TaskBoundSearch(problem, **KW).run(60, obstacle_time=60)
    search = _with_pool_up(problem, monkeypatch)
    procs = list(search._pool._procs)
    tb = search.run(60, obstacle_time=60)
    assert search.lps_elsewhere > 0  # the workers did solve LPs
    assert tb.status == alone.status == "optimal"
    assert tb.bound == pytest.approx(alone.bound, rel=1e-7)
    assert tb.relaxed_objective == pytest.approx(alone.relaxed_objective, rel=1e-7)
    assert tb.lps >= search.lps_elsewhere
    # the search is over: its workers are told to go, and go
    assert search._pool is None
    deadline = time.monotonic() + 10
    while any(p.poll() is None for p in procs) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert all(p.poll() is not None for p in procs)


def test_a_worker_that_cannot_start_leaves_the_search_in_one_process(tmp_path, monkeypatch):
    problem = _walled(tmp_path)
    alone = bounds.TaskBoundSearch(problem, **KW).run(60, obstacle_time=60)
    monkeypatch.setattr(bounds, "PARALLEL_AFTER", 0.0)
    monkeypatch.setattr(sys, "executable", "/bin/false")  # the worker exits at once
    search = bounds.TaskBoundSearch(problem, workers=2, **KW)
    tb = search.run(60, obstacle_time=60)
    assert tb.status == "optimal" and tb.bound == pytest.approx(alone.bound, rel=1e-7)
    assert search.lps_elsewhere == 0


def test_a_worker_that_dies_gives_its_boxes_back(tmp_path, monkeypatch):
    problem = _walled(tmp_path)
    alone = bounds.TaskBoundSearch(problem, **KW).run(60, obstacle_time=60)
    search = _with_pool_up(problem, monkeypatch)
    search._pool._procs[0].kill()
    search._pool._procs[0].wait()
    tb = search.run(60, obstacle_time=60)
    assert search.workers == 1 and search._pool is None  # went on by itself
    assert tb.status == "optimal"
    assert tb.bound == pytest.approx(alone.bound, rel=1e-7)
    assert tb.relaxed_objective == pytest.approx(alone.relaxed_objective, rel=1e-7)


def test_an_interrupted_run_stops_with_a_valid_bound(tmp_path):
    problem = _walled(tmp_path)
    search = bounds.TaskBoundSearch(problem, **KW)
    search.interrupt()
    tb = search.run(60, obstacle_time=60)
    assert tb.status == "limit" and tb.nodes == 0  # stopped before its first box
    assert tb.bound == pytest.approx(search.root_bound, rel=1e-6)
    done = search.run(60, obstacle_time=60)  # the interrupt was for that run only
    assert done.status == "optimal" and tb.bound <= done.bound + 1e-9


def test_the_decomposition_searches_on_while_it_solves_the_restricted_milp(tmp_path, monkeypatch):
    """The obstacle branching gives up at once on its first run (the wall is in the way); with
    two threads the search goes on in the background (workers as soon as they are up) while
    the restricted MILP is solved, and the result is the one of the plain sequence."""
    problem = _walled(tmp_path)
    enc = encode(problem, EncoderOptions(task_bound="prove"))
    real = bounds.TaskBoundSearch.run
    runs = []

    def first_gives_up(self, time_limit=60.0, obstacle_time=None):
        runs.append(self)  # the decomposition's search first (then, maybe, the one at its starts)
        return real(self, time_limit, 1e-9 if len(runs) == 1 else obstacle_time)

    monkeypatch.setattr(bounds.TaskBoundSearch, "run", first_gives_up)
    monkeypatch.setattr(bounds, "PARALLEL_AFTER", 0.0)
    results = {}
    for threads in (1, 2):
        runs.clear()
        res, tb = solve_with_task_bound(enc, get_backend("scip"),
                                        SolveSettings(time_limit=60, relative_gap=0.01, threads=threads))
        assert "task bound continued" in res.message and runs.count(runs[0]) == 2
        assert res.status == "optimal" and enc.model.violation(res.x) <= 1e-6
        results[threads] = res
    assert results[2].objective == pytest.approx(results[1].objective, rel=0.01)
    assert results[2].bound <= results[2].objective + 1e-9
    assert np.isfinite(results[2].bound)


def test_a_pool_closed_while_starting_leaves_no_process(tmp_path):
    from encoders.bounds.workers import ExpansionPool

    search = bounds.TaskBoundSearch(_walled(tmp_path), **KW)
    pool = ExpansionPool(search.expander, 2)
    time.sleep(0.05)  # started, not ready (a worker takes ~0.5 s to import numpy and HiGHS)
    t = time.monotonic()
    pool.close()
    closing = time.monotonic() - t
    print(f"a starting pool closed in {closing * 1000:.0f} ms")
    # close() does not wait for the workers to finish starting (about 0.5 s each): a guard with room
    # for a loaded 2-core machine
    assert closing < 2.0 and not pool.ready()
    pool._thread.join(10)
    assert not pool._thread.is_alive()
    deadline = time.monotonic() + 10
    while any(p.poll() is None for p in pool._procs) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert all(p.poll() is not None for p in pool._procs)


def test_workers_must_be_a_positive_count(tmp_path):
    with pytest.raises(ValueError, match="workers"):
        bounds.TaskBoundSearch(_walled(tmp_path), workers=0)
