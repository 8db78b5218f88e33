"""The server side of the MAVLink mission protocol, as pure logic (no sockets, no clock).

One state machine serves the three plans (mission, fence, rally; MAVProxy style: one
implementation, the mission type is a field). Feed it what the ground station sent and the
current time, it returns the messages to send back::

    proto = MissionProtocol(system_id=1, component_id=1, on_plan_changed=hook)
    replies = proto.handle(msg, now)      # msg: a pymavlink message addressed to (1, 1)
    replies += proto.tick(now)            # call often (>= 20 Hz): re-requests and timeouts

Behaviour (numbers from the MAVLink spec; see ``docs`` of the project for the sources):

* Upload: MISSION_COUNT -> REQUEST_INT(0) -> ITEM_INT(0) -> ... -> MISSION_ACK. The request
  for the awaited item is re-sent every ``retry_interval_s`` (default
  :data:`RETRY_INTERVAL_S`, 250 ms); after ``max_retries`` re-requests without progress
  (default :data:`MAX_RETRIES`, 5: 1.5 s, the spec's default timeout) the upload is
  cancelled with MISSION_ACK OPERATION_CANCELLED. The spec's 5 retries lose about one
  100-item upload in five at 20 % loss each way: a lossy radio link wants
  :data:`LOSSY_LINK_RETRIES` (20, PX4's 5 s; :func:`retries_for_loss` computes the need).
  An item with a seq already received (a late or repeated copy) is dropped silently: the
  request for the awaited one is already on its way. An item beyond the awaited one is
  dropped and the awaited one re-requested at once. Neither counts as a retry nor moves the
  timer, so neither a burst of stale copies nor a stream of wrong items changes when a
  silent upload is cancelled. Each item is validated on arrival
  (:func:`~mission_server.missions.items.validate_item`) and the whole plan at the end; any
  error ends the upload with that MAV_MISSION_RESULT and leaves the old plan untouched.
  The new plan replaces the old one only when complete, valid and accepted by the
  ``on_plan_changed`` hook, which runs BEFORE the final ACK and may veto it by raising
  :class:`PlanRejected` (any other exception from the hook gives MAV_MISSION_ERROR). The
  final ACK carries the plan's opaque_id (CRC32 of its items). A repeat of the last item
  after the final ACK (the ACK was lost) is answered with the same ACK. COUNT = 0 clears.
  A new COUNT from the system already uploading restarts its upload. A COUNT from another
  system while an upload is under way gets MISSION_ACK ERROR; the upload goes on. Any error
  ACK from the uploader (e.g. OPERATION_CANCELLED) ends its upload.
* Download: REQUEST_LIST -> COUNT (with opaque_id) -> REQUEST_INT(i) -> ITEM_INT(i) -> the
  client's ACK. The items are a snapshot taken at REQUEST_LIST, so a plan replaced meanwhile
  cannot mix into a download. Requests outside a download (or after its snapshot expired)
  are served from the current plan. MISSION_REQUEST (deprecated) is answered with
  MISSION_ITEM_INT. A request past the end gets MISSION_ACK INVALID_SEQUENCE. Downloads
  never block anything.
* MISSION_CLEAR_ALL (one type or MAV_MISSION_TYPE_ALL) clears after the hook agreed.
* MISSION_SET_CURRENT: answered with MISSION_CURRENT; an index outside the mission gets a
  STATUSTEXT and no change.
* Unknown mission types get MISSION_ACK INVALID; partial lists get UNSUPPORTED.
* Network duplicates: a frame byte-for-byte identical to one of the last
  :data:`RECENT_FRAMES_PER_SENDER` mission frames of its sender, handled less than
  :data:`DUPLICATE_WINDOW_S` ago (same sender, same MAVLink packet sequence number, same
  payload), is a copy made by the link, not a retransmission (a client's retransmission
  carries a new sequence number): it is dropped. Only the last few frames count, so a
  client that restarts (its sequence numbers start again at 0) and sends what its previous
  run sent is not mistaken for a copy once any other frame came in between. So a
  duplicated COUNT does not restart an upload, a duplicated REQUEST_LIST does not send a
  second COUNT in the middle of a download (MAVSDK 4.1 would then return item 0 twice),
  and a duplicated last item does not send the final ACK twice.

:meth:`MissionProtocol.handle` never raises: a message it cannot make sense of is logged
and dropped.
"""

