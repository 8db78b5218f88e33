"""QGroundControl's way of flying a PX4 mission, against ``serve``'s server and mission manager.

The ground station here does what QGroundControl 4.x does for a PX4 vehicle (its
PX4FirmwarePlugin and FirmwarePlugin::_setFlightModeAndValidate): it listens on its UDP port
and talks to whoever talks first (the server's ground-station link is ``udpout`` to it, as
``serve``'s default), uploads with the mission protocol, starts the mission with the SET_MODE
*message* (base mode with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode 0x04040000 = AUTO
main mode 4, MISSION sub mode 4) and checks the mode in the HEARTBEAT, 3 tries of 1.3 s, then
arms; Pause is MAV_CMD_DO_REPOSITION with param1 -1 and no position, Resume the same start
again. The vehicle is the stub (a thread, ``--speedup`` 4); every wait is bounded.
"""

from __future__ import annotations

import math
import os
import threading
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from mission_server.flight.manager import MissionManager  # noqa: E402
from mission_server.flight.mission_mode import MissionModeView  # noqa: E402
from mission_server.flight.settings import ManagerSettings  # noqa: E402
from mission_server.mavlink.server import MissionServer  # noqa: E402
from mission_server.mavlink.server_config import ServerConfig  # noqa: E402
from sitl_stubs import StubVehicle  # noqa: E402
from tests.loopback import HOME, on_free_ports, one_task_mission  # noqa: E402

mavlink = mavutil.mavlink

#: QGroundControl's PX4 modes as HEARTBEAT.custom_mode (px4_custom_mode.h: main << 16 | sub << 24)
MISSION_MODE = 0x04040000
HOLD_MODE = 0x03040000
OFFBOARD_MODE = 0x00060000
NAN = float("nan")


def demo_settings(**kw) -> ManagerSettings:
    """The demo harness's settings (dt 1 s, HiGHS first plan, SCIP replans), kept short."""
    base = dict(spec={"dt": 1.0}, backend="highs", time_limit=10.0, improve_time=2.0, margin=0.2, derate=0.75,
                replan_backend="scip", window=10, preplan_delay=0.3)
    base.update(kw)
    return ManagerSettings(**base)


class QgcStation:
    """A ground station that behaves as QGroundControl does with a PX4 vehicle (module
    docstring): system 255, component 190, HEARTBEAT at 1 Hz, listening on ``port``."""

    #: the vehicle's HEARTBEAT.autopilot (the firmware plugin QGC picks)
    AUTOPILOT = mavlink.MAV_AUTOPILOT_PX4

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
        self.msgs: list = []
        self.heartbeat = None  # the vehicle's newest
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        last = 0.0
        while not self._stop.is_set():
            if time.monotonic() - last > 1.0 and self.conn.last_address is not None:
                self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                             mavlink.MAV_STATE_ACTIVE)
                last = time.monotonic()
            m = self.conn.recv_msg()
            if m is None:
                self.conn.select(0.01)
                continue
            if m.get_type() == "BAD_DATA":
                continue
            if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and m.autopilot == self.AUTOPILOT:
                self.heartbeat = m
            self.msgs.append(m)

    # -- what QGC reads
    def wait(self, pred, timeout: float, start: int = 0):
        deadline = time.monotonic() + timeout
        seen = start
        while True:
            end = len(self.msgs)
            for i in range(seen, end):
                if pred(self.msgs[i]):
                    return self.msgs[i]
            seen = end
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.02)

    def texts(self) -> list[str]:
        return [m.text for m in self.msgs if m.get_type() == "STATUSTEXT"]

    def custom_mode(self) -> int | None:
        hb = self.heartbeat
        return None if hb is None else int(hb.custom_mode)

    def armed(self) -> bool:
        hb = self.heartbeat
        return hb is not None and bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    # -- what QGC does
    def upload(self, items, mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION) -> int:
        """The mission protocol's upload; returns the MISSION_ACK's result."""
        start = len(self.msgs)
        self.conn.mav.mission_count_send(1, 1, len(items), mission_type)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            m = self.wait(lambda m: m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK")
                          and getattr(m, "mission_type", 0) == mission_type, 2.0, start)
            if m is None:
                break
            start = self.msgs.index(m) + 1
            if m.get_type() == "MISSION_ACK":
                return int(m.type)
            it = items[m.seq]
            self.conn.mav.mission_item_int_send(1, 1, it.seq, it.frame, it.command, int(it.seq == 0), 1, it.param1,
                                                it.param2, it.param3, it.param4, it.x, it.y, it.z, mission_type)
        raise AssertionError("upload did not finish")

    def start_mission(self) -> bool:
        """PX4FirmwarePlugin::startMission: AUTO.MISSION through _setFlightModeAndValidate (the
        SET_MODE message, then 13 x 100 ms watching the HEARTBEAT, 3 tries), then arm and wait
        1 s for the armed flag. False: QGC's "Unable to start mission"."""
        if self.custom_mode() != MISSION_MODE:
            for _ in range(3):
                base = (int(self.heartbeat.base_mode) & ~mavlink.MAV_MODE_FLAG_DECODE_POSITION_CUSTOM_MODE) \
                    | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                self.conn.mav.set_mode_send(1, base, MISSION_MODE)
                t_end = time.monotonic() + 1.3
                while time.monotonic() < t_end and self.custom_mode() != MISSION_MODE:
                    time.sleep(0.1)
                if self.custom_mode() == MISSION_MODE:
                    break
            else:
                return False
        if not self.armed():
            self.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            t_end = time.monotonic() + 1.0
            while time.monotonic() < t_end and not self.armed():
                time.sleep(0.1)
            return self.armed()
        return True

    def command(self, cmd: int, *params: float, timeout: float = 3.0):
        """COMMAND_LONG to the vehicle; its COMMAND_ACK (None: none came)."""
        start = len(self.msgs)
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(1, 1, cmd, 0, *p)
        return self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, timeout, start)

    def pause(self):
        """PX4FirmwarePlugin::pauseVehicle: DO_REPOSITION, speed -1, change mode, no position."""
        return self.command(mavlink.MAV_CMD_DO_REPOSITION, -1.0, mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0.0,
                            NAN, NAN, NAN, NAN)

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        self.conn.close()


