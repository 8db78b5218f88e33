"""Plans as QGroundControl 4.x for PX4 uploads them: a survey with camera, gimbal and DO items,
a fence with its breach return point, waypoints without hold time (QGC's default).

On the protocol state machine and the translation directly (no sockets): the uploads are
ACCEPTED and download back unchanged, the translation reports the items it keeps without
acting on them, zero-hold waypoints become pass-through points visited in mission order, and
such a plan gets a verified plan; camera items with parameters the MAVLink spec rules out
are still refused with the right MAV_MISSION_* code.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from pymavlink import mavutil

from mission_server.commands import cli
from mission_server.mavlink.protocol import MissionProtocol
from mission_server.missions.files import load_mission_file
from mission_server.missions.geodesy import LocalFrame
from mission_server.missions.items import KEPT_COMMANDS, MissionItem, MissionResult, MissionType, plan_crc32
from mission_server.missions.mission_file import FLOAT_TO_INT_FRAME
from mission_server.missions.plan_file import plan_from_json, plan_json, save_plan_file
from mission_server.missions.spec_settings import MissionSpecSettings
from mission_server.missions.translation import mission_to_scenario
from tests.test_mission_protocol import Gcs, ack_of, assert_same_plan, download, upload

M = mavutil.mavlink
NAN = math.nan
INT32_MIN = -(2**31)  # what QGC's C++ cast of a NaN param 5/6 gives on x86 (MAV_FRAME_MISSION items)
HOME = (47.397742, 8.545594, 488.0)
FRAME = LocalFrame(*HOME)
MISSION, FENCE, RALLY = MissionType.MISSION, MissionType.FENCE, MissionType.RALLY
PASS_POINTS = [(3.0, 0.0), (3.0, 3.0), (0.0, 3.0), (-2.0, 1.0)]


def at(x: float, y: float) -> tuple[int, int]:
    """degE7 (lat, lon) of the point x m east, y m north of home."""
    lat, lon, _ = FRAME.to_global(x, y)
    return int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7))


def nav(seq: int, command: int, x: float, y: float, p1: float = 0.0, p2: float = 0.0, p3: float = 0.0,
        p4: float = NAN, z: float = 1.0, frame: int = M.MAV_FRAME_GLOBAL_RELATIVE_ALT) -> MissionItem:
    la, lo = at(x, y)
    return MissionItem(seq, frame, command, int(seq == 0), 1, p1, p2, p3, p4, la, lo, z, MISSION)


def do(seq: int, command: int, p1: float = 0.0, p2: float = 0.0, p3: float = 0.0, p4: float = 0.0,
       x: int = 0, y: int = 0, z: float = 0.0) -> MissionItem:
    return MissionItem(seq, M.MAV_FRAME_MISSION, command, int(seq == 0), 1, p1, p2, p3, p4, x, y, z, MISSION)


def survey_mission() -> list[MissionItem]:
    """Take-off, mission settings (speed, camera mode, gimbal), a survey (entry waypoint and
    distance trigger, transect waypoints with a photo, exit waypoint and trigger stop), ROI,
    yaw, video, gimbal, land start, RTL: the items QGC's Plan view writes for PX4, every
    waypoint with QGC's defaults (hold 0, acceptance radius 0, yaw NaN)."""
    wp = M.MAV_CMD_NAV_WAYPOINT
    return [
        nav(0, M.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0),
        do(1, M.MAV_CMD_DO_CHANGE_SPEED, 1.0, 2.0, -1.0, 0.0),
        do(2, M.MAV_CMD_SET_CAMERA_MODE, 0.0, M.CAMERA_MODE_IMAGE, NAN, NAN, INT32_MIN, INT32_MIN, NAN),
        do(3, M.MAV_CMD_DO_MOUNT_CONTROL, -90.0, 0.0, 0.0, 0.0, 0, 0, M.MAV_MOUNT_MODE_MAVLINK_TARGETING),
        nav(4, wp, *PASS_POINTS[0]),
        do(5, M.MAV_CMD_DO_SET_CAM_TRIGG_DIST, 2.0, 0.0, 1.0, 0.0),
        nav(6, wp, *PASS_POINTS[1]),
        do(7, M.MAV_CMD_IMAGE_START_CAPTURE, 0.0, 0.0, 1.0, NAN, INT32_MIN, INT32_MIN, NAN),
        nav(8, wp, *PASS_POINTS[2]),
        do(9, M.MAV_CMD_DO_SET_CAM_TRIGG_DIST, 0.0, 0.0, 0.0, 0.0),
        do(10, M.MAV_CMD_IMAGE_STOP_CAPTURE, 0.0, NAN, NAN, NAN, INT32_MIN, INT32_MIN, NAN),
        nav(11, M.MAV_CMD_DO_SET_ROI_LOCATION, 1.0, 1.0, p4=0.0, z=0.0),
        do(12, M.MAV_CMD_CONDITION_YAW, 90.0, 0.0, 0.0, 0.0),
        do(13, M.MAV_CMD_DO_SET_ROI_NONE),
        nav(14, wp, *PASS_POINTS[3]),
        do(15, M.MAV_CMD_VIDEO_START_CAPTURE, 0.0, 0.25, NAN, NAN, INT32_MIN, INT32_MIN, NAN),
        do(16, M.MAV_CMD_VIDEO_STOP_CAPTURE, 0.0, NAN, NAN, NAN, INT32_MIN, INT32_MIN, NAN),
        do(17, M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -45.0, 0.0, NAN, NAN, 12, 0, 0.0),
        do(18, M.MAV_CMD_DO_LAND_START),
        do(19, M.MAV_CMD_NAV_RETURN_TO_LAUNCH),
    ]