from __future__ import annotations

import logging
import math
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from mission_server.mavlink.links import (
    MISSION_PROTOCOL_TYPES,
    mavlink,
    mission_ack,
    mission_count,
    mission_current,
)
from mission_server.missions.items import (
    ItemError,
    MissionItem,
    MissionResult,
    MissionType,
    plan_crc32,
    validate_item,
    validate_plan,
)

log = logging.getLogger(__name__)

__all__ = [
    "MissionProtocol",
    "PlanRejected",
    "RETRY_INTERVAL_S",
    "MAX_RETRIES",
    "LOSSY_LINK_RETRIES",
    "DUPLICATE_WINDOW_S",
    "RECENT_FRAMES_PER_SENDER",
    "retries_for_loss",
    "DEFAULT_TIMEOUT_S",
    "SESSION_TTL_S",
]

RETRY_INTERVAL_S = 0.25
"""Time between re-requests of an awaited item (spec: mission item timeout 250 ms)."""
MAX_RETRIES = 5
"""Re-requests of one item before the upload is cancelled (spec: at most 5 retries)."""
LOSSY_LINK_RETRIES = 20
"""Re-requests for a lossy radio link: 5 s of silence at 250 ms, PX4's upload timeout;
enough for 20 % loss each way (see :func:`retries_for_loss`)."""
DUPLICATE_WINDOW_S = 0.25
"""How long a handled frame is remembered to recognise a network duplicate of it. Copies
made by a link arrive within milliseconds; a client restarting and sending what its last
run sent (its sequence numbers start again) needs longer than this to get there."""
RECENT_FRAMES_PER_SENDER = 4
"""A network duplicate is one of its sender's last few frames (a link that reorders delays
a copy by a frame or two, not by a whole exchange)."""
DEFAULT_TIMEOUT_S = 1.5
"""Spec default timeout; RETRY_INTERVAL_S * (MAX_RETRIES + 1) equals it."""
SESSION_TTL_S = DEFAULT_TIMEOUT_S * (MAX_RETRIES + 1)
"""How long a download snapshot, or the final ACK kept for a repeated last item, lives
after the last message of its client: as long as a client with the default timeout keeps
retrying (9 s)."""
MAX_SESSIONS = 64
"""Bound on remembered download snapshots and final ACKs (one per client and type)."""
DEFAULT_MAX_ITEMS = 1000

_VALID_TYPES = frozenset(int(t) for t in MissionType)

Partner = tuple[int, int]


def retries_for_loss(loss_each_way: float, items: int = 100, failure: float = 1e-4) -> int:
    """Re-requests per item a receiver needs so that an ``items``-item upload over a link
    losing ``loss_each_way`` of the frames in each direction fails with probability at
    most ``failure`` (the client answering every request, as QGroundControl does).

    A re-request gets its item back when both frames arrive: s = (1 - p)^2. An item is
    lost when the first request and all R retries fail: q^(R + 1), q = 1 - s. The upload
    fails when any item is lost: 1 - (1 - q^(R + 1))^n <= f  <=>
    R + 1 >= log(1 - (1 - f)^(1/n)) / log q. For p = 0.2, n = 100, f = 1e-4: 13 (the
    spec's 5 retries give f = 0.2).
    """
    p = float(loss_each_way)
    if not 0.0 <= p < 1.0:
        raise ValueError(f"loss_each_way must be in [0, 1), got {loss_each_way!r}")
    if isinstance(items, bool) or not isinstance(items, int) or items < 1:
        raise ValueError(f"items must be a positive integer, got {items!r}")
    f = float(failure)
    if not 0.0 < f < 1.0:
        raise ValueError(f"failure must be a probability in (0, 1), got {failure!r}")
    q = 1.0 - (1.0 - p) ** 2
    if q == 0.0:
        return 0
    per_item = -math.expm1(math.log1p(-f) / items)  # 1 - (1 - f)^(1/n), without cancellation
    return max(0, math.ceil(math.log(per_item) / math.log(q) - 1e-9) - 1)


PlanChangedHook = Callable[[MissionType, tuple[MissionItem, ...]], None]
SetCurrentHook = Callable[[int], None]


class PlanRejected(Exception):
    """Raised by a hook to refuse a change; ``result`` goes into the MISSION_ACK."""

    def __init__(self, result: MissionResult | int = MissionResult.DENIED, reason: str = "") -> None:
        super().__init__(reason or MissionResult(result).name)
        self.result = MissionResult(result)
        self.reason = reason


