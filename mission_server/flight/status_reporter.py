"""What the mission manager tells: :class:`StatusReporter` sends STATUSTEXT to the ground
station (and keeps the newest ones in ``events``), sets MISSION_CURRENT at the start of a
cycle or of its rest, says where things stand in one line, and writes the plan records and
the progress to the server's state store (a failing store never stops a flight).

See docs/flight.md for the life cycle these reports follow."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from mission_server.flight.cycles import cycles_text, make_progress
from mission_server.flight.records import FlightRecord, PlannedMission
from mission_server.mavlink.links import mavlink
from mission_server.mavlink.statustext import statustext_messages

log = logging.getLogger(__name__)

__all__ = ["StatusReporter", "EVENTS_KEPT", "MISSION_MODE_IN_MISSION", "MISSION_MODE_SUSPENDED",
           "MISSION_MODE_UNKNOWN"]

#: STATUSTEXTs kept in memory (the newest; an endless resurvey must not grow without bound)
EVENTS_KEPT = 1000

#: MISSION_CURRENT.mission_mode (MAVLink has no enum for it): unknown, in mission mode, suspended
MISSION_MODE_UNKNOWN, MISSION_MODE_IN_MISSION, MISSION_MODE_SUSPENDED = 0, 1, 2

#: the manager's states, as one line for a ground station that comes back
_STATE_TEXT = {"idle": "no mission flying", "planning": "planning the mission", "ready": "mission planned, ready",
               "refused": "the mission has no plan", "complete": "the mission is complete",
               "aborted": "the last mission was aborted"}


class StatusReporter:
    """STATUSTEXT, MISSION_CURRENT and the state store's records, for the mission manager.

    ``server``: the :class:`~mission_server.mavlink.server.MissionServer` (its
    ``send_to_gcs``, ``set_progress`` and ``state_store``); ``on_event(text)`` (optional)
    receives every STATUSTEXT sent."""

    def __init__(self, server: Any, on_event: Callable[[str], None] | None = None) -> None:
        self.server = server
        self.on_event = on_event
        self.events: list[str] = []
        self._store_warned = 0.0

    # -- STATUSTEXT
    def status(self, severity: int, text: str) -> None:
        """Send ``text`` as STATUSTEXT (in chunks), keep it in ``events``, pass it to ``on_event``."""
        log.info("STATUSTEXT: %s", text)
        self.events.append(text)
        if len(self.events) > 2 * EVENTS_KEPT:  # an endless resurvey must not grow without bound
            del self.events[:-EVENTS_KEPT]
        for m in statustext_messages(severity, text):
            self.server.send_to_gcs(m)
        if self.on_event is not None:
            try:
                self.on_event(text)
            except Exception:  # a printing error must not stop the manager
                log.exception("on_event failed")

    @staticmethod
    def situation(state: str, rec: FlightRecord | None, cycles: int | None, cycle_time: float | None,
                  link_lost: bool) -> str:
        """One line on what the manager does now (for a ground station that comes back)."""
        if state == "flying" and rec is not None:
            what = f"cycle {cycles_text(rec.cycle, cycles)}" if cycles is not None else "mission"
            done = ", ".join(sorted(rec.tasks_done)) or "none"
            link = "; vehicle link LOST" if link_lost else ""
            return (f"{what} flying" + (f", {cycle_time:.0f} s in" if cycle_time is not None else "")
                    + f", tasks done {done}{link}")
        return _STATE_TEXT.get(state, state)

    # -- MISSION_CURRENT
    def announce_cycle(self, pm: PlannedMission, n: int, cycles: int | None, takeoff_seq: int | None) -> None:
        """MISSION_CURRENT back to the first item (ACTIVE) and the start STATUSTEXT."""
        tasks = dict(pm.scenario.task_items)
        todo = {k: v for k, v in tasks.items() if k not in pm.done}
        first = takeoff_seq if takeoff_seq is not None else (min(todo.values()) if todo else 0)
        self.server.set_progress(seq=first, state=mavlink.MISSION_STATE_ACTIVE, mode=MISSION_MODE_IN_MISSION)
        sc = pm.planning
        if cycles is None:
            self.status(mavlink.MAV_SEVERITY_INFO, f"mission start: {len(todo)} tasks, {sc.horizon * sc.dt:g} s plan")
        else:
            self.status(mavlink.MAV_SEVERITY_INFO, f"cycle {cycles_text(n, cycles)} start: {len(todo)} tasks, "
                                                   f"{sc.horizon * sc.dt:g} s plan")

    def announce_rest(self, pm: PlannedMission, n: int, cycles: int | None, done: Mapping[str, Any]) -> None:
        """MISSION_CURRENT ACTIVE again, on the task not yet done that comes first (the last
        item, the return, when all are done)."""
        todo = {k: v for k, v in pm.scenario.task_items.items() if k not in done}
        seq = min(todo.values()) if todo else max(len(pm.items[0]) - 1, 0)
        self.server.set_progress(seq=seq, state=mavlink.MISSION_STATE_ACTIVE, mode=MISSION_MODE_IN_MISSION)
        sc = pm.planning
        what = "the mission" if cycles is None else f"cycle {cycles_text(n, cycles)}"
        left = f"{len(todo)} task{'' if len(todo) == 1 else 's'} left"
        self.status(mavlink.MAV_SEVERITY_INFO, f"{what} goes on: {left}, {sc.horizon * sc.dt:g} s plan")

    # -- the state store
    def store(self) -> Any:
        """The server's StateStore, or None (no state directory)."""
        return getattr(self.server, "state_store", None)

    def store_call(self, method: str, *args: Any) -> Any:
        """A StateStore call that must not stop a flight: a failure is a STATUSTEXT warning
        (at most one per 10 s) and the log."""
        store = self.store()
        if store is None:
            return None
        try:
            return getattr(store, method)(*args)
        except Exception as exc:  # StateStoreError names the file
            log.exception("state store %s failed", method)
            if time.monotonic() - self._store_warned > 10.0:
                self._store_warned = time.monotonic()
                self.status(mavlink.MAV_SEVERITY_WARNING, f"state store: {exc}")
            return None

    def write_plan_record(self, pm: PlannedMission, cycle: int | None) -> None:
        """A ``plan`` record: the outcome of a planning (and the plan, when there is one)."""
        if self.store() is None:
            return
        rec: dict[str, Any] = {
            "cycle": cycle, "status": pm.status, "message": pm.message, "plan_key": list(pm.key[:3]),
            "home": list(pm.key[3:]), "start": [float(v) for v in pm.start], "wall_time_s": pm.wall_time,
            "tasks_done_before": list(pm.done), "traffic": list(pm.traffic_names),
        }
        if pm.ok:
            r = pm.plan
            rec.update({"cost": r.objective, "bound": r.bound, "gap": r.gap,
                        "steps": int(pm.planning.horizon), "dt": float(pm.planning.dt),
                        "spec": pm.planning.spec_text, "backend": r.backend, "verified": bool(r.verified),
                        "altitude": pm.altitude, "positions": np.asarray(r.positions, dtype=float)})
        self.store_call("write_record", "plan", rec)

    def save_progress(self, phase: str, pm: PlannedMission, rec: FlightRecord, cycles: int | None,
                      epoch: float | None) -> None:
        """The progress a restart resumes from (phase ``cycle`` or ``between`` cycles)."""
        if self.store() is None:
            return
        self.store_call("save_progress", make_progress(
            phase=phase, cycle=rec.cycle, cycles=cycles, plan_key=pm.key[:3], home=pm.key[3:],
            tasks_done=rec.tasks_done, cycle_wall_start=rec.utc_start, vehicle_epoch=epoch,
            altitude=pm.altitude))
