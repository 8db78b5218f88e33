"""Tests of vehicles/: discretizations, mode selection, config validation, plants, scenarios."""

from __future__ import annotations

import copy
import math
import pickle

import numpy as np
import pytest
import yaml
from scipy.integrate import solve_ivp

import vehicles
from tests.conftest import shared_dir
from vehicles import ModelConfigError, VehicleModel, build_model, car, double_integrator, quadrotor
from vehicles.base import AffineMode, G, zoh
from vehicles.plants import (
    DiscreteModelPlant,
    DoubleIntegratorPlant,
    Plant,
    QuadrotorPlant,
    UnicyclePlant,
    euler_to_matrix,
    matrix_to_euler,
    plant_for,
    simulate,
)

# the shared case studies (tests/conftest.py finds them)
SCENARIO_DIR = shared_dir("scenarios")
SCENARIOS = sorted(SCENARIO_DIR.glob("*.yaml"))

QUAD_CFG = {
    "model": "quadrotor", "mass": 1.0, "inertia": [0.01, 0.01, 0.02],
    "initial_state": {"x": 0.5, "y": 0.5, "z": 1.0},
    "bounds": {"z": [0.5, 3.0], "velocity": 2.0, "angle": 0.3, "angular_rate": 2.0,
               "thrust": 5.0, "torque": 0.1},
}
CAR_CFG = {
    "model": "car", "headings": 8, "nominal_speed": 1.0,
    "initial_state": {"x": 0.5, "y": 0.5, "theta": 0.0},
    "bounds": {"speed": [0.0, 3.0], "turn_rate": 1.5},
}
DI_CFG = {"model": "double_integrator", "initial_state": {"x": 0.5, "y": 0.5},
          "bounds": {"velocity": 2.0, "acceleration": 2.0}}