KEPT_SEQS = (1, 2, 3, 5, 7, 9, 10, 11, 12, 13, 15, 16, 17, 18)


def survey_fence() -> list[MissionItem]:
    """QGC's fence upload: the breach return point, an inclusion polygon (frame GLOBAL, as QGC
    sends it), an exclusion circle."""
    la, lo = at(0.0, -1.0)
    items = [MissionItem(0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_CMD_NAV_FENCE_RETURN_POINT, 0, 1,
                         0.0, 0.0, 0.0, 0.0, la, lo, 1.0, FENCE)]
    for k, p in enumerate([(-4.0, -3.0), (6.0, -3.0), (6.0, 6.0), (-4.0, 6.0)], start=1):
        la, lo = at(*p)
        items.append(MissionItem(k, M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 0, 1,
                                 4.0, 0.0, 0.0, 0.0, la, lo, 0.0, FENCE))
    la, lo = at(1.5, 1.5)
    items.append(MissionItem(5, M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, 0, 1,
                             0.5, 0.0, 0.0, 0.0, la, lo, 0.0, FENCE))
    return items


def survey_rally() -> list[MissionItem]:
    la, lo = at(0.0, -1.0)
    return [MissionItem(0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_CMD_NAV_RALLY_POINT, 0, 1,
                        0.0, 0.0, 0.0, 0.0, la, lo, 1.0, RALLY)]


def uploaded_survey() -> MissionProtocol:
    proto, gcs = MissionProtocol(), Gcs()
    for mt, items in ((MISSION, survey_mission()), (FENCE, survey_fence()), (RALLY, survey_rally())):
        result, opaque = ack_of(upload(proto, gcs, items, mt))
        assert result == MissionResult.ACCEPTED, (mt, result)
        assert opaque == plan_crc32(items) == proto.opaque_id(mt) != 0
    return proto


# ----------------------------------------------------------------------------- protocol


def test_qgc_survey_upload_is_accepted_and_downloads_unchanged():
    proto = uploaded_survey()
    gcs = Gcs()
    for mt, items in ((MISSION, survey_mission()), (FENCE, survey_fence()), (RALLY, survey_rally())):
        assert_same_plan(proto.plan(mt), items)  # stored as uploaded, NaN and INT32_MIN included
        got, count_id = download(proto, gcs, mt)
        assert_same_plan(got, items)
        assert count_id == plan_crc32(items)
    assert {it.command for it in survey_mission()} - {M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_WAYPOINT,
                                                       M.MAV_CMD_NAV_RETURN_TO_LAUNCH} <= KEPT_COMMANDS


