"""Tests of mission_server/planning/planner.py and mission_server/planning/verification.py.

The tiny scenario (double integrator, N = 10, "F G[0,1] A & G !O") is small enough to be
solved to optimality by every backend in well under a second. Its optimum (L1 input cost,
clearance 1e-3) and its smallest horizon with a plan are not pasted from a run: the fixtures
below prove them with the paper's encoding, another MILP of the same problem than the default
encoding the tests plan with.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import yaml

from encoders.mtl import parse
from mission_server.planning.planner import (
    PlanSettings,
    PlanSettingsError,
    horizon_lower_bound,
    plan_scenario,
    search_horizon,
)
from mission_server.planning.scenario import Scenario, load_scenario, resolve_scenario
from mission_server.planning.verification import always_avoided_windows, check_plan

TINY_YAML = """\
name: tiny-double_integrator
dt: 0.5
horizon: 10
workspace:
  polygon: [[0.0, 0.0], [5.0, 0.0], [5.0, 5.0], [0.0, 5.0]]
vehicle:
  model: double_integrator
  initial_state: {x: 0.5, y: 0.5}
  bounds:
    velocity: 2.0
    acceleration: 2.0
cost:
  input_l1: 1.0
regions:
  A: {polygon: [[3.5, 3.5], [4.5, 3.5], [4.5, 4.5], [3.5, 4.5]]}
  O: {polygon: [[1.5, 1.5], [3.0, 1.5], [3.0, 3.0], [1.5, 3.0]]}
spec: "F G[0,1] A & G !O"
"""

FORMAT_KEYS = {"scenario", "status", "verified", "objective", "gap", "backend", "solve_time_s", "dt",
               "times", "positions", "states", "inputs", "model"}


def tiny(**changes) -> Scenario:
    data = yaml.safe_load(TINY_YAML)
    data.update(changes)
    return Scenario.from_mapping(data, "tiny.yaml")


@pytest.fixture(scope="module")
def tiny_optimum() -> float:
    """sum |ax| + |ay| of the optimal tiny plan, proven (gap 0) by HiGHS on the paper's encoding."""
    r = plan_scenario(tiny(), PlanSettings(backend="highs", encoding="paper", gap=0.0, time_limit=60))
    assert r.status == "optimal" and r.verified and r.gap is not None and r.gap <= 1e-9, (r.status, r.gap)
    return float(r.objective)


@functools.cache
def proven_min_horizon() -> int:
    """The smallest horizon of the tiny scenario with a plan: counted up from 1 on the paper's
    encoding with HiGHS, every smaller horizon proven infeasible (computed once per session)."""
    for n in range(1, 30):
        r = plan_scenario(tiny(horizon=n), PlanSettings(backend="highs", encoding="paper", time_limit=60))
        if r.status != "infeasible":
            assert r.has_plan and r.verified, (n, r.status, r.message)
            return n
    raise AssertionError("no horizon below 30 has a plan")


@pytest.fixture(scope="module")
def tiny_min_horizon() -> int:
    return proven_min_horizon()


@pytest.fixture(scope="module")
def tiny_plan():
    sc = tiny()
    return sc, plan_scenario(sc, PlanSettings(backend="highs", time_limit=30))


# --------------------------------------------------------------------------- planning


@pytest.mark.parametrize("backend", ["scip", "highs", "cpsat"])
def test_tiny_scenario_golden_on_every_backend(backend, tiny_optimum):
    sc = tiny()
    # CP-SAT finds the optimum of its quantum grid at once but is slow to close the gap
    r = plan_scenario(sc, PlanSettings(backend=backend, time_limit=30 if backend != "cpsat" else 5))
    assert r.status in (("optimal",) if backend != "cpsat" else ("optimal", "feasible")), (r.status, r.message)
    assert r.verified and r.verification.ok, r.verification.problems
    assert r.objective >= tiny_optimum * (1 - 1e-6)  # no verified plan beats the proven optimum
    assert r.objective <= tiny_optimum * (1 + 0.01)  # and the backends stop within 1 % of it
    if r.status == "optimal":
        assert r.gap is not None and r.gap <= 0.01 + 1e-9
    assert r.positions.shape == (11, 2) and r.states.shape == (11, 4) and r.inputs.shape == (10, 2)
    # the objective is the L1 input cost of the decoded plan
    assert np.abs(r.inputs).sum() == pytest.approx(r.objective, rel=1e-6, abs=1e-6)


