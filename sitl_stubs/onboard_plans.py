"""The fence and rally plans a stub vehicle keeps on board: :class:`OnboardPlans`.

A real PX4 or ArduCopter takes fence and rally uploads for its own failsafes; the stub does
the same for those two mission types (the mission itself stays with the mission server: an
upload of mission items is refused, as before). The receiving side of the mission protocol,
as small as the stub needs: MISSION_COUNT n opens an upload (0 clears at once), each item is
asked for with MISSION_REQUEST_INT and taken only in sequence, the last one is answered with
MISSION_ACK ACCEPTED and replaces the plan; MISSION_REQUEST_LIST / MISSION_REQUEST_INT
download it. The client's own timer retries (the stub sets none). ``plans[type]``: the items
as (seq, frame, command, param1..4, x, y, z) tuples.
"""

from __future__ import annotations

from typing import Any

from pymavlink.dialects.v20 import common as mavlink

__all__ = ["OnboardPlans", "KEPT_TYPES"]

KEPT_TYPES = (mavlink.MAV_MISSION_TYPE_FENCE, mavlink.MAV_MISSION_TYPE_RALLY)


class OnboardPlans:
    """Fence and rally plans on board (module docstring)."""

    def __init__(self) -> None:
        self.plans: dict[int, list[tuple]] = {t: [] for t in KEPT_TYPES}
        self._upload: dict[int, tuple[tuple[int, int], int, list[tuple]]] = {}

    def count(self, msg: Any) -> list[Any]:
        """MISSION_COUNT for a kept type: the first request, or the ACK of a clear."""
        t, src, n = int(msg.mission_type), (msg.get_srcSystem(), msg.get_srcComponent()), int(msg.count)
        if n == 0:
            self.plans[t] = []
            self._upload.pop(t, None)
            return [mavlink.MAVLink_mission_ack_message(*src, mavlink.MAV_MISSION_ACCEPTED, t)]
        self._upload[t] = (src, n, [])
        return [mavlink.MAVLink_mission_request_int_message(*src, 0, t)]

    def item(self, msg: Any) -> list[Any]:
        """MISSION_ITEM_INT of an upload under way: the next request or the final ACK."""
        t, src = int(msg.mission_type), (msg.get_srcSystem(), msg.get_srcComponent())
        up = self._upload.get(t)
        if up is None or up[0] != src:
            return [mavlink.MAVLink_mission_ack_message(*src, mavlink.MAV_MISSION_ERROR, t)]
        _, n, items = up
        if int(msg.seq) != len(items):
            return [mavlink.MAVLink_mission_request_int_message(*src, len(items), t)]
        items.append((int(msg.seq), int(msg.frame), int(msg.command), float(msg.param1), float(msg.param2),
                      float(msg.param3), float(msg.param4), int(msg.x), int(msg.y), float(msg.z)))
        if len(items) < n:
            return [mavlink.MAVLink_mission_request_int_message(*src, len(items), t)]
        del self._upload[t]
        self.plans[t] = items
        return [mavlink.MAVLink_mission_ack_message(*src, mavlink.MAV_MISSION_ACCEPTED, t)]

    def request(self, msg: Any) -> list[Any]:
        """MISSION_REQUEST_INT of a download: the item, or ACK INVALID_SEQUENCE."""
        t, src, seq = int(msg.mission_type), (msg.get_srcSystem(), msg.get_srcComponent()), int(msg.seq)
        items = self.plans.get(t, [])
        if not 0 <= seq < len(items):
            return [mavlink.MAVLink_mission_ack_message(*src, mavlink.MAV_MISSION_INVALID_SEQUENCE, t)]
        s, frame, cmd, p1, p2, p3, p4, x, y, z = items[seq]
        return [mavlink.MAVLink_mission_item_int_message(*src, s, frame, cmd, 0, 1, p1, p2, p3, p4, x, y, z, t)]
