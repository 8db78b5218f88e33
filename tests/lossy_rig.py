"""Helpers of the lossy-link tests (``tests/test_lossy_links.py``).

* :class:`LossyRig`: the stub vehicle and a :class:`~mission_server.mavlink.server.MissionServer` on
  127.0.0.1, the server's ground-station port behind a
  :class:`~sitl_stubs.lossy_proxy.LossyProxy`, and a :class:`PlanWatch` that records every
  plan the server installs and samples the stored plans while transfers run.
* :class:`RetryingGcs`: a pymavlink ground station that retries the way QGroundControl
  does (MISSION_COUNT and MISSION_REQUEST_LIST re-sent until the vehicle answers,
  MISSION_REQUEST_INT re-sent until the item comes, the last item re-sent until the final
  MISSION_ACK comes), with more retries than QGC's 5 (see :meth:`RetryingGcs.__init__`).
* :class:`MavsdkGcs`: the ``mavsdk`` package (MissionRaw) through the proxy, with the
  C++ library's ``set_timeout_s`` reachable (the Python binding does not wrap it).
* Plan builders whose float fields are exact in float32, so what the server stores can be
  compared for equality with what was sent.

Everything is bounded in time; :meth:`LossyRig.close` stops every thread and socket.
"""

from __future__ import annotations

import ctypes
import math
import os
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from mission_server.mavlink.links import extension_fields, mavlink  # noqa: E402
from mission_server.mavlink.server import MissionServer  # noqa: E402
from mission_server.mavlink.server_config import ServerConfig  # noqa: E402
from mission_server.missions.items import MissionItem, MissionResult, plan_crc32  # noqa: E402
from sitl_stubs.lossy_proxy import Faults, LossyProxy  # noqa: E402
from tests.loopback import HOME, deg, on_free_ports  # noqa: E402

NAN = float("nan")
MISSION, FENCE, RALLY = 0, 1, 2


# --------------------------------------------------------------------------- plans


def plan_key(items: Iterable[Any]) -> tuple:
    """Comparable form of a plan (MissionItem or mavsdk RawItem), NaN equal to NaN.
    ``current`` is left out: a download marks the vehicle's current item instead."""
    out = []
    for it in items:
        row = []
        for name in ("seq", "frame", "command", "autocontinue", "param1", "param2", "param3",
                     "param4", "x", "y", "z", "mission_type"):
            v = getattr(it, name)
            row.append("nan" if isinstance(v, float) and math.isnan(v) else v)
        out.append(tuple(row))
    return tuple(out)


