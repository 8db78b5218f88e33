"""The loop of cycles: :class:`ResurveyLoop` flies a planned mission as its first cycle and,
with ``resurvey``, plans and flies the next ones from where the vehicle hovers (with the plans
current then) until the count is reached or the mission is cleared, then the end action; a
single mission is a loop of one cycle. :class:`CycleRecorder` judges each flown cycle on the
true regions (the specification's verdict and robustness, the smallest clearance), keeps its
:class:`~mission_server.flight.cycles.CycleRecord` and writes it to the state store.

docs/flight.md ("Resurvey", "Failures") says what the operator sees."""

from __future__ import annotations

import functools
import logging
import math
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from encoders.mtl import holds, robustness
from encoders.regions import labels, margins
from mission_server.flight.aborts import FlightAborted, LinkLost, MissionPaused
from mission_server.flight.cycles import CycleRecord, cycles_text, region_clearance
from mission_server.flight.niced_thread import run_niced
from mission_server.flight.records import FlightRecord, PlannedMission
from mission_server.flight.start_gate import plan_key
from mission_server.flight.status_reporter import MISSION_MODE_UNKNOWN, StatusReporter
from mission_server.mavlink.links import mavlink
from mission_server.planning.verification import always_avoided_windows

log = logging.getLogger(__name__)

__all__ = ["ResurveyLoop", "CycleRecorder", "CYCLES_KEPT"]

#: cycle records kept in memory (the newest; the state store keeps every record)
CYCLES_KEPT = 500


class CycleRecorder:
    """The verdict and the record of every cycle flown (``cycles``, the newest
    :data:`CYCLES_KEPT`), and the loop's tally (cycles recorded, satisfied, min clearance)."""

    def __init__(self, server: Any, reporter: StatusReporter, lock: threading.RLock) -> None:
        self.server = server
        self.reporter = reporter
        self._lock = lock
        self.cycles: list[CycleRecord] = []
        self.tally: list = [0, 0, math.inf]

    def reset_tally(self) -> None:
        self.tally = [0, 0, math.inf]

    @staticmethod
    def clearance(rec: FlightRecord) -> tuple[float, str | None]:
        """Smallest clearance of the cycle to the obstacles the spec avoids (static, moving;
        flown samples, LOCAL_POSITION_NED and between them) and to the traffic."""
        best, where = math.inf, None
        truth = rec.truth
        if truth is not None and rec.positions:
            names = set(always_avoided_windows(truth.spec, truth.dt, len(rec.positions) - 1)) & set(truth.regions)
            c, w = region_clearance(truth.regions, sorted(names), rec.flown, np.asarray(rec.times))
            if c < best:
                best, where = c, w
            if rec.telemetry:
                T = np.asarray(rec.telemetry, dtype=float)
                c, w = region_clearance(truth.regions, sorted(names), T[:, [2, 1]], T[:, 0])
                if c < best:
                    best, where = c, w
        if rec.traffic_clearance < best:
            icao = rec.traffic_closest
            best, where = rec.traffic_clearance, (f"ADSB{int(icao):06X}" if isinstance(icao, (int, np.integer))
                                                  else "traffic")
        return best, where

    def record(self, pm: PlannedMission, rec: FlightRecord, cycles: int | None) -> CycleRecord:
        """The cycle's :class:`CycleRecord` (kept in ``cycles``, written to the state store)."""
        best, where = self.clearance(rec)
        replans = [r for r in rec.replans if getattr(r, "status", "") != "skipped"]
        plan = pm.plan
        cyc = CycleRecord(
            cycle=rec.cycle, cycles=1 if cycles is None else (None if cycles < 0 else cycles),
            wall_start=rec.utc_start, wall_end=time.time(), duration=float(rec.times[-1]) if rec.times else 0.0,
            plan_cost=None if plan is None else float(plan.objective),
            plan_steps=int(pm.planning.horizon) if pm.planning is not None else 0,
            dt=float(pm.planning.dt) if pm.planning is not None else 0.0,
            replans=len(replans), accepted=sum(1 for r in replans if r.accepted), late=rec.late,
            traffic_replans=rec.traffic_replans, holds=rec.holds, traffic_seen=sorted(rec.traffic_seen),
            min_clearance=best, min_clearance_to=where,
            traffic_clearance=rec.traffic_clearance if math.isfinite(rec.traffic_clearance) else None,
            satisfied=rec.satisfied, robustness=rec.robustness, tasks_done=dict(rec.tasks_done),
            outcome=rec.outcome, message=rec.message, resumed=rec.resumed,
            tasks_before_restart=list(rec.resumed_tasks), plan_key=tuple(pm.key[:3]), link_losses=rec.link_losses,
            outage=rec.outage, tasks_before_outage=list(rec.outage_tasks))
        with self._lock:
            self.cycles.append(cyc)
            if len(self.cycles) > 2 * CYCLES_KEPT:  # (the state store keeps them all)
                del self.cycles[:-CYCLES_KEPT]
            self.tally[0] += 1
            self.tally[1] += bool(cyc.satisfied)
            self.tally[2] = min(self.tally[2], cyc.min_clearance)
        rec.recorded = True
        self.reporter.store_call("write_record", "cycle", cyc.to_json())
        return cyc

    def complete(self, pm: PlannedMission, rec: FlightRecord, cycles: int | None) -> CycleRecord:
        """The verdict on the flown cycle, STATUSTEXT, MISSION_ITEM_REACHED of the last item,
        its record."""
        truth = rec.truth if rec.truth is not None else pm.scenario
        flown = rec.flown
        dt = truth.dt
        rec.satisfied = bool(holds(truth.spec, labels(truth.regions, flown, dt), dt))
        rec.robustness = float(robustness(truth.spec, margins(truth.regions, flown, dt), dt)[0])
        rec.outcome = "complete"
        best, _ = self.clearance(rec)
        verdict = (f"spec satisfied (margin {rec.robustness:.2f} m)" if rec.satisfied
                   else f"spec VIOLATED (by {-rec.robustness:.2f} m)")
        clear = f", min clearance {best:.2f} m" if math.isfinite(best) else ""
        if cycles is None:
            rec.message = (f"mission complete: {len(rec.tasks_done)}/{len(truth.task_items)} tasks, {verdict}, "
                           f"{rec.late} late replans{clear}")
        else:
            rec.message = f"cycle {cycles_text(rec.cycle, cycles)} complete: {verdict}{clear}"
        if rec.link_losses:
            rec.message += f" ({rec.link_losses} link outage{'s' if rec.link_losses > 1 else ''}: the rest replanned)"
        self.reporter.status(mavlink.MAV_SEVERITY_INFO if rec.satisfied else mavlink.MAV_SEVERITY_WARNING,
                             rec.message)
        n_items = len(pm.items[0])
        if n_items:
            self.server.item_reached(n_items - 1)
        return self.record(pm, rec, cycles)


