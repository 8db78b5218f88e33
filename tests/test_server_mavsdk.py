"""The mission server between a vehicle and real ground stations on 127.0.0.1.

The ground station is the real ``mavsdk`` package (MissionRaw over the C++ library) and
pymavlink clients for the misbehaving cases. The vehicle is ``python -m sitl_stubs.vehicle``
when that module exists, else a minimal pymavlink peer in a thread (the relay checks always
use the peer, since they look at what reaches the vehicle). Every wait is bounded.
"""

from __future__ import annotations

import concurrent.futures
import importlib.util
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from mission_server.mavlink.links import extension_fields, mavlink  # noqa: E402
from mission_server.mavlink.server import MissionServer  # noqa: E402
from mission_server.mavlink.server_config import ServerConfig  # noqa: E402
from mission_server.missions.items import MissionItem as Item  # noqa: E402
from mission_server.missions.items import MissionResult, plan_crc32  # noqa: E402
from sitl_stubs.px4_modes import MAIN_AUTO, SUB_AUTO_MISSION  # noqa: E402
from tests.loopback import free_udp_port  # noqa: E402

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.mission_raw import MissionItem as RawItem  # noqa: E402
from mavsdk.plugins.mission_raw import MissionRaw, MissionRawError, MissionRawResult  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
HOME = (47.397742, 8.545594, 488.0)
LAT, LON = int(HOME[0] * 1e7), int(HOME[1] * 1e7)
NAN = float("nan")
STUB_AVAILABLE = importlib.util.find_spec("sitl_stubs.vehicle") is not None


def bounded(fn, *args, timeout: float = 15.0):
    """Run a blocking MAVSDK call with a deadline."""
    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
        return pool.submit(fn, *args).result(timeout=timeout)


def f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", v))[0]


# --------------------------------------------------------------------------- vehicles


