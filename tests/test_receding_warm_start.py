"""Tests of the warm start of the receding-horizon windows (encoders/solvers/warm_start.py and its
use in mission_server/planning/receding.py).

A window solved from the warm point must give the plan a window solved cold gives (same
objective at a tight gap, verified by the monitor), over consecutive windows; the warm point is
made for each window's own model, so a change of structure between windows (a task done, so
its binaries gone) never meets a point made for another model.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

import mission_server.planning.receding as receding
from encoders.milp.model import MilpModel
from encoders.mtl import holds
from encoders.regions import labels
from encoders.solvers.warm_start import complete_point
from mission_server.planning.receding import RecedingHorizonPlanner, RecedingSettings
from tests.test_receding import CLUTTERED, CORRIDOR, flown_and_planned, full_plan, nudged, scenario

# --------------------------------------------------------------------------- complete_point


def _either_or() -> tuple[MilpModel, np.ndarray, np.ndarray]:
    """x in [0, 10] either <= 2 (b = 1) or >= 8 (b = 0), cost x + 0.5 b."""
    m = MilpModel()
    x = m.add_variables(1, 0.0, 10.0, name="x")
    b = m.add_binaries(1)
    m.add_rows(np.c_[x, b], np.array([[1.0, 8.0]]), hi=10.0, name="low")  # b = 1 -> x <= 2
    m.add_rows(np.c_[x, b], np.array([[1.0, 8.0]]), lo=8.0, name="high")  # b = 0 -> x >= 8
    m.add_objective(x, 1.0)
    m.add_objective(b, 0.5)
    return m, x, b


def test_complete_point_keeps_the_choice_and_reoptimises_the_rest():
    m, x, b = _either_or()
    lb, ub = m.lower_bounds.copy(), m.upper_bounds.copy()
    partial = np.full(m.num_variables, np.nan)
    partial[x] = 9.0  # on the "high" side: b = 0, and the best x there is 8
    w = complete_point(m, partial)
    assert w is not None
    assert w.x[b][0] == 0 and w.x[x][0] == pytest.approx(8.0)
    assert w.objective == pytest.approx(8.0)
    assert m.violation(w.x) <= 1e-9
    np.testing.assert_array_equal(m.lower_bounds, lb)  # the model is left as it was
    np.testing.assert_array_equal(m.upper_bounds, ub)


def test_complete_point_relaxes_only_the_named_columns():
    m, x, b = _either_or()
    m.set_bounds(x, 3.0, 10.0)  # "measured" x >= 3: the low side is gone
    partial = np.full(m.num_variables, np.nan)
    partial[x] = 1.0  # the plan's choice (low side) is no longer possible from here
    assert complete_point(m, partial) is None  # clipped to 3: no binary fits
    w = complete_point(m, partial, relax=x)  # choose b at the plan's own x, re-solve from x >= 3
    assert w is None  # b = 1 forces x <= 2 < 3: the LP with that choice is infeasible
    partial[x] = 9.5
    w = complete_point(m, partial, relax=x)
    assert w is not None and w.x[b][0] == 0 and w.x[x][0] == pytest.approx(8.0)


def test_complete_point_rejects_a_partial_point_of_another_model():
    m, _, _ = _either_or()
    with pytest.raises(ValueError, match="variables"):
        complete_point(m, np.zeros(m.num_variables + 3))


# --------------------------------------------------------------------------- windows


def _step_both(sc, plan, ks, window: int, dy: float = 0.03):
    """Windows k in ``ks`` off the plan, solved warm and cold at a tight gap; the cold planner is
    given the warm planner's plan after every tick, so both see the same tail."""
    tight = dict(window=window, deadline=30.0, gap=1e-6, improvement="inline")
    warm = RecedingHorizonPlanner(sc, RecedingSettings(**tight), plan.states, plan.inputs)
    cold = RecedingHorizonPlanner(sc, RecedingSettings(**tight, warm_start=False), plan.states, plan.inputs)
    out = []
    for k in ks:
        x = nudged(warm.plan_states[k], dy=dy)
        history = warm.plan_positions()[:k]
        cold.plan_states, cold.plan_inputs = warm.plan_states.copy(), warm.plan_inputs.copy()
        rc = cold.make_step(k, x, history)
        rw = warm.make_step(k, x, history)
        out.append((k, history, rw, rc, warm))
    return out


@pytest.mark.parametrize("text, window", [(CORRIDOR, 8), (CLUTTERED, 10)])
def test_warm_windows_give_the_cold_windows_plans(text, window):
    sc = scenario(text)
    plan = full_plan(sc)
    for k, history, rw, rc, planner in _step_both(sc, plan, range(1, 7), window):
        assert rc.accepted and rw.accepted, (rc, rw)
        assert rw.kind == rc.kind == "window"
        assert rw.status == rc.status == "optimal"
        assert rw.warm_time > 0 and rc.warm_time == 0
        assert rw.objective == pytest.approx(rc.objective, rel=1e-5, abs=1e-7), k
        positions = flown_and_planned(planner, history, k)
        assert holds(sc.spec, labels(sc.regions, positions, sc.dt), sc.dt)


