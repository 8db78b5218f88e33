"""The side search (encoders.heuristics.side_search): from a costly plan, rounds with the obstacle sides
fixed give cheaper plans of the same MILP, checked by the monitor, never below its optimum."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from encoders.encoding.encoder import encode
from encoders.encoding.problem import EncoderOptions
from encoders.heuristics.side_search import improve_by_sides, solve_near
from encoders.mtl import parse
from encoders.solvers.backends import SolveSettings, get_backend
from mission_server.planning.planner import PlanSettings, solve_encoding
from mission_server.planning.verification import check_plan
from tests.test_bounds import TWO_TASKS, _scenario

SPEC = "F G[0,1] A & F G[0,1] B & G !(O | W)"
#: the same tasks, each forced late: its plans satisfy SPEC, at a higher cost (20.2 against 17.7)
LATE = "F[3,4] G[0,1] A & F[6,7] G[0,1] B & G !(O | W)"


def _late_plan(tmp_path):
    """(scenario, problem of SPEC, states and inputs of the optimal plan of LATE)."""
    sc = _scenario(tmp_path, "sides", TWO_TASKS, SPEC, 16)
    problem = sc.problem()
    late = dataclasses.replace(problem, spec=parse(LATE))
    enc = encode(late, EncoderOptions())
    res = get_backend("scip").solve(enc.model, SolveSettings(time_limit=30, relative_gap=1e-6, threads=1))
    assert res.status == "optimal"
    traj = enc.decode(res.x)
    return sc, problem, traj.states, traj.inputs


def test_rounds_lower_the_cost_of_a_late_plan_and_stay_plans_of_the_milp(tmp_path):
    sc, problem, X, U = _late_plan(tmp_path)
    enc = encode(problem, EncoderOptions())
    start_cost = float(np.sum(np.abs(U) @ problem.weights))
    assert check_plan(sc, X, U).ok  # the late plan satisfies SPEC: a valid start
    backend = get_backend("scip")
    settings = SolveSettings(relative_gap=1e-6, threads=1)
    found = improve_by_sides(enc, backend, settings, X, enc.hint_from(X, U), time_limit=30)
    assert found.x is not None and found.rounds >= 1 and found.first is not None
    assert found.objective < start_cost * (1 - 1e-3)  # free timing: earlier dwells are cheaper
    assert enc.model.violation(found.x) <= 1e-6
    traj = enc.decode(found.x)
    assert check_plan(sc, traj.states, traj.inputs).ok
    optimum = backend.solve(enc.model, SolveSettings(time_limit=30, relative_gap=1e-6, threads=1))
    assert optimum.status == "optimal"
    assert found.objective >= optimum.objective * (1 - 1e-6)
    # from the optimum itself (a complete plan): one round, which cannot beat it, and that plan
    again = improve_by_sides(enc, backend, settings, enc.decode(optimum.x).states, optimum.x, time_limit=30)
    assert again.rounds == 1 and again.first is None
    assert again.x is not None and again.objective == pytest.approx(optimum.objective)
    # a lower bound at the first round's cost ends the search after that round
    first = improve_by_sides(enc, backend, settings, X, enc.hint_from(X, U), time_limit=30,
                             bound=found.objective * 2)
    assert first.rounds == 1


def test_solve_near_reports_a_verified_plan_no_worse_than_its_start(tmp_path):
    """The planner's entry (``near``): the side rounds, then the full MILP; the result is a
    verified plan of the full encoding, optimal within the gap here (small problem)."""
    sc, problem, X, U = _late_plan(tmp_path)
    enc = encode(problem, EncoderOptions())
    settings = PlanSettings(backend="scip", time_limit=30, gap=1e-4, threads=1)
    r = solve_encoding(sc, settings, enc, hint=enc.hint_from(X, U), near=X)
    assert r.has_plan and r.verified
    assert r.objective < float(np.sum(np.abs(U) @ problem.weights))
    assert r.status == "optimal" and r.gap is not None and r.gap <= 1e-4
    # with a bound the rounds already meet, the full MILP is not run
    res = solve_near(enc, get_backend("scip"), SolveSettings(time_limit=30, relative_gap=0.5, threads=1), X,
                     enc.hint_from(X, U), bound=r.objective)
    assert res.status == "optimal" and "full MILP" not in res.message
    assert res.objective == pytest.approx(r.objective, rel=0.5)
