"""Tests of mission_server/missions/files.py (.plan and QGC WPL 110 files) and of the
plan-mission command (mission_server/commands/plan_mission.py)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from mission_server.commands import cli
from mission_server.missions.files import load_mission_file
from mission_server.missions.geodesy import LocalFrame
from mission_server.missions.items import MissionItem, MissionType, validate_plan
from mission_server.missions.mission_file import (
    MissionFileError,
    WaypointRow,
    from_mavlink_items,
    items_equal,
    to_mavlink_items,
)
from mission_server.missions.plan_file import save_plan_file
from mission_server.missions.spec_settings import MovingObstacle
from mission_server.missions.wpl_file import load_wpl, save_wpl

MISSIONS = Path(__file__).resolve().parents[1] / "mission_server" / "missions"
PLAN = MISSIONS / "ws1.plan"
WPL = MISSIONS / "ws1.waypoints"
FENCE = MISSIONS / "ws1.fence.waypoints"
HOME = (47.397742, 8.545594, 488.0)
FRAME = LocalFrame(*HOME)


def at(x: float, y: float) -> tuple[int, int]:
    lat, lon, _ = FRAME.to_global(x, y)
    return int(round(lat * 1e7)), int(round(lon * 1e7))


# ----------------------------------------------------------------------------- the sample files


def test_plan_and_wpl_samples_load_to_the_same_items():
    a = load_mission_file(PLAN)
    b = load_mission_file(WPL, FENCE)
    assert (a.format, b.format) == ("plan", "wpl")
    assert a.home == b.home == HOME
    for kind in ("mission", "fence", "rally"):
        assert items_equal(getattr(a, kind), getattr(b, kind)), kind
    assert [it.command for it in a.mission] == [22, 16, 19, 16, 20]
    assert [it.command for it in a.fence] == [5001] * 4 + [5002] * 12
    assert [it.command for it in a.rally] == [5100]
    assert {it.frame for it in a.mission[:4]} == {6} and a.mission[4].frame == 2
    assert {it.frame for it in a.fence} == {5} and a.rally[0].frame == 6
    assert [it.mission_type for it in a.mission + a.fence + a.rally] == [0] * 5 + [1] * 16 + [2]
    assert all(it.seq == i for items in (a.mission, a.fence, a.rally) for i, it in enumerate(items))
    assert math.isnan(a.mission[1].param4) and math.isnan(b.mission[1].param4)
    # the server would accept these uploads
    for mt in MissionType:
        validate_plan(a.items(mt), mt)
    # the moving obstacle lives in the .plan extension only
    assert [o.name for o in a.moving_obstacles] == ["M1"] and a.moving_obstacles[0].velocity == (-0.5, 0.0)
    assert b.moving_obstacles == ()
    assert any("home" in n for n in b.notes)


def test_sample_plan_file_has_the_qgc_layout():
    data = json.loads(PLAN.read_text())
    assert data["fileType"] == "Plan" and data["version"] == 1
    assert data["mission"]["plannedHomePosition"] == list(HOME)
    item = data["mission"]["items"][1]
    assert item["type"] == "SimpleItem" and item["command"] == 16 and item["frame"] == 3
    assert item["params"][:4] == [2.0, 0.75, 0.0, None]
    assert [p["inclusion"] for p in data["geoFence"]["polygons"]] == [True, False, False, False]
    assert len(data["rallyPoints"]["points"]) == 1
    assert data["mtlObstacles"][0]["velocity"] == [-0.5, 0.0]


def test_wpl_lines_follow_qgc_wpl_110():
    lines = WPL.read_text().splitlines()
    assert lines[0] == "QGC WPL 110"
    cols = lines[1].split("\t")
    assert len(cols) == 12 and cols[:4] == ["0", "1", "0", "16"]  # Mission Planner home item
    cols = lines[3].split("\t")
    assert cols[3] == "16" and cols[2] == "3" and float(cols[4]) == 2.0 and float(cols[5]) == 0.75


# ----------------------------------------------------------------------------- round trips


def _mixed_plans():
    la, lo = at(3.0, 4.0)
    mission = [
        MissionItem(0, 6, 22, param4=math.nan, x=la, y=lo, z=2.5),
        MissionItem(1, 5, 16, param1=1.5, param2=0.8, param3=0.25, param4=90.0, x=la + 123, y=lo - 77, z=490.25),
        MissionItem(2, 6, 19, param1=3.0, param3=-1.25, param4=math.nan, x=la - 5, y=lo + 9, z=3.0, autocontinue=0),
        MissionItem(3, 2, 112, param1=2.0),
        MissionItem(4, 2, 20),
    ]
    fence = [MissionItem(i, 5, 5001, param1=4.0, x=at(*p)[0], y=at(*p)[1], mission_type=1)
             for i, p in enumerate([(-5, -5), (10, -5), (10, 10), (-5, 10)])]
    fence += [MissionItem(4 + i, 5, 5002, param1=3.0, x=at(*p)[0], y=at(*p)[1], mission_type=1)
              for i, p in enumerate([(1, 1), (2, 1), (1.5, 2)])]
    fence += [MissionItem(7, 5, 5004, param1=1.5, x=at(6, 6)[0], y=at(6, 6)[1], mission_type=1),
              MissionItem(8, 5, 5003, param1=40.0, x=at(0, 0)[0], y=at(0, 0)[1], mission_type=1)]
    rally = [MissionItem(0, 6, 5100, x=at(1, -1)[0], y=at(1, -1)[1], z=5.0, mission_type=2),
             MissionItem(1, 6, 5100, x=at(-2, 3)[0], y=at(-2, 3)[1], z=0.0, mission_type=2)]
    return mission, fence, rally


def test_plan_file_round_trip(tmp_path):
    mission, fence, rally = _mixed_plans()
    home = (47.1234567, 8.7654321, 432.1)
    moving = (MovingObstacle(((47.1, 8.7), (47.1, 8.71), (47.11, 8.705)), (0.25, -0.5), "Boat"),)
    path = save_plan_file(tmp_path / "m.plan", mission, fence, rally, home, moving)
    mf = load_mission_file(path)
    assert items_equal(mf.mission, mission) and items_equal(mf.fence, fence) and items_equal(mf.rally, rally)
    assert mf.home == home and mf.moving_obstacles == moving


def test_wpl_round_trip_with_home_and_fence_file(tmp_path):
    mission, fence, rally = _mixed_plans()
    home = (47.1234567, 8.7654321, 432.1)
    save_wpl(tmp_path / "m.waypoints", mission, home)
    save_wpl(tmp_path / "m.fence.waypoints", fence + rally)
    mf = load_mission_file(tmp_path / "m.waypoints", tmp_path / "m.fence.waypoints")
    assert items_equal(mf.mission, mission) and items_equal(mf.fence, fence) and items_equal(mf.rally, rally)
    assert mf.home == home
    # and the same plans through a .plan file
    save_plan_file(tmp_path / "m.plan", mission, fence, rally, home)
    mp = load_mission_file(tmp_path / "m.plan")
    assert all(items_equal(mp.items(t), mf.items(t)) for t in MissionType)


def test_wpl_home_detection(tmp_path):
    mission, _, _ = _mixed_plans()
    save_wpl(tmp_path / "nohome.waypoints", mission[1:])  # item 0 is an absolute waypoint with a hold time
    items, home, _ = load_wpl(tmp_path / "nohome.waypoints")
    assert home is None and items_equal(items, [it.with_seq(i) for i, it in enumerate(mission[1:])])
    items, home, _ = load_wpl(tmp_path / "nohome.waypoints", wpl_home="yes")
    assert home == pytest.approx((mission[1].x * 1e-7, mission[1].y * 1e-7, 490.25)) and len(items) == 3
    items, home, _ = load_wpl(WPL, wpl_home="no")
    assert home is None and len(items) == 6 and items[0].frame == 5  # the home line kept as item 0


def test_to_mavlink_items_frames_and_degE7():
    rows = [WaypointRow(3, 16, 1.0, 2.0, lat=47.39774207, lon=8.54559449, alt=10.0),
            WaypointRow(0, 16, lat=-33.8688, lon=151.2093, alt=20.0),
            WaypointRow(2, 20, lat=math.nan, lon=math.nan, alt=math.nan),
            WaypointRow(6, 5100, lat=1.0, lon=2.0)]
    items = to_mavlink_items(rows, MissionType.MISSION)
    assert [(it.seq, it.frame) for it in items] == [(0, 6), (1, 5), (2, 2), (3, 6)]
    assert (items[0].x, items[0].y) == (473977421, 85455945)  # rounded, not truncated
    assert (items[1].x, items[1].y) == (-338688000, 1512093000)
    assert (items[2].x, items[2].y, items[2].z) == (0, 0, 0.0)
    back = from_mavlink_items(items)
    assert [r.frame for r in back] == [3, 0, 2, 3] and back[0].lat == pytest.approx(47.3977421, abs=1e-12)
    with pytest.raises(ValueError, match="item 0: latitude"):
        to_mavlink_items([WaypointRow(3, 16, lat=math.nan, lon=8.0)], MissionType.MISSION)


# ----------------------------------------------------------------------------- bad files


def _plan(tmp_path, data) -> Path:
    p = tmp_path / "bad.plan"
    p.write_text(json.dumps(data))
    return p


def test_bad_plan_files(tmp_path):
    good = json.loads(PLAN.read_text())
    survey = json.loads(PLAN.read_text())
    survey["mission"]["items"].insert(1, {"type": "ComplexItem", "complexItemType": "survey"})
    with pytest.raises(MissionFileError, match=r"mission.items\[1\]: survey \(ComplexItem\) is not supported"):
        load_mission_file(_plan(tmp_path, survey))
    with pytest.raises(MissionFileError, match="fileType"):
        load_mission_file(_plan(tmp_path, {"mission": {}}))
    short = json.loads(PLAN.read_text())
    short["mission"]["items"][2]["params"] = [0, 0, 0]
    with pytest.raises(MissionFileError, match=r"mission.items\[2\].params: expected a list of 7 params"):
        load_mission_file(_plan(tmp_path, short))
    bad_poly = json.loads(PLAN.read_text())
    bad_poly["geoFence"]["polygons"][1]["polygon"] = bad_poly["geoFence"]["polygons"][1]["polygon"][:2]
    with pytest.raises(MissionFileError, match=r"geoFence.polygons\[1\]: a fence polygon needs at least 3"):
        load_mission_file(_plan(tmp_path, bad_poly))
    bad_obs = dict(good, mtlObstacles=[{"polygon": [[47.0, 8.0]], "velocity": [0, 0]}])
    with pytest.raises(MissionFileError, match=r"mtlObstacles\[0\].polygon: a polygon needs at least 3"):
        load_mission_file(_plan(tmp_path, bad_obs))
    (tmp_path / "junk.plan").write_text("{ not json")
    with pytest.raises(MissionFileError, match="not valid JSON"):
        load_mission_file(tmp_path / "junk.plan")
    with pytest.raises(MissionFileError, match="no such file"):
        load_mission_file(tmp_path / "missing.plan")
    (tmp_path / "x.txt").write_text("hello\n")
    with pytest.raises(MissionFileError, match="not a mission file"):
        load_mission_file(tmp_path / "x.txt")


def test_bad_wpl_files(tmp_path):
    p = tmp_path / "bad.waypoints"
    p.write_text("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\n")
    with pytest.raises(MissionFileError, match="not a valid QGC WPL file"):
        load_mission_file(p)
    f = tmp_path / "bad.fence.waypoints"
    f.write_text(FENCE.read_text() + "17\t0\t3\t16\t0\t0\t0\t0\t47.0\t8.0\t1.0\t1\n")
    with pytest.raises(MissionFileError, match="item 17: command 16 is not a fence"):
        load_mission_file(WPL, f)
    m = tmp_path / "fence-in-mission.waypoints"
    m.write_text(FENCE.read_text())
    with pytest.raises(MissionFileError, match="fence / rally item"):
        load_mission_file(m)
    with pytest.raises(MissionFileError, match="QGC WPL"):
        load_mission_file(WPL, PLAN)


# ----------------------------------------------------------------------------- plan-mission


def _run(argv: list[str]) -> int:
    """``python -m mission_server plan-mission ARGV`` in this process; its exit code."""
    return cli.main(["plan-mission", *argv])


def _tiny_mission(tmp_path) -> Path:
    """One loiter task 3 m east of home, an obstacle to the north, inclusion square, no rally."""
    la, lo = at(3.0, 0.0)
    mission = [MissionItem(0, 6, 19, param1=1.0, param3=0.75, param4=math.nan, x=la, y=lo, z=1.0)]
    fence = [MissionItem(i, 5, 5001, param1=4.0, x=at(*p)[0], y=at(*p)[1], mission_type=1)
             for i, p in enumerate([(-2, -2), (5, -2), (5, 3), (-2, 3)])]
    fence += [MissionItem(4 + i, 5, 5002, param1=4.0, x=at(*p)[0], y=at(*p)[1], mission_type=1)
              for i, p in enumerate([(1, 1.5), (2, 1.5), (2, 2.5), (1, 2.5)])]
    return save_plan_file(tmp_path / "tiny.plan", mission, fence, (), HOME)


def test_plan_mission_tiny_mission(tmp_path, capsys):
    path = _tiny_mission(tmp_path)
    out = tmp_path / "plan.json"
    code = _run([str(path), "--vehicle", "double_integrator", "--time-limit", "30", "--out", str(out), "--quiet"])
    printed = capsys.readouterr().out
    assert code == 0, printed
    plan = json.loads(out.read_text())
    assert plan["verified"] is True and plan["status"] in ("optimal", "feasible")
    assert plan["tasks"] == {"T1": 0}
    assert plan["spec"] == "F G[0,1] T1 & G !O1 & F G HOME"
    assert plan["home"] == list(HOME)
    pos = np.asarray(plan["positions"])
    glob = np.asarray(plan["global_positions"])
    assert glob.shape == (len(pos), 2) and len(pos) == plan["horizon"] + 1
    assert glob[0] == pytest.approx(HOME[:2], abs=1e-9)
    back = np.column_stack(FRAME.to_local(glob[:, 0], glob[:, 1]))
    assert np.max(np.abs(back - pos)) < 1e-6
    assert np.hypot(*pos[-1]) <= 0.5 + 1e-6  # ends at home
    assert "T1 <- item 0" in printed


def test_plan_mission_wpl_with_home_option_and_scenario_out(tmp_path):
    plan = load_mission_file(_tiny_mission(tmp_path))
    save_wpl(tmp_path / "tiny.waypoints", plan.mission)  # no home line
    save_wpl(tmp_path / "tiny.fence.waypoints", plan.fence)
    argv = [str(tmp_path / "tiny.waypoints"), "--fence", str(tmp_path / "tiny.fence.waypoints"),
            "--vehicle", "double_integrator", "--time-limit", "30", "--quiet", "--bare", "--first-plan"]
    assert _run(argv) == 2  # no home anywhere
    code = _run(argv + ["--home", ",".join(map(str, HOME)), "--scenario-out", str(tmp_path / "s.yaml"),
                        "--out", str(tmp_path / "p.json")])
    assert code == 0
    assert "F G[0,1] T1" in (tmp_path / "s.yaml").read_text()
    assert json.loads((tmp_path / "p.json").read_text())["verified"] is True


def test_plan_mission_bad_input_and_infeasible(tmp_path, capsys):
    path = _tiny_mission(tmp_path)
    assert _run([str(tmp_path / "missing.plan"), "--quiet"]) == 2
    assert "no such file" in capsys.readouterr().err
    assert _run([str(path), "--home", "95,8,0", "--quiet"]) == 2
    assert _run([str(path), "--spec", "{tasks} & F T7", "--quiet"]) == 2
    assert "T7" in capsys.readouterr().err
    nohold = load_mission_file(path)
    # a zero-hold waypoint is a pass-through task now: a mission of take-off and RTL has none
    m = [MissionItem(0, 6, 22, x=nohold.mission[0].x, y=nohold.mission[0].y, z=1.0), MissionItem(1, 2, 20)]
    save_plan_file(tmp_path / "nohold.plan", m, nohold.fence, (), HOME)
    assert _run([str(tmp_path / "nohold.plan"), "--quiet"]) == 2
    assert "no survey task" in capsys.readouterr().err
    # 3 steps of 0.5 s cannot reach a task 3 m away and come back
    code = _run([str(path), "--vehicle", "double_integrator", "--horizon", "3", "--time-limit", "20", "--quiet"])
    assert code == 3


@pytest.mark.slow
def test_plan_mission_ws1_sample_double_integrator(tmp_path):
    out = tmp_path / "ws1.json"
    code = _run([str(PLAN), "--vehicle", "double_integrator", "--bare", "--first-plan",
                 "--time-limit", "240", "--out", str(out), "--plot", str(tmp_path / "ws1.png"), "--quiet"])
    assert code == 0
    plan = json.loads(out.read_text())
    assert plan["verified"] is True and plan["tasks"] == {"T1": 1, "T2": 2, "T3": 3}
    assert "M1" in plan["spec"] and len(plan["global_positions"]) == plan["horizon"] + 1
    assert plan["horizon_source"] == "estimate"
    assert (tmp_path / "ws1.png").stat().st_size > 0


def test_plan_mission_doubles_an_infeasible_estimated_horizon(tmp_path, capsys, monkeypatch):
    from mission_server.missions import translation as mission_spec
    monkeypatch.setattr(mission_spec, "estimate_horizon", lambda *a, **k: 4)
    out = tmp_path / "plan.json"
    code = _run([str(_tiny_mission(tmp_path)), "--vehicle", "double_integrator", "--time-limit", "30",
                 "--bare", "--first-plan", "--out", str(out), "--quiet"])
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert "retrying with N = 8" in printed and "retrying with N = 16" in printed
    plan = json.loads(out.read_text())
    assert plan["horizon"] == 16 and plan["verified"] is True and plan["horizon_source"] == "estimate"


def test_wpl_with_config_obstacles_gives_the_plan_scenario(tmp_path):
    import yaml

    from mission_server.missions.spec_settings import parse_mission_config
    from mission_server.missions.translation import mission_to_scenario

    a = load_mission_file(PLAN)
    config = {"mission_spec": {"moving_obstacles": [o.to_mapping() for o in a.moving_obstacles]}}
    settings, obstacles = parse_mission_config(yaml.safe_load(yaml.safe_dump(config)))
    b = load_mission_file(WPL, FENCE)
    sa = mission_to_scenario(a.mission, a.fence, a.rally, a.home, settings, a.moving_obstacles)
    sb = mission_to_scenario(b.mission, b.fence, b.rally, b.home, settings, obstacles)
    assert sa.spec_text == sb.spec_text and sa.horizon == sb.horizon
    assert sa.mapping["regions"] == sb.mapping["regions"] and sa.mapping["workspace"] == sb.mapping["workspace"]


def test_plan_mission_config_file(tmp_path):
    la, lo, _ = FRAME.to_global(np.array([-1.5, -0.5, -0.5, -1.5]), np.array([2.0, 2.0, 2.8, 2.8]))
    (tmp_path / "server.yaml").write_text(
        "server: {vehicle: 'udpout:127.0.0.1:14560'}\n"
        "mission_spec:\n  vehicle: double_integrator\n  default_radius: 0.5\n"
        f"  moving_obstacles:\n    - polygon: {[[float(a), float(b)] for a, b in zip(la, lo)]}\n"
        "      velocity: [0.1, 0.0]\n")
    out = tmp_path / "plan.json"
    code = _run([str(_tiny_mission(tmp_path)), "--config", str(tmp_path / "server.yaml"), "--time-limit", "30",
                 "--bare", "--first-plan", "--out", str(out), "--quiet"])
    assert code == 0
    plan = json.loads(out.read_text())
    assert plan["spec"] == "F G[0,1] T1 & G !(O1 | M1) & F G HOME" and plan["verified"] is True
    assert plan["state_names"] == ["x", "y", "vx", "vy"]
    (tmp_path / "bad.yaml").write_text("mission_spec: {radius: 2}\n")
    assert _run([str(_tiny_mission(tmp_path)), "--config", str(tmp_path / "bad.yaml"), "--quiet"]) == 2


def _blocked_mission(tmp_path) -> Path:
    """One loiter task 4 m east of home behind an obstacle square across the straight line;
    inclusion fence 1 m around home on three sides."""
    def square(x0: float, y0: float, x1: float, y1: float) -> list[tuple[float, float]]:
        return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]

    la, lo = at(4.0, 0.0)
    mission = [MissionItem(0, 6, 19, param1=1.0, param3=0.5, param4=math.nan, x=la, y=lo, z=1.0)]
    fence = [MissionItem(i, 5, 5001, param1=4.0, x=at(*p)[0], y=at(*p)[1], mission_type=1)
             for i, p in enumerate(square(-1.0, -2.0, 5.5, 2.0))]
    fence += [MissionItem(4 + i, 5, 5002, param1=4.0, x=at(*p)[0], y=at(*p)[1], mission_type=1)
              for i, p in enumerate(square(1.5, -0.7, 2.5, 0.7))]
    return save_plan_file(tmp_path / "blocked.plan", mission, fence, (), HOME)


def _clearances(plan: dict) -> tuple[float, float, float]:
    """(smallest distance of a planned sample to the obstacle square, to the inclusion fence,
    largest speed along an axis) of a plan file of :func:`_blocked_mission`."""
    from shapely.geometry import Point, box

    obstacle, fence = box(1.5, -0.7, 2.5, 0.7), box(-1.0, -2.0, 5.5, 2.0)
    points = [Point(*p) for p in plan["positions"]]
    assert all(fence.contains(p) and not obstacle.contains(p) for p in points)
    states = np.asarray(plan["states"])
    return (min(obstacle.exterior.distance(p) for p in points), min(fence.exterior.distance(p) for p in points),
            float(np.abs(states[:, 2:]).max()))


def test_plan_mission_plans_what_serve_would_fly(tmp_path, capsys):
    """The default plan is the mission manager's: the config's mission_manager margins (0.4 m
    clear of the obstacle and the fence at every sample, speeds derated to half the 2 m/s
    bound), the staged first plan, the stop at rest at home; and it passes the independent
    check against the scenario translated from the file (the true regions and bounds)."""
    from mission_server.planning.scenario import load_scenario
    from mission_server.planning.verification import check_plan

    (tmp_path / "serve.yaml").write_text("mission_manager:\n  margin: 0.4\n  derate: 0.5\n  improve_time: 2\n")
    out, scenario_out = tmp_path / "plan.json", tmp_path / "mission.yaml"
    code = _run([str(_blocked_mission(tmp_path)), "--vehicle", "double_integrator", "--config",
                 str(tmp_path / "serve.yaml"), "--out", str(out), "--scenario-out", str(scenario_out), "--quiet"])
    printed = capsys.readouterr().out
    assert code == 0, printed
    plan = json.loads(out.read_text())
    assert (plan["planner"], plan["margin"], plan["derate"]) == ("serve", 0.4, 0.5)
    assert plan["verified"] is True and plan["backend"].startswith("staged/")
    assert "as serve: staged first plan" in printed and "flight margins 0.4 m" in printed
    to_obstacle, to_fence, speed = _clearances(plan)
    assert to_obstacle >= 0.4 - 1e-6 and to_fence >= 0.4 - 1e-6
    assert speed <= 0.5 * 2.0 + 1e-6
    states, inputs = np.asarray(plan["states"]), np.asarray(plan["inputs"])
    assert np.abs(states[-1]).max() < 1e-6  # at rest at home
    truth = load_scenario(scenario_out).with_horizon(plan["horizon"])
    report = check_plan(truth, states, inputs)
    assert report.ok, report.problems


def test_plan_mission_bare_plans_the_translated_scenario(tmp_path, capsys):
    """``--bare``: the translated scenario as it is, the MILP alone; its optimum passes the
    obstacle closer than any flight margin and flies faster than serve's derated bound."""
    out = tmp_path / "plan.json"
    code = _run([str(_blocked_mission(tmp_path)), "--vehicle", "double_integrator", "--bare", "--backend", "highs",
                 "--time-limit", "60", "--out", str(out), "--quiet"])
    printed = capsys.readouterr().out
    assert code == 0, printed
    plan = json.loads(out.read_text())
    assert plan["planner"] == "bare" and "margin" not in plan
    assert plan["verified"] is True and plan["backend"] == "highs" and plan["horizon_source"] == "estimate"
    assert "as serve" not in printed
    to_obstacle, _, speed = _clearances(plan)
    assert to_obstacle < 0.05 and speed > 1.0


def test_plan_mission_options_of_the_bare_plan_need_bare(tmp_path, capsys):
    path = _tiny_mission(tmp_path)
    for option in ("--find-horizon", "--first-plan", "--encoding=paper"):
        assert _run([str(path), option, "--quiet"]) == 2
        err = capsys.readouterr().err
        assert option.split("=")[0] in err and "--bare" in err, err
    (tmp_path / "bad.yaml").write_text("mission_manager:\n  margin: -1\n")
    assert _run([str(path), "--config", str(tmp_path / "bad.yaml"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "mission_manager.margin" in err and "line 2" in err, err
