"""Flying one cycle: :class:`CycleFlight` runs the loop of a cycle (steps 4 and 5 of the life
cycle in docs/flight.md) as a :class:`CycleRun`, a mode in the style of PX4's navigator:
set up when the cycle starts, one pass of the loop per call of :meth:`CycleRun.on_active`
until the cycle is flown, and its replan thread noted when it ends.

One pass: record the samples whose time has come (the MTL monitor says which tasks are done,
MISSION_ITEM_REACHED, MISSION_CURRENT), stop at the horizon or early when everything is done
and the vehicle holds in the end region, check that the vehicle is still in OFFBOARD, take
the replan of its thread (or note it late or stuck), react to moving obstacles and traffic
(:class:`~mission_server.flight.traffic_response.TrafficResponse`), start the replan for the
next sample (:class:`~mission_server.flight.replans.ReplanRunner`), sleep until the next
sample. The flight loop never waits for a solver."""

from __future__ import annotations

import logging
import math
import threading
from typing import Any

import numpy as np

from encoders.encoding.problem import EncoderOptions
from encoders.mtl import holds, parse
from encoders.mtl.syntax import format_number
from encoders.regions import labels
from mission_server.flight.aborts import FlightAborted, LinkLost, MissionPaused
from mission_server.flight.checks import dwell_done, plan_holding
from mission_server.flight.cycles import braking_states, shift_moving
from mission_server.flight.records import FlightRecord, Leg, PlannedMission
from mission_server.flight.replans import ReplanJob, ReplanRunner, Throttle
from mission_server.flight.setpoints import PlanReference
from mission_server.flight.telemetry import planner_state
from mission_server.flight.traffic_response import RestJob, TrafficMeter, TrafficResponse
from mission_server.mavlink.links import mavlink
from mission_server.planning.receding import RecedingHorizonPlanner, RecedingSettings
from mission_server.planning.verification import always_avoided_windows

log = logging.getLogger(__name__)

__all__ = ["CycleFlight", "CycleRun", "flight_receding_settings"]


def flight_receding_settings(s: Any) -> RecedingSettings:
    """The receding planner's settings in flight, from the manager's ``s``
    (:class:`~mission_server.flight.settings.ManagerSettings`): its window, backend and window
    MILP, 0.1 s a window, the flight margin as the tube of tracking errors and as the encoding's
    inset and clearance. The last windows end in the plan's final state: the manager's plans end
    at rest in the end region, and a window that dropped the rest would end the flight at speed
    there, the hold after it braking beyond the plan."""
    return RecedingSettings(window=s.window, backend=s.replan_backend, deadline=0.1, nominal_within=s.margin,
                            full_replan_deadline=0.05, threads=1, improvement=s.window_milp, keep_end=True,
                            encoding=EncoderOptions(inset=s.margin, clearance=max(s.margin, 1e-3)))


class CycleFlight:
    """Flies the cycles of the mission manager ``manager`` (its settings, telemetry, links,
    reference output and reports), one at a time. ``replan_stuck`` / ``rest_stuck``: a replan
    or a rest-of-cycle plan still running past its deadline (no new one until it returns; it
    may outlive its cycle)."""

    def __init__(self, manager: Any) -> None:
        self.m = manager
        s, tel = manager.settings, manager.telemetry
        self.replans = ReplanRunner(s, tel, manager.reporter.status, manager.reference.set)
        self.traffic = TrafficResponse(s, tel, manager.reporter.status, manager.reference.set)
        self.replan_stuck: threading.Thread | None = None
        self.rest_stuck: threading.Thread | None = None

    def fly(self, pm: PlannedMission, rec: FlightRecord) -> None:
        """Fly one cycle of ``pm`` into ``rec``; time 0 is the vehicle's time now (the first
        cycle's also the loop's epoch). Raises FlightAborted or LinkLost."""
        tel = self.m.telemetry
        t_start = tel.now()
        if t_start is None:
            raise FlightAborted("no vehicle time")
        if self.m.epoch is None:
            self.m.epoch = t_start
        tel.recording = []
        try:
            run = CycleRun(self, pm, rec, t_start)
            try:
                while not run.on_active():
                    pass
            finally:
                run.on_inactivation()
            run.on_flown()
        finally:
            recording, tel.recording = tel.recording, None
            if recording:
                rec.telemetry = [(t - t_start, n, e, d) for (t, n, e, d) in recording]


