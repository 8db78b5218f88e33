"""The mission protocol state machine and item validation, with a fake clock (no sockets)."""

from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mission_server.mavlink.links import extension_fields, mavlink
from mission_server.mavlink.protocol import (
    MAX_RETRIES,
    RETRY_INTERVAL_S,
    MissionProtocol,
    PlanRejected,
)
from mission_server.missions.items import (
    ItemError,
    MissionItem,
    MissionResult,
    MissionType,
    plan_crc32,
    validate_item,
    validate_plan,
)

NAN = float("nan")
LAT, LON = 473977420, 85455940
MISSION, FENCE, RALLY = 0, 1, 2


class Gcs:
    """A ground station (system, component) that builds real MAVLink frames: every message
    is packed and parsed back, so headers and field types are those of the wire."""

    def __init__(self, sysid: int = 255, compid: int = 190) -> None:
        self.enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.dec = mavlink.MAVLink(None)
        self.dec.robust_parsing = True
        self.id = (sysid, compid)

    def wire(self, msg):
        buf = msg.pack(self.enc)
        self.enc.seq = (self.enc.seq + 1) % 256
        out = self.dec.parse_char(buf)
        assert out is not None and out.get_type() == msg.get_type()
        return out

    def count(self, n, mission_type=MISSION, target=(1, 1)):
        return self.wire(mavlink.MAVLink_mission_count_message(*target, n, mission_type))

    def item(self, item: MissionItem, target=(1, 1), mission_type=None):
        return self.wire(mavlink.MAVLink_mission_item_int_message(
            *target, item.seq, item.frame, item.command, item.current, item.autocontinue,
            item.param1, item.param2, item.param3, item.param4, item.x, item.y, item.z,
            item.mission_type if mission_type is None else mission_type))

    def request_list(self, mission_type=MISSION):
        return self.wire(mavlink.MAVLink_mission_request_list_message(1, 1, mission_type))

    def request_int(self, seq, mission_type=MISSION):
        return self.wire(mavlink.MAVLink_mission_request_int_message(1, 1, seq, mission_type))

    def request(self, seq, mission_type=MISSION):
        return self.wire(mavlink.MAVLink_mission_request_message(1, 1, seq, mission_type))

    def ack(self, result=0, mission_type=MISSION):
        return self.wire(mavlink.MAVLink_mission_ack_message(1, 1, result, mission_type))

    def clear(self, mission_type=MISSION):
        return self.wire(mavlink.MAVLink_mission_clear_all_message(1, 1, mission_type))

    def set_current(self, seq):
        return self.wire(mavlink.MAVLink_mission_set_current_message(1, 1, seq))


def wp(seq, **kw) -> MissionItem:
    base = dict(seq=seq, frame=6, command=16, current=int(seq == 0), autocontinue=1,
                param1=0.0, param2=2.0, param3=0.0, param4=NAN, x=LAT + 1000 * seq, y=LON,
                z=10.0, mission_type=MISSION)
    base.update(kw)
    return MissionItem(**base)


def vertex(seq, n=4, cmd=5001, **kw) -> MissionItem:
    corners = [(0, 0), (1, 0), (1, 1), (0, 1), (0, 2), (2, 2)]
    dx, dy = corners[seq % len(corners)]
    base = dict(seq=seq, frame=5, command=cmd, current=int(seq == 0), autocontinue=0,
                param1=float(n), param2=0.0, param3=0.0, param4=0.0, x=LAT + 10000 * dx,
                y=LON + 10000 * dy, z=0.0, mission_type=FENCE)
    base.update(kw)
    return MissionItem(**base)


MISSION_PLAN = [
    wp(0, command=22, param2=0.0, z=10.0),                          # takeoff
    wp(1),                                                          # waypoint, yaw NaN
    MissionItem(2, 2, 178, 0, 1, 1.0, 5.0, -1.0, 0.0, 0, 0, 0.0, MISSION),  # change speed
    wp(3, command=19, param1=5.0, param2=0.0, param3=3.0),          # loiter 5 s
    MissionItem(4, 2, 20, 0, 1, 0.0, 0.0, 0.0, 0.0, 0, 0, 0.0, MISSION),    # RTL
]


