"""How the manager drives each autopilot: :class:`AutopilotProfile`, one per autopilot the server
flies (:data:`PX4`, :data:`ARDUPILOT`), chosen from HEARTBEAT.autopilot by :func:`profile_for`.

A profile says, in the autopilot's own numbers:

* how HEARTBEAT.custom_mode reads as a (main, sub) pair (PX4: bytes 2 and 3; ArduCopter: the
  mode number, sub 0), and how DO_SET_MODE asks for one (param1 the base mode with
  MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, then PX4's main/sub or ArduCopter's number);
* the mode setpoints are flown in: PX4's OFFBOARD (entered only after more than a second of
  setpoints, left by COM_OF_LOSS_T without them) or ArduCopter's GUIDED (entered before arming:
  ArduCopter takes off only in GUIDED, LOITER or POSHOLD, and takes setpoints only in GUIDED;
  without new targets it stops after GUID_TIMEOUT and stays in GUIDED);
* the holds, in order: PX4's AUTO.LOITER; ArduCopter's BRAKE (stops at once, holds without
  pilot input) then LOITER once stopped (the pilot can move it, and the ground station shows
  the hold a pilot expects);
* the take-off altitude's frame: PX4 reads MAV_CMD_NAV_TAKEOFF's param7 as AMSL, ArduCopter
  as metres above home;
* what the relayed HEARTBEAT shows while the server flies (:mod:`~mission_server.flight.mission_mode`):
  the autopilot's own mission mode (PX4 AUTO.MISSION, ArduCopter AUTO) and its pause (PX4
  AUTO.LOITER, QGroundControl's Hold; ArduCopter BRAKE, QGroundControl's pause for a copter), so
  that a ground station offers and checks what it does for that autopilot's own mission. The
  server answers those modes itself (the mission mode is the start or the resume, ArduCopter's
  BRAKE the pause); they never reach the vehicle, which stays in its setpoint mode.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from mission_server.mavlink.autopilot_modes import (
    COPTER_ALT_HOLD,
    COPTER_AUTO,
    COPTER_BRAKE,
    COPTER_GUIDED,
    COPTER_LOITER,
    COPTER_MODE_NAMES,
    COPTER_STABILIZE,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_SUB_AUTO_LOITER,
    PX4_SUB_AUTO_MISSION,
    PX4_SUB_AUTO_READY,
    PX4_SUB_AUTO_TAKEOFF,
    px4_modes_of,
)
from mission_server.mavlink.links import mavlink

__all__ = ["AutopilotProfile", "PX4", "ARDUPILOT", "START_PAIR_WINDOW", "StartPair", "profile_for", "autopilot_name",
           "refusal"]

Mode = tuple[int, int]


@dataclass(frozen=True)
class AutopilotProfile:
    """One autopilot's modes and habits (module docstring)."""

    name: str
    autopilot: int                  # MAV_AUTOPILOT_*
    setpoint_mode: Mode             # the mode the server flies setpoints in
    hold_modes: tuple[Mode, ...]    # the holds, asked for in this order
    setpoint_mode_before_arming: bool
    takeoff_amsl: bool              # MAV_CMD_NAV_TAKEOFF param7 AMSL (else above home)
    needs_warmup: bool              # setpoints must stream before the setpoint mode is asked for
    mission_shown: Mode             # the mode the ground station sees while the server flies
    paused_shown: Mode              # ... while the server holds the vehicle paused
    starting_modes: frozenset[Mode]  # vehicle modes of a start (before the setpoint mode) shown as the mission
    own_holds: frozenset[Mode]      # the autopilot's own holds (its failsafe's, a person's): taken back from

    def decode(self, custom_mode: int) -> Mode:
        """(main, sub) of HEARTBEAT.custom_mode."""
        if self.autopilot == mavlink.MAV_AUTOPILOT_PX4:
            return px4_modes_of(custom_mode)
        return int(custom_mode) & 0xFFFFFFFF, 0

    def set_mode_params(self, mode: Mode) -> tuple[float, float, float]:
        """DO_SET_MODE param1..param3 for ``mode``."""
        main, sub = mode
        custom = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        if self.autopilot == mavlink.MAV_AUTOPILOT_PX4:
            return custom, float(main), float(sub)
        return custom, float(main), 0.0

    def in_setpoint_mode(self, mode: Mode) -> bool:
        """The vehicle is in the mode that flies the server's setpoints."""
        if self.autopilot == mavlink.MAV_AUTOPILOT_PX4:
            return mode[0] == self.setpoint_mode[0]
        return mode == self.setpoint_mode

    def in_own_hold(self, mode: Mode) -> bool:
        """The vehicle holds by itself (PX4: AUTO with no sub mode, READY or LOITER; ArduCopter:
        BRAKE or LOITER), so the manager may take it back after a link outage or a restart."""
        return tuple(mode) in self.own_holds

    def mode_name(self, mode: Mode) -> str:
        """The mode as a log or STATUSTEXT says it (``PX4 mode 4/3``, ``ArduCopter LOITER``)."""
        if self.autopilot == mavlink.MAV_AUTOPILOT_PX4:
            return f"PX4 mode {mode[0]}/{mode[1]}"
        return f"ArduCopter {COPTER_MODE_NAMES.get(mode[0], f'mode {mode[0]}')}"


