"""Tests of mission_server/simulation/tracking.py and mission_server/simulation/closed_loop.py (closed loop, CLI).

Fast tests use two hand-made double-integrator scenarios with N = 20 (initial plans of a few
seconds, made once per module); the shared scenarios are flown in the tests marked slow.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import yaml

from encoders.regions import labels
from mission_server.commands import simulate as simulate_command
from mission_server.commands.cli import main
from mission_server.commands.common import EXIT_VIOLATED
from mission_server.planning.scenario import Scenario, load_scenario, resolve_scenario
from mission_server.simulation import closed_loop as simulate
from mission_server.simulation.closed_loop import (
    InitialPlanError,
    SimulateSettings,
    SimulateSettingsError,
    initial_plan,
    run_closed_loop,
    true_regions,
)
from mission_server.simulation.tracking import TrackingController, bryson_weights

#: two tasks, a static and a moving obstacle
TINY = """
name: tiny-closed-loop
dt: 0.5
horizon: 20
workspace: {polygon: [[0, 0], [6, 0], [6, 6], [0, 6]]}
vehicle:
  model: double_integrator
  initial_state: {x: 0.5, y: 0.5}
  bounds: {velocity: 2.0, acceleration: 2.0}
cost: {input_l1: 1.0}
regions:
  A: {polygon: [[4, 0.5], [5.5, 0.5], [5.5, 2], [4, 2]]}
  B: {polygon: [[4, 4], [5.5, 4], [5.5, 5.5], [4, 5.5]]}
  O: {polygon: [[2, 2.5], [3, 2.5], [3, 3.5], [2, 3.5]]}
  M: {polygon: [[6.5, 2.5], [7.5, 2.5], [7.5, 3.5], [6.5, 3.5]], velocity: [-0.3, 0.0]}
spec: "F G[0,1] A & F G[0,1] B & G !(O | M)"
"""

#: a corridor; M passes above it as predicted, but a drift of 0.235 m/s to the left of its
#: motion (downwards) puts it on the planned path at t = 8.5 s
CORRIDOR = """
name: corridor-drift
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
DRIFT = 0.235


def scenario(text: str, **changes) -> Scenario:
    data = yaml.safe_load(text)
    data.update(changes)
    return Scenario.from_mapping(data, f"{data['name']}.yaml")


@pytest.fixture(scope="module")
def tiny():
    sc = scenario(TINY)
    plan = initial_plan(sc, SimulateSettings(time_limit=60))
    assert plan.has_plan and plan.verified
    return sc, plan


@pytest.fixture(scope="module")
def corridor():
    sc = scenario(CORRIDOR)
    plan = initial_plan(sc, SimulateSettings(time_limit=60))
    assert plan.has_plan and plan.verified
    return sc, plan


# --------------------------------------------------------------------------- tracking


@pytest.mark.parametrize("name", ["ws1-double_integrator-phi1", "ws1-quadrotor-phi1", "ws1-car-phi1"])
def test_lqr_gains_stabilise_every_mode(name):
    model = load_scenario(resolve_scenario(name)).vehicle
    ctrl = TrackingController(model)
    assert ctrl.unstabilizable == []
    assert len(ctrl.gains) == model.n_modes
    for mode, K in zip(model.modes, ctrl.gains):
        assert K.shape == (model.n_inputs, model.n_states)
        assert max(abs(np.linalg.eigvals(mode.A - mode.B @ K))) < 1.0


def test_feedback_is_zero_on_the_plan_and_inputs_are_clipped():
    model = scenario(TINY).vehicle
    ctrl = TrackingController(model)
    x = np.array([1.0, 2.0, 0.5, -0.5])
    u = np.array([0.3, -1.2])
    np.testing.assert_array_equal(ctrl.control(x, x, u), u)
    # behind the plan in x: more acceleration in x, clipped to the bound of 2 m/s^2
    out = ctrl.control(x - np.array([5.0, 0, 0, 0]), x, u)
    assert out[0] == pytest.approx(2.0)
    assert np.all(out <= model.input_upper) and np.all(out >= model.input_lower)
    # a small error gives a proportional correction towards the plan
    small = ctrl.control(x - np.array([0.01, 0, 0, 0]), x, u)
    assert u[0] < small[0] < 2.0 and small[1] == pytest.approx(u[1])
    Q, R = bryson_weights(model, 0.1)
    assert Q[0, 0] == pytest.approx(100.0) and Q[2, 2] == pytest.approx(0.25) and R[0, 0] == pytest.approx(0.25)


