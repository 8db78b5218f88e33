"""The fence and rally plans given to the autopilot too: :class:`GeofencePush`.

The server keeps the uploaded fence and rally plans and flies them itself; the autopilot
knows nothing of them, so its own failsafes (a geofence breach, RTL to a rally point after a
link loss) cannot use them. With ``mission_manager.push_geofence: true`` every fence and rally
plan the server accepts (a clear too) is uploaded to the vehicle with the mission protocol
(:class:`~mission_server.mavlink.mission_upload.MissionUpload`), one plan at a time, in a
thread of its own; the newest plan of a type replaces one waiting. STATUSTEXT says how it
ended: ``fence sent to the vehicle (6 items)``, or ``fence not taken by the vehicle
(MAV_MISSION_UNSUPPORTED); the server still flies it`` / ``... (no answer)``. The server's own
plan never depends on the vehicle's answer. The plans held when the vehicle is first seen (a
restart with a state directory) are sent then.

PX4 takes fence and rally uploads (its geofence acts on GF_ACTION); ArduCopter too
(FENCE_ENABLE, FENCE_ACTION; rally points for RTL with RALLY_INCL_HOME).
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from typing import Any

from mission_server.mavlink.links import mavlink
from mission_server.mavlink.mission_upload import MissionUpload
from mission_server.missions.items import MissionItem, MissionType

__all__ = ["GeofencePush", "PUSHED_TYPES"]

PUSHED_TYPES = (int(MissionType.FENCE), int(MissionType.RALLY))
_NAMES = {int(MissionType.FENCE): "fence", int(MissionType.RALLY): "rally plan"}


class GeofencePush:
    """Pushes fence and rally plans to the vehicle (module docstring). ``send(msg)`` goes to the
    vehicle, ``target()`` its ids, ``current(type)`` the plan the server holds now, ``status``
    the STATUSTEXT reporter; ``stop_event`` ends the worker."""

    def __init__(self, send: Callable[[Any], None], target: Callable[[], tuple[int, int]],
                 current: Callable[[int], tuple[MissionItem, ...]], status: Callable[[int, str], None],
                 stop_event: threading.Event, *, timeout_s: float = 1.5, retries: int = 5) -> None:
        self._send, self._target, self._current, self._status = send, target, current, status
        self._stop = stop_event
        self._timeout, self._retries = timeout_s, retries
        self._lock = threading.Lock()
        self._pending: dict[int, bool] = {}
        self._inbox: queue.Queue = queue.Queue()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._upload: MissionUpload | None = None
        self.results: list[tuple[int, int | None, int]] = []  # (mission type, MAV_MISSION_RESULT or None, items)

    def changed(self, mission_type: int) -> None:
        """A plan of ``mission_type`` was accepted: send it (once the server holds it)."""
        if int(mission_type) not in PUSHED_TYPES:
            return
        with self._lock:
            self._pending[int(mission_type)] = True
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="geofence-push", daemon=True)
                self._thread.start()
        self._wake.set()

    def vehicle_seen(self) -> None:
        """The vehicle is there: send the plans the server already holds."""
        for t in PUSHED_TYPES:
            if self._current(t):
                self.changed(t)

    def feed(self, msg: Any) -> None:
        """A mission-protocol message from the vehicle (the server thread)."""
        if self._upload is not None:
            self._inbox.put(msg)

    def _next(self) -> int | None:
        with self._lock:
            for t in PUSHED_TYPES:
                if self._pending.pop(t, False):
                    return t
        return None

    def _run(self) -> None:
        while not self._stop.is_set():
            t = self._next()
            if t is None:
                self._wake.wait(0.5)
                self._wake.clear()
                continue
            self._stop.wait(0.2)  # the accepting upload's MISSION_ACK (and commit) first
            self._push(t, self._current(t))

    def _push(self, mission_type: int, items: tuple[MissionItem, ...]) -> None:
        up = MissionUpload([it for it in items], mission_type, self._target(), timeout_s=self._timeout,
                           retries=self._retries)
        while not self._inbox.empty():
            self._inbox.get_nowait()
        self._upload = up
        try:
            for m in up.start(time.monotonic()):
                self._send(m)
            while not up.done and not self._stop.is_set():
                try:
                    msg = self._inbox.get(timeout=0.05)
                except queue.Empty:
                    msg = None
                now = time.monotonic()
                out = up.handle(msg, now) if msg is not None else []
                out += up.tick(now)
                for m in out:
                    self._send(m)
        finally:
            self._upload = None
        if not up.done:
            return
        name = _NAMES[mission_type]
        self.results.append((mission_type, up.result, len(items)))
        if up.ok:
            what = f"{len(items)} item{'s' if len(items) != 1 else ''}" if items else "cleared"
            self._status(mavlink.MAV_SEVERITY_INFO, f"{name} sent to the vehicle ({what})")
            return
        why = "no answer" if up.result is None else mavlink.enums["MAV_MISSION_RESULT"][up.result].name
        self._status(mavlink.MAV_SEVERITY_WARNING,
                     f"{name} not taken by the vehicle ({why}); the server still flies it")
