"""ArduPilot behind the server: the stub's ArduCopter dialect and the manager flying it.

The stub (``autopilot="ardupilot"``) answers as ArduCopter: HEARTBEAT autopilot
ARDUPILOTMEGA with ArduCopter's mode numbers (boots in STABILIZE), arming only in an armable
mode, take-off only armed in GUIDED with param7 above home, setpoints ignored outside GUIDED,
and a stop at the last target after GUID_TIMEOUT without setpoints, still in GUIDED. The
manager reads HEARTBEAT.autopilot: against ArduCopter it asks for GUIDED before arming, takes
off to the plan's height above home, flies in GUIDED and ends in BRAKE / LOITER or LAND; an
autopilot it does not fly is refused at the start with COMMAND_ACK DENIED and a STATUSTEXT.
Everything on 127.0.0.1 with free ports, every wait bounded.
"""

from __future__ import annotations

import functools
import math
import os
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")

import sitl_stubs  # noqa: E402
from mission_server.flight.autopilot import ARDUPILOT, PX4, profile_for, refusal  # noqa: E402
from mission_server.flight.settings import ManagerSettings  # noqa: E402
from mission_server.mavlink.autopilot_modes import COPTER_BRAKE, COPTER_GUIDED, COPTER_LOITER  # noqa: E402
from mission_server.mavlink.links import mavlink  # noqa: E402
from sitl_stubs import StubVehicle  # noqa: E402
from sitl_stubs.ardupilot_modes import GUIDED, LOITER, STABILIZE  # noqa: E402
from tests.loopback import HOME, Rig, on_free_ports, one_task_mission, quick_flight  # noqa: E402
from tests.test_stub_vehicle import command, connect, wait_msg  # noqa: E402

CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def test_profiles_read_and_ask_each_autopilots_modes():
    assert profile_for(mavlink.MAV_AUTOPILOT_PX4) is PX4
    assert profile_for(mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA) is ARDUPILOT
    assert profile_for(mavlink.MAV_AUTOPILOT_GENERIC) is None
    assert PX4.decode(6 << 16) == (6, 0) and PX4.in_setpoint_mode((6, 0))
    assert ARDUPILOT.decode(4) == (4, 0) and ARDUPILOT.in_setpoint_mode((COPTER_GUIDED, 0))
    assert not ARDUPILOT.in_setpoint_mode((6, 0))  # ArduCopter's 6 is RTL
    assert ARDUPILOT.set_mode_params((COPTER_GUIDED, 0)) == (CUSTOM, 4, 0)
    assert PX4.set_mode_params((6, 0)) == (CUSTOM, 6, 0)
    assert ARDUPILOT.hold_modes == ((COPTER_BRAKE, 0), (COPTER_LOITER, 0))
    assert ARDUPILOT.setpoint_mode_before_arming and not ARDUPILOT.takeoff_amsl
    assert ARDUPILOT.mode_name((COPTER_BRAKE, 0)) == "ArduCopter BRAKE"
    assert refusal(mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA) is None
    assert "MAV_AUTOPILOT_GENERIC (0)" in refusal(mavlink.MAV_AUTOPILOT_GENERIC)
    assert refusal(mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_TYPE_HEXAROTOR) is None
    assert "MAV_TYPE_GROUND_ROVER" in refusal(mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_TYPE_GROUND_ROVER)
    assert refusal(mavlink.MAV_AUTOPILOT_PX4, mavlink.MAV_TYPE_GROUND_ROVER) is None