class PeerVehicle:
    """Minimal vehicle: heartbeats (PX4 quadrotor), telemetry, AUTOPILOT_VERSION on request
    (without the mission capabilities: the server must add them). Records what it receives."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1,
                                               source_component=1)
        self.received: list = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_hb = next_tm = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                self.conn.mav.heartbeat_send(2, 12, 1, 0, 3)  # QUADROTOR, PX4, custom mode
                next_hb = now + 0.5
            if now >= next_tm:
                self.conn.mav.attitude_send(int(now * 1000) & 0xFFFFFFFF, 0.1, 0.2, 0.3, 0, 0, 0)
                next_tm = now + 0.2
            msg = self.conn.recv_msg()
            if msg is None:
                self.conn.select(0.01)
                continue
            with self._lock:
                self.received.append(msg)
            if msg.get_type() == "COMMAND_LONG" and (
                    msg.command == 520 or (msg.command == 512 and msg.param1 == 148.0)):
                self.conn.mav.command_ack_send(msg.command, 0)
                self.conn.mav.autopilot_version_send(8192, 0x01020300, 0, 0, 0, [0] * 8, [0] * 8,
                                                     [0] * 8, 0, 0, 42)

    def got(self, kind: str) -> list:
        with self._lock:
            return [m for m in self.received if m.get_type() == kind]

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.conn.close()


class StubVehicle:
    """``python -m sitl_stubs.vehicle`` in its own process."""

    def __init__(self, port: int) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sitl_stubs.vehicle", "--model", "quadrotor",
             "--mavlink", f"udpin:127.0.0.1:{port}", "--home", ",".join(map(str, HOME)),
             "--speedup", "1"],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(3)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(3)


class Rig:
    def __init__(self, use_stub: bool) -> None:
        self.vehicle_port, self.gcs_port = free_udp_port(), free_udp_port()
        self.vehicle = StubVehicle(self.vehicle_port) if use_stub else PeerVehicle(self.vehicle_port)
        self.plan_changes: list = []
        self.mission_starts: list = []
        self.mode_requests: list = []
        self.server = MissionServer(
            ServerConfig(vehicle=f"udpout:127.0.0.1:{self.vehicle_port}",
                         gcs=f"udpin:127.0.0.1:{self.gcs_port}"),
            on_plan_changed=lambda t, items: self.plan_changes.append((int(t), len(items))),
            on_mission_start=lambda first, last: self.mission_starts.append((first, last)),
            on_mission_mode=lambda *mode: self.mode_requests.append(mode),
        ).start()
        if not self.server.vehicle_seen.wait(15):
            self.close()
            pytest.fail("the server never received a heartbeat from the vehicle")

    def close(self) -> None:
        self.server.stop()
        self.vehicle.stop()


@pytest.fixture(scope="module")
def rig():
    r = Rig(use_stub=STUB_AVAILABLE)
    yield r
    r.close()


@pytest.fixture(scope="module")
def mission_raw(rig):
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(f"udpout://127.0.0.1:{rig.gcs_port}")
        system = sdk.first_autopilot(15.0)
        assert system is not None, "MAVSDK did not discover the vehicle through the server"
        yield MissionRaw(system)
    finally:
        sdk.destroy()


# --------------------------------------------------------------------------- pymavlink GCS


class Client:
    """A pymavlink ground station talking to the server's GCS port."""

    def __init__(self, port: int, sysid: int) -> None:
        self.sysid = sysid
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid,
                                               source_component=190)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:  # the server learns our address from this
            self.conn.mav.heartbeat_send(6, 8, 0, 0, 4)
            if self.recv(["HEARTBEAT", "MISSION_CURRENT", "ATTITUDE"], 0.2,
                         lambda m: m.get_srcSystem() == 1) is not None:
                return
        raise AssertionError("nothing from the vehicle relayed by the server")

    def send(self, msg) -> None:
        self.conn.mav.send(msg)

    def drain(self, quiet: float = 0.3, timeout: float = 5.0) -> None:
        """Drop what is queued until nothing but periodic traffic arrives for ``quiet`` s."""
        deadline = time.monotonic() + timeout
        last = time.monotonic()
        while time.monotonic() - last < quiet and time.monotonic() < deadline:
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if m is not None and m.get_type().startswith("MISSION_") and m.get_type() != "MISSION_CURRENT":
                last = time.monotonic()

    def recv(self, kinds, timeout: float, pred=None):
        kinds = {kinds} if isinstance(kinds, str) else set(kinds)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = self.conn.recv_match(blocking=True, timeout=min(0.05, max(0.0, deadline - time.monotonic())))
            if m is None or m.get_type() not in kinds:
                continue
            if hasattr(m, "target_system") and m.target_system not in (0, self.sysid):
                continue  # meant for another ground station
            if pred is None or pred(m):
                return m
        return None

    def item_msg(self, it: Item):
        return mavlink.MAVLink_mission_item_int_message(
            1, 1, it.seq, it.frame, it.command, it.current, it.autocontinue, it.param1,
            it.param2, it.param3, it.param4, it.x, it.y, it.z, it.mission_type)

    def upload(self, items, mission_type=0, timeout=5.0):
        """Answer requests until the final ACK; returns (result, opaque_id)."""
        self.send(mavlink.MAVLink_mission_count_message(1, 1, len(items), mission_type))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = self.recv(["MISSION_REQUEST_INT", "MISSION_ACK"], deadline - time.monotonic())
            if m is None:
                break
            if m.get_type() == "MISSION_ACK":
                return MissionResult(m.type), extension_fields(m)["opaque_id"]
            self.send(self.item_msg(items[m.seq]))
        raise AssertionError("upload got no MISSION_ACK")

    def download(self, mission_type=0):
        self.send(mavlink.MAVLink_mission_request_list_message(1, 1, mission_type))
        count = self.recv("MISSION_COUNT", 3, lambda m: m.mission_type == mission_type)
        assert count is not None
        items = []
        for seq in range(count.count):
            self.send(mavlink.MAVLink_mission_request_int_message(1, 1, seq, mission_type))
            m = self.recv("MISSION_ITEM_INT", 3, lambda m: m.seq == seq)
            assert m is not None, f"item {seq} not sent"
            items.append(Item.from_mavlink(m))
        self.send(mavlink.MAVLink_mission_ack_message(1, 1, 0, mission_type))
        return items

    def close(self) -> None:
        self.conn.close()