def _refused(bad: MissionItem, mission_type: int = MISSION) -> MissionResult:
    """Upload [a valid first item, ``bad``]; the result of the ACK, with the previous plan intact."""
    proto, gcs = MissionProtocol(), Gcs()
    if mission_type == MISSION:
        first = nav(0, M.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0)
    else:
        first = survey_fence()[0]
    assert ack_of(upload(proto, gcs, [first], mission_type))[0] == MissionResult.ACCEPTED
    result = ack_of(upload(proto, gcs, [first, bad], mission_type))[0]
    assert_same_plan(proto.plan(mission_type), [first])
    return result


R = MissionResult


@pytest.mark.parametrize("bad, want", [
    (do(1, M.MAV_CMD_DO_SET_CAM_TRIGG_DIST, -1.0), R.INVALID_PARAM1),           # distance >= 0
    (do(1, M.MAV_CMD_DO_SET_CAM_TRIGG_DIST, NAN), R.INVALID_PARAM1),            # not a reserved param
    (do(1, M.MAV_CMD_DO_SET_CAM_TRIGG_DIST, math.inf), R.INVALID_PARAM1),
    (do(1, M.MAV_CMD_DO_SET_CAM_TRIGG_DIST, 2.0, 0.5), R.INVALID_PARAM2),       # shutter: integer ms
    (do(1, M.MAV_CMD_DO_SET_CAM_TRIGG_DIST, 2.0, 0.0, 2.0), R.INVALID_PARAM3),  # trigger once: MAV_BOOL
    (do(1, M.MAV_CMD_DO_SET_CAM_TRIGG_DIST, 2.0, 0.0, 1.0, 300.0), R.INVALID_PARAM4),  # camera id 0..255
    (do(1, M.MAV_CMD_IMAGE_START_CAPTURE, 0.0, -1.0, 0.0), R.INVALID_PARAM2),   # interval >= 0
    (do(1, M.MAV_CMD_IMAGE_START_CAPTURE, 0.0, 0.0, 1.5), R.INVALID_PARAM3),    # total images: integer
    (do(1, M.MAV_CMD_IMAGE_STOP_CAPTURE, -1.0), R.INVALID_PARAM1),              # camera id
    (do(1, M.MAV_CMD_SET_CAMERA_MODE, 0.0, 7.0), R.INVALID_PARAM2),             # CAMERA_MODE enum
    (do(1, M.MAV_CMD_CONDITION_YAW, 400.0), R.INVALID_PARAM1),                  # angle 0..360
    (do(1, M.MAV_CMD_CONDITION_YAW, 90.0, 0.0, 2.0), R.INVALID_PARAM3),         # direction -1, 0, 1
    (do(1, M.MAV_CMD_DO_MOUNT_CONTROL, 0.0, 0.0, 0.0, 0.0, 0, 0, 9.0), R.INVALID_PARAM7),  # MAV_MOUNT_MODE
    (do(1, M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, 200.0), R.INVALID_PARAM1),     # pitch -180..180
    (do(1, M.MAV_CMD_VIDEO_START_CAPTURE, 0.0, -1.0), R.INVALID_PARAM2),        # frequency >= 0
    (nav(1, M.MAV_CMD_DO_SET_ROI_LOCATION, 1.0, 1.0, p4=0.0, frame=M.MAV_FRAME_LOCAL_NED), R.UNSUPPORTED_FRAME),
    (MissionItem(1, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_DO_SET_ROI_LOCATION, x=900_000_001, y=0), R.INVALID_PARAM5_X),
    (do(1, M.MAV_CMD_DO_JUMP, 0.0, 2.0), R.UNSUPPORTED),                        # loops: no translation
    (nav(1, M.MAV_CMD_CONDITION_GATE, 1.0, 1.0, p4=0.0), R.UNSUPPORTED),        # a path command
    (nav(1, M.MAV_CMD_NAV_FENCE_RETURN_POINT, 1.0, 1.0, p4=0.0), R.UNSUPPORTED),  # a fence item
], ids=lambda v: v.name if isinstance(v, MissionResult) else None)
def test_kept_items_with_invalid_params_are_still_refused(bad, want):
    assert _refused(bad) == want


