"""The route of a mission's tasks (encoders.heuristics.task_route) and the staged plan along it
on surveys of real size (mission_server.missions.survey_generator, ../shared/missions)."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from pymavlink.dialects.v20.common import MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION, MAV_CMD_NAV_LOITER_TIME
from shapely.geometry import LineString, Polygon, box

from encoders.heuristics.task_route import VisibilityGraph, avoided_regions, precedences, task_order
from encoders.mtl import parse
from encoders.mtl.monitor import satisfaction
from encoders.mtl.nnf import to_nnf
from encoders.mtl.syntax import And
from mission_server.commands import cli
from mission_server.missions.geodesy import LocalFrame
from mission_server.missions.spec_settings import MissionSpecSettings
from mission_server.missions.survey_generator import HOME, generate_survey, save_survey
from mission_server.missions.translation import default_vehicle_block, vehicle_block
from mission_server.simulation.mission_bench import MissionCase, format_mission_table, run_mission_case

ROOT = Path(__file__).resolve().parents[1]


def test_visibility_graph_goes_round_a_box_with_its_clearance():
    g = VisibilityGraph([box(3, 3, 6, 6)], box(0, 0, 10, 10), 0.2)
    D, P = g.paths(np.array([[1.0, 4.5], [8.0, 4.5], [1.0, 1.0]]))
    # round the box's north (or south) side: two corners of the box grown by 0.2 m (+ 2 mm)
    c = 0.2 + 2e-3
    expected = 2 * np.hypot(2.0 - c, 1.5 + c) + 3.0 + 2 * c
    assert D[0, 1] == pytest.approx(expected, abs=1e-6)
    assert D[0, 2] == pytest.approx(3.5)  # in sight: the straight line
    path = LineString(P[0][1])
    assert path.distance(box(3, 3, 6, 6)) >= 0.2 - 1e-9
    assert np.allclose(P[0][1][0], [1.0, 4.5]) and np.allclose(P[0][1][-1], [8.0, 4.5])
    # a point walled in has no path
    walled = VisibilityGraph([box(2, -1, 3, 11)], box(0, 0, 10, 10), 0.2)
    assert not np.isfinite(walled.paths(np.array([[1.0, 5.0], [8.0, 5.0]]))[0][0, 1])


def _best(dist: np.ndarray, k: int, before: list[tuple[int, int]]) -> float:
    best = np.inf
    for perm in itertools.permutations(range(k)):
        if any(perm.index(i) > perm.index(j) for i, j in before):
            continue
        nodes = [0] + [p + 1 for p in perm] + [k + 1]
        best = min(best, sum(dist[a, b] for a, b in zip(nodes, nodes[1:], strict=False)))
    return best


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_task_order_is_the_shortest_route_and_keeps_precedences(seed):
    rng = np.random.default_rng(seed)
    k = 6
    pts = rng.uniform(0, 20, (k + 2, 2))
    dist = np.linalg.norm(pts[:, None] - pts[None, :], axis=2)
    order = task_order(dist, dwell=[2.0] * k, speed=1.0, time_limit=0.5)
    nodes = [0] + [i + 1 for i in order] + [k + 1]
    length = sum(dist[a, b] for a, b in zip(nodes, nodes[1:], strict=False))
    assert sorted(order) == list(range(k))
    assert length == pytest.approx(_best(dist, k, []), rel=1e-3)
    before = [(4, 1), (5, 0)]
    order = task_order(dist, dwell=[2.0] * k, speed=1.0, precedence=before, time_limit=0.5)
    assert order.index(4) < order.index(1) and order.index(5) < order.index(0)
    nodes = [0] + [i + 1 for i in order] + [k + 1]
    assert sum(dist[a, b] for a, b in zip(nodes, nodes[1:], strict=False)) == pytest.approx(
        _best(dist, k, before), rel=1e-3)
    # contradictory precedences: no order
    assert task_order(dist, dwell=[2.0] * k, speed=1.0, precedence=[(0, 1), (1, 0)], time_limit=0.3) is None


def test_precedences_and_avoided_regions_from_the_specification():
    spec = parse("F G[0,2] A & F G[0,2] B & F C & G !(O1 | O2) & (!B U A) & G (!O3 | A) & F G HOME")
    nnf = to_nnf(spec)
    tasks = [c for c in nnf.args if type(c).__name__ == "Eventually"][:3]
    assert isinstance(nnf, And)
    assert avoided_regions(spec) == {"O1", "O2"}  # O3 is avoided only outside A
    assert precedences(spec, tasks) == [(0, 1)]  # A before B


@pytest.mark.parametrize("a,b", [(0, 2), (1, 3), (0, None), (2, None)])
def test_vectorised_monitor_matches_its_definition(a, b):
    """F, G and U of the Boolean monitor (prefix sums) against their definitions sample by sample."""
    rng = np.random.default_rng(a * 10 + (b or 7))
    n = 40
    lab = {"p": rng.random(n) < 0.7, "q": rng.random(n) < 0.2}
    dt = 1.0
    hi = "inf" if b is None else str(b)
    last = n - 1
    P, Q = lab["p"], lab["q"]
    for text, ref in [
        (f"F[{a},{hi}] q", lambda t: any(Q[s] for s in range(t + a, (last if b is None else min(t + b, last)) + 1))),
        (f"G[{a},{hi}] p", lambda t: all(P[s] for s in range(t + a, last + 1)) if b is None
         else (t + b <= last and all(P[s] for s in range(t + a, t + b + 1)))),
        (f"p U[{a},{hi}] q", lambda t: any(Q[s] and all(P[r] for r in range(t, s))
                                           for s in range(t + a, (last if b is None else min(t + b, last)) + 1))),
    ]:
        got = satisfaction(parse(text), lab, dt)
        assert list(got) == [bool(ref(t)) for t in range(n)], text


def _plan_survey(tmp_path, plan_file, time_limit: float) -> dict:
    cfg = tmp_path / "serve.yaml"
    cfg.write_text(yaml.safe_dump({"mission_manager": {"improve_time": 1.0}}))
    out = tmp_path / "plan.json"
    code = cli.main(["plan-mission", str(plan_file), "--config", str(cfg), "--time-limit", str(time_limit),
                     "--out", str(out), "--quiet"])
    assert code == 0, f"plan-mission exited {code}"
    return json.loads(out.read_text())


@pytest.mark.solo
def test_shared_eight_task_survey_gets_a_verified_plan(tmp_path, shared):
    """survey-k8 got no plan before the route and the stops at the windows' ends."""
    plan = _plan_survey(tmp_path, shared / "missions" / "survey-k8.plan", 30)
    assert plan["verified"] is True and plan["backend"].startswith("staged/")
    assert plan["horizon_source"] == "staged"