@dataclass
class _Upload:
    partner: Partner
    mission_type: int
    count: int
    last_request: float
    items: list[MissionItem] = field(default_factory=list)
    retries: int = 0

    @property
    def expected(self) -> int:
        return len(self.items)


@dataclass
class _Download:
    items: tuple[MissionItem, ...]
    last_activity: float


@dataclass
class _FinalAck:
    mission_type: int
    seq: int
    result: MissionResult
    opaque_id: int
    at: float


class MissionProtocol:
    """Mission, fence and rally plans of one vehicle and the protocol that changes them.

    ``system_id``/``component_id`` are the ids the ground station addresses (the vehicle's
    autopilot, normally 1/1). ``max_items``: the largest plan accepted (NO_SPACE beyond).
    ``max_retries`` / ``retry_interval_s``: re-requests of an awaited item (module
    docstring; also settable later, e.g. ``proto.max_retries = LOSSY_LINK_RETRIES``).
    Raises ``ValueError`` for settings out of range. Hooks:

    ``on_plan_changed(mission_type, items)``
        called with the complete, validated new plan (``()`` for a clear) BEFORE it replaces
        the old one and before the ACK is sent; raise :class:`PlanRejected` to veto.
    ``on_set_current(seq)``
        called when the ground station sets the current mission item; raise
        :class:`PlanRejected` to refuse.
    """

    def __init__(
        self,
        system_id: int = 1,
        component_id: int = 1,
        *,
        max_items: int = DEFAULT_MAX_ITEMS,
        max_retries: int = MAX_RETRIES,
        retry_interval_s: float = RETRY_INTERVAL_S,
        on_plan_changed: PlanChangedHook | None = None,
        on_set_current: SetCurrentHook | None = None,
    ) -> None:
        if isinstance(max_items, bool) or not isinstance(max_items, int) or not 1 <= max_items <= 65535:
            raise ValueError(f"max_items must be an integer in 1..65535, got {max_items!r}")
        self.system_id = int(system_id)
        self.component_id = int(component_id)
        self.max_items = int(max_items)
        self.max_retries = max_retries
        self.retry_interval_s = retry_interval_s
        self.on_plan_changed = on_plan_changed
        self.on_set_current = on_set_current
        self._plans: dict[MissionType, tuple[MissionItem, ...]] = {t: () for t in MissionType}
        self._ids: dict[MissionType, int] = {t: 0 for t in MissionType}
        self.current_seq = 0
        self.mission_state = mavlink.MISSION_STATE_NO_MISSION
        self.mission_mode = 0
        self._upload: _Upload | None = None
        self._downloads: OrderedDict[tuple[Partner, int], _Download] = OrderedDict()
        self._final_acks: OrderedDict[Partner, _FinalAck] = OrderedDict()
        self._recent: OrderedDict[Partner, deque[tuple[bytes, float]]] = OrderedDict()

    # ------------------------------------------------------------------ settings
    @property
    def max_retries(self) -> int:
        """Re-requests of one item without progress before an upload is cancelled."""
        return self._max_retries

    @max_retries.setter
    def max_retries(self, value: int) -> None:
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 1000:
            raise ValueError(f"max_retries must be an integer in 0..1000, got {value!r}")
        self._max_retries = value

    @property
    def retry_interval_s(self) -> float:
        """Seconds between re-requests of the awaited item."""
        return self._retry_interval_s

    @retry_interval_s.setter
    def retry_interval_s(self, value: float) -> None:
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not 0.001 <= float(value) <= 60.0:
            raise ValueError(f"retry_interval_s must be a number of seconds in [0.001, 60], "
                             f"got {value!r}")
        self._retry_interval_s = float(value)

    @property
    def upload_timeout_s(self) -> float:
        """Silence after which an upload is cancelled: (max_retries + 1) * retry_interval_s."""
        return (self._max_retries + 1) * self._retry_interval_s

    @property
    def session_ttl_s(self) -> float:
        """Life of a download snapshot / remembered final ACK after its client's last message
        (:data:`SESSION_TTL_S`, longer when the upload timeout is)."""
        return max(SESSION_TTL_S, self.upload_timeout_s * (MAX_RETRIES + 1) / 2)

    # ------------------------------------------------------------------ queries
    def plan(self, mission_type: int) -> tuple[MissionItem, ...]:
        """The current plan of ``mission_type`` (items as uploaded)."""
        return self._plans[MissionType(mission_type)]

    def opaque_id(self, mission_type: int) -> int:
        """CRC32 id of the current plan, 0 when it is empty."""
        return self._ids[MissionType(mission_type)]

    @property
    def upload_in_progress(self) -> bool:
        return self._upload is not None

    @property
    def upload_partner(self) -> Partner | None:
        return None if self._upload is None else self._upload.partner

    def accepts(self, msg: Any) -> bool:
        """True if ``msg`` is a mission protocol message addressed to this vehicle."""
        try:
            if msg.get_type() not in MISSION_PROTOCOL_TYPES:
                return False
            ts = int(getattr(msg, "target_system", -1))
            tc = int(getattr(msg, "target_component", -1))
        except Exception:
            return False
        return ts in (self.system_id, 0) and tc in (
            self.component_id, mavlink.MAV_COMP_ID_ALL, mavlink.MAV_COMP_ID_MISSIONPLANNER)

    # ------------------------------------------------------------------ input
    def handle(self, msg: Any, now: float) -> list[Any]:
        """Process one message from the ground station; return the replies. Never raises."""
        try:
            if not self.accepts(msg):
                return []
            src = (int(msg.get_srcSystem()), int(msg.get_srcComponent()))
            kind = msg.get_type()
            handler = self._HANDLERS.get(kind)
            if handler is None:
                return []
            now = float(now)
            if self._is_network_duplicate(src, msg, now):
                log.debug("mission protocol: dropped a network duplicate of %s from %s", kind, src)
                return []
            return handler(self, src, msg, now)
        except Exception:  # a malformed message must never take the server down
            log.exception("mission protocol: cannot handle %r", msg)
            return []

    def tick(self, now: float) -> list[Any]:
        """Timers: re-request the awaited item, cancel a silent upload, expire snapshots."""
        out: list[Any] = []
        try:
            now = float(now)
            up = self._upload
            if up is not None and now - up.last_request >= self._retry_interval_s:
                if up.retries >= self._max_retries:
                    self._upload = None
                    log.info("mission upload from %s timed out waiting for item %d",
                             up.partner, up.expected)
                    out.append(mission_ack(*up.partner, MissionResult.OPERATION_CANCELLED,
                                           up.mission_type))
                    out.append(_statustext(
                        mavlink.MAV_SEVERITY_WARNING, f"Upload timeout waiting for item {up.expected}"))
                else:
                    up.retries += 1
                    up.last_request = now
                    out.append(self._request(up))
            ttl = self.session_ttl_s
            for key in [k for k, d in self._downloads.items() if now - d.last_activity > ttl]:
                del self._downloads[key]
            for key in [k for k, a in self._final_acks.items() if now - a.at > ttl]:
                del self._final_acks[key]
            for key in [k for k, d in self._recent.items() if not d or now - d[-1][1] > ttl]:
                del self._recent[key]
        except Exception:
            log.exception("mission protocol: tick failed")
        return out

    # ------------------------------------------------------------------ programmatic API
    def set_plan(self, mission_type: int, items: Sequence[MissionItem], *, notify: bool = False) -> int:
        """Install a plan without the protocol (e.g. restored from storage).

        The items are validated (raises :class:`ItemError`); with ``notify`` the
        ``on_plan_changed`` hook runs first and may veto (:class:`PlanRejected` propagates).
        Returns the new opaque_id.
        """
        t = MissionType(mission_type)
        items = tuple(items)
        validate_plan(items, t)
        if notify and self.on_plan_changed is not None:
            self.on_plan_changed(t, items)
        self._store(t, items)
        return self._ids[t]

    def set_progress(self, seq: int | None = None, state: int | None = None,
                     mode: int | None = None) -> None:
        """Update what MISSION_CURRENT reports (for the mission manager)."""
        if seq is not None:
            self.current_seq = max(0, int(seq))
        if state is not None:
            self.mission_state = int(state)
        if mode is not None:
            self.mission_mode = int(mode)

    def request_set_current(self, seq: int) -> list[Any]:
        """Set the current mission item as asked by a ground station.

        Returns MISSION_CURRENT on success, a STATUSTEXT on refusal (spec behaviour).
        """
        n = len(self._plans[MissionType.MISSION])
        if not 0 <= seq < n:
            return [_statustext(mavlink.MAV_SEVERITY_ERROR, f"Set current: item {seq} not in mission ({n} items)")]
        if self.on_set_current is not None:
            try:
                self.on_set_current(seq)
            except PlanRejected as exc:
                return [_statustext(mavlink.MAV_SEVERITY_ERROR,
                                    f"Set current {seq} refused: {exc.reason or exc.result.name}")]
            except Exception:
                log.exception("on_set_current hook failed")
                return [_statustext(mavlink.MAV_SEVERITY_ERROR, f"Set current {seq} failed")]
        self.current_seq = seq
        if self.mission_state == mavlink.MISSION_STATE_COMPLETE:
            self.mission_state = mavlink.MISSION_STATE_NOT_STARTED
        return [self.mission_current_message()]

    def mission_current_message(self) -> Any:
        """MISSION_CURRENT with seq, total (UINT16_MAX without mission), state and plan ids."""
        n = len(self._plans[MissionType.MISSION])
        return mission_current(
            seq=min(self.current_seq, 65535),
            total=n if n else 65535,
            mission_state=self.mission_state if n else mavlink.MISSION_STATE_NO_MISSION,
            mission_mode=self.mission_mode,
            mission_id=self._ids[MissionType.MISSION],
            fence_id=self._ids[MissionType.FENCE],
            rally_points_id=self._ids[MissionType.RALLY],
        )

    @staticmethod
    def item_reached_message(seq: int) -> Any:
        return mavlink.MAVLink_mission_item_reached_message(int(seq))

    # ------------------------------------------------------------------ handlers
    def _on_count(self, src: Partner, msg: Any, now: float) -> list[Any]:
        t = int(msg.mission_type)
        count = int(msg.count)
        if t not in _VALID_TYPES:
            return [mission_ack(*src, MissionResult.INVALID, t)]
        up = self._upload
        if up is not None and up.partner != src:
            log.info("upload from %s refused: %s is uploading", src, up.partner)
            return [mission_ack(*src, MissionResult.ERROR, t)]
        if up is not None:
            log.info("upload from %s restarted by a new MISSION_COUNT", src)
            self._upload = None
        self._final_acks.pop(src, None)
        self._downloads.pop((src, t), None)
        if count > self.max_items:
            return [mission_ack(*src, MissionResult.NO_SPACE, t),
                    _statustext(mavlink.MAV_SEVERITY_WARNING, f"Too many items: {count} > {self.max_items}")]
        if count == 0:
            result, opaque = self._commit(MissionType(t), ())
            return [mission_ack(*src, result, t, opaque)]
        self._upload = _Upload(partner=src, mission_type=t, count=count, last_request=now)
        return [self._request(self._upload)]

    def _on_item(self, src: Partner, msg: Any, now: float) -> list[Any]:
        seq = int(msg.seq)
        t = int(msg.mission_type)
        up = self._upload
        if up is None or up.partner != src:
            last = self._final_acks.get(src)
            if last is not None and last.mission_type == t and last.seq == seq:
                last.at = now
                return [mission_ack(*src, last.result, t, last.opaque_id)]
            return [mission_ack(*src, MissionResult.ERROR, t)]
        if t != up.mission_type:
            return self._fail(up, seq, MissionResult.ERROR,
                              f"item of mission_type {t} in a type {up.mission_type} upload", now)
        if seq < up.expected:  # a late or repeated copy: the awaited request is on its way
            return []
        if seq > up.expected:  # not what we asked for: ask again (not a retry, timer unchanged)
            return [self._request(up)]
        try:
            item = MissionItem.from_mavlink(msg)
            validate_item(item, t)
        except ItemError as exc:
            return self._fail(up, seq, exc.result, exc.reason, now)
        up.items.append(item)
        if len(up.items) < up.count:
            up.retries = 0
            up.last_request = now
            return [self._request(up)]
        self._upload = None
        items = tuple(up.items)
        try:
            validate_plan(items, t)
        except ItemError as exc:
            return self._fail(up, seq, exc.result, exc.reason, now, bad_seq=exc.seq)
        result, opaque = self._commit(MissionType(t), items)
        self._remember_final(src, _FinalAck(t, seq, result, opaque, now))
        out = [mission_ack(*src, result, t, opaque)]
        if result != MissionResult.ACCEPTED:
            out.append(_statustext(mavlink.MAV_SEVERITY_WARNING, f"Upload refused ({result.name})"))
        return out

    def _on_request(self, src: Partner, msg: Any, now: float) -> list[Any]:
        t = int(msg.mission_type)
        seq = int(msg.seq)
        if t not in _VALID_TYPES:
            return [mission_ack(*src, MissionResult.INVALID, t)]
        session = self._downloads.get((src, t))
        if session is not None:
            session.last_activity = now
            self._downloads.move_to_end((src, t))
            items = session.items
        else:
            items = self._download_items(MissionType(t))
        if not 0 <= seq < len(items):
            self._downloads.pop((src, t), None)
            return [mission_ack(*src, MissionResult.INVALID_SEQUENCE, t)]
        return [_item_message(src, items[seq])]

    def _on_request_list(self, src: Partner, msg: Any, now: float) -> list[Any]:
        t = int(msg.mission_type)
        if t not in _VALID_TYPES:
            return [mission_ack(*src, MissionResult.INVALID, t)]
        mt = MissionType(t)
        items = self._download_items(mt)
        if items:
            self._downloads[(src, t)] = _Download(items, now)
            self._downloads.move_to_end((src, t))
            while len(self._downloads) > MAX_SESSIONS:
                self._downloads.popitem(last=False)
        else:
            self._downloads.pop((src, t), None)
        return [mission_count(*src, len(items), t, self._ids[mt])]

    def _on_ack(self, src: Partner, msg: Any, now: float) -> list[Any]:
        t = int(msg.mission_type)
        self._downloads.pop((src, t), None)
        up = self._upload
        if (up is not None and up.partner == src and up.mission_type == t
                and int(msg.type) != MissionResult.ACCEPTED):
            log.info("upload from %s ended by the client (ACK %d)", src, int(msg.type))
            self._upload = None
        return []

    def _on_clear(self, src: Partner, msg: Any, now: float) -> list[Any]:
        t = int(msg.mission_type)
        if t == mavlink.MAV_MISSION_TYPE_ALL:
            types = list(MissionType)
        elif t in _VALID_TYPES:
            types = [MissionType(t)]
        else:
            return [mission_ack(*src, MissionResult.INVALID, t)]
        up = self._upload
        if up is not None and up.mission_type in types:
            if up.partner != src:
                return [mission_ack(*src, MissionResult.ERROR, t)]
            self._upload = None
        done: list[MissionType] = []
        for mt in types:
            if not self._plans[mt]:
                continue
            result = self._run_hook(mt, ())
            if result != MissionResult.ACCEPTED:
                for prev in done:  # undo the clears the hook already accepted
                    self._run_hook(prev, self._plans[prev])
                return [mission_ack(*src, result, t)]
            done.append(mt)
        for mt in done:
            self._store(mt, ())
        return [mission_ack(*src, MissionResult.ACCEPTED, t)]

    def _on_set_current(self, src: Partner, msg: Any, now: float) -> list[Any]:
        return self.request_set_current(int(msg.seq))

    def _on_partial(self, src: Partner, msg: Any, now: float) -> list[Any]:
        return [mission_ack(*src, MissionResult.UNSUPPORTED, int(msg.mission_type))]

    _HANDLERS: dict[str, Callable[[MissionProtocol, Partner, Any, float], list[Any]]] = {
        "MISSION_COUNT": _on_count,
        "MISSION_ITEM_INT": _on_item,
        "MISSION_ITEM": _on_item,
        "MISSION_REQUEST_INT": _on_request,
        "MISSION_REQUEST": _on_request,
        "MISSION_REQUEST_LIST": _on_request_list,
        "MISSION_ACK": _on_ack,
        "MISSION_CLEAR_ALL": _on_clear,
        "MISSION_SET_CURRENT": _on_set_current,
        "MISSION_REQUEST_PARTIAL_LIST": _on_partial,
        "MISSION_WRITE_PARTIAL_LIST": _on_partial,
    }

    # ------------------------------------------------------------------ helpers
    def _is_network_duplicate(self, src: Partner, msg: Any, now: float) -> bool:
        """True if the very same frame (header with its sequence number, payload, CRC) is
        one of the sender's last RECENT_FRAMES_PER_SENDER frames and came less than
        DUPLICATE_WINDOW_S ago; remembers the frame otherwise."""
        try:
            key = bytes(msg.get_msgbuf())
        except Exception:  # a message that never went through the wire: no identity
            return False
        if len(key) < 8:
            return False
        recent = self._recent.get(src)
        if recent is None:
            recent = self._recent[src] = deque(maxlen=RECENT_FRAMES_PER_SENDER)
            while len(self._recent) > MAX_SESSIONS:
                self._recent.popitem(last=False)
        self._recent.move_to_end(src)
        if any(k == key and now - at <= DUPLICATE_WINDOW_S for k, at in recent):
            return True
        recent.append((key, now))
        return False

    def _request(self, up: _Upload) -> Any:
        return mavlink.MAVLink_mission_request_int_message(
            up.partner[0], up.partner[1], up.expected, up.mission_type)

    def _fail(self, up: _Upload, seq: int, result: MissionResult, reason: str, now: float,
              bad_seq: int | None = None) -> list[Any]:
        """End the upload with an error ACK; ``seq`` is the last item received (a repeat of
        it gets the same ACK), ``bad_seq`` the item at fault when it is another one."""
        self._upload = None
        bad = seq if bad_seq is None else bad_seq
        log.info("upload from %s refused at item %d: %s (%s)", up.partner, bad, reason, result.name)
        self._remember_final(up.partner, _FinalAck(up.mission_type, seq, result, 0, now))
        return [mission_ack(*up.partner, result, up.mission_type),
                _statustext(mavlink.MAV_SEVERITY_WARNING, f"Item {bad} refused: {result.name}")]

    def _remember_final(self, partner: Partner, ack: _FinalAck) -> None:
        self._final_acks[partner] = ack
        self._final_acks.move_to_end(partner)
        while len(self._final_acks) > MAX_SESSIONS:
            self._final_acks.popitem(last=False)

    def _run_hook(self, mt: MissionType, items: tuple[MissionItem, ...]) -> MissionResult:
        if self.on_plan_changed is None:
            return MissionResult.ACCEPTED
        try:
            self.on_plan_changed(mt, items)
        except PlanRejected as exc:
            log.info("plan change of %s vetoed: %s", mt.name, exc)
            return exc.result if exc.result != MissionResult.ACCEPTED else MissionResult.DENIED
        except Exception:
            log.exception("on_plan_changed hook failed for %s", mt.name)
            return MissionResult.ERROR
        return MissionResult.ACCEPTED

    def _commit(self, mt: MissionType, items: tuple[MissionItem, ...]) -> tuple[MissionResult, int]:
        """Hook, then replace the plan. Returns (result, opaque_id for the ACK)."""
        if not items and not self._plans[mt]:
            return MissionResult.ACCEPTED, 0
        result = self._run_hook(mt, items)
        if result != MissionResult.ACCEPTED:
            return result, 0
        self._store(mt, items)
        return MissionResult.ACCEPTED, self._ids[mt]

    def _store(self, mt: MissionType, items: tuple[MissionItem, ...]) -> None:
        self._plans[mt] = items
        self._ids[mt] = plan_crc32(items)
        if mt == MissionType.MISSION:
            self.current_seq = next((i.seq for i in items if i.current), 0)
            self.mission_state = mavlink.MISSION_STATE_NOT_STARTED if items else mavlink.MISSION_STATE_NO_MISSION
        log.info("%s plan replaced: %d items, id %08x", mt.name.lower(), len(items), self._ids[mt])

    def _download_items(self, mt: MissionType) -> tuple[MissionItem, ...]:
        """The plan as a download shows it: for the mission, ``current`` marks current_seq."""
        items = self._plans[mt]
        if mt != MissionType.MISSION:
            return items
        cur = self.current_seq
        # (exactly 0 or 1: an item uploaded with current = 2 downloads as 1 when it is current)
        return tuple(i if i.current == int(i.seq == cur) else replace(i, current=int(i.seq == cur))
                     for i in items)


def _item_message(dst: Partner, item: MissionItem) -> Any:
    return mavlink.MAVLink_mission_item_int_message(
        dst[0], dst[1], item.seq, item.frame, item.command, item.current, item.autocontinue,
        item.param1, item.param2, item.param3, item.param4, item.x, item.y, item.z,
        item.mission_type)


def _statustext(severity: int, text: str) -> Any:
    return mavlink.MAVLink_statustext_message(severity, text[:50].encode("ascii", "replace"))
