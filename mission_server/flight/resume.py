"""Resume after a restart of the server: :class:`RestartResume` loads the progress a previous
run left in the state store (the cycle, its tasks done, the plans' CRCs, the loop's count)
and, once the vehicle is seen, decides what it means: a vehicle armed, in the air and
holding has the rest of its cycle planned from where it is and flown (then the remaining
cycles); a vehicle on the ground, or taken by a pilot, has its progress dropped
(docs/flight.md, "Resume after a restart")."""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from mission_server.flight.cycles import ResurveyError, check_progress, cycles_text
from mission_server.flight.link_watch import on_surface
from mission_server.flight.start_gate import plan_key
from mission_server.mavlink.links import mavlink

log = logging.getLogger(__name__)

__all__ = ["RestartResume", "RESUME_GCS_WAIT"]

#: wall seconds a resume waits for a ground station's HEARTBEAT (it reconnects within ~1 s)
RESUME_GCS_WAIT = 2.0


class RestartResume:
    """The progress of a cycle cut by a restart, for the mission manager ``manager``.
    ``pending``: progress loaded and not yet acted on."""

    def __init__(self, manager: Any) -> None:
        self.m = manager
        self.progress: dict[str, Any] | None = None
        self.since = 0.0

    @property
    def pending(self) -> bool:
        return self.progress is not None

    def load(self) -> None:
        """Progress of a cycle cut by a restart (acted on by :meth:`on_active` once the
        vehicle is seen)."""
        reporter = self.m.reporter
        store = reporter.store()
        if store is None:
            return
        try:
            raw = store.load_progress()
        except Exception as exc:  # StateStoreError: named file, reported
            reporter.status(mavlink.MAV_SEVERITY_ERROR, f"cannot resume: {exc}")
            return
        if raw is None:
            return
        try:
            self.progress = check_progress(raw, str(getattr(store, "progress_path", "progress")))
        except ResurveyError as exc:
            reporter.status(mavlink.MAV_SEVERITY_ERROR, f"cannot resume: {exc}")
            return
        self.since = time.monotonic()
        log.info("progress found: %s", self.progress)

    def on_active(self) -> None:
        """Decide, once the vehicle is seen, whether the progress is a cycle in flight to
        finish; finish it (and the loop) when it is."""
        m = self.m
        prog = self.progress
        if prog is None or not self._vehicle_seen(prog):
            return
        self.progress = None
        m.resumed_at = time.monotonic()
        n, cycles = int(prog["cycle"]), prog.get("cycles")
        aerial = not on_surface(m.telemetry.mav_type)
        if not self._vehicle_flying(n, aerial):
            m.reporter.store_call("clear_progress")
            return
        items = m.gate.current_plans()
        home = m.home()
        key = plan_key(items, home)
        same = list(key[:3]) == list(prog["plan_key"]) and np.allclose(key[3:], prog["home"], atol=1e-6)
        done: dict[str, tuple[int, float]] = {}
        if prog["phase"] == "cycle" and same:
            nxt, done = n, dict(prog["tasks_done"])
        else:
            nxt = n + 1
            if prog["phase"] == "cycle":
                m.reporter.status(mavlink.MAV_SEVERITY_NOTICE, f"cycle {n} was cut by the restart and its plans were "
                                  "replaced since: starting the next cycle with the new plans")
        last = cycles is None or (cycles > 0 and nxt > cycles)
        if not items[0] or last:
            why = "the mission was cleared" if not items[0] else "the mission was complete"
            m.reporter.status(mavlink.MAV_SEVERITY_NOTICE, f"resuming after restart: {why}; "
                                                           f"{m.settings.end_action} now")
            m.reporter.store_call("clear_progress")
            m.commander.end_action(aerial, "the mission")
            return
        epoch = prog.get("vehicle_epoch")
        now = m.telemetry.now()
        m.epoch = float(epoch) if isinstance(epoch, (int, float)) and now is not None and epoch <= now else None
        names = ", ".join(sorted(done)) if done else "none"
        m.reporter.status(mavlink.MAV_SEVERITY_NOTICE,
                          f"resuming cycle {cycles_text(nxt, cycles)} after restart: tasks done {names}")
        pm = m.plans.plan_bounded(items, home, key, t0=m.plans.start_time(), done=tuple(done), cycle=nxt)
        if not pm.ok:
            m.reporter.status(mavlink.MAV_SEVERITY_ERROR, f"cannot resume cycle {nxt}: {pm.message}; the vehicle holds")
            m.reporter.store_call("clear_progress")
            return
        m.resurvey_loop.fly(pm, cycles=cycles, first_cycle=nxt, resumed=done if nxt == n else None)

    def _vehicle_seen(self, prog: dict[str, Any]) -> bool:
        """Heartbeat, position and home of the vehicle known, and a moment given to a ground
        station to reconnect; the progress is dropped after ``resume_wait`` s without them."""
        m, tel = self.m, self.m.telemetry
        seen = tel.custom_main >= 0 and tel.has_position() and m.home() is not None
        if not seen:
            if time.monotonic() - self.since > m.settings.resume_wait:
                self.progress = None
                m.reporter.status(mavlink.MAV_SEVERITY_WARNING, f"not resuming cycle {prog['cycle']}: no heartbeat, "
                                  f"position and home from the vehicle within {m.settings.resume_wait:g} s")
            return False
        if m.links.gcs_seen < self.since and time.monotonic() - self.since < RESUME_GCS_WAIT:
            return False  # a moment for the ground station to come back, so that it hears what happens
        return True

    def _vehicle_flying(self, n: int, aerial: bool) -> bool:
        """Armed, in the air (aerial vehicles) and holding (OFFBOARD or an AUTO hold); else
        STATUSTEXT why the cycle is not resumed."""
        m, tel = self.m, self.m.telemetry
        pos = tel.position()
        up = pos is not None and pos[0][2] > 0.3
        airborne = tel.armed and (not aerial or up or tel.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR)
        if not airborne:
            m.reporter.status(mavlink.MAV_SEVERITY_INFO,
                              f"progress of cycle {n} found, but the vehicle is not flying: not resuming")
            return False
        if not (tel.in_offboard() or tel.in_hold()):
            # a pilot (manual modes) or the autopilot's own failsafe (RTL, LAND) has the vehicle
            m.reporter.status(mavlink.MAV_SEVERITY_WARNING, f"not resuming cycle {n}: the vehicle is in "
                              f"{tel.mode_name()}, not holding")
            return False
        return True
