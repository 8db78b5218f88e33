"""Hostile input for the mission protocol handler (MissionProtocol.handle / tick, no sockets).

A hypothesis state machine plays three ground stations (two uploaders and a third one on
component 1) that send random and mutated MISSION_* sequences as real MAVLink frames
(packed and parsed back, MAVLink 2 and sometimes MAVLink 1): uploads answered well, badly
or not at all, items with out-of-range seq, NaN and infinite parameters, coordinates out of
range, unknown commands, frames and mission types, huge counts, repeated frames (network
duplicates) and retransmissions, downloads, clears, set-current, partial lists, messages
for another vehicle, hooks that veto or crash, and random time steps between ``tick``s.

The oracle is an independent model of the protocol written from the rules in
``mission_server/mavlink/protocol.py``'s docstring and the MAVLink spec. Every reply of the
handler must be exactly the model's (message type, addressee, MAV_MISSION_RESULT,
sequence numbers, counts, items, opaque ids), every reply must survive packing and parsing
(a well-formed frame), and after every step the stored plans must equal the model's: each
is either unchanged or exactly a completed, accepted upload, valid as a whole, with the
CRC32 opaque id of its items. The handler must never log an internal exception.

Where an item's fate is decided by validation, the expected MAV_MISSION_RESULT comes from
the catalogue that built it (a known-valid item with one known mutation: NaN in param 1 of
a waypoint -> INVALID_PARAM1, a latitude of 90.0000001 deg -> INVALID_PARAM5_X, command
31000 -> UNSUPPORTED, MAV_FRAME_LOCAL_NED for a waypoint -> UNSUPPORTED_FRAME, a fence
polygon declaring more vertices than the plan holds -> INVALID_PARAM1 at the end, ...), not
from the validator under test. Only fully random items ("garbage") are judged by
``validate_item`` itself (consistency rather than an independent oracle).

Unknown mission types get MAV_MISSION_INVALID (the project's choice, pinned by
tests/test_mission_protocol.py; ArduPilot answers UNSUPPORTED), an item of another mission
type than the upload under way gets ERROR (as PX4).

The default run is derandomized (the same cases every run: about 2 x 10^4 messages and
5 x 10^3 ticks, well under a minute); ``test_fuzz_protocol_big`` (slow) explores about
four times more with fresh randomness.
"""

from __future__ import annotations

import logging
import math
from collections import Counter, deque
from dataclasses import dataclass, field, replace
from typing import Any

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import (
    RuleBasedStateMachine,
    initialize,
    invariant,
    rule,
    run_state_machine_as_test,
)