def test_fence_return_point_checks():
    ret = survey_fence()[0]
    assert _refused(MissionItem(1, M.MAV_FRAME_MISSION, ret.command, x=ret.x, y=ret.y, mission_type=FENCE),
                    FENCE) == R.UNSUPPORTED_FRAME
    assert _refused(MissionItem(1, ret.frame, ret.command, x=ret.x, y=1_800_000_001, mission_type=FENCE),
                    FENCE) == R.INVALID_PARAM6_Y
    # reserved params may be NaN
    nan_ret = MissionItem(1, ret.frame, ret.command, 0, 1, NAN, NAN, NAN, NAN, ret.x, ret.y, 1.0, FENCE)
    proto, gcs = MissionProtocol(), Gcs()
    assert ack_of(upload(proto, gcs, [survey_fence()[1].with_seq(0), nan_ret], FENCE))[0] == R.INVALID_PARAM1
    assert ack_of(upload(proto, gcs, [nan_ret.with_seq(0)] + survey_fence()[1:5], FENCE))[0] == R.ACCEPTED


# ----------------------------------------------------------------------------- translation


def _scenario(proto: MissionProtocol, **settings):
    s = MissionSpecSettings(vehicle="double_integrator", **settings)
    return mission_to_scenario(proto.plan(MISSION), proto.plan(FENCE), proto.plan(RALLY), HOME, s)


def test_translation_reports_the_kept_items_and_visits_the_waypoints_in_order():
    sc = _scenario(uploaded_survey())
    mission = survey_mission()
    assert sc.kept_items == tuple((int(MISSION), q, mission[q].command) for q in KEPT_SEQS) + (
        (int(FENCE), 0, M.MAV_CMD_NAV_FENCE_RETURN_POINT),)
    assert "mission item 7 IMAGE_START_CAPTURE: kept, not acted on (no effect on the path)" in sc.notes
    assert any(n.startswith("fence item 0 NAV_FENCE_RETURN_POINT: kept, not acted on") for n in sc.notes)
    assert dict(sc.task_items) == {"T1": 4, "T2": 6, "T3": 8, "T4": 14}
    assert sc.pass_through == ("T1", "T2", "T3", "T4")
    assert dict(sc.task_dwell) == {f"T{k}": 0.0 for k in range(1, 5)}
    assert sc.spec_parts["tasks"] == "F T1 & F T2 & F T3 & F T4"
    assert sc.spec_parts["path"] == "(!T2 U T1) & (!T3 U T2) & (!T4 U T3)"
    assert sc.spec_text == "F T1 & F T2 & F T3 & F T4 & G !O1 & F G RALLY & (!T2 U T1) & (!T3 U T2) & (!T4 U T3)"
    assert sc.obstacle_items == {"O1": (5,)} and sc.workspace_items == (1, 2, 3, 4)
    # QGC's acceptance radius 0: the default radius; every region vertex within it of the point
    for name, p in zip(sc.task_items, PASS_POINTS, strict=True):
        xy = np.asarray(sc.regions[name].polygon.exterior.coords)
        centre = np.array(FRAME.to_local(*(c * 1e-7 for c in at(*p))))
        assert np.max(np.hypot(*(xy - centre).T)) == pytest.approx(1.0, abs=1e-6)


def test_pass_through_order_relative_to_hold_tasks():
    hold = M.MAV_CMD_NAV_WAYPOINT
    mission = [nav(0, hold, 3.0, 0.0, p1=2.0), nav(1, hold, 3.0, 3.0), nav(2, hold, 0.0, 3.0, p1=1.0),
               nav(3, M.MAV_CMD_NAV_LOITER_TIME, -2.0, 1.0, p1=1.0, p3=0.5, p4=NAN)]
    s = MissionSpecSettings(vehicle="double_integrator")
    sc = mission_to_scenario(mission, (), (), HOME, s)
    assert sc.pass_through == ("T2",)
    assert sc.spec_parts["path"] == "(!T2 U T1) & (!T3 U T2)"  # T3 -> T4: two hold tasks, unordered
    assert sc.spec_text.endswith("& F G HOME & (!T2 U T1) & (!T3 U T2)")
    ordered = mission_to_scenario(mission, (), (), HOME, MissionSpecSettings(vehicle="double_integrator",
                                                                             ordered=True))
    assert ordered.spec_text.endswith("& (!T2 U T1) & (!T3 U T2) & (!T4 U T3)")
    ignored = mission_to_scenario(mission, (), (), HOME, MissionSpecSettings(vehicle="double_integrator",
                                                                             waypoints_as_tasks=False))
    assert dict(ignored.task_items) == {"T1": 0, "T2": 2, "T3": 3} and ignored.spec_parts["path"] == "true"


