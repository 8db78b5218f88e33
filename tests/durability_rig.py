"""Helpers of the durability and tlog tests (on top of tests/loopback.py): a light pymavlink
"vehicle" that only sends heartbeats, mission upload/download through a recording
:class:`tests.loopback.Gcs`, and ``python -m mission_server serve`` run as a process.

Every wait is bounded; every process and socket started here is stopped by its ``close()``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from mission_server.mavlink.links import extension_fields, mavlink  # noqa: E402
from mission_server.missions.items import MissionItem, MissionResult  # noqa: E402
from tests.loopback import Gcs, deg  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NAN = float("nan")


class HeartbeatVehicle:
    """A pymavlink autopilot (system 1, component 1) on ``udpin:127.0.0.1:port`` that sends
    HEARTBEAT at 4 Hz and records what it receives."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1,
                                               source_component=1)
        self.received: list[Any] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        last = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now - last >= 0.25:
                last = now
                self.conn.mav.heartbeat_send(2, 12, 0, 0, 4)  # quadrotor, PX4, active (once a peer is known)
            m = self.conn.recv_msg()
            if m is None:
                self.conn.select(0.02)
            elif m.get_type() != "BAD_DATA":
                self.received.append(m)

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        self.conn.close()


class SignedGcs(Gcs):
    """The recording :class:`tests.loopback.Gcs`, signing every frame from its first one with
    ``key`` (MAVLink 2 signing; unsigned frames from the server are accepted too)."""

    def __init__(self, port: int, key: bytes, link_id: int = 0) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=250,
                                               source_component=190)
        self.conn.setup_signing(key, sign_outgoing=True, link_id=link_id,
                                allow_unsigned_callback=lambda mav, msg_id: True)
        self.msgs = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()


def wait_new(gcs: Gcs, start: int, pred: Callable[[Any], bool], timeout: float) -> Any:
    """The first message at index >= ``start`` of ``gcs.msgs`` that satisfies ``pred``."""
    deadline = time.monotonic() + timeout
    seen = start
    while True:
        msgs = gcs.msgs
        end = len(msgs)  # read first: a message appended during this pass is checked by the next
        for i in range(seen, end):
            if pred(msgs[i]):
                return msgs[i]
        seen = max(seen, end)
        if time.monotonic() >= deadline:
            return None
        time.sleep(0.01)


def _for_us(gcs: Gcs, m: Any) -> bool:
    return getattr(m, "target_system", 0) in (0, gcs.conn.mav.srcSystem)


def item_message(it: MissionItem, mission_type: int) -> Any:
    return mavlink.MAVLink_mission_item_int_message(
        1, 1, it.seq, it.frame, it.command, it.current, it.autocontinue, it.param1, it.param2,
        it.param3, it.param4, it.x, it.y, it.z, mission_type)


def upload(gcs: Gcs, items: Sequence[MissionItem], mission_type: int = 0,
           timeout: float = 15.0) -> tuple[MissionResult, int]:
    """Upload as a ground station would; returns the final ACK's (result, opaque_id)."""
    start = len(gcs.msgs)
    gcs.conn.mav.send(mavlink.MAVLink_mission_count_message(1, 1, len(items), mission_type))
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = wait_new(gcs, start, lambda m: m.get_type() in ("MISSION_REQUEST_INT", "MISSION_ACK")
                     and _for_us(gcs, m) and m.mission_type == mission_type,
                     deadline - time.monotonic())
        if m is None:
            break
        start = gcs.msgs.index(m, start) + 1
        if m.get_type() == "MISSION_ACK":
            return MissionResult(m.type), extension_fields(m)["opaque_id"]
        gcs.conn.mav.send(item_message(items[m.seq], mission_type))
    raise AssertionError(f"upload of mission_type {mission_type}: no MISSION_ACK within {timeout} s")


