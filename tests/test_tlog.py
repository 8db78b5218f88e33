"""Telemetry logs: the writer (format, link/direction bits, secrets never written, a full
disk), and a server's .tlog of both links read back with mavutil and mavlogdump.py."""

from __future__ import annotations

import argparse
import logging
import os
import struct
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from mission_server.commands.serve import add_server_arguments, config_from_args  # noqa: E402
from mission_server.mavlink.links import encode, mavlink  # noqa: E402
from mission_server.mavlink.server import MissionServer  # noqa: E402
from mission_server.mavlink.server_config import ServerConfig  # noqa: E402
from mission_server.mavlink.tlog import LINK_GCS, LINK_VEHICLE, TlogError, TlogWriter, packet_message_id  # noqa: E402
from mission_server.missions.items import MissionResult, plan_crc32  # noqa: E402
from tests.durability_rig import HeartbeatVehicle, SignedGcs, survey_mission, upload, wait_new  # noqa: E402
from tests.loopback import Gcs, free_udp_port  # noqa: E402

MAVLOGDUMP = Path(sys.executable).parent / "mavlogdump.py"
SECRET = bytes(range(100, 132))


def heartbeat(sysid: int, compid: int, seq: int = 0) -> bytes:
    return encode(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3), sysid, compid, seq)


def setup_signing(secret: bytes = SECRET) -> bytes:
    return encode(mavlink.MAVLink_setup_signing_message(1, 1, secret, 123456), 250, 190)


def read_tlog(path: Path) -> list:
    conn = mavutil.mavlink_connection(str(path))
    out = []
    try:
        while True:
            m = conn.recv_msg()
            if m is None:
                break
            out.append(m)
    finally:
        conn.close()
    return out


def raw_records(path: Path) -> list[tuple[int, bytes]]:
    """Split a .tlog by the MAVLink 2 framing alone: every byte must belong to a record."""
    data = path.read_bytes()
    out, i = [], 0
    while i < len(data):
        (usec,) = struct.unpack(">Q", data[i:i + 8])
        pkt = data[i + 8:]
        assert pkt[0] == 0xFD, f"record at byte {i} is not a MAVLink 2 packet"
        n = 12 + pkt[1] + (13 if pkt[2] & 1 else 0)
        out.append((usec, pkt[:n]))
        i += 8 + n
    assert i == len(data)
    return out


# =========================================================================== the writer


def test_records_are_timestamped_and_carry_the_direction(tmp_path):
    clock = iter([1700000000.000001, 1700000000.5, 1700000001.25, 1700000002.0])
    path = tmp_path / "sub" / "a.tlog"
    w = TlogWriter(path, clock=lambda: next(clock)).start()
    w.packet(LINK_VEHICLE, "in", heartbeat(1, 1))
    w.packet(LINK_VEHICLE, "out", heartbeat(1, 191))
    w.packet(LINK_GCS, "in", heartbeat(250, 190))
    w.packet(LINK_GCS, "in", setup_signing())  # never written
    w.packet(LINK_GCS, "out", b"\x00garbage")   # not MAVLink: not written
    w.packet(LINK_GCS, "out", heartbeat(1, 1))
    w.close()
    assert (w.written, w.filtered, w.dropped) == (4, 2, 0)
    msgs = read_tlog(path)
    assert [(m.get_type(), m.get_srcSystem(), m.get_srcComponent(), m._link) for m in msgs] == [
        ("HEARTBEAT", 1, 1, 0), ("HEARTBEAT", 1, 191, 1), ("HEARTBEAT", 250, 190, 2), ("HEARTBEAT", 1, 1, 3)]
    assert [round(m._timestamp, 3) for m in msgs] == [1700000000.0, 1700000000.5, 1700000001.25,
                                                     1700000002.0]
    recs = raw_records(path)
    assert [u & 3 for u, _ in recs] == [0, 1, 2, 3]
    assert recs[0][1] == heartbeat(1, 1)  # the packet exactly as given
    assert SECRET not in path.read_bytes()
    # appending: a second writer on the same file keeps the first one's records
    with TlogWriter(path) as w2:
        w2.packet(LINK_VEHICLE, "in", heartbeat(1, 1, 7))
    assert len(read_tlog(path)) == 5
    with pytest.raises(ValueError):
        w.sink(5)
    assert packet_message_id(setup_signing()) == 256 and packet_message_id(b"\xfd\x00") is None


def test_open_errors_name_the_file(tmp_path):
    (tmp_path / "dir.tlog").mkdir()
    with pytest.raises(TlogError, match="dir.tlog"):
        TlogWriter(tmp_path / "dir.tlog").start()
    (tmp_path / "afile").write_text("x")
    with pytest.raises(TlogError, match="afile"):
        TlogWriter(tmp_path / "afile" / "x.tlog").start()


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_full_disk_warns_once_and_never_raises(caplog):
    caplog.set_level(logging.WARNING, logger="mission_server.mavlink.tlog")
    errors: list[str] = []
    w = TlogWriter("/dev/full", flush_interval=0.02, on_error=errors.append).start()
    try:
        for i in range(30):
            w.packet(LINK_VEHICLE, "in", heartbeat(1, 1, i))
            time.sleep(0.005)
        deadline = time.monotonic() + 10
        while w.dropped < 30 and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        w.close()
    assert w.written == 0 and w.dropped == 30
    warnings = [r for r in caplog.records if "cannot write" in r.getMessage()]
    assert len(warnings) == 1 and "No space left" in warnings[0].getMessage()
    assert errors == ["tlog not written: No space left on device"]


