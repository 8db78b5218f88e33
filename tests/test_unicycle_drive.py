"""The exact unicycle drives what it plans: the route with turns on the spot, the tube of
headings about a plan, the arc reference and its setpoints, the stub's turn feed-forward."""

from __future__ import annotations

import math

import numpy as np
import pytest

from encoders.bounds.heading_turns import least_turning, turn_lower_bound
from encoders.encoding.arc_lattice import TUBE_SPREAD, build_tube_edges
from encoders.encoding.encoder import encode
from encoders.encoding.problem import EncoderOptions, EncodingError
from encoders.heuristics.stop_turn_go import stop_turn_go_plan
from encoders.mtl import holds
from encoders.regions import labels
from encoders.solvers.backends import get_backend
from mission_server.flight.setpoints import (
    TYPE_MASK_POSITION_VELOCITY,
    ArcReference,
    PlanReference,
    setpoint_message,
)
from mission_server.planning.arc_start import completed_hint
from mission_server.planning.planner import PlanSettings, plan_scenario
from mission_server.planning.scenario import Scenario, load_scenario, resolve_scenario
from mission_server.planning.verification import check_plan
from sitl_stubs.control import CarController, Setpoint
from sitl_stubs.models import load_stub_model
from tests.conftest import shared_dir
from vehicles.unicycle import arc_step

UNICYCLE_DIR = shared_dir("scenarios") / "unicycle"
OPTIONS = EncoderOptions(inset=0.1, clearance=0.1)


def padded(X: np.ndarray, U: np.ndarray, N: int) -> tuple[np.ndarray, np.ndarray]:
    """The plan held at rest to N steps."""
    pad = N - U.shape[0]
    assert pad >= 0, f"{U.shape[0]} steps do not fit the horizon {N}"
    return np.vstack([X, np.repeat(X[-1:], pad, 0)]), np.vstack([U, np.zeros((pad, 2))])


def crossing_scenario() -> Scenario:
    """A straight run east to A, across the path of a region moving south through it."""
    return Scenario.from_mapping({
        "name": "crossing", "dt": 0.5, "horizon": 60,
        "workspace": {"polygon": [[0, 0], [12, 0], [12, 8], [0, 8]]},
        "vehicle": {"model": "unicycle", "initial_state": {"x": 1.0, "y": 4.0, "theta": 0.0},
                    "bounds": {"speed": [0.0, 3.0], "turn_rate": 1.5}},
        "cost": {"input_l1": [1.0, 1.0]},
        "regions": {"A": {"polygon": [[10, 3.5], [11, 3.5], [11, 4.5], [10, 4.5]]},
                    "M": {"polygon": [[5, 6], [7, 6], [7, 8], [5, 8]], "velocity": [0.0, -1.0]}},
        "spec": "F G[0,1] A & G !M",
    })


@pytest.mark.parametrize("name", ["ws1-unicycle-phi1", "ws2-unicycle-phi3"])
def test_the_route_with_turns_on_the_spot_is_an_exact_plan_of_the_shared_cases(name):
    sc = load_scenario(UNICYCLE_DIR / f"{name}.yaml")
    out = stop_turn_go_plan(sc.problem(), OPTIONS, max_steps=sc.horizon)
    assert out is not None, "no route within the horizon"
    X, U = padded(*out, sc.horizon)
    # every step either turns on the spot or drives straight, within the bounds
    assert np.all((np.abs(U[:, 0]) < 1e-12) | (np.abs(U[:, 1]) < 1e-12))
    assert np.all(U[:, 0] >= -1e-12) and np.all(U[:, 0] <= 3.0 + 1e-9) and np.all(np.abs(U[:, 1]) <= 1.5 + 1e-9)
    # the inputs integrated exactly give the states (FORMAT.md: to 1e-5)
    x = X[0]
    for t in range(sc.horizon):
        x = arc_step(x, U[t], sc.dt)
        np.testing.assert_allclose(x, X[t + 1], atol=1e-9)
    rep = check_plan(sc, X, U)
    assert rep.ok, rep.problems
    # the cost is the route's length and turns over dt
    length = np.sum(np.linalg.norm(np.diff(X[:, :2], axis=0), axis=1))
    turns = np.sum(np.abs(np.diff(X[:, 2])))
    assert float(np.abs(U).sum()) == pytest.approx((length + turns) / sc.dt, rel=1e-9)


