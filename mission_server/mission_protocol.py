"""The server side of the MAVLink mission protocol, as pure logic (no sockets, no clock).

One state machine serves the three plans (mission, fence, rally; MAVProxy style: one
implementation, the mission type is a field). Feed it what the ground station sent and the
current time, it returns the messages to send back::

    proto = MissionProtocol(system_id=1, component_id=1, on_plan_changed=hook)
    replies = proto.handle(msg, now)      # msg: a pymavlink message addressed to (1, 1)
    replies += proto.tick(now)            # call often (>= 20 Hz): re-requests and timeouts

Behaviour (numbers from the MAVLink spec; see ``docs`` of the project for the sources):

* Upload: MISSION_COUNT -> REQUEST_INT(0) -> ITEM_INT(0) -> ... -> MISSION_ACK. The request
  for the awaited item is re-sent every :data:`RETRY_INTERVAL_S` (250 ms); after
  :data:`MAX_RETRIES` (5) re-requests without progress (1.5 s, the default timeout) the
  upload is cancelled with MISSION_ACK OPERATION_CANCELLED. An item with the wrong seq is
  dropped and the awaited one re-requested at once (a stale duplicate of the item just
  before is dropped silently: its successor's request is already on its way). Each item is
  validated on arrival (:func:`~mission_server.mission_items.validate_item`) and the whole
  plan at the end; any error ends the upload with that MAV_MISSION_RESULT and leaves the old
  plan untouched. The new plan replaces the old one only when complete, valid and accepted
  by the ``on_plan_changed`` hook, which runs BEFORE the final ACK and may veto it by raising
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

:meth:`MissionProtocol.handle` never raises: a message it cannot make sense of is logged
and dropped.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Sequence

from .mavlink_links import (
    MISSION_PROTOCOL_TYPES,
    mavlink,
    mission_ack,
    mission_count,
    mission_current,
)
from .mission_items import (
    MAV_TYPE_ALL,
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
    "DEFAULT_TIMEOUT_S",
    "SESSION_TTL_S",
    "MISSION_STATE_UNKNOWN",
    "MISSION_STATE_NO_MISSION",
    "MISSION_STATE_NOT_STARTED",
    "MISSION_STATE_ACTIVE",
    "MISSION_STATE_PAUSED",
    "MISSION_STATE_COMPLETE",
]

RETRY_INTERVAL_S = 0.25
"""Time between re-requests of an awaited item (spec: mission item timeout 250 ms)."""
MAX_RETRIES = 5
"""Re-requests of one item before the upload is cancelled (spec: at most 5 retries)."""
DEFAULT_TIMEOUT_S = 1.5
"""Spec default timeout; RETRY_INTERVAL_S * (MAX_RETRIES + 1) equals it."""
SESSION_TTL_S = DEFAULT_TIMEOUT_S * (MAX_RETRIES + 1)
"""How long a download snapshot, or the final ACK kept for a repeated last item, lives
after the last message of its client: as long as a client with the default timeout keeps
retrying (9 s)."""
MAX_SESSIONS = 64
"""Bound on remembered download snapshots and final ACKs (one per client and type)."""
DEFAULT_MAX_ITEMS = 1000

MISSION_STATE_UNKNOWN = 0
MISSION_STATE_NO_MISSION = 1
MISSION_STATE_NOT_STARTED = 2
MISSION_STATE_ACTIVE = 3
MISSION_STATE_PAUSED = 4
MISSION_STATE_COMPLETE = 5

MAV_COMP_ID_ALL = 0
MAV_COMP_ID_MISSIONPLANNER = 190
SEVERITY_ERROR = 3
SEVERITY_WARNING = 4
SEVERITY_INFO = 6

_VALID_TYPES = frozenset(int(t) for t in MissionType)

Partner = tuple[int, int]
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
    autopilot, normally 1/1). Hooks:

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
        on_plan_changed: PlanChangedHook | None = None,
        on_set_current: SetCurrentHook | None = None,
    ) -> None:
        if not 1 <= int(max_items) <= 65535:
            raise ValueError(f"max_items must be in 1..65535, got {max_items}")
        self.system_id = int(system_id)
        self.component_id = int(component_id)
        self.max_items = int(max_items)
        self.on_plan_changed = on_plan_changed
        self.on_set_current = on_set_current
        self._plans: dict[MissionType, tuple[MissionItem, ...]] = {t: () for t in MissionType}
        self._ids: dict[MissionType, int] = {t: 0 for t in MissionType}
        self.current_seq = 0
        self.mission_state = MISSION_STATE_NO_MISSION
        self.mission_mode = 0
        self._upload: _Upload | None = None
        self._downloads: OrderedDict[tuple[Partner, int], _Download] = OrderedDict()
        self._final_acks: OrderedDict[Partner, _FinalAck] = OrderedDict()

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
            self.component_id, MAV_COMP_ID_ALL, MAV_COMP_ID_MISSIONPLANNER)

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
            return handler(self, src, msg, float(now))
        except Exception:  # a malformed message must never take the server down
            log.exception("mission protocol: cannot handle %r", msg)
            return []

    def tick(self, now: float) -> list[Any]:
        """Timers: re-request the awaited item, cancel a silent upload, expire snapshots."""
        out: list[Any] = []
        try:
            now = float(now)
            up = self._upload
            if up is not None and now - up.last_request >= RETRY_INTERVAL_S:
                if up.retries >= MAX_RETRIES:
                    self._upload = None
                    log.info("mission upload from %s timed out waiting for item %d",
                             up.partner, up.expected)
                    out.append(mission_ack(*up.partner, MissionResult.OPERATION_CANCELLED,
                                           up.mission_type))
                    out.append(_statustext(
                        SEVERITY_WARNING, f"Upload timeout waiting for item {up.expected}"))
                else:
                    up.retries += 1
                    up.last_request = now
                    out.append(self._request(up))
            for key in [k for k, d in self._downloads.items()
                        if now - d.last_activity > SESSION_TTL_S]:
                del self._downloads[key]
            for key in [k for k, a in self._final_acks.items() if now - a.at > SESSION_TTL_S]:
                del self._final_acks[key]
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
            return [_statustext(SEVERITY_ERROR, f"Set current: item {seq} not in mission ({n} items)")]
        if self.on_set_current is not None:
            try:
                self.on_set_current(seq)
            except PlanRejected as exc:
                return [_statustext(SEVERITY_ERROR, f"Set current {seq} refused: {exc.reason or exc.result.name}")]
            except Exception:
                log.exception("on_set_current hook failed")
                return [_statustext(SEVERITY_ERROR, f"Set current {seq} failed")]
        self.current_seq = seq
        if self.mission_state == MISSION_STATE_COMPLETE:
            self.mission_state = MISSION_STATE_NOT_STARTED
        return [self.mission_current_message()]

    def mission_current_message(self) -> Any:
        """MISSION_CURRENT with seq, total (UINT16_MAX without mission), state and plan ids."""
        n = len(self._plans[MissionType.MISSION])
        return mission_current(
            seq=min(self.current_seq, 65535),
            total=n if n else 65535,
            mission_state=self.mission_state if n else MISSION_STATE_NO_MISSION,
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
                    _statustext(SEVERITY_WARNING, f"Too many items: {count} > {self.max_items}")]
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
        if seq != up.expected:
            if seq == up.expected - 1 or up.retries >= MAX_RETRIES:
                return []
            up.retries += 1
            up.last_request = now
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
            out.append(_statustext(SEVERITY_WARNING, f"Upload refused ({result.name})"))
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
        if t == MAV_TYPE_ALL:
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

    _HANDLERS: dict[str, Callable[["MissionProtocol", Partner, Any, float], list[Any]]] = {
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
                _statustext(SEVERITY_WARNING, f"Item {bad} refused: {result.name}")]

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
            self.mission_state = MISSION_STATE_NOT_STARTED if items else MISSION_STATE_NO_MISSION
        log.info("%s plan replaced: %d items, id %08x", mt.name.lower(), len(items), self._ids[mt])

    def _download_items(self, mt: MissionType) -> tuple[MissionItem, ...]:
        """The plan as a download shows it: for the mission, ``current`` marks current_seq."""
        items = self._plans[mt]
        if mt != MissionType.MISSION:
            return items
        cur = self.current_seq
        return tuple(i if bool(i.current) == (i.seq == cur) else replace(i, current=int(i.seq == cur))
                     for i in items)


def _item_message(dst: Partner, item: MissionItem) -> Any:
    return mavlink.MAVLink_mission_item_int_message(
        dst[0], dst[1], item.seq, item.frame, item.command, item.current, item.autocontinue,
        item.param1, item.param2, item.param3, item.param4, item.x, item.y, item.z,
        item.mission_type)


def _statustext(severity: int, text: str) -> Any:
    return mavlink.MAVLink_statustext_message(severity, text[:50].encode("ascii", "replace"))