def test_a_stalled_disk_drops_instead_of_growing_without_bound(caplog):
    caplog.set_level(logging.WARNING, logger="mission_server.mavlink.tlog")
    w = TlogWriter("/unused.tlog", max_pending_bytes=1000)  # not started: nothing is written
    for i in range(100):
        w.packet(LINK_GCS, "out", heartbeat(1, 1, i))
    assert w.dropped == 100 - 1000 // (8 + len(heartbeat(1, 1)))
    assert len([r for r in caplog.records if "falls behind" in r.getMessage()]) == 1


# =========================================================================== the server's log


def test_server_tlog_holds_both_links_signed_frames_and_no_secrets(tmp_path):
    path = tmp_path / "flight.tlog"
    vp, gp = free_udp_port(), free_udp_port()
    vehicle = HeartbeatVehicle(vp)
    from_vehicle: list = []
    server = MissionServer(ServerConfig(vehicle=f"udpout:127.0.0.1:{vp}", gcs=f"udpin:127.0.0.1:{gp}",
                                        tlog=str(path)), on_vehicle_message=from_vehicle.append).start()
    gcs = Gcs(gp)
    t_start = time.time()
    try:
        assert server.tlog_path == path
        assert server.vehicle_seen.wait(20)
        assert gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1, 20) is not None
        mission = survey_mission(3)
        assert upload(gcs, mission) == (MissionResult.ACCEPTED, plan_crc32(mission))
        # SETUP_SIGNING on both links: received by the server, never in the log
        gcs.conn.mav.send(mavlink.MAVLink_setup_signing_message(1, 1, SECRET, 123456))
        vehicle.conn.mav.send(mavlink.MAVLink_setup_signing_message(250, 190, SECRET, 123457))
        deadline = time.monotonic() + 10
        while not any(m.get_type() == "SETUP_SIGNING" for m in from_vehicle) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert any(m.get_type() == "SETUP_SIGNING" for m in from_vehicle)
        # a signed ground station: the log keeps the frames as signed on the wire
        gcs.conn.setup_signing(bytes(32), sign_outgoing=True, link_id=3,
                               allow_unsigned_callback=lambda mav, msg_id: True)
        start = len(gcs.msgs)
        gcs.conn.mav.send(mavlink.MAVLink_command_long_message(
            1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, mavlink.MAVLINK_MSG_ID_MISSION_CURRENT, 0, 0, 0, 0, 0, 0))
        # the signed request was taken: ACCEPTED (MISSION_CURRENT alone proves nothing, it streams at 1 Hz)
        ack = wait_new(gcs, start, lambda m: m.get_type() == "COMMAND_ACK"
                       and m.command == mavlink.MAV_CMD_REQUEST_MESSAGE, 10)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED, ack
        assert wait_new(gcs, start, lambda m: m.get_type() == "MISSION_CURRENT", 10) is not None
        time.sleep(0.6)  # a heartbeat of each side goes both ways
    finally:
        gcs.close()
        server.stop()
        vehicle.close()
    t_end = time.time()

    msgs = read_tlog(path)
    kinds = Counter((m._link, m.get_type()) for m in msgs)
    assert kinds[(0, "HEARTBEAT")] >= 1      # vehicle -> server
    assert kinds[(1, "HEARTBEAT")] >= 1      # server -> vehicle (its own, and the GCS's relayed)
    assert kinds[(2, "HEARTBEAT")] >= 1      # GCS -> server
    assert kinds[(3, "HEARTBEAT")] >= 1      # server -> GCS (the vehicle's, relayed)
    assert kinds[(2, "MISSION_COUNT")] == 1 and kinds[(2, "MISSION_ITEM_INT")] >= len(mission)
    assert kinds[(3, "MISSION_REQUEST_INT")] >= len(mission) and kinds[(3, "MISSION_ACK")] == 1
    assert kinds[(2, "COMMAND_LONG")] == 1 and kinds[(3, "COMMAND_ACK")] == 1
    assert not any(m.get_type() == "SETUP_SIGNING" for m in msgs)
    assert any(m.get_srcComponent() == 191 and m._link == 1 for m in msgs)
    assert all(t_start - 1 <= m._timestamp <= t_end + 1 for m in msgs)

    data = path.read_bytes()
    assert SECRET not in data
    recs = raw_records(path)  # the file is whole MAVLink 2 records, nothing else
    assert len(recs) == len(msgs)
    signed = [pkt for usec, pkt in recs if usec & 3 == 2 and pkt[2] & 1]
    assert signed, "the signed frames of the ground station are not in the log"
    assert all(pkt[-13] == 3 for pkt in signed)  # link id of the signature, as sent

    r = subprocess.run([sys.executable, str(MAVLOGDUMP), str(path)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if ln.strip()]
    assert len(lines) == len(msgs)
    assert any("MISSION_ACK" in ln for ln in lines) and any("HEARTBEAT" in ln for ln in lines)
    r = subprocess.run([sys.executable, str(MAVLOGDUMP), "--types", "SETUP_SIGNING", str(path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == ""


def test_with_signing_on_the_log_has_the_frames_as_signed_on_the_wire(tmp_path):
    signing = pytest.importorskip("mission_server.mavlink.signing")
    key = bytes(range(32))
    path = tmp_path / "signed.tlog"
    vp, gp = free_udp_port(), free_udp_port()
    vehicle = HeartbeatVehicle(vp)
    server = MissionServer(ServerConfig(vehicle=f"udpout:127.0.0.1:{vp}", gcs=f"udpin:127.0.0.1:{gp}",
                                        tlog=str(path)))
    server.signing = signing.SigningPolicy(key)
    server.start()
    gcs = SignedGcs(gp, key, link_id=1)
    try:
        assert gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1, 20) is not None
        mission = survey_mission(2)
        assert upload(gcs, mission) == (MissionResult.ACCEPTED, plan_crc32(mission))
    finally:
        gcs.close()
        server.stop()
        vehicle.close()
    recs = raw_records(path)
    to_gcs = [pkt for usec, pkt in recs if usec & 3 == 3]
    from_gcs = [pkt for usec, pkt in recs if usec & 3 == 2]
    to_vehicle = [pkt for usec, pkt in recs if usec & 3 == 1]
    assert to_gcs and from_gcs and to_vehicle
    assert all(pkt[2] & 1 for pkt in to_gcs)        # the server signs what it sends
    assert all(pkt[2] & 1 for pkt in from_gcs)      # and logs the ground station's signatures
    own = [pkt for pkt in to_vehicle if (pkt[5], pkt[6]) == (1, 191)]
    relayed = [pkt for pkt in to_vehicle if pkt[5] == 250]
    assert own and not any(pkt[2] & 1 for pkt in own)   # the vehicle link is not signed ...
    assert relayed and all(pkt[2] & 1 for pkt in relayed)  # ... relayed frames are as received
    assert {packet_message_id(p) for p in to_gcs} >= {0, 51, 47}  # HEARTBEAT, REQUEST_INT, ACK
    assert key not in path.read_bytes()


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_the_relay_goes_on_when_the_log_cannot_be_written(tmp_path):
    vp, gp = free_udp_port(), free_udp_port()
    vehicle = HeartbeatVehicle(vp)
    server = MissionServer(ServerConfig(vehicle=f"udpout:127.0.0.1:{vp}", gcs=f"udpin:127.0.0.1:{gp}",
                                        tlog="/dev/full")).start()
    gcs = Gcs(gp)
    try:
        text = gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "tlog not written" in m.text, 20)
        assert text is not None and "No space left" in text.text
        mission = survey_mission(2)
        assert upload(gcs, mission) == (MissionResult.ACCEPTED, plan_crc32(mission))
        assert gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1, 20) is not None
        assert server.running
        time.sleep(0.5)
        assert len([m for m in gcs.msgs if m.get_type() == "STATUSTEXT" and "tlog" in m.text]) == 1
    finally:
        gcs.close()
        server.stop()
        vehicle.close()


def test_serve_tlog_defaults_to_the_state_directory(tmp_path):
    parser = add_server_arguments(argparse.ArgumentParser())
    ports = ["--vehicle", f"udpout:127.0.0.1:{free_udp_port()}", "--gcs", f"udpin:127.0.0.1:{free_udp_port()}"]
    server = MissionServer(config_from_args(parser.parse_args(["--state-dir", str(tmp_path / "s"), *ports])))
    server.start()
    server.stop()
    assert server.tlog_path is not None and server.tlog_path.parent == tmp_path / "s" / "logs"
    assert server.tlog_path.name.endswith("Z.tlog") and server.tlog_path.exists()
    again = MissionServer(config_from_args(parser.parse_args(["--state-dir", str(tmp_path / "s"), *ports])))
    again.start()
    again.stop()
    assert again.tlog_path != server.tlog_path and again.tlog_path.exists()  # never the same file
    off = MissionServer(config_from_args(parser.parse_args(["--state-dir", str(tmp_path / "t"),
                                                             "--tlog", "none", *ports])))
    off.start()
    off.stop()
    assert off.tlog_path is None and list((tmp_path / "t" / "logs").iterdir()) == []
    chosen = tmp_path / "mine.tlog"
    own = MissionServer(config_from_args(parser.parse_args(["--state-dir", "none", "--tlog", str(chosen),
                                                             *ports])))
    own.start()
    own.stop()
    assert own.tlog_path == chosen and chosen.exists() and own.state_store is None