@pytest.fixture
def client(rig):
    c = Client(rig.gcs_port, 250)
    yield c
    c.close()


def wp(seq, **kw) -> Item:
    base = dict(seq=seq, frame=6, command=16, current=int(seq == 0), autocontinue=1,
                param1=0.0, param2=1.0, param3=0.0, param4=NAN, x=LAT + 2000 * seq, y=LON,
                z=15.0, mission_type=0)
    base.update(kw)
    return Item(**base)


def assert_same_items(got, want) -> None:
    """Field-by-field equality, NaN equal to NaN, floats compared at float32."""
    assert len(got) == len(want)
    for g, w in zip(got, want):
        for name in ("seq", "frame", "command", "current", "autocontinue", "param1", "param2",
                     "param3", "param4", "x", "y", "z", "mission_type"):
            a, b = getattr(g, name), getattr(w, name)
            if isinstance(b, float):
                assert (math.isnan(a) and math.isnan(b)) or a == f32(b), (name, g, w)
            else:
                assert a == b, (name, g, w)


# --------------------------------------------------------------------------- MAVSDK


MAVSDK_MISSION = [
    RawItem(0, 6, 22, 1, 1, 0.0, 0.0, 0.0, NAN, LAT, LON, 10.0, 0),          # takeoff
    RawItem(1, 6, 16, 0, 1, 0.0, 2.0, 0.0, NAN, LAT + 3000, LON, 10.0, 0),   # waypoint
    RawItem(2, 2, 178, 0, 1, 1.0, 4.5, -1.0, 0.0, 0, 0, 0.0, 0),             # change speed
    RawItem(3, 6, 19, 0, 1, 3.0, 0.0, 2.5, NAN, LAT + 3000, LON + 3000, 12.5, 0),  # loiter
    RawItem(4, 6, 16, 0, 1, 0.5, 2.0, 0.0, 90.0, LAT, LON + 3000, 10.0, 0),  # waypoint
    RawItem(5, 6, 21, 0, 1, 0.0, 0.0, 0.0, NAN, LAT, LON, 0.0, 0),           # land
]
MAVSDK_FENCE = [
    RawItem(i, 5, 5001, int(i == 0), 0, 4.0, 0.0, 0.0, 0.0, LAT + dx, LON + dy, 0.0, 1)
    for i, (dx, dy) in enumerate([(-5000, -5000), (5000, -5000), (5000, 5000), (-5000, 5000)])
] + [RawItem(4, 5, 5004, 0, 0, 15.0, 0.0, 0.0, 0.0, LAT + 1000, LON + 1000, 0.0, 1)]


def test_mavsdk_upload_download_mission_and_fence(rig, mission_raw):
    changes_before = len(rig.plan_changes)  # the rig is module-wide: only this test's changes count
    assert bounded(mission_raw.upload_mission, MAVSDK_MISSION) == MissionRawResult.SUCCESS
    assert_same_items(bounded(mission_raw.download_mission), MAVSDK_MISSION)
    assert bounded(mission_raw.upload_geofence, MAVSDK_FENCE) == MissionRawResult.SUCCESS
    assert_same_items(bounded(mission_raw.download_geofence), MAVSDK_FENCE)
    assert_same_items(bounded(mission_raw.download_mission), MAVSDK_MISSION)  # untouched
    server = rig.server
    assert len(server.plan(0)) == 6 and len(server.plan(1)) == 5
    assert server.opaque_id(0) == plan_crc32(server.plan(0)) != 0
    assert server.opaque_id(1) == plan_crc32(server.plan(1)) != 0
    changes = rig.plan_changes[changes_before:]
    assert (0, 6) in changes and (1, 5) in changes, changes