def kinds(out):
    return [m.get_type() for m in out]


def only(out, kind):
    found = [m for m in out if m.get_type() == kind]
    assert len(found) == 1, kinds(out)
    return found[0]


def upload(proto, gcs, items, mission_type=MISSION, now=0.0):
    """A complete, well-behaved upload; returns the final replies."""
    out = proto.handle(gcs.count(len(items), mission_type), now)
    for it in items:
        if "MISSION_ACK" in kinds(out):  # refused before the end
            return out
        req = only(out, "MISSION_REQUEST_INT")
        assert (req.seq, req.mission_type) == (it.seq, mission_type)
        assert (req.target_system, req.target_component) == gcs.id
        out = proto.handle(gcs.item(it), now)
    return out


def download(proto, gcs, mission_type=MISSION, now=0.0):
    out = proto.handle(gcs.request_list(mission_type), now)
    count = only(out, "MISSION_COUNT")
    items = []
    for seq in range(count.count):
        got = only(proto.handle(gcs.request_int(seq, mission_type), now), "MISSION_ITEM_INT")
        assert got.seq == seq
        items.append(MissionItem.from_mavlink(got))
    assert proto.handle(gcs.ack(0, mission_type), now) == []
    return items, extension_fields(count)["opaque_id"]


def same(a: MissionItem, b: MissionItem) -> bool:
    for name in MissionItem.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, float) and math.isnan(x):
            if not (isinstance(y, float) and math.isnan(y)):
                return False
        elif x != y:
            return False
    return True


def assert_same_plan(got, want):
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert same(g, w), (g, w)


def ack_of(out):
    ack = only(out, "MISSION_ACK")
    return MissionResult(ack.type), extension_fields(ack)["opaque_id"]


# --------------------------------------------------------------------------- upload/download


def test_upload_then_download_round_trip_with_opaque_ids():
    proto, gcs = MissionProtocol(), Gcs()
    result, opaque = ack_of(upload(proto, gcs, MISSION_PLAN))
    assert result == MissionResult.ACCEPTED
    assert opaque == plan_crc32(MISSION_PLAN) == proto.opaque_id(MISSION) != 0
    assert_same_plan(proto.plan(MISSION), MISSION_PLAN)
    items, count_id = download(proto, gcs)
    assert_same_plan(items, MISSION_PLAN)
    assert count_id == opaque
    cur = extension_fields(proto.mission_current_message())
    assert cur["mission_id"] == opaque and cur["fence_id"] == 0 and cur["total"] == 5
    assert cur["seq"] == 0 and cur["mission_state"] == 2  # NOT_STARTED


def test_three_plans_are_independent():
    proto, gcs = MissionProtocol(), Gcs()
    fence = [vertex(i) for i in range(4)] + [
        MissionItem(4, 5, 5004, 0, 0, 30.0, 0, 0, 0, LAT, LON, 0.0, FENCE)]
    rally = [MissionItem(0, 6, 5100, 1, 0, 0, 0, 0, 0, LAT, LON, 20.0, RALLY)]
    assert ack_of(upload(proto, gcs, MISSION_PLAN))[0] == MissionResult.ACCEPTED
    assert ack_of(upload(proto, gcs, fence, FENCE))[0] == MissionResult.ACCEPTED
    assert ack_of(upload(proto, gcs, rally, RALLY))[0] == MissionResult.ACCEPTED
    assert_same_plan(download(proto, gcs, FENCE)[0], fence)
    assert_same_plan(download(proto, gcs, RALLY)[0], rally)
    assert_same_plan(download(proto, gcs, MISSION)[0], MISSION_PLAN)
    cur = extension_fields(proto.mission_current_message())
    assert (cur["mission_id"], cur["fence_id"], cur["rally_points_id"]) == (
        plan_crc32(MISSION_PLAN), plan_crc32(fence), plan_crc32(rally))


