"""Pause and resume by a ground station: :class:`PauseResume`.

QGroundControl pauses a PX4 mission with MAV_CMD_DO_REPOSITION (param1 -1, no position: hold
where you are) and resumes it by asking for AUTO.MISSION again (the SET_MODE message); it
pauses an ArduCopter by asking for BRAKE and resumes it by asking for AUTO (the server takes
both, the vehicle stays in GUIDED); MAVSDK resumes with ``start_mission`` (DO_SET_MODE) and
MISSION_START does the same. While the server flies:

* **pause**: the command is ACCEPTED; at its next pass the flight loop brakes the reference
  to a hold where the vehicle is (a straight deceleration, still in OFFBOARD) and cuts the
  cycle; MISSION_CURRENT says PAUSED, STATUSTEXT ``mission paused: holding position``, and the
  HEARTBEAT the ground station sees says AUTO.LOITER for PX4, BRAKE for an ArduCopter
  (QGroundControl's paused states, so that it offers to continue the mission);
* **resume**: the rest of the cycle (the tasks not done yet, the end) is planned from where
  the vehicle holds, as after a link outage, OFFBOARD entered again on the new plan and the
  cycle goes on (MISSION_CURRENT ACTIVE on the next task). A resume with no plan leaves the
  vehicle holding, paused (STATUSTEXT why; a new resume tries again).

While paused, the vehicle leaving OFFBOARD for anything but a hold of its own (its failsafe
after a link outage, say) for ``offboard_grace`` vehicle seconds is a person taking it: the
mission is aborted and the vehicle left to them. A pause or resume that comes when the server
flies nothing is not the server's: the pause goes to the vehicle (as before), the resume is
an ordinary start.
"""

from __future__ import annotations

import threading
from typing import Any

from mission_server.flight.aborts import FlightAborted
from mission_server.flight.cycles import cycles_text
from mission_server.flight.records import FlightRecord, PlannedMission
from mission_server.flight.status_reporter import MISSION_MODE_SUSPENDED
from mission_server.mavlink.links import mavlink

__all__ = ["PauseResume"]