class QgcRig:
    """The stub vehicle (a thread), the server with ``serve``'s mission manager, and a
    QGroundControl-like station listening on the server's ``udpout`` ground-station port."""

    def __init__(self, settings: ManagerSettings, speedup: float = 4.0, station: type = QgcStation,
                 autopilot: str = "px4") -> None:
        def start(vp: int, gp: int):
            qgc = station(gp)
            try:
                stub = StubVehicle("quadrotor", f"udpin:127.0.0.1:{vp}", HOME, speedup, autopilot=autopilot).start()
            except BaseException:
                qgc.close()
                raise
            try:
                server = MissionServer(ServerConfig(vehicle=f"udpout:127.0.0.1:{vp}", gcs=f"udpout:127.0.0.1:{gp}"))
                server.start()
            except BaseException:
                stub.stop()
                qgc.close()
                raise
            return qgc, stub, server

        self.qgc, self.stub, self.server = on_free_ports(start, 2)
        # what the vehicle got: (sim time, COMMAND_LONG) and the sim times of the setpoints
        self.commands: list = []
        self.setpoint_times: list[float] = []
        on_command, on_setpoint = self.stub._on_command_long, self.stub._on_set_position_target_local_ned

        def command(msg) -> None:
            self.commands.append((self.stub.sim.t, msg))
            on_command(msg)

        def setpoint(msg) -> None:
            self.setpoint_times.append(self.stub.sim.t)
            on_setpoint(msg)

        self.stub._on_command_long = command
        self.stub._on_set_position_target_local_ned = setpoint
        self.manager = MissionManager(self.server, settings).attach().start()
        try:
            assert self.server.vehicle_seen.wait(10), "no heartbeat from the stub through the server"
            assert self.qgc.wait(lambda m: m.get_type() == "HEARTBEAT", 10) is not None, "QGC never saw the vehicle"
            deadline = time.monotonic() + 10
            while self.manager.home() is None and time.monotonic() < deadline:
                time.sleep(0.02)
            assert self.manager.home() is not None
        except BaseException:
            self.close()
            raise

    def upload(self, mission) -> None:
        assert self.qgc.upload(mission) == mavlink.MAV_MISSION_ACCEPTED
        assert self.manager.wait_state(["ready", "refused"], 30) and self.manager.state == "ready", \
            self.manager.events

    def wait_offboard(self, timeout: float) -> None:
        """Until the vehicle is in OFFBOARD and the server has relayed a HEARTBEAT saying so (the
        mode view is ``flying`` then): a mode change before that one is a change during the start,
        which QGC is shown as Mission (the view's ``starting``), the stub's mode being ahead of
        what its HEARTBEAT has said so far."""
        deadline = time.monotonic() + timeout

        def flying() -> bool:
            return self.stub.mode == "OFFBOARD" and self.manager.mode_view.phase == "flying"

        while not flying() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert flying(), (self.stub.mode, self.manager.mode_view.phase, self.manager.events)

    def held_spread(self, seconds: float) -> float:
        """How far (m, horizontally) the vehicle moves from where it is over ``seconds`` wall s."""
        held = []
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            held.append(self.stub.position_ned.copy())
            time.sleep(0.05)
        a = np.array(held)
        return float(np.max(np.linalg.norm(a[:, :2] - a[0, :2], axis=1)))

    def assert_resumed_to_the_end(self, since: int, tasks: set[str]) -> None:
        """After Continue Mission (messages from ``since`` on): MISSION_CURRENT ACTIVE, the rest
        flown to the end with ``tasks`` done, the resume said, nothing aborted."""
        assert self.qgc.wait(lambda m: m.get_type() == "MISSION_CURRENT"
                             and m.mission_state == mavlink.MISSION_STATE_ACTIVE, 15, since) is not None, \
            self.manager.events
        assert self.manager.wait_state(["complete", "aborted"], 45), self.manager.events
        assert self.manager.state == "complete", self.manager.events
        assert set(self.manager.flight.tasks_done) == tasks
        texts = self.qgc.texts()
        assert any(t.startswith("resuming the mission") for t in texts), texts
        assert not any("aborted" in t for t in texts), texts

    def close(self) -> None:
        self.qgc.close()
        self.manager.stop()
        self.server.stop()
        self.stub.stop()


