"""The way to a start: :class:`StartGate` collects the uploads (refused while a single
mission flies, kept for the next cycle of a resurvey), plans them once they have been quiet
for ``preplan_delay`` seconds (the debounce), knows whether the plan at hand is still fresh
(the same plans, home and traffic picture, from about where the vehicle is) and gives the
COMMAND_ACK of a start: ACCEPTED, DENIED, FAILED, or IN_PROGRESS with the final COMMAND_ACK
when the planning ends (docs/flight.md, "The start")."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from mission_server.flight.plan_runner import start_position
from mission_server.flight.records import PlannedMission
from mission_server.mavlink.links import mavlink
from mission_server.mavlink.protocol import PlanRejected
from mission_server.missions.items import MissionItem, MissionType, plan_crc32

__all__ = ["StartGate", "plan_key"]

Plans = tuple[tuple[MissionItem, ...], ...]


def plan_key(items: Plans, home: tuple[float, float, float]) -> tuple:
    """What a plan was made for: the CRCs of the mission, fence and rally plans and the home."""
    return tuple(plan_crc32(i) for i in items) + tuple(round(float(h), 7) for h in home)


class StartGate:
    """Uploads, the plan made before a start and the start's answer, for the mission manager
    ``manager`` (its lock, ``state`` and ``planned``, the planning and the reports).

    ``start_request``: a start waiting for its planning (``command``; ``src`` the ground
    station to send the final COMMAND_ACK to, None when it was answered at once)."""

    def __init__(self, manager: Any) -> None:
        self.m = manager
        self.pending_plans: dict[int, tuple[MissionItem, ...]] = {}
        self.dirty_since: float | None = None
        self.planning_key: tuple | None = None
        self.start_request: dict[str, Any] | None = None
        self.last_command_src: tuple[int, int] = (0, 0)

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
        with m.lock:
            if m.state == "flying" or self.start_request is not None:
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
                    self.start_request = {"command": command, "src": None}
                    m.wake.set()
                    return mavlink.MAV_RESULT_ACCEPTED
                m.reporter.status(mavlink.MAV_SEVERITY_ERROR, pm.message)
                return pm.result
            self.start_request = {"command": command, "src": self.last_command_src if ack else None}
            if self.planning_key != key:
                self.dirty_since = -math.inf  # plan now
            m.wake.set()
            m.reporter.status(mavlink.MAV_SEVERITY_INFO, "mission start: planning, the final COMMAND_ACK follows"
                              if ack else "mission start: planning")
            return mavlink.MAV_RESULT_IN_PROGRESS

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
        with self.m.lock:
            self.start_request = None
        src = request.get("src")
        if src is not None:
            if not pm.ok:
                self.m.reporter.status(mavlink.MAV_SEVERITY_ERROR, pm.message)
            self.m.server.send_to_gcs(mavlink.MAVLink_command_ack_message(
                request["command"], pm.result, 100, 0, src[0], src[1]))
