"""Tests of mission_server/planning/receding.py: the receding-horizon planner with mission history.

Hand-made double-integrator scenarios, N = 20 (the deadline test: N = 30), dt = 0.5 s. The
corridor scenario: start at (0.5, 1.5), task A (x 1..2) near the start, task B (x 8..9) at the
far end, a moving obstacle M that passes above the corridor as predicted. The full-horizon plan
is made once per module; every tick below starts from it. A measured state slightly off the plan
(a few cm) makes the planner solve its window instead of keeping the plan it is on.
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from encoders.mtl import holds
from encoders.regions import Region, labels
from mission_server.planning.planner import PlanSettings, plan_scenario
from mission_server.planning.receding import RecedingHorizonPlanner, RecedingSettings, ReplanRecord
from mission_server.planning.scenario import Scenario

CORRIDOR = """
name: corridor
dt: 0.5
horizon: 20
workspace: {polygon: [[0, 0], [10, 0], [10, 4], [0, 4]]}
vehicle:
  model: double_integrator
  initial_state: {x: 0.5, y: 1.5}
  bounds: {velocity: 2.0, acceleration: 2.0}
cost: {input_l1: 1.0}
regions:
  A: {polygon: [[1, 1], [2, 1], [2, 2], [1, 2]]}
  B: {polygon: [[8, 1], [9, 1], [9, 2], [8, 2]]}
  M: {polygon: [[12, 3], [13, 3], [13, 4], [12, 4]], velocity: [-0.6, 0.0]}
spec: "F G[0,1] A & F G[0,1] B & G !M"
"""
#: A within the first 2 s, for 3 s (7 samples): the dwell test
DWELL_SPEC = "F[0,2] G[0,3] A & F G[0,1] B & G !M"

#: five static obstacles, two tasks, N = 30: a window too big to solve in the 20 ms the planner
#: grants a 1e-4 s deadline
CLUTTERED = """
name: cluttered
dt: 0.5
horizon: 30
workspace: {polygon: [[0, 0], [10, 0], [10, 10], [0, 10]]}
vehicle:
  model: double_integrator
  initial_state: {x: 0.5, y: 0.5}
  bounds: {velocity: 2.0, acceleration: 2.0}
cost: {input_l1: 1.0}
regions:
  A: {polygon: [[1, 7.5], [2.5, 7.5], [2.5, 9], [1, 9]]}
  C: {polygon: [[7.5, 7.5], [9, 7.5], [9, 9], [7.5, 9]]}
  O1: {polygon: [[3.5, 3.5], [6.5, 3.5], [6.5, 6.5], [3.5, 6.5]]}
  O2: {polygon: [[1, 3], [3, 3], [3, 4.5], [1, 4.5]]}
  O3: {polygon: [[7, 4.5], [9.5, 4.5], [9.5, 5.5], [7, 5.5]]}
  O4: {polygon: [[4, 8], [5, 8], [5, 9], [4, 9]]}
  O5: {polygon: [[4, 1], [5, 1], [5, 2], [4, 2]]}
spec: "F G[0,1] A & F G[0,1] C & G !(O1 | O2 | O3 | O4 | O5)"
"""


def scenario(text: str, **changes) -> Scenario:
    data = yaml.safe_load(text)
    data.update(changes)
    return Scenario.from_mapping(data, f"{data['name']}.yaml")


def full_plan(sc: Scenario, first: bool = False):
    plan = plan_scenario(sc, PlanSettings(time_limit=60, threads=1), stop_at_first=first)
    assert plan.has_plan and plan.verified, plan.status
    return plan


@pytest.fixture(scope="module")
def corridor():
    sc = scenario(CORRIDOR)
    return sc, full_plan(sc)


@pytest.fixture(scope="module")
def dwell():
    sc = scenario(CORRIDOR, spec=DWELL_SPEC)
    return sc, full_plan(sc)


def nudged(x: np.ndarray, dy: float = 0.03) -> np.ndarray:
    """The measured state a few cm off the plan (so the window is solved, not kept)."""
    x = np.array(x, dtype=float)
    x[1] += dy
    return x


def flown_and_planned(planner: RecedingHorizonPlanner, history: np.ndarray, k: int) -> np.ndarray:
    """History 0..k-1 followed by the planner's current plan from k on."""
    return np.vstack([history, planner.plan_positions()[k:]])