# ----------------------------------------------------------------------------- no sockets


def test_mission_mode_view_shows_mission_while_the_server_flies_and_the_truth_otherwise():
    v = MissionModeView()
    assert v.shown(6, 0) is None and v.shown(4, 3) is None  # no flight: the vehicle's own mode
    v.start()  # MISSION_START, DO_SET_MODE: Mission once in OFFBOARD
    assert v.phase == "flying" and v.shown(4, 3) is None and v.shown(6, 0) == (4, 4)
    v.set(None)
    v.start(eager=True)  # the SET_MODE message (QGC checks the HEARTBEAT at once)
    assert v.shown(4, 3) == (4, 4) and v.shown(4, 2) == (4, 4)  # on the ground, taking off
    assert v.shown(4, 6) is None  # landing is not the manager's
    assert v.shown(6, 0) == (4, 4) and v.phase == "flying"  # in OFFBOARD: flying
    assert v.shown(4, 3) is None and v.shown(4, 5) is None  # out of OFFBOARD: the truth at once
    v.set("paused")
    assert v.shown(6, 0) == (4, 3)  # paused in OFFBOARD: Hold
    v.set(None)
    assert v.shown(6, 0) is None


# ----------------------------------------------------------------------------- QGC end to end


def test_qgc_start_through_set_mode_flies_the_mission_and_the_heartbeat_says_mission():
    """Start Mission (SET_MODE, heartbeat check, arm) flies the mission, QGC sees Mission in
    flight and the true mode once it lands; set-current while flying is DENIED with a reason."""
    rig = QgcRig(demo_settings())
    try:
        rig.upload(one_task_mission(2.5, 1.0))
        assert rig.qgc.custom_mode() != MISSION_MODE
        assert rig.qgc.start_mission(), ("QGC: Unable to start mission", rig.manager.events)
        rig.wait_offboard(20)
        # the vehicle flies in OFFBOARD; QGC sees Mission
        n = len(rig.qgc.msgs)
        hb = rig.qgc.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
                          and m.autopilot == mavlink.MAV_AUTOPILOT_PX4, 3, n)
        assert rig.stub.mode == "OFFBOARD" and hb.custom_mode == MISSION_MODE, hb
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        # QGC's "set as current" on a plan item while flying: DENIED with the reason, never ignored
        n = len(rig.qgc.msgs)
        ack = rig.qgc.command(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 2)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_DENIED, ack
        why = rig.qgc.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text.startswith("Set current 2 refused"), 2, n)
        assert why is not None and "plans the order" in why.text, why
        assert rig.manager.wait_state(["complete", "aborted"], 40), rig.manager.events
        assert rig.manager.state == "complete", rig.manager.events
        assert rig.qgc.wait(lambda m: m.get_type() == "MISSION_CURRENT" and m.mission_state
                            == mavlink.MISSION_STATE_COMPLETE, 3) is not None
        # landing: the true mode again
        n = len(rig.qgc.msgs)
        hb = rig.qgc.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
                          and m.autopilot == mavlink.MAV_AUTOPILOT_PX4, 3, n)
        assert hb is not None and hb.custom_mode != MISSION_MODE and hb.custom_mode != OFFBOARD_MODE, hb
        texts = rig.qgc.texts()
        assert not any("start refused" in t for t in texts), texts
        # real-PX4 details: more than 1 s of setpoints before OFFBOARD; LAND with NaN lat/lon
        t_offboard = next(t for t, c in rig.commands if c.command == mavlink.MAV_CMD_DO_SET_MODE
                          and int(c.param2) == 6)
        assert t_offboard - rig.setpoint_times[0] > 1.0, (t_offboard, rig.setpoint_times[0])
        land = [c for _, c in rig.commands if c.command == mavlink.MAV_CMD_NAV_LAND]
        assert land and math.isnan(land[0].param5) and math.isnan(land[0].param6), land
    finally:
        rig.close()


