"""Helpers of the resurvey, traffic-in-flight and resume tests (on top of tests/loopback.py
and tests/durability_rig.py): small missions, a ground station that also keeps the wall time
of every message, bounded waits on STATUSTEXT, and the stub vehicle run as a process.

Every wait is bounded; every process and socket started here is stopped by its ``close()``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from mission_server.missions.items import MissionItem  # noqa: E402
from tests.loopback import HOME, Gcs, deg  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NAN = float("nan")


def task_mission(points: Sequence[tuple[float, float]], hold: float = 2.0, radius: float = 0.75
                 ) -> list[MissionItem]:
    """Take-off at home, one NAV_LOITER_TIME task per (east, north) point, RTL."""
    hx, hy = deg(0.0, 0.0)
    items = [MissionItem(0, 6, 22, param4=NAN, x=hx, y=hy, z=1.0)]
    for i, (e, n) in enumerate(points):
        x, y = deg(e, n)
        items.append(MissionItem(i + 1, 6, 19, param1=hold, param3=radius, param4=NAN, x=x, y=y, z=1.0))
    items.append(MissionItem(len(points) + 1, 2, 20))
    return items


def exclusion_square(cx: float, cy: float, half: float) -> list[MissionItem]:
    """An exclusion fence polygon (5002): the square of half side ``half`` around (cx, cy) m."""
    corners = [(cx - half, cy - half), (cx + half, cy - half), (cx + half, cy + half), (cx - half, cy + half)]
    out = []
    for i, (e, n) in enumerate(corners):
        x, y = deg(e, n)
        out.append(MissionItem(i, 5, 5002, param1=4.0, x=x, y=y, mission_type=1))
    return out


class TimedGcs(Gcs):
    """The recording ground station of tests/loopback.py that also keeps, in ``walls``, the
    monotonic wall time each message arrived (``walls[i]`` belongs to ``msgs[i]``)."""

    def __init__(self, port: int) -> None:
        self.walls: list[float] = []
        super().__init__(port)

    def _keep(self, m) -> None:
        self.walls.append(time.monotonic())
        super()._keep(m)


def statustexts(msgs: Sequence[Any], start: int = 0) -> list[tuple[int, str]]:
    """(index of the last chunk, text) of every STATUSTEXT from index ``start`` on, the
    MAVLink 2 chunks (same ``id``, ``chunk_seq`` 0, 1, ...; the last one shorter than 50
    characters) joined as MAVSDK and QGroundControl do."""
    out: list[tuple[int, str]] = []
    pending: dict[int, list[str]] = {}
    for i in range(start, len(msgs)):
        m = msgs[i]
        if m.get_type() != "STATUSTEXT":
            continue
        sid = int(getattr(m, "id", 0) or 0)
        if not sid:
            out.append((i, m.text))
            continue
        parts = pending.setdefault(sid, [])
        parts.append(m.text)
        if len(m.text) < 50:
            out.append((i, "".join(pending.pop(sid))))
    return out


def texts(gcs: Gcs) -> list[str]:
    """Every STATUSTEXT the ground station got, chunks joined."""
    return [t for _, t in statustexts(list(gcs.msgs))]


def wait_text(gcs: Gcs, pred: Callable[[str], bool], timeout: float, start: int = 0) -> tuple[int, str | None]:
    """(index, text) of the first STATUSTEXT (chunks joined) ending at index >= start whose text
    satisfies pred; (-1, None) after ``timeout`` wall seconds."""
    deadline = time.monotonic() + timeout
    while True:
        for i, text in statustexts(list(gcs.msgs), start):
            if pred(text):
                return i, text
        if time.monotonic() >= deadline:
            return -1, None
        time.sleep(0.05)


def probe_heartbeat(port: int, pred: Callable[[Any], bool], timeout: float) -> Any:
    """Ask the vehicle on ``udpin:127.0.0.1:port`` directly, as a ground station of its own
    would (for when no server runs): send HEARTBEAT every 0.25 s and return the first HEARTBEAT
    of system 1 that satisfies ``pred`` (None after ``timeout`` s). The connection is closed
    before returning, so the vehicle answers whoever talks to it next."""
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=249, source_component=190)
    try:
        deadline = time.monotonic() + timeout
        last = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() - last >= 0.25:
                conn.mav.heartbeat_send(6, 8, 0, 0, 4)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
                last = time.monotonic()
            m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.1)
            if m is not None and m.get_srcSystem() == 1 and pred(m):
                return m
        return None
    finally:
        conn.close()


def vehicle_heartbeats(msgs: Sequence[Any]) -> list[tuple[int, Any]]:
    """(index, HEARTBEAT) of the vehicle's autopilot (component 1, not a GCS / ADS-B)."""
    return [(i, m) for i, m in enumerate(msgs) if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
            and m.type not in (6, 27) and m.autopilot != 8]


def px4_main_mode(hb: Any) -> int:
    return (int(hb.custom_mode) >> 16) & 0xFF


def offboard_shown(hb: Any) -> bool:
    """A relayed HEARTBEAT of the vehicle in OFFBOARD: the server shows the ground station
    AUTO.MISSION (main 4, sub 4) while it flies the vehicle in OFFBOARD (PX4 main mode 6), and
    these tests never put the vehicle itself in AUTO.MISSION."""
    cm = int(hb.custom_mode)
    return (cm >> 16) & 0xFF == 6 or cm == (4 << 16 | 4 << 24)


class StubProcess:
    """``python -m sitl_stubs.vehicle`` as a process (not ``python -m sitl_stubs``: importing
    that package's __main__ starts a vehicle), its output in ``log_path``."""

    def __init__(self, port: int, speedup: float, log_path: Path, model: str = "quadrotor") -> None:
        self.log_path = log_path
        self._log = open(log_path, "ab")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        home = ",".join(str(v) for v in HOME)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sitl_stubs.vehicle", "--model", model, "--mavlink", f"udpin:127.0.0.1:{port}",
             "--home", home, "--speedup", str(speedup)],
            cwd=ROOT, env=env, stdout=self._log, stderr=subprocess.STDOUT)

    def output(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def wait_ready(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if "ready on" in self.output():
                return True
            if self.proc.poll() is not None:
                return False
            time.sleep(0.05)
        return False

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._log.close()
