"""The two links of the mission manager: :class:`LinkWatch` declares the vehicle link lost
after ``vehicle_link_timeout`` s without a HEARTBEAT and back at the next one, notes a ground
station that falls silent or comes back, keeps setpoints and commands from going into a
lost link, and checks that a vehicle found again can be taken back (armed, in the air,
holding, not commanded by a ground station meanwhile). :class:`OutageRecovery` plans the
rest of a cycle cut by a link outage from where the vehicle holds and flies it on.

The watch is a thread of its own (10 Hz); docs/flight.md, "Failures", says what an operator
sees."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

from mission_server.flight.aborts import FlightAborted
from mission_server.flight.cycles import cycles_text
from mission_server.flight.records import FlightRecord, PlannedMission
from mission_server.flight.settings import ManagerSettings
from mission_server.flight.status_reporter import MISSION_MODE_SUSPENDED
from mission_server.mavlink.links import mavlink

log = logging.getLogger(__name__)

__all__ = ["LinkWatch", "OutageRecovery", "MODE_COMMANDS", "on_surface"]

#: commands of a ground station that change what the vehicle flies (loiter, RTL, land,
#: DO_SET_MODE, reposition, pause/continue, arm/disarm)
MODE_COMMANDS = frozenset({
    mavlink.MAV_CMD_NAV_LOITER_UNLIM, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink.MAV_CMD_NAV_LAND,
    mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_CMD_DO_PAUSE_CONTINUE,
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
})

#: vehicles that do not fly (their height says nothing about being "in the air")
_SURFACE_TYPES = frozenset({mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_TYPE_SURFACE_BOAT, mavlink.MAV_TYPE_SUBMARINE})


def on_surface(mav_type: int) -> bool:
    """A rover, a boat or a submarine (HEARTBEAT ``type``)."""
    return mav_type in _SURFACE_TYPES


class LinkWatch:
    """The vehicle link and the ground station's, watched from a thread of its own.

    ``lost``: no HEARTBEAT from the vehicle for ``vehicle_link_timeout`` s (and none since);
    ``epoch``: losses so far; ``events``: (``lost``, monotonic time, silence so far s) and
    (``back``, monotonic time, outage s). ``is_flying()`` and ``situation()`` come from the
    manager (what a loss means, what a ground station that comes back is told)."""

    def __init__(self, settings: ManagerSettings, telemetry: Any, server: Any, status: Callable[[int, str], None],
                 is_flying: Callable[[], bool], situation: Callable[[], str], stop: threading.Event) -> None:
        self.settings = settings
        self.telemetry = telemetry
        self.server = server
        self._status = status
        self._is_flying = is_flying
        self._situation = situation
        self._stop = stop
        self._lock = threading.Lock()
        self.lost = False
        self._lost_hb = -math.inf   # the last HEARTBEAT before the loss (monotonic)
        self.back_wall = -math.inf  # the first HEARTBEAT after it
        self.epoch = 0              # losses so far
        self._ok = threading.Event()
        self._ok.set()
        self.events: list[tuple[str, float, float]] = []
        self.gcs_lost = False
        self.gcs_seen = -math.inf           # monotonic time of the last ground station HEARTBEAT
        self.gcs_command_wall = -math.inf   # the last COMMAND_* / SET_MODE from a ground station
        self._thread: threading.Thread | None = None

    # -- the thread
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="mission-link-watch", daemon=True)
        self._thread.start()

    def join(self, timeout: float) -> None:
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def _run(self) -> None:
        """10 Hz: the vehicle's HEARTBEAT age and the ground station's."""
        while not self._stop.wait(0.1):
            try:
                self.check_link()
                self.check_gcs()
            except Exception:  # the watch must go on
                log.exception("link watch failed")

    # -- the vehicle link
    def target(self) -> tuple[int, int]:
        """The vehicle's (system, component) ids."""
        return int(self.server.vehicle_system_id), 1

    def send_vehicle(self, msg: Any) -> None:
        """To the vehicle, unless its link is lost (no setpoints or commands into the void)."""
        if not self.lost:
            self.server.send_to_vehicle(msg)

    def note_gcs_message(self, msg: Any) -> None:
        """A ground station's message: a mode command (a person may have taken the vehicle)
        or its HEARTBEAT."""
        kind = msg.get_type()
        if kind == "SET_MODE" or (kind in ("COMMAND_LONG", "COMMAND_INT")
                                  and int(getattr(msg, "command", 0)) in MODE_COMMANDS):
            self.gcs_command_wall = time.monotonic()
        if kind == "HEARTBEAT" and int(getattr(msg, "type", 0)) == mavlink.MAV_TYPE_GCS:
            self.gcs_seen = time.monotonic()

    def check_link(self) -> None:
        """Declare the vehicle link lost after ``vehicle_link_timeout`` s without a HEARTBEAT,
        back at the first HEARTBEAT after that (STATUSTEXT both times)."""
        hb = self.telemetry.heartbeat_wall
        if not math.isfinite(hb):
            return  # never seen: nothing to lose
        now = time.monotonic()
        flying = self._is_flying()
        text: tuple[int, str] | None = None
        with self._lock:
            if not self.lost and now - hb > self.settings.vehicle_link_timeout:
                self.lost, self._lost_hb = True, hb
                self.epoch += 1
                self._ok.clear()
                self.events.append(("lost", now, now - hb))
                text = (mavlink.MAV_SEVERITY_CRITICAL if flying else mavlink.MAV_SEVERITY_WARNING,
                        f"vehicle link lost: no HEARTBEAT for {now - hb:.1f} s; setpoints and commands stopped"
                        + ("; the vehicle's failsafe has it" if flying else ""))
            elif self.lost and hb > self._lost_hb:
                outage = hb - self._lost_hb
                self.lost, self.back_wall = False, hb
                self._ok.set()
                self.events.append(("back", now, outage))
                text = (mavlink.MAV_SEVERITY_NOTICE, f"vehicle link back after {outage:.1f} s")
        if text is None:
            return
        if flying and self.lost:
            self.server.set_progress(state=mavlink.MISSION_STATE_PAUSED, mode=MISSION_MODE_SUSPENDED)
        self._status(*text)

    def await_link(self, since: float | None = None) -> bool:
        """Wait (wall) until the vehicle link is back, at most ``vehicle_link_wait`` s after
        ``since`` (default: now); True when it is. Raises FlightAborted when the server stops."""
        deadline = (time.monotonic() if since is None else since) + self.settings.vehicle_link_wait
        while self.lost:
            if self._stop.is_set():
                raise FlightAborted("the mission server stops")
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            self._ok.wait(min(left, 0.2))
        return True

    def failsafe_after_outage(self) -> bool:
        """The vehicle left OFFBOARD for a hold right after a silence of its link that was too
        short to be declared a loss, and no ground station asked for a mode change: its
        offboard failsafe, not a person (then the manager takes it back as after a loss)."""
        tel = self.telemetry
        end, length = tel.last_gap
        now = time.monotonic()
        return tel.in_hold() and tel.armed and length >= 0.3 and now - end < 10.0 \
            and now - self.gcs_command_wall > 10.0

    def check_vehicle_holding(self, what: str) -> None:
        """After the vehicle link came back (or its failsafe fired), the vehicle must be armed,
        in the air and holding (its setpoint mode or a hold of its own) to be taken back; else
        FlightAborted (the vehicle is left to its pilot or failsafe). Waits (up to 5 s) for
        telemetry from after the return."""
        tel = self.telemetry
        back = max(self.back_wall, tel.last_gap[0])

        def fresh() -> bool:
            last = tel.latest()
            return last is not None and last.wall > back and tel.heartbeat_wall >= back

        if not tel.wait_for(fresh, 5.0):
            raise FlightAborted(f"{what}: no position and HEARTBEAT from the vehicle after its link came back")
        since = tel.last_gap[0] - tel.last_gap[1]  # the start of the latest silence of the link
        if self.gcs_command_wall >= since:
            raise FlightAborted(f"{what}: a ground station commanded the vehicle during the link outage; left to it")
        pos = tel.position()
        aerial = not on_surface(tel.mav_type)
        if not tel.armed or (aerial and (pos is None or pos[0][2] < 0.3)
                             and tel.landed_state != mavlink.MAV_LANDED_STATE_IN_AIR):
            raise FlightAborted(f"{what}: the vehicle is not flying any more (armed {tel.armed})")
        if not (tel.in_offboard() or tel.in_hold()):
            raise FlightAborted(f"{what}: the vehicle is in {tel.mode_name()}, not holding; left to it")

    # -- the ground station
    def check_gcs(self) -> None:
        """Ground station silent for ``gcs_link_timeout`` s: noted, the mission goes on; back:
        it gets MISSION_CURRENT at once and a STATUSTEXT of where things stand."""
        seen = self.gcs_seen
        if not math.isfinite(seen):
            return
        age = time.monotonic() - seen
        if not self.gcs_lost and age > self.settings.gcs_link_timeout:
            self.gcs_lost = True
            self._status(mavlink.MAV_SEVERITY_WARNING, f"ground station lost: no HEARTBEAT for {age:.1f} s; "
                         f"{'the mission goes on' if self._is_flying() else 'carrying on'}")
        elif self.gcs_lost and age < self.settings.gcs_link_timeout:
            self.gcs_lost = False
            protocol = getattr(self.server, "protocol", None)
            if protocol is not None:
                self.server.send_to_gcs(protocol.mission_current_message())
            self._status(mavlink.MAV_SEVERITY_INFO, f"ground station back: {self._situation()}")