def test_car_gain_follows_the_mode_of_the_planned_state():
    model = load_scenario(resolve_scenario("ws1-car-phi1")).vehicle
    ctrl = TrackingController(model)
    x_plan = np.array([1.0, 1.0, np.pi / 2])
    assert ctrl.gain_for(x_plan) is ctrl.gains[model.mode_of(x_plan)]
    assert model.mode_of(x_plan) != model.mode_of(np.array([1.0, 1.0, 0.0]))


# --------------------------------------------------------------------------- pieces


def test_true_regions_drift_to_the_left_of_the_motion():
    sc = scenario(CORRIDOR)
    tr = true_regions(sc.regions, 0.2)
    np.testing.assert_allclose(tr["M"].velocity, [-0.6, -0.2])
    assert tr["A"] is sc.regions["A"]
    np.testing.assert_allclose(true_regions(sc.regions, -0.2)["M"].velocity, [-0.6, 0.2])
    assert true_regions(sc.regions, 0.0)["M"] is sc.regions["M"]


def test_settings_are_validated():
    for bad in (dict(window=0), dict(plant="rigid"), dict(disturbance=-1.0), dict(time_limit=0),
                dict(deadline=-0.1), dict(replan_every=0), dict(backend="cplex")):
        with pytest.raises(SimulateSettingsError):
            SimulateSettings(**bad)


# --------------------------------------------------------------------------- closed loop


def test_linear_plant_without_disturbance_flies_the_plan(tiny):
    sc, plan = tiny
    r = run_closed_loop(sc, SimulateSettings(window=8), plan=plan)
    assert r.satisfied and r.robustness > 0 and r.inside_workspace
    # on its plan, the planner takes only a cheaper window plan (the initial plan is optimal
    # within 1%, so in practice none): the flown cost never exceeds the plan's
    assert r.flown_cost <= plan.objective * (1 + 1e-6)
    if r.accepted_replans == 0:
        np.testing.assert_allclose(r.positions, plan.positions, atol=1e-9)
        assert r.flown_cost == pytest.approx(plan.objective, rel=1e-6)
    assert r.reference_cost == plan.objective
    assert len(r.replans) == sc.horizon
    assert set(r.latency) == {"p50", "p95", "max"}
    assert 0 <= r.latency["p50"] <= r.latency["p95"] <= r.latency["max"]
    data = json.loads(json.dumps(r.to_json(), allow_nan=False))
    for key in ("times", "positions", "states", "replans", "latency", "satisfied", "robustness",
                "flown_cost", "reference_cost", "settings"):
        assert key in data
    assert len(data["positions"]) == sc.horizon + 1 and len(data["replans"]) == sc.horizon
    assert {"step", "time", "status", "solve_time_s", "objective"} <= set(data["replans"][0])
    assert data["settings"]["window"] == 8


def test_nonlinear_plant_with_disturbance_satisfies_the_spec(tiny):
    sc, plan = tiny
    r = run_closed_loop(sc, SimulateSettings(window=8, plant="nonlinear", disturbance=0.02, seed=3),
                        plan=plan)
    assert r.satisfied and r.robustness > 0, r.robustness
    assert not np.allclose(r.positions, plan.positions)  # the disturbance did act
    assert r.accepted_replans > 0
    again = run_closed_loop(sc, SimulateSettings(window=8, plant="nonlinear", disturbance=0.02, seed=3),
                            plan=plan)
    assert np.abs(again.positions - r.positions).max() < 0.05  # the noise is seeded


@pytest.mark.parametrize("sigma", [0.0, 0.01])  # on the plan exactly, and off it
def test_drifting_obstacle_is_avoided_once_the_planner_knows(corridor, sigma):
    sc, plan = corridor
    truth = true_regions(sc.regions, DRIFT)
    assert labels(truth, plan.positions, sc.dt)["M"].any(), "precondition: the plan meets the true M"
    r = run_closed_loop(sc, SimulateSettings(window=8, obstacle_drift=DRIFT, disturbance=sigma), plan=plan)
    assert r.prediction_update_step == 1
    assert r.satisfied and r.robustness > 0
    assert not labels(truth, r.positions, sc.dt)["M"].any()
    assert any(rec.kind == "full" and rec.accepted for rec in r.replans)  # the old tail collided


def test_verdict_uses_the_true_obstacles(corridor):
    sc, plan = corridor
    # the planner is never told: it flies its plan into the drifted obstacle
    r = run_closed_loop(sc, SimulateSettings(window=8, obstacle_drift=DRIFT, drift_reveal_step=10**6),
                        plan=plan)
    assert r.prediction_update_step is None
    np.testing.assert_allclose(r.positions, plan.positions, atol=1e-9)
    assert not r.satisfied and r.robustness < 0
    np.testing.assert_allclose(r.to_json()["true_velocities"]["M"], [-0.6, -DRIFT])


