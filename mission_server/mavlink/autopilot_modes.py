"""PX4's and ArduCopter's custom flight modes: the autopilot numbers MAVLink itself has no enum for.

A PX4 vehicle puts its flight mode in the 32-bit ``custom_mode`` of HEARTBEAT, and takes one
in MAV_CMD_DO_SET_MODE (param1 = base mode with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 =
main mode, param3 = sub mode). The numbers are those of PX4's
``src/modules/commander/px4_custom_mode.h``: ``enum PX4_CUSTOM_MAIN_MODE`` (the main modes,
from 1) and ``enum PX4_CUSTOM_SUB_MODE_AUTO`` (the sub modes of AUTO, from 1; 0 = none). Its
``union px4_custom_mode`` lays the 32 bits out as (reserved 16 bits, main_mode byte, sub_mode
byte), so ``custom_mode = main << 16 | sub << 24``.

ArduCopter (``MAV_AUTOPILOT_ARDUPILOTMEGA``) puts the plain number of its mode, from
``ArduCopter/mode.h`` (``enum class Mode::Number``), in ``custom_mode`` and takes it in
DO_SET_MODE's param2 (param1 with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param3 unused).

Every other MAVLink number (commands, results, flags, frames, severities, message ids) comes
from pymavlink's enums (``mission_server.mavlink.links.mavlink``).
"""

from __future__ import annotations

__all__ = [
    "PX4_MAIN_MANUAL",
    "PX4_MAIN_ALTCTL",
    "PX4_MAIN_POSCTL",
    "PX4_MAIN_AUTO",
    "PX4_MAIN_ACRO",
    "PX4_MAIN_OFFBOARD",
    "PX4_MAIN_STABILIZED",
    "PX4_SUB_AUTO_READY",
    "PX4_SUB_AUTO_TAKEOFF",
    "PX4_SUB_AUTO_LOITER",
    "PX4_SUB_AUTO_MISSION",
    "PX4_SUB_AUTO_RTL",
    "PX4_SUB_AUTO_LAND",
    "COPTER_STABILIZE",
    "COPTER_ALT_HOLD",
    "COPTER_AUTO",
    "COPTER_GUIDED",
    "COPTER_LOITER",
    "COPTER_RTL",
    "COPTER_LAND",
    "COPTER_POSHOLD",
    "COPTER_BRAKE",
    "COPTER_SMART_RTL",
    "COPTER_MODE_NAMES",
    "px4_modes_of",
    "px4_custom_mode",
]

# enum PX4_CUSTOM_MAIN_MODE
PX4_MAIN_MANUAL = 1      # PX4_CUSTOM_MAIN_MODE_MANUAL
PX4_MAIN_ALTCTL = 2      # PX4_CUSTOM_MAIN_MODE_ALTCTL: altitude control
PX4_MAIN_POSCTL = 3      # PX4_CUSTOM_MAIN_MODE_POSCTL: position control
PX4_MAIN_AUTO = 4        # PX4_CUSTOM_MAIN_MODE_AUTO: the autopilot flies (see the sub modes)
PX4_MAIN_ACRO = 5        # PX4_CUSTOM_MAIN_MODE_ACRO
PX4_MAIN_OFFBOARD = 6    # PX4_CUSTOM_MAIN_MODE_OFFBOARD: setpoints from a companion computer
PX4_MAIN_STABILIZED = 7  # PX4_CUSTOM_MAIN_MODE_STABILIZED

# enum PX4_CUSTOM_SUB_MODE_AUTO (with PX4_MAIN_AUTO)
PX4_SUB_AUTO_READY = 1    # PX4_CUSTOM_SUB_MODE_AUTO_READY
PX4_SUB_AUTO_TAKEOFF = 2  # PX4_CUSTOM_SUB_MODE_AUTO_TAKEOFF
PX4_SUB_AUTO_LOITER = 3   # PX4_CUSTOM_SUB_MODE_AUTO_LOITER: hold position ("Hold" in QGroundControl)
PX4_SUB_AUTO_MISSION = 4  # PX4_CUSTOM_SUB_MODE_AUTO_MISSION: fly the uploaded mission
PX4_SUB_AUTO_RTL = 5      # PX4_CUSTOM_SUB_MODE_AUTO_RTL: return to launch
PX4_SUB_AUTO_LAND = 6     # PX4_CUSTOM_SUB_MODE_AUTO_LAND

# ArduCopter's enum class Mode::Number (the ones the server meets; the table names them all up to 27)
COPTER_STABILIZE = 0   # manual angle, manual throttle
COPTER_ALT_HOLD = 2    # manual angle, automatic throttle
COPTER_AUTO = 3        # the autopilot flies its own on-board mission
COPTER_GUIDED = 4      # position / velocity targets from a ground station or companion computer
COPTER_LOITER = 5      # hold position, the pilot's sticks move it
COPTER_RTL = 6         # return to launch
COPTER_LAND = 9        # land where it is
COPTER_POSHOLD = 16    # position hold, pilot controlled
COPTER_BRAKE = 17      # stop at once and hold, no pilot input
COPTER_SMART_RTL = 21  # return along the path flown

#: ArduCopter mode number -> name as ground stations show it
COPTER_MODE_NAMES = {
    0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL", 7: "CIRCLE",
    9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE", 16: "POSHOLD", 17: "BRAKE", 18: "THROW",
    19: "AVOID_ADSB", 20: "GUIDED_NOGPS", 21: "SMART_RTL", 22: "FLOWHOLD", 23: "FOLLOW", 24: "ZIGZAG",
    25: "SYSTEMID", 26: "AUTOROTATE", 27: "AUTO_RTL",
}


def px4_modes_of(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 HEARTBEAT.custom_mode (bytes 2 and 3)."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


def px4_custom_mode(main: int, sub: int) -> int:
    """HEARTBEAT.custom_mode of PX4's (main, sub) mode (the inverse of :func:`px4_modes_of`)."""
    return ((int(main) & 0xFF) << 16) | ((int(sub) & 0xFF) << 24)
