"""What the mission manager commands the vehicle: :class:`VehicleCommander` sends
COMMAND_LONG and waits for its COMMAND_ACK (three tries), asks for the telemetry streams and
the home position, prepares a flight (arm, take off to the plan's altitude, warm up the
setpoint stream, switch to the setpoint mode), ends it (settle, then LAND or the hold) and
aborts it (the hold, MISSION_CURRENT paused). The modes, their order and the take-off's
altitude frame are the vehicle's autopilot's (:mod:`~mission_server.flight.autopilot`: PX4
OFFBOARD and AUTO.LOITER; ArduCopter GUIDED before arming, BRAKE then LOITER)."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from mission_server.flight.aborts import FlightAborted
from mission_server.flight.autopilot import PX4, AutopilotProfile, refusal
from mission_server.flight.link_watch import LinkWatch
from mission_server.flight.records import PlannedMission
from mission_server.flight.reference_output import ReferenceOutput
from mission_server.flight.setpoints import PlanReference
from mission_server.flight.settings import ManagerSettings
from mission_server.flight.status_reporter import MISSION_MODE_SUSPENDED
from mission_server.mavlink.links import mavlink

__all__ = ["VehicleCommander", "MODE_TRIES", "MODE_RETRY_WAIT"]

log = logging.getLogger(__name__)

#: a mode switch answered TEMPORARILY_REJECTED (PX4: the vehicle is not ready for it yet) is
#: asked again, up to this many times in all, this many wall seconds apart
MODE_TRIES = 4
MODE_RETRY_WAIT = 0.5


class VehicleCommander:
    """Commands to the vehicle, through ``links`` (nothing is sent into a lost link).

    ``reference``: the setpoint stream (warmed up before OFFBOARD, stopped at the end),
    ``status(severity, text)`` for STATUSTEXT, ``home()`` the mission's home (lat, lon, alt
    AMSL) or None, ``stop``: set when the server stops."""

    def __init__(self, settings: ManagerSettings, telemetry: Any, server: Any, links: LinkWatch,
                 reference: ReferenceOutput, status: Callable[[int, str], None],
                 home: Callable[[], tuple[float, float, float] | None], stop: threading.Event) -> None:
        self.settings = settings
        self.telemetry = telemetry
        self.server = server
        self.links = links
        self.reference = reference
        self._status = status
        self._home = home
        self._stop = stop
        self._intervals_asked = 0.0
        self._home_asked = -math.inf

    # -- commands
    def command(self, command: int, *params: float, tries: int = 3, what: str = "") -> int:
        """COMMAND_LONG to the vehicle; returns the MAV_RESULT (raises FlightAborted on no answer)."""
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        ts, tc = self.links.target()
        for attempt in range(tries):
            if self.links.lost:  # nothing into the void
                raise FlightAborted(f"{what or f'command {command}'}: the vehicle link is lost")
            self.telemetry.clear_ack(command)
            self.links.send_vehicle(mavlink.MAVLink_command_long_message(ts, tc, command, attempt, *p))
            result = self.telemetry.wait_ack(command, self.settings.command_timeout)
            if result is not None:
                return result
            if self._stop.is_set():
                break
        raise FlightAborted(f"{what or f'command {command}'}: no COMMAND_ACK from the vehicle")

    #: the vehicle's autopilot profile, taken from the telemetry at each flight's start, end and abort
    profile: AutopilotProfile = PX4

    def _sync_profile(self) -> AutopilotProfile:
        """The profile of the autopilot the HEARTBEAT tells (PX4's until one does)."""
        self.profile = self.telemetry.profile or PX4
        return self.profile

    def autopilot_refusal(self) -> str | None:
        """Why no mission can start on this vehicle's autopilot (None: it can, or no HEARTBEAT yet)."""
        ap = self.telemetry.autopilot
        return None if ap < 0 else refusal(ap, self.telemetry.mav_type)

    def _set_mode(self, main: int, sub: int, *, tries: int = 3, what: str) -> int:
        """DO_SET_MODE to the autopilot's custom ``mode`` (``tries`` sends per request without
        an answer); TEMPORARILY_REJECTED is asked again, :data:`MODE_TRIES` times in all,
        :data:`MODE_RETRY_WAIT` s apart."""
        mode = (main, sub)
        params = self.profile.set_mode_params(mode)
        for attempt in range(MODE_TRIES):
            r = self.command(mavlink.MAV_CMD_DO_SET_MODE, *params, tries=tries, what=what)
            if r != mavlink.MAV_RESULT_TEMPORARILY_REJECTED or attempt == MODE_TRIES - 1:
                return r
            log.info("%s: %s temporarily rejected by the vehicle; asking again in %g s (%d/%d)", what,
                     self.profile.mode_name(mode), MODE_RETRY_WAIT, attempt + 2, MODE_TRIES)
            if self._stop.wait(MODE_RETRY_WAIT):
                return r
        return r  # (not reached: the last try returns)

    def ask_streams(self) -> None:
        """LOCAL_POSITION_NED and ATTITUDE at ``telemetry_rate`` (fire and forget, every 10 s)."""
        now = time.monotonic()
        if self.settings.telemetry_rate is None or now - self._intervals_asked < 10.0:
            return
        self._intervals_asked = now
        ts, tc = self.links.target()
        for mid in (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_ATTITUDE):
            self.links.send_vehicle(mavlink.MAVLink_command_long_message(
                ts, tc, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(mid), 1e6 / self.settings.telemetry_rate,
                0, 0, 0, 0, 0))

    def ask_home(self) -> None:
        """MAV_CMD_REQUEST_MESSAGE for HOME_POSITION and GPS_GLOBAL_ORIGIN, every 2 s until the
        vehicle has told both (a vehicle streams them rarely, a ground station asks)."""
        tel = self.telemetry
        now = time.monotonic()
        if (tel.home is not None and tel.origin is not None) or now - self._home_asked < 2.0 \
                or tel.custom_main < 0:
            return
        self._home_asked = now
        ts, tc = self.links.target()
        for mid in (mavlink.MAVLINK_MSG_ID_HOME_POSITION, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN):
            self.links.send_vehicle(mavlink.MAVLink_command_long_message(
                ts, tc, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, float(mid), 0, 0, 0, 0, 0, 0))

    # -- a flight's start
    def prepare(self, pm: PlannedMission, takeoff_seq: int | None) -> None:
        """(ArduCopter: GUIDED first,) arm, take off (aerial vehicles), warm up the stream,
        switch to the setpoint mode (PX4 OFFBOARD; ArduCopter is in GUIDED already)."""
        tel = self.telemetry
        if not tel.wait_for(lambda: tel.custom_main >= 0 and tel.latest() is not None, 5.0):
            raise FlightAborted("no heartbeat or position from the vehicle")
        why = self.autopilot_refusal()
        if why is not None:
            raise FlightAborted(why)
        self._sync_profile()
        if self.profile.setpoint_mode_before_arming and not tel.in_offboard():
            self._enter_setpoint_mode()
        if not tel.armed:
            self._arm()
        if "z" in pm.planning.vehicle.state_names:
            self._take_off(pm.altitude)
            if takeoff_seq is not None:
                self.server.item_reached(takeoff_seq)
        # setpoint stream: plan time 0 until the switch
        self.reference.set(PlanReference.from_plan(pm.planning.vehicle, pm.plan.states, pm.altitude), None)
        self.reference.start_streaming()
        self._enter_offboard()

    def _arm(self) -> None:
        tel = self.telemetry
        r = self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, what="arm")
        if r != mavlink.MAV_RESULT_ACCEPTED:
            raise FlightAborted(f"arming refused by the vehicle (MAV_RESULT {r})")
        if not tel.wait_for(lambda: tel.armed, 3.0):
            raise FlightAborted("the vehicle did not arm")

    def _take_off(self, alt: float) -> None:
        """MAV_CMD_NAV_TAKEOFF to ``alt`` m above home (param7 AMSL for PX4, above home for
        ArduCopter) unless the vehicle is there already; waits until it holds that height."""
        tel = self.telemetry
        pos = tel.position()
        if not (pos is None or pos[0][2] < alt - 0.3):
            return
        home_alt = (self._home() or (0.0, 0.0, 0.0))[2] if self.profile.takeoff_amsl else 0.0
        r = self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, home_alt + alt,
                         what="takeoff")
        if r != mavlink.MAV_RESULT_ACCEPTED:
            raise FlightAborted(f"take-off refused by the vehicle (MAV_RESULT {r})")
        self._status(mavlink.MAV_SEVERITY_INFO, f"taking off to {alt:g} m")
        wall_limit = self.settings.takeoff_timeout / max(tel.speedup, 0.05)

        def there() -> bool:
            last = tel.latest()
            return last is not None and abs(last.pos[2] - alt) < 0.15 and abs(last.vel[2]) < 0.3

        if not tel.wait_for(there, wall_limit):
            raise FlightAborted(f"take-off did not reach {alt:g} m within {self.settings.takeoff_timeout:g} s")

    def _enter_offboard(self) -> None:
        """PX4: stream ``offboard_warmup`` vehicle seconds (at least: PX4 wants more than 1 s
        of setpoints), then DO_SET_MODE to OFFBOARD. ArduCopter flies the stream in GUIDED at
        once: only make sure it is (still) in GUIDED."""
        tel = self.telemetry
        if not self.profile.needs_warmup:
            if not tel.in_offboard():
                self._enter_setpoint_mode()
            return
        warm = self.settings.offboard_warmup
        t_w = tel.now() or 0.0
        deadline = time.monotonic() + 2.0 + 2.0 * warm / max(tel.speedup, 0.05)
        while (tel.now() or t_w) - t_w < warm and time.monotonic() < deadline:
            if self._stop.wait(0.02):
                break
        self._enter_setpoint_mode()

    def _enter_setpoint_mode(self) -> None:
        """DO_SET_MODE to the setpoint mode (OFFBOARD, GUIDED), then wait for the HEARTBEAT to say so."""
        tel = self.telemetry
        label = "OFFBOARD" if self.profile is PX4 else "GUIDED"
        r = self._set_mode(*self.profile.setpoint_mode, what=label.lower())
        if r != mavlink.MAV_RESULT_ACCEPTED:
            raise FlightAborted(f"{label} refused by the vehicle (MAV_RESULT {r})")
        if not tel.wait_for(tel.in_offboard, 3.0):
            raise FlightAborted(f"the vehicle did not enter {label}")

    def _hold(self, *, tries: int = 3) -> int:
        """The autopilot's holds in order (PX4 AUTO.LOITER; ArduCopter BRAKE, then LOITER once
        stopped or after 3 vehicle seconds); the first hold's MAV_RESULT (a refused later one
        leaves the vehicle in the earlier)."""
        tel = self.telemetry
        holds = self._sync_profile().hold_modes
        first = self._set_mode(*holds[0], tries=tries, what="hold")
        if first != mavlink.MAV_RESULT_ACCEPTED:
            return first

        def stopped() -> bool:
            last = tel.latest()
            return last is not None and float(np.linalg.norm(last.vel)) < 0.2

        for mode in holds[1:]:
            tel.wait_for(stopped, 3.0 / max(tel.speedup, 0.05))
            r = self._set_mode(*mode, tries=tries, what="hold")
            if r != mavlink.MAV_RESULT_ACCEPTED:
                log.info("hold: %s refused (MAV_RESULT %d); the vehicle stays in %s", self.profile.mode_name(mode),
                         r, self.profile.mode_name(holds[0]))
        return first

    # -- a flight's end
    def end_action(self, aerial: bool, what_end: str) -> None:
        """Let the vehicle settle on the last setpoint, then LAND (aerial, ``end_action: land``)
        or the hold; the setpoint stream stops."""
        tel = self.telemetry
        try:
            if self.links.lost:  # the vehicle holds by itself meanwhile: act once the link is back
                self.reference.stop_streaming()
                if not self.links.await_link():
                    raise FlightAborted(f"end of {what_end}: the vehicle link is lost; the vehicle's failsafe has it")

            def settled() -> bool:
                last = tel.latest()
                return last is not None and float(math.hypot(*last.vel[:2])) < 0.15

            tel.wait_for(settled, 3.0 / max(tel.speedup, 0.05))
            if self.settings.end_action == "land" and aerial:
                # lat/lon NaN: land where it is (0/0 would be a position); altitude and yaw unused
                r = self.command(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan,
                                 what="land")
                what = "landing"
            else:
                r = self._hold()
                what = "holding"
            if r == mavlink.MAV_RESULT_ACCEPTED:
                tel.wait_for(lambda: not tel.in_offboard(), 2.0)
                self._status(mavlink.MAV_SEVERITY_INFO, f"{what} at the end of {what_end}")
            else:
                self._status(mavlink.MAV_SEVERITY_WARNING, f"{what} refused by the vehicle (MAV_RESULT {r})")
        except FlightAborted as exc:
            self._status(mavlink.MAV_SEVERITY_WARNING, str(exc))
        finally:
            self.reference.stop_streaming()

    def abort(self, reason: str) -> None:
        """MISSION_CURRENT paused, STATUSTEXT ``mission aborted: ...``, the hold (one try,
        when the manager still has the vehicle in its setpoint mode); the stream stops. The
        server stopping (a signal to ``serve``) asks for the first hold only (AUTO.LOITER,
        BRAKE), once: without it the vehicle would be left in its setpoint mode without
        setpoints, to its offboard-loss action (PX4's default, Position, needs a pilot), and a
        restart takes a vehicle in its own hold back."""
        self.server.set_progress(state=mavlink.MISSION_STATE_PAUSED, mode=MISSION_MODE_SUSPENDED)
        self._status(mavlink.MAV_SEVERITY_CRITICAL, f"mission aborted: {reason}")
        try:
            if self.reference.streamer is not None and self.telemetry.in_offboard():
                if self._stop.is_set():
                    self._set_mode(*self._sync_profile().hold_modes[0], tries=1, what="hold")
                else:
                    self._hold(tries=1)
        except FlightAborted:
            pass
        finally:
            self.reference.stop_streaming()
