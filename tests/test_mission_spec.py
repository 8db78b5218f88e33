"""Tests of mission_server/missions/geodesy.py and mission_server/missions/translation.py: the local frame, the
translation of a mission (mission, fence and rally items) into a scenario, and the errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import shapely
from pyproj import Geod
from shapely.geometry import Point, Polygon

from encoders.mtl import holds, parse
from encoders.mtl.syntax import Until, atoms
from mission_server.missions.files import load_mission_file
from mission_server.missions.geodesy import (
    GeodesyError,
    LocalFrame,
    enu_to_ned,
    enu_to_ned_array,
    ned_to_enu,
    ned_to_enu_array,
)
from mission_server.missions.horizon import estimate_horizon
from mission_server.missions.items import MissionItem
from mission_server.missions.plan_geometry import regular_polygon
from mission_server.missions.spec_settings import (
    MissionSpecError,
    MissionSpecSettings,
    MovingObstacle,
    parse_mission_config,
)
from mission_server.missions.translation import MissionScenario, mission_to_scenario
from mission_server.planning.scenario import Scenario, load_scenario, resolve_scenario

HOME = (47.397742, 8.545594, 488.0)
MISSIONS = Path(__file__).resolve().parents[1] / "mission_server" / "missions"
FRAME = LocalFrame(*HOME)
WS1_SHIFT = np.array([0.5, 0.5])  # ws1 coordinates of home in the sample missions


# ----------------------------------------------------------------------------- helpers


def at(x: float, y: float) -> tuple[int, int]:
    """degE7 lat/lon of local (x east, y north) metres around HOME."""
    lat, lon, _ = FRAME.to_global(x, y)
    return int(round(lat * 1e7)), int(round(lon * 1e7))


def wp(seq: int, x: float, y: float, hold: float = 2.0, radius: float = 0.75, cmd: int = 16,
       frame: int = 6) -> MissionItem:
    la, lo = at(x, y)
    if cmd == 19:
        return MissionItem(seq, frame, 19, param1=hold, param3=radius, x=la, y=lo, z=1.0)
    return MissionItem(seq, frame, cmd, param1=hold, param2=radius, x=la, y=lo, z=1.0)


def polygon(start: int, cmd: int, pts, group: float = 0.0) -> list[MissionItem]:
    out = []
    for k, (x, y) in enumerate(pts):
        la, lo = at(x, y)
        out.append(MissionItem(start + k, 5, cmd, param1=float(len(pts)), param2=group if cmd == 5001 else 0.0,
                               x=la, y=lo, mission_type=1))
    return out


def circle(seq: int, cmd: int, x: float, y: float, r: float) -> MissionItem:
    la, lo = at(x, y)
    return MissionItem(seq, 5, cmd, param1=r, x=la, y=lo, mission_type=1)


def rally(seq: int, x: float, y: float) -> MissionItem:
    la, lo = at(x, y)
    return MissionItem(seq, 6, 5100, x=la, y=lo, z=1.0, mission_type=2)


SQUARE = [(-1.0, -1.0), (9.0, -1.0), (9.0, 9.0), (-1.0, 9.0)]


def simple(**kw) -> MissionScenario:
    mission = kw.pop("mission", [wp(0, 3.0, 3.0), wp(1, 6.0, 6.0, cmd=19)])
    fence = kw.pop("fence", polygon(0, 5001, SQUARE) + polygon(4, 5002, [(4, 0), (5, 0), (5, 2), (4, 2)]))
    rallies = kw.pop("rally", [])
    settings = MissionSpecSettings(**kw)
    return mission_to_scenario(mission, fence, rallies, HOME, settings)


def hausdorff(a, b) -> float:
    return Polygon(a).hausdorff_distance(Polygon(b))


@pytest.fixture(scope="module")
def sample() -> MissionScenario:
    mf = load_mission_file(MISSIONS / "ws1.plan")
    return mission_to_scenario(mf.mission, mf.fence, mf.rally, mf.home, MissionSpecSettings(), mf.moving_obstacles)


@pytest.fixture(scope="module")
def ws1() -> Scenario:
    return load_scenario(resolve_scenario("ws1-quadrotor-phi1"))


# ----------------------------------------------------------------------------- geodesy


def test_local_frame_round_trip_within_a_millimetre_over_10_km():
    rng = np.random.default_rng(1)
    x = rng.uniform(-10_000, 10_000, 2000)
    y = rng.uniform(-10_000, 10_000, 2000)
    up = rng.uniform(-50, 500, 2000)
    lat, lon, alt = FRAME.to_global(x, y, up)
    x2, y2, up2 = FRAME.to_local(lat, lon, alt)
    assert np.max(np.hypot(x2 - x, y2 - y)) < 1e-3
    assert np.max(np.abs(up2 - up)) < 1e-9
    # and the other way round, from lat/lon
    lat0 = HOME[0] + rng.uniform(-0.09, 0.09, 500)
    lon0 = HOME[1] + rng.uniform(-0.13, 0.13, 500)
    la, lo, _ = FRAME.to_global(*FRAME.to_local(lat0, lon0))
    assert np.max(np.abs(la - lat0)) < 1e-10 and np.max(np.abs(lo - lon0)) < 1e-10


def test_local_frame_is_east_north_with_geodesic_distances():
    assert FRAME.to_local(*HOME[:2]) == pytest.approx((0.0, 0.0), abs=1e-9)
    x, y, up = FRAME.to_local(HOME[0], HOME[1], 500.0)
    assert up == pytest.approx(12.0)
    geod = Geod(ellps="WGS84")
    for az, dist in [(0.0, 1000.0), (90.0, 2500.0), (225.0, 7000.0), (-30.0, 10.0)]:
        lon, lat, _ = geod.fwd(HOME[1], HOME[0], az, dist)
        x, y = FRAME.to_local(lat, lon)
        assert math.hypot(x, y) == pytest.approx(dist, abs=1e-6)
        assert x == pytest.approx(dist * math.sin(math.radians(az)), abs=1e-6)
        assert y == pytest.approx(dist * math.cos(math.radians(az)), abs=1e-6)
    # 10 m north is ~ 8.99e-5 degrees of latitude here
    lat, lon, alt = FRAME.to_global(0.0, 10.0, 2.0)
    assert lon == pytest.approx(HOME[1], abs=1e-12) and (lat - HOME[0]) * 111_200 == pytest.approx(10.0, rel=2e-3)
    assert alt == pytest.approx(490.0)
    assert isinstance(x, float) and isinstance(lat, float)


def test_local_frame_rejects_bad_coordinates():
    with pytest.raises(GeodesyError, match="latitude"):
        LocalFrame(91.0, 8.0)
    with pytest.raises(GeodesyError):
        LocalFrame(float("nan"), 8.0)
    with pytest.raises(GeodesyError, match=r"latitude must lie in \[-90, 90\]"):
        FRAME.to_local(95.0, 8.0)


def test_enu_ned_helpers():
    assert enu_to_ned(1.0, 2.0, 3.0) == (2.0, 1.0, -3.0)
    assert ned_to_enu(2.0, 1.0, -3.0) == (1.0, 2.0, 3.0)
    a = np.array([[1.0, 2.0, 3.0], [-4.0, 5.0, -6.0]])
    assert np.array_equal(enu_to_ned_array(a), [[2.0, 1.0, -3.0], [5.0, -4.0, 6.0]])
    assert np.array_equal(ned_to_enu_array(enu_to_ned_array(a)), a)
    assert np.array_equal(enu_to_ned_array(a[:, :2]), [[2.0, 1.0], [5.0, -4.0]])
    n, e, d = enu_to_ned(np.array([1.0, 2.0]), np.array([3.0, 4.0]), np.array([5.0, 6.0]))
    assert np.array_equal(n, [3.0, 4.0]) and np.array_equal(d, [-5.0, -6.0])


# ----------------------------------------------------------------------------- the sample mission = ws1


def test_sample_mission_reproduces_workspace_1(sample, ws1):
    assert isinstance(sample, Scenario)
    assert sample.spec_text == "F G[0,2] T1 & F G[0,2] T2 & F G[0,2] T3 & G !(O1 | O2 | O3 | M1) & F G RALLY"
    assert dict(sample.task_items) == {"T1": 1, "T2": 2, "T3": 3}
    assert dict(sample.task_dwell) == {"T1": 2.0, "T2": 2.0, "T3": 2.0}
    assert dict(sample.obstacle_items) == {"O1": (4, 5, 6, 7), "O2": (8, 9, 10, 11), "O3": (12, 13, 14, 15), "M1": ()}
    assert sample.workspace_items == (0, 1, 2, 3) and dict(sample.rally_items) == {"RALLY": 0}
    assert sample.end_region == "RALLY"
    shift = lambda poly: np.asarray(poly.exterior.coords) - WS1_SHIFT  # noqa: E731
    # workspace, static and moving obstacles: the same polygons within 2 cm
    assert hausdorff(sample.workspace.polygon.exterior.coords, shift(ws1.workspace.polygon)) < 0.02
    for name in ("O1", "O2", "O3", "M1"):
        assert hausdorff(sample.regions[name].polygon.exterior.coords, shift(ws1.regions[name].polygon)) < 0.02, name
    assert np.allclose(sample.regions["M1"].velocity, ws1.regions["M1"].velocity)
    # tasks: octagons inscribed in r = 0.75 around the centres of A, B, C (inside the ws1 squares)
    for task, ref in (("T1", "A"), ("T2", "B"), ("T3", "C")):
        t = sample.regions[task].polygon
        square = Polygon(shift(ws1.regions[ref].polygon))
        assert t.centroid.distance(square.centroid) < 0.01
        assert square.buffer(0.01).contains(t)
        assert len(t.exterior.coords) - 1 == 8
        assert max(Point(c).distance(t.centroid) for c in t.exterior.coords) == pytest.approx(0.75, abs=1e-6)
    assert np.allclose(sample.initial_position, ws1.initial_position - WS1_SHIFT)
    assert sample.vehicle.name == "quadrotor" and sample.initial_state[2] == 1.0  # z from the ws1 vehicle block
    assert np.allclose(sample.cost_weights, ws1.cost_weights)
    assert sample.regions["RALLY"].polygon.contains(Point(0.0, 0.0))
    assert any("NAV_TAKEOFF" in n for n in sample.notes) and any("RETURN_TO_LAUNCH" in n for n in sample.notes)
    assert sample.frame == FRAME


def test_sample_mission_scenario_round_trips_through_yaml(sample, tmp_path):
    path = tmp_path / "mission.yaml"
    path.write_text(sample.to_yaml(), encoding="utf-8")
    again = load_scenario(path)
    assert again.spec_text == sample.spec_text and again.horizon == sample.horizon
    for name, reg in sample.regions.items():
        assert reg.polygon.hausdorff_distance(again.regions[name].polygon) < 1e-5


def test_ordered_adds_precedence_as_phi2(sample):
    mf = load_mission_file(MISSIONS / "ws1.plan")
    sc = mission_to_scenario(mf.mission, mf.fence, mf.rally, mf.home, MissionSpecSettings(ordered=True),
                             mf.moving_obstacles)
    assert sc.spec_text == sample.spec_text + " & (!T2 U T1) & (!T3 U T2)"
    untils = [a for a in sc.spec.args if isinstance(a, Until)]
    assert [(str(u.left), str(u.right)) for u in untils] == [("!T2", "T1"), ("!T3", "T2")]
    assert sc.spec_parts["order"] == "(!T2 U T1) & (!T3 U T2)"


def test_end_condition_means_last_sample_in_the_region():
    f = parse("F G RALLY")
    dt = 0.5
    assert holds(f, {"RALLY": np.array([False, True, False, True])}, dt)
    assert not holds(f, {"RALLY": np.array([True, True, True, False])}, dt)
    assert holds(f, {"RALLY": np.array([False, False, False, True])}, dt)


def test_dwell_is_rounded_up_to_whole_steps():
    sc = simple(mission=[wp(0, 3, 3, hold=2.2), wp(1, 6, 6, hold=0.3, cmd=19), wp(2, 1, 7, hold=3.0)])
    assert dict(sc.task_dwell) == {"T1": 2.5, "T2": 0.5, "T3": 3.0}
    assert dict(sc.task_hold) == {"T1": 2.2, "T2": 0.3, "T3": 3.0}
    assert sc.spec_parts["tasks"] == "F G[0,2.5] T1 & F G[0,0.5] T2 & F G[0,3] T3"
    assert any("2.2 s rounded up to 2.5 s" in n for n in sc.notes)


def test_radius_rules_and_default_radius():
    sc = simple(mission=[wp(0, 3, 3, radius=0.0), wp(1, 6, 6, radius=-1.5, cmd=19), wp(2, 1, 7, radius=0.6)],
                default_radius=1.25)
    for name, r in (("T1", 1.25), ("T2", 1.5), ("T3", 0.6)):
        poly = sc.regions[name].polygon
        assert max(Point(c).distance(poly.centroid) for c in poly.exterior.coords) == pytest.approx(r, abs=1e-5)


def test_waypoints_without_hold_are_ignored_or_pass_through():
    mission = [wp(0, 3, 3), wp(1, 5, 5, hold=0.0), wp(2, 6, 6, cmd=19)]
    sc = simple(mission=mission, waypoints_as_tasks=False)
    assert dict(sc.task_items) == {"T1": 0, "T2": 2}
    assert any("mission item 1: NAV_WAYPOINT without hold" in n for n in sc.notes)
    sc2 = simple(mission=mission)  # pass-through points are the default
    assert dict(sc2.task_items) == {"T1": 0, "T2": 1, "T3": 2}
    assert "F T2" in sc2.spec_parts["tasks"].split(" & ")


def test_circles_rally_points_and_home():
    fence = polygon(0, 5001, SQUARE) + [circle(4, 5004, 4.0, 1.0, 1.0)]
    sc = simple(fence=fence, rally=[rally(0, 1.0, 1.0), rally(1, 7.0, 1.0)])
    obst = sc.regions["O1"].polygon
    la, lo = at(4.0, 1.0)
    centre = Point(*FRAME.to_local(la * 1e-7, lo * 1e-7))  # the degE7 centre (within ~5 mm of (4, 1))
    assert obst.contains(centre.buffer(1.0 - 1e-6, quad_segs=256))  # circumscribed: covers the circle
    assert not obst.contains(centre.buffer(1.02, quad_segs=256))
    assert len(obst.exterior.coords) - 1 == 16
    assert sc.spec_parts["end"] == "F G (RALLY1 | RALLY2)" and "HOME" not in sc.regions
    # inclusion circle: an inscribed 16-gon, inside the circle
    sc2 = simple(fence=[circle(0, 5003, 3.0, 3.0, 8.0)])
    ws = sc2.workspace.polygon
    la, lo = at(3.0, 3.0)
    centre = Point(*FRAME.to_local(la * 1e-7, lo * 1e-7))
    assert centre.buffer(8.0 + 1e-5, quad_segs=256).contains(ws)
    assert ws.area > 0.95 * math.pi * 64
    assert sc2.spec_parts["end"] == "F G HOME" and "HOME" in sc2.regions


def test_no_inclusion_fence_gives_a_bounding_box_workspace():
    sc = simple(fence=polygon(0, 5002, [(4, 0), (5, 0), (5, 2), (4, 2)]), workspace_margin=1.5)
    x_lo, y_lo, x_hi, y_hi = sc.workspace.polygon.bounds
    assert (x_lo, y_lo) == pytest.approx((-1.5, -1.5), abs=1e-5)  # home, and the obstacle's y = 0 (degE7: 6 mm)
    extent = 0.75 * math.cos(math.pi / 8)  # octagon vertices at odd multiples of pi / 8
    assert x_hi == pytest.approx(6.0 + extent + 1.5, abs=0.006) and y_hi == pytest.approx(6.0 + extent + 1.5, abs=0.006)
    assert any("bounding box" in n for n in sc.notes)


def test_spec_template_placeholders_and_names():
    sc = simple(spec_template="{tasks} & {avoid} & F G[0,1] HOME & {end}")
    assert sc.spec_text == ("(F G[0,2] T1 & F G[0,2] T2) & (G !O1) & F G[0,1] HOME & (F G HOME)")
    assert "HOME" in sc.regions
    sc2 = simple(spec_template="{default} & G !T2")
    assert sc2.spec_text.startswith("(F G[0,2] T1") and atoms(sc2.spec) == {"T1", "T2", "O1", "HOME"}
    sc3 = simple(spec_template="{order} & {tasks}", ordered=False)
    assert sc3.spec_text.startswith("(!T2 U T1) & (")
    with pytest.raises(MissionSpecError, match=r"unknown placeholder \{task\}"):
        simple(spec_template="{task}")
    with pytest.raises(MissionSpecError, match="unknown region.*T9"):
        simple(spec_template="{tasks} & F T9")
    with pytest.raises(MissionSpecError, match="does not parse"):
        simple(spec_template="{tasks} &")


def test_moving_obstacles_from_mappings_and_names():
    pts = [FRAME.to_global(x, y)[:2] for x, y in [(2, 6), (3, 6), (3, 7), (2, 7)]]
    sc = mission_to_scenario([wp(0, 3, 3)], polygon(0, 5001, SQUARE), [], HOME, None,
                             [{"polygon": [list(p) for p in pts], "velocity": [0.2, -0.1]},
                              MovingObstacle(tuple(pts), (0.0, 0.3), "Truck")])
    assert sc.regions["M1"].is_moving and np.allclose(sc.regions["M1"].velocity, [0.2, -0.1])
    assert np.allclose(sc.regions["Truck"].velocity, [0.0, 0.3])
    assert sc.spec_parts["avoid"] == "G !(M1 | Truck)"
    assert sc.regions["M1"].polygon.hausdorff_distance(Polygon([(2, 6), (3, 6), (3, 7), (2, 7)])) < 1e-6
    for bad in ("T1", "O2", "RALLY", "HOME"):
        with pytest.raises(MissionSpecError, match="reserved"):
            mission_to_scenario([wp(0, 3, 3)], [], [], HOME, None, [MovingObstacle(tuple(pts), (0.0, 0.1), bad)])
    with pytest.raises(MissionSpecError, match="velocity"):
        MovingObstacle.from_mapping({"polygon": [list(p) for p in pts], "velocity": [1.0]})
    with pytest.raises(MissionSpecError, match="at least 3"):
        MovingObstacle.from_mapping({"polygon": [list(p) for p in pts[:2]]})


def test_settings_from_config():
    settings, obstacles = parse_mission_config({
        "server": {"vehicle": "udpout:127.0.0.1:14560"},
        "mission_spec": {"ordered": True, "vehicle": "double_integrator", "default_radius": 2.0,
                         "moving_obstacles": [{"name": "M1", "polygon": [[47.3978, 8.5456], [47.3978, 8.5457],
                                                                        [47.3979, 8.5457]], "velocity": [-0.5, 0]}]},
    })
    assert settings.ordered and settings.vehicle == "double_integrator" and settings.default_radius == 2.0
    assert obstacles[0].name == "M1" and obstacles[0].velocity == (-0.5, 0.0)
    assert parse_mission_config({"server": {}}) == (MissionSpecSettings(), ())
    with pytest.raises(MissionSpecError, match="unknown setting.*radius"):
        parse_mission_config({"mission_spec": {"radius": 1.0}})
    with pytest.raises(MissionSpecError, match="vehicle"):
        MissionSpecSettings(vehicle="boat")
    with pytest.raises(MissionSpecError, match="dt"):
        MissionSpecSettings(dt=0)


def test_vehicle_choice_and_initial_state():
    sc = simple(vehicle="double_integrator", altitude=2.0)
    assert sc.vehicle.name == "double_integrator" and sc.vehicle.n_states == 4
    sc = simple(vehicle="car")  # a ground robot drives what it plans: the exact unicycle
    assert sc.vehicle.name == "unicycle"
    sc = simple(vehicle="car_linearized")  # the seed paper's model, by its name
    assert sc.vehicle.name == "car"
    sc = simple(vehicle="unicycle")
    assert sc.vehicle.name == "unicycle" and sc.vehicle.lattice_headings == 16
    sc = simple(altitude=2.0)
    assert sc.initial_state[list(sc.vehicle.state_names).index("z")] == 2.0
    sc = mission_to_scenario([wp(0, 3, 3)], polygon(0, 5001, SQUARE), [], HOME, None,
                             initial_state={"x": 1.0, "y": 2.0, "vx": 0.5})
    assert np.allclose(sc.initial_position, [1.0, 2.0]) and sc.initial_state[3] == 0.5
    with pytest.raises(MissionSpecError, match="unknown state"):
        mission_to_scenario([wp(0, 3, 3)], [], [], HOME, None, initial_state={"w": 1.0})


def test_horizon_estimate_and_setting():
    assert estimate_horizon((0, 0), [((3, 4), 2.0)], (0, 0), 1.0, 0.5, ordered=False) == math.ceil((10 + 2.5 + 2) / 0.5)
    # unordered chooses the better order, ordered keeps it
    tasks = [((10, 0), 0.0), ((1, 0), 0.0)]
    assert estimate_horizon((0, 0), tasks, None, 1.0, 1.0, ordered=True) == math.ceil(10 + 9 + 2 + 2)
    assert estimate_horizon((0, 0), tasks, None, 1.0, 1.0, ordered=False) == math.ceil(10 + 2 + 2)
    assert simple(horizon=17).horizon == 17
    assert simple().horizon > 10


def test_regular_polygon_inscribed_and_circumscribed():
    inner = Polygon(regular_polygon((1.0, 2.0), 1.0, 8))
    outer = Polygon(regular_polygon((1.0, 2.0), 1.0, 8, circumscribe=True))
    disc = Point(1.0, 2.0).buffer(1.0, quad_segs=256)
    assert disc.buffer(1e-9).contains(inner) and outer.buffer(1e-9).contains(disc)
    assert shapely.is_ccw(inner.exterior)


# ----------------------------------------------------------------------------- bad missions


@pytest.mark.parametrize("make, match", [
    (lambda: simple(mission=[wp(0, 3, 3, hold=0.0)], waypoints_as_tasks=False), r"no survey task"),
    (lambda: simple(fence=[MissionItem(i, 5, 5001, param1=2.0, x=at(i, i)[0], y=at(i, 0)[1], mission_type=1)
                           for i in range(2)]), r"^fence item 0: .*at least 3 vertices"),
    (lambda: simple(fence=polygon(0, 5001, SQUARE)[:3] + polygon(3, 5002, [(4, 0), (5, 0), (5, 2)])),
     r"^fence item 3: does not continue the fence polygon"),
    (lambda: simple(mission=[wp(0, 3, 3), wp(1, 12, 3)]), r"^mission item 1: .*outside the inclusion fence"),
    (lambda: simple(mission=[wp(0, 4.5, 1.0, radius=0.2), wp(1, 6, 6)]), r"^mission item 0: .*inside obstacle O1"),
    (lambda: simple(mission=[wp(0, 3, 3), MissionItem(1, 6, 17, x=at(5, 5)[0], y=at(5, 5)[1])]),
     r"^mission item 1: NAV_LOITER_UNLIM \(17\)"),
    (lambda: simple(mission=[wp(0, 3, 3), wp(1, 5, 5, frame=1)]), r"^mission item 1: frame 1 is not a global frame"),
    (lambda: simple(mission=[wp(0, 3, 3), MissionItem(1, 6, 16, param1=1.0)]), r"^mission item 1: .* km from home"),
    (lambda: simple(fence=polygon(0, 5001, [(0, 0), (8, 0), (8, 8), (4, 2), (0, 8)])),
     r"^fence item 0: the inclusion polygon .* not convex"),
    (lambda: simple(fence=polygon(0, 5001, SQUARE) + polygon(4, 5001, SQUARE, group=1.0)),
     r"^fence item 4: inclusion fences of several inclusion groups"),
    (lambda: simple(fence=polygon(0, 5002, [(0, 0), (2, 2), (2, 0), (0, 2)])), r"^fence item 0: .*self-intersecting"),
    (lambda: simple(fence=polygon(0, 5001, SQUARE)
                    + polygon(4, 5002, [(-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5)])),
     r"start position .* inside obstacle O1"),
    (lambda: simple(rally=[rally(0, 20.0, 0.0)]), r"^rally item 0: rally point RALLY .* outside"),
    (lambda: simple(fence=polygon(0, 5001, SQUARE) + [MissionItem(4, 5, 16, mission_type=1)]),
     r"^fence item 4: NAV_WAYPOINT \(16\) is not a fence item"),
    (lambda: simple(mission=[wp(0, 3, 3, hold=float("nan"))]), r"^mission item 0: .*param 1"),
])
def test_bad_missions_name_the_item(make, match):
    with pytest.raises(MissionSpecError, match=match) as info:
        make()
    if match.startswith("^"):
        assert info.value.seq is not None


def test_task_region_fully_covered_by_obstacles():
    fence = polygon(0, 5001, SQUARE) + polygon(4, 5002, [(2, 2), (4, 2), (4, 4), (2, 4)])
    with pytest.raises(MissionSpecError, match=r"mission item 0: .*inside obstacle O1"):
        mission_to_scenario([wp(0, 3, 3)], fence, [], HOME, None)
    fence = polygon(0, 5001, SQUARE) + polygon(4, 5002, [(2, 2), (3, 2), (3, 4), (2, 4)]) \
        + polygon(8, 5002, [(3, 2), (4, 2), (4, 4), (3, 4)])
    with pytest.raises(MissionSpecError, match=r"mission item 0: .*no free area"):
        mission_to_scenario([wp(0, 3, 3.5, radius=0.5), wp(1, 6, 6)], fence, [], HOME, None)


def test_a_flight_margin_that_leaves_no_point_of_a_region_is_refused_at_once_with_the_fix():
    """Issue 18: a margin close to the task radius timed out (27 s, then a proof of
    infeasibility) instead of saying why. Now the planner's margins refuse it at once, naming
    the region, how deep it is and what to change."""
    from mission_server.flight.margins import inner_radius, with_margin
    from mission_server.missions.survey_generator import HOME, generate_survey

    mission, fence, rally = generate_survey(5, 30.0, seed=3)
    sc = mission_to_scenario(mission, fence, rally, HOME)
    depth = inner_radius(sc.regions["T1"])
    assert 0.6 < depth < 0.75  # the 0.75 m disc as the encoder's polygon
    with pytest.raises(ValueError, match=r"task T1 \(mission item 1\) is at most 0\.\d\d m deep.*margin below"):
        with_margin(sc, 0.8)
    with pytest.raises(ValueError, match=r"end region RALLY is at most 0\.4\d m deep.*home_radius"):
        with_margin(sc, 0.6)
    plan, check = with_margin(sc, 0.3)
    assert plan.workspace.polygon.area < sc.workspace.polygon.area


def test_a_mission_longer_than_the_largest_horizon_is_planned_at_a_longer_step():
    """50 areas over 2 km at the shipped quadrotor's 2 m/s is 20 000 steps of 0.5 s. With
    mission_spec.auto_dt (the default) it is planned at the first longer step that brings it
    under AUTO_HORIZON steps, and a note says so; without, it is refused before any scenario is
    built, with the flight time and the two settings that fix it."""
    from mission_server.missions.spec_settings import AUTO_HORIZON, AUTO_STEPS, MissionSpecError
    from mission_server.missions.survey_generator import HOME, generate_survey
    from mission_server.missions.translation import STEP_NOTE

    mission, fence, rally = generate_survey(50, 2000.0, zones=6, seed=4)
    sc = mission_to_scenario(mission, fence, rally, HOME)
    assert sc.dt in AUTO_STEPS and sc.horizon <= AUTO_HORIZON
    assert all(sc.horizon * sc.dt / dt > AUTO_HORIZON for dt in AUTO_STEPS if dt < sc.dt)  # the first that fits
    (note,) = [n for n in sc.notes if n.startswith(STEP_NOTE)]
    assert f"steps of {sc.dt:g} s ({sc.horizon} steps), not mission_spec.dt = 0.5 s" in note
    assert "auto_dt: false" in note
    with pytest.raises(MissionSpecError, match=r"about \d+ s of flight .* more than the largest horizon, 10000 "
                                                r"steps.*vehicle_config.*mission_spec\.dt, e\.g\. \d"):
        mission_to_scenario(mission, fence, rally, HOME, MissionSpecSettings(auto_dt=False))
    fast = MissionSpecSettings(vehicle_config={"bounds": {"velocity": 8.0}}, dt=1.0)
    quick = mission_to_scenario(mission, fence, rally, HOME, fast)
    assert quick.horizon <= 10000 and quick.dt == 1.0
    assert not any(n.startswith(STEP_NOTE) for n in quick.notes)  # short enough: the step as given


def test_the_manager_plans_a_long_mission_and_checks_it_at_one_step():
    """A mission that fits the largest horizon at the full speed but not at the manager's derated
    speed: the planning scenario chooses the longer step, and the truth it is checked against is
    translated at the same step, with the note."""
    from mission_server.flight.mission_planner import truth_and_planning
    from mission_server.missions.survey_generator import HOME, generate_survey
    from mission_server.missions.translation import STEP_NOTE

    mission, fence, rally = generate_survey(15, 1500.0, zones=3, seed=1)  # 8912 steps of 0.5 s
    full = mission_to_scenario(mission, fence, rally, HOME)
    assert full.dt == 0.5 and full.horizon > 0.75 * 10000, "precondition: fits only at the full speed"
    truth, planning = truth_and_planning((mission, fence, rally), HOME, MissionSpecSettings(), 0.75, (), (0.0, 0.0))
    assert truth.dt == planning.dt > 0.5
    assert truth.horizon < planning.horizon
    assert any(n.startswith(STEP_NOTE) for n in truth.notes)