def test_the_route_waits_for_a_moving_region_to_pass():
    sc = crossing_scenario()
    out = stop_turn_go_plan(sc.problem(), OPTIONS)
    assert out is not None
    X, U = out
    still = np.flatnonzero(np.all(np.abs(U) < 1e-12, axis=1))
    assert still.size > 0 and still[0] < 5, "it never waited before the crossing"
    Xp, Up = padded(X, U, sc.horizon)
    assert holds(sc.spec, labels(sc.regions, Xp[:, :2], sc.dt), sc.dt)
    rep = check_plan(sc, Xp, Up)
    assert rep.ok, rep.problems
    # without the wait it would have driven into the region
    moving = dict(sc.regions)["M"]
    assert not moving.is_moving or np.all(~moving.contains(Xp[:, :2], np.arange(len(Xp)) * sc.dt))


def test_tube_edges_hold_the_guide_and_reach_the_terminal_heading():
    guide = np.array([0.0, 0.5, 0.5, 1.0, 0.4])  # a plan: turns of at most 0.75 rad per step
    D = 2 * math.pi / 16
    edges, nodes = build_tube_edges(0.0, guide, TUBE_SPREAD, D, 0.75, terminal=0.4)
    turn = edges.phi
    assert np.all(np.abs(turn) <= 0.75 + 1e-9)
    for t in range(guide.size - 1):  # the guide's own step is an edge at every step
        e = edges.step == t
        assert np.any(np.isclose(edges.alpha[e], guide[t]) & np.isclose(turn[e], guide[t + 1] - guide[t]))
    last = edges.step == guide.size - 2
    assert np.allclose(edges.alpha[last] + turn[last], 0.4)  # every last edge ends at the terminal heading
    with pytest.raises(EncodingError, match="terminal heading"):
        sc = load_scenario(UNICYCLE_DIR / "ws1-unicycle-phi1.yaml")
        p = sc.problem(4, heading_guide=np.zeros(5), tail_positions=np.zeros((0, 2)),
                       terminal_state=np.array([np.nan, np.nan, 3.0]))
        encode(p)


def test_a_tube_about_a_plan_has_that_plan_among_its_solutions():
    sc = load_scenario(UNICYCLE_DIR / "ws2-unicycle-phi3.yaml")
    X, U = padded(*stop_turn_go_plan(sc.problem(), OPTIONS, max_steps=sc.horizon), sc.horizon)
    enc = encode(sc.problem(heading_guide=X[:, 2]), OPTIONS)
    assert enc.lattice is not None and enc.bound_is_subset
    hint = enc.hint_from(X, U)
    assert np.all(np.isfinite(hint[enc.lattice.y])), "the plan's steps are not the tube's edges"
    full = completed_hint(enc, hint, get_backend("highs"), 20.0)
    assert np.all(np.isfinite(full)) and enc.model.violation(full) <= 1e-6
    traj = enc.decode(full)
    rep = check_plan(sc, traj.states, traj.inputs)
    assert rep.ok, rep.problems
    # with its edges fixed, speeds and dwell places re-solved: never costlier than the plan
    assert float(np.abs(traj.inputs).sum()) <= float(np.abs(U).sum()) + 1e-6


