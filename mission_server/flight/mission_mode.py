"""The flight mode a ground station sees while the server flies: :class:`MissionModeView`.

The server flies a mission with the vehicle in its setpoint mode (PX4's OFFBOARD, ArduCopter's
GUIDED), but to a ground station the vehicle is flying its mission, as the autopilot itself
would be in its mission mode (PX4 AUTO.MISSION, ArduCopter AUTO). A ground station offers its
mission actions from the mode it sees and checks its mode changes in the HEARTBEAT:
QGroundControl starts a PX4 mission by asking for AUTO.MISSION (the SET_MODE message) and then
watches for that mode (3 x 1.3 s); it pauses a PX4 mission with DO_REPOSITION (Hold) and an
ArduCopter by asking for BRAKE, offers Continue Mission only out of the mission mode, and
continues by asking for the mission mode again (AUTO for an ArduCopter). So the relayed
HEARTBEAT says, in the autopilot profile's numbers (``mission_shown``, ``paused_shown``):

* ``starting`` (a start by a mode change was taken, or a resume: planning, arming, take-off,
  warm-up): the mission mode while the vehicle is in the setpoint mode or a mode the manager
  drives it through (the profile's ``starting_modes``: PX4's AUTO with no sub mode, READY,
  LOITER, TAKEOFF or MISSION; ArduCopter's STABILIZE, ALT_HOLD, LOITER, BRAKE), since
  QGroundControl checks for it at once; the first setpoint mode seen makes it ``flying``;
* ``flying`` (also the start of any other flight: MISSION_START, DO_SET_MODE, a resume after
  a restart): the mission mode while the vehicle is in the setpoint mode;
* ``paused``: the pause (PX4 AUTO.LOITER, ArduCopter BRAKE) while the vehicle is in the
  setpoint mode (the server holds it there);
* otherwise, and in any other vehicle mode, the vehicle's true mode (a failsafe, a person's
  mode change, the landing at the end are seen as they are).

The modes shown are answered by the server (start, resume, pause) and never reach the
vehicle, so a ground station's mission action cannot hand the vehicle to its own on-board
mission executor.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from mission_server.flight.autopilot import PX4, AutopilotProfile

__all__ = ["MissionModeView", "PHASES"]

PHASES = (None, "starting", "flying", "paused")


class MissionModeView:
    """The phase of the server's flight and the (main, sub) mode it shows for a vehicle mode
    (:meth:`shown`; None = show the vehicle's own), in the autopilot's numbers (PX4: main and
    sub mode; ArduCopter: the mode number, sub 0). Thread-safe: the server thread asks at
    every relayed HEARTBEAT, the manager's threads set the phase.

    ``profile()``: the vehicle's autopilot profile (None: not known yet, taken as PX4)."""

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
        profile = (self._profile() if self._profile is not None else None) or PX4
        mode = (int(main), int(sub))
        flies = profile.in_setpoint_mode(mode)
        with self._lock:
            phase = self._phase
            if phase == "starting" and flies:
                self._phase = phase = "flying"
        if phase == "starting" and mode in profile.starting_modes:
            return profile.mission_shown
        if phase == "flying" and flies:
            return profile.mission_shown
        if phase == "paused" and flies:
            return profile.paused_shown
        return None
