"""Traffic in flight, for the flight loop of :class:`~mission_server.flight.cycle_flight.
CycleFlight` (docs/flight.md, Traffic): :class:`TrafficResponse` checks the plan
in flight against a new traffic picture and plans around a conflict (a rest-of-cycle plan
in a thread, ``RestJob``) or stops and holds; ``TrafficMeter`` measures the clearance of
the flown telemetry to the traffic; ``_rows`` the first rows of a plan, padded."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from shapely.ops import unary_union

from encoders.encoding.problem import EncoderOptions
from encoders.heuristics.first_plan import task_by_task_plan
from encoders.heuristics.staged import rest_at_end
from encoders.mtl.syntax import atoms
from encoders.regions import Region
from mission_server.flight.cycles import (
    braking_states,
    first_conflict,
    rest_spec,
    shift_moving,
    traffic_clearance,
    with_avoided,
)
from mission_server.flight.mission_planner import traffic_regions
from mission_server.flight.records import FlightRecord, Leg, PlannedMission
from mission_server.flight.setpoints import PlanReference
from mission_server.flight.settings import ManagerSettings
from mission_server.flight.telemetry import planner_state
from mission_server.mavlink.links import mavlink
from mission_server.planning.verification import check_plan

log = logging.getLogger(__name__)

__all__ = ["TrafficResponse", "RestJob", "TrafficMeter", "tasks_under_traffic"]


@dataclass
class RestJob:
    """A rest-of-cycle plan being made in a thread (``result`` (states, inputs) or ``error``)."""

    kind: str          # "dodge" (flying the plan until ks) or "hold" (holding until ks)
    ks: int            # the cycle sample the new plan starts at
    version: int       # traffic picture version it plans around
    names: tuple[str, ...] = ()
    budget: float = 0.0
    elapsed: float = 0.0
    thread: Any = None
    result: tuple[np.ndarray, np.ndarray] | None = None
    error: str = ""
    blocked: bool = False  # a task lies under traffic that does not move: no plan can exist now
    started: float = 0.0   # monotonic start


class TrafficMeter:
    """Clearance of the flown LOCAL_POSITION_NED to the traffic, measured as telemetry comes
    in (each new stretch with the picture of that moment, joined to the last point)."""

    def __init__(self) -> None:
        self.i = 0
        self.last: tuple[float, float, float, float] | None = None

    def update(self, recording: list | None, pic: Any, settings: Any, rec: FlightRecord) -> None:
        if recording is None or settings is None:
            return
        new = recording[self.i:]
        if not new:
            return
        self.i += len(new)
        rows = ([self.last] if self.last is not None else []) + list(new)
        self.last = new[-1]
        intruders = pic.intruders()
        if not intruders:
            return
        A = np.asarray(rows, dtype=float)
        heights = [pic.half_height(it) if hasattr(pic, "half_height") else settings.height for it in intruders]
        c, who = traffic_clearance(intruders, settings.radius, heights, A[:, [2, 1]], A[:, 0], -A[:, 3])
        if c < rec.traffic_clearance:
            rec.traffic_clearance, rec.traffic_closest = c, who


def tasks_under_traffic(truth: Any, spec: Any, traffic: Mapping[str, Region], margin: float) -> str | None:
    """Why no plan of the rest can exist now, or None: a task still to do whose every point
    ``margin`` inside it is within ``margin`` of an aircraft's protection volume that does not
    move (a report of zero speed). A moving one may clear the task later, so it is left to the
    planner."""
    still = [a for a in atoms(spec) if a in getattr(truth, "task_dwell", {})]
    grown = {n: r.polygon.buffer(margin) for n, r in traffic.items() if not r.is_moving}
    if not still or not grown:
        return None
    cover = unary_union(list(grown.values()))
    for name in sorted(still):
        inner = truth.regions[name].polygon.buffer(-margin)
        if not inner.is_empty and inner.difference(cover).is_empty:
            who = ", ".join(sorted(n for n, g in grown.items() if g.intersects(inner)))
            return f"task {name} lies inside the protection volume of {who or 'the traffic'}"
    return None


def _rows(a: np.ndarray, n: int, zero: bool = False) -> np.ndarray:
    """The first n rows of ``a``, padded with its last row (or zeros) when it has fewer."""
    a = np.asarray(a, dtype=float)
    if a.shape[0] >= n:
        return a[:n].copy()
    fill = np.zeros((n - a.shape[0], a.shape[1])) if zero or a.shape[0] == 0 else np.repeat(a[-1:], n - a.shape[0], 0)
    return np.vstack([a, fill])


class TrafficResponse:
    """What the flight loop does about traffic (and moving obstacles) in flight: ``settings``,
    the vehicle's ``telemetry``, ``status(severity, text)`` for STATUSTEXT and
    ``set_reference(ref)`` to fly a new plan or the braking reference."""

    def __init__(self, settings: ManagerSettings, telemetry: Any, status: Callable[[int, str], None],
                 set_reference: Callable[..., None]) -> None:
        self.settings = settings
        self.telemetry = telemetry
        self._status = status
        self._set_reference = set_reference
        self.allowance = float(settings.traffic_replan_time)

    def m_need(self, dt: float) -> int:
        """Samples a rest-of-cycle plan gets (``allowance`` wall seconds, + 1)."""
        return int(math.ceil(self.allowance * max(self.telemetry.speedup, 1e-3) / dt)) + 1

    def note_plan_time(self, seconds: float) -> None:
        """A rest-of-cycle plan took ``seconds`` (or was still running then): the allowance of
        the next one is ``traffic_replan_time``, or 1.3 times this when that is more (at most 4
        times the setting), so that a loaded machine stops missing its budget and holding again."""
        base = float(self.settings.traffic_replan_time)
        self.allowance = max(base, min(4.0 * base, 1.3 * float(seconds)))

    def measured_state(self, leg: Leg, k: int, t_start: float) -> np.ndarray:
        model, dt = leg.base_plan.vehicle, leg.base_plan.dt
        st = self.telemetry.state_at(t_start + k * dt)
        ref = leg.states[min(k, leg.N)]
        if st is None:
            return ref.copy()
        aerial = "z" in model.state_names
        att = self.telemetry.attitude if self.settings.measured_attitude or not aerial else None
        return planner_state(model, ref, st[0], st[1], att)

    def obstacles_changed(self, leg: Leg, rec: FlightRecord, pm: PlannedMission, pic: Any,
                           moving: Mapping[str, Region], version: int, k: int, now: float, t_start: float,
                           planner_for: Callable[[Any], Any]) -> tuple[RestJob | None, dict | None]:
        """The traffic picture changed (or the cycle starts): the planner gets the new regions;
        a plan that now conflicts is replanned around them in time, else the vehicle stops."""
        s = self.settings
        model, dt = leg.base_plan.vehicle, leg.base_plan.dt
        pos_idx = list(model.position_index)
        k1 = k + 1
        traffic = traffic_regions(pic, t_start, pm.altitude, leg.base_plan, leg.N * dt)
        before = set(leg.traffic)
        leg.version, leg.traffic = version, tuple(sorted(traffic))
        leg.planning = with_avoided(leg.base_plan, traffic, k1 * dt)
        rec.traffic_seen.update(traffic)
        positions = np.vstack([rec.flown[:k1], leg.states[k1:, pos_idx]])
        conflict = first_conflict(positions, {**moving, **traffic}, dt, k1, 0.5 * s.margin)
        if conflict is None:
            leg.planner = planner_for(leg.planning)
            new = set(traffic) - before
            if new:
                self._status(mavlink.MAV_SEVERITY_INFO, f"traffic: {', '.join(sorted(new))} seen; the plan keeps clear")
            return None, None
        kc, who = conflict
        lead = (kc - k) * dt
        m = self.m_need(dt)
        if kc - k1 - 2 >= m:
            ks = k1 + min(2 * m, kc - k1 - 3)  # up to twice the nominal time, if the conflict is that far
            x_s = np.clip(leg.states[ks] + (self.measured_state(leg, k, t_start) - leg.states[k]),
                          model.state_lower, model.state_upper)
            self._status(mavlink.MAV_SEVERITY_NOTICE,
                         f"traffic: {who} conflicts with the plan in {lead:.1f} s; "
                         "planning around it")
            return self.rest_job(leg, rec, pm, pic, "dodge", ks, x_s, t_start, now), None
        # no time to plan around it before the conflict: stop, unless stopping is no better
        x = self.measured_state(leg, k, t_start)
        B, _ = braking_states(model, x, dt)
        pad = max(leg.N, kc) + 2 - k1
        hold_pos = np.vstack([rec.flown[:k1], B[1:, pos_idx], np.repeat(B[-1:, pos_idx], max(pad, 1), axis=0)])
        worse = first_conflict(hold_pos, {**moving, **traffic}, dt, k1, 0.5 * s.margin)
        if worse is not None and worse[0] <= kc:
            ks = max(k1 + 1, kc - 2)
            x_s = np.clip(leg.states[min(ks, leg.N)] + (x - leg.states[k]), model.state_lower, model.state_upper)
            self._status(mavlink.MAV_SEVERITY_WARNING,
                         f"traffic: {who} conflicts with the plan in {lead:.1f} s and stopping "
                         "does not avoid it; replanning")
            return self.rest_job(leg, rec, pm, pic, "dodge", ks, x_s, t_start, now), None
        return None, self.begin_hold(leg, rec, pm, k, t_start,
                                      f"{who} conflicts with the plan in {lead:.1f} s, no time to plan around it")

    def begin_hold(self, leg: Leg, rec: FlightRecord, pm: PlannedMission, k: int, t_start: float,
                    reason: str) -> dict[str, Any]:
        """Stop where the vehicle is (braking reference, then hold) and say why."""
        model, dt = leg.base_plan.vehicle, leg.base_plan.dt
        B, Ub = braking_states(model, self.measured_state(leg, k, t_start), dt)
        leg.states = np.vstack([_rows(leg.states, k), B])
        leg.inputs = np.vstack([_rows(leg.inputs, k, zero=True), Ub])
        leg.planner = None
        self._set_reference(PlanReference.from_plan(model, leg.states, pm.altitude))
        rec.holds += 1
        self._status(mavlink.MAV_SEVERITY_WARNING, f"traffic: {reason}; holding position")
        return {"since": k, "t": self.telemetry.now() or t_start, "retry": k, "end": k + len(B) - 1}

    def hold_job(self, leg: Leg, rec: FlightRecord, pm: PlannedMission, pic: Any, hold: dict[str, Any],
                  k: int, now: float, t_start: float) -> RestJob:
        """Plan the rest of the cycle from the hold position (at rest)."""
        ks = max(hold["end"], k + self.m_need(leg.base_plan.dt))
        hold["retry"] = ks + 1
        x_s = leg.states[min(hold["end"], leg.N)].copy()
        return self.rest_job(leg, rec, pm, pic, "hold", ks, x_s, t_start, now)

    def rest_job(self, leg: Leg, rec: FlightRecord, pm: PlannedMission, pic: Any, kind: str, ks: int,
                  x_s: np.ndarray, t_start: float, now: float) -> RestJob:
        """Start planning, in a thread, the rest of the cycle (the tasks not yet done, the
        end) from state ``x_s`` at sample ``ks``, around the obstacles where they will be."""
        s, tel = self.settings, self.telemetry
        dt = leg.base_plan.dt
        t0 = t_start + ks * dt
        budget = max(0.3, 0.8 * (t0 - now) / max(tel.speedup, 1e-3))
        traffic = traffic_regions(pic, t0, pm.altitude, leg.base_plan, max(leg.N - ks, 0) * dt + 30.0)
        spec = rest_spec(leg.truth.spec, rec.tasks_done, leg.truth.task_dwell)
        plan_sc = with_avoided(shift_moving(leg.base_plan, ks * dt), traffic, 0.0, spec=spec).with_initial_state(x_s)
        check_sc = with_avoided(shift_moving(leg.base_check, ks * dt), traffic, 0.0, spec=spec) \
            .with_initial_state(x_s)
        job = RestJob(kind=kind, ks=ks, version=pic.version() if pic is not None else leg.version,
                       names=tuple(sorted(traffic)), budget=budget, started=time.monotonic())
        options = EncoderOptions(inset=s.margin, clearance=max(s.margin, 1e-3))
        rest = rest_at_end(plan_sc.vehicle, plan_sc.regions, leg.truth.end_region, pm.altitude)
        deadline = time.monotonic() + budget

        def work() -> None:
            w0 = time.monotonic()
            try:
                why = tasks_under_traffic(leg.truth, spec, traffic, s.margin)
                if why is not None:
                    job.error, job.blocked = why, True
                    return
                r = task_by_task_plan(plan_sc.problem(), options, s.backend,
                                      stage_time=max(0.2, min(s.stage_time, budget)), deadline=deadline, rest=rest)
                if r is None:
                    job.error = f"no plan within {budget:.1f} s"
                    return
                X, U = r
                report = check_plan(check_sc.with_horizon(U.shape[0]), X, U)
                if not report.ok:
                    job.error = "the plan failed its check: " + "; ".join(report.problems)
                    return
                job.result = (X, U)
            except Exception as exc:  # a failed job means holding
                log.exception("rest-of-cycle plan failed")
                job.error = f"{type(exc).__name__}: {exc}"
            finally:
                job.elapsed = time.monotonic() - w0
                log.info("rest-of-cycle plan (%s from sample %d, %.2f s budget): %s in %.2f s", kind, ks, budget,
                         "found" if job.result is not None else job.error, job.elapsed)

        job.thread = threading.Thread(target=work, name="traffic-replan", daemon=True)
        job.thread.start()
        return job

    def rest_job_done(self, job: RestJob, leg: Leg, rec: FlightRecord, pm: PlannedMission, pic: Any,
                       moving: Mapping[str, Region], hold: dict[str, Any] | None, k: int, now: float,
                       t_start: float, planner_for: Callable[[Any], Any]) -> dict[str, Any] | None:
        """Splice a rest-of-cycle plan in at its sample, or stop / try again (returns the hold)."""
        s = self.settings
        model, dt = leg.base_plan.vehicle, leg.base_plan.dt
        pos_idx = list(model.position_index)
        ks = job.ks
        reason = job.error or "late"
        if not job.blocked:
            running = job.thread is not None and job.thread.is_alive()
            self.note_plan_time(time.monotonic() - job.started if running else job.elapsed)
        if job.result is not None and now < t_start + (ks - 0.1) * dt and ks > k:
            X, U = job.result
            states = np.vstack([_rows(leg.states, ks), X])
            inputs = np.vstack([_rows(leg.inputs, ks, zero=True), U])
            traffic = traffic_regions(pic, t_start, pm.altitude, leg.base_plan, (states.shape[0] - 1) * dt)
            k1 = k + 1
            positions = np.vstack([rec.flown[:k1], states[k1:, pos_idx]])
            c = first_conflict(positions, {**moving, **traffic}, dt, ks, 0.25 * s.margin)
            if c is None:
                n = states.shape[0] - 1
                leg.states, leg.inputs = states, inputs
                leg.truth = leg.truth.with_horizon(n)
                leg.base_plan, leg.base_check = leg.base_plan.with_horizon(n), leg.base_check.with_horizon(n)
                leg.planning = with_avoided(leg.base_plan, traffic, k1 * dt)
                leg.traffic = tuple(sorted(traffic))
                leg.version = job.version
                leg.planner = planner_for(leg.planning)
                rec.truth = leg.truth
                self._set_reference(PlanReference.from_plan(model, states, pm.altitude))
                rec.traffic_replans += 1
                held = "" if hold is None else f" (holding since {hold['since'] * dt:g} s)"
                self._status(mavlink.MAV_SEVERITY_NOTICE,
                             f"traffic: new plan around {', '.join(job.names) or 'the obstacles'} "
                             f"from {ks * dt:g} s{held}")
                return None
            reason = f"the traffic moved while planning ({c[1]})"
        log.info("rest-of-cycle plan (%s, sample %d) not used: %s", job.kind, ks, reason)
        if job.kind == "dodge" or hold is None:
            what = "no plan around the traffic" if job.blocked else "no plan around the traffic in time"
            return self.begin_hold(leg, rec, pm, k, t_start, f"{what} ({reason})")
        hold["retry"] = k + 1
        return hold