def mission_plan(n: int = 100, variant: int = 0) -> list[MissionItem]:
    """``n`` items: takeoff, waypoints (some with a yaw, some NaN), a speed change and a
    loiter in the middle, RTL at the end. ``variant`` shifts positions and altitudes so
    two variants differ in every positional item. All floats are exact in float32."""
    if n < 4:
        raise ValueError("a test mission needs at least 4 items")
    items = []
    for seq in range(n):
        east, north = 4.0 * (seq % 10) + variant, 3.0 * (seq // 10) + 0.5 * variant
        x, y = deg(east, north)
        z = 10.0 + 0.25 * (seq % 8) + variant
        if seq == 0:
            it = MissionItem(seq, 6, 22, 1, 1, 0.0, 0.0, 0.0, NAN, x, y, z, MISSION)
        elif seq == n - 1:
            it = MissionItem(seq, 2, 20, 0, 1, 0.0, 0.0, 0.0, 0.0, 0, 0, 0.0, MISSION)
        elif seq == n // 3:
            it = MissionItem(seq, 2, 178, 0, 1, 1.0, 2.5 + variant, -1.0, 0.0, 0, 0, 0.0, MISSION)
        elif seq == n // 2:
            it = MissionItem(seq, 6, 19, 0, 1, 2.0, 0.0, 1.5, NAN, x, y, z, MISSION)
        else:
            yaw = NAN if seq % 3 else float(seq % 360)
            it = MissionItem(seq, 6, 16, 0, 1, 0.5 * (seq % 3), 1.0 + 0.5 * (seq % 2), 0.0, yaw,
                             x, y, z, MISSION)
        items.append(it)
    return items


def fence_plan(variant: int = 0) -> list[MissionItem]:
    """An 8-vertex inclusion polygon, a 4-vertex exclusion polygon, an inclusion circle and
    two exclusion circles (15 items)."""
    items: list[MissionItem] = []

    def add(cmd: int, p1: float, east: float, north: float) -> None:
        x, y = deg(east + variant, north)
        items.append(MissionItem(len(items), 5, cmd, int(not items), 0, p1, 0.0, 0.0, 0.0, x, y,
                                 0.0, FENCE))

    for k in range(8):
        a = 2 * math.pi * k / 8
        add(5001, 8.0, round(60 * math.cos(a)), round(60 * math.sin(a)))
    for east, north in ((10, 10), (20, 10), (20, 20), (10, 20)):
        add(5002, 4.0, east, north)
    add(5003, 80.0, 0, 0)
    add(5004, 5.0, -20, 0)
    add(5004, 7.5, 0, -25)
    return items


def rally_plan(n: int = 8, variant: int = 0) -> list[MissionItem]:
    items = []
    for seq in range(n):
        x, y = deg(-10.0 + 3 * seq + variant, 5.0 * (seq % 3))
        items.append(MissionItem(seq, 6, 5100, int(seq == 0), 0, 0.0, 0.0, 0.0, 0.0, x, y,
                                 15.0 + seq, RALLY))
    return items


def to_raw(items: Sequence[MissionItem]) -> list:
    """The same plan as ``mavsdk.plugins.mission_raw.MissionItem`` objects."""
    from mavsdk.plugins.mission_raw import MissionItem as RawItem

    return [RawItem(i.seq, i.frame, i.command, i.current, i.autocontinue, i.param1, i.param2,
                    i.param3, i.param4, i.x, i.y, i.z, i.mission_type) for i in items]


# --------------------------------------------------------------------------- plan watch


class PlanWatch:
    """Checks that the server only ever holds whole plans.

    ``allow(mission_type, items)`` registers a plan a client may upload (the initial plans
    are allowed from the start). Every plan the server installs (its ``on_plan_changed``
    hook) and every sample of the stored plans taken every ``period`` s must be exactly
    one allowed plan of that type; :attr:`violations` lists the others.
    """

    def __init__(self, server: MissionServer, period: float = 0.01) -> None:
        self.server = server
        self.period = period
        self._allowed: dict[int, set[tuple]] = {t: {()} for t in (MISSION, FENCE, RALLY)}
        self.installed: list[tuple[int, int]] = []
        self.violations: list[str] = []
        self.samples = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="plan-watch", daemon=True)

    def start(self) -> PlanWatch:
        for t in (MISSION, FENCE, RALLY):
            self.allow(t, self.server.plan(t))
        self._thread.start()
        return self

    def allow(self, mission_type: int, items: Iterable[Any]) -> None:
        with self._lock:
            self._allowed[int(mission_type)].add(plan_key(items))

    def hook(self, mission_type: int, items: Sequence[MissionItem]) -> None:
        """The server's ``on_plan_changed``: called with the complete new plan."""
        self._check(int(mission_type), items, "installed")
        with self._lock:
            self.installed.append((int(mission_type), len(items)))

    def _check(self, mission_type: int, items: Sequence[Any], what: str) -> None:
        key = plan_key(items)
        with self._lock:
            if key not in self._allowed[mission_type]:
                self.violations.append(f"{what} plan of type {mission_type} with {len(items)} "
                                       f"items is none of the {len(self._allowed[mission_type])} "
                                       f"allowed plans")

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            for t in (MISSION, FENCE, RALLY):
                self._check(t, self.server.plan(t), "stored")
            self.samples += 1

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2)


# --------------------------------------------------------------------------- rig


