"""The mission manager: plan the uploaded mission, fly it with setpoints, report progress.

:class:`MissionManager` hooks into a :class:`~mission_server.mavlink.server.MissionServer` and
wires the parts that do the work, each a class of its own module in this package: the start
gate (:mod:`~mission_server.flight.start_gate`), the planning (:mod:`~mission_server.flight.plan_runner`),
the link watch and outage recovery (:mod:`~mission_server.flight.link_watch`), the vehicle
commander (:mod:`~mission_server.flight.commander`), the reference output
(:mod:`~mission_server.flight.reference_output`), the cycle flight
(:mod:`~mission_server.flight.cycle_flight`), the resurvey loop
(:mod:`~mission_server.flight.resurvey_loop`), resume after a restart
(:mod:`~mission_server.flight.resume`), pause and resume by a ground station
(:mod:`~mission_server.flight.pause`), the mode the ground station sees
(:mod:`~mission_server.flight.mission_mode`) and the status reporter
(:mod:`~mission_server.flight.status_reporter`). docs/flight.md describes the life cycle of a
mission, what each part does, and the threads and locks.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from mission_server.flight.autopilot import StartPair
from mission_server.flight.commander import VehicleCommander
from mission_server.flight.cycle_flight import CycleFlight
from mission_server.flight.cycles import CycleRecord
from mission_server.flight.geofence_push import GeofencePush
from mission_server.flight.link_watch import LinkWatch, OutageRecovery
from mission_server.flight.mission_mode import MissionModeView
from mission_server.flight.mission_planner import MissionPlanner
from mission_server.flight.pause import PauseResume
from mission_server.flight.plan_runner import PlanRunner
from mission_server.flight.records import FlightRecord, PlannedMission
from mission_server.flight.reference_output import ReferenceOutput
from mission_server.flight.resume import RestartResume
from mission_server.flight.resurvey_loop import ResurveyLoop
from mission_server.flight.settings import ManagerSettings
from mission_server.flight.start_gate import StartGate
from mission_server.flight.status_reporter import StatusReporter
from mission_server.flight.telemetry import VehicleTelemetry
from mission_server.flight.traffic import TrafficPicture, TrafficSettings
from mission_server.mavlink.links import mavlink
from mission_server.mavlink.protocol import PlanRejected
from mission_server.missions.geodesy import LocalFrame
from mission_server.missions.items import MissionItem, MissionType

log = logging.getLogger(__name__)

__all__ = ["MissionManager"]

#: the vehicle's side of an upload the server makes to it (the fence and rally push)
_UPLOAD_REPLIES = frozenset({"MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"})


class MissionManager:
    """Plans and flies the missions of a :class:`~mission_server.mavlink.server.MissionServer`.

    ``MissionManager(server, settings).attach().start()``; ``stop()`` ends the worker (a
    flight in progress is aborted: the vehicle is told to hold). ``state`` is one of
    ``idle``, ``planning``, ``ready``, ``refused``, ``flying``, ``complete``, ``aborted``;
    ``planned`` the last :class:`PlannedMission` made before a start, ``flight`` the
    :class:`FlightRecord` of the last (or current) cycle, ``cycles`` the
    :class:`~mission_server.flight.cycles.CycleRecord` of every cycle flown, ``traffic`` the
    :class:`~mission_server.flight.traffic.TrafficPicture` (None before home is known or with
    ``traffic: false``), ``resumed_at`` the monotonic time a restart's progress was acted on,
    ``events`` the STATUSTEXTs sent, ``link_events`` the vehicle link's losses and returns.
    ``cycle_time()``: seconds into the cycle flying now. ``on_event(text)`` (optional)
    receives every STATUSTEXT the manager sends.

    The parts (docs/flight.md): ``gate``, ``plans``, ``links``, ``outage``, ``reference``,
    ``commander``, ``cycle_flight``, ``resurvey_loop``, ``resume``, ``pause``, ``mode_view``,
    ``reporter``. ``lock``
    guards ``state``, ``planned``, ``flight`` and the gate's uploads; ``wake`` wakes the
    worker; ``stop_event`` is set by :meth:`stop`; ``epoch`` is the vehicle time of the first
    cycle's time 0.
    """

    def __init__(self, server: Any, settings: ManagerSettings | None = None, *,
                 on_event: Callable[[str], None] | None = None) -> None:
        self.server = server
        self.settings = s = settings or ManagerSettings()
        cfg = server.config
        self.telemetry = VehicleTelemetry((cfg.server_system_id, cfg.server_component_id), s.speedup)
        self.lock = threading.RLock()
        self.wake = threading.Event()
        self.stop_event = threading.Event()
        self._thread: threading.Thread | None = None
        self._prev_hooks: dict[str, Any] = {}
        self.state = "idle"
        self.planned: PlannedMission | None = None
        self.flight: FlightRecord | None = None
        self.traffic: Any = None  # TrafficPicture, created once home is known
        self.traffic_settings: Any = None
        self._traffic_home: tuple[float, float, float] | None = None
        self.epoch: float | None = None  # vehicle time of the first cycle's time 0
        self.resumed_at: float | None = None  # monotonic time the resume decision was taken
        self.mode_view = MissionModeView(lambda: self.telemetry.profile)
        self.start_pair = StartPair()
        self.reporter = StatusReporter(server, on_event)
        self.links = LinkWatch(s, self.telemetry, server, self.reporter.status, lambda: self.state == "flying",
                               self._situation, self.stop_event)
        self.reference = ReferenceOutput(s, self.telemetry, self.links.send_vehicle, self.links.target,
                                         lambda: self.links.lost, lambda: self.flight)
        self.commander = VehicleCommander(s, self.telemetry, server, self.links, self.reference, self.reporter.status,
                                          self.home, self.stop_event)
        self.plans = PlanRunner(s, self.telemetry, MissionPlanner(s, self.telemetry, self.traffic_picture,
                                                                  lambda: self.epoch, self._start_waits),
                                self.reporter)
        self.gate = StartGate(self)
        self.resurvey_loop = ResurveyLoop(self)
        self.cycle_flight = CycleFlight(self)
        self.outage = OutageRecovery(self)
        self.resume = RestartResume(self)
        self.pause = PauseResume(self)
        self.geofence = GeofencePush(self.links.send_vehicle, self.links.target, server.protocol.plan,
                                     self.reporter.status, self.stop_event)
        self._vehicle_seen = False

    # ------------------------------------------------------------------ wiring
    def attach(self) -> MissionManager:
        """Install the hooks on the server (chaining hooks already there)."""
        s = self.server
        self._prev_hooks = {"on_plan_changed": s.on_plan_changed, "on_vehicle_message": s.on_vehicle_message,
                            "on_gcs_message": s.on_gcs_message, "on_set_current": s.on_set_current}
        s.on_set_current = self._on_set_current
        s.on_plan_changed = self._on_plan_changed
        s.on_vehicle_message = self._on_vehicle_message
        s.on_gcs_message = self._on_gcs_message
        s.on_mission_start = self._on_mission_start
        s.on_mission_mode = self._on_mission_mode
        s.on_mission_mode_message = self._on_mission_mode_message
        s.on_mission_pause = self.pause.request_pause
        s.on_heartbeat_mode = self.mode_view.shown
        return self

    def start(self) -> MissionManager:
        """Start the worker and the link watch (and resume a cycle a restart cut, if any)."""
        if self._thread is not None:
            raise RuntimeError("the mission manager is already running")
        self.stop_event.clear()
        self.resume.load()
        self._thread = threading.Thread(target=self._run, name="mission-manager", daemon=True)
        self._thread.start()
        self.links.start()
        if any(self.server.plan(t) for t in MissionType):
            self.gate.mark_dirty()
        return self

    def stop(self, timeout: float = 10.0) -> None:
        self.stop_event.set()
        self.wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        self.links.join(2.0)
        self.reference.stop_streaming()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def events(self) -> list[str]:
        """The STATUSTEXTs sent (the newest)."""
        return self.reporter.events

    @property
    def cycles(self) -> list[CycleRecord]:
        """The record of every cycle flown (the newest)."""
        return self.resurvey_loop.recorder.cycles

    @property
    def link_events(self) -> list[tuple[str, float, float]]:
        """(``lost``, monotonic time, silence so far s) / (``back``, monotonic time, outage s)."""
        return self.links.events

    @property
    def vehicle_link_lost(self) -> bool:
        """No HEARTBEAT from the vehicle for ``vehicle_link_timeout`` s (and none since)."""
        return self.links.lost

    def cycle_time(self) -> float | None:
        """Seconds of the cycle flying now (its plan time, vehicle clock); None between flights."""
        now = self.telemetry.now()
        t_start = self.reference.t_start
        return None if now is None or t_start is None or self.state != "flying" else now - t_start

    def home(self) -> tuple[float, float, float] | None:
        """The mission's home (lat, lon, alt AMSL): the vehicle's GPS_GLOBAL_ORIGIN, else its
        HOME_POSITION, else ``home`` of the settings."""
        t = self.telemetry
        return t.origin or t.home or self.settings.home

    def _start_waits(self) -> bool:
        """A start waits for the planning under way (before any flight)."""
        return self.state != "flying" and self.gate.start_request is not None

    def _situation(self) -> str:
        return self.reporter.situation(self.state, self.flight, self.resurvey_loop.cycles, self.cycle_time(),
                                       self.links.lost)

    # ------------------------------------------------------------------ hooks (server thread)
    def _on_plan_changed(self, mission_type: int, items: tuple[MissionItem, ...]) -> None:
        flying = self.gate.check_change(mission_type)
        prev = self._prev_hooks.get("on_plan_changed")
        if prev is not None:
            prev(mission_type, items)  # may veto (PlanRejected propagates)
        self.gate.plan_changed(mission_type, items, flying)
        if self.settings.push_geofence:
            self.geofence.changed(mission_type)

    def _on_set_current(self, seq: int) -> None:
        """A ground station sets the current item (DO_SET_MISSION_CURRENT, MISSION_SET_CURRENT):
        refused while a mission flies (PlanRejected: DENIED with a STATUSTEXT), since the
        manager plans the order of the tasks itself; else the previous hook decides."""
        if self.state == "flying":
            raise PlanRejected(reason="the server plans the order")
        prev = self._prev_hooks.get("on_set_current")
        if prev is not None:
            prev(seq)

    def _on_vehicle_message(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "ADSB_VEHICLE":
            self._on_traffic(msg)
        else:
            if kind in _UPLOAD_REPLIES:
                self.geofence.feed(msg)
            self.telemetry.update(msg)
            if kind == "HEARTBEAT" and not self._vehicle_seen and msg.get_srcComponent() == 1:
                self._vehicle_seen = True
                if self.settings.push_geofence:
                    self.geofence.vehicle_seen()
        prev = self._prev_hooks.get("on_vehicle_message")
        if prev is not None:
            prev(msg)

    def _on_gcs_message(self, msg: Any) -> None:
        kind = msg.get_type()
        self.links.note_gcs_message(msg)
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            self.gate.last_command_src = (msg.get_srcSystem(), msg.get_srcComponent())
        elif kind == "ADSB_VEHICLE":
            self._on_traffic(msg)
        prev = self._prev_hooks.get("on_gcs_message")
        if prev is not None:
            prev(msg)

    def _on_mission_start(self, first: int, last: int) -> int:
        return self._request_start(mavlink.MAV_CMD_MISSION_START)

    def _on_mission_mode(self, base: int, main: int, sub: int) -> int:
        result = self._request_start(mavlink.MAV_CMD_DO_SET_MODE)
        if result == mavlink.MAV_RESULT_ACCEPTED:
            self.mode_view.start(eager=True)  # the mode change is taken: Mission while it starts
        return result

    def _on_mission_mode_message(self, base: int, main: int, sub: int) -> None:
        """The SET_MODE message to AUTO.MISSION (QGroundControl): a start like DO_SET_MODE's,
        without a COMMAND_ACK (the HEARTBEAT shows the mode). Repeated while the mission
        starts or flies (QGroundControl asks up to three times until the HEARTBEAT says
        Mission), it is the same request and says nothing."""
        if self.pause.request_resume():
            return
        with self.lock:
            busy = self.state == "flying" or self.gate.start_request is not None
        if busy or self._autopilot_refused():
            return
        if self.gate.request_start(mavlink.MAV_CMD_DO_SET_MODE, ack=False) in (
                mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_IN_PROGRESS):
            self.mode_view.start(eager=True)  # QGroundControl looks for the mode now, then arms

    def _request_start(self, command: int) -> int:
        """The start gate's answer to a start command; a start while paused is the resume
        (ACCEPTED)."""
        if self.pause.request_resume():
            return mavlink.MAV_RESULT_ACCEPTED
        if self._autopilot_refused():
            return mavlink.MAV_RESULT_DENIED
        src, profile = self.gate.last_command_src, self.telemetry.profile
        if self.start_pair.completes(profile, command, src):
            return mavlink.MAV_RESULT_ACCEPTED
        result = self.gate.request_start(command)
        self.start_pair.note(profile, command, result, src)
        return result

    def _autopilot_refused(self) -> bool:
        """The vehicle's autopilot is not one the server flies: STATUSTEXT why (a start is DENIED)."""
        why = self.commander.autopilot_refusal()
        if why is not None:
            self.reporter.status(mavlink.MAV_SEVERITY_ERROR, why)
        return why is not None

    def _on_traffic(self, msg: Any) -> None:
        """ADSB_VEHICLE from either link into the traffic picture, stamped with vehicle time."""
        now = self.telemetry.now()
        pic = self.traffic_picture()
        if pic is None or now is None:
            return
        try:
            pic.update(msg, now)
        except Exception:  # a malformed report must not stop the relay
            log.exception("traffic update failed")

    def traffic_picture(self) -> Any:
        """The :class:`~mission_server.flight.traffic.TrafficPicture` in the local frame of the
        current home (made anew when the home changes); None when traffic is off or home
        unknown."""
        if self.settings.traffic is False:
            return None
        home = self.home()
        if home is None:
            return None
        with self.lock:
            if self.traffic is None or self._traffic_home != home:
                st = self.settings.traffic if self.settings.traffic is not None else TrafficSettings()
                self.traffic = TrafficPicture(st, LocalFrame(*home))
                self.traffic_settings = st
                self._traffic_home = home
            return self.traffic

    # ------------------------------------------------------------------ worker
    def _run(self) -> None:
        while not self.stop_event.is_set():
            self.wake.wait(0.1)
            self.wake.clear()
            try:
                self._step()
            except Exception as exc:  # the worker must survive
                log.exception("mission manager step failed")
                self.reporter.status(mavlink.MAV_SEVERITY_ERROR, f"manager error: {type(exc).__name__}: {exc}")
                with self.lock:
                    self.gate.start_request = None
                    if self.state == "flying":
                        self.state = "aborted"

    def _step(self) -> None:
        """One step of the worker: ask for what the vehicle has not told, then resume a cycle
        a restart cut, answer a start (and fly it) or plan quiet uploads ahead."""
        self.commander.ask_home()
        if self.telemetry.has_position():
            self.commander.ask_streams()
        pic, now = self.traffic_picture(), self.telemetry.now()
        if pic is not None and now is not None:
            pic.prune(now)  # (the flight loop prunes in flight)
        with self.lock:
            request = self.gate.start_request
            dirty = self.gate.dirty_since
            home = self.home()
        if self.resume.pending:
            self.resume.on_active()
            return
        if home is None:
            return
        pm = self.gate.on_active(request, dirty, home)
        if pm is not None:
            self.resurvey_loop.fly(pm, cycles=self.settings.cycles)
        elif request is not None and self.mode_view.phase == "starting":
            self.mode_view.set(None)  # the start was refused: the vehicle's own mode again

    # ------------------------------------------------------------------ waiting (tests, demo)
    def wait_state(self, states: Sequence[str], timeout: float) -> bool:
        """Wait until ``state`` is one of ``states`` (wall seconds); True when it is."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.state in states:
                return True
            time.sleep(0.05)
        return self.state in states