@pytest.mark.parametrize("text, window", [(CORRIDOR, 8), (CLUTTERED, 10)])
def test_the_milp_after_a_tick_reaches_the_windows_optimum_and_starts_the_next_tick(text, window):
    """Improvement "background": each tick's plan is its warm point (no solve in the tick), the
    window MILP after it reaches the same optimum as the MILP inside a cold tick, and the next
    tick starts from what it found; every plan passes the monitor."""
    sc = scenario(text)
    plan = full_plan(sc)
    tight = dict(window=window, deadline=30.0, gap=1e-6)
    after = RecedingHorizonPlanner(sc, RecedingSettings(**tight), plan.states, plan.inputs)
    cold = RecedingHorizonPlanner(sc, RecedingSettings(**tight, warm_start=False, improvement="inline"),
                                  plan.states, plan.inputs)
    optima, ran_inline = [], []
    for k in range(1, 7):
        x = nudged(after.plan_states[k], dy=0.03)
        history = after.plan_positions()[:k]
        cold.plan_states, cold.plan_inputs = after.plan_states.copy(), after.plan_inputs.copy()
        rc = cold.make_step(k, x, history)
        rb = after.make_step(k, x, history)
        assert rc.accepted and rc.status == "optimal", rc
        assert rb.accepted and rb.kind == "window" and rb.warm_time > 0, rb
        assert rb.objective >= rc.objective * (1 - 1e-5) - 1e-7  # a warm point, not below the optimum
        ran_inline.append(rb.solve_time > 0)  # a warm point refused as too costly: the MILP in the tick
        positions = flown_and_planned(after, history, k)
        assert holds(sc.spec, labels(sc.regions, positions, sc.dt), sc.dt)
        optima.append(rc.objective)
    after.close()
    ticks = after.records
    assert not all(ran_inline), "precondition: some ticks end with their warm point"
    for r, optimum, inline in zip(ticks, optima, ran_inline):
        assert (r.improve_time > 0) != inline, r
        best = r.improved_objective if r.improved else r.objective
        assert best == pytest.approx(optimum, rel=1e-5, abs=1e-7), r
    assert any(r.improved for r in ticks) or all(r.objective == pytest.approx(o, rel=1e-5, abs=1e-7)
                                                 for r, o in zip(ticks, optima))


def test_a_change_of_structure_between_windows_gets_a_point_of_its_own(monkeypatch):
    """Across the end of the dwell in A, the window loses A's binaries: each tick's warm point is
    a feasible point of that tick's model, and never one of another model."""
    sc = scenario(CORRIDOR)
    plan = full_plan(sc)
    A = labels(sc.regions, plan.positions, sc.dt)["A"]
    done = int(np.flatnonzero(A).max()) + 1  # the first tick whose history holds the dwell
    seen = []
    real = receding.complete_point

    def recording(model, partial, **kw):
        w = real(model, partial, **kw)
        assert partial.shape == (model.num_variables,)
        seen.append((model.num_binaries, model.num_variables, None if w is None else model.violation(w.x)))
        return w

    monkeypatch.setattr(receding, "complete_point", recording)
    ks = [done - 2, done - 1, done, done + 1]
    steps = _step_both(sc, plan, ks, window=8)
    assert len(seen) == len(ks)  # one warm point per tick, each for its own model
    assert len({(nb, nv) for nb, nv, _ in seen}) > 1, "precondition: the structure changes"
    for (k, _history, rw, rc, _planner), (_, _, viol) in zip(steps, seen):
        assert viol is not None and viol <= 1e-6, k
        assert rw.accepted and rw.objective == pytest.approx(rc.objective, rel=1e-5, abs=1e-7), k
    k, history, _, _, planner = steps[-1]
    lab = labels(sc.regions, flown_and_planned(planner, history, k), sc.dt)
    assert holds(sc.spec, lab, sc.dt)
    assert not lab["A"][done + 1:].any()  # the task done in the history is not asked again


def test_the_milp_after_a_tick_is_stopped_past_its_limit_and_by_close(monkeypatch):
    """A MILP after a tick that runs on (here a solve that only returns when interrupted) is
    stopped by the next tick once its time limit and the grace have passed, and by close(); a
    stopped MILP gives the next tick nothing."""
    sc = scenario(CORRIDOR)
    plan = full_plan(sc)
    planner = RecedingHorizonPlanner(sc, RecedingSettings(window=8, deadline=0.2), plan.states, plan.inputs)
    real = planner.backend.solve
    interrupted = []

    def hangs(model, settings):
        if settings.interrupter is None:  # a solve inside a tick: as it is
            return real(model, settings)
        t0 = time.monotonic()
        while not settings.interrupter.interrupted:
            assert time.monotonic() - t0 < 10, "never interrupted"
            time.sleep(0.005)
        interrupted.append(time.monotonic() - t0)
        return real(model, settings)

    monkeypatch.setattr(planner.backend, "solve", hangs)
    # on the plan: the tick keeps it (its warm point), the MILP looks for a cheaper one after it
    first = planner.make_step(1, plan.states[1].copy(), plan.positions[:1])
    assert first.solve_time == 0.0 and planner._improving is not None, first
    t0 = time.monotonic()
    second = planner.make_step(2, planner.plan_states[2].copy(), planner.plan_positions()[:2])
    waited = time.monotonic() - t0
    assert interrupted and interrupted[0] <= 0.2 + receding.IMPROVEMENT_GRACE + 0.5, interrupted
    assert waited < 2.0 and first.improve_time > 0
    t1 = time.monotonic()
    planner.close()
    assert time.monotonic() - t1 < 2.0 and len(interrupted) == 2
    assert planner._improving is None and second.improve_time > 0
