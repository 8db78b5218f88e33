"""QGroundControl's way of flying an ArduCopter mission, against ``serve``'s server and the
stub's ArduCopter dialect (``--autopilot ardupilot``).

The ground station does what QGroundControl 4.x does for an ArduCopter (APMFirmwarePlugin,
ArduCopterFirmwarePlugin, FirmwarePlugin::_setFlightModeAndValidate): Start Mission on the
ground asks for GUIDED (the SET_MODE message; base MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
custom_mode the mode number) and checks the HEARTBEAT (3 tries of 1.3 s), arms and checks,
then sends MAV_CMD_MISSION_START; Pause asks for BRAKE (``pauseVehicle``: SET_MODE, no
check); Continue Mission in the air asks for AUTO and checks the HEARTBEAT; QGC counts the
vehicle as flying when it is armed and its system status is ACTIVE. The server answers AUTO
(start, resume) and BRAKE (pause) itself while it flies; the vehicle stays in GUIDED. The
ground station is shown AUTO while the server flies and BRAKE while it holds the vehicle
paused, so QGC offers what it offers on an ArduCopter's own mission. Every wait is bounded.
"""

from __future__ import annotations

import time

import pytest

from mission_server.mavlink.autopilot_modes import COPTER_AUTO, COPTER_BRAKE, COPTER_GUIDED, COPTER_LAND
from tests.loopback import one_task_mission
from tests.test_qgc_flow import QgcRig, QgcStation, demo_settings, mavlink, two_task_mission
from tests.test_qgc_uploads import survey_fence, survey_mission, survey_rally

CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


class ApmQgcStation(QgcStation):
    """QGroundControl with an ArduCopter (module docstring)."""

    AUTOPILOT = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA

    def flying(self) -> bool:
        """APMFirmwarePlugin::_handleIncomingHeartbeat: armed and MAV_STATE_ACTIVE."""
        hb = self.heartbeat
        return self.armed() and hb is not None and hb.system_status == mavlink.MAV_STATE_ACTIVE

    def set_mode_and_validate(self, number: int) -> bool:
        """FirmwarePlugin::_setFlightModeAndValidate: SET_MODE, then 13 x 100 ms watching the
        HEARTBEAT, 3 tries."""
        if self.custom_mode() == number:
            return True
        for _ in range(3):
            base = (int(self.heartbeat.base_mode) & ~mavlink.MAV_MODE_FLAG_DECODE_POSITION_CUSTOM_MODE) | CUSTOM
            self.conn.mav.set_mode_send(1, base, number)
            t_end = time.monotonic() + 1.3
            while time.monotonic() < t_end:
                if self.custom_mode() == number:
                    return True
                time.sleep(0.1)
        return False

    def start_mission(self) -> bool:
        """APMFirmwarePlugin::startMission for a copter. False: "Unable to start mission"."""
        if self.flying():
            return self.set_mode_and_validate(COPTER_AUTO)
        if not self.armed():
            if not self.set_mode_and_validate(COPTER_GUIDED):
                return False
            self.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            t_end = time.monotonic() + 1.0
            while time.monotonic() < t_end and not self.armed():
                time.sleep(0.1)
            if not self.armed():
                return False
        ack = self.command(mavlink.MAV_CMD_MISSION_START, 0, 0)
        return ack is not None and ack.result in (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_IN_PROGRESS)

    def pause(self):
        """ArduCopterFirmwarePlugin::pauseVehicle: setFlightMode("Brake"), not checked."""
        base = (int(self.heartbeat.base_mode) & ~mavlink.MAV_MODE_FLAG_DECODE_POSITION_CUSTOM_MODE) | CUSTOM
        self.conn.mav.set_mode_send(1, base, COPTER_BRAKE)


def apm_rig(**settings) -> QgcRig:
    return QgcRig(demo_settings(**settings), station=ApmQgcStation, autopilot="ardupilot")


def wait_guided_flight(rig: QgcRig, timeout: float) -> None:
    """Until the vehicle flies the server's setpoints (GUIDED, off the ground) and the mode
    view says ``flying``."""
    deadline = time.monotonic() + timeout

    def flying() -> bool:
        return (rig.stub.custom_mode == COPTER_GUIDED and rig.manager.mode_view.phase == "flying"
                and rig.manager.state == "flying" and -rig.stub.position_ned[2] > 0.5)

    while not flying() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert flying(), (rig.stub.custom_mode, rig.manager.mode_view.phase, rig.manager.events)


def next_heartbeat(rig: QgcRig, timeout: float = 3.0):
    n = len(rig.qgc.msgs)
    return rig.qgc.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
                        and m.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, timeout, n)