class PauseResume:
    """The pause of the mission manager ``manager`` (its flight, reference, planning and
    reports). ``state``: None, ``requested`` (the flight loop holds at its next pass),
    ``paused`` (holding) or ``resume`` (the rest is being planned); ``pauses``: pauses taken."""

    def __init__(self, manager: Any) -> None:
        self.m = manager
        self._lock = threading.Lock()
        self.state: str | None = None
        self.pauses = 0

    # -- the server thread
    def request_pause(self) -> int | None:
        """A hold in place from a ground station: ACCEPTED while the server flies (or is paused
        already; taken at the flight loop's next pass, so a pause during the take-off holds once
        OFFBOARD is entered), None when it flies nothing or the end action runs (the command goes
        to the vehicle)."""
        m = self.m
        with self._lock:
            if self.state is None:
                if m.state != "flying" or m.resurvey_loop.ending:
                    return None
                self.state = "requested"
            elif self.state == "resume":
                self.state = "paused"  # paused again while the rest was planned: that plan is dropped
                m.mode_view.set("paused")
        return mavlink.MAV_RESULT_ACCEPTED

    def request_resume(self) -> bool:
        """A start while paused is the resume (True); False when nothing is paused."""
        with self._lock:
            if self.state == "requested":  # not acted on yet: the flight just goes on
                self.state = None
                return True
            if self.state in ("paused", "resume"):
                self.state = "resume"
                self.m.mode_view.set("starting")  # the mission mode shows while the rest is planned
                return True
        return False

    def requested(self) -> bool:
        with self._lock:
            return self.state == "requested"

    def reset(self) -> None:
        """The flight ended: nothing is paused."""
        with self._lock:
            self.state = None

    # -- the worker (the resurvey loop)
    def hold(self, pm: PlannedMission, rec: FlightRecord, cycles: int | None) -> tuple[PlannedMission, FlightRecord]:
        """The cycle ``rec`` of ``pm`` was cut by a pause (the braking reference is set): hold
        until a resume, then plan the rest of the cycle from there and re-enter OFFBOARD.
        Returns the plan and the record of the rest; raises FlightAborted when the server
        stops or a person takes the vehicle."""
        m = self.m
        with self._lock:
            if self.state == "requested":
                self.state = "paused"
        self.pauses += 1
        m.mode_view.set("paused")
        m.server.set_progress(state=mavlink.MISSION_STATE_PAUSED, mode=MISSION_MODE_SUSPENDED)
        what = "mission" if cycles is None else f"cycle {cycles_text(rec.cycle, cycles)}"
        m.reporter.status(mavlink.MAV_SEVERITY_NOTICE, f"{what} paused: holding position")
        off_since: float | None = None
        while True:
            if m.stop_event.is_set():
                raise FlightAborted("the mission server stops")
            m.links.check_link()
            if m.links.lost:
                m.reference.stop_streaming()  # nothing into the void; the vehicle's failsafe holds it
                if not m.links.await_link():
                    raise FlightAborted(f"vehicle link lost for {m.settings.vehicle_link_wait:g} s while paused; "
                                        "the vehicle's own failsafe has it")
                continue
            off_since = self._check_vehicle(off_since)
            with self._lock:
                resume = self.state == "resume"
            if resume:
                rest = self._resume(pm, rec, cycles)
                if rest is not None:
                    return rest
            m.stop_event.wait(0.05)

    def _check_vehicle(self, off_since: float | None) -> float | None:
        """The vehicle must hold: in OFFBOARD, or in a hold of its own (armed); anything else
        for ``offboard_grace`` vehicle seconds aborts the mission."""
        m, tel = self.m, self.m.telemetry
        if tel.in_offboard() or (tel.in_hold() and tel.armed):
            return None
        now = tel.now() or 0.0
        off_since = now if off_since is None else off_since
        if now - off_since > m.settings.offboard_grace:
            raise FlightAborted(f"the vehicle left OFFBOARD while paused ({tel.mode_name()}); left to it")
        return off_since

    def _resume(self, pm: PlannedMission, rec: FlightRecord, cycles: int | None
                ) -> tuple[PlannedMission, FlightRecord] | None:
        """Plan the rest of the cycle from the hold and fly it; None (still paused) when there
        is no plan, or when a new pause came meanwhile."""
        m = self.m
        done = dict(rec.tasks_done)
        names = ", ".join(sorted(done)) if done else "none"
        what = "the mission" if cycles is None else f"cycle {cycles_text(rec.cycle, cycles)}"
        m.reporter.status(mavlink.MAV_SEVERITY_NOTICE, f"resuming {what}: tasks done {names}; "
                                                       "planning the rest from here")
        home = m.home() or tuple(pm.key[3:])
        nxt = m.plans.plan_bounded(pm.items, home, pm.key, t0=m.plans.start_time(), done=tuple(done), cycle=rec.cycle)
        with self._lock:
            again = self.state != "resume"
            if not nxt.ok and not again:
                self.state = "paused"
        if again:
            return None
        if not nxt.ok:
            m.mode_view.set("paused")
            m.reporter.status(mavlink.MAV_SEVERITY_WARNING, f"cannot resume: {nxt.message}; still holding")
            return None
        rest = self._rest_record(nxt, rec, done)
        m.commander.prepare(nxt, None)
        with self._lock:  # a pause while OFFBOARD was entered again: held at the first pass
            self.state = None if self.state == "resume" else "requested"
        m.mode_view.set("flying")
        m.reporter.announce_rest(nxt, rec.cycle, cycles, done)
        return nxt, rest

    def _rest_record(self, nxt: PlannedMission, rec: FlightRecord, done: dict) -> FlightRecord:
        """The record of the rest of the cycle (it carries on the paused one's), made current."""
        m = self.m
        rest = m.resurvey_loop.new_record(nxt, rec.cycle, None)
        rest.tasks_done.update(done)
        rest.utc_start, rest.resumed, rest.resumed_tasks = rec.utc_start, rec.resumed, rec.resumed_tasks
        rest.link_losses, rest.outage, rest.outage_tasks = rec.link_losses, rec.outage, rec.outage_tasks
        rest.stream_max_gap = rec.stream_max_gap
        rest.holds = rec.holds
        with m.lock:
            m.flight = rest
        return rest