def request_count(gcs: Gcs, mission_type: int, timeout: float) -> Any:
    """MISSION_REQUEST_LIST every 0.1 s until a MISSION_COUNT of that type arrives."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        start = len(gcs.msgs)
        gcs.conn.mav.send(mavlink.MAVLink_mission_request_list_message(1, 1, mission_type))
        m = wait_new(gcs, start, lambda m: m.get_type() == "MISSION_COUNT" and _for_us(gcs, m)
                     and m.mission_type == mission_type, min(0.1, max(0.0, deadline - time.monotonic())))
        if m is not None:
            return m
    return None


def download(gcs: Gcs, mission_type: int = 0, timeout: float = 15.0) -> tuple[list[MissionItem], int]:
    """Download as a ground station would; returns (items, opaque_id of MISSION_COUNT)."""
    count = request_count(gcs, mission_type, timeout)
    assert count is not None, f"no MISSION_COUNT for mission_type {mission_type}"
    items = []
    for seq in range(count.count):
        m = None
        for _ in range(5):  # UDP on a loaded machine: retry like a ground station
            start = len(gcs.msgs)
            gcs.conn.mav.send(mavlink.MAVLink_mission_request_int_message(1, 1, seq, mission_type))
            m = wait_new(gcs, start, lambda m: m.get_type() == "MISSION_ITEM_INT" and _for_us(gcs, m)
                         and m.seq == seq and m.mission_type == mission_type, 1.5)
            if m is not None:
                break
        assert m is not None, f"item {seq} of mission_type {mission_type} not sent"
        items.append(MissionItem.from_mavlink(m))
    gcs.conn.mav.send(mavlink.MAVLink_mission_ack_message(1, 1, 0, mission_type))
    return items, extension_fields(count)["opaque_id"]


def same_items(got: Sequence[MissionItem], want: Sequence[MissionItem]) -> bool:
    """Equal field by field (NaN equals NaN; ``current`` is ignored: a download marks the
    current item)."""
    if len(got) != len(want):
        return False
    for a, b in zip(got, want):
        for name in a.__dataclass_fields__:
            if name == "current":
                continue
            x, y = getattr(a, name), getattr(b, name)
            if x != y and not (x != x and y != y):
                return False
    return True


# --------------------------------------------------------------------------- plans


def survey_mission(n: int = 4) -> list[MissionItem]:
    """Take-off, ``n`` waypoints (NaN yaw, hold and acceptance radius), return to launch."""
    hx, hy = deg(0.0, 0.0)
    items = [MissionItem(0, 6, 22, param4=NAN, x=hx, y=hy, z=10.0)]
    for i in range(n):
        x, y = deg(5.0 + 3.0 * i, 2.0 + (i % 2) * 4.0)
        items.append(MissionItem(i + 1, 6, 16, param1=0.5, param2=1.5, param4=NAN, x=x, y=y, z=10.0))
    items.append(MissionItem(n + 1, 2, 20))
    return items


def square_fence(half: float = 40.0) -> list[MissionItem]:
    corners = [(-half, -half), (half, -half), (half, half), (-half, half)]
    out = []
    for i, (e, n) in enumerate(corners):
        x, y = deg(e, n)
        out.append(MissionItem(i, 5, 5001, param1=4.0, x=x, y=y, mission_type=1))
    cx, cy = deg(10.0, 10.0)
    out.append(MissionItem(4, 5, 5004, param1=3.0, x=cx, y=cy, mission_type=1))
    return out


def rally_points() -> list[MissionItem]:
    out = []
    for i, (e, n) in enumerate([(-5.0, 0.0), (0.0, -5.0)]):
        x, y = deg(e, n)
        out.append(MissionItem(i, 6, 5100, x=x, y=y, z=5.0, mission_type=2))
    return out


# --------------------------------------------------------------------------- the server process


class ServeProcess:
    """``python -m mission_server serve ...`` with its output in ``log_path``."""

    def __init__(self, args: Sequence[str], log_path: Path) -> None:
        self.log_path = log_path
        self._log = open(log_path, "ab")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.started = time.monotonic()
        self.proc = subprocess.Popen([sys.executable, "-m", "mission_server", "serve", *args],
                                     cwd=ROOT, env=env, stdout=self._log, stderr=subprocess.STDOUT)

    def output(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def kill(self) -> None:
        """SIGKILL: no clean-up of any kind runs in the server."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def interrupt(self, timeout: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        return self.proc.wait(timeout)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        self._log.close()
