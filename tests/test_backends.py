"""The three MathOpt backends (SCIP, HiGHS, CP-SAT) on small MILPs built with MilpModel.

Checked: optimal values against brute force, infeasible models, the status mapping when a
time limit stops the search (with and without an incumbent), CP-SAT's LP polish of continuous
variables, solution hints, progress reports, helpers (relative_gap, LP relaxation) and the
backend registry's error message.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from encoders.milp.model import MilpModel
from encoders.solvers.backends import (
    BACKENDS,
    STATUSES,
    Backend,
    CpSatBackend,
    HighsBackend,
    SolveResult,
    SolveSettings,
    get_backend,
    polish_continuous,
    relative_gap,
    solve_lp_relaxation,
    to_model_proto,
)

NAMES = ("scip", "highs", "cpsat")


# --------------------------------------------------------------------------- models


def knapsack(n: int = 12, seed: int = 3) -> tuple[MilpModel, np.ndarray, float, np.ndarray]:
    """max v.x s.t. w.x <= cap, x binary (as min -v.x); with the brute-force optimum (n <= 16)."""
    if n > 16:
        raise ValueError("brute force is for n <= 16")
    rng = np.random.default_rng(seed)
    w = rng.integers(5, 40, n).astype(float)
    v = rng.integers(5, 40, n).astype(float)
    cap = float(np.floor(w.sum() / 2))
    model = MilpModel("knapsack")
    x = model.add_binaries(n, name="x")
    model.add_rows(x[None, :], w[None, :], hi=cap, name="capacity")
    model.add_objective(x, -v)
    every = ((np.arange(2**n)[:, None] >> np.arange(n)) & 1).astype(float)
    fits = every[every @ w <= cap]
    best = fits[np.argmax(fits @ v)]
    return model, x, float(-(best @ v)), best


def market_split(m: int = 7, n: int = 50, seed: int = 0, slack: bool = True) -> MilpModel:
    """Cornuejols-Dawande market split: A x = floor(sum A / 2), x binary; far too hard for a
    second of search. With ``slack`` the equalities get penalised slacks (x = 0 is then a
    solution, so an incumbent exists early but optimality is out of reach)."""
    rng = np.random.default_rng(seed)
    A = rng.integers(0, 100, (m, n)).astype(float)
    b = np.floor(A.sum(axis=1) / 2)
    model = MilpModel("market_split")
    x = model.add_binaries(n)
    if slack:
        sp = model.add_variables(m, 0.0, math.inf, name="s_plus")
        sm = model.add_variables(m, 0.0, math.inf, name="s_minus")
        cols = np.hstack([np.tile(x, (m, 1)), sp[:, None], sm[:, None]])
        coefs = np.hstack([A, np.ones((m, 1)), -np.ones((m, 1))])
        model.add_rows(cols, coefs, b, b)
        model.add_objective(sp, 1.0)
        model.add_objective(sm, 1.0)
    else:
        model.add_rows(np.tile(x, (m, 1)), A, b, b)
    return model


def mixed_model() -> MilpModel:
    """Binaries z and free continuous y with awkward coefficients:

    y0 >= z0 / 3 + 0.1234567,  3 y1 = sqrt(2) y0 + 1/7,  y2 >= y1 - 2 z1,  z0 + z1 >= 1,
    minimise y0 + y1 + y2 + 0.01 z0 + 0.5 z1  ->  z = (0, 1), y0 = 0.1234567.
    """
    model = MilpModel("mixed")
    z = model.add_binaries(2, name="z")
    y = model.add_variables(3, -math.inf, math.inf, name="y")
    model.add_rows(np.array([[y[0], z[0]]]), np.array([[1.0, -1.0 / 3.0]]), lo=0.1234567)
    model.add_rows(np.array([[y[1], y[0]]]), np.array([[3.0, -math.sqrt(2.0)]]), lo=1.0 / 7.0, hi=1.0 / 7.0)
    model.add_rows(np.array([[y[2], y[1], z[1]]]), np.array([[1.0, -1.0, 2.0]]), lo=0.0)
    model.add_rows(np.array([[z[0], z[1]]]), np.array([[1.0, 1.0]]), lo=1.0)
    model.add_objective(y, 1.0)
    model.add_objective(z, np.array([0.01, 0.5]))
    return model


MIXED_Y0 = 0.1234567
MIXED_Y1 = (math.sqrt(2.0) * MIXED_Y0 + 1.0 / 7.0) / 3.0
MIXED_X = np.array([0.0, 1.0, MIXED_Y0, MIXED_Y1, MIXED_Y1 - 2.0])


# --------------------------------------------------------------------------- registry


def test_registry_and_capabilities():
    assert set(BACKENDS) == set(NAMES)
    for name in NAMES:
        b = get_backend(name)
        assert isinstance(b, Backend) and b.name == name
        assert get_backend(name.upper()).name == name  # case-insensitive
    assert get_backend("cpsat").exact_continuous is False
    assert get_backend("scip").exact_continuous and get_backend("highs").exact_continuous


def test_unknown_backend_names_the_choices():
    with pytest.raises(ValueError) as err:
        get_backend("nope")
    msg = str(err.value)
    assert "'nope'" in msg
    for name in NAMES:
        assert name in msg


# --------------------------------------------------------------------------- optimal / infeasible


@pytest.mark.parametrize("name", NAMES)
def test_knapsack_optimum(name):
    model, x, best, _ = knapsack()
    res = get_backend(name).solve(model, SolveSettings(relative_gap=0.0, time_limit=30.0))
    assert res.status == "optimal" and res.has_solution and res.backend == name
    assert res.x.shape == (model.num_variables,)
    assert np.all(np.isin(np.round(res.x[x], 9), (0.0, 1.0)))
    assert model.violation(res.x) <= 1e-6
    assert res.objective == pytest.approx(best)
    assert res.objective == pytest.approx(model.objective_value(res.x))
    assert res.bound is not None and res.bound <= res.objective + 1e-6
    assert res.gap is not None and res.gap <= 1e-6
    assert res.solve_time >= 0 and res.time_to_first is not None


@pytest.mark.parametrize("name", NAMES)
def test_objective_offset_is_reported(name):
    model, _, best, _ = knapsack(n=6, seed=1)
    model.objective_offset = 100.0
    res = get_backend(name).solve(model, SolveSettings(relative_gap=0.0))
    assert res.status == "optimal" and res.objective == pytest.approx(best + 100.0)


@pytest.mark.parametrize("name", NAMES)
def test_infeasible_integer_model(name):
    model = MilpModel("infeasible")
    x = model.add_binaries(3)
    model.add_rows(x[None, :], np.ones((1, 3)), lo=4.0)  # three binaries cannot sum to 4
    res = get_backend(name).solve(model, SolveSettings(time_limit=30.0))
    assert res.status == "infeasible"
    assert res.x is None and not res.has_solution and res.objective is None


@pytest.mark.parametrize("name", NAMES)
def test_infeasible_parity_model(name):
    """2 a + 2 b = 3 has no integer solution, though its LP relaxation is feasible."""
    model = MilpModel("parity")
    v = model.add_variables(2, 0.0, 10.0, integer=True)
    model.add_rows(v[None, :], np.array([[2.0, 2.0]]), lo=3.0, hi=3.0)
    assert solve_lp_relaxation(model) == pytest.approx(0.0)
    res = get_backend(name).solve(model, SolveSettings(time_limit=30.0))
    assert res.status == "infeasible" and res.x is None


@pytest.mark.parametrize("name", ("scip", "highs"))
def test_infeasible_linear_program(name):
    model = MilpModel("lp")
    y = model.add_variables(2, 0.0, 1.0)
    model.add_rows(y[None, :], np.ones((1, 2)), lo=3.0)
    assert get_backend(name).solve(model).status == "infeasible"
    assert solve_lp_relaxation(model) is None


# --------------------------------------------------------------------------- continuous parts


@pytest.mark.parametrize("name", NAMES)
def test_mixed_model_exact_values(name):
    """Every backend, CP-SAT included (its continuous values are LP-polished), returns the
    exact optimum of the continuous part."""
    model = mixed_model()
    res = get_backend(name).solve(model, SolveSettings(relative_gap=0.0))
    assert res.status == "optimal"
    np.testing.assert_allclose(res.x, MIXED_X, rtol=0, atol=1e-9)
    assert model.violation(res.x) <= 1e-9
    assert res.objective == pytest.approx(model.objective_value(MIXED_X), abs=1e-9)


def test_polish_makes_continuous_values_exact_and_restores_bounds():
    model = mixed_model()
    lb, ub = model.lower_bounds.copy(), model.upper_bounds.copy()
    rough = MIXED_X + np.array([1e-7, -1e-7, 3e-4, -2e-4, 1e-3])  # integers slightly off, y off
    out = polish_continuous(model, rough)
    assert out is not None
    np.testing.assert_allclose(out, MIXED_X, rtol=0, atol=1e-9)
    assert np.array_equal(out[:2], [0.0, 1.0])  # integers exactly rounded
    np.testing.assert_array_equal(model.lower_bounds, lb)
    np.testing.assert_array_equal(model.upper_bounds, ub)


def test_polish_falls_back_to_glop_when_highs_has_no_optimum(monkeypatch):
    # HiGHS's presolve can loop on a window LP (encoders.solvers.backends.polish_continuous): a
    # HiGHS LP stopped by its time limit must not leave the polish without a point
    calls = []
    real = HighsBackend._solve_proto

    def stalled(self, model, proto, settings):
        calls.append(settings.presolve)
        res = real(self, model, proto, settings)
        return SolveResult(status="unknown", x=None, objective=None, bound=None, solve_time=settings.time_limit,
                           backend=res.backend, message="time limit")

    monkeypatch.setattr(HighsBackend, "_solve_proto", stalled)
    model = mixed_model()
    rough = MIXED_X + np.array([1e-7, -1e-7, 3e-4, -2e-4, 1e-3])
    out = polish_continuous(model, rough, time_limit=0.5)
    assert calls == ["off"]  # HiGHS first, without its presolve
    assert out is not None  # then GLOP
    np.testing.assert_allclose(out, MIXED_X, rtol=0, atol=1e-9)


def test_polish_of_an_impossible_integer_assignment_fails_cleanly():
    model = mixed_model()
    lb = model.lower_bounds.copy()
    assert polish_continuous(model, np.array([0.0, 0.0, 0.0, 0.0, 0.0])) is None  # z0 + z1 >= 1
    np.testing.assert_array_equal(model.lower_bounds, lb)


def test_cpsat_pure_integer_model_is_not_polished():
    model, x, best, _ = knapsack(n=8, seed=5)
    res = CpSatBackend().solve(model, SolveSettings(relative_gap=0.0))
    assert res.status == "optimal" and res.objective == pytest.approx(best)
    assert np.array_equal(res.x, np.round(res.x))


# --------------------------------------------------------------------------- limits


@pytest.mark.parametrize("name", NAMES)
def test_time_limit_with_incumbent_is_feasible(name):
    model = market_split(slack=True)
    res = get_backend(name).solve(model, SolveSettings(time_limit=1.0, relative_gap=0.0))
    assert res.status == "feasible", (res.status, res.message)
    assert res.has_solution and model.violation(res.x) <= 1e-6
    assert res.objective == pytest.approx(model.objective_value(res.x))
    assert res.solve_time < 15.0
    if res.bound is not None:
        assert res.bound <= res.objective + 1e-6
        assert res.gap is not None and res.gap > 0


@pytest.mark.parametrize("name", NAMES)
def test_time_limit_without_incumbent_is_unknown(name):
    model = market_split(slack=False)
    res = get_backend(name).solve(model, SolveSettings(time_limit=1.0))
    assert res.status == "unknown", (res.status, res.message)
    assert res.x is None and not res.has_solution and res.objective is None
    assert res.solve_time < 15.0


@pytest.mark.parametrize("name", NAMES)
def test_stop_at_first_solution(name):
    model = market_split(slack=True)
    res = get_backend(name).solve(model, SolveSettings(stop_at_first=True, time_limit=20.0))
    assert res.has_solution and res.status in ("feasible", "optimal")
    assert model.violation(res.x) <= 1e-6


def test_statuses_are_the_plan_file_statuses():
    assert STATUSES == ("optimal", "feasible", "infeasible", "unknown")


# --------------------------------------------------------------------------- hints, progress


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("partial", [False, True], ids=["full", "partial"])
def test_hints_are_accepted(name, partial):
    model, x, best, xs = knapsack()
    hint = np.full(model.num_variables, np.nan)
    hint[x] = xs
    if partial:
        hint[x[::2]] = np.nan
    assert get_backend(name).supports_hints
    res = get_backend(name).solve(model, SolveSettings(hint=hint, relative_gap=0.0))
    assert res.status == "optimal" and res.objective == pytest.approx(best)


def test_scip_takes_an_optimal_hint_as_its_first_solution():
    """With the optimal point as a hint and stop-at-first, SCIP ends with that optimum."""
    model, x, best, xs = knapsack()
    res = get_backend("scip").solve(model, SolveSettings(hint=xs, stop_at_first=True))
    assert res.has_solution and res.objective == pytest.approx(best)


def test_scip_reports_progress():
    model = market_split(m=2, n=16, seed=4, slack=True)
    seen = []
    res = get_backend("scip").solve(model, SolveSettings(relative_gap=0.0, progress=seen.append))
    assert res.status == "optimal"
    assert seen and res.history == seen
    incumbents = [p.incumbent for p in seen if p.incumbent is not None]
    assert incumbents and min(incumbents) == pytest.approx(res.objective)
    assert all(b.elapsed >= a.elapsed for a, b in zip(seen, seen[1:]))


def test_scip_without_callbacks_has_no_history_unless_it_needs_them():
    """callbacks=False: the same optimum, no progress history (the time to the first plan is
    then the solve time); a progress callback or the objective limit (emulated by SCIP's callback) registers them."""
    model = market_split(m=2, n=16, seed=4, slack=True)
    scip = get_backend("scip")
    on = scip.solve(model, SolveSettings(relative_gap=0.0))
    off = scip.solve(model, SolveSettings(relative_gap=0.0, callbacks=False))
    assert on.status == off.status == "optimal" and off.objective == pytest.approx(on.objective)
    assert on.history and on.time_to_first is not None
    assert off.history == [] and off.time_to_first == pytest.approx(off.solve_time, abs=0.05)
    seen = []
    forced = scip.solve(model, SolveSettings(relative_gap=0.0, callbacks=False, progress=seen.append))
    assert seen and forced.history == seen
    limited = scip.solve(model, SolveSettings(callbacks=False, objective_limit=on.objective + 1e6))
    assert limited.has_solution and limited.history  # stopped by the callback at a plan that good


def test_log_callback_gets_solver_output():
    model, _, _, _ = knapsack(n=8)
    lines: list[str] = []
    res = get_backend("highs").solve(model, SolveSettings(log=lines.append))
    assert res.status == "optimal" and lines


# --------------------------------------------------------------------------- helpers


def test_relative_gap():
    assert relative_gap(None, 1.0) is None and relative_gap(1.0, None) is None
    assert relative_gap(math.inf, 0.0) is None
    assert relative_gap(10.0, 9.0) == pytest.approx(0.1)
    assert relative_gap(-10.0, -11.0) == pytest.approx(0.1)
    assert relative_gap(0.0, 0.0) == 0.0
    assert relative_gap(5.0, 6.0) == 0.0  # a bound past the incumbent (tolerances): no gap
    r = SolveResult("feasible", np.zeros(1), 4.0, 3.0, 0.1, "scip")
    assert r.gap == pytest.approx(0.25) and r.has_solution
    assert not SolveResult("unknown", None, None, None, 0.1, "scip").has_solution


def test_lp_relaxation_bounds_the_optimum():
    model, _, best, _ = knapsack()
    lp = solve_lp_relaxation(model)
    assert lp is not None and lp <= best + 1e-9


def test_model_proto_has_the_model():
    model, x, _, _ = knapsack(n=5)
    proto = to_model_proto(model)
    assert len(proto.variables.ids) == model.num_variables == 5
    assert list(proto.variables.integers) == [True] * 5
    assert len(proto.linear_constraints.ids) == model.num_constraints == 1
    assert len(proto.linear_constraint_matrix.coefficients) == model.matrix.nnz
    assert list(to_model_proto(model, integer=False).variables.integers) == [False] * 5


def test_progress_never_reports_an_incumbent_below_the_optimum_from_a_hint(tmp_path):
    """gSCIP's event for a solution from the hint comes before its statistics: all zeros. It
    was reported as incumbent 0 and bound 0 (the GCS and `plan` showed cost 0 for a moment);
    now every reported incumbent is the cost of a plan and every bound at most the optimum."""
    from encoders.encoding.encoder import encode
    from encoders.encoding.problem import EncoderOptions
    from tests.test_bench_prove import _walled

    enc = encode(_walled(tmp_path), EncoderOptions())
    first = get_backend("scip").solve(enc.model, SolveSettings(time_limit=30, relative_gap=1e-6))
    assert first.status == "optimal"
    seen = []
    again = get_backend("scip").solve(enc.model, SolveSettings(time_limit=30, relative_gap=1e-6, hint=first.x,
                                                               progress=seen.append))
    assert again.status == "optimal" and seen
    opt = again.objective
    assert all(p.incumbent is None or p.incumbent >= opt - 1e-6 * max(1.0, opt) for p in seen)
    assert all(p.bound is None or p.bound <= opt + 1e-6 * max(1.0, opt) for p in seen)
    assert any(p.incumbent is not None for p in seen)
