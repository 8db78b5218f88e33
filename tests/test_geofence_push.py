"""The fence and rally plans pushed to the autopilot (``mission_manager.push_geofence``).

The client state machine against the server's own receiving one (a lossy exchange, a
refusal, silence), then on 127.0.0.1: the stub vehicle keeps what the server pushes, and
nothing without the setting."""

from __future__ import annotations

import random
import time

import pytest

from mission_server.flight.settings import ManagerSettings, ManagerSettingsError
from mission_server.mavlink.links import mavlink
from mission_server.mavlink.mission_upload import MissionUpload
from mission_server.mavlink.protocol import MissionProtocol, PlanRejected
from mission_server.missions.items import MissionResult, MissionType
from tests.loopback import Rig, one_task_mission, quick_flight
from tests.test_mission_protocol import Gcs
from tests.test_qgc_uploads import survey_fence, survey_rally

FENCE, RALLY = int(MissionType.FENCE), int(MissionType.RALLY)


def _exchange(up: MissionUpload, proto: MissionProtocol, loss: float, seed: int) -> None:
    """Run an upload from a client at (1, 191) to ``proto``, each message lost with ``loss``."""
    rng = random.Random(seed)
    client = Gcs(1, 191)
    vehicle_side = Gcs(1, 1)  # frames the vehicle sends, as the server would receive them
    now = 0.0
    outbox = up.start(now)
    for _ in range(2000):
        replies = []
        for m in outbox:
            if rng.random() < loss:
                continue
            for r in proto.handle(client.wire(m), now):
                if rng.random() >= loss:
                    replies.append(vehicle_side.wire(r))
        outbox = []
        for r in replies:
            outbox += up.handle(r, now)
        if up.done:
            return
        now += 0.1
        outbox += up.tick(now)
        for r in proto.tick(now):
            if rng.random() >= loss:
                outbox += up.handle(vehicle_side.wire(r), now)
        if up.done:
            return
    raise AssertionError("the upload never ended")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_upload_client_survives_a_lossy_link(seed):
    items = survey_fence()
    proto = MissionProtocol()
    up = MissionUpload(items, FENCE, (1, 1), timeout_s=0.3, retries=20)
    _exchange(up, proto, 0.2, seed)
    assert up.ok, up.result
    assert proto.plan(FENCE) == tuple(items)


def test_the_upload_client_reports_a_refusal_and_silence():
    def veto(t, items):
        raise PlanRejected(MissionResult.DENIED, "no fences here")

    proto = MissionProtocol(on_plan_changed=veto)
    up = MissionUpload(survey_rally(), RALLY, (1, 1), timeout_s=0.3)
    _exchange(up, proto, 0.0, 0)
    assert up.done and not up.ok and up.result == mavlink.MAV_MISSION_DENIED
    silent = MissionUpload(survey_rally(), RALLY, (1, 1), timeout_s=0.3, retries=2)
    sent = silent.start(0.0)
    sent += silent.tick(0.31) + silent.tick(0.62) + silent.tick(0.93)
    assert silent.done and silent.result is None and [m.get_type() for m in sent] == ["MISSION_COUNT"] * 3
    with pytest.raises(ManagerSettingsError, match="push_geofence"):
        ManagerSettings(push_geofence="yes")


@pytest.mark.parametrize("push", [True, False])
def test_the_server_pushes_fence_and_rally_to_the_vehicle_when_asked(push):
    rig = Rig(ManagerSettings(**quick_flight(), preplan_delay=60, push_geofence=push), speedup=4.0)
    try:
        rig.upload(one_task_mission(2.5, 1.0), survey_fence(), survey_rally())
        onboard = rig.stub.onboard.plans
        deadline = time.monotonic() + 8
        while push and time.monotonic() < deadline and not (onboard[FENCE] and onboard[RALLY]):
            time.sleep(0.05)
        if not push:
            time.sleep(1.0)
            assert onboard[FENCE] == [] and onboard[RALLY] == []
            return
        got = [(c, x, y) for _, _, c, *_, x, y, _ in onboard[FENCE]]
        assert got == [(it.command, it.x, it.y) for it in survey_fence()]
        assert [(c, x, y) for _, _, c, *_, x, y, _ in onboard[RALLY]] == [
            (it.command, it.x, it.y) for it in survey_rally()]
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline and not any("sent to the vehicle" in t for t in rig.gcs.texts()):
            time.sleep(0.05)
        texts = rig.gcs.texts()
        assert "fence sent to the vehicle (6 items)" in texts and "rally plan sent to the vehicle (1 item)" in texts, \
            texts
        rig.server.set_plan(FENCE, [], notify=True)  # a clear is pushed too
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and onboard[FENCE]:
            time.sleep(0.05)
        assert onboard[FENCE] == []
    finally:
        rig.close()