def test_deprecated_mission_request_is_answered_with_item_int():
    proto, gcs = MissionProtocol(), Gcs()
    upload(proto, gcs, MISSION_PLAN)
    out = proto.handle(gcs.request(1), 0.0)
    assert kinds(out) == ["MISSION_ITEM_INT"]
    assert same(MissionItem.from_mavlink(out[0]), MISSION_PLAN[1])


def test_deprecated_float_mission_item_is_converted_to_dege7():
    proto, gcs = MissionProtocol(), Gcs()
    proto.handle(gcs.count(1), 0.0)
    msg = gcs.wire(mavlink.MAVLink_mission_item_message(
        1, 1, 0, 3, 16, 1, 1, 0.0, 0.0, 0.0, 0.0, 47.397742, 8.545594, 12.0, 0))
    assert ack_of(proto.handle(msg, 0.0))[0] == MissionResult.ACCEPTED
    item = proto.plan(MISSION)[0]
    # float32 degrees carry ~4e-6 deg at this latitude, hence the deprecation
    assert abs(item.x - 473977420) <= 50 and abs(item.y - 85455940) <= 50 and item.z == 12.0


def test_request_past_the_end_and_unknown_types():
    proto, gcs = MissionProtocol(), Gcs()
    upload(proto, gcs, MISSION_PLAN)
    assert ack_of(proto.handle(gcs.request_int(5), 0.0))[0] == MissionResult.INVALID_SEQUENCE
    assert ack_of(proto.handle(gcs.count(2, 7), 0.0))[0] == MissionResult.INVALID
    assert ack_of(proto.handle(gcs.request_list(9), 0.0))[0] == MissionResult.INVALID
    partial = gcs.wire(mavlink.MAVLink_mission_write_partial_list_message(1, 1, 0, 1, 0))
    assert ack_of(proto.handle(partial, 0.0))[0] == MissionResult.UNSUPPORTED
    assert ack_of(MissionProtocol(max_items=3).handle(gcs.count(4), 0.0))[0] == MissionResult.NO_SPACE


def test_messages_for_another_vehicle_are_ignored():
    proto, gcs = MissionProtocol(system_id=1), Gcs()
    assert proto.handle(gcs.count(2, target=(2, 1)), 0.0) == []
    assert proto.handle(gcs.count(2, target=(1, 100)), 0.0) == []
    assert not proto.upload_in_progress
    # broadcast component and MAV_COMP_ID_MISSIONPLANNER are accepted, like PX4
    assert kinds(proto.handle(gcs.count(1, target=(1, 0)), 0.0)) == ["MISSION_REQUEST_INT"]


def test_download_is_a_snapshot_and_current_flag_follows_current_seq():
    proto, a, b = MissionProtocol(), Gcs(250), Gcs(251)
    upload(proto, a, MISSION_PLAN)
    assert only(proto.handle(b.request_list(), 0.0), "MISSION_COUNT").count == 5
    upload(proto, a, MISSION_PLAN[:2])  # replaced while b downloads
    got = [MissionItem.from_mavlink(only(proto.handle(b.request_int(s), 0.0), "MISSION_ITEM_INT"))
           for s in range(5)]
    assert_same_plan(got, MISSION_PLAN)  # b still sees the plan it counted
    assert kinds(proto.request_set_current(1)) == ["MISSION_CURRENT"]
    items, _ = download(proto, a)
    assert [i.current for i in items] == [0, 1]


# --------------------------------------------------------------------------- sequence and timers


