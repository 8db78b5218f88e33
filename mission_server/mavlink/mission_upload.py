"""The client side of a mission-protocol upload: :class:`MissionUpload`, a pure state machine.

The server is the mission protocol's *server* for ground stations
(:class:`~mission_server.mavlink.protocol.MissionProtocol`); towards the vehicle it can also
be a *client*, to give the autopilot the fence and rally plans its own failsafes act on
(``mission_manager.push_geofence``). The upload is the protocol's, as the MAVLink guide and
QGroundControl do it:

    MISSION_COUNT(n, type) -> MISSION_REQUEST_INT(0) -> MISSION_ITEM_INT(0) -> ... -> MISSION_ACK

* each MISSION_REQUEST_INT (or deprecated MISSION_REQUEST) from the target for seq i, of this
  mission type, is answered with item i (a repeated request again: the item was lost);
* the MISSION_ACK of this type ends it: ACCEPTED is success, any other result a refusal
  (the vehicle keeps its old plan);
* silence: after ``timeout_s`` without a request or the ACK, the last message (the COUNT, or
  the last item sent) is sent again, at most ``retries`` times, then the upload fails
  (``timed out``);
* n = 0 is a clear: COUNT 0, answered by the ACK alone.

``start(now)`` and :meth:`handle` / :meth:`tick` return the messages to send; ``done`` and
``result`` (a MAV_MISSION_RESULT, or None when it timed out) say how it ended. Nothing here
touches a socket or a clock.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from mission_server.mavlink.links import mavlink, mission_count
from mission_server.missions.items import MissionItem

__all__ = ["MissionUpload"]


class MissionUpload:
    """Upload ``items`` of ``mission_type`` to ``target`` (system, component)."""

    def __init__(self, items: Sequence[MissionItem], mission_type: int, target: tuple[int, int], *,
                 timeout_s: float = 1.5, retries: int = 5) -> None:
        if timeout_s <= 0 or retries < 0:
            raise ValueError(f"timeout_s must be > 0 and retries >= 0, got {timeout_s!r}, {retries!r}")
        self.items = tuple(items)
        self.mission_type = int(mission_type)
        self.target = (int(target[0]), int(target[1]))
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.done = False
        self.result: int | None = None
        self.sent = 0          # item messages sent (repeats included)
        self._last: Any = None
        self._at = 0.0
        self._tries = 0

    @property
    def ok(self) -> bool:
        return self.done and self.result == mavlink.MAV_MISSION_ACCEPTED

    def start(self, now: float) -> list[Any]:
        """The MISSION_COUNT that opens the upload."""
        self._last = mission_count(*self.target, len(self.items), self.mission_type)
        self._at, self._tries = now, 0
        return [self._last]

    def handle(self, msg: Any, now: float) -> list[Any]:
        """A message from the vehicle: the reply (an item), or nothing."""
        if self.done or self._last is None:
            return []
        kind = msg.get_type()
        if kind not in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"):
            return []
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self.target \
                or int(getattr(msg, "mission_type", 0)) != self.mission_type:
            return []
        if kind == "MISSION_ACK":
            self.done, self.result = True, int(msg.type)
            return []
        seq = int(msg.seq)
        if not 0 <= seq < len(self.items):
            return []  # not ours to answer: the vehicle's ACK (INVALID_SEQUENCE) or the timer ends it
        it = self.items[seq]
        self._last = mavlink.MAVLink_mission_item_int_message(
            *self.target, it.seq, it.frame, it.command, it.current, it.autocontinue, it.param1, it.param2,
            it.param3, it.param4, it.x, it.y, it.z, self.mission_type)
        self._at, self._tries = now, 0
        self.sent += 1
        return [self._last]

    def tick(self, now: float) -> list[Any]:
        """The timer: the last message again after ``timeout_s`` of silence, or the end."""
        if self.done or self._last is None or now - self._at < self.timeout_s:
            return []
        if self._tries >= self.retries:
            self.done, self.result = True, None
            return []
        self._tries += 1
        self._at = now
        return [self._last]
