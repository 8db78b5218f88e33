"""The mission manager proves how far its plans are from the optimum (encoders.bounds.search)."""

from __future__ import annotations

import time

import pytest

from encoders.bounds.decomposition import BOUND_GAP_SHARE
from mission_server.flight.mission_planner import _task_bound
from mission_server.flight.settings import ManagerSettings
from mission_server.planning.planner import PlanSettings, plan_scenario
from mission_server.planning.scenario import load_scenario
from tests.loopback import Rig, one_task_mission

#: Optimum of ws1-quadrotor-phi1, proven (gap 0) by SCIP's own branch and bound on the default
#: encoding with the task bound off, so by other means than the bound checked below
#: (``plan_scenario(sc, PlanSettings(backend="scip", gap=1e-3, task_bound="off"))``: docs/benchmarks.md).
QUAD_OPTIMUM = 0.013976813717


def test_task_bound_of_a_planning_problem():
    quad = load_scenario("mission_server/scenarios/ws1-quadrotor-phi1.yaml")
    b = _task_bound(quad, quad.horizon, 10.0, 0.01)
    # a lower bound: never above the optimum, nor above the cost of any verified plan
    plan = plan_scenario(quad, PlanSettings(backend="highs", time_limit=60))
    assert plan.verified, plan.message
    assert b is not None and b <= QUAD_OPTIMUM * (1 + 1e-9) and b <= plan.objective + 1e-12, (b, plan.objective)
    # and just below it: within the share of the requested 1 % gap the bound search is given
    # (and at least as tight as when this test was written)
    assert b >= QUAD_OPTIMUM * (1 - BOUND_GAP_SHARE * 0.01) and b >= 0.0139, b
    car = load_scenario("mission_server/scenarios/ws1-car-phi1.yaml")
    assert _task_bound(car, car.horizon, 10.0, 0.01) is None  # piecewise affine: not covered
    assert _task_bound(quad, quad.horizon, 0.05, 0.01) is None  # no time for it


def test_plan_found_says_its_gap_to_the_bound():
    settings = ManagerSettings(spec={"dt": 1.0}, time_limit=15, speedup=None)
    rig = Rig(settings, speedup=4.0)
    try:
        rig.upload(one_task_mission(2.5, 1.0))
        assert rig.manager.wait_state(["ready", "refused", "failed"], 40), rig.manager.events
        assert rig.manager.state == "ready", rig.manager.events
        plan = rig.manager.planned.plan
        assert plan.verified and plan.bound is not None
        assert plan.bound <= plan.objective + 1e-9
        assert plan.gap == pytest.approx((plan.objective - plan.bound) / plan.objective, abs=1e-6)
        # STATUSTEXT comes in chunks of 50 bytes: look in the joined text
        deadline = time.monotonic() + 5
        while "to the bound" not in "".join(rig.gcs.texts()) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert f"gap {plan.gap:.1%} to the bound" in "".join(rig.gcs.texts()), rig.gcs.texts()
    finally:
        rig.close()


@pytest.mark.slow
@pytest.mark.solo  # a wall-clock solver budget with little to spare
def test_the_staged_plan_is_improved_by_its_obstacle_sides(monkeypatch):
    """The demo's mission and settings: the staged first plan (0.0456 when measured) is
    improved, the MILP with its obstacle sides fixed round after round and then the full MILP
    (encoders.heuristics.side_search; 0.0096 when measured), within the manager's time limit; the plan
    is verified and costs at most half the staged one."""
    from importlib import resources

    import numpy as np

    import mission_server.flight.mission_planner as mp
    from mission_server.commands.demo import demo_config
    from mission_server.missions.plan_file import load_plan_file

    staged: list = []
    real = mp.task_by_task_plan

    def recording(*args, **kw):
        got = real(*args, **kw)
        staged.append(got)
        return got

    monkeypatch.setattr(mp, "task_by_task_plan", recording)
    mf = load_plan_file(str(resources.files("mission_server") / "missions" / "ws1.plan"))
    settings = ManagerSettings.from_config(demo_config())
    settings.moving_obstacles, settings.home = tuple(mf.moving_obstacles), tuple(mf.home)

    class Clock:
        def now(self):
            return None

    planner = mp.MissionPlanner(settings, Clock(), lambda: None, lambda: None)
    t0 = time.monotonic()
    pm = planner.plan((tuple(mf.mission), tuple(mf.fence), tuple(mf.rally)), mf.home, ("k",), np.zeros(2))
    wall = time.monotonic() - t0
    assert pm.status == "ok", pm.message
    assert len(staged) == 1 and staged[0] is not None
    X, U = staged[0]
    staged_cost = float(np.sum(np.abs(U) @ pm.planning.cost_weights))
    plan = pm.plan
    assert plan.verified and "+ scip" in plan.backend, plan.backend
    assert plan.objective <= 0.5 * staged_cost, (plan.objective, staged_cost)
    assert plan.horizon == U.shape[0]
    print(f"planned in {wall:.1f} s wall (time limit {settings.time_limit:g} s): staged {staged_cost:.4f}, "
          f"plan {plan.objective:.4f}")
    # its deadline holds; the guard leaves room for the parts it cannot cut short on a loaded 2-core machine
    assert wall <= settings.time_limit + 60.0