def test_wrong_seq_is_ignored_and_the_expected_item_re_requested():
    proto, gcs = MissionProtocol(), Gcs()
    proto.handle(gcs.count(3), 0.0)
    proto.handle(gcs.item(wp(0)), 0.0)
    out = proto.handle(gcs.item(wp(2)), 0.01)  # skipped item 1
    assert kinds(out) == ["MISSION_REQUEST_INT"] and out[0].seq == 1
    assert proto.handle(gcs.item(wp(0)), 0.02) == []  # stale duplicate: request already sent
    assert kinds(proto.handle(gcs.item(wp(1)), 0.03)) == ["MISSION_REQUEST_INT"]
    result, _ = ack_of(proto.handle(gcs.item(wp(2)), 0.04))
    assert result == MissionResult.ACCEPTED
    assert_same_plan(proto.plan(MISSION), [wp(0), wp(1), wp(2)])


def test_re_requests_every_250_ms_then_cancels_after_5_retries():
    proto, gcs = MissionProtocol(), Gcs()
    upload(proto, gcs, MISSION_PLAN)
    old_id = proto.opaque_id(MISSION)
    t = 10.0
    proto.handle(gcs.count(3), t)
    proto.handle(gcs.item(wp(0)), t)  # then silence
    assert proto.tick(t + RETRY_INTERVAL_S - 0.01) == []
    times = []
    now = t
    while now < t + 3.0:
        now = round(now + 0.01, 2)
        for m in proto.tick(now):
            if m.get_type() == "MISSION_REQUEST_INT":
                assert m.seq == 1
                times.append(now)
            elif m.get_type() == "MISSION_ACK":
                assert MissionResult(m.type) == MissionResult.OPERATION_CANCELLED
                assert (m.target_system, m.target_component) == gcs.id
                cancelled_at = now
    assert len(times) == MAX_RETRIES == 5
    assert times == pytest.approx([t + RETRY_INTERVAL_S * k for k in range(1, 6)], abs=0.011)
    assert cancelled_at == pytest.approx(t + 1.5, abs=0.011)
    assert not proto.upload_in_progress
    assert proto.opaque_id(MISSION) == old_id
    assert_same_plan(proto.plan(MISSION), MISSION_PLAN)
    # a new upload works afterwards
    assert ack_of(upload(proto, gcs, [wp(0)], now=20.0))[0] == MissionResult.ACCEPTED


def test_retries_restart_with_each_good_item():
    proto, gcs = MissionProtocol(), Gcs()
    proto.handle(gcs.count(3), 0.0)
    for k in range(1, 5):  # four re-requests of item 0
        assert kinds(proto.tick(0.25 * k)) == ["MISSION_REQUEST_INT"]
    proto.handle(gcs.item(wp(0)), 1.1)
    for k in range(1, 6):  # the count starts again: five more re-requests for item 1
        out = proto.tick(1.1 + 0.25 * k)
        assert kinds(out) == ["MISSION_REQUEST_INT"] and out[0].seq == 1
    assert ack_of(proto.tick(1.1 + 1.5))[0] == MissionResult.OPERATION_CANCELLED


def test_client_cancel_ends_the_upload():
    proto, gcs = MissionProtocol(), Gcs()
    proto.handle(gcs.count(3), 0.0)
    assert proto.handle(gcs.ack(MissionResult.OPERATION_CANCELLED), 0.1) == []
    assert not proto.upload_in_progress
    assert proto.tick(1.0) == []


def test_repeat_of_last_item_after_the_ack_gets_the_ack_again():
    proto, gcs = MissionProtocol(), Gcs()
    first = ack_of(upload(proto, gcs, MISSION_PLAN))
    again = ack_of(proto.handle(gcs.item(MISSION_PLAN[-1]), 0.5))
    assert again == first and first[0] == MissionResult.ACCEPTED
    assert_same_plan(proto.plan(MISSION), MISSION_PLAN)
    # an item that is not that repeat, with no upload going on, is an error
    assert ack_of(proto.handle(gcs.item(MISSION_PLAN[1]), 0.6))[0] == MissionResult.ERROR


