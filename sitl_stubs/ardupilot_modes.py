"""ArduCopter's face for the stub vehicle: its mode numbers and :class:`ArduCopterDialect`, the
rules ArduCopter applies to mode changes, arming, take-off and setpoints, on top of the stub's
simulation (:class:`~sitl_stubs.sim.VehicleSim`, whose own modes stay PX4-like).

ArduCopter puts the plain number of its mode (``ArduCopter/mode.h``, ``enum class
Mode::Number``) in HEARTBEAT.custom_mode and takes it in DO_SET_MODE's param2 (param1 with
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) or the SET_MODE message. What the dialect does, as
ArduCopter does (``GCS_Mavlink.cpp``, ``mode_guided.cpp``, ``AP_Arming_Copter.cpp``):

- boots in STABILIZE; GUIDED, LOITER, BRAKE, LAND, RTL are flown (GUIDED, LOITER and BRAKE
  hold where the vehicle is until told more), AUTO is refused (no on-board mission), the
  manual modes (STABILIZE, ALT_HOLD, ...) are taken only while disarmed (the stub has no pilot);
  a refused mode change is MAV_RESULT_FAILED;
- arming only in a mode that allows it (not in AUTO, RTL, LAND, BRAKE): "Arm: Mode not armable",
  MAV_RESULT_FAILED;
- MAV_CMD_NAV_TAKEOFF only armed, landed and in GUIDED, param7 the altitude in metres *above
  home* (the take-off stays in GUIDED); else MAV_RESULT_FAILED;
- SET_POSITION_TARGET_* only in GUIDED (ignored in every other mode, and on the ground before
  the take-off); a position target is kept, and without new targets for GUID_TIMEOUT (3 s)
  the vehicle stops at the last position target and holds there, still in GUIDED.
"""

from __future__ import annotations

import math

from pymavlink import mavutil

from sitl_stubs.sim import FlightMode, Severity, VehicleSim

mavlink = mavutil.mavlink

# ArduCopter/mode.h, enum class Mode::Number (the stub keeps its own table: it does not import the server)
STABILIZE = 0
ACRO = 1
ALT_HOLD = 2
AUTO = 3
GUIDED = 4
LOITER = 5
RTL = 6
CIRCLE = 7
LAND = 9
DRIFT = 11
SPORT = 13
POSHOLD = 16
BRAKE = 17
SMART_RTL = 21

MODE_NAMES = {STABILIZE: "STABILIZE", ACRO: "ACRO", ALT_HOLD: "ALT_HOLD", AUTO: "AUTO", GUIDED: "GUIDED",
              LOITER: "LOITER", RTL: "RTL", CIRCLE: "CIRCLE", LAND: "LAND", DRIFT: "DRIFT", SPORT: "SPORT",
              POSHOLD: "POSHOLD", BRAKE: "BRAKE", SMART_RTL: "SMART_RTL"}

#: modes a pilot flies with the sticks: the stub takes them only disarmed
MANUAL_MODES = frozenset({STABILIZE, ACRO, ALT_HOLD, DRIFT, SPORT, POSHOLD})
#: modes ArduCopter arms in (Mode::allows_arming)
ARMABLE_MODES = frozenset({STABILIZE, ACRO, ALT_HOLD, GUIDED, LOITER, DRIFT, SPORT, POSHOLD})
#: modes that hold where the vehicle is in the stub
HOLD_MODES = frozenset({GUIDED, LOITER, BRAKE})

#: ArduCopter's GUID_TIMEOUT default, seconds
GUID_TIMEOUT = 3.0

#: ArduCopter version reported in AUTOPILOT_VERSION: 4.5.7 official (major, minor, patch, type)
FLIGHT_SW_VERSION = (4 << 24) | (5 << 16) | (7 << 8) | 255

#: MAV_TYPEs ArduCopter reports (its dialect is the multicopter's)
COPTER_TYPES = frozenset({mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_TYPE_HEXAROTOR, mavlink.MAV_TYPE_OCTOROTOR,
                          mavlink.MAV_TYPE_TRICOPTER, mavlink.MAV_TYPE_COAXIAL, mavlink.MAV_TYPE_HELICOPTER,
                          mavlink.MAV_TYPE_DECAROTOR, mavlink.MAV_TYPE_DODECAROTOR})