@pytest.mark.solo
def test_generated_twenty_task_survey_gets_a_verified_plan(tmp_path):
    survey = generate_survey(20, 60.0, zones=4, seed=3)
    path = save_survey(tmp_path / "k20.plan", survey)
    assert len([it for it in survey[0] if it.command == MAV_CMD_NAV_LOITER_TIME]) == 20
    plan = _plan_survey(tmp_path, path, 30)
    assert plan["verified"] is True and plan["spec"].count("F G[0,2] T") == 20
    # judged from the plan file alone: 2 s (4 samples + 1) within 0.75 m of every task's centre,
    # never inside a no-fly zone
    frame = LocalFrame(*HOME)
    pos = np.asarray(plan["positions"], dtype=float)
    for it in survey[0]:
        if it.command != MAV_CMD_NAV_LOITER_TIME:
            continue
        c = np.array(frame.to_local(it.x / 1e7, it.y / 1e7))
        near = np.linalg.norm(pos - c, axis=1) <= 0.75
        run = max((len(list(g)) for k, g in itertools.groupby(near) if k), default=0)
        assert run >= 5, f"task at {c} held for {run} samples"
    lines = LineString(pos)
    xs = [np.array(frame.to_local(it.x / 1e7, it.y / 1e7)) for it in survey[1]
          if it.command == MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION]
    for k in range(0, len(xs), 4):
        assert lines.distance(Polygon(xs[k:k + 4])) > 0.0


@pytest.mark.solo
def test_missions_benchmark_plans_a_generated_survey():
    run = run_mission_case(MissionCase(5, 14.0, seed=1), time_limit=8.0)
    assert run.ok and run.verified and run.steps is not None and run.steps > 0
    # the upload first: the plan at the limit, at most as costly, with the task bound (<= 200 steps)
    assert run.planned_verified and run.planned_s is not None and run.planned_cost <= run.cost + 1e-9
    assert run.bound is not None and 0.0 <= run.bound <= run.planned_cost and run.gap is not None
    assert run.latency_p50 is not None and 0.0 < run.latency_p50 <= run.latency_p95
    table = format_mission_table([run], 8.0)
    assert "| 5 | 14 m | 3 | 1 |" in table and "NOT verified" not in table and " / " in table


def test_vehicle_config_is_merged_over_the_shipped_block():
    block, cost = vehicle_block(MissionSpecSettings(vehicle_config={"bounds": {"velocity": 8.0}}))
    default, default_cost, _ = default_vehicle_block("quadrotor")
    assert block["bounds"]["velocity"] == 8.0 and block["bounds"]["angle"] == default["bounds"]["angle"]
    assert block["mass"] == default["mass"] and cost == default_cost
    assert vehicle_block(MissionSpecSettings(cost=2.0))[1] == 2.0


@pytest.mark.solo
def test_the_example_config_plans_a_fast_survey(tmp_path):
    """docs/serve.example.yaml (8 m/s, dt 1 s) as plan-mission --config reads it."""
    path = save_survey(tmp_path / "k10.plan", generate_survey(10, 200.0, seed=2))
    out = tmp_path / "plan.json"
    example = ROOT / "docs" / "serve.example.yaml"
    assert cli.main(["plan-mission", str(path), "--config", str(example), "--out", str(out), "--quiet"]) == 0
    plan = json.loads(out.read_text())
    speed = np.linalg.norm(np.diff(np.asarray(plan["positions"]), axis=0), axis=1) / plan["dt"]
    assert plan["verified"] is True and plan["dt"] == 1.0 and plan["margin"] == 0.3
    assert speed.max() > 2.0  # faster than the shipped quadrotor's 2 m/s