def test_qgc_survey_flies_on_an_arducopter_shown_as_auto():
    """QGC's survey (camera items, waypoints with its default hold 0, a fence with its return
    point, a rally point) uploads unchanged, Start Mission (GUIDED, arm, MISSION_START) flies
    it in GUIDED, QGC sees AUTO meanwhile and LAND at the end; set-current is DENIED with the
    reason; nothing asks the vehicle for AUTO."""
    rig = apm_rig()
    try:
        assert rig.qgc.upload(survey_fence(), mavlink.MAV_MISSION_TYPE_FENCE) == mavlink.MAV_MISSION_ACCEPTED
        assert rig.qgc.upload(survey_rally(), mavlink.MAV_MISSION_TYPE_RALLY) == mavlink.MAV_MISSION_ACCEPTED
        rig.upload(survey_mission())
        # (the report follows "ready" on the ground link: waited for, not read at once)
        kept = rig.qgc.wait(lambda m: m.get_type() == "STATUSTEXT" and "kept, not acted on" in m.text, 5.0, 0)
        assert kept is not None, rig.qgc.texts()
        assert rig.qgc.start_mission(), ("QGC: Unable to start mission", rig.manager.events, rig.qgc.texts())
        wait_guided_flight(rig, 20)
        hb = next_heartbeat(rig)
        assert hb is not None and hb.custom_mode == COPTER_AUTO and rig.stub.custom_mode == COPTER_GUIDED, hb
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        n = len(rig.qgc.msgs)
        ack = rig.qgc.command(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 6)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_DENIED, ack
        assert rig.qgc.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text.startswith("Set current 6 refused"),
                            2, n) is not None
        assert rig.manager.wait_state(["complete", "aborted"], 60), rig.manager.events
        assert rig.manager.state == "complete", (rig.manager.events, rig.qgc.texts())
        deadline = time.monotonic() + 15
        while rig.stub.armed and time.monotonic() < deadline:
            time.sleep(0.05)
        hb = next_heartbeat(rig)
        assert hb is not None and hb.custom_mode == COPTER_LAND, hb  # the true mode once the server is done
        asked = [int(c.param2) for _, c in rig.commands if c.command == mavlink.MAV_CMD_DO_SET_MODE]
        assert COPTER_AUTO not in asked and rig.stub.custom_mode == COPTER_LAND, asked  # AUTO never reached it
        assert not any("aborted" in t for t in rig.qgc.texts()), rig.qgc.texts()
    finally:
        rig.close()


@pytest.mark.slow
def test_qgc_pause_of_an_arducopter_holds_in_guided_and_continue_replans_the_rest():
    """Pause (BRAKE) is the server's: the vehicle stays in GUIDED and holds, QGC sees BRAKE
    (its paused state) and MISSION_CURRENT PAUSED; Continue Mission (AUTO, checked) resumes
    and the rest is flown."""
    rig = apm_rig()
    try:
        rig.upload(two_task_mission())
        assert rig.qgc.start_mission(), (rig.manager.events, rig.qgc.texts())
        wait_guided_flight(rig, 20)
        time.sleep(1.0)
        n = len(rig.qgc.msgs)
        rig.qgc.pause()
        assert rig.qgc.wait(lambda m: m.get_type() == "MISSION_CURRENT"
                            and m.mission_state == mavlink.MISSION_STATE_PAUSED, 3, n) is not None, rig.manager.events
        time.sleep(1.0)  # braking
        hb = next_heartbeat(rig)
        assert hb is not None and hb.custom_mode == COPTER_BRAKE and rig.stub.custom_mode == COPTER_GUIDED, hb
        assert rig.held_spread(2.0) < 0.3
        assert rig.manager.state == "flying"
        n = len(rig.qgc.msgs)
        assert rig.qgc.flying() and rig.qgc.start_mission(), ("QGC: Unable to continue", rig.manager.events)
        rig.assert_resumed_to_the_end(n, {"T1", "T2"})
    finally:
        rig.close()


def test_brake_from_qgc_when_the_server_flies_nothing_goes_to_the_vehicle():
    """Before any flight BRAKE is not the server's: the SET_MODE reaches the vehicle (which,
    disarmed on the ground, brakes as ArduCopter does)."""
    rig = apm_rig()
    try:
        rig.upload(one_task_mission(2.5, 1.0))
        rig.qgc.pause()
        deadline = time.monotonic() + 3
        while rig.stub.custom_mode != COPTER_BRAKE and time.monotonic() < deadline:
            time.sleep(0.05)
        assert rig.stub.custom_mode == COPTER_BRAKE and rig.manager.state == "ready", rig.manager.state
    finally:
        rig.close()