class CycleRun:
    """One cycle in flight: its leg (scenarios and current plan), the samples recorded
    (``k_rec``), the replan running (``rj``), a traffic hold or rest-of-cycle plan."""

    def __init__(self, flight: CycleFlight, pm: PlannedMission, rec: FlightRecord, t_start: float) -> None:
        """on_activation: the cycle's scenarios shifted to its start, the reference, the
        replanner, the task formulas ``F G[0,d] T`` and the obstacles to watch."""
        m = flight.m
        self.flight, self.m, self.pm, self.rec, self.t_start = flight, m, pm, rec, t_start
        s = m.settings
        self.model, self.dt = pm.planning.vehicle, pm.planning.dt
        self.pos_idx = list(self.model.position_index)
        self.leg = leg = self._leg(pm, 0.0 if pm.t0 is None else t_start - pm.t0)
        rec.truth = leg.truth
        m.reference.set(PlanReference.from_plan(self.model, leg.states, pm.altitude), t_start)
        leg.planner = self.planner_for(leg.planning)
        self.aerial = "z" in self.model.state_names
        truth = leg.truth
        self.task_formulas = {n: parse(f"F G[0,{format_number(d)}] {n}" if d > 0 else f"F {n}")
                              for n, d in truth.task_dwell.items()}
        end = truth.end_region
        self.end_formula = parse(f"G {end}") if end else None
        avoided = set(always_avoided_windows(truth.spec, self.dt, leg.N)) & set(truth.regions)
        self.moving = {n: r for n, r in leg.base_check.regions.items() if n in avoided and r.is_moving}
        self.pic = m.traffic_picture()
        self.meter = TrafficMeter()
        self.k_rec, self.k_replan = -1, -1
        self.off_since: float | None = None
        self.late = Throttle(s.late_report_period)
        self.errors = Throttle(s.late_report_period)
        self.hold: dict[str, Any] | None = None
        self.job: RestJob | None = None
        self.rj: ReplanJob | None = None  # the replan running in its thread
        self.recheck = bool(self.moving) or self.pic is not None  # the obstacles where they are now, at once

    @staticmethod
    def _leg(pm: PlannedMission, shift: float) -> Leg:
        """The plan and its scenarios at the plan's horizon, moving obstacles shifted to the
        cycle's start."""
        X0, U0 = np.asarray(pm.plan.states, dtype=float), np.asarray(pm.plan.inputs, dtype=float)
        n0 = X0.shape[0] - 1
        base_plan = pm.base_planning if pm.base_planning is not None else pm.planning
        base_check = pm.base_check if pm.base_check is not None else (pm.check or pm.planning)
        return Leg(truth=shift_moving(pm.scenario.with_horizon(n0), shift),
                   base_plan=shift_moving(base_plan.with_horizon(n0), shift),
                   base_check=shift_moving(base_check.with_horizon(n0), shift),
                   planning=shift_moving(pm.planning.with_horizon(n0), shift), states=X0.copy(), inputs=U0.copy())

    def planner_for(self, sc: Any) -> Any:
        """A receding-horizon replanner of ``sc`` around the leg's plan (None without ``replan``)."""
        s = self.m.settings
        if not s.replan:
            return None
        return RecedingHorizonPlanner(sc, flight_receding_settings(s), self.leg.states, self.leg.inputs)

    # -- the mode's life
    def on_active(self) -> bool:
        """One pass of the flight loop; True when the cycle is flown (``rec.outcome``)."""
        m, tel = self.m, self.m.telemetry
        if m.stop_event.is_set():
            raise FlightAborted("the mission server stops")
        m.links.check_link()
        if m.links.lost:
            raise LinkLost("the vehicle link is lost")
        now = tel.now() or self.t_start
        kv = int(math.floor((now - self.t_start) / self.dt + 1e-9))
        N = self.leg.N
        self._record_samples(now, kv if (self.hold is not None or self.job is not None) else min(kv, N))
        if tel.position_age() > 2 * m.settings.vehicle_link_timeout:
            raise FlightAborted(f"no LOCAL_POSITION_NED from the vehicle for {tel.position_age():.1f} s "
                                "(its HEARTBEAT still comes): cannot monitor the flight")
        version = self._traffic_version(now)
        free = self.hold is None and self.job is None
        if free and self._ended(N):
            return True
        if m.pause.requested():
            self._pause(now)
        self._check_offboard(now)
        on_time = self.k_rec >= 0 and self.k_rec == kv
        self._collect_replan()
        if self._obstacles(now, on_time, version):
            return False
        if free and self._replan(now, on_time, N):
            return False
        # sleep until the next sample (or a short while)
        wait = ((self.k_rec + 1) * self.dt + self.t_start - now) / max(tel.speedup, 1e-3)
        m.stop_event.wait(min(max(wait, 0.002), 0.02))
        return False

    def on_inactivation(self) -> None:
        """A replan (or a rest-of-cycle plan) still running when the cycle ends: no new one
        until it returns. The window MILP after the last replan is stopped."""
        if self.leg.planner is not None:
            self.leg.planner.close(wait=False)
        if self.rj is not None and self.rj.thread.is_alive():
            self.flight.replan_stuck = self.rj.thread
        if self.job is not None and self.job.thread is not None and self.job.thread.is_alive():
            self.flight.rest_stuck = self.job.thread

    def _pause(self, now: float) -> None:
        """A ground station paused the mission: brake to a hold where the vehicle is now (a
        straight deceleration as the reference, from vehicle time ``now``) and cut the cycle."""
        m, tel = self.m, self.m.telemetry
        k = min(max(self.k_rec, 0), self.leg.N)
        st = tel.state_at(now)
        x = self.leg.states[k].copy()
        if st is not None:
            att = tel.attitude if m.settings.measured_attitude or not self.aerial else None
            x = planner_state(self.model, x, st[0], st[1], att)
        B, _ = braking_states(self.model, x, self.dt)
        m.reference.set(PlanReference.from_plan(self.model, B, self.pm.altitude), now)
        raise MissionPaused(f"paused {now - self.t_start:.1f} s into the cycle")

    def on_flown(self) -> None:
        """The cycle flown to its end: the record keeps the plan flown and its truth."""
        self.rec.plan_positions = self.leg.states[:, self.pos_idx].copy()
        self.rec.truth = self.leg.truth

    # -- the steps of a pass
    def _record_samples(self, now: float, limit: int) -> None:
        """Record the samples whose time has come and that telemetry covers (never more than
        half a wall second extrapolated: a silent link records nothing); monitor each."""
        tel, rec, dt = self.m.telemetry, self.rec, self.dt
        while self.k_rec < limit:
            j = self.k_rec + 1
            tj = self.t_start + j * dt
            ahead = tj - tel.latest_time()
            if ahead > 0 and (now - tj < 0.1 * max(tel.speedup, 1.0) or ahead > 0.5 * tel.speedup):
                break  # wait a moment for the message after tj
            st = tel.state_at(tj)
            rec.times.append(j * dt)
            rec.positions.append(st[0][:2].copy())
            self.k_rec = j
            try:
                self._monitor(self.k_rec)
            except Exception as exc:
                log.exception("monitor failed")
                self.m.reporter.status(mavlink.MAV_SEVERITY_ERROR,
                                       f"manager error (monitor): {exc}; flying the last verified plan")

    def _monitor(self, k: int) -> None:
        """Tasks done on the flown samples 0..k; MISSION_CURRENT = the task the plan does next."""
        m, pm, rec, server = self.m, self.pm, self.rec, self.m.server
        plan_states = self.leg.states
        truth = rec.truth if rec.truth is not None else pm.scenario
        dt = truth.dt
        flown = rec.flown
        lab = labels(truth.regions, flown, dt)
        for name, f in self.task_formulas.items():
            if name not in rec.tasks_done and holds(f, lab, dt):
                seq = truth.task_items[name]
                rec.tasks_done[name] = (seq, k * dt)
                # durable before it is told
                m.reporter.save_progress("cycle", pm, rec, m.resurvey_loop.cycles, m.epoch)
                server.item_reached(seq)
                m.reporter.status(mavlink.MAV_SEVERITY_INFO, f"task {name} (item {seq}) done at {k * dt:g} s "
                                                             f"[{len(rec.tasks_done)}/{len(self.task_formulas)}]")
        todo = [n for n in self.task_formulas if n not in rec.tasks_done]
        if not todo:  # on the way to the end: the last item (e.g. RETURN_TO_LAUNCH) is current
            if pm.items[0]:
                server.set_progress(seq=len(pm.items[0]) - 1)
            return
        ix, iy = pm.planning.vehicle.position_index
        full = np.vstack([flown, plan_states[k + 1:, [ix, iy]]])
        lab_full = labels({n: truth.regions[n] for n in todo}, full, dt)
        when = {n: dwell_done(lab_full[n], int(round(truth.task_dwell[n] / dt))) for n in todo}
        nxt = min(todo, key=lambda n: (when[n] if when[n] is not None else math.inf, truth.task_items[n]))
        server.set_progress(seq=truth.task_items[nxt])

    def _traffic_version(self, now: float) -> int:
        """The traffic picture's version (the leg's without one); measures the clearance of the
        telemetry to the traffic and drops stale aircraft."""
        if self.pic is None:
            return self.leg.version
        self.meter.update(self.m.telemetry.recording, self.pic, self.m.traffic_settings, self.rec)
        self.pic.prune(now)
        return self.pic.version()

    def _ended(self, N: int) -> bool:
        """The horizon reached, or every task done with the rest of the plan holding still in
        the end region (its end condition holds on the flown samples and the rest)."""
        rec, leg, k = self.rec, self.leg, self.k_rec
        if k >= N:
            rec.outcome = "horizon"
            return True
        if k >= 0 and len(rec.tasks_done) == len(self.task_formulas) and self.end_formula is not None \
                and plan_holding(self.model, leg.states[k:]):
            rest = np.vstack([rec.flown[-1:], leg.states[k + 1:, self.pos_idx]])
            if holds(self.end_formula, labels(leg.truth.regions, rest, self.dt), self.dt):
                rec.outcome = "early"
                return True
        return False

    def _check_offboard(self, now: float) -> None:
        """The vehicle must stay in OFFBOARD: out of it for ``offboard_grace`` vehicle seconds
        is an abort, or a link outage when its link fell silent and it failed safe."""
        tel = self.m.telemetry
        if tel.in_offboard():
            self.off_since = None
            return
        self.off_since = now if self.off_since is None else self.off_since
        if now - self.off_since > self.m.settings.offboard_grace:
            if self.m.links.failsafe_after_outage():
                raise LinkLost(f"the vehicle link fell silent for {tel.last_gap[1]:.1f} s and the "
                               f"vehicle failed safe ({tel.mode_name()})")
            raise FlightAborted(f"the vehicle left OFFBOARD ({tel.mode_name()}); holding")

    def _collect_replan(self) -> None:
        """The replan in its thread: take it when it returned, else note that it is late / stuck."""
        rj = self.rj
        if rj is None:
            return
        if not rj.thread.is_alive():
            self.flight.replans.done(rj, self.leg, self.rec, self.pm, self.model, self.late, self.errors)
            self.rj = None
        else:
            self.flight.replans.overdue(rj, self.rec, self.late)

    def _obstacles(self, now: float, on_time: bool, version: int) -> bool:
        """Moving obstacles and traffic: take a rest-of-cycle plan, check the plan against a
        changed picture, or plan again from a hold. True when the pass is to start over."""
        flight, s = self.flight, self.m.settings
        job, k = self.job, self.k_rec
        if job is not None:
            overdue = now >= self.t_start + (job.ks - 0.1) * self.dt and job.thread.is_alive()
            if overdue:  # not ready when needed: as late (a dodge stops), the thread is left
                job.error = job.error or f"not ready by {job.ks * self.dt:g} s"
                flight.rest_stuck = job.thread
            if overdue or not job.thread.is_alive():
                self.hold = flight.traffic.rest_job_done(job, self.leg, self.rec, self.pm, self.pic, self.moving,
                                                         self.hold, k, now, self.t_start, self.planner_for)
                self.job = None
                return True
        elif on_time and self.hold is None and (self.recheck or version != self.leg.version):
            self.recheck = False
            self.job, self.hold = flight.traffic.obstacles_changed(self.leg, self.rec, self.pm, self.pic, self.moving,
                                                                   version, k, now, self.t_start, self.planner_for)
            return True
        elif on_time and self.hold is not None:
            if now - self.hold["t"] > s.traffic_hold_timeout:
                raise FlightAborted(f"traffic: no safe plan for {s.traffic_hold_timeout:g} s of holding")
            stuck = flight.rest_stuck is not None and flight.rest_stuck.is_alive()
            if k >= self.hold["retry"] and not stuck:
                self.job = flight.traffic.hold_job(self.leg, self.rec, self.pm, self.pic, self.hold, k, now,
                                                   self.t_start)
                return True
        return False

    def _replan(self, now: float, on_time: bool, N: int) -> bool:
        """Start the replan from the state predicted at the next sample, due before that
        sample (not in the last ``window`` steps). True when the pass is to start over."""
        flight, s, tel = self.flight, self.m.settings, self.m.telemetry
        planner = self.leg.planner
        busy = self.rj is not None or (flight.replan_stuck is not None and flight.replan_stuck.is_alive())
        if planner is None or busy or self.k_rec <= self.k_replan or not on_time or self.k_rec + 1 + s.window >= N:
            return False
        self.k_replan = self.k_rec
        due = self.t_start + (self.k_rec + 1) * self.dt
        budget = (due - now) / max(tel.speedup, 1e-3)  # wall seconds left
        if budget > 0.02:
            self.rj = flight.replans.start(planner, self.leg, self.rec, self.model, self.aerial, self.k_rec, due,
                                           budget, self.t_start)
        return True