LIN_CFG = {
    "model": "linear",
    "A": [[1.0, 0.0, 0.5, 0.0], [0.0, 1.0, 0.0, 0.5], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
    "B": [[0.125, 0.0], [0.0, 0.125], [0.5, 0.0], [0.0, 0.5]],
    "position": [0, 1],
    "state_bounds": [None, None, [-2.0, 2.0], [None, 2.0]],
    "input_bounds": [[-1.0, 1.0], None],
    "initial_state": [0.5, 0.5, 0.0, 0.0],
}


def with_changes(cfg: dict, path: str, value, delete: bool = False) -> dict:
    """A deep copy of cfg with the dotted ``path`` set to ``value`` (or deleted)."""
    out = copy.deepcopy(cfg)
    *parents, last = path.split(".")
    node = out
    for p in parents:
        node = node[p]
    if delete:
        del node[last]
    else:
        node[last] = value
    return out


def integrate_affine(A, B, c, x0, u, dt):
    """Fine numerical integration of ẋ = A x + B u + c with u constant over dt."""
    sol = solve_ivp(lambda t, x: A @ x + B @ u + c, (0.0, dt), x0, method="DOP853",
                    rtol=1e-12, atol=1e-12)
    return sol.y[:, -1]


# ---- zero-order hold ------------------------------------------------------------------
def test_zoh_quadrotor_matches_fine_integration():
    dt = 0.5
    model = build_model("quadrotor", QUAD_CFG, dt)
    A, B = quadrotor.continuous_matrices(1.0, (0.01, 0.01, 0.02))
    rng = np.random.default_rng(0)
    for _ in range(3):
        x0 = rng.normal(size=10)
        u = rng.normal(size=3) * [1.0, 0.05, 0.05]
        ref = integrate_affine(A, B, np.zeros(10), x0, u, dt)
        np.testing.assert_allclose(model.step(x0, u), ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(model.modes[0].c, np.zeros(10))


def test_zoh_car_affine_matches_fine_integration():
    dt = 0.5
    model = build_model("car", CAR_CFG, dt)
    rng = np.random.default_rng(1)
    for k in (0, 3, 8, 13, 16):
        th = model.extras["headings"][k]
        A, B, c = car.continuous_affine(th, 1.0)
        x0 = np.array([rng.normal(), rng.normal(), th + 0.1 * rng.normal()])
        u = np.array([rng.uniform(0, 3), rng.uniform(-1.5, 1.5)])
        np.testing.assert_allclose(model.modes[k].step(x0, u),
                                   integrate_affine(A, B, c, x0, u, dt), rtol=1e-9, atol=1e-9)


def test_zoh_generic_against_closed_form_double_integrator():
    dt = 0.3
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    B = np.zeros((4, 2))
    B[2, 0] = B[3, 1] = 1.0
    mode = zoh(A, B, dt)
    Ad, Bd = double_integrator.discrete_matrices(dt)
    np.testing.assert_allclose(mode.A, Ad, atol=1e-15)
    np.testing.assert_allclose(mode.B, Bd, atol=1e-15)


# ---- quadrotor ------------------------------------------------------------------------
def test_quadrotor_names_bounds_and_paper_matrices():
    model = build_model("quadrotor", QUAD_CFG, 0.5)
    assert model.state_names == ("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "p", "q")
    assert model.input_names == ("thrust", "torque_x", "torque_y")
    assert model.position_index == (0, 1) and model.is_lti and model.mode_state is None
    np.testing.assert_array_equal(model.state_lower,
                                  [-np.inf, -np.inf, 0.5, -2, -2, -2, -0.3, -0.3, -2, -2])
    np.testing.assert_array_equal(model.state_upper,
                                  [np.inf, np.inf, 3.0, 2, 2, 2, 0.3, 0.3, 2, 2])
    np.testing.assert_array_equal(model.input_lower, [-5.0, -0.1, -0.1])
    np.testing.assert_array_equal(model.input_upper, [5.0, 0.1, 0.1])
    A, B = quadrotor.continuous_matrices(2.0, (0.01, 0.02, 0.03))
    assert A[3, 7] == G and A[4, 6] == -G          # vx' = g theta, vy' = -g phi
    assert A[6, 8] == 1 and A[7, 9] == 1           # phi' = p, theta' = q
    np.testing.assert_array_equal(A[0:3, 3:6], np.eye(3))
    assert B[5, 0] == 0.5 and B[8, 1] == 100.0 and B[9, 2] == 50.0
    assert np.count_nonzero(A) == 7 and np.count_nonzero(B) == 3
    assert model.extras["mass"] == 1.0 and model.extras["inertia"] == (0.01, 0.01, 0.02)


def test_quadrotor_hover_is_an_equilibrium():
    model = build_model("quadrotor", QUAD_CFG, 0.5)
    hover = np.zeros(10)
    hover[:3] = [3.0, -2.0, 1.5]
    np.testing.assert_array_equal(model.step(hover, np.zeros(3)), hover)
    np.testing.assert_allclose(plant_for(model).step(hover, np.zeros(3), 0.5), hover, atol=1e-12)


def test_quadrotor_sign_conventions_in_plant():
    """Pitch up accelerates +x, roll right accelerates -y, in the plant as in the model."""
    model = build_model("quadrotor", QUAD_CFG, 0.5)
    plant = plant_for(model)
    x = np.zeros(10)
    x[2] = 1.0
    x[7] = 0.05                                     # theta > 0
    for f in (model.step, lambda x, u: plant.step(x, u, 0.5)):
        assert f(x, np.zeros(3))[3] > 0
    x[7], x[6] = 0.0, 0.05                          # phi > 0
    for f in (model.step, lambda x, u: plant.step(x, u, 0.5)):
        assert f(x, np.zeros(3))[4] < 0


def test_quadrotor_plant_agrees_with_model_to_first_order():
    """Deviation from hover scaled by eps: plant - model = O(eps^2)."""
    model = build_model("quadrotor", QUAD_CFG, 0.5)
    plant = plant_for(model)
    rng = np.random.default_rng(2)
    hover = np.zeros(10)
    hover[:3] = [1.0, 2.0, 1.0]
    dx = rng.normal(size=10) * [0, 0, 0, 1, 1, 1, 0.1, 0.1, 0.5, 0.5]
    du = rng.normal(size=3) * [1.0, 0.01, 0.01]
    errors = []
    for eps in (0.1, 0.05, 0.025):
        x, u = hover + eps * dx, eps * du
        errors.append(np.abs(plant.step(x, u, 0.5) - model.step(x, u)).max())
        motion = np.abs(model.step(x, u) - hover).max()
        assert errors[-1] < 0.05 * motion           # small next to the motion itself
    for e_big, e_small in zip(errors, errors[1:]):
        assert 3.5 < e_big / e_small < 4.5          # halving eps quarters the error


def test_quadrotor_plant_rk4_accuracy_and_full_state():
    plant = QuadrotorPlant(1.0, (0.01, 0.012, 0.02))
    x = np.array([0, 0, 1, 0.3, -0.2, 0.1, 0.1, -0.05, 0.0, 0.4, -0.3, 0.0])  # psi = r = 0
    u = np.array([0.5, 0.002, -0.001])
    coarse = plant.step_full(x, u, 0.5)
    fine = QuadrotorPlant(1.0, (0.01, 0.012, 0.02), max_substep=0.001).step_full(x, u, 0.5)
    np.testing.assert_allclose(coarse, fine, atol=1e-9)
    assert abs(coarse[8]) > 0                       # yaw drifts with u3 = 0 when p, q != 0
    x10 = np.delete(x, [8, 11])
    np.testing.assert_allclose(plant.step(x10, u, 0.5), np.delete(coarse, [8, 11]), atol=1e-12)


def test_euler_round_trip():
    for ang in [(0.1, -0.2, 0.3), (-0.3, 0.25, -1.0), (0.0, 0.0, 0.0)]:
        R = euler_to_matrix(*ang)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
        np.testing.assert_allclose(matrix_to_euler(R), ang, atol=1e-14)


# ---- car ------------------------------------------------------------------------------
def test_car_modes_default_range():
    model = build_model("car", CAR_CFG, 0.5)
    K = 8
    assert model.state_names == ("x", "y", "theta")
    assert model.input_names == ("speed", "turn_rate")
    assert model.n_modes == 2 * K + 1 and model.mode_state == 2
    np.testing.assert_allclose(model.extras["headings"], 2 * np.pi * np.arange(-K, K + 1) / K)
    assert model.state_lower[2] == pytest.approx(-2 * np.pi - np.pi / K)
    assert model.state_upper[2] == pytest.approx(2 * np.pi + np.pi / K)
    np.testing.assert_allclose(model.mode_upper - model.mode_lower, 2 * np.pi / K)
    np.testing.assert_array_equal(model.mode_lower[1:], model.mode_upper[:-1])
    np.testing.assert_array_equal(model.input_lower, [0.0, -1.5])
    np.testing.assert_array_equal(model.input_upper, [3.0, 1.5])


def test_car_mode_selection_picks_nearest_heading():
    model = build_model("car", CAR_CFG, 0.5)
    headings = np.array(model.extras["headings"])
    rng = np.random.default_rng(3)
    for th in rng.uniform(model.state_lower[2], model.state_upper[2], size=200):
        k = model.mode_of([0.0, 0.0, th])
        assert k == int(np.argmin(np.abs(headings - th)))
        assert model.mode_lower[k] <= th <= model.mode_upper[k]
    # outside the tiled range: the nearest end mode
    assert model.mode_of([0, 0, -100.0]) == 0
    assert model.mode_of([0, 0, 100.0]) == model.n_modes - 1
    with pytest.raises(ValueError):
        model.mode_of([0, 0, math.nan])


def test_car_linearization_exact_at_linearization_point():
    model = build_model("car", CAR_CFG, 0.5)
    plant = plant_for(model)
    for k, th in enumerate(model.extras["headings"]):
        x = np.array([1.0, 2.0, th])
        assert model.mode_of(x) == k
        np.testing.assert_allclose(model.step(x, [1.0, 0.0]), plant.step(x, [1.0, 0.0], 0.5),
                                   atol=1e-12)


def test_car_model_close_to_unicycle_for_small_deviation():
    model = build_model("car", CAR_CFG, 0.5)
    plant = plant_for(model)
    th = model.extras["headings"][9]
    errors = []
    for eps in (0.1, 0.05):
        x = np.array([1.0, 2.0, th + eps])
        u = np.array([1.0 + eps, eps])
        errors.append(np.abs(model.step(x, u) - plant.step(x, u, 0.5)).max())
    assert errors[0] < 0.01
    assert 3.0 < errors[0] / errors[1] < 5.0        # second order in the deviation


def test_car_theta_range_narrows_modes():
    cfg = dict(CAR_CFG, theta_range=[-math.pi, math.pi])
    model = build_model("car", cfg, 0.5)
    np.testing.assert_allclose(model.extras["headings"], np.pi * np.arange(-4, 5) / 4)
    assert model.mode_lower[0] == -math.pi and model.mode_upper[-1] == math.pi
    assert model.state_lower[2] == -math.pi and model.state_upper[2] == math.pi
    assert model.mode_upper[0] == pytest.approx(-math.pi + math.pi / 8)
    model = build_model("car", dict(CAR_CFG, theta_range=[0.0, 0.5]), 0.5)
    np.testing.assert_allclose(model.extras["headings"], [0.0, np.pi / 4])
    np.testing.assert_allclose(model.mode_lower, [0.0, np.pi / 8])
    np.testing.assert_allclose(model.mode_upper, [np.pi / 8, 0.5])


def test_unicycle_plant_closed_form_matches_integration():
    plant = UnicyclePlant()
    x0 = np.array([0.3, -0.2, 0.7])
    for u in ([1.5, 0.8], [2.0, 0.0], [-1.0, -1.2], [1.0, 1e-9]):
        sol = solve_ivp(lambda t, s: [u[0] * math.cos(s[2]), u[0] * math.sin(s[2]), u[1]],
                        (0, 0.5), x0, method="DOP853", rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(plant.step(x0, u, 0.5), sol.y[:, -1], atol=1e-10)


# ---- double integrator and linear -----------------------------------------------------
def test_double_integrator_formulas_and_plant():
    dt = 0.5
    model = build_model("double_integrator", DI_CFG, dt)
    assert model.state_names == ("x", "y", "vx", "vy") and model.input_names == ("ax", "ay")
    x = np.array([1.0, 2.0, 0.5, -0.3])
    u = np.array([0.4, -1.0])
    expected = [1.0 + dt * 0.5 + dt**2 / 2 * 0.4, 2.0 - dt * 0.3 - dt**2 / 2 * 1.0,
                0.5 + dt * 0.4, -0.3 - dt * 1.0]
    np.testing.assert_allclose(model.step(x, u), expected, atol=1e-15)
    np.testing.assert_allclose(plant_for(model).step(x, u, dt), expected, atol=1e-15)
    np.testing.assert_array_equal(model.state_upper, [np.inf, np.inf, 2.0, 2.0])
    np.testing.assert_array_equal(model.input_lower, [-2.0, -2.0])
    # the exact plant at another step agrees with two model steps
    np.testing.assert_allclose(DoubleIntegratorPlant().step(x, u, 2 * dt),
                               model.simulate(x, [u, u])[-1], atol=1e-14)


def test_linear_model_and_plant():
    model = build_model("linear", LIN_CFG, 0.5)
    assert model.state_names == ("s0", "s1", "s2", "s3")
    assert model.input_names == ("u0", "u1")
    assert model.position_index == (0, 1)
    np.testing.assert_array_equal(model.state_lower, [-np.inf, -np.inf, -2.0, -np.inf])
    np.testing.assert_array_equal(model.state_upper, [np.inf, np.inf, 2.0, 2.0])
    np.testing.assert_array_equal(model.input_lower, [-1.0, -np.inf])
    plant = plant_for(model)
    assert isinstance(plant, DiscreteModelPlant) and isinstance(plant, Plant)
    x, u = np.array([1.0, 2.0, 0.5, -0.3]), np.array([0.4, -1.0])
    np.testing.assert_array_equal(plant.step(x, u, 0.5), model.step(x, u))
    with pytest.raises(ValueError, match="step"):
        plant.step(x, u, 0.25)


@pytest.mark.parametrize("path, value, key, fragment", [
    ("A", [[1.0, 0.0], [0.0, 1.0, 0.0]], "A", "lengths [2, 3]"),
    ("A", [[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]], "A", "n = 3"),
    ("A", [[1.0]], "A", "at least 2"),
    ("A", "eye", "A", "list of rows"),
    ("B", [[0.1, 0.0], [0.0, 0.1], [0.5, 0.0]], "B", "got 3 row(s)"),
    ("B", [[0.1, 0.0], [0.0], [0.5, 0.0], [0.0, 0.5]], "B", "lengths [2, 1, 2, 2]"),
    ("position", [0, 0], "position", "distinct"),
    ("position", [0, 4], "position", "0..3"),
    ("position", [0], "position", "[ix, iy]"),
    ("position", [0.0, 1.0], "position", "[ix, iy]"),
    ("state_bounds", [None, None, [-2.0, 2.0]], "state_bounds", "expected 4 rows"),
    ("state_bounds", [None, None, [2.0, -2.0], None], "state_bounds[2]", "exceeds"),
    ("state_bounds", [None, None, [2.0], None], "state_bounds[2]", "[lo, hi]"),
    ("input_bounds", [[-1.0, 1.0]], "input_bounds", "expected 2 rows"),
    ("input_bounds", [[-1.0, "one"], None], "input_bounds[0][1]", "number"),
])
def test_linear_shape_errors_name_the_key(path, value, key, fragment):
    with pytest.raises(ModelConfigError) as info:
        build_model("linear", with_changes(LIN_CFG, path, value), 0.5)
    assert info.value.key == key
    assert fragment in info.value.message
    assert str(info.value) == f"{key}: {info.value.message}"


def test_linear_null_bounds_and_missing_keys():
    model = build_model("linear", with_changes(LIN_CFG, "state_bounds", None), 0.5)
    assert np.all(np.isinf(model.state_lower)) and np.all(np.isinf(model.state_upper))
    for key in ("A", "B", "position"):
        with pytest.raises(ModelConfigError) as info:
            build_model("linear", with_changes(LIN_CFG, key, None, delete=True), 0.5)
        assert info.value.key == key and "missing" in info.value.message


# ---- config validation for the other models -------------------------------------------
@pytest.mark.parametrize("name, cfg, path, value, key", [
    ("quadrotor", QUAD_CFG, "colour", "red", "colour"),
    ("quadrotor", QUAD_CFG, "bounds.yaw", 1.0, "bounds.yaw"),
    ("quadrotor", QUAD_CFG, "mass", 0.0, "mass"),
    ("quadrotor", QUAD_CFG, "mass", True, "mass"),
    ("quadrotor", QUAD_CFG, "mass", "1e-3", "mass"),
    ("quadrotor", QUAD_CFG, "inertia", [0.01, 0.01], "inertia"),
    ("quadrotor", QUAD_CFG, "inertia", [0.01, -0.01, 0.02], "inertia[1]"),
    ("quadrotor", QUAD_CFG, "bounds.z", [3.0, 0.5], "bounds.z"),
    ("quadrotor", QUAD_CFG, "bounds.velocity", -2.0, "bounds.velocity"),
    ("quadrotor", QUAD_CFG, "bounds.angle", [0.3, 0.3, 0.3], "bounds.angle"),
    ("quadrotor", QUAD_CFG, "bounds.thrust", "5", "bounds.thrust"),
    ("quadrotor", QUAD_CFG, "bounds", [1, 2], "bounds"),
    ("car", CAR_CFG, "headings", 0, "headings"),
    ("car", CAR_CFG, "headings", 8.5, "headings"),
    ("car", CAR_CFG, "nominal_speed", None, "nominal_speed"),
    ("car", CAR_CFG, "bounds.speed", [3.0, 0.0], "bounds.speed"),
    ("car", CAR_CFG, "bounds.speed", 3.0, "bounds.speed"),
    ("car", CAR_CFG, "bounds.turn_rate", -1.5, "bounds.turn_rate"),
    ("car", CAR_CFG, "bounds.velocity", 1.0, "bounds.velocity"),
    ("car", CAR_CFG, "theta_range", [1.0, 1.0], "theta_range"),
    ("double_integrator", DI_CFG, "bounds.acceleration", -1.0, "bounds.acceleration"),
    ("double_integrator", DI_CFG, "mass", 1.0, "mass"),
    ("double_integrator", DI_CFG, "model", "car", "model"),
])
def test_config_errors_name_the_key(name, cfg, path, value, key):
    with pytest.raises(ModelConfigError) as info:
        build_model(name, with_changes(cfg, path, value), 0.5)
    assert info.value.key == key
    assert isinstance(info.value, ValueError)


def test_missing_required_keys_and_unknown_model():
    for name, cfg, key in (("quadrotor", QUAD_CFG, "mass"), ("quadrotor", QUAD_CFG, "inertia"),
                           ("car", CAR_CFG, "headings"), ("car", CAR_CFG, "nominal_speed")):
        with pytest.raises(ModelConfigError) as info:
            build_model(name, with_changes(cfg, key, None, delete=True), 0.5)
        assert info.value.key == key
    with pytest.raises(ModelConfigError) as info:
        build_model("boat", {}, 0.5)
    assert info.value.key == "model" and "quadrotor" in info.value.message
    with pytest.raises(ValueError):
        build_model("double_integrator", DI_CFG, 0.0)
    err = pickle.loads(pickle.dumps(ModelConfigError("bounds.z", "bad")))
    assert (err.key, err.message, str(err)) == ("bounds.z", "bad", "bounds.z: bad")


def test_bounds_optional_and_per_axis_lists():
    model = build_model("double_integrator", {"bounds": {"velocity": [1.0, 2.0]}}, 0.5)
    np.testing.assert_array_equal(model.state_upper, [np.inf, np.inf, 1.0, 2.0])
    assert np.all(np.isinf(model.input_upper))
    model = build_model("quadrotor", {"mass": 1.0, "inertia": [0.01, 0.01, 0.02]}, 0.5)
    assert np.all(np.isinf(model.state_upper)) and np.all(np.isinf(model.input_upper))


# ---- the model object -----------------------------------------------------------------
def test_model_is_immutable_and_helpers_work():
    model = build_model("quadrotor", QUAD_CFG, 0.5)
    with pytest.raises(ValueError):
        model.modes[0].A[0, 0] = 2.0
    with pytest.raises(ValueError):
        model.state_lower[0] = 0.0
    with pytest.raises(AttributeError):  # a frozen dataclass
        model.dt = 1.0
    with pytest.raises(TypeError):
        model.extras["mass"] = 2.0
    assert model.state_index("theta") == 7 and model.input_index("torque_y") == 2
    with pytest.raises(KeyError):
        model.state_index("psi")
    assert model.state_dict(np.arange(10.0))["vz"] == 5.0
    U = np.zeros((4, 3))
    U[:, 0] = 1.0
    X = model.simulate(np.zeros(10), U)
    assert X.shape == (5, 10)
    np.testing.assert_allclose(X[-1, 5], 4 * 0.5 * 1.0)        # vz gains dt / m per step
    assert model.simulate(np.zeros(10), np.zeros((0, 3))).shape == (1, 10)
    with pytest.raises(ValueError):
        model.step(np.zeros(9), np.zeros(3))


def test_vehicle_model_rejects_gappy_modes():
    mode = AffineMode(np.eye(2), np.eye(2), np.zeros(2))
    kwargs = dict(name="t", dt=1.0, state_names=("x", "y"), input_names=("a", "b"),
                  position_index=(0, 1), state_lower=[-1, -1], state_upper=[1, 1],
                  input_lower=[-1, -1], input_upper=[1, 1], modes=(mode, mode), mode_state=0)
    VehicleModel(**kwargs, mode_lower=[-1.0, 0.0], mode_upper=[0.0, 1.0])
    with pytest.raises(ValueError, match="tile"):
        VehicleModel(**kwargs, mode_lower=[-1.0, 0.1], mode_upper=[0.0, 1.0])


def test_simulate_helper_with_plants():
    plant = UnicyclePlant()
    X = simulate(plant, [0.0, 0.0, 0.0], [[1.0, 0.0]] * 4, 0.5)
    np.testing.assert_allclose(X[:, 0], [0.0, 0.5, 1.0, 1.5, 2.0])


# ---- the shared scenarios -------------------------------------------------------------
def test_scenarios_are_present():
    assert len(SCENARIOS) == 9


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_shared_scenario_vehicles_build(path):
    scenario = yaml.safe_load(path.read_text())
    cfg = scenario["vehicle"]
    model = build_model(cfg["model"], cfg, scenario["dt"])
    assert model.name == cfg["model"] and model.dt == scenario["dt"]
    for name in cfg.get("initial_state", {}):
        model.state_index(name)                               # every named state exists
    x0 = np.zeros(model.n_states)
    for name, value in cfg.get("initial_state", {}).items():
        x0[model.state_index(name)] = value
    assert np.all(model.state_lower <= x0) and np.all(x0 <= model.state_upper)
    plant = plant_for(model)
    assert plant.state_names == model.state_names and plant.input_names == model.input_names
    u = np.clip(np.zeros(model.n_inputs), model.input_lower, model.input_upper)
    assert np.all(np.isfinite(plant.step(x0, u, model.dt)))
    assert vehicles.MODEL_NAMES == ("quadrotor", "car", "unicycle", "double_integrator", "linear")