def test_plan_json_has_the_format_keys_and_shapes(tiny_plan):
    sc, r = tiny_plan
    js = r.to_json()
    assert FORMAT_KEYS <= set(js)
    assert js["scenario"] == "tiny-double_integrator" and js["backend"] == "highs"
    assert js["verified"] is True and js["status"] in ("optimal", "feasible")
    assert len(js["times"]) == len(js["positions"]) == len(js["states"]) == 11
    assert len(js["inputs"]) == 10 and all(len(u) == 2 for u in js["inputs"])
    assert js["times"][:3] == [0.0, 0.5, 1.0] and js["dt"] == 0.5
    assert js["positions"][0] == [0.5, 0.5]
    assert set(js["model"]) == {"binaries", "continuous", "constraints"}
    assert js["model"]["binaries"] > 0
    assert js["verification"]["ok"] is True and js["verification"]["problems"] == []
    assert js["obstacles"] == ["O"] and js["state_names"] == ["x", "y", "vx", "vy"]
    assert js["gap"] is None or 0 <= js["gap"] <= 0.01


def test_unreachable_task_is_infeasible():
    # A cannot be reached and held for 1 s within 1.5 s from the start
    r = plan_scenario(tiny(horizon=3), PlanSettings(backend="scip", time_limit=30))
    assert r.status == "infeasible"
    assert not r.has_plan and not r.verified
    js = r.to_json()
    assert "positions" not in js and js["objective"] is None and js["gap"] is None


@pytest.mark.slow
def test_shared_double_integrator_scenario_plans_with_scip():
    sc = load_scenario(resolve_scenario("ws1-double_integrator-phi1"))
    r = plan_scenario(sc, PlanSettings(backend="scip", time_limit=30))
    assert r.status in ("optimal", "feasible"), (r.status, r.message)
    assert r.verified and r.verification.ok, r.verification.problems
    js = r.to_json()
    assert FORMAT_KEYS <= set(js)
    assert len(js["positions"]) == sc.horizon + 1 == 51
    assert len(js["inputs"]) == sc.horizon
    assert set(js["verification"]["intersample_regions"]) == {"O1", "O2", "O3", "M1"}


def test_settings_are_validated():
    for bad in (dict(backend="gurobi"), dict(encoding="fast"), dict(time_limit=0), dict(gap=1.5),
                dict(threads=0), dict(horizon=0), dict(clearance=-1.0)):
        with pytest.raises(PlanSettingsError):
            PlanSettings(**bad)


# --------------------------------------------------------------------------- horizon


def test_horizon_lower_bound_is_sound_and_useful():
    assert horizon_lower_bound(tiny()) == 2  # G[0,1] A: samples t..t+2
    ws1 = load_scenario(resolve_scenario("ws1-quadrotor-phi1"))
    # three disjoint survey areas, 5 samples each: N + 1 >= 15
    assert horizon_lower_bound(ws1) == 14
    ws2 = load_scenario(resolve_scenario("ws2-car-phi3"))
    assert horizon_lower_bound(ws2) == 19
    assert horizon_lower_bound(tiny(spec="X X F[1,2] A")) == 4  # 2 steps of X, F from 1 s = 2 steps


def test_search_horizon_finds_the_smallest_horizon(tiny_min_horizon):
    probes = []
    s = search_horizon(tiny(), PlanSettings(backend="scip", time_limit=30), report=probes.append)
    assert s.horizon == tiny_min_horizon and s.proven
    assert probes == s.probes and s.lower_bound == 2
    outcome = {p.horizon: p.outcome for p in s.probes}
    assert outcome[tiny_min_horizon] == "feasible" and outcome[tiny_min_horizon - 1] == "infeasible"
    # doubling from the lower bound, then bisection: far fewer probes than counting up from 2
    assert len(s.probes) <= 8
    assert s.plan is not None and s.plan.verified and s.plan.horizon == tiny_min_horizon


# --------------------------------------------------------------------------- verification


def test_avoided_regions_come_from_top_level_always():
    f = parse("F G[0,1] A & G !(O | P) & G[1,3] !Q & F !S")
    assert always_avoided_windows(f, 0.5, 10) == {"O": [(0, 10)], "P": [(0, 10)], "Q": [(2, 6)]}
    assert always_avoided_windows(parse("G[0,10] !O"), 0.5, 10) == {}  # needs N >= 20: skipped


def test_verification_accepts_the_plan(tiny_plan):
    sc, r = tiny_plan
    rep = check_plan(sc, r.states, r.inputs)
    assert rep.ok and rep.problems == []
    assert rep.spec_holds and rep.workspace_ok and rep.intersample_ok and rep.dynamics_ok
    assert rep.bounds_ok and rep.initial_ok and rep.loop_ok is None
    assert rep.robustness >= 0 and rep.max_dynamics_residual < 1e-9
    assert rep.avoided == {"O": [(0, 10)]}


def test_verification_catches_a_sample_moved_into_the_obstacle(tiny_plan):
    sc, r = tiny_plan
    X = r.states.copy()
    X[3, :2] = [2.25, 2.25]  # the centre of O
    rep = check_plan(sc, X, r.inputs)
    assert not rep.ok
    assert not rep.spec_holds and not rep.intersample_ok and not rep.dynamics_ok
    assert any("crosses O" in p for p in rep.problems)
    assert any("specification does not hold" in p for p in rep.problems)