def test_mavsdk_set_current_start_and_clear(rig, mission_raw):
    assert bounded(mission_raw.upload_mission, MAVSDK_MISSION) == MissionRawResult.SUCCESS
    assert bounded(mission_raw.set_current_mission_item, 3) == MissionRawResult.SUCCESS
    assert rig.server.protocol.current_seq == 3
    modes_before = len(rig.mode_requests)  # the rig is module-wide: only this test's requests count
    assert bounded(mission_raw.start_mission) == MissionRawResult.SUCCESS  # mission mode
    requests = rig.mode_requests[modes_before:]
    assert requests, "the mission mode request did not reach the hook"
    base, main, sub = requests[-1]  # PX4's AUTO.MISSION as a custom mode
    assert base & mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and (main, sub) == (MAIN_AUTO, SUB_AUTO_MISSION), \
        requests
    assert bounded(mission_raw.clear_mission) == MissionRawResult.SUCCESS
    assert bounded(mission_raw.download_mission) == []
    assert rig.server.plan(0) == ()


def test_mavsdk_bad_upload_is_refused_and_old_plan_kept(rig, mission_raw):
    assert bounded(mission_raw.upload_mission, MAVSDK_MISSION[:3]) == MissionRawResult.SUCCESS
    bad = [RawItem(0, 6, 16, 1, 1, 0.0, 0.0, 0.0, 0.0, LAT, LON, 10.0, 0),
           RawItem(1, 6, 31000, 0, 1, 0.0, 0.0, 0.0, 0.0, LAT, LON, 10.0, 0)]
    with pytest.raises(MissionRawError) as err:
        bounded(mission_raw.upload_mission, bad)
    assert err.value.result == MissionRawResult.UNSUPPORTED
    assert_same_items(bounded(mission_raw.download_mission), MAVSDK_MISSION[:3])


# --------------------------------------------------------------------------- pymavlink clients


def test_interrupted_upload_is_cancelled_and_old_plan_kept(rig, client):
    old = [wp(0), wp(1), wp(2)]
    assert client.upload(old)[0] == MissionResult.ACCEPTED
    client.send(mavlink.MAVLink_mission_count_message(1, 1, 4, 0))
    new = [wp(i, z=30.0) for i in range(4)]
    requests_for_2 = 0
    ack = None
    deadline = time.monotonic() + 2 + 1.5 * rig.server.protocol.max_retries * rig.server.protocol.retry_interval_s
    while ack is None and time.monotonic() < deadline:
        m = client.recv(["MISSION_REQUEST_INT", "MISSION_ACK"], deadline - time.monotonic())
        if m is None:
            break
        if m.get_type() == "MISSION_ACK":
            ack = m
        elif m.seq < 2:
            client.send(client.item_msg(new[m.seq]))
        else:
            requests_for_2 += 1  # we stay silent: the link "broke" after item 1
    assert ack is not None and MissionResult(ack.type) == MissionResult.OPERATION_CANCELLED
    assert requests_for_2 == rig.server.protocol.max_retries + 1  # the first request and the retries
    assert_same_items(client.download(), old)


@pytest.mark.parametrize(
    "items, mission_type, result",
    [
        ([wp(0), wp(1, param1=NAN)], 0, MissionResult.INVALID_PARAM1),
        ([wp(0), wp(1, command=31000)], 0, MissionResult.UNSUPPORTED),
        ([wp(0), wp(1, frame=1)], 0, MissionResult.UNSUPPORTED_FRAME),
        ([Item(i, 5, 5001, int(i == 0), 0, 2.0, 0, 0, 0, LAT + 1000 * i, LON, 0.0, 1) for i in range(2)],
         1, MissionResult.INVALID_PARAM1),
    ],
    ids=["nan-param1", "unknown-command", "wrong-frame", "fence-polygon-of-two"],
)
def test_bad_items_get_the_right_ack_and_old_plan_kept(rig, client, items, mission_type, result):
    old = {0: [wp(0), wp(1)],
           1: [Item(i, 5, 5001, int(i == 0), 0, 3.0, 0, 0, 0, LAT + 1000 * i, LON + 700 * (i % 2), 0.0, 1)
               for i in range(3)]}[mission_type]
    assert client.upload(old, mission_type)[0] == MissionResult.ACCEPTED
    assert client.upload(items, mission_type)[0] == result
    assert_same_items(client.download(mission_type), old)


