"""The flight mode a ground station sees while the server flies: :class:`MissionModeView`.

The server flies a mission with the vehicle in PX4's OFFBOARD, but to a ground station the
vehicle is flying its mission, as PX4 itself would be in AUTO.MISSION. QGroundControl starts
a PX4 mission by asking for AUTO.MISSION (the SET_MODE message) and then watches the
HEARTBEAT for that mode; it offers Pause only in a mission, and Continue Mission only out of
one. So the relayed HEARTBEAT says:

* ``starting`` (a start by the SET_MODE message was taken: planning, arming, take-off,
  warm-up): AUTO.MISSION while the vehicle is in a mode the manager drives it through (AUTO
  with no sub mode, READY, LOITER, TAKEOFF or MISSION, or OFFBOARD), since QGroundControl
  checks for it within 3 x 1.3 s and then arms; the first OFFBOARD seen makes it ``flying``;
* ``flying`` (also the start of any other flight: MISSION_START, DO_SET_MODE, a resume after
  a restart): AUTO.MISSION while the vehicle is in OFFBOARD;
* ``paused``: AUTO.LOITER (QGroundControl's "Hold") while the vehicle is in OFFBOARD;
* otherwise, and in any other vehicle mode, the vehicle's true mode (a failsafe, a person's
  mode change, the landing at the end are seen as they are).

Only a PX4 vehicle's mode is rewritten (the autopilot profile's ``shows_mission_mode``). An
ArduCopter is shown in GUIDED, as it is: Mission Planner and QGroundControl read ArduCopter's
AUTO as "flying its own on-board mission" and answer it with AUTO-mode actions (Resume and
Start Mission send DO_SET_MODE AUTO, which would hand the vehicle to its own mission
executor), while GUIDED is how both show every companion-computer flight of an ArduCopter
(reasons in :mod:`~mission_server.flight.autopilot`).
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from mission_server.flight.autopilot import AutopilotProfile
from mission_server.mavlink.autopilot_modes import (
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_SUB_AUTO_LOITER,
    PX4_SUB_AUTO_MISSION,
    PX4_SUB_AUTO_READY,
    PX4_SUB_AUTO_TAKEOFF,
)

__all__ = ["MissionModeView", "PHASES"]

PHASES = (None, "starting", "flying", "paused")

#: AUTO sub modes the vehicle passes through while the manager starts a flight
_STARTING_SUBS = frozenset({0, PX4_SUB_AUTO_READY, PX4_SUB_AUTO_LOITER, PX4_SUB_AUTO_TAKEOFF, PX4_SUB_AUTO_MISSION})


class MissionModeView:
    """The phase of the server's flight and the PX4 (main, sub) mode it shows for a vehicle
    mode (:meth:`shown`; None = show the vehicle's own). Thread-safe: the server thread asks
    at every relayed HEARTBEAT, the manager's threads set the phase.

    ``profile()``: the vehicle's autopilot profile (None: not known yet, shown as PX4); a
    profile without ``shows_mission_mode`` always shows the vehicle's own mode."""

    def __init__(self, profile: Callable[[], AutopilotProfile | None] | None = None) -> None:
        self._lock = threading.Lock()
        self._phase: str | None = None
        self._profile = profile

    @property
    def phase(self) -> str | None:
        with self._lock:
            return self._phase

    def set(self, phase: str | None) -> None:
        """``starting``, ``flying``, ``paused`` or None (the flight ended: the true mode)."""
        if phase not in PHASES:
            raise ValueError(f"unknown mission mode phase {phase!r}")
        with self._lock:
            self._phase = phase

    def start(self, eager: bool = False) -> None:
        """A flight starts: ``starting`` when ``eager`` (the SET_MODE message's start), else
        ``flying``; nothing changes when a flight is already shown."""
        with self._lock:
            if self._phase is None:
                self._phase = "starting" if eager else "flying"

    def shown(self, main: int, sub: int) -> tuple[int, int] | None:
        """The mode to show for the vehicle's (main, sub), or None for its own."""
        profile = self._profile() if self._profile is not None else None
        if profile is not None and not profile.shows_mission_mode:
            return None
        with self._lock:
            phase = self._phase
            if phase == "starting" and main == PX4_MAIN_OFFBOARD:
                self._phase = phase = "flying"
        if phase == "starting" and (main == PX4_MAIN_OFFBOARD or (main == PX4_MAIN_AUTO and sub in _STARTING_SUBS)):
            return PX4_MAIN_AUTO, PX4_SUB_AUTO_MISSION
        if phase == "flying" and main == PX4_MAIN_OFFBOARD:
            return PX4_MAIN_AUTO, PX4_SUB_AUTO_MISSION
        if phase == "paused" and main == PX4_MAIN_OFFBOARD:
            return PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER
        return None