PX4 = AutopilotProfile(
    name="PX4", autopilot=mavlink.MAV_AUTOPILOT_PX4,
    setpoint_mode=(PX4_MAIN_OFFBOARD, 0), hold_modes=((PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER),),
    setpoint_mode_before_arming=False, takeoff_amsl=True, needs_warmup=True,
    mission_shown=(PX4_MAIN_AUTO, PX4_SUB_AUTO_MISSION), paused_shown=(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER),
    starting_modes=frozenset({(PX4_MAIN_AUTO, 0), (PX4_MAIN_AUTO, PX4_SUB_AUTO_READY),
                              (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER), (PX4_MAIN_AUTO, PX4_SUB_AUTO_TAKEOFF),
                              (PX4_MAIN_AUTO, PX4_SUB_AUTO_MISSION)}),
    own_holds=frozenset({(PX4_MAIN_AUTO, 0), (PX4_MAIN_AUTO, PX4_SUB_AUTO_READY),
                         (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)}))

ARDUPILOT = AutopilotProfile(
    name="ArduPilot", autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
    setpoint_mode=(COPTER_GUIDED, 0), hold_modes=((COPTER_BRAKE, 0), (COPTER_LOITER, 0)),
    setpoint_mode_before_arming=True, takeoff_amsl=False, needs_warmup=False,
    mission_shown=(COPTER_AUTO, 0), paused_shown=(COPTER_BRAKE, 0),
    starting_modes=frozenset({(COPTER_STABILIZE, 0), (COPTER_ALT_HOLD, 0), (COPTER_LOITER, 0), (COPTER_BRAKE, 0),
                              (COPTER_AUTO, 0)}),
    own_holds=frozenset({(COPTER_BRAKE, 0), (COPTER_LOITER, 0)}))

_PROFILES = {p.autopilot: p for p in (PX4, ARDUPILOT)}


def profile_for(autopilot: int) -> AutopilotProfile | None:
    """The profile of HEARTBEAT.autopilot, None for an autopilot the server does not fly."""
    return _PROFILES.get(int(autopilot))


def autopilot_name(autopilot: int) -> str:
    """``MAV_AUTOPILOT_GENERIC (0)``: pymavlink's name of the autopilot number."""
    entry = mavlink.enums["MAV_AUTOPILOT"].get(int(autopilot))
    return f"{entry.name if entry is not None else 'MAV_AUTOPILOT'} ({int(autopilot)})"


#: HEARTBEAT.type of the ArduPilot vehicles whose modes are ArduCopter's (Rover, Plane and Sub number theirs otherwise)
ARDUCOPTER_TYPES = frozenset({
    mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_TYPE_HEXAROTOR, mavlink.MAV_TYPE_OCTOROTOR, mavlink.MAV_TYPE_TRICOPTER,
    mavlink.MAV_TYPE_COAXIAL, mavlink.MAV_TYPE_HELICOPTER, mavlink.MAV_TYPE_DECAROTOR, mavlink.MAV_TYPE_DODECAROTOR})


def refusal(autopilot: int, mav_type: int = -1) -> str | None:
    """Why a mission cannot start on a vehicle with this autopilot and HEARTBEAT.type (None:
    it can; ``mav_type`` -1: not known yet, not checked)."""
    profile = profile_for(autopilot)
    if profile is ARDUPILOT and mav_type >= 0 and mav_type not in ARDUCOPTER_TYPES:
        entry = mavlink.enums["MAV_TYPE"].get(int(mav_type))
        return (f"mission refused: an ArduPilot {entry.name if entry is not None else 'MAV_TYPE'} ({mav_type}); "
                "the server flies ArduCopter's modes (multicopters and helicopters) only")
    if profile is not None:
        return None
    return (f"mission refused: the vehicle's autopilot is {autopilot_name(autopilot)}; "
            "the server flies PX4 (OFFBOARD) and ArduPilot (GUIDED) vehicles only")


#: wall seconds in which ArduPilot's MISSION_START after a start by DO_SET_MODE AUTO is that same start
START_PAIR_WINDOW = 3.0


class StartPair:
    """ArduPilot's start is a pair: ground stations (MAVSDK's ``start_mission``, QGroundControl on
    the ground) ask for AUTO (DO_SET_MODE), then send MAV_CMD_MISSION_START, as ArduCopter only
    begins its mission in AUTO on MISSION_START. The server takes the mode as the start; the
    MISSION_START from the same ground station within :data:`START_PAIR_WINDOW` s is the same
    request and gets ACCEPTED, not "a mission is already starting". Thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._taken: tuple[float, tuple[int, int]] | None = None  # (monotonic time, ground station)

    def note(self, profile: AutopilotProfile | None, command: int, result: int, src: tuple[int, int]) -> None:
        """A start request and its answer: an ArduPilot start by DO_SET_MODE taken is remembered."""
        with self._lock:
            if profile is ARDUPILOT and command == mavlink.MAV_CMD_DO_SET_MODE and result in (
                    mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_IN_PROGRESS):
                self._taken = (time.monotonic(), src)

    def completes(self, profile: AutopilotProfile | None, command: int, src: tuple[int, int]) -> bool:
        """This MISSION_START is the second half of a start already taken (once)."""
        with self._lock:
            taken, self._taken = self._taken, None if command == mavlink.MAV_CMD_MISSION_START else self._taken
            return (profile is ARDUPILOT and command == mavlink.MAV_CMD_MISSION_START and taken is not None
                    and taken[1] == src and time.monotonic() - taken[0] < START_PAIR_WINDOW)