def test_verification_catches_broken_dynamics_only(tiny_plan):
    sc, r = tiny_plan
    U = r.inputs.copy()
    U[4, 0] += 0.05  # same states, another input: the states no longer follow the model
    rep = check_plan(sc, r.states, U)
    assert not rep.dynamics_ok and not rep.ok
    assert rep.spec_holds and rep.intersample_ok and rep.bounds_ok and rep.initial_ok
    assert rep.max_dynamics_residual > 1e-3
    assert any("dynamics" in p and "t=2 s" in p for p in rep.problems)


def test_verification_catches_bounds_and_initial_state(tiny_plan):
    sc, r = tiny_plan
    U = r.inputs.copy()
    U[0, 1] = 2.5  # acceleration bound is 2
    rep = check_plan(sc, r.states, U)
    assert not rep.bounds_ok and any("input ay" in p for p in rep.problems)
    X = r.states.copy()
    X[0, 0] += 0.01
    rep = check_plan(sc, X, r.inputs)
    assert not rep.initial_ok and any("initial state" in p for p in rep.problems)
    X = r.states.copy()
    X[5, 1] = 5.2  # outside the workspace (and the dynamics)
    rep = check_plan(sc, X, r.inputs)
    assert not rep.workspace_ok and any("outside the workspace" in p for p in rep.problems)


def test_verification_catches_a_corner_cut_between_samples():
    sc = tiny()
    P = np.array([[0.5, 0.5], [1.0, 2.5], [2.5, 1.0], [3.5, 2.0], [4.0, 3.2], [4.0, 3.6], [4.0, 4.0],
                  [4.0, 4.0], [4.0, 4.0], [4.0, 4.0], [4.0, 4.0]])
    X = np.zeros((11, 4))
    X[:, :2] = P
    rep = check_plan(sc, X, np.zeros((10, 2)))
    assert rep.spec_holds  # every sample avoids O ...
    assert not rep.intersample_ok  # ... but the segment from t=0.5 s to t=1 s crosses it
    assert any("crosses O at 0.5-1 s" in p for p in rep.problems)


def _moving_scenario(velocity, loop=False):
    data = yaml.safe_load(TINY_YAML)
    data["regions"] = {"M": {"polygon": [[0.0, 1.0], [0.5, 1.0], [0.5, 2.0], [0.0, 2.0]], "velocity": velocity}}
    data["vehicle"]["initial_state"] = {"x": 1.0, "y": 1.5}
    data["spec"] = "G !M"
    data["loop"] = loop
    return Scenario.from_mapping(data, "moving.yaml")


def test_verification_checks_moving_obstacles_in_their_own_frame():
    X = np.tile([1.0, 1.5, 0.0, 0.0], (11, 1))  # the vehicle waits (exact dynamics)
    U = np.zeros((10, 2))
    # M (0.5 m wide) jumps 1.5 m per step: at t = 0 it lies left of x = 1, at t = 0.5 s right of
    # it; no sample is inside, but M sweeps over the vehicle between the samples.
    rep = check_plan(_moving_scenario([3.0, 0.0]), X, U)
    assert rep.spec_holds and rep.dynamics_ok and rep.bounds_ok
    assert not rep.intersample_ok and any("crosses M at 0-0.5 s" in p for p in rep.problems)
    # a slow M never reaches the vehicle within 5 s: all clear
    rep = check_plan(_moving_scenario([0.05, 0.0]), X, U)
    assert rep.ok, rep.problems


def test_verification_checks_the_loop():
    X = np.tile([1.0, 1.5, 0.0, 0.0], (11, 1))
    U = np.zeros((10, 2))
    sc = _moving_scenario([0.0, -0.1], loop=True)
    rep = check_plan(sc, X, U)
    assert rep.loop_ok is True and rep.ok
    X[-1, 0] += 0.3
    rep = check_plan(sc, X, U)
    assert rep.loop_ok is False and not rep.ok
    assert any(p.startswith("loop") for p in rep.problems)


def test_verification_reports_non_finite_values(tiny_plan):
    sc, r = tiny_plan
    X = r.states.copy()
    X[2, 2] = math.nan
    rep = check_plan(sc, X, r.inputs)
    assert not rep.ok and "NaN" in rep.problems[0]


def test_verification_rejects_wrong_shapes(tiny_plan):
    sc, r = tiny_plan
    with pytest.raises(ValueError, match="inputs must have shape"):
        check_plan(sc, r.states, r.inputs[:-1])
    with pytest.raises(ValueError, match="states must have shape"):
        check_plan(sc, r.states[:, :2], r.inputs)
