"""The exact unicycle: model, scenario loading, arc lattice encoding, arc verification, plans."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import shapely
import yaml
from scipy.optimize import linprog

from encoders.bounds.chord_relaxation import chord_problem, chord_task_bound
from encoders.encoding.arc_lattice import build_edges, lattice_turns
from encoders.encoding.encoder import encode
from encoders.heuristics.arc_legs import leg_plan
from encoders.solvers.backends import get_backend
from mission_server.planning.planner import PlanSettings, encode_scenario, plan_scenario
from mission_server.planning.scenario import Scenario, ScenarioError, load_scenario
from mission_server.planning.verification import check_plan
from tests.conftest import shared_dir
from vehicles import ModelConfigError, build_model
from vehicles.plants import UnicyclePlant, plant_for
from vehicles.unicycle import UnicycleModel, arc_step

UNICYCLE_DIR = shared_dir("scenarios") / "unicycle"
CFG = {"model": "unicycle", "initial_state": {"x": 0.5, "y": 0.5, "theta": 0.0},
       "bounds": {"speed": [0.0, 3.0], "turn_rate": 1.5}}


def small_scenario(horizon: int = 10, theta: float = 0.0, spec: str = "F G[0,0.5] A & G !O") -> Scenario:
    """A short mission: reach A (north-east) around the obstacle O."""
    return Scenario.from_mapping({
        "name": "small-unicycle", "dt": 0.5, "horizon": horizon,
        "workspace": {"polygon": [[0, 0], [6, 0], [6, 6], [0, 6]]},
        "vehicle": {**copy.deepcopy(CFG), "initial_state": {"x": 0.5, "y": 0.5, "theta": theta}},
        "cost": {"input_l1": [1.0, 1.0]},
        "regions": {"A": {"polygon": [[3.0, 3.5], [4.5, 3.5], [4.5, 5.0], [3.0, 5.0]]},
                    "O": {"polygon": [[1.5, 1.0], [3.0, 1.0], [3.0, 3.0], [1.5, 3.0]]}},
        "spec": spec,
    })


# ---------------------------------------------------------------------------- model
def test_model_names_bounds_and_no_affine_modes():
    m = build_model("unicycle", CFG, 0.5)
    assert isinstance(m, UnicycleModel)
    assert m.state_names == ("x", "y", "theta") and m.input_names == ("speed", "turn_rate")
    assert m.n_modes == 0 and not m.is_lti
    assert list(m.input_lower) == [0.0, -1.5] and list(m.input_upper) == [3.0, 1.5]
    assert m.lattice_headings == 16


@pytest.mark.parametrize("u", [(2.0, 1.2), (1.0, -0.7), (3.0, 1.5)])
def test_step_is_formats_exact_arc(u):
    m = build_model("unicycle", CFG, 0.5)
    x = np.array([1.0, 2.0, 0.3])
    th1 = x[2] + 0.5 * u[1]
    expected = [x[0] + u[0] / u[1] * (math.sin(th1) - math.sin(x[2])),
                x[1] - u[0] / u[1] * (math.cos(th1) - math.cos(x[2])), th1]
    np.testing.assert_allclose(m.step(x, u), expected, atol=1e-12)
    np.testing.assert_allclose(plant_for(m).step(x, u, 0.5), expected, atol=1e-12)
    assert isinstance(plant_for(m), UnicyclePlant)


def test_straight_and_tiny_turns_are_continuous():
    x = np.array([1.0, 2.0, 0.3])
    straight = arc_step(x, [2.0, 0.0], 0.5)
    np.testing.assert_allclose(straight, [1.0 + math.cos(0.3), 2.0 + math.sin(0.3), 0.3], atol=1e-15)
    np.testing.assert_allclose(arc_step(x, [2.0, 1e-9], 0.5), straight, atol=1e-9)
    m = build_model("unicycle", CFG, 0.5)
    X = m.simulate(x, [[1.0, 0.5], [2.0, -1.0]])
    np.testing.assert_allclose(X[2], arc_step(arc_step(x, [1.0, 0.5], 0.5), [2.0, -1.0], 0.5))


@pytest.mark.parametrize("change, key", [
    ({"bounds": {"turn_rate": -1.0}}, "bounds.turn_rate"),
    ({"bounds": {"speed": [3.0, 0.0]}}, "bounds.speed"),
    ({"headings": 8}, "headings"),
    ({"lattice_headings": 0}, "lattice_headings"),
    ({"lattice_headings": 2.5}, "lattice_headings"),
])
def test_config_errors_name_the_key(change, key):
    with pytest.raises(ModelConfigError) as e:
        build_model("unicycle", {**CFG, **change}, 0.5)
    assert e.value.key == key


def test_shared_unicycle_scenarios_load():
    for path in sorted(UNICYCLE_DIR.glob("*.yaml")):
        sc = load_scenario(path)
        assert sc.vehicle.name == "unicycle"
        assert sc.initial_state[2] == 0.0


def test_scenario_error_for_bad_unicycle_value():
    data = yaml.safe_load((UNICYCLE_DIR / "ws1-unicycle-phi1.yaml").read_text())
    data["vehicle"]["bounds"]["speed"] = "fast"
    with pytest.raises(ScenarioError, match="vehicle.bounds.speed"):
        Scenario.from_mapping(data)


# --------------------------------------------------------------------------- lattice
@pytest.mark.parametrize("K, J", [(16, 1), (24, 2), (32, 3), (8, 0)])
def test_lattice_turns(K, J):
    assert lattice_turns(1.5, 0.5, K) == J


def test_every_edge_is_an_exact_arc_inside_its_triangle():
    edges, _ = build_edges(0.0, 3, 24, 2, 0.75)
    g, a = edges.chord, edges.apex
    dt, s = 0.5, 2.0
    for e in range(edges.step.size):
        x = np.array([0.0, 0.0, edges.alpha[e]])
        u = np.array([s, edges.phi[e] / dt])
        np.testing.assert_allclose(arc_step(x, u, dt)[:2], dt * s * g[e], atol=1e-12)
        if abs(edges.phi[e]) > 0:
            tri = shapely.Polygon([(0, 0), tuple(dt * s * g[e]), tuple(dt * s * a[e])]).buffer(1e-9)
            pts = [arc_step(x, u, f * dt)[:2] for f in np.linspace(0, 1, 21)]
            assert all(tri.covers(shapely.Point(p)) for p in pts)


def test_off_lattice_start_turns_onto_the_lattice():
    edges, _ = build_edges(0.1, 2, 16, 1, 0.75)
    first = edges.step == 0
    assert np.all(edges.alpha[first] == 0.1)
    D = 2 * math.pi / 16
    heads = (0.1 + edges.phi[first]) / D
    np.testing.assert_allclose(heads, np.round(heads), atol=1e-12)
    assert np.all(np.abs(edges.phi[first]) <= 0.75)


# ---------------------------------------------------------------------- verification
def _arc_states(x0, U, dt=0.5):
    X = [np.asarray(x0, float)]
    for u in U:
        X.append(arc_step(X[-1], u, dt))
    return np.array(X), np.asarray(U, float)


def _one_arc(obstacle: list[tuple[float, float]] | None) -> Scenario:
    obstacle = obstacle or _square((5.0, 5.0))  # none near the arc
    return Scenario.from_mapping({
        "name": "one-arc", "dt": 0.5, "horizon": 1,
        "workspace": {"polygon": [[0, 0], [6, 0], [6, 6], [0, 6]]},
        "vehicle": copy.deepcopy(CFG), "cost": {"input_l1": 1.0},
        "regions": {"O": {"polygon": [list(p) for p in obstacle]}}, "spec": "G !O",
    })


def _square(c, h=0.02):
    return [(c[0] - h, c[1] - h), (c[0] + h, c[1] - h), (c[0] + h, c[1] + h), (c[0] - h, c[1] + h)]


def test_verification_checks_the_arc_not_the_chord():
    # a left turn of 0.75 rad on radius 2 m: the arc bulges 0.139 m to the right of its chord
    X, U = _arc_states([1.0, 1.0, 0.0], [[3.0, 1.5]])
    mid = (X[0, :2] + X[1, :2]) / 2
    d = X[1, :2] - X[0, :2]
    right = np.array([d[1], -d[0]]) / np.linalg.norm(d)
    sag = 2.0 * (1 - math.cos(0.375))
    on_chord = check_plan(_one_arc(_square(mid)), X, U)
    assert on_chord.intersample_ok, on_chord.problems  # the chord crosses it, the arc does not
    on_arc = check_plan(_one_arc(_square(mid + sag * right)), X, U)
    assert not on_arc.intersample_ok  # the arc crosses it, the chord does not
    assert "arc between samples crosses O" in " ".join(on_arc.problems)


def test_verification_arc_leaving_the_workspace_fails():
    # symmetric left turn from heading -0.375: both samples at y = 0.1, the arc dips to -0.039
    X, U = _arc_states([1.0, 0.1, -0.375], [[3.0, 1.5]])
    assert X[1, 1] == pytest.approx(0.1)
    rep = check_plan(_one_arc(None), X, U)
    assert not rep.workspace_ok and "arc between samples leaves the workspace" in " ".join(rep.problems)
    X2, U2 = _arc_states([1.0, 0.2, -0.375], [[3.0, 1.5]])
    assert check_plan(_one_arc(None), X2, U2).workspace_ok


def test_verification_dynamics_and_drift():
    sc = small_scenario(horizon=3, spec="true")
    X, U = _arc_states([0.5, 0.5, 0.0], [[1.0, 0.5], [2.0, -1.0], [1.0, 0.0]])
    assert check_plan(sc, X, U).dynamics_ok
    bad = X.copy()
    bad[2, 0] += 1e-3
    rep = check_plan(sc, bad, U)
    assert not rep.dynamics_ok and rep.max_dynamics_residual > 0.9e-3


# ------------------------------------------------------------------------- encoding
#: the plans here are checked for exactness, not optimality: the solve may stop at this gap
#: (the chord bound is 30-45 % below the lattice's plans; SCIP divides the gap by the bound)
SMALL_GAP = 0.95


@pytest.mark.slow
@pytest.mark.solo  # a wall-clock solver budget with little to spare
def test_encoding_plans_an_exact_unicycle_and_reports_a_subset_bound():
    sc = small_scenario(horizon=10)
    res = plan_scenario(sc, PlanSettings(time_limit=20, gap=SMALL_GAP, quiet=True))
    assert res.has_plan and res.verified, res.verification.problems
    assert res.subset_only
    out = res.to_json()
    assert "subset_bound" in out and "subset_gap" in out
    assert out["bound"] is None or out["bound"] <= res.objective + 1e-6
    if out["subset_bound"] is not None and out["bound"] is not None:
        assert out["bound"] <= out["subset_bound"] + 1e-6
    if res.status == "optimal":
        assert res.gap is not None and res.gap <= SMALL_GAP
    # the inputs integrated exactly reproduce the states
    X = build_model("unicycle", CFG, 0.5).simulate(res.states[0], res.inputs)
    np.testing.assert_allclose(X, res.states, atol=1e-9)
    # the cost is the exact cost of the inputs
    assert res.objective == pytest.approx(float(np.abs(res.inputs).sum()), rel=1e-6)


@pytest.mark.slow
@pytest.mark.solo  # a wall-clock solver budget with little to spare
def test_encoding_from_an_off_lattice_heading():
    sc = small_scenario(horizon=10, theta=0.1)
    res = plan_scenario(sc, PlanSettings(time_limit=20, gap=SMALL_GAP, quiet=True))
    assert res.has_plan and res.verified, res.verification.problems
    assert res.states[0, 2] == pytest.approx(0.1)


def test_encoding_sizes_grow_with_the_lattice():
    sizes = []
    for K in (16, 24, 32):
        data = yaml.safe_load((UNICYCLE_DIR / "ws1-unicycle-phi1.yaml").read_text())
        data["vehicle"]["lattice_headings"] = K
        data["horizon"] = 6
        data["spec"] = "G !(O1 | O2)"
        lattice = encode(Scenario.from_mapping(data).problem()).lattice
        assert lattice.headings == K and lattice.turns == lattice_turns(1.5, 0.5, K)
        sizes.append(lattice.y.size)
    assert sizes[0] < sizes[1] < sizes[2]


def test_chord_relaxation_cost_is_below_the_unicycle_cost():
    # the relaxed cost of any chord is at most its length: w cos(pi/2M) * gauge <= |v|
    sc = small_scenario()
    rel = chord_problem(sc.problem())
    B = rel.vehicle.modes[0].B / 0.5
    w = rel.weights[0]
    for ang in np.linspace(0, 2 * math.pi, 37):
        v = np.array([math.cos(ang), math.sin(ang)])
        M = B.shape[1]
        r = linprog(np.ones(2 * M), A_eq=np.hstack([B, -B]), b_eq=v, bounds=(0, None), method="highs")
        assert w * r.fun <= 1.0 + 1e-9


@pytest.mark.slow
@pytest.mark.solo  # a wall-clock solver budget with little to spare
def test_ws1_unicycle_leg_plan_is_a_verified_lattice_plan_above_the_bound():
    """ws1-unicycle-phi1's first plan, step by step: the chord bound (valid for the exact
    model), a leg-by-leg lattice plan at fixed dwell starts (those of a slower point vehicle, as
    arc_first_hint tries first), that plan as a hint of the full lattice MILP (every step one of
    its edges), and the monitor's verdict. The end-to-end ``plan`` of the shared scenarios within
    a time limit is a measurement (docs/benchmarks.md), not a check: its first plan depends on
    how far the dives get in their share of the time."""
    sc = load_scenario(UNICYCLE_DIR / "ws1-unicycle-phi1.yaml")
    enc = encode_scenario(sc, PlanSettings())
    tb = chord_task_bound(enc.problem, time_limit=20)
    assert tb.status == "optimal" and tb.bound > 0
    length = {task.region: int(task.length) for task in tb.tasks}
    dwells = [(name, first, length[name]) for name, first in (("A", 11), ("B", 43), ("C", 33))]
    found = leg_plan(enc.problem, dwells, get_backend("highs"), 40.0, enc.options)
    assert found is not None
    X, U = found
    assert X.shape == (sc.horizon + 1, 3) and U.shape == (sc.horizon, 2)
    hint = np.full(enc.model.num_variables, np.nan)
    assert enc.lattice.hint(hint, X, U)
    rep = check_plan(sc, X, U)
    assert rep.ok, rep.problems
    cost = float(np.abs(U).sum())
    print(f"ws1 unicycle leg plan {cost:.4f}, chord bound {tb.bound:.4f}")
    assert tb.bound <= cost