def test_repeated_last_item_and_second_system(rig, client):
    plan = [wp(0), wp(1)]
    result, opaque = client.upload(plan)
    assert result == MissionResult.ACCEPTED and opaque == plan_crc32(plan)
    client.send(client.item_msg(plan[-1]))  # as if our ACK had been lost
    again = client.recv("MISSION_ACK", 3)
    assert again is not None and MissionResult(again.type) == MissionResult.ACCEPTED
    assert extension_fields(again)["opaque_id"] == opaque
    other = Client(rig.gcs_port, 251)
    try:
        client.send(mavlink.MAVLink_mission_count_message(1, 1, 3, 0))
        assert client.recv("MISSION_REQUEST_INT", 3, lambda m: m.seq == 0) is not None
        other.send(mavlink.MAVLink_mission_count_message(1, 1, 1, 0))
        refused = other.recv("MISSION_ACK", 3)
        assert refused is not None and MissionResult(refused.type) == MissionResult.ERROR
        new = [wp(i, z=20.0) for i in range(3)]
        client.send(client.item_msg(new[0]))
        for seq in (1, 2):
            req = client.recv("MISSION_REQUEST_INT", 3)
            assert req is not None and req.seq == seq
            client.send(client.item_msg(new[seq]))
        done = client.recv("MISSION_ACK", 3)
        assert done is not None and MissionResult(done.type) == MissionResult.ACCEPTED
        assert_same_items(other.download(), new)
    finally:
        other.close()


def test_mission_current_is_streamed_with_the_plan_ids(rig, client):
    plan = [wp(0), wp(1), wp(2)]
    _, opaque = client.upload(plan)
    cur = client.recv("MISSION_CURRENT", 3, lambda m: extension_fields(m)["mission_id"] == opaque)
    assert cur is not None and cur.total == 3 and cur.get_srcSystem() == 1 and cur.get_srcComponent() == 1
    client.send(mavlink.MAVLink_command_long_message(1, 1, 300, 0, 0, 2, 0, 0, 0, 0, 0))
    ack = client.recv("COMMAND_ACK", 3, lambda m: m.command == 300)
    assert ack is not None and ack.result == 0 and rig.mission_starts[-1] == (0, 2)


# --------------------------------------------------------------------------- relay


@pytest.fixture
def peer_rig():
    r = Rig(use_stub=False)
    yield r
    r.close()


def test_relay_passes_everything_else_both_ways(peer_rig):
    c = Client(peer_rig.gcs_port, 250)
    try:
        att = c.recv("ATTITUDE", 3)
        assert att is not None and att.get_srcSystem() == 1 and att.roll == pytest.approx(0.1)
        c.send(mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))  # arm
        c.send(mavlink.MAVLink_command_long_message(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0))
        ver = c.recv("AUTOPILOT_VERSION", 3)
        assert ver is not None
        assert ver.capabilities & (4 | 8192 | 16384 | 32768) == 4 | 8192 | 16384 | 32768
        assert ver.flight_sw_version == 0x01020300 and ver.uid == 42
        deadline = time.monotonic() + 3
        while not peer_rig.vehicle.got("COMMAND_LONG") and time.monotonic() < deadline:
            time.sleep(0.02)
        arm = [m for m in peer_rig.vehicle.got("COMMAND_LONG") if m.command == 400]
        assert arm and arm[0].get_srcSystem() == 250  # relayed unchanged
        # the mission protocol never reaches the vehicle; the server's heartbeat does
        assert c.upload([wp(0)])[0] == MissionResult.ACCEPTED
        assert not any(m.get_type().startswith("MISSION_") for m in peer_rig.vehicle.received)
        assert any(m.get_srcComponent() == 191 for m in peer_rig.vehicle.got("HEARTBEAT"))
    finally:
        c.close()


