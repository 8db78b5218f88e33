"""Helpers for the signing tests (on top of tests/loopback.py): a pymavlink ground station
that signs, a raw frame sender for forgeries and replays, a pymavlink peer standing in for the
vehicle that records what reaches it, and mission upload / download on a recording Gcs.

Every wait is bounded; every class has ``close()``.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from mission_server.missions.items import MissionItem  # noqa: E402
from tests.loopback import Gcs  # noqa: E402

mavlink = mavutil.mavlink

MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_PX4 = 12


class SignedGcs(Gcs):
    """:class:`tests.loopback.Gcs` (ids 250/190) signing everything it sends with ``key``;
    it accepts only correctly signed messages (plus unsigned ones when ``accept_unsigned``).
    :meth:`send` returns the frame as sent (to replay it)."""

    def __init__(self, port: int, key: bytes, accept_unsigned: bool = False,
                 link_id: int | None = None) -> None:
        super().__init__(port)
        self._send_lock = threading.Lock()
        self.conn.setup_signing(key, sign_outgoing=True, link_id=link_id,
                                allow_unsigned_callback=(lambda mav, msg_id: True) if accept_unsigned else None)
        plain_send = self.conn.mav.send

        def locked_send(msg: Any, force_mavlink1: bool = False) -> None:
            with self._send_lock:  # the recording thread sends heartbeats meanwhile
                plain_send(msg, force_mavlink1=force_mavlink1)

        self.conn.mav.send = locked_send

    def send(self, msg: Any) -> bytes:
        with self._send_lock:
            buf = bytes(msg.pack(self.conn.mav))
            self.conn.mav.seq = (self.conn.mav.seq + 1) % 256
            self.conn.write(buf)
        return buf


class RawSender:
    """A UDP socket that sends ready-made frames to the server, or messages packed as
    ``source`` (signed with ``key`` when given, with link id ``link_id``)."""

    def __init__(self, port: int, source: tuple[int, int] = (250, 190), key: bytes | None = None,
                 link_id: int = 7) -> None:
        self.addr = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.mav = mavlink.MAVLink(None, srcSystem=source[0], srcComponent=source[1])
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)

    def pack(self, msg: Any) -> bytes:
        buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def send(self, msg: Any) -> bytes:
        buf = self.pack(msg)
        self.sock.sendto(buf, self.addr)
        return buf

    def send_raw(self, buf: bytes) -> None:
        self.sock.sendto(bytes(buf), self.addr)

    def wait_for(self, pred: Callable[[Any], bool], timeout: float) -> Any:
        """The first message the server sends back to this socket matching ``pred``."""
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.sock.settimeout(max(0.01, min(0.2, deadline - time.monotonic())))
            try:
                data = self.sock.recv(65535)
            except (TimeoutError, BlockingIOError):
                continue
            for m in parser.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA" and pred(m):
                    return m
        return None

    def close(self) -> None:
        self.sock.close()


class VehiclePeer:
    """A pymavlink peer listening on ``udpin:127.0.0.1:port`` as the vehicle's autopilot
    (system 1, component 1): HEARTBEAT at 2 Hz and ATTITUDE at 5 Hz once the server has
    talked to it; keeps every message it receives."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1,
                                               source_component=1)
        self.msgs: list[Any] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        t0 = time.monotonic()
        last_hb = last_att = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self.conn.clients:
                if now - last_hb > 0.5:
                    self.conn.mav.heartbeat_send(MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, 0, 0, 4)
                    last_hb = now
                if now - last_att > 0.2:
                    self.conn.mav.attitude_send(int((now - t0) * 1000), 0.0, 0.0, 0.1, 0.0, 0.0, 0.0)
                    last_att = now
            m = self.conn.recv_msg()
            if m is None:
                self.conn.select(0.01)
            elif m.get_type() != "BAD_DATA":
                self.msgs.append(m)

    def got(self, kind: str, pred: Callable[[Any], bool] = lambda m: True) -> list[Any]:
        return [m for m in list(self.msgs) if m.get_type() == kind and pred(m)]

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        self.conn.close()


def wait_after(gcs: Gcs, start: int, pred: Callable[[Any], bool], timeout: float) -> Any:
    """The first message of ``gcs.msgs[start:]`` matching ``pred`` within ``timeout`` s."""
    deadline = time.monotonic() + timeout
    i = start
    while time.monotonic() < deadline:
        msgs = gcs.msgs
        while i < len(msgs):
            if pred(msgs[i]):
                return msgs[i]
            i += 1
        time.sleep(0.01)
    return None


def _item_msg(it: MissionItem, mission_type: int) -> Any:
    return mavlink.MAVLink_mission_item_int_message(
        1, 1, it.seq, it.frame, it.command, it.current, it.autocontinue, it.param1, it.param2,
        it.param3, it.param4, int(it.x), int(it.y), float(it.z), mission_type)


def upload(gcs: Gcs, send: Callable[[Any], Any], items: Sequence[MissionItem], mission_type: int = 0,
           timeout: float = 15.0, ignored_after: float = 4.0) -> int | None:
    """Upload ``items`` through ``send`` (e.g. ``SignedGcs.send`` or ``gcs.conn.mav.send``)
    watching the replies recorded by ``gcs``: the MISSION_ACK result, or None when no
    MISSION_REQUEST came within ``ignored_after`` s (the server ignored the upload) or no
    ACK within ``timeout`` s."""
    start = len(gcs.msgs)
    t0 = time.monotonic()
    send(mavlink.MAVLink_mission_count_message(1, 1, len(items), mission_type))
    requested = False
    i = start
    while time.monotonic() - t0 < timeout:
        msgs = gcs.msgs
        while i < len(msgs):
            m = msgs[i]
            i += 1
            kind = m.get_type()
            if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and m.mission_type == mission_type:
                requested = True
                if 0 <= m.seq < len(items):
                    send(_item_msg(items[m.seq], mission_type))
            elif kind == "MISSION_ACK" and m.mission_type == mission_type:
                return int(m.type)
        if not requested and time.monotonic() - t0 > ignored_after:
            return None
        time.sleep(0.01)
    return None


def download(gcs: Gcs, send: Callable[[Any], Any], mission_type: int = 0,
             timeout: float = 15.0) -> list[Any] | None:
    """Download a plan: the MISSION_ITEM_INT messages in order, or None on timeout."""
    start = len(gcs.msgs)
    send(mavlink.MAVLink_mission_request_list_message(1, 1, mission_type))
    count = wait_after(gcs, start, lambda m: m.get_type() == "MISSION_COUNT"
                       and m.mission_type == mission_type, timeout)
    if count is None:
        return None
    items: list[Any] = []
    for seq in range(count.count):
        at = len(gcs.msgs)
        send(mavlink.MAVLink_mission_request_int_message(1, 1, seq, mission_type))
        item = wait_after(gcs, at, lambda m, s=seq: m.get_type() == "MISSION_ITEM_INT"
                          and m.seq == s and m.mission_type == mission_type, timeout)
        if item is None:
            return None
        items.append(item)
    send(mavlink.MAVLink_mission_ack_message(1, 1, 0, mission_type))
    return items