def test_repeat_of_a_refused_item_gets_the_same_error():
    proto, gcs = MissionProtocol(), Gcs()
    proto.handle(gcs.count(2), 0.0)
    proto.handle(gcs.item(wp(0)), 0.0)
    bad = wp(1, param1=NAN)
    assert ack_of(proto.handle(gcs.item(bad), 0.0))[0] == MissionResult.INVALID_PARAM1
    assert ack_of(proto.handle(gcs.item(bad), 0.3))[0] == MissionResult.INVALID_PARAM1


def test_new_count_from_the_uploader_restarts_its_upload():
    proto, gcs = MissionProtocol(), Gcs()
    proto.handle(gcs.count(3), 0.0)
    proto.handle(gcs.item(wp(0)), 0.0)
    out = proto.handle(gcs.count(2), 0.1)
    assert kinds(out) == ["MISSION_REQUEST_INT"] and out[0].seq == 0
    proto.handle(gcs.item(wp(0)), 0.1)
    assert ack_of(proto.handle(gcs.item(wp(1)), 0.1))[0] == MissionResult.ACCEPTED
    assert len(proto.plan(MISSION)) == 2


def test_interrupted_upload_keeps_the_old_plan_and_downloads_still_work():
    proto, gcs = MissionProtocol(), Gcs()
    upload(proto, gcs, MISSION_PLAN)
    proto.handle(gcs.count(4), 1.0)
    proto.handle(gcs.item(wp(0)), 1.0)
    proto.handle(gcs.item(wp(1)), 1.0)
    assert_same_plan(download(proto, gcs, now=1.1)[0], MISSION_PLAN)  # during the upload
    now = 1.0
    while proto.upload_in_progress and now < 5:
        now += 0.05
        proto.tick(now)
    assert not proto.upload_in_progress
    assert_same_plan(download(proto, gcs, now=now)[0], MISSION_PLAN)


def test_two_systems_interleaved():
    proto, a, b = MissionProtocol(), Gcs(250, 190), Gcs(251, 190)
    upload(proto, a, MISSION_PLAN)
    proto.handle(a.count(2), 0.0)
    # b tries to upload while a is uploading: refused, a goes on
    out = proto.handle(b.count(3), 0.0)
    ack = only(out, "MISSION_ACK")
    assert MissionResult(ack.type) == MissionResult.ERROR
    assert (ack.target_system, ack.target_component) == b.id
    assert proto.upload_partner == a.id
    # a stray item of b is refused too, and does not disturb a
    assert ack_of(proto.handle(b.item(wp(0)), 0.0))[0] == MissionResult.ERROR
    # b may download (the old plan) meanwhile
    assert_same_plan(download(proto, b)[0], MISSION_PLAN)
    out = proto.handle(a.item(wp(0)), 0.01)
    assert kinds(out) == ["MISSION_REQUEST_INT"] and out[0].target_system == a.id[0]
    result, _ = ack_of(proto.handle(a.item(wp(1)), 0.02))
    assert result == MissionResult.ACCEPTED
    # b's clear of the type a is uploading is refused while a uploads
    proto.handle(a.count(1, FENCE), 0.03)
    assert ack_of(proto.handle(b.clear(FENCE), 0.03))[0] == MissionResult.ERROR
    # and now that a is done, b can upload
    proto.handle(a.ack(MissionResult.OPERATION_CANCELLED, FENCE), 0.04)
    assert ack_of(upload(proto, b, [wp(0)]))[0] == MissionResult.ACCEPTED


# --------------------------------------------------------------------------- clear, set current