def _stream(conn, north: float, east: float, up: float, seconds: float) -> None:
    """Position setpoints (LOCAL_NED) at 20 Hz wall for ``seconds``."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        conn.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 3576,
                                                    north, east, -up, 0, 0, 0, 0, 0, 0, 0, 0)
        time.sleep(0.05)


def _until(pred, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def test_stub_speaks_arducopter():
    stub = on_free_ports(lambda p: StubVehicle("quadrotor", f"udpin:127.0.0.1:{p}", HOME, 4.0,
                                               autopilot="ardupilot").start())
    conn = None
    try:
        conn, hb = connect(int(stub.url.rsplit(":", 1)[1]))
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.custom_mode == STABILIZE
        # parameters a ground station asks for, typed as ArduPilot types them
        conn.mav.param_request_list_send(1, 1)
        names = {}
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and len(names) < 5:
            pv = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
            if pv is not None:
                names[pv.param_id] = pv
        assert "GUID_TIMEOUT" in names or "FRAME_CLASS" in names, names
        assert not any(n.startswith(("COM_", "MPC_", "NAV_")) for n in names)
        # take-off disarmed, arming in BRAKE, AUTO without a mission: FAILED, as ArduCopter
        assert command(conn, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 2.0) \
            == mavlink.MAV_RESULT_FAILED
        assert command(conn, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, 17) == mavlink.MAV_RESULT_ACCEPTED
        assert command(conn, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_FAILED
        wait_msg(conn, "STATUSTEXT", 3, lambda m: "Mode not armable" in m.text)
        assert command(conn, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, 3) == mavlink.MAV_RESULT_FAILED
        # GUIDED, arm, take off to 2 m above home (param7 relative, not AMSL)
        assert command(conn, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, GUIDED) == mavlink.MAV_RESULT_ACCEPTED
        wait_msg(conn, "HEARTBEAT", 3, lambda m: m.custom_mode == GUIDED)
        _stream(conn, 3.0, 0.0, 2.0, 0.3)  # on the ground before the take-off: ignored
        assert stub.position_ned[2] > -0.05
        assert command(conn, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        assert command(conn, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 2.0) \
            == mavlink.MAV_RESULT_ACCEPTED
        deadline = time.monotonic() + 10
        while stub.position_ned[2] > -1.9 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert -2.2 < stub.position_ned[2] < -1.8 and stub.custom_mode == GUIDED
        # setpoints outside GUIDED are ignored: LOITER holds
        assert command(conn, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, LOITER) == mavlink.MAV_RESULT_ACCEPTED
        _stream(conn, 3.0, 0.0, 2.0, 0.8)
        assert abs(stub.position_ned[0]) < 0.3 and stub.custom_mode == LOITER and stub.mode == "HOLD"
        # GUIDED flies them; without new ones for GUID_TIMEOUT the vehicle stops there, in GUIDED
        assert command(conn, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, GUIDED) == mavlink.MAV_RESULT_ACCEPTED
        _stream(conn, 1.5, 0.0, 2.0, 2.0)
        assert stub.mode == "OFFBOARD" and stub.position_ned[0] > 0.5
        t_last = stub.sim_time
        assert _until(lambda: stub.mode == "HOLD", 5.0)
        assert stub.sim_time - t_last >= 2.5  # GUID_TIMEOUT (3 s of vehicle time) after the last setpoint, not 1 s
        assert stub.custom_mode == GUIDED and not stub.failsafe
        assert _until(lambda: abs(stub.position_ned[0] - 1.5) < 0.3 and abs(stub.position_ned[2] + 2.0) < 0.3, 5.0)
        # LAND as a command is ArduCopter's LAND mode
        assert command(conn, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) \
            == mavlink.MAV_RESULT_ACCEPTED
        wait_msg(conn, "HEARTBEAT", 3, lambda m: m.custom_mode == 9)
    finally:
        if conn is not None:
            conn.close()
        stub.stop()


@pytest.mark.slow
def test_manager_flies_arducopter_in_guided(monkeypatch):
    monkeypatch.setattr(sitl_stubs, "StubVehicle", functools.partial(StubVehicle, autopilot="ardupilot"))
    settings = ManagerSettings(**quick_flight(), time_limit=15, preplan_delay=0.2, speedup=None)
    rig = Rig(settings, speedup=4.0)
    commands: list[tuple[int, list[float], str, bool]] = []
    handle = rig.stub._command

    def recording(msg, cmd, p, frame):
        commands.append((cmd, list(p), rig.stub.sim.mode.value, rig.stub.armed))
        handle(msg, cmd, p, frame)

    rig.stub._command = recording
    try:
        assert rig.manager.telemetry.profile is ARDUPILOT
        rig.upload(one_task_mission(2.5, 1.0))
        assert rig.manager.wait_state(["ready", "refused"], 40), rig.manager.events
        # as MAVSDK's start_mission for ArduPilot: DO_SET_MODE AUTO (3), then MISSION_START: one start
        rig.gcs.command(mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, 3)
        ack = rig.gcs.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == mavlink.MAV_CMD_DO_SET_MODE, 5)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED, rig.gcs.texts()
        rig.gcs.command(300, 0, 0)
        ack = rig.gcs.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == 300, 5)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED, rig.gcs.texts()
        assert rig.manager.wait_state(["complete", "aborted"], 60), rig.manager.events
        assert not any("already starting" in t for t in rig.gcs.texts()), rig.gcs.texts()
        f = rig.manager.flight
        assert rig.manager.state == "complete", (f.outcome, f.message, rig.gcs.texts())
        assert "T1" in f.tasks_done
        modes = [(p[1], armed) for cmd, p, _, armed in commands if cmd == mavlink.MAV_CMD_DO_SET_MODE]
        assert modes and modes[0] == (COPTER_GUIDED, False), modes  # GUIDED before arming
        assert all(m in (COPTER_GUIDED, COPTER_BRAKE, COPTER_LOITER) for m, _ in modes), modes  # never RTL (6)
        assert not any(cmd == mavlink.MAV_CMD_DO_SET_MODE and p[1] == 3 for cmd, p, _, _ in commands)  # no AUTO
        takeoff = [p for cmd, p, _, _ in commands if cmd == mavlink.MAV_CMD_NAV_TAKEOFF]
        assert takeoff and takeoff[0][6] == pytest.approx(1.0), takeoff  # above home, not AMSL
        assert not any("aborted" in t for t in rig.gcs.texts()), rig.gcs.texts()
        deadline = time.monotonic() + 15
        while rig.stub.armed and time.monotonic() < deadline:  # LAND at the end
            time.sleep(0.05)
        assert not rig.stub.armed and rig.stub.custom_mode == 9
    finally:
        rig.close()


class _GenericStub(StubVehicle):
    """The stub with HEARTBEAT.autopilot GENERIC: an autopilot the server does not fly."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.mav_autopilot = mavlink.MAV_AUTOPILOT_GENERIC


