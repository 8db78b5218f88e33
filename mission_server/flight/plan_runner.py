"""Planning for the mission manager, with its reports: :class:`PlanRunner` plans the current
plans from where the vehicle is (:class:`~mission_server.flight.mission_planner.MissionPlanner`),
never raising (an internal error is a ``failed`` result), says the outcome in a STATUSTEXT
and writes a plan record; in flight it plans in a thread given up as hung after
``time_limit + solver_grace`` wall seconds. :func:`start_position` is the vehicle's planar
position a plan starts from."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from mission_server.flight.mission_planner import MissionPlanner
from mission_server.flight.niced_thread import run_niced
from mission_server.flight.records import PlannedMission
from mission_server.flight.settings import ManagerSettings
from mission_server.flight.status_reporter import StatusReporter
from mission_server.mavlink.links import mavlink
from mission_server.missions.items import MissionItem, MissionType
from mission_server.missions.plan_geometry import command_name
from mission_server.missions.translation import STEP_NOTE

log = logging.getLogger(__name__)

__all__ = ["PlanRunner", "start_position"]

Plans = tuple[tuple[MissionItem, ...], ...]
Home = tuple[float, float, float]


def start_position(telemetry: Any) -> np.ndarray:
    """The vehicle's planar (ENU x, y) position, the origin before any telemetry."""
    p = telemetry.position()
    return np.zeros(2) if p is None else p[0][:2].copy()


class PlanRunner:
    """Plans a mission with ``planner`` and reports it through ``reporter``.

    ``last_wall``: wall seconds the last successful planning took (it sets how far ahead a
    plan made in flight starts, :meth:`start_time`)."""

    def __init__(self, settings: ManagerSettings, telemetry: Any, planner: MissionPlanner,
                 reporter: StatusReporter) -> None:
        self.settings = settings
        self.telemetry = telemetry
        self.planner = planner
        self.reporter = reporter
        self.last_wall = 3.0

    def start_time(self) -> float:
        """The vehicle time a plan made now in flight starts at: after the planning is done
        (1.5 times the last one's wall time + 0.5 s, at least 1 s, in vehicle seconds)."""
        tel = self.telemetry
        return (tel.now() or 0.0) + max(1.0, 1.5 * self.last_wall + 0.5) * tel.speedup

    def make(self, items: Plans, home: Home, key: tuple, *, t0: float | None = None,
             done: Sequence[str] = ()) -> PlannedMission:
        """Plan ``items`` from the vehicle's position now, without a report. ``t0``: the vehicle
        time the plan starts at (moving obstacles and traffic are placed for it); ``done``:
        tasks already done (the specification asks only for the rest)."""
        w0 = time.monotonic()
        start = start_position(self.telemetry)
        try:
            pm = self.planner.plan(items, home, key, start, t0=t0, done=tuple(done))
        except Exception as exc:  # reported, never raised into the worker
            log.exception("planning failed")
            pm = PlannedMission(key, "failed", mavlink.MAV_RESULT_FAILED,
                                f"no plan: internal error: {type(exc).__name__}: {exc}", start, items=items)
        pm.wall_time = time.monotonic() - w0
        pm.t0 = t0
        if pm.ok:
            self.last_wall = pm.wall_time
        return pm

    def report(self, pm: PlannedMission, *, cycle: int | None = None, in_flight: bool = False,
               abandoned: threading.Event | None = None) -> None:
        """STATUSTEXT of the outcome (``plan found: cost C, ...`` or why there is none) and the
        plan record. A planning given up as hung (``abandoned`` set) says nothing."""
        if abandoned is not None and abandoned.is_set():
            log.warning("a planning given up as hung returned after %.1f s: %s", pm.wall_time, pm.message)
            self.reporter.write_plan_record(pm, cycle)
            return
        if not in_flight:
            self._report_notes(pm)
        if pm.ok:
            r = pm.plan
            what = f"cycle {cycle} plan" if cycle is not None else "plan found"
            # the relative gap (cost - bound) / cost: 0 % is proven optimal
            proven = f", gap {r.gap:.1%} to the bound" if r.gap is not None else ""
            ready = "" if in_flight else "; ready"
            self.reporter.status(mavlink.MAV_SEVERITY_INFO,
                                 f"{what}: cost {r.objective:.3g}{proven}, {pm.planning.horizon} steps of "
                                 f"{pm.planning.dt:g} s ({pm.wall_time:.1f} s to plan){ready}")
        else:
            severity = mavlink.MAV_SEVERITY_ERROR if pm.status != "failed" else mavlink.MAV_SEVERITY_WARNING
            self.reporter.status(severity, pm.message)
        self.reporter.write_plan_record(pm, cycle)

    def _report_notes(self, pm: PlannedMission) -> None:
        """The step mission_spec.auto_dt chose, if it lengthened it; one STATUSTEXT for the items
        stored but not acted on (camera, gimbal, speed, payload items, the fence return point:
        ``N items kept, not acted on: mission 2 SET_CAMERA_MODE, ...``), each also in the log with
        its reason."""
        scenario = pm.scenario
        for note in getattr(scenario, "notes", ()):
            if note.startswith(STEP_NOTE):  # mission_spec.auto_dt lengthened the step
                self.reporter.status(mavlink.MAV_SEVERITY_NOTICE, note)
        kept = getattr(scenario, "kept_items", ())
        if not kept:
            return
        for note in getattr(scenario, "notes", ()):
            if "kept, not acted on" in note:
                log.info("%s", note)
        listed = ", ".join(f"{MissionType(t).name.lower()} {seq} {command_name(cmd)}" for t, seq, cmd in kept)
        self.reporter.status(mavlink.MAV_SEVERITY_INFO, f"{len(kept)} item{'s' if len(kept) > 1 else ''} "
                                                        f"kept, not acted on: {listed}")

    def plan(self, items: Plans, home: Home, key: tuple, *, t0: float | None = None, done: Sequence[str] = (),
             cycle: int | None = None, abandoned: threading.Event | None = None) -> PlannedMission:
        """Plan in flight (the next cycle, the rest of one) and report it."""
        pm = self.make(items, home, key, t0=t0, done=done)
        self.report(pm, cycle=cycle, in_flight=True, abandoned=abandoned)
        return pm

    def plan_bounded(self, items: Plans, home: Home, key: tuple, *, t0: float | None, done: Sequence[str] = (),
                     cycle: int | None = None) -> PlannedMission:
        """:meth:`plan` in a thread (``replan_nice``), given up as hung when it has not returned
        ``time_limit + solver_grace`` wall seconds later (a ``failed`` result; the thread is
        left to end on its own and says nothing then)."""
        s = self.settings
        box: dict[str, PlannedMission] = {}
        abandoned = threading.Event()
        limit = s.time_limit + s.solver_grace
        w0 = time.monotonic()
        finished = run_niced(lambda: box.update(pm=self.plan(items, home, key, t0=t0, done=done, cycle=cycle,
                                                             abandoned=abandoned)),
                             s.replan_nice, timeout=limit)
        if not finished:
            abandoned.set()
        if "pm" in box:
            return box["pm"]
        message = (f"no plan: the planner did not return within {limit:g} s (time limit {s.time_limit:g} s "
                   f"+ {s.solver_grace:g} s); given up as hung")
        log.error(message)
        return PlannedMission(key, "failed", mavlink.MAV_RESULT_FAILED, message, start_position(self.telemetry),
                              items=items, wall_time=time.monotonic() - w0, t0=t0)