def test_count_zero_and_clear_all():
    changes = []
    proto, gcs = MissionProtocol(on_plan_changed=lambda t, items: changes.append((t, items))), Gcs()
    upload(proto, gcs, MISSION_PLAN)
    result, opaque = ack_of(proto.handle(gcs.count(0), 0.0))
    assert (result, opaque) == (MissionResult.ACCEPTED, 0)
    assert proto.plan(MISSION) == () and proto.opaque_id(MISSION) == 0
    assert changes[-1] == (MissionType.MISSION, ())
    assert extension_fields(proto.mission_current_message())["total"] == 65535
    upload(proto, gcs, MISSION_PLAN)
    upload(proto, gcs, [vertex(i) for i in range(4)], FENCE)
    assert ack_of(proto.handle(gcs.clear(FENCE), 0.0))[0] == MissionResult.ACCEPTED
    assert proto.plan(FENCE) == () and len(proto.plan(MISSION)) == 5
    upload(proto, gcs, [vertex(i) for i in range(4)], FENCE)
    assert ack_of(proto.handle(gcs.clear(255), 0.0))[0] == MissionResult.ACCEPTED
    assert all(proto.plan(t) == () for t in MissionType)
    assert ack_of(proto.handle(gcs.clear(0), 0.0))[0] == MissionResult.ACCEPTED  # already empty


def test_clear_all_veto_rolls_back_the_types_already_cleared():
    calls = []

    def hook(t, items):
        calls.append((t, len(items)))
        if t == MissionType.FENCE and not items:
            raise PlanRejected(MissionResult.DENIED, "fence is locked")

    proto, gcs = MissionProtocol(), Gcs()
    upload(proto, gcs, MISSION_PLAN)
    upload(proto, gcs, [vertex(i) for i in range(4)], FENCE)
    proto.on_plan_changed = hook
    assert ack_of(proto.handle(gcs.clear(255), 0.0))[0] == MissionResult.DENIED
    assert len(proto.plan(MISSION)) == 5 and len(proto.plan(FENCE)) == 4
    assert calls == [(MissionType.MISSION, 0), (MissionType.FENCE, 0), (MissionType.MISSION, 5)]


def test_set_current():
    seen = []
    proto, gcs = MissionProtocol(on_set_current=seen.append), Gcs()
    upload(proto, gcs, MISSION_PLAN)
    out = proto.handle(gcs.set_current(3), 0.0)
    assert kinds(out) == ["MISSION_CURRENT"] and out[0].seq == 3
    assert proto.current_seq == 3 and seen == [3]
    out = proto.handle(gcs.set_current(9), 0.0)
    assert kinds(out) == ["STATUSTEXT"] and proto.current_seq == 3


# --------------------------------------------------------------------------- bad items and hooks


@pytest.mark.parametrize(
    "bad, result",
    [
        (wp(1, param1=NAN), MissionResult.INVALID_PARAM1),
        (wp(1, param2=float("inf")), MissionResult.INVALID_PARAM2),
        (wp(1, param1=-1.0), MissionResult.INVALID_PARAM1),
        (wp(1, z=NAN), MissionResult.INVALID_PARAM7),
        (wp(1, x=910_000_000), MissionResult.INVALID_PARAM5_X),
        (wp(1, y=-1_900_000_000), MissionResult.INVALID_PARAM6_Y),
        (wp(1, command=31000), MissionResult.UNSUPPORTED),
        (wp(1, command=5001), MissionResult.UNSUPPORTED),            # fence item in a mission
        (wp(1, frame=1), MissionResult.UNSUPPORTED_FRAME),          # MAV_FRAME_LOCAL_NED
        (wp(1, frame=2), MissionResult.UNSUPPORTED_FRAME),          # MISSION frame for a NAV cmd
        (wp(1, frame=11), MissionResult.UNSUPPORTED_FRAME),         # terrain
        (wp(1, mission_type=FENCE), MissionResult.ERROR),           # other type mid-transfer
        (MissionItem(1, 2, 178, 0, 1, 7.0, 5.0, -1, 0, 0, 0, 0.0), MissionResult.INVALID_PARAM1),
    ],
)
def test_bad_mission_item_is_refused_and_old_plan_kept(bad, result):
    proto, gcs = MissionProtocol(), Gcs()
    upload(proto, gcs, MISSION_PLAN)
    old = proto.plan(MISSION)
    proto.handle(gcs.count(3), 1.0)
    proto.handle(gcs.item(wp(0)), 1.0)
    out = proto.handle(gcs.item(bad), 1.0)
    ack = only(out, "MISSION_ACK")
    assert MissionResult(ack.type) == result
    assert ack.mission_type == MISSION
    assert not proto.upload_in_progress
    assert proto.plan(MISSION) is old
    assert proto.tick(5.0) == []  # nothing more is requested