@pytest.mark.slow
def test_plan_of_ws1_unicycle_starts_from_the_route_and_improves_it():
    sc = load_scenario(UNICYCLE_DIR / "ws1-unicycle-phi1.yaml")
    route = stop_turn_go_plan(sc.problem(), EncoderOptions(clearance=0.05), max_steps=sc.horizon)
    res = plan_scenario(sc, PlanSettings(time_limit=15, quiet=True))
    assert res.has_plan and res.verified, res.verification.problems if res.verification else res.status
    assert res.subset_only and res.bound is not None and res.bound <= res.objective + 1e-6
    assert route is not None and res.objective <= float(np.abs(route[1]).sum()) + 1e-6
    X = sc.vehicle.simulate(res.states[0], res.inputs)
    np.testing.assert_allclose(X, res.states, atol=1e-9)


# ------------------------------------------------------------------------ flight pieces
def test_arc_reference_follows_the_arcs_with_heading_and_turn_rate():
    x0 = np.array([1.0, 2.0, 0.3])
    inputs = [(1.0, 0.5), (0.0, 1.0), (2.0, 0.0), (1.5, -1.2)]
    X = [x0]
    for u in inputs:
        X.append(arc_step(X[-1], u, 0.5))
    X = np.array(X)
    model = load_scenario(UNICYCLE_DIR / "ws1-unicycle-phi1.yaml").vehicle
    ref = PlanReference.from_plan(model, X, 0.0, t0=10.0)
    assert isinstance(ref, ArcReference)
    np.testing.assert_allclose(ref.speed, [u[0] for u in inputs], atol=1e-12)
    np.testing.assert_allclose(ref.turn, [u[1] for u in inputs], atol=1e-12)
    for k, u in enumerate(inputs):
        for s in (0.0, 0.3, 0.7):
            sp = ref.sample(10.0 + (k + s) * 0.5)
            want = arc_step(X[k], u, s * 0.5)
            np.testing.assert_allclose(sp.position[:2], want[:2], atol=1e-12)
            assert sp.yaw == pytest.approx(want[2]) and sp.yaw_rate == pytest.approx(u[1])
            np.testing.assert_allclose(sp.velocity[:2], u[0] * np.array([math.cos(want[2]), math.sin(want[2])]))
    end = ref.sample(100.0)
    np.testing.assert_allclose(end.position[:2], X[-1, :2]) and np.allclose(end.velocity, 0.0)
    # the setpoint carries the heading in NED (from north, clockwise) and the turn clockwise
    msg = setpoint_message(ref.sample(10.2), 0, type_mask=TYPE_MASK_POSITION_VELOCITY)
    sp = ref.sample(10.2)
    assert not msg.type_mask & 1024 and not msg.type_mask & 2048
    assert msg.yaw == pytest.approx(math.pi / 2 - sp.yaw) and msg.yaw_rate == pytest.approx(-sp.yaw_rate)
    # a quadrotor's reference still ignores yaw
    plain = setpoint_message(PlanReference(np.zeros((2, 3)), np.zeros((2, 3)), 0.5).sample(0.1), 0)
    assert plain.type_mask == TYPE_MASK_POSITION_VELOCITY


def test_stub_car_adds_the_turn_rate_feed_forward():
    ctl = CarController(load_stub_model("car"))
    x = np.array([0.0, 0.0, 0.0])
    on_arc = Setpoint(position=np.array([0.0, 0.0, math.nan]), velocity=np.array([1.0, 0.0, 0.0]), yaw=0.0,
                      yaw_rate=0.8)
    u = ctl.control(x, on_arc, 0.01)
    assert u[0] == pytest.approx(1.0) and u[1] == pytest.approx(0.8)
    turning = Setpoint(position=np.array([0.0, 0.0, math.nan]), velocity=np.zeros(3), yaw=0.1, yaw_rate=1.0)
    u = ctl.control(x, turning, 0.01)
    assert u[0] == 0.0 and u[1] == pytest.approx(min(1.0 + 3.0 * 0.1, 1.5))


