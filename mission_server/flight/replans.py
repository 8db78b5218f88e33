"""Receding-horizon replans in threads of their own, for the flight loop of
:class:`~mission_server.flight.cycle_flight.CycleFlight`: :class:`ReplanRunner` starts a
replan, notes it late or stuck, and takes its plan when it returns in time; ``ReplanJob``
(one replan running) and ``Throttle`` (at most one report per period, counting the events
in between)."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from mission_server.flight.records import FlightRecord, Leg, PlannedMission
from mission_server.flight.setpoints import PlanReference
from mission_server.flight.settings import ManagerSettings
from mission_server.flight.telemetry import planner_state
from mission_server.mavlink.links import mavlink

log = logging.getLogger(__name__)

__all__ = ["ReplanRunner", "ReplanJob", "Throttle"]


class Throttle:
    """At most one report per ``period`` wall seconds, counting the events in between."""

    def __init__(self, period: float) -> None:
        self.period, self.last, self.pending = float(period), -math.inf, 0

    def note(self) -> bool:
        """One more event; True when it is to be reported now (with :meth:`take`'s count)."""
        self.pending += 1
        return time.monotonic() - self.last >= self.period

    def take(self) -> int:
        n, self.pending, self.last = self.pending, 0, time.monotonic()
        return n


@dataclass
class ReplanJob:
    """A receding-horizon replan running in its own thread (``record`` or ``error`` when it
    returned; ``finished`` the vehicle time it did)."""

    planner: Any
    k1: int
    due: float                     # vehicle time of sample k1: the plan must be ready by then
    budget: float                  # wall seconds until then
    saved: tuple[np.ndarray, np.ndarray]
    w0: float                      # monotonic start
    thread: Any = None
    record: Any = None
    error: BaseException | None = None
    finished: float | None = None
    late: bool = False             # counted as late (still running at its due time)
    stuck: bool = False            # reported as stuck


class ReplanRunner:
    """Runs the receding-horizon replans of a flight (docs/flight.md,
    Failures: the solver): ``settings``, the vehicle's
    ``telemetry``, ``status(severity, text)`` for STATUSTEXT and ``set_reference(ref)`` to
    fly a new plan."""

    def __init__(self, settings: ManagerSettings, telemetry: Any, status: Callable[[int, str], None],
                 set_reference: Callable[..., None]) -> None:
        self.settings = settings
        self.telemetry = telemetry
        self._status = status
        self._set_reference = set_reference

    def start(self, planner: Any, leg: Leg, rec: FlightRecord, model: Any, aerial: bool, k: int,
                      due: float, budget: float, t_start: float) -> ReplanJob:
        """Start the replan for sample k + 1 (due at vehicle time ``due``, ``budget`` wall
        seconds from now) in a thread of its own: the flight loop never waits for a solver."""
        s, tel = self.settings, self.telemetry
        planner.settings.deadline = 0.7 * budget
        planner.settings.full_replan_deadline = 0.15 * budget
        k1 = k + 1
        job = ReplanJob(planner=planner, k1=k1, due=due, budget=budget,
                         saved=(planner.plan_states.copy(), planner.plan_inputs.copy()), w0=time.monotonic())
        st = tel.state_at(t_start + k * leg.base_plan.dt)
        att = tel.attitude if s.measured_attitude or not aerial else None
        ref_k = planner.plan_states[k]
        x = ref_k if st is None else planner_state(model, ref_k, st[0], st[1], att)
        # predicted state at k1: the plan's, with the tracking error of sample k
        x1 = np.clip(planner.plan_states[k1] + (x - ref_k), model.state_lower, model.state_upper)
        history = rec.flown[:k1]

        def work() -> None:
            try:
                job.record = planner.make_step(k1, x1, history)
            except BaseException as exc:  # reported by the flight loop
                job.error = exc
            finally:
                job.finished = tel.now()

        job.thread = threading.Thread(target=work, name="replan", daemon=True)
        job.thread.start()
        return job

    def overdue(self, job: ReplanJob, rec: FlightRecord, late: Throttle) -> None:
        """A replan still running: late once its sample has come, stuck (reported once) after
        five times its budget and at least 2 s; the plan in flight stays the last verified one."""
        tel = self.telemetry
        if not job.late and (tel.now() or job.due) > job.due:
            job.late = True
            rec.late += 1
            if late.note():
                self._status(mavlink.MAV_SEVERITY_NOTICE,
                             f"replan late: not ready after {job.budget:.2f} s "
                             f"(x{late.take()}); flying the last verified plan")
        running = time.monotonic() - job.w0
        if not job.stuck and running > max(2.0, 5.0 * job.budget):
            job.stuck = True
            self._status(mavlink.MAV_SEVERITY_WARNING,
                         f"replanner stuck: running for {running:.1f} s, its deadline was "
                         f"{job.budget:.2f} s; flying the last verified plan, no replans until "
                         "it returns")

    def done(self, job: ReplanJob, leg: Leg, rec: FlightRecord, pm: PlannedMission, model: Any,
                     late: Throttle, errors: Throttle) -> None:
        """A replan returned: fly it when it is accepted, in time and for the planner still in
        use; else put the planner's plan back (the one flown)."""
        planner = job.planner
        current = planner is leg.planner
        r, elapsed = job.record, time.monotonic() - job.w0
        if job.stuck:
            self._status(mavlink.MAV_SEVERITY_NOTICE, f"replanner back after {elapsed:.1f} s; replanning again")
        if job.error is not None:
            planner.plan_states, planner.plan_inputs = job.saved
            exc = job.error
            log.error("replan failed", exc_info=(type(exc), exc, exc.__traceback__))
            if errors.note():
                self._status(mavlink.MAV_SEVERITY_ERROR,
                             f"manager error (replan): {type(exc).__name__}: {exc} "
                             f"(x{errors.take()}); flying the last verified plan")
            return
        if r is None:
            return
        rec.replans.append(r)
        in_time = job.finished is not None and job.finished <= job.due and not job.late
        if r.accepted and in_time and current:
            leg.states, leg.inputs = planner.plan_states.copy(), planner.plan_inputs.copy()
            self._set_reference(PlanReference.from_plan(model, leg.states, pm.altitude))
            return
        if r.accepted:  # too late to fly (the vehicle is past its first sample), or a planner replaced
            planner.plan_states, planner.plan_inputs = job.saved
            r.accepted, r.message = False, "late: discarded" if current else "superseded: discarded"
        if not in_time and not job.late:
            job.late = True
            rec.late += 1
            if late.note():
                self._status(mavlink.MAV_SEVERITY_NOTICE,
                             f"replan late: {elapsed:.2f} s > {job.budget:.2f} s "
                             f"(x{late.take()}); flying the last verified plan")