def test_nan_where_the_spec_allows_it_is_accepted():
    proto, gcs = MissionProtocol(), Gcs()
    plan = [wp(0, param4=NAN), wp(1, command=21, param4=NAN),
            wp(2, command=19, param2=0.0, param4=NAN)]
    assert ack_of(upload(proto, gcs, plan))[0] == MissionResult.ACCEPTED


@pytest.mark.parametrize(
    "fence, result",
    [
        ([vertex(0, n=2), vertex(1, n=2)], MissionResult.INVALID_PARAM1),          # 2 vertices
        ([vertex(0, n=4), vertex(1, n=4), vertex(2, n=4)], MissionResult.INVALID_PARAM1),  # short
        ([vertex(0, n=3), vertex(1, n=3), vertex(2, n=3, cmd=5002)], MissionResult.INVALID_PARAM1),
        ([vertex(0, n=3), vertex(1, n=3, param2=1.0), vertex(2, n=3)], MissionResult.INVALID_PARAM1),
        ([vertex(0, n=3.5)], MissionResult.INVALID_PARAM1),
        ([MissionItem(0, 5, 5003, 1, 0, 0.0, 0, 0, 0, LAT, LON, 0.0, FENCE)], MissionResult.INVALID_PARAM1),
        ([MissionItem(0, 6, 16, 1, 0, 0.0, 0, 0, 0, LAT, LON, 0.0, FENCE)], MissionResult.UNSUPPORTED),
    ],
)
def test_bad_fence_is_refused_and_old_fence_kept(fence, result):
    proto, gcs = MissionProtocol(), Gcs()
    good = [vertex(i, n=3) for i in range(3)]
    upload(proto, gcs, good, FENCE)
    assert ack_of(upload(proto, gcs, fence, FENCE))[0] == result
    assert_same_plan(proto.plan(FENCE), good)


def test_hook_runs_before_the_ack_and_can_veto():
    proto, gcs = MissionProtocol(), Gcs()
    upload(proto, gcs, MISSION_PLAN)
    seen = []

    def veto(t, items):
        seen.append((t, len(items), len(proto.plan(t))))  # old plan still in place
        raise PlanRejected(MissionResult.DENIED, "storage full")

    proto.on_plan_changed = veto
    assert ack_of(upload(proto, gcs, [wp(0)]))[0] == MissionResult.DENIED
    assert seen == [(MissionType.MISSION, 1, 5)]
    assert len(proto.plan(MISSION)) == 5

    def broken(t, items):
        raise RuntimeError("disk on fire")

    proto.on_plan_changed = broken
    assert ack_of(upload(proto, gcs, [wp(0)]))[0] == MissionResult.ERROR
    assert ack_of(proto.handle(gcs.count(0), 0.0))[0] == MissionResult.ERROR
    assert len(proto.plan(MISSION)) == 5

    accepted = []
    proto.on_plan_changed = lambda t, items: accepted.append(items)
    assert ack_of(upload(proto, gcs, [wp(0)]))[0] == MissionResult.ACCEPTED
    assert len(accepted) == 1 and proto.plan(MISSION) == accepted[0]


def test_set_plan_validates_and_notifies():
    proto = MissionProtocol()
    with pytest.raises(ItemError) as err:
        proto.set_plan(FENCE, [vertex(0, n=2), vertex(1, n=2)])
    assert err.value.result == MissionResult.INVALID_PARAM1
    got = []
    proto.on_plan_changed = lambda t, items: got.append(t)
    assert proto.set_plan(MISSION, MISSION_PLAN, notify=True) == plan_crc32(MISSION_PLAN)
    assert got == [MissionType.MISSION]