from mission_server.mavlink.links import extension_fields, mavlink
from mission_server.mavlink.protocol import (
    DUPLICATE_WINDOW_S,
    RECENT_FRAMES_PER_SENDER,
    SESSION_TTL_S,
    MissionProtocol,
    PlanRejected,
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

NAN, INF = float("nan"), float("inf")
LAT, LON = 473977420, 85455940
R = MissionResult
MISSION, FENCE, RALLY = 0, 1, 2
TYPES = (MISSION, FENCE, RALLY)
MAX_ITEMS = 8
A, B, C = (250, 190), (251, 190), (252, 1)
PARTNERS = (A, B, C)

STATS: Counter = Counter()
"""What the fuzzing reached (results sent, rules run), summed over all cases."""


# --------------------------------------------------------------------------- wire


class Wire:
    """One ground station's MAVLink encoder; frames are parsed back as the server would."""

    def __init__(self, ident: tuple[int, int]) -> None:
        self.ident = ident
        self.enc = mavlink.MAVLink(None, srcSystem=ident[0], srcComponent=ident[1])
        self.dec = mavlink.MAVLink(None)
        self.dec.robust_parsing = True

    def frame(self, msg: Any, v1: bool = False) -> bytes:
        buf = bytes(msg.pack(self.enc, force_mavlink1=v1))
        self.enc.seq = (self.enc.seq + 1) % 256
        return buf

    def parse(self, buf: bytes) -> Any:
        out = self.dec.parse_char(buf)
        assert out is not None and out.get_type() != "BAD_DATA", buf
        return out


_SERVER_ENC = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
_SERVER_DEC = mavlink.MAVLink(None)


def same_value(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def wellformed(reply: Any) -> Any:
    """Pack a reply as the server would and parse it back: same type, same field values."""
    buf = bytes(reply.pack(_SERVER_ENC))
    _SERVER_ENC.seq = (_SERVER_ENC.seq + 1) % 256
    back = _SERVER_DEC.parse_char(buf)
    assert back is not None and back.get_type() == reply.get_type(), reply
    for name in back.get_fieldnames():
        assert same_value(getattr(back, name), getattr(reply, name)), (name, reply)
    if reply.get_type() in ("MISSION_ACK", "MISSION_COUNT"):
        assert extension_fields(back)["opaque_id"] == extension_fields(reply)["opaque_id"]
    return back


def item_msg(it: MissionItem) -> Any:
    return mavlink.MAVLink_mission_item_int_message(
        1, 1, it.seq, it.frame, it.command, it.current, it.autocontinue, it.param1, it.param2,
        it.param3, it.param4, it.x, it.y, it.z, it.mission_type)


def item_row(it: MissionItem) -> tuple:
    return tuple("nan" if isinstance(v, float) and math.isnan(v) else v
                 for v in (it.seq, it.frame, it.command, it.current, it.autocontinue, it.param1,
                           it.param2, it.param3, it.param4, it.x, it.y, it.z, it.mission_type))


def describe(reply: Any) -> tuple:
    """The facts of a reply the oracle predicts."""
    kind = reply.get_type()
    if kind == "MISSION_ACK":
        return ("ACK", (reply.target_system, reply.target_component), R(reply.type),
                reply.mission_type, extension_fields(reply)["opaque_id"])
    if kind == "MISSION_REQUEST_INT":
        return ("REQ", (reply.target_system, reply.target_component), reply.seq, reply.mission_type)
    if kind == "MISSION_COUNT":
        return ("COUNT", (reply.target_system, reply.target_component), reply.count,
                reply.mission_type, extension_fields(reply)["opaque_id"])
    if kind == "MISSION_ITEM_INT":
        return ("ITEM", (reply.target_system, reply.target_component),
                item_row(MissionItem.from_mavlink(reply)))
    if kind == "MISSION_CURRENT":
        return ("CURRENT", reply.seq)
    if kind == "STATUSTEXT":
        return ("TEXT",)
    return ("OTHER", kind)


# --------------------------------------------------------------------------- item catalogue


def f32(v: float) -> float:
    import struct

    return struct.unpack("<f", struct.pack("<f", v))[0]


def mission_item(seq: int, kind: int) -> MissionItem:
    x, y = LAT + 1000 * seq, LON - 700 * seq
    if seq == 0:
        return MissionItem(0, 6, 22, 1, 1, 0.0, 0.0, 0.0, NAN, x, y, 10.0, MISSION)
    return [
        MissionItem(seq, 6, 16, 0, 1, 1.0, 2.0, 0.0, NAN, x, y, 12.5, MISSION),
        MissionItem(seq, 6, 19, 0, 1, 3.0, 0.0, 1.5, NAN, x, y, 15.0, MISSION),
        MissionItem(seq, 2, 112, 0, 1, 2.0, 0.0, 0.0, 0.0, 0, 0, 0.0, MISSION),
        MissionItem(seq, 2, 178, 0, 1, 1.0, 5.0, -1.0, 0.0, 0, 0, 0.0, MISSION),
        MissionItem(seq, 5, 21, 0, 1, 0.0, 0.0, 0.0, NAN, x, y, 0.0, MISSION),
        MissionItem(seq, 2, 20, 0, 1, 0.0, 0.0, 0.0, 0.0, 0, 0, 0.0, MISSION),
        MissionItem(seq, 0, 16, 0, 1, 0.0, 0.0, 0.0, 90.0, x, y, 20.0, MISSION),  # frame 0 alias
    ][kind % 7]


def vertex(seq: int, cmd: int, n: float, corner: int) -> MissionItem:
    dx, dy = [(0, 0), (1, 0), (1, 1), (0, 1), (-1, 1)][corner % 5]
    return MissionItem(seq, 5, cmd, int(seq == 0), 0, float(n), 0.0, 0.0, 0.0, LAT + 9000 * dx,
                       LON + 9000 * dy, 0.0, FENCE)


def circle(seq: int, cmd: int) -> MissionItem:
    return MissionItem(seq, 5, cmd, int(seq == 0), 0, 25.0 if cmd == 5003 else 7.5, 0.0, 0.0,
                       0.0, LAT - 500 * seq, LON, 0.0, FENCE)


def rally_item(seq: int) -> MissionItem:
    return MissionItem(seq, 6, 5100, int(seq == 0), 0, 0.0, 0.0, 0.0, 0.0, LAT + 300 * seq,
                       LON + 300 * seq, 20.0 + seq, RALLY)


# (name, changes, expected result) per base item kind; None = still valid
WAYPOINT_MUTATIONS = [
    ("p1 nan", dict(param1=NAN), R.INVALID_PARAM1),
    ("p1 negative", dict(param1=-1.0), R.INVALID_PARAM1),
    ("p1 inf", dict(param1=INF), R.INVALID_PARAM1),
    ("p2 inf", dict(param2=INF), R.INVALID_PARAM2),
    ("p2 negative", dict(param2=-3.0), R.INVALID_PARAM2),
    ("p3 nan", dict(param3=NAN), R.INVALID_PARAM3),
    ("p4 -inf", dict(param4=-INF), R.INVALID_PARAM4),
    ("lat above 90", dict(x=900_000_001), R.INVALID_PARAM5_X),
    ("lat below -90", dict(x=-2_000_000_000), R.INVALID_PARAM5_X),
    ("lon beyond 180", dict(y=-1_800_000_001), R.INVALID_PARAM6_Y),
    ("z nan", dict(z=NAN), R.INVALID_PARAM7),
    ("z inf", dict(z=INF), R.INVALID_PARAM7),
    ("unknown command", dict(command=31000), R.UNSUPPORTED),
    ("command 0", dict(command=0), R.UNSUPPORTED),
    ("fence command", dict(command=5003), R.UNSUPPORTED),
    ("rally command", dict(command=5100), R.UNSUPPORTED),
    ("local frame", dict(frame=1), R.UNSUPPORTED_FRAME),
    ("mission frame", dict(frame=2), R.UNSUPPORTED_FRAME),
    ("terrain frame", dict(frame=10), R.UNSUPPORTED_FRAME),
    ("frame 255", dict(frame=255), R.UNSUPPORTED_FRAME),
    ("p4 nan is allowed", dict(param4=NAN), None),
    ("global int frame", dict(frame=5), None),
]
SPEED_MUTATIONS = [
    ("speed type 4", dict(param1=4.0), R.INVALID_PARAM1),
    ("speed type 1.5", dict(param1=1.5), R.INVALID_PARAM1),
    ("speed below -2", dict(param2=-3.0), R.INVALID_PARAM2),
    ("p4 nan not allowed", dict(param4=NAN), R.INVALID_PARAM4),
    ("global frame for a non-positional command", dict(frame=6), None),
]
FENCE_MUTATIONS = [
    ("radius 0", dict(param1=0.0), R.INVALID_PARAM1),
    ("radius nan", dict(param1=NAN), R.INVALID_PARAM1),
    ("radius negative", dict(param1=-5.0), R.INVALID_PARAM1),
    ("group 0.5", dict(param2=0.5), R.INVALID_PARAM2),
    ("group negative", dict(param2=-1.0), R.INVALID_PARAM2),
    ("p3 inf", dict(param3=INF), R.INVALID_PARAM3),
    ("lat above 90", dict(x=950_000_000), R.INVALID_PARAM5_X),
    ("mission frame", dict(frame=2), R.UNSUPPORTED_FRAME),
    ("mission command", dict(command=16), R.UNSUPPORTED),
    ("rally command", dict(command=5100), R.UNSUPPORTED),
    ("z nan", dict(z=NAN), R.INVALID_PARAM7),
    ("polygon of 2", dict(command=5001, param1=2.0), R.INVALID_PARAM1),
    ("polygon of 3.5", dict(command=5002, param1=3.5), R.INVALID_PARAM1),
]
RALLY_MUTATIONS = [
    ("p1 nan", dict(param1=NAN), R.INVALID_PARAM1),
    ("p4 inf", dict(param4=INF), R.INVALID_PARAM4),
    ("p4 nan not allowed", dict(param4=NAN), R.INVALID_PARAM4),
    ("lon beyond 180", dict(y=1_800_000_001), R.INVALID_PARAM6_Y),
    ("local frame", dict(frame=1), R.UNSUPPORTED_FRAME),
    ("mission command", dict(command=16), R.UNSUPPORTED),
    ("fence command", dict(command=5004), R.UNSUPPORTED),
    ("z inf", dict(z=-INF), R.INVALID_PARAM7),
]


def mutated(mission_type: int, seq: int, choice: int) -> tuple[MissionItem, R | None, str]:
    """A known item at ``seq`` with one known mutation, and the result it must get."""
    if mission_type == MISSION:
        table = WAYPOINT_MUTATIONS + SPEED_MUTATIONS
        name, changes, result = table[choice % len(table)]
        base = (MissionItem(seq, 6, 16, 0, 1, 0.0, 2.0, 0.0, 0.0, LAT, LON, 10.0, MISSION)
                if choice % len(table) < len(WAYPOINT_MUTATIONS)
                else MissionItem(seq, 2, 178, 0, 1, 1.0, 5.0, -1.0, 0.0, 0, 0, 0.0, MISSION))
    elif mission_type == FENCE:
        name, changes, result = FENCE_MUTATIONS[choice % len(FENCE_MUTATIONS)]
        base = circle(seq, 5003)
    else:
        name, changes, result = RALLY_MUTATIONS[choice % len(RALLY_MUTATIONS)]
        base = rally_item(seq)
    return replace(base, **changes), result, name


@dataclass
class Intent:
    """What a ground station means to upload, and the result the whole plan must get."""

    mission_type: int
    items: list[MissionItem]
    plan_result: R | None = None  # None: the plan is valid as a whole


def build_intent(data: st.DataObject, mission_type: int, n: int) -> Intent:
    if mission_type == MISSION:
        kinds = data.draw(st.lists(st.integers(0, 6), min_size=n, max_size=n))
        return Intent(MISSION, [mission_item(s, k) for s, k in enumerate(kinds)])
    if mission_type == RALLY:
        return Intent(RALLY, [rally_item(s) for s in range(n)])
    if n >= 3 and data.draw(st.integers(0, 5)) == 0:
        # every vertex says n + 1: the plan ends one vertex short (a plan-level refusal)
        return Intent(FENCE, [vertex(s, 5001, n + 1, s) for s in range(n)], R.INVALID_PARAM1)
    items: list[MissionItem] = []
    while len(items) < n:
        left = n - len(items)
        if left >= 3 and data.draw(st.booleans()):
            k = data.draw(st.integers(3, min(5, left)))
            cmd = data.draw(st.sampled_from([5001, 5002]))
            first = len(items)
            items += [vertex(first + c, cmd, k, c) for c in range(k)]
        else:
            items.append(circle(len(items), data.draw(st.sampled_from([5003, 5004]))))
    return Intent(FENCE, items)


# --------------------------------------------------------------------------- the model


@dataclass
class MUpload:
    partner: tuple[int, int]
    mission_type: int
    count: int
    last_request: float
    items: list[MissionItem] = field(default_factory=list)
    retries: int = 0
    known: bool = True  # every item so far came from the catalogue (plan result known)
    intent: Intent | None = None

    @property
    def expected(self) -> int:
        return len(self.items)


@dataclass
class MFinal:
    mission_type: int
    seq: int
    result: R
    opaque: int
    at: float


class Model:
    """The protocol as the docstring states it (see the module docstring)."""

    def __init__(self, max_retries: int, interval: float, max_items: int) -> None:
        self.max_retries, self.interval, self.max_items = max_retries, interval, max_items
        self.ttl = max(SESSION_TTL_S, (max_retries + 1) * interval * 3)
        self.plans: dict[int, tuple[MissionItem, ...]] = {t: () for t in TYPES}
        self.current_seq = 0
        self.upload: MUpload | None = None
        self.final: dict[tuple[int, int], MFinal] = {}
        self.downloads: dict[tuple, tuple[tuple[MissionItem, ...], float]] = {}
        self.recent: dict[tuple[int, int], deque] = {}
        self.hook_mode = "accept"

    # -- plan changes through the hook
    def hook_result(self) -> R:
        return {"accept": R.ACCEPTED, "veto": R.DENIED, "crash": R.ERROR}[self.hook_mode]

    def store(self, t: int, items: tuple[MissionItem, ...]) -> None:
        self.plans[t] = items
        if t == MISSION:
            self.current_seq = next((i.seq for i in items if i.current), 0)

    def commit(self, t: int, items: tuple[MissionItem, ...]) -> tuple[R, int]:
        if not items and not self.plans[t]:
            return R.ACCEPTED, 0
        result = self.hook_result()
        if result != R.ACCEPTED:
            return result, 0
        self.store(t, items)
        return R.ACCEPTED, plan_crc32(items)

    def view(self, t: int) -> tuple[MissionItem, ...]:
        items = self.plans[t]
        if t != MISSION:
            return items
        return tuple(replace(i, current=int(i.seq == self.current_seq)) for i in items)

    # -- messages
    def handle(self, src: tuple[int, int], msg: Any, now: float, content: Any) -> list[tuple]:
        """Expected replies; ``content`` is the catalogue's verdict on an item (a result,
        None for valid, or "garbage")."""
        if not (msg.target_system in (1, 0) and msg.target_component in (1, 0, 190)):
            return []
        key = bytes(msg.get_msgbuf())
        recent = self.recent.setdefault(src, deque(maxlen=RECENT_FRAMES_PER_SENDER))
        if any(k == key and now - at <= DUPLICATE_WINDOW_S for k, at in recent):
            STATS["network duplicates dropped"] += 1
            return []
        recent.append((key, now))
        kind = msg.get_type()
        return getattr(self, "on_" + kind.lower())(src, msg, now, content)

    def on_mission_count(self, src, msg, now, content):
        t, n = msg.mission_type, msg.count
        if t not in TYPES:
            return [("ACK", src, R.INVALID, t, 0)]
        up = self.upload
        if up is not None and up.partner != src:
            return [("ACK", src, R.ERROR, t, 0)]
        self.upload = None
        self.final.pop(src, None)
        self.downloads.pop((src, t), None)
        if n > self.max_items:
            return [("ACK", src, R.NO_SPACE, t, 0), ("TEXT",)]
        if n == 0:
            result, opaque = self.commit(t, ())
            return [("ACK", src, result, t, opaque)]
        intent = content if isinstance(content, Intent) else None
        assert intent is None or (intent.mission_type, len(intent.items)) == (t, n)
        self.upload = MUpload(src, t, n, now, intent=intent)
        return [("REQ", src, 0, t)]

    def on_mission_item_int(self, src, msg, now, content):
        return self._item(src, msg, now, content)

    def on_mission_item(self, src, msg, now, content):
        return self._item(src, msg, now, content)

    def _item(self, src, msg, now, content):
        seq, t = msg.seq, msg.mission_type
        up = self.upload
        if up is None or up.partner != src:
            last = self.final.get(src)
            if last is not None and last.mission_type == t and last.seq == seq:
                last.at = now
                STATS["final ACK repeated"] += 1
                return [("ACK", src, last.result, t, last.opaque)]
            return [("ACK", src, R.ERROR, t, 0)]
        if t != up.mission_type:
            return self._fail(up, seq, R.ERROR, now)
        if seq < up.expected:
            return []
        if seq > up.expected:
            return [("REQ", src, up.expected, up.mission_type)]
        try:
            item = MissionItem.from_mavlink(msg)
            verdict = content
            if content == "garbage":
                up.known = False
                validate_item(item, t)  # consistency: the validator decides
                verdict = None
        except ItemError as exc:
            verdict = exc.result
        if verdict is not None:
            return self._fail(up, seq, verdict, now)
        up.items.append(item)
        if len(up.items) < up.count:
            up.retries, up.last_request = 0, now
            return [("REQ", src, up.expected, t)]
        self.upload = None
        items = tuple(up.items)
        if up.known:
            plan_result = up.intent.plan_result if up.intent is not None else None
        else:
            try:
                validate_plan(items, t)
                plan_result = None
            except ItemError as exc:
                plan_result = exc.result
        if plan_result is not None:
            return self._fail(up, seq, plan_result, now)
        result, opaque = self.commit(t, items)
        self.final[src] = MFinal(t, seq, result, opaque, now)
        STATS[f"upload of type {t} completed: {result.name}"] += 1
        out = [("ACK", src, result, t, opaque)]
        if result != R.ACCEPTED:
            out.append(("TEXT",))
        return out

    def _fail(self, up: MUpload, seq: int, result: R, now: float) -> list[tuple]:
        self.upload = None
        self.final[up.partner] = MFinal(up.mission_type, seq, result, 0, now)
        return [("ACK", up.partner, result, up.mission_type, 0), ("TEXT",)]

    def on_mission_request_int(self, src, msg, now, content):
        t, seq = msg.mission_type, msg.seq
        if t not in TYPES:
            return [("ACK", src, R.INVALID, t, 0)]
        session = self.downloads.get((src, t))
        if session is not None:
            items = session[0]
            self.downloads[(src, t)] = (items, now)
        else:
            items = self.view(t)
        if not 0 <= seq < len(items):
            self.downloads.pop((src, t), None)
            return [("ACK", src, R.INVALID_SEQUENCE, t, 0)]
        return [("ITEM", src, item_row(items[seq]))]

    on_mission_request = on_mission_request_int

    def on_mission_request_list(self, src, msg, now, content):
        t = msg.mission_type
        if t not in TYPES:
            return [("ACK", src, R.INVALID, t, 0)]
        items = self.view(t)
        if items:
            self.downloads[(src, t)] = (items, now)
        else:
            self.downloads.pop((src, t), None)
        return [("COUNT", src, len(items), t, plan_crc32(self.plans[t]))]

    def on_mission_ack(self, src, msg, now, content):
        t = msg.mission_type
        self.downloads.pop((src, t), None)
        up = self.upload
        if up is not None and up.partner == src and up.mission_type == t and msg.type != 0:
            self.upload = None
        return []

    def on_mission_clear_all(self, src, msg, now, content):
        t = msg.mission_type
        if t == 255:
            types = list(TYPES)
        elif t in TYPES:
            types = [t]
        else:
            return [("ACK", src, R.INVALID, t, 0)]
        up = self.upload
        if up is not None and up.mission_type in types:
            if up.partner != src:
                return [("ACK", src, R.ERROR, t, 0)]
            self.upload = None
        affected = [mt for mt in types if self.plans[mt]]
        if affected and self.hook_mode != "accept":
            return [("ACK", src, self.hook_result(), t, 0)]
        for mt in affected:
            self.store(mt, ())
        return [("ACK", src, R.ACCEPTED, t, 0)]

    def on_mission_set_current(self, src, msg, now, content):
        if 0 <= msg.seq < len(self.plans[MISSION]):
            self.current_seq = msg.seq
            return [("CURRENT", msg.seq)]
        return [("TEXT",)]

    def on_mission_request_partial_list(self, src, msg, now, content):
        return [("ACK", src, R.UNSUPPORTED, msg.mission_type, 0)]

    on_mission_write_partial_list = on_mission_request_partial_list

    # -- time
    def tick(self, now: float) -> list[tuple]:
        out: list[tuple] = []
        up = self.upload
        if up is not None and now - up.last_request >= self.interval:
            if up.retries >= self.max_retries:
                self.upload = None
                STATS["uploads cancelled by the timer"] += 1
                out += [("ACK", up.partner, R.OPERATION_CANCELLED, up.mission_type, 0), ("TEXT",)]
            else:
                up.retries += 1
                up.last_request = now
                out.append(("REQ", up.partner, up.expected, up.mission_type))
        for k in [k for k, (_, at) in self.downloads.items() if now - at > self.ttl]:
            del self.downloads[k]
        for k in [k for k, f in self.final.items() if now - f.at > self.ttl]:
            del self.final[k]
        return out


# --------------------------------------------------------------------------- the machine


class _ExceptionLog(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.getMessage().startswith("on_plan_changed hook failed"):
            return  # the hook crashes on purpose in "crash" mode
        if record.exc_info or record.levelno >= logging.ERROR:
            self.records.append(record)


partners = st.sampled_from(PARTNERS)
any_type = st.sampled_from([0, 0, 1, 1, 2, 2, 3, 7, 128, 254])


class ProtocolMachine(RuleBasedStateMachine):
    MAX_RETRIES = 5
    INTERVAL = 0.25

    def __init__(self) -> None:
        super().__init__()
        self.proto = MissionProtocol(max_items=MAX_ITEMS, max_retries=self.MAX_RETRIES,
                                     retry_interval_s=self.INTERVAL,
                                     on_plan_changed=self._hook)
        self.model = Model(self.MAX_RETRIES, self.INTERVAL, MAX_ITEMS)
        self.wires = {p: Wire(p) for p in PARTNERS}
        self.now = 0.0
        self.frames: list[tuple[tuple[int, int], bytes, Any]] = []
        self.hook_calls: list[tuple[int, int]] = []
        self.log = _ExceptionLog()
        logging.getLogger("mission_server.mavlink.protocol").addHandler(self.log)

    def teardown(self) -> None:
        logging.getLogger("mission_server.mavlink.protocol").removeHandler(self.log)

    def _hook(self, t: MissionType, items: tuple[MissionItem, ...]) -> None:
        self.hook_calls.append((int(t), len(items)))
        validate_plan(items, t)  # the hook only ever sees complete valid plans
        if self.model.hook_mode == "veto":
            raise PlanRejected(R.DENIED, "vetoed by the test")
        if self.model.hook_mode == "crash":
            raise RuntimeError("hook crashed on purpose")

    # -- sending
    def send(self, src: tuple[int, int], msg: Any, content: Any = None, v1: bool = False) -> None:
        buf = self.wires[src].frame(msg, v1)
        self.frames.append((src, buf, content))
        self.deliver(src, buf, content)

    def deliver(self, src: tuple[int, int], buf: bytes, content: Any) -> None:
        msg = self.wires[src].parse(buf)
        STATS["messages"] += 1
        expected = self.model.handle(src, msg, self.now, content)
        got = self.proto.handle(msg, self.now)
        self.compare(got, expected, f"reply to {msg}")

    def compare(self, got: list, expected: list, what: str) -> None:
        facts = [describe(wellformed(m)) for m in got]
        assert facts == expected, f"{what}:\n  got      {facts}\n  expected {expected}"
        for f in facts:
            if f[0] == "ACK":
                STATS[f"ACK {f[2].name}"] += 1

    # -- rules
    @initialize(plans=st.sampled_from(["empty", "some"]), data=st.data())
    def start(self, plans: str, data: st.DataObject) -> None:
        if plans == "some":
            for t, n in ((MISSION, 4), (FENCE, 3), (RALLY, 2)):
                intent = build_intent(data, t, n)
                if intent.plan_result is None:
                    self.proto.set_plan(t, intent.items)
                    self.model.store(t, tuple(intent.items))

    @rule(src=partners, t=any_type,
          n=st.one_of(st.integers(0, MAX_ITEMS), st.sampled_from([MAX_ITEMS + 1, 1000, 65535])),
          v1=st.booleans(), data=st.data())
    def count(self, src, t, n, v1, data) -> None:
        intent = build_intent(data, t, n) if t in TYPES and n <= MAX_ITEMS else None
        self.send(src, mavlink.MAVLink_mission_count_message(1, 1, n, t), intent, v1=v1 and t == 0)

    def _intent(self, src: tuple[int, int]) -> Intent:
        up = self.model.upload
        if up is not None and up.partner == src and up.intent is not None:
            return up.intent
        return Intent(MISSION, [mission_item(s, s) for s in range(3)])

    @rule(src=partners, how=st.sampled_from(
        ["good"] * 6 + ["mutant"] * 2 + ["stale", "ahead", "far", "float", "garbage", "other type"]),
        data=st.data())
    def item(self, src, how, data) -> None:
        self._send_item(src, how, data)

    def _send_item(self, src: tuple[int, int], how: str, data: st.DataObject) -> None:
        up = self.model.upload
        intent = self._intent(src)
        t = intent.mission_type
        expected = up.expected if up is not None and up.partner == src else data.draw(st.integers(0, 4))
        seq = expected
        content: Any = None
        if how == "stale":
            seq = data.draw(st.integers(0, max(0, expected - 1)))
        elif how == "ahead":
            seq = expected + data.draw(st.integers(1, 3))
        elif how == "far":
            seq = data.draw(st.integers(0, 65535))
        base = intent.items[seq] if seq < len(intent.items) else mission_item(seq, 1)
        it = replace(base, seq=seq)
        if how == "mutant":
            it, content, name = mutated(t, seq, data.draw(st.integers(0, 1000)))
            STATS[f"mutation: {name}"] += 1
        elif how == "other type":
            it = replace(it, mission_type=data.draw(st.sampled_from([m for m in (0, 1, 2, 9) if m != t])))
        elif how == "garbage":
            content = "garbage"
            f32s = st.floats(width=32, allow_nan=True, allow_infinity=True)
            it = MissionItem(seq, data.draw(st.sampled_from([0, 1, 2, 3, 5, 6, 10, 11, 200])),
                             data.draw(st.sampled_from([16, 19, 20, 21, 22, 112, 178, 5001, 5002,
                                                        5003, 5004, 5100, 0, 400, 65535])),
                             data.draw(st.integers(0, 255)), data.draw(st.integers(0, 255)),
                             *[data.draw(f32s) for _ in range(4)],
                             data.draw(st.integers(-(2**31), 2**31 - 1)),
                             data.draw(st.integers(-(2**31), 2**31 - 1)), data.draw(f32s), t)
        if content is None and up is not None and up.partner == src and up.intent is None:
            content = "garbage"  # an upload of unknown intent (a replayed COUNT, say): the validator judges
        if how in ("float", "garbage") and data.draw(st.booleans()):
            glob = it.frame in (0, 3, 5, 6, 10, 11)
            msg = mavlink.MAVLink_mission_item_message(
                1, 1, it.seq, it.frame, it.command, it.current, it.autocontinue, it.param1,
                it.param2, it.param3, it.param4, it.x * 1e-7 if glob else float(it.x),
                it.y * 1e-7 if glob else float(it.y), it.z, it.mission_type)
            if how == "float":
                content = "garbage"  # degrees rounded through float32: let the validator judge
        else:
            msg = item_msg(it)
        self.send(src, msg, content, v1=data.draw(st.integers(0, 9)) == 0 and it.mission_type == 0)

    @rule(src=st.sampled_from([A, B]), t=st.sampled_from(TYPES), n=st.integers(1, MAX_ITEMS),
          data=st.data())
    def upload_session(self, src, t, n, data) -> None:
        """A whole upload by one client, each step drawn: mostly the requested item, else a
        mutated one, late or early copies, link duplicates, time passing (to the point of a
        timeout), the other clients talking meanwhile, or the client giving up."""
        intent = build_intent(data, t, n)
        self.send(src, mavlink.MAVLink_mission_count_message(1, 1, n, t), intent)
        other = B if src == A else A
        for _ in range(n + 4):
            up = self.model.upload
            if up is None or up.partner != src:
                break
            step = data.draw(st.sampled_from(
                ["good"] * 10 + ["mutant", "stale", "ahead", "garbage", "other type", "dup",
                                 "tick", "timeout", "other count", "other download", "cancel"]))
            STATS[f"session step: {step}"] += 1
            if step in ("good", "mutant", "stale", "ahead", "garbage", "other type"):
                self._send_item(src, step, data)
            elif step == "dup":
                self.network_duplicate(data)
            elif step == "tick":
                self.advance(data.draw(st.sampled_from([0.05, 0.25, 0.3])))
            elif step == "timeout":
                while self.model.upload is not None and self.model.upload.partner == src:
                    self.advance(self.INTERVAL)
            elif step == "other count":
                self.send(other, mavlink.MAVLink_mission_count_message(1, 1, 2, t),
                          build_intent(data, t, 2))
            elif step == "other download":
                self.send(other, mavlink.MAVLink_mission_request_list_message(1, 1, t))
                self.send(other, mavlink.MAVLink_mission_request_int_message(1, 1, 0, t))
            else:
                self.send(src, mavlink.MAVLink_mission_ack_message(1, 1, 15, t))
        if data.draw(st.booleans()) and self.frames:  # the ACK was lost: send the last item again
            self.advance(0.3)
            last = intent.items[-1]
            self.send(src, item_msg(last))

    @rule(src=partners, t=any_type)
    def request_list(self, src, t) -> None:
        self.send(src, mavlink.MAVLink_mission_request_list_message(1, 1, t))

    @rule(src=partners, t=any_type, seq=st.one_of(st.integers(0, MAX_ITEMS + 1), st.just(65535)),
          deprecated=st.booleans())
    def request_item(self, src, t, seq, deprecated) -> None:
        cls = (mavlink.MAVLink_mission_request_message if deprecated
               else mavlink.MAVLink_mission_request_int_message)
        self.send(src, cls(1, 1, seq, t))

    @rule(src=partners, t=any_type, result=st.sampled_from([0, 0, 1, 13, 15, 99]))
    def ack(self, src, t, result) -> None:
        self.send(src, mavlink.MAVLink_mission_ack_message(1, 1, result, t))

    @rule(src=partners, t=st.sampled_from([0, 1, 2, 255, 255, 9]))
    def clear(self, src, t) -> None:
        self.send(src, mavlink.MAVLink_mission_clear_all_message(1, 1, t))

    @rule(src=partners, seq=st.integers(0, MAX_ITEMS + 2))
    def set_current(self, src, seq) -> None:
        self.send(src, mavlink.MAVLink_mission_set_current_message(1, 1, seq))

    @rule(src=partners, write=st.booleans(), t=any_type)
    def partial(self, src, write, t) -> None:
        cls = (mavlink.MAVLink_mission_write_partial_list_message if write
               else mavlink.MAVLink_mission_request_partial_list_message)
        self.send(src, cls(1, 1, 0, 2, t))

    @rule(src=partners, dest=st.sampled_from([(2, 1), (1, 100), (255, 190)]), n=st.integers(0, 3))
    def for_another_vehicle(self, src, dest, n) -> None:
        self.send(src, mavlink.MAVLink_mission_count_message(*dest, n, 0))

    @rule(data=st.data())
    def network_duplicate(self, data) -> None:
        """A frame sent before arrives again, byte for byte (a copy made by the link)."""
        if not self.frames:
            return
        src, buf, content = self.frames[data.draw(st.integers(-min(5, len(self.frames)), -1))]
        STATS["frames replayed"] += 1
        self.deliver(src, buf, content)

    @rule(dt=st.one_of(st.sampled_from([0.0, 0.01, 0.249, 0.25, 0.26, 0.5, 1.01, 1.6, 3.0, 10.0]),
                       st.floats(0.0, 2.0)))
    def advance(self, dt) -> None:
        self.now += dt
        STATS["ticks"] += 1
        self.compare(self.proto.tick(self.now), self.model.tick(self.now), f"tick at {self.now}")

    @rule(src=partners, data=st.data())
    def behave(self, src, data) -> None:
        """A well-behaved client step: answer the server's request if it is ours."""
        up = self.model.upload
        if up is None or up.partner != src or up.intent is None:
            return
        self.send(src, item_msg(up.intent.items[up.expected]))

    @rule(src=partners)
    def restart_client(self, src) -> None:
        """The ground station restarts: its MAVLink sequence numbers start again at 0, so
        it may send frames identical to ones of its previous run."""
        self.wires[src] = Wire(src)
        STATS["client restarts"] += 1

    @rule(mode=st.sampled_from(["accept", "accept", "veto", "crash"]))
    def hook_mode(self, mode) -> None:
        self.model.hook_mode = mode

    # -- invariants
    @invariant()
    def plans_whole_and_as_the_model_says(self) -> None:
        for t in TYPES:
            got, want = self.proto.plan(t), self.model.plans[t]
            assert [item_row(i) for i in got] == [item_row(i) for i in want], f"plan {t}"
            validate_plan(got, t)
            assert self.proto.opaque_id(t) == plan_crc32(got)
        assert self.proto.current_seq == self.model.current_seq
        assert self.proto.upload_in_progress == (self.model.upload is not None)

    @invariant()
    def no_internal_exception(self) -> None:
        assert not self.log.records, self.log.records[0].getMessage()


class LossyLinkMachine(ProtocolMachine):
    """The same with the retries a lossy link needs (20 at 100 ms)."""

    MAX_RETRIES = 20
    INTERVAL = 0.1


FAST = settings(max_examples=700, stateful_step_count=40, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
BIG = settings(max_examples=600, stateful_step_count=80, deadline=None,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

REQUIRED = [
    "ACK ACCEPTED", "ACK ERROR", "ACK UNSUPPORTED", "ACK UNSUPPORTED_FRAME", "ACK NO_SPACE",
    "ACK INVALID", "ACK INVALID_PARAM1", "ACK INVALID_PARAM2", "ACK INVALID_PARAM5_X",
    "ACK INVALID_PARAM7", "ACK INVALID_SEQUENCE", "ACK DENIED", "ACK OPERATION_CANCELLED",
    "network duplicates dropped", "uploads cancelled by the timer", "final ACK repeated",
    "upload of type 0 completed: ACCEPTED", "upload of type 1 completed: ACCEPTED",
    "upload of type 2 completed: ACCEPTED",
]


def run_fuzz(machine: type, config: settings) -> Counter:
    STATS.clear()
    run_state_machine_as_test(machine, settings=config)
    return Counter(STATS)


def report(name: str, stats: Counter) -> None:
    print(f"\n{name}: {stats['messages']} messages and {stats['ticks']} ticks checked")
    for key in sorted(stats):
        if key not in ("messages", "ticks"):
            print(f"  {key}: {stats[key]}")


def scripted_tour(machine: type) -> Counter:
    """What a fixed script reaches on ``machine`` (no randomness): every mutation of the
    catalogues at item 1 of a three-item upload of its type (the middle one: its verdict is the
    item's own, not the whole plan's at the end), a valid plan of each type and its
    last item again (the final ACK repeated), a plan-level refusal, another client's COUNT
    during an upload (ERROR) and that frame again (a network duplicate), the upload left to
    the timer (re-requests, then OPERATION_CANCELLED), too many items (NO_SPACE), an unknown
    mission type (INVALID), a request beyond the plan (INVALID_SEQUENCE) and a vetoed upload
    (DENIED). Each message goes through the same model comparison and invariants as the
    fuzzing, so every REQUIRED outcome is checked whatever the fuzzing's seed reaches."""
    STATS.clear()
    m = machine()

    def check() -> None:
        m.plans_whole_and_as_the_model_says()
        m.no_internal_exception()

    def send(src: tuple[int, int], msg: Any, content: Any = None) -> None:
        m.send(src, msg, content)
        check()

    def count(n: int, t: int) -> Any:
        return mavlink.MAVLink_mission_count_message(1, 1, n, t)

    def upload(src: tuple[int, int], intent: Intent, verdicts: dict[int, R | None] | None = None) -> None:
        send(src, count(len(intent.items), intent.mission_type), intent)
        for it in intent.items:
            if m.model.upload is None:
                break
            send(src, item_msg(it), (verdicts or {}).get(it.seq))

    try:
        firsts = {MISSION: mission_item(0, 0), FENCE: circle(0, 5003), RALLY: rally_item(0)}
        lasts = {MISSION: mission_item(2, 2), FENCE: circle(2, 5004), RALLY: rally_item(2)}
        sizes = {MISSION: len(WAYPOINT_MUTATIONS) + len(SPEED_MUTATIONS), FENCE: len(FENCE_MUTATIONS),
                 RALLY: len(RALLY_MUTATIONS)}
        for t, n in sizes.items():
            for choice in range(n):
                it, result, name = mutated(t, 1, choice)
                STATS[f"mutation: {name}"] += 1
                upload(A, Intent(t, [firsts[t], it, lasts[t]]), {1: result})
        for intent in (Intent(MISSION, [mission_item(s, s) for s in range(4)]),
                       Intent(FENCE, [vertex(s, 5001, 3, s) for s in range(3)] + [circle(3, 5004)]),
                       Intent(RALLY, [rally_item(s) for s in range(2)])):
            upload(B, intent)
            send(B, item_msg(intent.items[-1]))  # the final ACK was lost: the last item again
        upload(A, Intent(FENCE, [vertex(s, 5001, 4, s) for s in range(3)], R.INVALID_PARAM1))
        send(A, count(3, MISSION), Intent(MISSION, [mission_item(s, s) for s in range(3)]))
        send(B, count(2, MISSION))  # busy with A's upload: ERROR
        src, buf, content = m.frames[-1]
        m.deliver(src, buf, content)  # the link delivers B's frame twice
        check()
        for _ in range(m.MAX_RETRIES + 1):  # A never answers: re-requests, then the timer cancels
            m.advance(m.INTERVAL * 1.01)
            check()
        send(A, count(MAX_ITEMS + 1, MISSION))
        send(A, count(1, 7))
        send(A, mavlink.MAVLink_mission_request_int_message(1, 1, 99, MISSION))
        m.model.hook_mode = "veto"
        upload(A, Intent(MISSION, [mission_item(0, 0), mission_item(1, 1)]))
        m.model.hook_mode = "accept"
    finally:
        m.teardown()
    return Counter(STATS)


@pytest.mark.parametrize("machine", [ProtocolMachine, LossyLinkMachine], ids=["spec", "lossy"])
def test_scripted_tour_reaches_every_required_outcome(machine):
    stats = scripted_tour(machine)
    missing = [k for k in REQUIRED if not stats[k]]
    assert not missing, f"the scripted tour never reached: {missing}"
    kinds = len(WAYPOINT_MUTATIONS) + len(SPEED_MUTATIONS) + len(FENCE_MUTATIONS) + len(RALLY_MUTATIONS)
    assert sum(v for k, v in stats.items() if k.startswith("mutation: ")) == kinds


@pytest.mark.slow
def test_fuzz_protocol_spec_timers():
    tour = scripted_tour(ProtocolMachine)
    stats = run_fuzz(ProtocolMachine, FAST)
    report("spec timers (5 retries, 250 ms)", stats)
    # the tour guarantees every required outcome (checked against the model); the fuzzing
    # adds what its seed reaches, in random orders and interleavings
    missing = [k for k in REQUIRED if not (stats[k] or tour[k])]
    assert not missing, f"neither the scripted tour nor the fuzzing reached: {missing}"
    print(f"  reached by the scripted tour only: {[k for k in REQUIRED if not stats[k]]}")
    assert stats["messages"] > 3000


def test_fuzz_protocol_lossy_link_timers():
    stats = run_fuzz(LossyLinkMachine, settings(FAST, max_examples=60))
    report("lossy-link timers (20 retries, 100 ms)", stats)
    assert stats["ACK ACCEPTED"] and stats["network duplicates dropped"]


@pytest.mark.slow
def test_fuzz_protocol_big():
    stats = run_fuzz(ProtocolMachine, BIG)
    report("big run, fresh randomness", stats)
    missing = [k for k in REQUIRED if not stats[k]]
    assert not missing, f"the fuzzing never reached: {missing}"


# --------------------------------------------------------------------------- targeted cases


def _wire_msgs(wire: Wire, msgs: list) -> list:
    return [wire.parse(wire.frame(m)) for m in msgs]


def test_a_burst_of_stale_copies_does_not_cancel_a_live_upload():
    """Before the fix every item older than the previous one consumed a retry (and was
    answered with a request): five late copies made the next tick cancel an upload whose
    client was answering."""
    proto, wire = MissionProtocol(), Wire(A)
    plan = [mission_item(s, s) for s in range(3)]
    count, first, second = _wire_msgs(wire, [mavlink.MAVLink_mission_count_message(1, 1, 3, 0),
                                             item_msg(plan[0]), item_msg(plan[1])])
    assert [describe(m) for m in proto.handle(count, 0.0)] == [("REQ", A, 0, 0)]
    assert [describe(m) for m in proto.handle(first, 0.01)] == [("REQ", A, 1, 0)]
    assert [describe(m) for m in proto.handle(second, 0.02)] == [("REQ", A, 2, 0)]
    for k in range(8):  # late copies of item 0 (new sequence numbers: not link duplicates)
        late = _wire_msgs(wire, [item_msg(plan[0])])[0]
        assert proto.handle(late, 0.03 + 0.001 * k) == []
    assert [describe(m) for m in proto.tick(0.28)] == [("REQ", A, 2, 0)]  # a retry, no cancel
    assert proto.upload_in_progress
    done = _wire_msgs(wire, [item_msg(plan[2])])[0]
    assert [describe(m)[2] for m in proto.handle(done, 0.3)] == [R.ACCEPTED]


def test_items_beyond_the_awaited_one_are_re_requested_but_do_not_extend_a_dead_upload():
    proto, wire = MissionProtocol(), Wire(A)
    proto.handle(_wire_msgs(wire, [mavlink.MAVLink_mission_count_message(1, 1, 3, 0)])[0], 0.0)
    t, cancelled = 0.0, None
    while t < 3.0 and cancelled is None:
        t = round(t + 0.05, 2)
        ahead = _wire_msgs(wire, [item_msg(mission_item(2, 1))])[0]
        assert [describe(m) for m in proto.handle(ahead, t)] == [("REQ", A, 0, 0)]
        for m in proto.tick(t):
            if m.get_type() == "MISSION_ACK":
                cancelled = t
    # the client never sent item 0: cancelled after the usual 5 retries, wrong items or not
    assert cancelled == pytest.approx(1.5, abs=0.06)


def test_network_duplicates_are_dropped_and_retransmissions_answered():
    proto, wire = MissionProtocol(), Wire(A)
    plan = [mission_item(0, 0), mission_item(1, 1)]
    proto.set_plan(MISSION, plan)
    req_list = wire.frame(mavlink.MAVLink_mission_request_list_message(1, 1, 0))
    assert [describe(m)[0] for m in proto.handle(wire.parse(req_list), 0.0)] == ["COUNT"]
    proto.handle(wire.parse(wire.frame(mavlink.MAVLink_mission_request_int_message(1, 1, 0, 0))), 0.01)
    # the link delivers the REQUEST_LIST again: a second COUNT would restart MAVSDK's download
    # in the middle (MAVSDK 4.1 then returns item 0 twice)
    assert proto.handle(wire.parse(req_list), 0.02) == []
    # the client itself asking again (new sequence number) is answered
    again = wire.frame(mavlink.MAVLink_mission_request_list_message(1, 1, 0))
    assert [describe(m)[0] for m in proto.handle(wire.parse(again), 0.5)] == ["COUNT"]
    # long after, the same bytes are a new message again
    assert [describe(m)[0] for m in proto.handle(wire.parse(req_list), 0.02 + 1.5)] == ["COUNT"]


def test_a_restarted_client_repeating_its_frames_is_not_taken_for_a_duplicate():
    proto = MissionProtocol()
    plan = [mission_item(0, 0)]
    first = Wire(A)
    frames = [first.frame(mavlink.MAVLink_mission_count_message(1, 1, 1, 0)), first.frame(item_msg(plan[0]))]
    assert [describe(m)[0] for m in proto.handle(first.parse(frames[0]), 0.0)] == ["REQ"]
    assert [describe(m)[2] for m in proto.handle(first.parse(frames[1]), 0.01)] == [R.ACCEPTED]
    for k in range(RECENT_FRAMES_PER_SENDER):  # the client goes on (downloads the plan)
        proto.handle(first.parse(first.frame(mavlink.MAVLink_mission_request_list_message(1, 1, 0))),
                     0.02 + 0.01 * k)
    again = Wire(A)  # restarted: sequence numbers from 0 again, the same first frame
    assert again.frame(mavlink.MAVLink_mission_count_message(1, 1, 1, 0)) == frames[0]
    assert [describe(m)[0] for m in proto.handle(again.parse(frames[0]), 0.2)] == ["REQ"]
    # restarted right after its last frame, with nothing in between: a copy only within
    # the duplicate window (a restart takes longer than that)
    proto2, third = MissionProtocol(), Wire(B)
    buf = third.frame(mavlink.MAVLink_mission_count_message(1, 1, 1, 0))
    assert [describe(m)[0] for m in proto2.handle(third.parse(buf), 0.0)] == ["REQ"]
    assert proto2.handle(third.parse(buf), DUPLICATE_WINDOW_S / 2) == []
    assert [describe(m)[0] for m in proto2.handle(third.parse(buf), DUPLICATE_WINDOW_S + 0.05)] == ["REQ"]


def test_duplicated_last_item_gets_one_final_ack_and_a_retransmission_gets_it_again():
    proto, wire = MissionProtocol(), Wire(A)
    plan = [mission_item(0, 0), mission_item(1, 1)]
    proto.handle(wire.parse(wire.frame(mavlink.MAVLink_mission_count_message(1, 1, 2, 0))), 0.0)
    proto.handle(wire.parse(wire.frame(item_msg(plan[0]))), 0.0)
    last = wire.frame(item_msg(plan[1]))
    first = [describe(m) for m in proto.handle(wire.parse(last), 0.01)]
    assert first == [("ACK", A, R.ACCEPTED, 0, plan_crc32(plan))]
    assert proto.handle(wire.parse(last), 0.02) == []  # the link's copy
    resent = wire.frame(item_msg(plan[1]))
    assert [describe(m) for m in proto.handle(wire.parse(resent), 0.6)] == first


def test_retry_settings_are_validated_and_used():
    with pytest.raises(ValueError, match="max_retries"):
        MissionProtocol(max_retries=-1)
    with pytest.raises(ValueError, match="retry_interval_s"):
        MissionProtocol(retry_interval_s=0.0)
    with pytest.raises(ValueError, match="retry_interval_s"):
        MissionProtocol(retry_interval_s=float("nan"))
    proto, wire = MissionProtocol(max_retries=20, retry_interval_s=0.25), Wire(A)
    assert proto.upload_timeout_s == pytest.approx(5.25)
    proto.handle(wire.parse(wire.frame(mavlink.MAVLink_mission_count_message(1, 1, 2, 0))), 0.0)
    requests, t = 0, 0.0
    while proto.upload_in_progress and t < 10:
        t = round(t + 0.01, 2)
        requests += sum(m.get_type() == "MISSION_REQUEST_INT" for m in proto.tick(t))
    assert requests == 20 and t == pytest.approx(5.25, abs=0.011)


def test_retries_for_loss():
    from mission_server.mavlink.protocol import LOSSY_LINK_RETRIES, MAX_RETRIES, retries_for_loss

    assert retries_for_loss(0.0) == 0
    assert retries_for_loss(0.2, items=100, failure=0.2) == MAX_RETRIES  # the spec's 5 at 20 %
    need = retries_for_loss(0.2)
    assert need == 13 and need <= LOSSY_LINK_RETRIES
    q = 1 - 0.8 ** 2
    assert 1 - (1 - q ** (need + 1)) ** 100 <= 1e-4 < 1 - (1 - q ** need) ** 100
    with pytest.raises(ValueError, match="loss_each_way"):
        retries_for_loss(1.0)


def test_set_plan_refuses_what_the_wire_cannot_carry():
    proto = MissionProtocol()
    ok = mission_item(0, 0)
    for changes, result in ((dict(param1=1e39), R.INVALID_PARAM1), (dict(z=-1e39), R.INVALID_PARAM7),
                            (dict(seq=70000), R.INVALID_SEQUENCE), (dict(frame=300), R.UNSUPPORTED_FRAME),
                            (dict(command=70000), R.UNSUPPORTED), (dict(current=256), R.INVALID),
                            (dict(param2="2"), R.INVALID_PARAM2)):
        with pytest.raises(ItemError) as err:
            proto.set_plan(MISSION, [replace(ok, **changes)])
        assert err.value.result == result, changes
    rtl = MissionItem(0, 2, 20, 1, 1, 0.0, 0.0, 0.0, 0.0, 2**40, 0, 0.0, MISSION)
    with pytest.raises(ItemError) as err:
        proto.set_plan(MISSION, [rtl])
    assert err.value.result == R.INVALID_PARAM5_X and "x = 1099511627776" in str(err.value)
    assert proto.plan(MISSION) == ()