# --------------------------------------------------------------------------- history


def test_task_done_in_the_history_is_not_redone(corridor):
    sc, plan = corridor
    A = labels(sc.regions, plan.positions, sc.dt)["A"]
    last_a = int(np.flatnonzero(A).max())
    k = last_a + 1  # the whole dwell in A lies in the history
    assert A[:k].sum() >= 3, "precondition: the history holds the dwell in A"
    window = sc.horizon - k  # the window reaches the end: no reference tail to lean on
    planner = RecedingHorizonPlanner(sc, RecedingSettings(window=window, deadline=10.0), plan.states, plan.inputs)
    history = plan.positions[:k]
    rec = planner.make_step(k, nudged(plan.states[k]), history)
    assert isinstance(rec, ReplanRecord)
    assert rec.accepted and rec.kind == "window", rec
    new = planner.plan_positions()
    lab = labels(sc.regions, new, sc.dt)
    assert not lab["A"][k + 1:].any(), "the window went back to A although the history visited it"
    assert lab["B"][k:].sum() >= 3  # B is still done, in the window
    assert holds(sc.spec, labels(sc.regions, flown_and_planned(planner, history, k), sc.dt), sc.dt)
    # contrast: the same tick with a history that never entered A must go back to A
    other = history + np.array([0.0, 2.0])
    assert not labels(sc.regions, other, sc.dt)["A"].any()
    control = RecedingHorizonPlanner(sc, RecedingSettings(window=window, deadline=10.0), plan.states, plan.inputs)
    rec2 = control.make_step(k, nudged(plan.states[k]), other)
    assert rec2.accepted, rec2
    assert labels(sc.regions, control.plan_positions(), sc.dt)["A"][k:].sum() >= 3


@pytest.mark.parametrize("window", [8, 14])
def test_dwell_across_the_window_boundary_is_completed(dwell, window):
    sc, plan = dwell
    A = labels(sc.regions, plan.positions, sc.dt)["A"]
    inside = np.flatnonzero(A)
    s0 = int(inside.min())  # the dwell's first sample (7 samples: G[0,3] at dt = 0.5)
    assert np.all(A[s0:s0 + 7]) and not A[:s0].any(), "precondition: one dwell from s0"
    k = s0 + 3  # the history ends inside the dwell: 3 samples done, 4 to go
    history = plan.positions[:k]
    planner = RecedingHorizonPlanner(sc, RecedingSettings(window=window, deadline=10.0), plan.states, plan.inputs)
    # nudged towards A's centre line (y = 1.5), so that x(k) is still inside A
    x = nudged(plan.states[k], dy=0.03 if plan.states[k][1] < 1.5 else -0.03)
    rec = planner.make_step(k, x, history)
    assert rec.accepted, rec
    new = planner.plan_positions()
    lab = labels(sc.regions, new, sc.dt)
    # the dwell can only have started at s0 (the deadline F[0,2] and the history leave no other
    # start), so the window keeps the vehicle in A up to s0 + 6
    assert np.all(lab["A"][k:s0 + 7]), lab["A"].astype(int)
    assert holds(sc.spec, labels(sc.regions, flown_and_planned(planner, history, k), sc.dt), sc.dt)


# --------------------------------------------------------------------------- deadline miss


def test_deadline_miss_keeps_the_last_verified_plan():
    sc = scenario(CLUTTERED)
    plan = full_plan(sc, first=True)
    settings = RecedingSettings(window=sc.horizon, deadline=1e-4, full_replan_deadline=1e-4)
    planner = RecedingHorizonPlanner(sc, settings, plan.states, plan.inputs)
    before_states, before_inputs = planner.plan_states.copy(), planner.plan_inputs.copy()
    k = 1
    rec = planner.make_step(k, nudged(plan.states[k], dy=0.05), plan.positions[:k])
    assert not rec.accepted and not rec.plan_still_valid, rec
    assert rec.kind == "kept"
    assert rec.status not in ("optimal", "feasible")
    # the vehicle is never without a plan: the previous verified plan, unchanged
    np.testing.assert_array_equal(planner.plan_states, before_states)
    np.testing.assert_array_equal(planner.plan_inputs, before_inputs)
    assert planner.records[-1] is rec
    assert planner.latency_stats()["max"] == pytest.approx(rec.latency)