class OutageRecovery:
    """Takes a cycle cut by a vehicle link outage back: waits for the link, checks that the
    vehicle holds in the air and nobody took it, plans the rest of the cycle (the tasks not
    done yet, the end) from where it is and re-enters OFFBOARD.

    ``manager``: the :class:`~mission_server.flight.manager.MissionManager` whose parts it
    uses (the link watch, the planning, the commander, the reports)."""

    def __init__(self, manager: Any) -> None:
        self.m = manager

    def resume_cycle(self, pm: PlannedMission, rec: FlightRecord, cycles: int | None, reason: str
                     ) -> tuple[PlannedMission, FlightRecord]:
        """The vehicle link was lost in cycle ``rec.cycle`` (or a silence of it made the vehicle
        fail safe): stop the setpoints, wait for the link (``vehicle_link_wait``), check the
        vehicle, plan the rest (``cycle_plan_tries`` tries), re-enter OFFBOARD. Returns the
        plan and the record of the rest of the cycle; raises FlightAborted when it cannot go
        on (the vehicle stays in its own hold)."""
        m = self.m
        s, links = m.settings, m.links
        n = rec.cycle
        t_cut = time.monotonic()
        m.reference.stop_streaming()  # nothing more into the void: PX4's offboard failsafe holds it
        log.warning("cycle %d cut: %s", n, reason)
        tries = 0
        while True:
            if links.lost and not links.await_link(t_cut):
                raise FlightAborted(f"vehicle link lost for {s.vehicle_link_wait:g} s; "
                                    "the vehicle's own failsafe has it")
            links.check_vehicle_holding(f"cycle {n}")
            done = dict(rec.tasks_done)
            names = ", ".join(sorted(done)) if done else "none"
            what = "the mission" if cycles is None else f"cycle {cycles_text(n, cycles)}"
            m.reporter.status(mavlink.MAV_SEVERITY_NOTICE, f"resuming {what} after the link outage: tasks done "
                                                           f"{names}; planning the rest from here")
            epoch = links.epoch
            t0 = m.plans.start_time()
            home = m.home() or tuple(pm.key[3:])
            nxt = m.plans.plan_bounded(pm.items, home, pm.key, t0=t0, done=tuple(done), cycle=n)
            if links.lost or links.epoch != epoch:
                continue  # lost again while planning
            if nxt.ok:
                try:
                    rest = self._rest_record(nxt, rec, done, t_cut)
                    m.commander.prepare(nxt, None)
                except FlightAborted:
                    if links.lost:
                        continue  # lost again while taking it back
                    raise
                m.reporter.announce_rest(nxt, n, cycles, done)
                return nxt, rest
            tries += 1
            if tries >= s.cycle_plan_tries or nxt.status == "refused":
                raise FlightAborted(f"no plan for the rest of cycle {n} after the link outage ({nxt.message}); "
                                    "the vehicle holds")
            m.reporter.status(mavlink.MAV_SEVERITY_WARNING, f"cycle {n}: no plan for the rest yet; the vehicle "
                              f"holds, trying again in {s.cycle_retry_wait:g} s ({tries + 1}/{s.cycle_plan_tries})")
            m.stop_event.wait(s.cycle_retry_wait)

    def _rest_record(self, nxt: PlannedMission, rec: FlightRecord, done: Mapping[str, tuple[int, float]],
                     t_cut: float) -> FlightRecord:
        """The record of the rest of the cycle (it carries on the cut one's), made current."""
        m = self.m
        rest = m.resurvey_loop.new_record(nxt, rec.cycle, None)
        rest.tasks_done.update(done)
        rest.utc_start, rest.resumed, rest.resumed_tasks = rec.utc_start, rec.resumed, rec.resumed_tasks
        rest.outage_tasks = tuple(sorted(done))
        rest.link_losses = rec.link_losses + 1
        rest.outage = rec.outage + (time.monotonic() - t_cut)
        rest.stream_max_gap = rec.stream_max_gap
        with m.lock:
            m.flight = rest
        return rest
