"""Long plans improved by MILP windows swept along them (mission_server.planning.window_sweep).

A staged plan stops after every stage; the sweep re-plans overlapping windows of it with the
receding planner. Checked: the swept plan is cheaper, keeps the plan's start and end, and passes
the project's verification (dynamics, bounds, the monitor on the specification, clearance);
``stop`` ends it before any window; the mission planner sweeps a plan too long for one MILP and
reports the plan it verified.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from mission_server.flight.mission_planner import IMPROVE_MAX_STEPS, MissionPlanner
from mission_server.flight.settings import ManagerSettings
from mission_server.missions.survey_generator import HOME, generate_survey
from mission_server.planning.verification import always_avoided_windows, check_plan
from mission_server.planning.window_sweep import sweep_windows


def _planned(k: int, size: float, zones: int, seed: int, *, hurry: bool, time_limit: float):
    mission, fence, rally = generate_survey(k, size, zones=zones, seed=seed)
    settings = dataclasses.replace(ManagerSettings(), time_limit=time_limit)
    planner = MissionPlanner(settings, telemetry=None, traffic_picture=lambda: None, epoch=lambda: None,
                             hurry=lambda: hurry)
    pm = planner.plan((tuple(mission), tuple(fence), tuple(rally)), HOME, (), np.zeros(2))
    assert pm.ok, pm.message
    return pm, settings


@pytest.fixture(scope="module")
def staged():
    """The staged plan of a 5-task 30 m survey, as flown when a start waits (not improved)."""
    pm, settings = _planned(5, 30.0, 2, 3, hurry=True, time_limit=20.0)
    assert pm.plan.backend.startswith("staged/") and "windows" not in pm.plan.backend
    return pm, settings


def test_a_swept_staged_plan_is_cheaper_and_passes_the_verification(staged):
    pm, settings = staged
    X, U = np.asarray(pm.plan.states), np.asarray(pm.plan.inputs)
    n = U.shape[0]
    sc = pm.planning.with_horizon(n)
    from encoders.encoding.problem import EncoderOptions

    sweep = sweep_windows(sc, X, U, until=time.monotonic() + 6.0,
                          encoding=EncoderOptions(inset=settings.margin, clearance=settings.margin))
    assert sweep.cost_before == pytest.approx(pm.plan.objective)
    assert sweep.windows >= n // 20 and sweep.accepted >= 1
    assert sweep.cost_after < 0.8 * sweep.cost_before, sweep.describe()
    np.testing.assert_allclose(sweep.states[0], X[0], atol=1e-9)
    np.testing.assert_allclose(sweep.states[-1], X[-1], atol=1e-6)  # the stop at the end is kept
    check = pm.check.with_horizon(n)
    report = check_plan(check, sweep.states, sweep.inputs, avoided=always_avoided_windows(check.spec, check.dt, n))
    assert report.ok, report.problems
    w = np.asarray(sc.cost_weights, dtype=float).reshape(-1)
    assert float(np.sum(np.abs(sweep.inputs) @ w)) == pytest.approx(sweep.cost_after)


def test_stop_ends_the_sweep_before_any_window(staged):
    pm, _ = staged
    X, U = np.asarray(pm.plan.states), np.asarray(pm.plan.inputs)
    sweep = sweep_windows(pm.planning.with_horizon(U.shape[0]), X, U, until=time.monotonic() + 60.0,
                          stop=lambda: True)
    assert sweep.windows == 0 and not sweep.improved
    np.testing.assert_array_equal(sweep.inputs, U)


def test_the_planner_sweeps_a_plan_too_long_for_one_milp():
    pm, _ = _planned(10, 100.0, 2, 5, hurry=False, time_limit=8.0)
    r = pm.plan
    assert r.horizon > IMPROVE_MAX_STEPS
    assert r.backend.endswith("+ windows/scip"), r.backend
    assert r.verified and r.verification.ok
    assert r.message.startswith("the staged plan improved by ") and "->" in r.message
    before = float(r.message.split("cost ")[1].split(" ->")[0])
    assert r.objective < before