def new_record(pm: PlannedMission, n: int, resumed: Mapping[str, tuple[int, float]] | None) -> FlightRecord:
    """The flight record of cycle ``n`` of ``pm`` (``resumed``: its tasks done before a restart)."""
    rec = FlightRecord(dt=pm.planning.dt, wall_start=time.monotonic(),
                       plan_positions=np.asarray(pm.plan.positions), cycle=n, utc_start=time.time(),
                       plan_key=tuple(pm.key[:3]))
    if resumed is not None:
        rec.tasks_done.update({k: (int(v[0]), float(v[1])) for k, v in resumed.items()})
        rec.resumed_tasks = tuple(resumed)
        rec.resumed = True
    return rec


class ResurveyLoop:
    """Flies the cycles of the mission manager ``manager``. ``resurveying``: a loop with a
    cycle count flies (uploads are accepted for its next cycle); ``cycles``: that count (-1:
    until stopped or cleared; None: a single mission); ``pm`` / ``rec``: the cycle flying."""

    def __init__(self, manager: Any) -> None:
        self.m = manager
        self.recorder = CycleRecorder(manager.server, manager.reporter, manager.lock)
        self.resurveying = False
        self.cycles: int | None = None
        self.pm: PlannedMission | None = None
        self.rec: FlightRecord | None = None
        self.ending = False  # the end action runs (a pause is not taken any more)

    new_record = staticmethod(new_record)

    def fly(self, pm: PlannedMission, *, cycles: int | None, first_cycle: int = 1,
            resumed: Mapping[str, tuple[int, float]] | None = None) -> None:
        """Fly ``pm`` as cycle ``first_cycle`` and, with ``cycles`` (-1: until stopped or
        cleared, N: up to cycle N), the cycles after it; then the end action. ``resumed``:
        tasks of the first cycle done before a restart of the server."""
        m = self.m
        self.recorder.reset_tally()
        self.ending = False
        m.mode_view.start()
        self.pm, self.rec = pm, new_record(pm, first_cycle, resumed)
        with m.lock:
            m.state = "flying"
            m.flight = self.rec
            self.resurveying = cycles is not None
            self.cycles = cycles
        takeoff_seq = None if resumed is not None else next(
            (it.seq for it in pm.items[0] if it.command == mavlink.MAV_CMD_NAV_TAKEOFF), None)
        aborted = False
        try:
            self._fly_cycles(first_cycle, cycles, takeoff_seq)
            self.end_mission(self.pm, cycles)
            m.reporter.store_call("clear_progress")
        except FlightAborted as exc:
            aborted = True
            self._abort(cycles, str(exc), str(exc))
            if not m.stop_event.is_set():  # stopping the server keeps the progress: a restart resumes
                m.reporter.store_call("clear_progress")
        except Exception as exc:
            log.exception("flight failed")
            aborted = True
            self._abort(cycles, f"{type(exc).__name__}: {exc}", f"manager error: {type(exc).__name__}: {exc}")
            m.reporter.store_call("clear_progress")
        finally:
            rec = self.rec
            rec.wall_end = time.monotonic()
            m.mode_view.set(None)
            m.pause.reset()
            with m.lock:
                self.resurveying = False
                m.state = "complete" if rec.outcome == "complete" and not aborted else "aborted"

    def _abort(self, cycles: int | None, message: str, reason: str) -> None:
        """Record the cycle cut short (not one already complete: the abort came between
        cycles) and abort the flight."""
        pm, rec = self.pm, self.rec
        if not rec.recorded:
            rec.outcome, rec.message = "aborted", message
            self.recorder.record(pm, rec, cycles)
        self.m.commander.abort(reason)

    def _current(self, pm: PlannedMission, rec: FlightRecord) -> None:
        self.pm, self.rec = pm, rec
        with self.m.lock:
            self.m.flight = rec

    def _fly_cycles(self, n: int, cycles: int | None, takeoff_seq: int | None) -> None:
        """Announce, prepare and fly cycle ``n``, then the next ones (a cycle cut by a link
        outage goes on with the plan of its rest)."""
        m = self.m
        pm, rec = self.pm, self.rec
        m.reporter.announce_cycle(pm, n, cycles, takeoff_seq)
        m.commander.prepare(pm, takeoff_seq)
        while True:
            m.reporter.save_progress("cycle", pm, rec, cycles, m.epoch)
            try:
                run_niced(functools.partial(m.cycle_flight.fly, pm, rec), m.settings.replan_nice)
            except LinkLost as lost:  # plan the rest of the cycle once the link is back
                pm, rec = m.outage.resume_cycle(pm, rec, cycles, str(lost))
                self._current(pm, rec)
                continue
            except MissionPaused:  # hold; plan the rest of the cycle on resume
                pm, rec = m.pause.hold(pm, rec, cycles)
                self._current(pm, rec)
                continue
            self.recorder.complete(pm, rec, cycles)
            m.reporter.save_progress("between", pm, rec, cycles, m.epoch)
            if m.stop_event.is_set():  # hold, keep the progress: a restart goes on from here
                raise FlightAborted("the mission server stops")
            if cycles is None or (cycles > 0 and n >= cycles):
                return
            nxt = self.next_cycle(n + 1, cycles, m.links.epoch)
            if nxt is None:
                return
            pm, n = nxt, n + 1
            rec = new_record(pm, n, None)
            self._current(pm, rec)
            m.reporter.announce_cycle(pm, n, cycles, None)
            if m.reference.streamer is None:  # the vehicle held by itself after a link outage
                m.commander.prepare(pm, None)

    def next_cycle(self, n: int, cycles: int | None, epoch: int) -> PlannedMission | None:
        """Plan cycle ``n`` from where the vehicle hovers, with the current plans and obstacle
        picture; None (with the reason in a STATUSTEXT) ends the loop. ``epoch``: the link
        losses counted when the last cycle ended (a loss since explains a vehicle that left
        OFFBOARD for a hold: its failsafe). While a plan fails (a solver timeout, error or
        hang; no way around traffic) the vehicle holds where it is (the last setpoint) and the
        planning is tried again, ``cycle_plan_tries`` times in all; a plan that is never
        verified is never flown."""
        m = self.m
        tries = 0
        while not m.stop_event.is_set():
            self._take_vehicle_back(n, epoch)
            items = m.gate.current_plans()
            if not items[0]:
                m.reporter.status(mavlink.MAV_SEVERITY_NOTICE,
                                  f"resurvey ends after cycle {n - 1}: the mission was cleared")
                return None
            home = m.home()
            key = plan_key(items, home)
            t0 = m.plans.start_time()
            lost_before = m.links.epoch
            pm = m.plans.plan_bounded(items, home, key, t0=t0, cycle=n)
            if m.links.epoch != lost_before:
                continue  # the link was lost while planning: plan again from where it is then
            if pm.ok:
                self._ready(pm, key, n, cycles, t0)
                return pm
            tries += 1
            if not self._try_again(pm, n, tries):
                return None
            m.stop_event.wait(m.settings.cycle_retry_wait)
        return None

    def _take_vehicle_back(self, n: int, epoch: int) -> None:
        """Before planning cycle ``n``: wait for a lost link; a vehicle that left OFFBOARD is an
        abort, unless its failsafe after a link outage put it in a hold (then it is taken back
        with the next plan, once it is seen holding)."""
        m = self.m
        links, ref = m.links, m.reference
        if links.lost:
            ref.stop_streaming()  # nothing into the void; PX4's failsafe holds the vehicle
            if not links.await_link():
                raise FlightAborted(f"vehicle link lost between cycles for {m.settings.vehicle_link_wait:g} s; "
                                    "the vehicle's failsafe has it")
        if ref.streamer is not None and not m.telemetry.in_offboard():
            if links.epoch == epoch and not links.failsafe_after_outage():
                raise FlightAborted("the vehicle left OFFBOARD between cycles")
            ref.stop_streaming()  # its failsafe after a link outage: taken back with the next plan
        if ref.streamer is None:
            links.check_vehicle_holding(f"cycle {n}")

    def _ready(self, pm: PlannedMission, key: tuple, n: int, cycles: int | None, t0: float) -> None:
        """A plan for cycle ``n``: the vehicle still holding (and nobody took it meanwhile),
        a note when the plans changed, and its start at the time the moving obstacles were
        placed for."""
        m, tel = self.m, self.m.telemetry
        if m.reference.streamer is None:
            m.links.check_vehicle_holding(f"cycle {n}")
        if m.flight is not None and tuple(key[:3]) != tuple(m.flight.plan_key):
            m.reporter.status(mavlink.MAV_SEVERITY_INFO, f"cycle {cycles_text(n, cycles)} flies the plans "
                                                         "uploaded meanwhile")
        left = (t0 - (tel.now() or t0)) / max(tel.speedup, 0.05)
        if left > 0 and any(r.is_moving for r in pm.planning.regions.values()):
            m.stop_event.wait(left)

    def _try_again(self, pm: PlannedMission, n: int, tries: int) -> bool:
        """No plan for cycle ``n`` after ``tries``: try again (a failed planner, or no way
        around traffic yet; STATUSTEXT) or end the loop (False)."""
        m, s = self.m, self.m.settings
        pic = m.traffic_picture()
        traffic = pic is not None and bool(pic.intruders())
        retry = pm.status == "failed" or (traffic and pm.status != "refused")
        if tries >= s.cycle_plan_tries or not retry:
            m.reporter.status(mavlink.MAV_SEVERITY_ERROR, f"resurvey ends after cycle {n - 1}: cycle {n} has no plan "
                              f"({pm.message})" + (f" after {tries} tries" if tries > 1 else ""))
            return False
        why = "around the traffic" if pm.status != "failed" else (
            "(the planner hung)" if "hung" in pm.message else "(the planner failed)")
        m.reporter.status(mavlink.MAV_SEVERITY_WARNING, f"cycle {n}: no plan yet {why}; holding, trying again in "
                          f"{s.cycle_retry_wait:g} s ({tries + 1}/{s.cycle_plan_tries})")
        return True

    def end_mission(self, pm: PlannedMission, cycles: int | None) -> None:
        """MISSION_CURRENT complete, the loop's summary, settle, then the end action."""
        m = self.m
        self.ending = True
        n_items = len(pm.items[0])
        if cycles is not None:
            count, ok, clear = self.recorder.tally
            m.reporter.status(mavlink.MAV_SEVERITY_INFO, f"mission complete: {count} cycles, {ok} satisfied"
                              + (f", min clearance {clear:.2f} m" if math.isfinite(clear) else ""))
        m.server.set_progress(seq=n_items, state=mavlink.MISSION_STATE_COMPLETE, mode=MISSION_MODE_UNKNOWN)
        m.commander.end_action("z" in pm.planning.vehicle.state_names, "the mission")