def test_qgc_start_before_any_plan_passes_the_mode_check_while_the_server_plans():
    """Start Mission before the server has planned (IN_PROGRESS inside): the HEARTBEAT says
    Mission at once, so QGC's check passes and it arms; the mission flies once planned."""
    rig = QgcRig(demo_settings(preplan_delay=60.0))
    try:
        assert rig.qgc.upload(one_task_mission(2.5, 1.0)) == mavlink.MAV_MISSION_ACCEPTED
        assert rig.manager.state == "idle"
        assert rig.qgc.start_mission(), ("QGC: Unable to start mission", rig.manager.events)
        assert rig.qgc.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text == "mission start: planning", 2)
        assert rig.manager.wait_state(["complete", "aborted"], 40), rig.manager.events
        assert rig.manager.state == "complete", rig.manager.events
    finally:
        rig.close()


def test_qgc_start_of_a_refused_mission_fails_the_mode_check_with_the_reason():
    """An infeasible mission: the HEARTBEAT never says Mission (QGC: "Unable to start
    mission"), STATUSTEXT says why, and nothing arms the vehicle (QGC arms only after the check)."""
    rig = QgcRig(demo_settings(spec={"dt": 1.0, "horizon": 8}))
    try:
        assert rig.qgc.upload(one_task_mission(30.0, 0.0)) == mavlink.MAV_MISSION_ACCEPTED
        assert rig.manager.wait_state(["refused", "ready"], 30) and rig.manager.state == "refused"
        n = len(rig.qgc.msgs)
        assert not rig.qgc.start_mission()
        assert rig.qgc.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text.startswith("mission infeasible"), 1, n)
        assert not rig.stub.armed and rig.stub.mode == "HOLD" and rig.qgc.custom_mode() != MISSION_MODE
    finally:
        rig.close()


def test_qgc_sees_the_true_mode_as_soon_as_the_vehicle_leaves_offboard():
    """A person's mode change (QGC's flight mode menu, relayed to the vehicle): the HEARTBEAT
    says the new mode at once, and the mission is aborted."""
    rig = QgcRig(demo_settings())
    try:
        rig.upload(one_task_mission(2.5, 1.0))
        assert rig.qgc.start_mission(), rig.manager.events
        rig.wait_offboard(20)
        base = int(rig.qgc.heartbeat.base_mode) | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        n = len(rig.qgc.msgs)
        rig.qgc.conn.mav.set_mode_send(1, base, HOLD_MODE)  # Hold from the mode menu: the vehicle's
        hb = rig.qgc.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
                          and m.autopilot == mavlink.MAV_AUTOPILOT_PX4 and m.custom_mode != MISSION_MODE, 2, n)
        assert hb is not None and hb.custom_mode == HOLD_MODE and rig.stub.mode == "HOLD", hb
        assert rig.manager.wait_state(["aborted"], 10), rig.manager.events
    finally:
        rig.close()


