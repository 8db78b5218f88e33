"""The integer reduction for CP-SAT (encoders/milp/integerize.py) and the CP-SAT backend on it.

Small models check the reduction row by row against brute force over integer boxes: an exact
row has the same integer solutions as the original, an approximated row only solutions of the
original. Then CP-SAT plans on the double integrator and on an integer ``linear`` model (exact
grid plans that the monitor accepts), and the models without quanta (quadrotor, car) are
refused by CP-SAT with an error that names the backends that solve them.
"""

from __future__ import annotations

import itertools
import math
import time
from pathlib import Path

import numpy as np
import pytest

import vehicles
from encoders.encoding.encoder import encode
from encoders.encoding.problem import PlanningProblem
from encoders.milp.integerize import MAX_BOUND, IntegerizeError, integerize, smallest_integer_scale
from encoders.milp.model import INF, MilpModel
from encoders.mtl import holds, parse
from encoders.regions import labels
from encoders.solvers.backends import BackendError, SolveSettings, get_backend
from mission_server.planning.scenario import load_scenario
from tests.conftest import shared_dir


def scenario_path(name: str) -> Path:
    return shared_dir("scenarios") / f"{name}.yaml"


def grid_points(model: MilpModel):
    """Every integer point X of the (small, finite) box of an integerized model."""
    ranges = [range(int(lo), int(hi) + 1) for lo, hi in zip(model.lower_bounds, model.upper_bounds)]
    return (np.array(p, dtype=float) for p in itertools.product(*ranges))


