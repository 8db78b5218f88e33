"""The way to a start: :class:`StartGate` collects the uploads (refused while a single
mission flies, kept for the next cycle of a resurvey), plans them once they have been quiet
for ``preplan_delay`` seconds (the debounce), knows whether the plan at hand is still fresh
(the same plans, home and traffic picture, from about where the vehicle is) and gives the
COMMAND_ACK of a start: ACCEPTED, DENIED, FAILED, or IN_PROGRESS with the final COMMAND_ACK
when the planning ends (docs/flight.md, "The start").

A start answered IN_PROGRESS is kept alive as the MAVLink command protocol describes: a
COMMAND_ACK IN_PROGRESS (its ``progress`` the share of the planning's time limit used so far,
at most 99 %) goes to the ground station every :data:`PROGRESS_PERIOD` s until the final one,
and a repeat of the same command from the same ground station meanwhile is the same request
(IN_PROGRESS again), not a second start. A client that retries a command it has not heard
about for a few seconds (MAVSDK: 3 s after an IN_PROGRESS) thus waits for the final answer.

DO_SET_MODE to AUTO.MISSION is a mode change, answered at once: ACCEPTED when the start is
taken (the mission flies once planned, or a STATUSTEXT says why not), as PX4 accepts the
switch to its mission mode. MAVSDK, the client that starts a mission this way
(``MissionRaw.start_mission``, ``Mission.start_mission``), reports an IN_PROGRESS to a mode
change as BUSY at once, and the final COMMAND_ACK after it then completes its request a second
time (MAVSDK 4.1 aborts: "Promise already satisfied")."""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import numpy as np

from mission_server.flight.plan_runner import start_position
from mission_server.flight.records import PlannedMission
from mission_server.mavlink.links import mavlink
from mission_server.mavlink.protocol import PlanRejected
from mission_server.missions.items import MissionItem, MissionType, plan_crc32

__all__ = ["PROGRESS_PERIOD", "StartGate", "plan_key"]

#: wall seconds between the COMMAND_ACK IN_PROGRESS of a start that waits for its planning
PROGRESS_PERIOD = 1.0
#: wall seconds after its answer in which the same start again (its COMMAND_ACK was lost) gets
#: the same answer
REPEAT_WINDOW = 3.0
#: start commands answered at once, never IN_PROGRESS (a mode change; see the module docstring)
ANSWERED_AT_ONCE = frozenset({mavlink.MAV_CMD_DO_SET_MODE})

Plans = tuple[tuple[MissionItem, ...], ...]


def plan_key(items: Plans, home: tuple[float, float, float]) -> tuple:
    """What a plan was made for: the CRCs of the mission, fence and rally plans and the home."""
    return tuple(plan_crc32(i) for i in items) + tuple(round(float(h), 7) for h in home)