def test_initial_plan_must_be_verified(tiny):
    sc, plan = tiny
    broken = dataclasses.replace(plan, verified=False)
    with pytest.raises(InitialPlanError):
        run_closed_loop(sc, SimulateSettings(window=8), plan=broken)


# --------------------------------------------------------------------------- command line


def write(tmp_path, text: str, **changes) -> str:
    data = yaml.safe_load(text)
    data.update(changes)
    path = tmp_path / f"{data['name']}.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def test_cli_simulate_writes_the_run_file_and_the_plot(tmp_path, capsys):
    path = write(tmp_path, CORRIDOR)
    out, png = tmp_path / "run.json", tmp_path / "run.png"
    rc = main(["simulate", path, "--window", "8", "--plant", "nonlinear", "--disturbance", "0.01",
               "--out", str(out), "--plot", str(png)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "step   0/20" in captured.err and "latency" in captured.err  # progress per tick
    assert "verdict" in captured.out and "satisfied" in captured.out
    data = json.loads(out.read_text())
    assert data["satisfied"] is True and len(data["replans"]) == 20
    assert png.stat().st_size > 10_000


def test_cli_exit_5_when_the_flown_trajectory_violates_the_spec(tmp_path, monkeypatch, capsys):
    path = write(tmp_path, CORRIDOR)
    real = simulate.run_closed_loop

    def never_told(scenario, settings, **kw):  # the planner never learns the drift
        return real(scenario, dataclasses.replace(settings, drift_reveal_step=10**6), **kw)

    monkeypatch.setattr(simulate_command, "run_closed_loop", never_told)
    rc = main(["simulate", path, "--window", "8", "--obstacle-drift", str(DRIFT), "--quiet"])
    captured = capsys.readouterr()
    assert rc == EXIT_VIOLATED, captured.err
    assert "VIOLATED" in captured.out


def test_cli_bad_input_and_infeasible_initial_plan(tmp_path, capsys):
    path = write(tmp_path, TINY)
    assert main(["simulate", path, "--window", "0"]) == 2
    assert main(["simulate", path, "--plant", "rigid"]) == 2
    assert main(["simulate", path, "--disturbance", "-1"]) == 2
    assert main(["simulate", str(tmp_path / "missing.yaml")]) == 2
    infeasible = write(tmp_path, TINY, name="impossible", spec="F A & G !A")
    assert main(["simulate", infeasible, "--quiet"]) == 3
    assert "infeasible" in capsys.readouterr().err


# --------------------------------------------------------------------------- shared scenarios (slow)


def _initial_plan_within(sc: Scenario, settings: SimulateSettings, fallback: float, first: bool = False):
    """The closed loop's initial plan made within ``settings.time_limit``, or, when a loaded
    machine found no verified plan by then, within ``fallback`` seconds; ``first``: the first
    verified plan (the double integrator's flight check needs no better one; the quadrotor's
    first plan is a poor reference for its disturbed flight, which then takes longer).

    The ws1 initial plans never reach the 1 % gap (no bound proves them in that time), so the solver always runs to its
    limit; their first verified plan comes within a few seconds (unloaded: quadrotor ~7 s,
    double integrator ~4 s), and the closed loop checks the flight, not the plan's optimality.
    """
    plan = initial_plan(sc, settings, stop_at_first=first)
    if not (plan.has_plan and plan.verified):
        plan = initial_plan(sc, dataclasses.replace(settings, time_limit=fallback), stop_at_first=first)
    return plan


@pytest.mark.slow
def test_double_integrator_ws1_linear_closed_loop():
    sc = load_scenario(resolve_scenario("ws1-double_integrator-phi1"))
    settings = SimulateSettings(window=10, time_limit=15)
    plan = _initial_plan_within(sc, settings, fallback=40, first=True)
    r = run_closed_loop(sc, settings, plan=plan)
    assert r.satisfied and r.robustness > 0 and r.inside_workspace
    assert r.flown_cost <= r.reference_cost * (1 + 1e-6)  # no disturbance: the plan or cheaper


@pytest.mark.slow
def test_quadrotor_ws1_nonlinear_with_small_disturbance():
    sc = load_scenario(resolve_scenario("ws1-quadrotor-phi1"))
    # window 10: replans of ~0.05 s within their 0.8 dt deadline even on a loaded machine
    # (window 20 took ~0.4 s each, at the deadline, and missed it under load)
    settings = SimulateSettings(window=10, plant="nonlinear", disturbance=0.02, time_limit=20)
    plan = _initial_plan_within(sc, settings, fallback=75)
    r = run_closed_loop(sc, settings, plan=plan)
    assert r.satisfied and r.robustness > 0, r.robustness
    assert r.accepted_replans > 0