def test_an_unknown_autopilot_is_refused_at_the_start(monkeypatch):
    monkeypatch.setattr(sitl_stubs, "StubVehicle", _GenericStub)
    settings = ManagerSettings(spec={"dt": 1.0}, time_limit=10, preplan_delay=60)
    rig = Rig(settings, speedup=4.0)
    try:
        rig.upload(one_task_mission(2.5, 1.0))
        rig.gcs.command(300, 0, 0)
        ack = rig.gcs.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == 300, 5)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_DENIED
        text = rig.gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "autopilot" in m.text, 3)
        time.sleep(0.3)  # the rest of its chunks
        assert text is not None and "MAV_AUTOPILOT_GENERIC (0)" in "".join(rig.gcs.texts()), rig.gcs.texts()
        time.sleep(0.5)
        assert not rig.armed_ever
    finally:
        rig.close()


def test_the_arducopter_hold_is_brake_then_loiter():
    from types import SimpleNamespace

    from mission_server.flight.commander import VehicleCommander
    from mission_server.flight.telemetry import VehicleTelemetry

    tel = VehicleTelemetry((245, 190), speedup=1.0)
    tel.profile = ARDUPILOT
    asked = []
    c = VehicleCommander.__new__(VehicleCommander)
    c.telemetry = tel
    c.command = lambda cmd, *params, tries=3, what="": asked.append((cmd, params)) or mavlink.MAV_RESULT_ACCEPTED
    tel.latest = lambda: SimpleNamespace(vel=[0.0, 0.0, 0.0])  # stopped at once
    assert c._hold() == mavlink.MAV_RESULT_ACCEPTED
    assert asked == [(mavlink.MAV_CMD_DO_SET_MODE, (CUSTOM, COPTER_BRAKE, 0)),
                     (mavlink.MAV_CMD_DO_SET_MODE, (CUSTOM, COPTER_LOITER, 0))]
    tel.profile, asked[:] = None, []  # no HEARTBEAT yet / PX4: AUTO.LOITER alone
    assert c._hold() == mavlink.MAV_RESULT_ACCEPTED and asked == [(mavlink.MAV_CMD_DO_SET_MODE, (CUSTOM, 4, 3))]


def test_own_holds_are_each_autopilots():
    # PX4: AUTO with no sub mode, READY, LOITER; ArduCopter: BRAKE, LOITER (its 6 is RTL: not a hold)
    assert all(PX4.in_own_hold(m) for m in ((4, 0), (4, 1), (4, 3))) and not PX4.in_own_hold((4, 5))
    assert ARDUPILOT.in_own_hold((COPTER_BRAKE, 0)) and ARDUPILOT.in_own_hold((COPTER_LOITER, 0))
    assert not ARDUPILOT.in_own_hold((6, 0)) and not ARDUPILOT.in_own_hold((4, 0))