def test_cli_serve_runs_as_a_process():
    vport, gport = free_udp_port(), free_udp_port()
    vehicle = PeerVehicle(vport)
    proc = subprocess.Popen(
        [sys.executable, "-m", "mission_server", "serve", "--vehicle", f"udpout:127.0.0.1:{vport}",
         "--gcs", f"udpin:127.0.0.1:{gport}", "--duration", "20"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        c = Client(gport, 250)
        try:
            assert c.upload([wp(0), wp(1)])[0] == MissionResult.ACCEPTED
            assert len(c.download()) == 2
        finally:
            c.close()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(5) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        vehicle.stop()


def test_server_survives_garbage_and_random_mission_messages(peer_rig, caplog):
    import logging
    import random

    caplog.set_level(logging.WARNING, logger="mission_server")
    rng = random.Random(7)
    c = Client(peer_rig.gcs_port, 250)
    try:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for _ in range(150):  # raw junk, truncated and corrupted frames
                n = rng.randrange(1, 300)
                junk = bytes(rng.randrange(256) for _ in range(n))
                if rng.random() < 0.5:
                    junk = b"\xfd" + junk
                sock.sendto(junk, ("127.0.0.1", peer_rig.gcs_port))
        finally:
            sock.close()
        for _ in range(150):  # well-formed mission messages with wild fields
            kind = rng.randrange(5)
            t = rng.choice([0, 1, 2, 3, 255])
            seq = rng.randrange(0, 70000) % 65536
            if kind == 0:
                msg = mavlink.MAVLink_mission_count_message(1, 1, rng.randrange(0, 5), t)
            elif kind == 1:
                msg = mavlink.MAVLink_mission_item_int_message(
                    1, 1, seq % 4, rng.randrange(256), rng.randrange(65536), rng.randrange(256),
                    rng.randrange(256), rng.choice([NAN, 1e38, -1.0, 0.0]), 0.0, 0.0, NAN,
                    rng.randrange(-(2**31), 2**31), rng.randrange(-(2**31), 2**31), NAN, t)
            elif kind == 2:
                msg = mavlink.MAVLink_mission_request_int_message(1, 1, seq, t)
            elif kind == 3:
                msg = mavlink.MAVLink_mission_clear_all_message(1, 1, t)
            else:
                msg = mavlink.MAVLink_command_long_message(
                    1, 1, rng.choice([176, 224, 300, 512]), 0, NAN, float("inf"), -1e30, 0, 0, 0, 0)
            c.send(msg)
        time.sleep(0.2)
        assert peer_rig.server.running
        c.send(mavlink.MAVLink_mission_ack_message(1, 1, 15, 0))  # end any upload left open
        deadline = time.monotonic() + 5
        while peer_rig.server.protocol.upload_in_progress and time.monotonic() < deadline:
            time.sleep(0.05)
        c.drain()  # replies to the junk must not be taken for replies to what follows
        assert c.upload([wp(0), wp(1)])[0] == MissionResult.ACCEPTED
        assert len(c.download()) == 2
        errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
        assert errors == [], errors[0].getMessage() if errors else ""
    finally:
        c.close()


def test_config_file_and_command_line(tmp_path):
    import argparse

    from mission_server.commands.serve import add_server_arguments, config_from_args, run_server
    from mission_server.mavlink.server_config import ConfigError

    good = tmp_path / "server.yaml"
    good.write_text("server:\n  gcs: udpin:127.0.0.1:15550\n  max_items: 50\nplanner:\n  x: 1\n")
    parser = add_server_arguments(argparse.ArgumentParser())
    cfg = config_from_args(parser.parse_args(["--config", str(good), "--vehicle", "udpout:127.0.0.1:1"]))
    assert (cfg.gcs, cfg.vehicle, cfg.max_items) == ("udpin:127.0.0.1:15550", "udpout:127.0.0.1:1", 50)
    bad = tmp_path / "bad.yaml"
    bad.write_text("server:\n  max_itemz: 5\n")
    with pytest.raises(ConfigError, match="max_itemz"):
        ServerConfig.from_yaml(bad)
    with pytest.raises(ConfigError, match="vehicle_system_id"):
        ServerConfig(vehicle_system_id=0)
    assert run_server(parser.parse_args(["--config", str(bad)])) == 2
    assert run_server(parser.parse_args(["--gcs", "udpin:127.0.0.1:notaport"])) == 2