def test_validation_functions_directly():
    validate_plan(MISSION_PLAN, MISSION)
    with pytest.raises(ItemError) as err:
        validate_item(wp(0, param3=NAN), MISSION)
    assert err.value.result == MissionResult.INVALID_PARAM3 and err.value.seq == 0
    with pytest.raises(ItemError) as err:
        validate_plan([wp(1)], MISSION)
    assert err.value.result == MissionResult.INVALID_SEQUENCE
    assert plan_crc32([]) == 0
    assert plan_crc32(MISSION_PLAN) == plan_crc32(list(MISSION_PLAN))
    assert plan_crc32(MISSION_PLAN) != plan_crc32(MISSION_PLAN[:4])
    item = MISSION_PLAN[1]
    assert same(MissionItem.from_dict(item.to_dict()), item)


# --------------------------------------------------------------------------- robustness

_MISSION_MSGS = [
    lambda d: mavlink.MAVLink_mission_count_message(1, 1, d.draw(st.integers(0, 65535)), d.draw(_mtype)),
    lambda d: mavlink.MAVLink_mission_request_list_message(1, 1, d.draw(_mtype)),
    lambda d: mavlink.MAVLink_mission_request_int_message(1, 1, d.draw(st.integers(0, 65535)), d.draw(_mtype)),
    lambda d: mavlink.MAVLink_mission_request_message(1, 1, d.draw(st.integers(0, 65535)), d.draw(_mtype)),
    lambda d: mavlink.MAVLink_mission_ack_message(1, 1, d.draw(st.integers(0, 255)), d.draw(_mtype)),
    lambda d: mavlink.MAVLink_mission_clear_all_message(1, 1, d.draw(_mtype)),
    lambda d: mavlink.MAVLink_mission_set_current_message(1, 1, d.draw(st.integers(0, 65535))),
    lambda d: mavlink.MAVLink_mission_item_int_message(
        1, 1, d.draw(st.integers(0, 8)), d.draw(st.sampled_from([0, 1, 2, 3, 5, 6, 11, 255])),
        d.draw(st.sampled_from([16, 19, 20, 21, 22, 178, 5001, 5002, 5003, 5100, 0, 65535])),
        d.draw(st.integers(0, 255)), d.draw(st.integers(0, 255)),
        *[d.draw(_f32) for _ in range(4)], d.draw(_i32), d.draw(_i32), d.draw(_f32), d.draw(_mtype)),
    lambda d: mavlink.MAVLink_mission_item_message(
        1, 1, d.draw(st.integers(0, 8)), d.draw(st.sampled_from([0, 2, 3, 6])), 16, 0, 1,
        *[d.draw(_f32) for _ in range(4)], d.draw(_f32), d.draw(_f32), d.draw(_f32), d.draw(_mtype)),
]
_mtype = st.sampled_from([0, 1, 2, 3, 255])
_f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
_i32 = st.integers(-(2**31), 2**31 - 1)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_random_message_sequences_never_crash_and_replies_are_valid(data):
    proto = MissionProtocol(max_items=8)
    senders = [Gcs(250), Gcs(251)]
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    now = 0.0
    for _ in range(data.draw(st.integers(1, 40))):
        gcs = data.draw(st.sampled_from(senders))
        msg = gcs.wire(data.draw(st.sampled_from(_MISSION_MSGS))(data))
        now += data.draw(st.floats(0, 0.6))
        out = proto.handle(msg, now) + proto.tick(now)
        for reply in out:
            reply.pack(enc)  # every reply must be encodable
            if reply.get_type() == "MISSION_ACK":
                MissionResult(reply.type)
                assert (reply.target_system, reply.target_component) in [s.id for s in senders]
        for t in MissionType:
            validate_plan(proto.plan(t), t)  # whatever happened, stored plans are valid