class LossyRig:
    """Stub vehicle + mission server, the server's GCS port behind a lossy proxy.

    ``faults`` go to both directions (``to_target`` / ``to_client`` override one);
    ``max_retries`` / ``retry_interval_s`` set the server's upload re-requests (ServerConfig
    has no keys for them yet, so they are set on ``server.protocol``).
    """

    def __init__(self, faults: Faults, seed: int | str = 0, *, to_target: Faults | None = None,
                 to_client: Faults | None = None, max_retries: int = 20,
                 retry_interval_s: float = 0.25, selector: Callable[[bytes], bool] | None = None,
                 ) -> None:
        from sitl_stubs import StubVehicle

        def start(vp: int, gp: int) -> tuple[StubVehicle, MissionServer, PlanWatch, int]:
            vehicle = StubVehicle("quadrotor", f"udpin:127.0.0.1:{vp}", HOME, 1.0, physics_rate=20.0).start()
            try:
                server = MissionServer(ServerConfig(vehicle=f"udpout:127.0.0.1:{vp}", gcs=f"udpin:127.0.0.1:{gp}"))
                server.protocol.max_retries = max_retries
                server.protocol.retry_interval_s = retry_interval_s
                watch = PlanWatch(server)
                server.on_plan_changed = watch.hook
                server.start()
            except BaseException:
                vehicle.stop()
                raise
            return vehicle, server, watch, gp

        self.server: MissionServer | None = None
        self.proxy: LossyProxy | None = None
        self.watch: PlanWatch | None = None
        self.vehicle, self.server, self.watch, gp = on_free_ports(start, 2)
        self.gcs_port = gp
        try:
            if not self.server.vehicle_seen.wait(15):
                raise AssertionError("no heartbeat from the stub vehicle through the server")
            self.watch.start()
            self.proxy = LossyProxy(0, ("127.0.0.1", gp), faults.drop, faults.duplicate,
                                    faults.reorder, faults.delay, seed, jitter=faults.jitter,
                                    to_target=to_target, to_client=to_client,
                                    selector=selector).start()
        except BaseException:
            self.close()
            raise
        self.port = self.proxy.port
        """The port ground stations send to (the proxy)."""

    def stored(self, mission_type: int) -> tuple:
        assert self.server is not None
        return plan_key(self.server.plan(mission_type))

    def close(self) -> None:
        if self.proxy is not None:
            self.proxy.stop()
        if self.watch is not None:
            self.watch.stop()
        if self.server is not None:
            self.server.stop()
        self.vehicle.stop()


# --------------------------------------------------------------------------- pymavlink GCS


class TransferFailed(RuntimeError):
    """A transfer of :class:`RetryingGcs` gave up (the message says at which step)."""


@dataclass
class TransferLog:
    """What one transfer cost: frames sent (first tries and retransmissions)."""

    sent: int = 0
    retransmitted: int = 0
    seconds: float = 0.0
    notes: list[str] = field(default_factory=list)