@pytest.mark.parametrize("name", ["ws1-unicycle-phi1", "ws2-unicycle-phi3"])
def test_shipped_unicycle_cases_are_the_shared_ones_and_named(name):
    shipped = resolve_scenario(name)
    assert shipped.parent.name == "unicycle"
    assert shipped.read_bytes() == (UNICYCLE_DIR / f"{name}.yaml").read_bytes()
    assert load_scenario(shipped).vehicle.name == "unicycle"


# ------------------------------------------------------------------------ the turning bound
def test_least_turning_of_the_shared_cases():
    ws1 = load_scenario(UNICYCLE_DIR / "ws1-unicycle-phi1.yaml")
    # east from (0.5, 0.5) to B, north to C, west to A: 0.059 + (pi - 0.29 - 0.059) rad at least
    assert turn_lower_bound(ws1.problem()) == pytest.approx(math.pi - math.atan2(1.5, 5.0), abs=1e-9)
    ws2 = load_scenario(UNICYCLE_DIR / "ws2-unicycle-phi3.yaml")
    assert 4.0 < turn_lower_bound(ws2.problem()) < 4.5
    assert least_turning(0.0, [None, None]) == 0.0
    assert least_turning(0.0, [(math.pi / 2, 0.1)]) == pytest.approx(math.pi / 2)
    assert least_turning(0.0, [(-0.5, 1.0)]) == 0.0  # the start heading lies in the arc


def test_the_turning_bound_is_below_the_turning_of_random_exact_trajectories():
    """Random exact unicycle trajectories (speeds >= 0) with small squares around some of their
    samples as dwell regions: the bound over every order is at most the heading's total
    variation, whatever the trajectory."""
    rng = np.random.default_rng(7)
    for trial in range(300):
        n = 30
        U = np.column_stack([rng.uniform(0.0, 3.0, n) * (rng.random(n) < 0.8), rng.uniform(-1.5, 1.5, n)])
        X = [np.array([0.0, 0.0, rng.uniform(-math.pi, math.pi)])]
        for u in U:
            X.append(arc_step(X[-1], u, 0.5))
        X = np.array(X)
        picks = np.sort(rng.choice(np.arange(3, n + 1), size=3, replace=False))
        half = rng.uniform(0.05, 0.4)
        regions = {f"R{i}": {"polygon": [[X[k, 0] - half, X[k, 1] - half], [X[k, 0] + half, X[k, 1] - half],
                                         [X[k, 0] + half, X[k, 1] + half], [X[k, 0] - half, X[k, 1] + half]]}
                   for i, k in enumerate(picks)}
        sc = Scenario.from_mapping({
            "name": "random", "dt": 0.5, "horizon": n,
            "workspace": {"polygon": [[-50, -50], [50, -50], [50, 50], [-50, 50]]},
            "cost": {"input_l1": [1.0, 1.0]},
            "vehicle": {"model": "unicycle", "initial_state": {"x": 0.0, "y": 0.0, "theta": float(X[0, 2])},
                        "bounds": {"speed": [0.0, 3.0], "turn_rate": 1.5}},
            "regions": regions, "spec": " & ".join(f"F G[0,0] R{i}" for i in range(3)),
        })
        tv = float(np.sum(np.abs(np.diff(X[:, 2]))))
        assert turn_lower_bound(sc.problem()) <= tv + 1e-9, trial


def test_a_car_case_as_the_exact_unicycle_keeps_its_states_bounds_and_spec():
    car = load_scenario(resolve_scenario("ws1-car-phi1"))
    uni = car.as_exact_unicycle()
    assert car.vehicle.name == "car" and uni.vehicle.name == "unicycle"
    assert uni.vehicle.state_names == car.vehicle.state_names and uni.vehicle.input_names == car.vehicle.input_names
    np.testing.assert_array_equal(uni.initial_state, car.initial_state)
    np.testing.assert_array_equal(uni.vehicle.input_upper, car.vehicle.input_upper)
    assert uni.spec_text == car.spec_text and uni.regions is car.regions
    assert uni.as_exact_unicycle() is uni
