"""Tests of encoders/heuristics/car_guide.py (surrogate + tracking LP first plan for the car) and of the
windowed sequential plan in encoders/heuristics/staged.py."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

from encoders.encoding.encoder import encode
from encoders.encoding.problem import EncoderOptions, PlanningProblem
from encoders.heuristics.car_guide import (
    GuideSettings,
    car_first_plan,
    guided_hint,
    heading_sequence,
    improve_car_plan,
    mode_variables,
    plan_problems,
    robust_literals,
    surrogate_problem,
)
from encoders.heuristics.staged import _task_within, formula_reach, windowed_sequential_plan
from encoders.mtl import holds, parse, to_nnf
from encoders.regions import Region, labels
from encoders.solvers.backends import get_backend
from mission_server.planning.scenario import load_scenario, resolve_scenario
from mission_server.planning.verification import check_plan

CAR_SCENARIOS = ("ws1-car-phi1", "ws1-car-phi2", "ws2-car-phi3", "ws2-car-phi4")


def _problem(sc, horizon=None, spec=None) -> PlanningProblem:
    return PlanningProblem(
        vehicle=sc.vehicle,
        horizon=horizon or sc.horizon,
        initial_state=np.asarray(sc.initial_state, dtype=float),
        spec=parse(spec) if spec else sc.spec,
        regions=sc.regions,
        workspace=sc.workspace,
        cost_weights=sc.cost_weights,
        loop=sc.loop,
    )


def _assert_exact_dynamics(model, states, inputs):
    for s in range(inputs.shape[0]):
        np.testing.assert_allclose(states[s + 1], model.step(states[s], inputs[s]), rtol=0, atol=1e-9)
    assert np.all(inputs >= model.input_lower - 1e-9) and np.all(inputs <= model.input_upper + 1e-9)


# ----------------------------------------------------------------------------- pieces
def test_formula_reach_and_task_within():
    dt = 0.5
    f = to_nnf(parse("F G[0,2] A"))
    assert formula_reach(f.arg, dt) == 2.0
    assert math.isinf(formula_reach(f, dt))
    assert formula_reach(parse("X (A U[0,1] B)"), dt) == 1.5
    t = _task_within(f, 10, dt)  # decided by sample 10 = 5 s: start the dwell by 3 s
    assert (t.interval.lo, t.interval.hi) == (0.0, 3.0)
    assert _task_within(f, 3, dt) is None  # 1.5 s cannot hold a 2 s dwell


def test_formula_reach_of_next_is_one_step():
    """X p at t is decided by the sample t + 1: its reach is dt beyond p's, so a task with X is
    a bounded task (cut to its window by _task_within), not an unbounded end condition."""
    dt = 0.5
    assert formula_reach(parse("X A"), dt) == 0.5
    assert formula_reach(parse("X X G[0,1] A"), dt) == 2.0
    task = to_nnf(parse("F[0,4] X G[0,1] A"))
    assert formula_reach(task.arg, dt) == 1.5
    t = _task_within(task, 6, dt)  # decided by sample 6 = 3 s: X G[0,1] A must start by 1.5 s
    assert (t.interval.lo, t.interval.hi) == (0.0, 1.5)


def test_heading_sequence_turns_one_mode_per_step_towards_the_motion():
    model = load_scenario(resolve_scenario("ws1-car-phi1")).vehicle
    ref = np.column_stack([np.full(21, 1.0), np.linspace(0.0, 10.0, 21)])  # straight north
    k = heading_sequence(model, ref, 0.0)
    headings = np.asarray(model.extras["headings"])
    assert k[0] == model.mode_of([0.0, 0.0, 0.0])
    assert np.all(np.abs(np.diff(k)) <= 1)
    assert math.isclose(headings[k[-1]], math.pi / 2)
    with pytest.raises(ValueError, match="heading"):
        heading_sequence(load_scenario(resolve_scenario("ws1-double_integrator-phi1")).vehicle, ref, 0.0)


def test_robust_literals_use_the_margins():
    regions = {"A": Region.from_coords("A", [[0, 0], [2, 0], [2, 2], [0, 2]])}
    spec = to_nnf(parse("F A & G !A"))
    pos = np.array([[1.0, 1.0], [1.9, 1.0], [2.05, 1.0], [3.0, 1.0]])
    lab = robust_literals(spec, regions, pos, 0.5, inset=0.2, clearance=0.2)
    assert lab["in_A"].tolist() == [True, False, False, False]
    assert lab["in_not_A"].tolist() == [False, False, False, True]


def test_surrogate_problem_is_a_double_integrator_at_rest():
    sc = load_scenario(resolve_scenario("ws1-car-phi1"))
    q = surrogate_problem(_problem(sc), 2.0, 1.5)
    assert q.vehicle.name == "double_integrator"
    np.testing.assert_allclose(q.initial_state, [0.5, 0.5, 0.0, 0.0])
    assert q.vehicle.input_upper.tolist() == [1.5, 1.5]
    assert q.spec == sc.spec and q.horizon == sc.horizon


def test_windowed_sequential_plan_double_integrator():
    sc = load_scenario(resolve_scenario("ws1-double_integrator-phi1"))
    p = _problem(sc)
    out = windowed_sequential_plan(p, get_backend("scip"), EncoderOptions(), time_budget=40.0)
    assert out is not None
    states, inputs = out
    assert states.shape == (p.horizon + 1, 4) and inputs.shape == (p.horizon, 2)
    assert check_plan(sc, states, inputs).ok


def test_car_first_plan_refuses_other_models():
    sc = load_scenario(resolve_scenario("ws1-double_integrator-phi1"))
    with pytest.raises(ValueError, match="heading modes"):
        car_first_plan(_problem(sc), get_backend("scip"), EncoderOptions(), 5.0)


def test_guide_settings_validation():
    with pytest.raises(ValueError):
        GuideSettings(margin=0.1, corridor_margin=0.1)
    with pytest.raises(ValueError):
        GuideSettings(surrogates=())


# ------------------------------------------------------------------------ reduced car case
@pytest.mark.slow
def test_car_first_plan_reduced_ws1():
    """ws1-car-phi1 with two tasks and N = 36: a verified plan whose dynamics are the MILP's
    own PWA model exactly, and a complete hint of the full encoding from it."""
    sc = load_scenario(resolve_scenario("ws1-car-phi1"))
    spec = "F G[0,2] A & F G[0,2] C & G !(O1 | O2 | O3 | M1)"
    p = _problem(sc, horizon=36, spec=spec)
    options = EncoderOptions()
    t0 = time.perf_counter()
    out = car_first_plan(p, get_backend("scip"), options, time_budget=40.0)
    assert out is not None
    wall = time.perf_counter() - t0
    print(f"car first plan of the reduced ws1 in {wall:.1f} s (budget 40 s)")
    assert wall < 40.0 + 40.0  # the budget, and a guard for a loaded 2-core machine
    states, inputs = out
    assert states.shape == (37, 3) and inputs.shape == (36, 2)
    _assert_exact_dynamics(p.vehicle, states, inputs)
    assert holds(p.spec, labels(p.regions, states[:, :2], p.dt), p.dt)
    assert plan_problems(p, states, inputs) == []
    sc36 = dataclasses.replace(sc, horizon=36, spec=p.spec, spec_text=spec)
    assert check_plan(sc36, states, inputs).ok
    # the plan is a feasible point of the full MILP: every variable follows from it
    enc = encode(p, options)
    full = guided_hint(enc, get_backend("scip"), time_budget=40.0)
    assert full is not None
    x, objective = full
    assert enc.model.violation(x) <= 1e-6
    assert objective == pytest.approx(enc.model.objective_value(x))
    # the mode binaries: one per reachable mode and step, exactly one set, the plan's own mode
    mv = mode_variables(enc)
    assert mv.shape == (36, p.vehicle.n_modes)
    multi = np.flatnonzero((mv >= 0).sum(axis=1) > 1)
    assert multi.size > 20
    for s in multi:
        vals = x[mv[s][mv[s] >= 0]]
        assert vals.sum() == pytest.approx(1.0)
        chosen = mv[s][mv[s] >= 0][np.argmax(vals)]
        k = int(np.flatnonzero(mv[s] == chosen)[0])
        lo, hi = p.vehicle.mode_lower[k], p.vehicle.mode_upper[k]
        assert lo - 1e-6 <= x[enc.states[s, 2]] <= hi + 1e-6
    # the neighbourhood search never makes it worse and stays feasible for the full MILP
    x2, obj2 = improve_car_plan(enc, get_backend("scip"), x, 8.0, round_time=4.0)
    assert obj2 <= objective + 1e-9
    assert enc.model.violation(x2) <= 1e-6
    tr = enc.decode(x2)
    assert check_plan(sc36, tr.states, tr.inputs).ok


def test_car_first_plan_respects_an_inset():
    """With an inset in the encoder options the dwell samples are planned that deep inside."""
    sc = load_scenario(resolve_scenario("ws1-car-phi1"))
    p = _problem(sc, horizon=30, spec="F G[0,2] B & G !(O1 | O2 | O3 | M1)")
    options = EncoderOptions(inset=0.1, clearance=0.05)
    out = car_first_plan(p, get_backend("scip"), options, time_budget=40.0)
    assert out is not None
    states, inputs = out
    B = p.regions["B"]
    deep = B.signed_distance(states[:, :2], np.arange(31) * p.dt)
    run = np.convolve(deep >= 0.1 - 1e-9, np.ones(5, dtype=int), mode="valid")
    assert np.any(run == 5)  # five consecutive samples (2 s) at least 0.1 m inside B
    for name in ("O1", "O2", "O3", "M1"):
        d = p.regions[name].signed_distance(states[:, :2], np.arange(31) * p.dt)
        assert np.all(d <= -0.05 + 1e-9)


# ------------------------------------------------------------------------- shared scenarios
@pytest.mark.slow
@pytest.mark.parametrize("name", CAR_SCENARIOS)
def test_car_first_plan_shared_scenarios(name):
    sc = load_scenario(resolve_scenario(name))
    p = _problem(sc)
    t0 = time.perf_counter()
    out = car_first_plan(p, get_backend("scip"), EncoderOptions(), time_budget=120.0)
    assert out is not None, f"{name}: no first plan"
    wall = time.perf_counter() - t0
    print(f"{name}: car first plan in {wall:.1f} s (budget 120 s)")
    assert wall < 120.0 + 60.0  # the budget, and a guard for a loaded 2-core machine
    states, inputs = out
    _assert_exact_dynamics(p.vehicle, states, inputs)
    report = check_plan(sc, states, inputs)
    assert report.ok, report.summary()


def test_completion_counts_a_dwell_only_from_the_inset():
    """A stage is cut where its task holds with the encoder's inset, not at the plain label."""
    from encoders.heuristics.staged import _completion
    from vehicles import build_model

    di = build_model("double_integrator", {"bounds": {"velocity": 2.0, "acceleration": 2.0}}, 0.5)
    regions = {"A": Region.from_coords("A", [[0, 0], [2, 0], [2, 2], [0, 2]])}
    task = to_nnf(parse("F G[0,1] A"))
    p = PlanningProblem(vehicle=di, horizon=8, initial_state=np.array([-1.0, 1.0, 0, 0]),
                        spec=task, regions=regions)
    xs = [-1.0, 0.05, 0.5, 1.0, 1.5, 1.5, 1.5, 1.5, 1.5]  # enters at t=1, 0.05 m deep only
    states = np.array([[x, 1.0, 0.0, 0.0] for x in xs])
    assert _completion(p, task, states[:0], states, 0) == 3
    assert _completion(p, task, states[:0], states, 0, EncoderOptions(inset=0.1)) == 4