def two_task_mission():
    """Take-off, T1 (2.5 m east, 1 m north), T2 (-1.5 m east, 3 m north), each a 2 s loiter, RTL."""
    from tests.loopback import deg

    hx, hy = deg(0.0, 0.0)
    t1, t2 = deg(2.5, 1.0), deg(-1.5, 3.0)
    from mission_server.missions.items import MissionItem

    return [MissionItem(0, 6, 22, param4=NAN, x=hx, y=hy, z=1.0),
            MissionItem(1, 6, 19, param1=2.0, param3=0.75, param4=NAN, x=t1[0], y=t1[1], z=1.0),
            MissionItem(2, 6, 19, param1=2.0, param3=0.75, param4=NAN, x=t2[0], y=t2[1], z=1.0),
            MissionItem(3, 2, 20)]


@pytest.mark.slow
def test_qgc_pause_holds_in_place_and_resume_replans_the_rest():
    rig = QgcRig(demo_settings())
    try:
        rig.upload(two_task_mission())
        assert rig.qgc.start_mission(), rig.manager.events
        rig.wait_offboard(20)
        time.sleep(1.0)  # a few vehicle seconds into the plan: moving
        ack = rig.qgc.pause()
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED, ack
        paused = rig.qgc.wait(lambda m: m.get_type() == "MISSION_CURRENT"
                              and m.mission_state == mavlink.MISSION_STATE_PAUSED, 3)
        assert paused is not None, rig.manager.events
        assert rig.qgc.wait(lambda m: m.get_type() == "STATUSTEXT" and "paused" in m.text, 3) is not None
        time.sleep(1.0)  # braking (at 1 m/s^2 from at most ~1.5 m/s)
        # QGC sees Hold (and so offers Continue Mission); the vehicle is still in OFFBOARD
        assert rig.stub.mode == "OFFBOARD" and rig.qgc.custom_mode() == HOLD_MODE, rig.qgc.custom_mode()
        spread = rig.held_spread(3.0)
        assert spread < 0.3, spread  # 12 vehicle seconds within a small radius
        assert rig.manager.state == "flying" and not rig.manager.flight.tasks_done.keys() >= {"T1", "T2"}
        n = len(rig.qgc.msgs)
        assert rig.qgc.start_mission(), ("QGC: Unable to resume", rig.manager.events)  # Continue Mission
        rig.assert_resumed_to_the_end(n, {"T1", "T2"})
    finally:
        rig.close()


def test_a_mode_switch_temporarily_rejected_is_asked_again(monkeypatch):
    from mission_server.flight import commander as commander_module

    monkeypatch.setattr(commander_module, "MODE_RETRY_WAIT", 0.01)
    c = commander_module.VehicleCommander.__new__(commander_module.VehicleCommander)
    c._stop = threading.Event()
    answers = [mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_TEMPORARILY_REJECTED,
               mavlink.MAV_RESULT_ACCEPTED]
    asked = []

    def command(cmd, *params, tries=3, what=""):
        asked.append((cmd, params))
        return answers.pop(0)

    c.command = command
    assert c._set_mode(6, 0, what="offboard") == mavlink.MAV_RESULT_ACCEPTED
    assert len(asked) == 3 and all(a == (mavlink.MAV_CMD_DO_SET_MODE, (1, 6, 0)) for a in asked)
    answers[:] = [mavlink.MAV_RESULT_TEMPORARILY_REJECTED] * commander_module.MODE_TRIES
    assert c._set_mode(6, 0, what="offboard") == mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # gives up
    answers[:] = [mavlink.MAV_RESULT_DENIED]
    assert c._set_mode(6, 0, what="offboard") == mavlink.MAV_RESULT_DENIED  # not asked again


def test_the_offboard_warmup_is_more_than_a_second():
    from mission_server.flight.settings import ManagerSettingsError

    assert ManagerSettings().offboard_warmup > 1.0
    with pytest.raises(ManagerSettingsError, match="more than 1 s"):
        ManagerSettings(offboard_warmup=1.0)