# --------------------------------------------------------------------------- new predictions


def collision_course(sc: Scenario, plan, sample: int) -> Region:
    """M with a new velocity that puts it on the plan's position at ``sample``."""
    M = sc.regions["M"]
    c0 = np.asarray(M.polygon.centroid.coords[0])
    v = (plan.positions[sample] - c0) / (sample * sc.dt)
    return Region("M", M.polygon, v)


def _replan_after_new_prediction(corridor, dy: float):
    sc, plan = corridor
    k, window, hit = 2, 8, 17  # the collision is in the tail, beyond the window k..k+8
    M2 = collision_course(sc, plan, hit)
    new_regions = {**sc.regions, "M": M2}
    old = labels(new_regions, plan.positions, sc.dt)["M"]
    assert old[hit] and not old[:k + 1].any(), "precondition: the old tail collides, the history does not"
    planner = RecedingHorizonPlanner(sc, RecedingSettings(window=window), plan.states, plan.inputs)
    planner.update_predictions({"M": M2})
    history = plan.positions[:k]
    x = nudged(plan.states[k], dy) if dy else plan.states[k].copy()
    rec = planner.make_step(k, x, history)
    return sc, new_regions, planner, history, k, rec


def test_new_prediction_whose_tail_collides_triggers_a_full_replan(corridor):
    sc, regions, planner, history, k, rec = _replan_after_new_prediction(corridor, dy=0.02)
    assert rec.accepted and rec.kind == "full", rec
    assert "window:" in rec.message  # the window (with the old tail) failed first
    positions = flown_and_planned(planner, history, k)
    assert not labels(regions, positions, sc.dt)["M"].any()
    assert holds(sc.spec, labels(regions, positions, sc.dt), sc.dt)


def test_new_prediction_on_plan_is_not_ignored(corridor):
    """On its plan, the vehicle still replans when a new prediction makes the plan collide."""
    sc, regions, planner, history, k, rec = _replan_after_new_prediction(corridor, dy=0.0)
    positions = flown_and_planned(planner, history, k)
    assert not labels(regions, positions, sc.dt)["M"].any(), rec


@pytest.mark.parametrize("status", ["feasible", "optimal"])
def test_off_the_plan_a_costly_unproven_window_plan_is_refused(corridor, monkeypatch, status):
    """Off the plan, a window solve cut short (status feasible) whose plan costs more than
    COSTLIER times the current plan over the window is refused and the current plan kept (the
    demo once flew such a plan, 16x the cost, fast past an obstacle and out of the fence); the
    same plan proven optimal is taken."""
    import mission_server.planning.receding as receding

    sc, plan = corridor
    k = 3
    planner = RecedingHorizonPlanner(sc, RecedingSettings(window=8, deadline=10.0, improvement="inline"),
                                     plan.states, plan.inputs)
    before = planner.plan_states.copy()
    planned = float(np.sum(np.abs(plan.inputs[k:k + 8]) @ sc.cost_weights.reshape(-1)))
    real = planner.backend.solve

    def cut_short(model, settings):
        res = real(model, settings)
        assert res.has_solution
        res.status = status
        res.objective = (receding.COSTLIER + 1.0) * planned  # as if far from the optimum
        return res

    monkeypatch.setattr(planner.backend, "solve", cut_short)
    rec = planner.make_step(k, nudged(plan.states[k]), plan.positions[:k])
    if status == "feasible":
        assert not rec.accepted and rec.plan_still_valid and rec.kind == "kept", rec
        assert "not proven optimal, where the current one costs" in rec.message
        assert np.array_equal(planner.plan_states, before)  # still the verified plan
    else:
        assert rec.accepted and rec.kind == "window", rec
        assert not np.array_equal(planner.plan_states, before)