def test_a_clause_that_the_start_breaks_is_left_out_with_a_note():
    wp = M.MAV_CMD_NAV_WAYPOINT
    mission = [nav(0, wp, 3.0, 0.0), nav(1, wp, 3.0, 3.0), nav(2, wp, 0.2, 0.1)]  # the last one at home
    sc = mission_to_scenario(mission, (), (), HOME, MissionSpecSettings(vehicle="double_integrator"))
    assert sc.spec_parts["path"] == "(!T2 U T1)"
    assert any("the start lies in T3" in n and "(!T3 U T2)" in n for n in sc.notes)


def test_default_zero_hold_plan_gets_a_verified_plan(tmp_path, capsys):
    """The survey as a .plan (camera items, return point and all), planned by plan-mission:
    verified (the spec, with its order clauses, holds) and the waypoints reached in order."""
    proto = uploaded_survey()
    path = save_plan_file(tmp_path / "survey.plan", proto.plan(MISSION), proto.plan(FENCE), proto.plan(RALLY), HOME)
    loaded = load_mission_file(path)  # files keep *_INT frames and current = 0
    assert_same_plan(loaded.mission, [replace(it, frame=FLOAT_TO_INT_FRAME.get(it.frame, it.frame), current=0)
                                      for it in survey_mission()])
    assert [it.command for it in loaded.fence] == [it.command for it in survey_fence()[1:]] + [
        M.MAV_CMD_NAV_FENCE_RETURN_POINT]  # polygons, circles, then the return point
    out = tmp_path / "plan.json"
    code = cli.main(["plan-mission", str(path), "--bare", "--first-plan", "--vehicle", "double_integrator",
                     "--time-limit", "30", "--out", str(out), "--quiet"])
    printed = capsys.readouterr()
    assert code == 0, printed
    data = json.loads(out.read_text())
    assert data["verified"] is True, data.get("verification")
    xy = _positions(data)
    first = []
    for p in PASS_POINTS:
        centre = np.array(FRAME.to_local(*(c * 1e-7 for c in at(*p))))
        inside = np.flatnonzero(np.hypot(*(xy - centre).T) <= 1.0 + 1e-6)
        assert inside.size, p
        first.append(int(inside[0]))
    assert first == sorted(first), first


def _positions(data: dict) -> np.ndarray:
    """The (N + 1, 2) planned positions (local x east, y north) of a plan-mission JSON file."""
    for key in ("positions", "trajectory", "states"):
        if key in data:
            arr = np.asarray(data[key], dtype=float)
            if key == "states":
                names = data.get("state_names", ["x", "y"])
                return arr[:, [names.index("x"), names.index("y")]]
            return arr[:, :2]
    raise AssertionError(f"no trajectory in the plan file (keys: {sorted(data)})")


# ----------------------------------------------------------------------------- .plan files


def test_plan_file_breach_return_and_stored_survey_items():
    data = plan_json(survey_mission(), survey_fence(), survey_rally(), HOME)
    assert data["geoFence"]["breachReturn"] == pytest.approx([at(0.0, -1.0)[0] / 1e7, at(0.0, -1.0)[1] / 1e7, 1.0])
    back = plan_from_json(json.loads(json.dumps(data)))
    ret = back.fence[-1]
    assert (ret.command, ret.x, ret.y, ret.z) == (M.MAV_CMD_NAV_FENCE_RETURN_POINT, *at(0.0, -1.0), 1.0)
    # a survey ComplexItem: the items QGC stored with it (what it uploads) replace it
    simple = data["mission"]["items"]
    data["mission"]["items"] = [simple[0], {"type": "ComplexItem", "complexItemType": "survey",
                                            "TransectStyleComplexItem": {"Items": simple[1:-1]}}, simple[-1]]
    expanded = plan_from_json(json.loads(json.dumps(data)))
    assert_same_plan(expanded.mission, back.mission)