class StartGate:
    """Uploads, the plan made before a start and the start's answer, for the mission manager
    ``manager`` (its lock, ``state`` and ``planned``, the planning and the reports).

    ``start_request``: a start waiting for its planning (``command``; ``src`` the ground
    station to send the final COMMAND_ACK to, None when it was answered at once; ``gcs`` the
    ground station that asked, None for the SET_MODE message; ``since`` its monotonic time).
    ``progress_acks``: the COMMAND_ACK IN_PROGRESS sent after the first answer."""

    def __init__(self, manager: Any) -> None:
        self.m = manager
        self.pending_plans: dict[int, tuple[MissionItem, ...]] = {}
        self.dirty_since: float | None = None
        self.planning_key: tuple | None = None
        self.start_request: dict[str, Any] | None = None
        self.last_command_src: tuple[int, int] = (0, 0)
        self.progress_acks = 0
        self.answered: dict[str, Any] | None = None  # the last start taken to a flight or refused
        # taken around "is the start still waiting?" + its COMMAND_ACK, so that no IN_PROGRESS
        # follows the final answer (never taken while holding the manager's lock)
        self._ack_lock = threading.Lock()
        self._progress_running = False  # guarded by the manager's lock

    # -- uploads (server thread)
    def check_change(self, mission_type: int) -> bool:
        """Raise PlanRejected for a mission or fence upload while a single mission flies;
        True when a mission flies (a resurvey takes the upload at its next cycle)."""
        flying = self.m.state == "flying" and int(mission_type) in (MissionType.MISSION, MissionType.FENCE)
        if flying and not self.m.resurvey_loop.resurveying:
            raise PlanRejected(reason="a mission is flying: changing its plans is refused until it ends")
        return flying

    def plan_changed(self, mission_type: int, items: tuple[MissionItem, ...], flying: bool) -> None:
        """Keep the new plan for the next planning (and say so when a resurvey flies)."""
        with self.m.lock:
            self.pending_plans[int(mission_type)] = tuple(items)
        self.mark_dirty()
        if flying:
            what = MissionType(int(mission_type)).name.lower()
            if int(mission_type) == MissionType.MISSION and not items:
                text = "mission cleared: the resurvey ends with this cycle"
            else:
                text = f"{what} plan {'cleared' if not items else 'accepted'}: it takes effect at the next cycle"
            self.m.reporter.status(mavlink.MAV_SEVERITY_NOTICE, text)

    def mark_dirty(self) -> None:
        """The plans changed: plan them again once they have been quiet for ``preplan_delay``."""
        m = self.m
        with m.lock:
            self.dirty_since = time.monotonic()
            if m.state in ("ready", "refused", "complete", "aborted"):
                m.state = "idle"
        m.wake.set()

    def current_plans(self) -> Plans:
        """The mission, fence and rally plans, uploads not yet planned included."""
        # the server's plans are read without the manager's lock: the server calls the hooks
        # (which take it) while holding its own lock, so the other order would deadlock
        served = {int(mt): self.m.server.plan(mt) for mt in MissionType}
        with self.m.lock:
            return tuple(self.pending_plans.get(int(mt), served[int(mt)]) for mt in MissionType)

    def near(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Within ``start_tolerance`` of each other (a plan made from ``a`` still fits ``b``)."""
        return float(np.linalg.norm(np.asarray(a) - np.asarray(b))) <= self.m.settings.start_tolerance

    # -- the start (server thread)
    def request_start(self, command: int, *, ack: bool = True) -> int:
        """COMMAND_ACK result of a start request (docs/flight.md, The start); never blocks.
        ``ack``: a final COMMAND_ACK follows an IN_PROGRESS (False for the SET_MODE message,
        which has none)."""
        m = self.m
        gcs = self.last_command_src if ack else None
        with m.lock:
            req = self.start_request
            if req is not None and gcs is not None and req["command"] == command and req["gcs"] == gcs:
                # the same start again (the client did not hear of it for a while): the same answer
                return mavlink.MAV_RESULT_IN_PROGRESS if req["src"] is not None else mavlink.MAV_RESULT_ACCEPTED
            last = self.answered
            if (req is None and m.state == "flying" and last is not None and gcs is not None
                    and last["command"] == command and last["gcs"] == gcs
                    and time.monotonic() - last["at"] < REPEAT_WINDOW):
                return last["result"]  # the start that flies now, again (its COMMAND_ACK was lost)
            if m.state == "flying" or req is not None:
                m.reporter.status(mavlink.MAV_SEVERITY_WARNING,
                                  "mission start refused: a mission is already starting or flying")
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            if m.links.lost:
                m.reporter.status(mavlink.MAV_SEVERITY_WARNING, "mission start refused: the vehicle link is lost")
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            home = m.home()
            if home is None:
                m.reporter.status(mavlink.MAV_SEVERITY_ERROR, "mission refused: no home position (the vehicle sent "
                                  "no GPS_GLOBAL_ORIGIN / HOME_POSITION; set mission_manager.home)")
                return mavlink.MAV_RESULT_DENIED
            key = plan_key(self.current_plans(), home)
            pm = m.planned
            if pm is not None and pm.key == key and self.near(pm.start, start_position(m.telemetry)):
                if pm.ok:
                    self.start_request = {"command": command, "src": None, "gcs": gcs, "since": time.monotonic()}
                    m.wake.set()
                    return mavlink.MAV_RESULT_ACCEPTED
                m.reporter.status(mavlink.MAV_SEVERITY_ERROR, pm.message)
                return pm.result
            at_once = command in ANSWERED_AT_ONCE
            src = None if at_once else gcs
            self.start_request = {"command": command, "src": src, "gcs": gcs, "since": time.monotonic()}
            if self.planning_key != key:
                self.dirty_since = -math.inf  # plan now
            m.wake.set()
            if src is not None:
                self._keep_alive()
                m.reporter.status(mavlink.MAV_SEVERITY_INFO, "mission start: planning, the final COMMAND_ACK follows")
                return mavlink.MAV_RESULT_IN_PROGRESS
            m.reporter.status(mavlink.MAV_SEVERITY_INFO, "mission start: planning")
            return mavlink.MAV_RESULT_ACCEPTED if at_once and ack else mavlink.MAV_RESULT_IN_PROGRESS

    # -- the worker
    def on_active(self, request: dict[str, Any] | None, dirty: float | None,
                  home: tuple[float, float, float]) -> PlannedMission | None:
        """The worker's step before a flight: answer a start (planning first unless the plan
        at hand is fresh) or plan quiet uploads ahead. Returns the plan to fly, if any."""
        m = self.m
        items = self.current_plans()
        key = plan_key(items, home)
        pm = m.planned
        fresh = self._fresh(pm, key)
        if request is not None:
            if not fresh:
                pm = self.plan(items, home, key)
            self.answer(request, pm)
            return pm if pm.ok else None
        if dirty is not None and time.monotonic() - dirty >= m.settings.preplan_delay and not fresh:
            if not items[0]:  # cleared: nothing to plan (a start is refused by the server)
                with m.lock:
                    self.dirty_since = None
                    m.planned = None
                return None
            self.plan(items, home, key)
        return None

    def _fresh(self, pm: PlannedMission | None, key: tuple) -> bool:
        """``pm`` was made for these plans and home, from about here, and around the traffic
        picture of now."""
        fresh = pm is not None and pm.key == key and self.near(pm.start, start_position(self.m.telemetry))
        pic = self.m.traffic_picture()
        if fresh and pic is not None and (pm.traffic_names or pic.intruders()) \
                and pic.version() != pm.traffic_version:
            fresh = False  # planned around another traffic picture
        return fresh

    def plan(self, items: Plans, home: tuple[float, float, float], key: tuple) -> PlannedMission:
        """Plan before a start: the manager is ``planning``, then ``ready`` or ``refused``
        (STATUSTEXT, plan record); uploads during the planning wake the worker again."""
        m = self.m
        with m.lock:
            self.planning_key = key
            self.dirty_since = None
            m.state = "planning"
        pm = m.plans.make(items, home, key)
        with m.lock:
            self.planning_key = None
            m.planned = pm
            stale = self.dirty_since is not None
            m.state = "ready" if pm.ok else "refused"
        m.plans.report(pm)
        if stale:
            m.wake.set()
        return pm

    def answer(self, request: dict[str, Any], pm: PlannedMission) -> None:
        """The final COMMAND_ACK of a start that got IN_PROGRESS."""
        src = request.get("src")
        if src is not None and not pm.ok:
            self.m.reporter.status(mavlink.MAV_SEVERITY_ERROR, pm.message)
        with self._ack_lock:
            with self.m.lock:
                self.start_request = None
                result = pm.result if src is not None else mavlink.MAV_RESULT_ACCEPTED  # (replayed only in flight)
                self.answered = {"command": request["command"], "gcs": request.get("gcs"), "result": result,
                                 "at": time.monotonic()}
            if src is not None:
                self.m.server.send_to_gcs(mavlink.MAVLink_command_ack_message(
                    request["command"], pm.result, 100, 0, src[0], src[1]))

    # -- the start's progress (its own thread)
    def progress(self, request: dict[str, Any]) -> int:
        """COMMAND_ACK.progress of a waiting start: the share (percent) of the planning's time
        limit used since the start came, at most 99 (the plan is usually found sooner)."""
        limit = max(float(self.m.settings.time_limit), 1e-3)
        return int(min(99.0, max(0.0, 100.0 * (time.monotonic() - request["since"]) / limit)))

    def _keep_alive(self) -> None:
        """Start the thread that sends IN_PROGRESS while a start waits (one at a time; called
        with the manager's lock held)."""
        if self._progress_running:
            return
        self._progress_running = True
        threading.Thread(target=self._send_progress, name="start-progress", daemon=True).start()

    def _send_progress(self) -> None:
        """COMMAND_ACK IN_PROGRESS every PROGRESS_PERIOD s to the ground station of each start
        that waits for its planning, until its final COMMAND_ACK (or the manager stops)."""
        m = self.m
        while True:
            stopped = m.stop_event.wait(PROGRESS_PERIOD)
            with self._ack_lock:
                with m.lock:
                    req = self.start_request
                    if stopped or req is None or req["src"] is None:
                        self._progress_running = False
                        return
                src = req["src"]
                m.server.send_to_gcs(mavlink.MAVLink_command_ack_message(
                    req["command"], mavlink.MAV_RESULT_IN_PROGRESS, self.progress(req), 0, src[0], src[1]))
                self.progress_acks += 1