class RetryingGcs:
    """A ground station on ``udpout:127.0.0.1:PORT`` that retries like QGroundControl.

    ``timeout``: seconds without an answer before a retransmission (QGC: 1.5 s on radio
    links; loopback tests use less). ``retries``: retransmissions of one message before
    giving up. QGC uses 5; at 20 % loss each way a download request then fails with
    0.36^6 = 0.2 % per item, one 100-item download in five, so the default is 12
    (0.36^13 = 2e-6 per item).
    """

    def __init__(self, port: int, sysid: int = 250, compid: int = 190, *, timeout: float = 0.3,
                 retries: int = 12, target: tuple[int, int] = (1, 1)) -> None:
        self.sysid, self.compid = sysid, compid
        self.timeout, self.retries = timeout, retries
        self.target = target
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid,
                                               source_component=compid)
        self._next_hb = 0.0
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:  # the proxy and the server learn our address
            self._heartbeat(force=True)
            if self._recv(time.monotonic() + 0.3, lambda m: m.get_type() == "HEARTBEAT"):
                return
        self.conn.close()
        raise AssertionError("no heartbeat relayed back through the proxy and the server")

    # -- plumbing -----------------------------------------------------------
    def _heartbeat(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now >= self._next_hb:
            self.conn.mav.heartbeat_send(6, 8, 0, 0, 4)
            self._next_hb = now + 1.0

    def _send(self, msg: Any, log: TransferLog, retransmission: bool = False) -> None:
        self.conn.mav.send(msg)
        log.sent += 1
        log.retransmitted += int(retransmission)

    def _for_us(self, m: Any) -> bool:
        ts = getattr(m, "target_system", None)
        return ts is None or ts in (0, self.sysid)

    def _recv(self, deadline: float, accept: Callable[[Any], bool]) -> Any:
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self._heartbeat()
            m = self.conn.recv_match(blocking=True, timeout=min(0.05, left))
            if m is None or m.get_type() == "BAD_DATA" or not self._for_us(m):
                continue
            if accept(m):
                return m

    def discard(self, seconds: float, frames: int = 0, limit: float = 10.0) -> int:
        """Read and drop what comes in for ``seconds`` and until ``frames`` frames came (at most
        ``limit`` s): a late copy of an earlier answer is then not read as one to the next
        transfer. Returns how many frames were dropped."""
        t0 = time.monotonic()
        got = 0

        def drop(m: Any) -> bool:
            nonlocal got
            got += 1
            return False

        while True:
            now = time.monotonic()
            if (now - t0 >= seconds and got >= frames) or now - t0 >= limit:
                return got
            self._recv(min(now + 0.05, t0 + limit), drop)

    # -- transfers ----------------------------------------------------------
    def _item_msg(self, it: MissionItem) -> Any:
        return mavlink.MAVLink_mission_item_int_message(
            *self.target, it.seq, it.frame, it.command, it.current, it.autocontinue, it.param1,
            it.param2, it.param3, it.param4, it.x, it.y, it.z, it.mission_type)

    def upload(self, items: Sequence[MissionItem], mission_type: int = MISSION,
               deadline_s: float = 120.0) -> tuple[MissionResult, int, TransferLog]:
        """Upload ``items``; returns (result of the final MISSION_ACK, its opaque_id, log).
        Raises :class:`TransferFailed` when the vehicle stops answering."""
        log = TransferLog()
        t0 = time.monotonic()
        n = len(items)
        last = mavlink.MAVLink_mission_count_message(*self.target, n, mission_type)
        self._send(last, log)
        sent_last_item = False
        tries = 0
        end = t0 + deadline_s

        def accept(m: Any) -> bool:
            kind = m.get_type()
            if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                return m.mission_type == mission_type
            return kind == "MISSION_ACK" and m.mission_type == mission_type

        while time.monotonic() < end:
            m = self._recv(min(end, time.monotonic() + self.timeout), accept)
            if m is None:
                tries += 1
                if tries > self.retries:
                    raise TransferFailed(f"upload: no answer after {self.retries} retransmissions "
                                         f"of {last.get_type()}")
                self._send(last, log, retransmission=True)
                continue
            tries = 0
            if m.get_type() == "MISSION_ACK":
                result = MissionResult(m.type)
                if result == MissionResult.ACCEPTED and n and not sent_last_item:
                    log.notes.append("ignored an ACCEPTED ack that came before the last item")
                    continue  # a late copy of an earlier transfer's ack
                log.seconds = time.monotonic() - t0
                return result, int(extension_fields(m)["opaque_id"]), log
            if not 0 <= m.seq < n:
                continue
            last = self._item_msg(items[m.seq])
            sent_last_item |= m.seq == n - 1
            self._send(last, log)
        raise TransferFailed(f"upload: no final MISSION_ACK within {deadline_s} s")

    def download(self, mission_type: int = MISSION,
                 deadline_s: float = 120.0) -> tuple[list[MissionItem], int, TransferLog]:
        """Download a plan; returns (items, opaque_id of the MISSION_COUNT, log)."""
        log = TransferLog()
        t0 = time.monotonic()
        end = t0 + deadline_s

        def ask(msg: Any, accept: Callable[[Any], bool], what: str) -> Any:
            for attempt in range(self.retries + 1):
                self._send(msg, log, retransmission=attempt > 0)
                m = self._recv(min(end, time.monotonic() + self.timeout), accept)
                if m is not None:
                    return m
                if time.monotonic() >= end:
                    break
            raise TransferFailed(f"download: no {what} after {self.retries} retransmissions")

        count = ask(mavlink.MAVLink_mission_request_list_message(*self.target, mission_type),
                    lambda m: m.get_type() == "MISSION_COUNT" and m.mission_type == mission_type,
                    "MISSION_COUNT")
        opaque = int(extension_fields(count)["opaque_id"])
        items: list[MissionItem] = []
        for seq in range(count.count):
            m = ask(mavlink.MAVLink_mission_request_int_message(*self.target, seq, mission_type),
                    lambda m, s=seq: (m.get_type() == "MISSION_ITEM_INT" and m.seq == s
                                      and m.mission_type == mission_type)
                    or (m.get_type() == "MISSION_ACK" and m.mission_type == mission_type
                        and m.type != MissionResult.ACCEPTED),
                    f"item {seq}")
            if m.get_type() == "MISSION_ACK":
                raise TransferFailed(f"download: the vehicle refused item {seq}: "
                                     f"{MissionResult(m.type).name}")
            items.append(MissionItem.from_mavlink(m))
        self._send(mavlink.MAVLink_mission_ack_message(*self.target, 0, mission_type), log)
        log.seconds = time.monotonic() - t0
        return items, opaque, log

    def close(self) -> None:
        self.conn.close()


# --------------------------------------------------------------------------- MAVSDK


def run_bounded(fn: Callable[..., Any], *args: Any, timeout: float = 120.0) -> Any:
    """Call a blocking MAVSDK function in a daemon thread; raise TimeoutError after
    ``timeout`` s (the call keeps running in its thread, it cannot be interrupted)."""
    box: dict[str, Any] = {}

    def call() -> None:
        try:
            box["value"] = fn(*args)
        except BaseException as exc:  # handed to the caller
            box["error"] = exc

    t = threading.Thread(target=call, daemon=True)
    t.start()
    t.join(timeout)
    if t.is_alive():
        raise TimeoutError(f"{getattr(fn, '__name__', fn)} did not return within {timeout} s")
    if "error" in box:
        raise box["error"]
    return box.get("value")


class MavsdkGcs:
    """MAVSDK (``mavsdk`` 4.x, the C++ library through ctypes) connected to ``port``."""

    def __init__(self, port: int, discover_timeout: float = 20.0) -> None:
        from mavsdk import ComponentType, Configuration, Mavsdk
        from mavsdk.plugins.mission_raw import MissionRaw

        self.sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            self.sdk.add_any_connection(f"udpout://127.0.0.1:{port}")
            system = self.sdk.first_autopilot(discover_timeout)
            if system is None:
                raise AssertionError("MAVSDK did not discover the vehicle through the proxy")
            self.mission = MissionRaw(system)
        except BaseException:
            self.sdk.destroy()
            raise

    def set_timeout(self, seconds: float) -> None:
        """``Mavsdk::set_timeout_s``: MAVSDK's timeout of every MAVLink transfer step
        (default 0.5 s; its retry count, 5, is fixed)."""
        from mavsdk.cmavsdk_loader import _cmavsdk_lib

        fn = _cmavsdk_lib.mavsdk_set_timeout_s
        fn.argtypes = [ctypes.c_void_p, ctypes.c_double]
        fn.restype = None
        fn(self.sdk._handle, float(seconds))

    def close(self) -> None:
        self.sdk.destroy()


def mavsdk_call(gcs: MavsdkGcs, kind: str, mission_type: int, items: Sequence[Any] = (),
                timeout: float = 120.0) -> Any:
    """``kind`` "upload" or "download" of ``mission_type`` through MissionRaw, bounded."""
    m = gcs.mission
    fn = {("upload", MISSION): m.upload_mission, ("upload", FENCE): m.upload_geofence,
          ("upload", RALLY): m.upload_rally_points, ("download", MISSION): m.download_mission,
          ("download", FENCE): m.download_geofence,
          ("download", RALLY): m.download_rallypoints}[(kind, mission_type)]
    args = (list(items),) if kind == "upload" else ()
    return run_bounded(fn, *args, timeout=timeout)


__all__ = [
    "FENCE", "MISSION", "RALLY", "LossyRig", "MavsdkGcs", "PlanWatch", "RetryingGcs",
    "TransferFailed", "TransferLog", "fence_plan", "mavsdk_call", "mission_plan", "plan_crc32",
    "plan_key", "rally_plan", "run_bounded", "to_raw",
]