class ArduCopterDialect:
    """ArduCopter's mode, arming, take-off and setpoint rules over ``sim`` (module docstring).
    Called by the stub under its lock; STATUSTEXTs go to ``sim.messages``."""

    def __init__(self, sim: VehicleSim) -> None:
        if not sim.aerial:
            raise ValueError("the ArduPilot dialect is ArduCopter's: use --model quadrotor")
        self.sim = sim
        self.mode = STABILIZE
        sim.offboard_timeout = GUID_TIMEOUT
        sim.setpoint_loss_holds_in_mode = True

    def _say(self, severity: Severity, text: str) -> None:
        self.sim.messages.append((int(severity), text))

    # -- what the HEARTBEAT says
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode: the ArduCopter mode (a landing or return the sim started is seen)."""
        sm = self.sim.mode
        if sm == FlightMode.LAND and self.mode not in (LAND, RTL):
            self.mode = LAND
        elif sm == FlightMode.RTL:
            self.mode = RTL
        return self.mode

    def base_mode(self) -> int:
        """HEARTBEAT.base_mode as ArduCopter computes it (GCS_MAVLINK_Copter::base_mode)."""
        base = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
        if self.custom_mode() in (AUTO, RTL, LOITER, GUIDED, CIRCLE, POSHOLD, BRAKE, SMART_RTL):
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.sim.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return base

    def mode_name(self) -> str:
        return MODE_NAMES.get(self.custom_mode(), f"mode {self.mode}")

    # -- commands
    def set_mode(self, base: int, number: int) -> int:
        """DO_SET_MODE / SET_MODE: MAV_RESULT."""
        R, s = mavlink, self.sim
        if not base & R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return R.MAV_RESULT_FAILED
        name = MODE_NAMES.get(number)
        if name is None:
            self._say(Severity.WARNING, f"Mode change failed: unknown mode {number}")
            return R.MAV_RESULT_FAILED
        if number == self.custom_mode():
            return R.MAV_RESULT_ACCEPTED
        if number == AUTO:
            self._say(Severity.WARNING, "Mode change failed: AUTO has no mission on board")
            return R.MAV_RESULT_FAILED
        if number in MANUAL_MODES:
            if s.armed:
                self._say(Severity.WARNING, f"Mode change failed: {name} needs a pilot")
                return R.MAV_RESULT_FAILED
            s.set_mode(FlightMode.HOLD)
        elif number in HOLD_MODES:
            s.set_mode(FlightMode.HOLD)
        elif number == LAND:
            s.land()
        elif number in (RTL, SMART_RTL):
            s.return_to_launch()
        else:  # CIRCLE
            self._say(Severity.WARNING, f"Mode change failed: {name} is not flown by the stub")
            return R.MAV_RESULT_FAILED
        self.mode = number
        return R.MAV_RESULT_ACCEPTED

    def arm(self) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM (arm): MAV_RESULT."""
        if self.sim.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if self.custom_mode() not in ARMABLE_MODES:
            self._say(Severity.CRITICAL, "Arm: Mode not armable")
            return mavlink.MAV_RESULT_FAILED
        ok, _ = self.sim.arm()
        return mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_FAILED

    def takeoff(self, altitude: float) -> int:
        """MAV_CMD_NAV_TAKEOFF, ``altitude`` m above home: MAV_RESULT."""
        s = self.sim
        if not s.armed or self.custom_mode() != GUIDED or not s.on_ground:
            return mavlink.MAV_RESULT_FAILED
        if not (math.isfinite(altitude) and altitude > 0.1):
            return mavlink.MAV_RESULT_FAILED
        ok, _ = s.takeoff(altitude)
        return mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_FAILED

    def takes_setpoints(self) -> bool:
        """A position target is flown now: in GUIDED, armed and off the ground (a take-off under
        way is replaced by the target, as ArduCopter's GUIDED does)."""
        s = self.sim
        return self.custom_mode() == GUIDED and s.armed and not s.on_ground

    def setpoint(self, sp) -> None:
        """A SET_POSITION_TARGET_*: flown in GUIDED, ignored otherwise."""
        if not self.takes_setpoints():
            return
        self.sim.set_setpoint(sp)
        if self.sim.mode != FlightMode.OFFBOARD:
            self.sim.set_mode(FlightMode.OFFBOARD)

    def command(self, cmd: int, p: list) -> int | None:
        """The MAV_RESULT of a command ArduCopter answers its own way, None for the stub's
        common handling (disarm, message intervals and requests, DO_REPOSITION in GUIDED)."""
        R = mavlink
        custom = R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if cmd == R.MAV_CMD_COMPONENT_ARM_DISARM and p[0] >= 0.5:
            return self.arm()
        if cmd == R.MAV_CMD_NAV_TAKEOFF:
            return self.takeoff(p[6])
        if cmd == R.MAV_CMD_DO_SET_MODE:
            n = p[1]
            return self.set_mode(int(p[0]) if math.isfinite(p[0]) else 0, int(n) if math.isfinite(n) else -1)
        if cmd == R.MAV_CMD_NAV_LAND:
            return self.set_mode(custom, LAND)
        if cmd == R.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self.set_mode(custom, RTL)
        if cmd == R.MAV_CMD_NAV_LOITER_UNLIM:
            return self.set_mode(custom, LOITER)
        if cmd == R.MAV_CMD_MISSION_START:
            return self.set_mode(custom, AUTO)
        if cmd == R.MAV_CMD_NAV_GUIDED_ENABLE:
            return R.MAV_RESULT_UNSUPPORTED
        if cmd == R.MAV_CMD_DO_REPOSITION and self.custom_mode() != GUIDED \
                and not (math.isfinite(p[1]) and int(p[1]) & R.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE):
            return R.MAV_RESULT_FAILED
        if cmd == R.MAV_CMD_DO_REPOSITION:
            self.mode = GUIDED
        return None