def test_the_stub_answers_offboard_without_setpoints_temporarily_rejected_and_pause_holds_in_place():
    """PX4's answers the server relies on: OFFBOARD without a setpoint stream is
    TEMPORARILY_REJECTED; DO_REPOSITION without a position holds where the vehicle is."""
    def start(vp: int):
        return StubVehicle("quadrotor", f"udpin:127.0.0.1:{vp}", HOME, 4.0).start(), vp

    stub, vp = on_free_ports(start, 1)
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{vp}", source_system=255, source_component=190)
    try:
        def command(cmd, *p):
            p = list(p) + [0.0] * (7 - len(p))
            conn.mav.command_long_send(1, 1, cmd, 0, *p)
            ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
            while ack is not None and ack.command != cmd:
                ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
            return None if ack is None else ack.result

        conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None
        assert command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        assert command(mavlink.MAV_CMD_NAV_TAKEOFF, *[NAN] * 6, HOME[2] + 2.0) == mavlink.MAV_RESULT_ACCEPTED
        deadline = time.monotonic() + 10
        while stub.position_ned[2] > -1.9 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        before = stub.position_ned.copy()
        assert command(mavlink.MAV_CMD_DO_REPOSITION, -1, 1, 0, NAN, NAN, NAN, NAN) == mavlink.MAV_RESULT_ACCEPTED
        time.sleep(1.0)
        assert stub.mode == "HOLD"
        assert float(np.linalg.norm(stub.position_ned - before)) < 0.3
    finally:
        conn.close()
        stub.stop()


def test_serve_defaults_to_speaking_first_to_qgc_on_this_machine():
    import argparse

    from mission_server.commands.serve import config_from_args
    from mission_server.mavlink.server_config import DEFAULT_GCS_URL

    assert DEFAULT_GCS_URL == "udpout:127.0.0.1:14550"
    cfg = config_from_args(argparse.Namespace(config=None, vehicle=None, gcs=None, state_dir="none", tlog="none",
                                              signing_key=None))
    assert cfg.gcs == DEFAULT_GCS_URL


def test_a_udpout_ground_station_link_relays_and_signs():
    """The server speaks first on a ``udpout`` link (QGroundControl listening); with signing the
    relayed HEARTBEAT arrives signed and a signed command from the listener is answered."""
    from mission_server.mavlink.signing import SigningPolicy

    key = bytes(range(1, 33))

    def start(vp: int, gp: int):
        qgc = QgcStation(gp)
        qgc.conn.setup_signing(key, sign_outgoing=True)
        try:
            stub = StubVehicle("quadrotor", f"udpin:127.0.0.1:{vp}", HOME, 4.0).start()
        except BaseException:
            qgc.close()
            raise
        server = MissionServer(ServerConfig(vehicle=f"udpout:127.0.0.1:{vp}", gcs=f"udpout:127.0.0.1:{gp}"))
        server.signing = SigningPolicy(key)
        try:
            server.start()
        except BaseException:
            stub.stop()
            qgc.close()
            raise
        return qgc, stub, server

    qgc, stub, server = on_free_ports(start, 2)
    try:
        hb = qgc.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1, 10)
        assert hb is not None and hb.get_signed(), hb
        ack = qgc.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_MISSION_CURRENT)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED and ack.get_signed(), ack
    finally:
        qgc.close()
        server.stop()
        stub.stop()


def test_qgc_survey_with_camera_items_fence_return_point_and_zero_holds_flies_on_px4():
    """QGC's Plan-view survey (camera and DO items, waypoints with its default hold 0, a fence
    with its return point, a rally point) uploads, is reported kept-not-acted-on, and flies to
    the end through QGC's Start (as tests/test_qgc_ardupilot.py does on an ArduCopter)."""
    from tests.test_qgc_uploads import survey_fence, survey_mission, survey_rally

    rig = QgcRig(demo_settings())
    try:
        assert rig.qgc.upload(survey_fence(), mavlink.MAV_MISSION_TYPE_FENCE) == mavlink.MAV_MISSION_ACCEPTED
        assert rig.qgc.upload(survey_rally(), mavlink.MAV_MISSION_TYPE_RALLY) == mavlink.MAV_MISSION_ACCEPTED
        rig.upload(survey_mission())
        # (the report follows "ready" on the ground link: waited for, not read at once)
        kept = rig.qgc.wait(lambda m: m.get_type() == "STATUSTEXT" and "kept, not acted on" in m.text, 5.0, 0)
        assert kept is not None, rig.qgc.texts()
        assert rig.qgc.start_mission(), ("QGC: Unable to start mission", rig.manager.events)
        assert rig.manager.wait_state(["complete", "aborted"], 60), rig.manager.events
        assert rig.manager.state == "complete" and rig.manager.flight.satisfied, rig.manager.events
    finally:
        rig.close()