def row_ok(model: MilpModel, x: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    ax = model.matrix @ x
    return (ax >= model.row_lower - tol) & (ax <= model.row_upper + tol)


# ----------------------------------------------------------------------------- reduction
def test_knapsack_with_quantised_continuous_part_round_trips():
    m = MilpModel()
    b = m.add_binaries(3, name="take")
    y = m.add_variables(2, 0.0, [1.5, 1.0], name="fill", quantum=0.25)
    m.add_rows(np.r_[b, y][None, :], np.array([[2.5, 3.5, 1.5, 0.5, 0.75]]), hi=5.3, name="capacity")
    m.add_rows(np.array([[y[0], b[0]]]), np.array([[1.0, -1.5]]), hi=0.0, name="fill_needs_take")
    m.add_objective(np.r_[b, y], -np.array([4.0, 5.0, 3.0, 1.0, 0.5]))
    im = integerize(m)
    M = im.model
    assert im.exact and M.num_binaries == M.num_variables == 5
    assert np.all(M.matrix.data == np.round(M.matrix.data))
    np.testing.assert_array_equal(M.upper_bounds, [1, 1, 1, 6, 4])
    # capacity: coefficients 2.5, 3.5, 1.5, 0.125, 0.1875 -> times 16; 5.3 * 16 = 84.8 -> 84
    np.testing.assert_array_equal(M.matrix[0].toarray()[0], [40, 56, 24, 2, 3])
    assert M.row_upper[0] == 84
    assert [n for n, _, _ in M.row_block_names()] == ["capacity", "fill_needs_take"]
    # same feasible grid points, objective mapped back
    for X in grid_points(M):
        x = im.invert(X)
        assert np.all(row_ok(M, X)) == (m.violation(x) <= 1e-9)
        assert im.objective_to_original(M.objective_value(X)) == pytest.approx(m.objective_value(x))
        assert im.objective_to_integer(m.objective_value(x)) == pytest.approx(M.objective_value(X))
    x = np.array([1.0, 0.0, 1.0, 1.25, 0.5])
    np.testing.assert_allclose(im.invert(im.to_integer(x)), x)
    # the backend solves it exactly: brute force over the grid gives the same optimum
    best = min(m.objective_value(im.invert(X)) for X in grid_points(M) if m.violation(im.invert(X)) <= 1e-9)
    res = get_backend("cpsat").solve(m, SolveSettings(relative_gap=0.0))
    assert res.status == "optimal" and res.objective == pytest.approx(best)
    assert m.violation(res.x) <= 1e-9
    assert np.allclose(res.x / im.quanta, np.round(res.x / im.quanta))
    assert "exact" in res.message


def test_equality_with_binary_fractions_is_exact_after_scaling():
    m = MilpModel()
    x = m.add_variables(1, -6, 6, integer=True, name="n")
    y = m.add_variables(1, -8.0, 8.0, name="y", quantum=0.5)
    m.add_rows(np.array([[x[0], y[0]]]), np.array([[0.5, 0.125]]), 1.375, 1.375, name="balance")
    im = integerize(m)
    M = im.model
    # 0.5 n + 0.0625 Y = 1.375  ->  8 n + Y = 22
    np.testing.assert_array_equal(M.matrix.toarray(), [[8, 1]])
    assert M.row_lower[0] == M.row_upper[0] == 22
    assert im.row_scale[0] == pytest.approx(16.0)
    sols = [X for X in grid_points(M) if row_ok(M, X).all()]
    assert sols and all(m.violation(im.invert(X)) <= 1e-12 for X in sols)
    assert len(sols) == sum(m.violation(im.invert(X)) <= 1e-12 for X in grid_points(M))


def test_irrational_inequality_is_approximated_from_inside():
    m = MilpModel()
    v = m.add_variables(2, -5, 5, integer=True, name="v")
    m.add_rows(v[None, :], np.array([[math.sqrt(2.0), 1.0]]), -3.1, 3.3, name="slanted")
    m.add_rows(v[None, :], np.array([[1.0, math.pi]]), hi=7.0, name="pi")
    im = integerize(m)
    assert list(im.approximate_rows) == [0, 1]
    M = im.model
    inner = [X for X in grid_points(M) if row_ok(M, X, tol=0.0).all()]
    outer = [X for X in grid_points(M) if m.violation(X) <= 0.0]
    assert inner, "the approximation must keep most points"
    for X in inner:  # every integer point of the new rows satisfies the original ones
        assert m.violation(im.invert(X)) == 0.0
    # conservative but tight: it loses at most the points within one part in 1000 of the bound
    ax = m.matrix @ np.array(outer).T
    slack = np.minimum(ax - m.row_lower[:, None], m.row_upper[:, None] - ax).min(axis=0)
    lost = len(outer) - len(inner)
    assert lost <= int(np.sum(slack < 1e-2))


def brute_force_scale(row: np.ndarray, max_k: int = 1000, tol: float = 1e-9) -> float:
    """The definition: smallest k / min|c| (k = 1, 2, ...) making every coefficient integral."""
    row = np.abs(row[row != 0])
    if row.size == 0:
        return 1.0
    for k in range(1, max_k + 1):
        r = k * row / row.min()
        if np.all(np.abs(r - np.round(r)) <= tol * np.maximum(1.0, r)):
            return k / row.min()
    return math.nan


def test_smallest_scale_is_the_smallest():
    import scipy.sparse as sp

    C = sp.csr_matrix(np.array([[0.3, 0.2, 0.0], [1 / 3, 0.5, 0.0], [0.0, 0.0, 0.0], [math.e, 1.0, 0.0]]))
    s = smallest_integer_scale(C)
    assert s[0] == pytest.approx(10.0) and s[1] == pytest.approx(6.0) and s[2] == 1.0
    assert math.isnan(s[3])
    # random rational rows (some without a scale within 1000), against the definition
    rng = np.random.default_rng(7)
    R = rng.integers(1, 60, (150, 4)) / rng.integers(1, 40, (150, 4))
    R *= rng.choice([-1.0, 1.0], R.shape) * 10.0 ** rng.integers(-4, 3, (150, 1))
    R[rng.random(R.shape) < 0.2] = 0.0
    got = smallest_integer_scale(sp.csr_matrix(R))
    want = np.array([brute_force_scale(r) for r in R])
    assert np.isnan(want).any() and np.isfinite(want).any()
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_equality_that_cannot_be_integral_names_its_block():
    m = MilpModel()
    v = m.add_variables(2, -5, 5, integer=True, name="v")
    m.add_rows(v[None, :], np.array([[math.sqrt(2.0), -1.0]]), 0.0, 0.0, name="diagonal")
    with pytest.raises(IntegerizeError, match="row block 'diagonal'"):
        integerize(m)


def test_missing_quantum_names_the_variable_block():
    m = MilpModel()
    m.add_binaries(2, name="b")
    m.add_variables(3, 0.0, 1.0, name="speed")
    message = "variable block 'speed' has no known quantum: CP-SAT cannot solve this model exactly"
    with pytest.raises(IntegerizeError, match=message):
        integerize(m)


def test_off_grid_data_and_overflow_are_refused():
    m = MilpModel()
    m.add_variables(1, 0.3, 0.3, name="start", quantum=0.25)
    with pytest.raises(IntegerizeError, match="'start' fixes a variable to 0.3"):
        integerize(m)
    m = MilpModel()
    v = m.add_variables(2, 0.0, 4.0, name="p", quantum=0.5)
    m.add_rows(v[None, :], np.array([[1.0, 1.0]]), 1.25, 1.25, name="target")
    with pytest.raises(IntegerizeError, match="row block 'target'.*off the grid"):
        integerize(m)
    m = MilpModel()
    p = m.add_variables(1, 0.0, 10.0, name="p", quantum=1e-3)
    b = m.add_binaries(1, name="on")
    m.add_rows(np.array([[p[0], b[0]]]), np.array([[1.0, 1e14]]), hi=1e14, name="bigm")
    with pytest.raises(IntegerizeError, match="row block 'bigm'.*2\\*\\*53"):
        integerize(m)


def test_infinite_bounds_are_capped():
    m = MilpModel()
    v = m.add_variables(2, -INF, INF, name="free", quantum=0.5)
    m.add_rows(v[None, :], np.array([[1.0, -1.0]]), 0.0, 0.0, name="same")
    im = integerize(m)
    np.testing.assert_array_equal(im.model.lower_bounds, [-MAX_BOUND, -MAX_BOUND])
    np.testing.assert_array_equal(im.model.upper_bounds, [MAX_BOUND, MAX_BOUND])
    assert list(im.capped) == [0, 1]


# ------------------------------------------------------------------------- CP-SAT plans
def di_problem(spec: str, horizon: int, start=(6.0, 1.5)) -> tuple[PlanningProblem, object]:
    sc = load_scenario(scenario_path("ws1-double_integrator-phi1"))
    problem = PlanningProblem(
        vehicle=sc.vehicle, horizon=horizon, initial_state=np.array([*start, 0.0, 0.0]),
        spec=parse(spec), regions=sc.regions, workspace=sc.workspace, cost_weights=sc.cost_weights,
    )
    return problem, sc


def check_plan(enc, res, problem, time_limit: float) -> None:
    model = enc.model
    assert res.has_solution, res.message
    assert res.backend == "cpsat" and "exact" in res.message and "approximate" not in res.message
    assert model.violation(res.x) <= 1e-6
    q = model.quanta
    assert np.allclose(res.x / q, np.round(res.x / q), atol=1e-9)  # a grid point
    assert res.objective == pytest.approx(model.objective_value(res.x))
    if res.bound is not None:
        assert res.bound <= res.objective + 1e-9
    traj = enc.decode(res.x)
    assert holds(problem.spec, labels(problem.regions, traj.positions, problem.dt), problem.dt)
    # the decoded trajectory follows the vehicle's own step function
    for s in range(traj.inputs.shape[0]):
        np.testing.assert_allclose(problem.vehicle.step(traj.states[s], traj.inputs[s]), traj.states[s + 1], atol=1e-9)
    assert res.solve_time < time_limit


def test_double_integrator_plan_on_cpsat_is_exact():
    problem, _ = di_problem("F G[0,1] B & G !(O1 | O2 | O3 | M1)", 12)
    enc = encode(problem)
    seen = []
    t0 = time.perf_counter()
    res = get_backend("cpsat").solve(enc.model, SolveSettings(time_limit=20, threads=2, progress=seen.append))
    check_plan(enc, res, problem, 20.0)  # the solver's own time within its 20 s limit
    wall = time.perf_counter() - t0
    print(f"CP-SAT plan in {wall:.2f} s wall ({res.solve_time:.2f} s solver time)")
    assert wall < 20.0 + 40.0  # a guard against a hang, with room for a loaded 2-core machine
    # progress and history are in the original units: the last incumbent is the plan's cost
    incumbents = [p.incumbent for p in res.history if p.incumbent is not None]
    if incumbents:
        assert min(incumbents) == pytest.approx(res.objective, rel=1e-6)
        assert len(seen) == len(res.history)
    # an objective limit in the original units stops at the first plan at least that good
    limited = get_backend("cpsat").solve(
        enc.model, SolveSettings(time_limit=20, objective_limit=10.0, heuristics="high")
    )
    assert limited.has_solution and limited.objective <= 10.0 + 1e-9
    # the hint is mapped to the grid too: solving again from the plan finds it at once
    again = get_backend("cpsat").solve(enc.model, SolveSettings(time_limit=20, hint=res.x, stop_at_first=True))
    assert again.has_solution and enc.model.violation(again.x) <= 1e-6


def test_double_integrator_infeasible_is_reported_on_the_grid():
    problem, sc = di_problem("F G[0,2] A & F G[0,2] B & F G[0,2] C", 12, start=(0.5, 0.5))
    res = get_backend("cpsat").solve(encode(problem).model, SolveSettings(time_limit=20))
    assert res.status == "infeasible" and "on the quantum grid" in res.message


def test_linear_integer_model_plan_on_cpsat():
    cfg = {
        "model": "linear", "A": [[1, 0], [0, 1]], "B": [[1, 0], [0, 1]], "position": [0, 1],
        "input_bounds": [[-1.0, 1.0], [-1.0, 1.0]],
    }
    vehicle = vehicles.build_model("linear", cfg, 0.5)
    _, sc = di_problem("true", 1)
    problem = PlanningProblem(
        vehicle=vehicle, horizon=10, initial_state=np.array([6.0, 1.0]),
        spec=parse("F G[0,1] B & G !(O1 | O3 | M1)"), regions=sc.regions, workspace=sc.workspace,
        cost_weights=np.ones(2),
    )
    enc = encode(problem)
    res = get_backend("cpsat").solve(enc.model, SolveSettings(time_limit=20))
    check_plan(enc, res, problem, 20.0)


@pytest.mark.parametrize("name,state", [
    ("ws1-quadrotor-phi1", [6.0, 1.5, 1.0, 0, 0, 0, 0, 0, 0, 0]),
    ("ws1-car-phi1", [6.0, 1.5, 0.0]),
])
def test_models_without_quanta_fall_back_or_name_another_backend(name, state):
    sc = load_scenario(scenario_path(name))
    problem = PlanningProblem(
        vehicle=sc.vehicle, horizon=6, initial_state=np.array(state), spec=parse("G !(O1 | O2)"),
        regions=sc.regions, workspace=sc.workspace, cost_weights=sc.cost_weights,
    )
    model = encode(problem).model
    with pytest.raises(IntegerizeError, match="no known quantum"):
        integerize(model)
    # scaled to integers the model is one CP-SAT rejects (MODEL_INVALID): the error says why
    # and names the backends that solve it
    t0 = time.monotonic()
    with pytest.raises(BackendError) as err:
        get_backend("cpsat").solve(model, SolveSettings(time_limit=10))
    print(f"CP-SAT refused {name} after {time.monotonic() - t0:.2f} s")
    assert "use --backend scip or highs" in str(err.value) and "no known quantum" in str(err.value), err.value
