"""PX4 custom flight modes as they travel in HEARTBEAT.custom_mode and MAV_CMD_DO_SET_MODE.

PX4 packs its mode into the 32-bit custom_mode as bytes (reserved, reserved, main, sub):
``custom_mode = main << 16 | sub << 24``; DO_SET_MODE carries base mode flags in param1
(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED set), the main mode in param2 and the sub mode in
param3. These are the values MAVSDK and QGroundControl use for a MAV_AUTOPILOT_PX4 vehicle.
"""

from __future__ import annotations

from sitl_stubs.sim import FlightMode

# PX4's src/modules/commander/px4_custom_mode.h (MAVLink has no enum for these). The stub keeps
# its own table: sitl_stubs stands for the vehicle and does not import the server's packages.
# enum PX4_CUSTOM_MAIN_MODE
MAIN_MANUAL = 1      # PX4_CUSTOM_MAIN_MODE_MANUAL
MAIN_ALTCTL = 2      # PX4_CUSTOM_MAIN_MODE_ALTCTL
MAIN_POSCTL = 3      # PX4_CUSTOM_MAIN_MODE_POSCTL
MAIN_AUTO = 4        # PX4_CUSTOM_MAIN_MODE_AUTO
MAIN_ACRO = 5        # PX4_CUSTOM_MAIN_MODE_ACRO
MAIN_OFFBOARD = 6    # PX4_CUSTOM_MAIN_MODE_OFFBOARD
MAIN_STABILIZED = 7  # PX4_CUSTOM_MAIN_MODE_STABILIZED
MAIN_RATTITUDE = 8   # PX4_CUSTOM_MAIN_MODE_RATTITUDE_LEGACY
# enum PX4_CUSTOM_SUB_MODE_AUTO
SUB_AUTO_READY = 1    # PX4_CUSTOM_SUB_MODE_AUTO_READY
SUB_AUTO_TAKEOFF = 2  # PX4_CUSTOM_SUB_MODE_AUTO_TAKEOFF
SUB_AUTO_LOITER = 3   # PX4_CUSTOM_SUB_MODE_AUTO_LOITER
SUB_AUTO_MISSION = 4  # PX4_CUSTOM_SUB_MODE_AUTO_MISSION
SUB_AUTO_RTL = 5      # PX4_CUSTOM_SUB_MODE_AUTO_RTL
SUB_AUTO_LAND = 6     # PX4_CUSTOM_SUB_MODE_AUTO_LAND

#: the stub's modes -> (main, sub)
PX4_MODES: dict[FlightMode, tuple[int, int]] = {
    FlightMode.HOLD: (MAIN_AUTO, SUB_AUTO_LOITER),
    FlightMode.MISSION: (MAIN_AUTO, SUB_AUTO_MISSION),
    FlightMode.TAKEOFF: (MAIN_AUTO, SUB_AUTO_TAKEOFF),
    FlightMode.LAND: (MAIN_AUTO, SUB_AUTO_LAND),
    FlightMode.RTL: (MAIN_AUTO, SUB_AUTO_RTL),
    FlightMode.OFFBOARD: (MAIN_OFFBOARD, 0),
}
_FROM_PX4 = {v: k for k, v in PX4_MODES.items()}

#: PX4 modes that need a pilot with a radio: refused by the stub
MANUAL_MAIN_MODES = {MAIN_MANUAL: "MANUAL", MAIN_ALTCTL: "ALTCTL", MAIN_POSCTL: "POSCTL",
                     MAIN_ACRO: "ACRO", MAIN_STABILIZED: "STABILIZED",
                     MAIN_RATTITUDE: "RATTITUDE"}


def custom_mode(mode: FlightMode) -> int:
    """HEARTBEAT.custom_mode of ``mode``."""
    main, sub = PX4_MODES[mode]
    return (main << 16) | (sub << 24)


def decode_custom_mode(value: int) -> tuple[int, int]:
    """(main, sub) of a HEARTBEAT.custom_mode."""
    return (value >> 16) & 0xFF, (value >> 24) & 0xFF


def mode_from_px4(main: int, sub: int) -> FlightMode | None:
    """The stub mode for a PX4 (main, sub) pair, None if the stub has no such mode.
    OFFBOARD ignores the sub mode; AUTO with sub mode 0 or READY means HOLD."""
    if main == MAIN_OFFBOARD:
        return FlightMode.OFFBOARD
    if main == MAIN_AUTO and sub in (0, SUB_AUTO_READY):
        return FlightMode.HOLD
    return _FROM_PX4.get((main, sub))
