"""MAVLink 2 signing on the ground-station link (mission_server.mavlink.signing).

Unit tests feed frames straight into a signing link's pymavlink parser; the loopback tests
run the server in-process on 127.0.0.1 with a pymavlink peer as the vehicle and pymavlink
ground stations with the key, without it and with a wrong one; two tests run ``serve`` as
a process. Run with ``-s`` to see the refusal figures.
"""

from __future__ import annotations

import hashlib
import logging
import os
import pickle
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from mission_server.mavlink.links import MavlinkLink  # noqa: E402
from mission_server.mavlink.server import MissionServer  # noqa: E402
from mission_server.mavlink.server_config import ConfigError, ServerConfig  # noqa: E402
from mission_server.mavlink.signing import (  # noqa: E402
    DEFAULT_UNSIGNED,
    SigningError,
    SigningPolicy,
    key_from_passphrase,
    load_signing_key,
    signing_timestamp,
    strip_signature,
)
from mission_server.missions.items import MissionItem  # noqa: E402
from tests.loopback import Gcs, free_udp_port, one_task_mission  # noqa: E402
from tests.signing_rig import RawSender, SignedGcs, VehiclePeer, download, upload, wait_after  # noqa: E402

mavlink = mavutil.mavlink
ROOT = Path(__file__).resolve().parents[1]

PASSPHRASE = "correct horse battery staple 6"
KEY = hashlib.sha256(PASSPHRASE.encode("ascii")).digest()
WRONG_KEY = hashlib.sha256(b"not the key").digest()

MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_MISSION_START = 300
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_DO_SET_MODE = 176


def key_file(tmp_path: Path, text: str | bytes, name: str = "gcs.key", mode: int = 0o600) -> Path:
    p = tmp_path / name
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(text, encoding="utf-8")
    p.chmod(mode)
    return p


def secrets() -> list[bytes]:
    """Every form of the key that must never show up anywhere."""
    return [KEY, KEY.hex().encode(), KEY.hex().upper().encode(), PASSPHRASE.encode(),
            repr(KEY).encode()]


def assert_no_secret(blob: str | bytes, where: str) -> None:
    data = blob.encode("utf-8", "replace") if isinstance(blob, str) else bytes(blob)
    for s in secrets():
        assert s not in data, f"the signing key appears in {where}"


# ---------------------------------------------------------------------------
# keys


def test_key_file_hex_and_passphrase(tmp_path: Path) -> None:
    hexkey = KEY.hex()
    assert load_signing_key(key_file(tmp_path, hexkey + "\n")) == KEY
    assert load_signing_key(key_file(tmp_path, "  0x" + hexkey.upper() + "\r\n", "b")) == KEY
    # a passphrase: SHA-256 of its bytes, exactly MAVProxy's `signing setup PASSPHRASE`
    mavproxy = hashlib.new("sha256")
    mavproxy.update(PASSPHRASE.encode("ascii"))
    assert load_signing_key(key_file(tmp_path, PASSPHRASE + "\n", "c")) == mavproxy.digest() == KEY
    assert key_from_passphrase(PASSPHRASE) == KEY
    assert load_signing_key(key_file(tmp_path, "short", "d")) == hashlib.sha256(b"short").digest()


@pytest.mark.parametrize("content, expected", [
    (None, "no such file"),
    ("", "empty"),
    ("  \n\n", "empty"),
    (PASSPHRASE + "\nsecond line", "several lines"),
    (b"\xff\xfe" + PASSPHRASE.encode(), "not text"),
    (KEY.hex()[:-1], "63 digits"),
    (KEY.hex() + "00", "66 digits"),
    ("00" * 32, "all-zero key"),
    ("dir", "is a directory"),
])
def test_bad_key_files_name_the_file(tmp_path: Path, content: str | bytes | None, expected: str) -> None:
    if content is None:
        path = tmp_path / "missing.key"
    elif content == "dir":
        path = tmp_path / "keydir"
        path.mkdir()
    else:
        path = key_file(tmp_path, content)
    with pytest.raises(SigningError) as err:
        load_signing_key(path)
    msg = str(err.value)
    assert str(path) in msg and expected in msg
    assert_no_secret(msg, "the error message")
    assert err.value.__cause__ is None  # no chained exception quoting the file's bytes


def test_readable_key_file_warns(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    p = key_file(tmp_path, PASSPHRASE, mode=0o644)
    with caplog.at_level(logging.WARNING, logger="mission_server.mavlink.signing"):
        assert load_signing_key(p) == KEY
    assert "readable by other users" in caplog.text and str(p) in caplog.text
    assert_no_secret(caplog.text, "the log")


def test_policy_checks_and_hides_the_key(tmp_path: Path) -> None:
    with pytest.raises(SigningError, match="32 bytes"):
        SigningPolicy(KEY[:16])
    with pytest.raises(SigningError, match="all-zero"):
        SigningPolicy(bytes(32))
    for name in ("MISSION_COUNT", "COMMAND_LONG", "PARAM_SET", "SET_MODE", "SETUP_SIGNING",
                 "MANUAL_CONTROL", "SET_POSITION_TARGET_LOCAL_NED"):
        with pytest.raises(SigningError, match=f"{name} commands the vehicle"):
            SigningPolicy(KEY, allow_unsigned={"HEARTBEAT", name})
    with pytest.raises(SigningError, match="'NO_SUCH_MESSAGE' is not a MAVLink message"):
        SigningPolicy(KEY, allow_unsigned=["NO_SUCH_MESSAGE"])
    with pytest.raises(SigningError, match="link_id"):
        SigningPolicy(KEY, link_id=256)
    policy = SigningPolicy.from_file(key_file(tmp_path, PASSPHRASE))
    assert policy.allow_unsigned == DEFAULT_UNSIGNED
    assert policy.allows_unsigned("HEARTBEAT") and not policy.allows_unsigned("COMMAND_LONG")
    text = repr(policy) + str(policy) + repr(policy.attach) + policy.fingerprint
    assert_no_secret(text, "repr")
    assert policy.fingerprint in repr(policy) and len(policy.fingerprint) == 8
    assert policy.fingerprint not in KEY.hex()
    with pytest.raises(TypeError, match="cannot be pickled"):
        pickle.dumps(policy)


def test_server_config_signing_key(tmp_path: Path) -> None:
    cfg = ServerConfig.from_mapping({"server": {"signing_key": "~/gcs.key"}})
    assert cfg.signing_key == str(Path("~/gcs.key").expanduser())
    with pytest.raises(ConfigError, match="signing_key must be the path of a key file"):
        ServerConfig(signing_key=42)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="signing_key must be the path"):
        ServerConfig(signing_key="  ")
    with pytest.raises(ConfigError) as err:
        ServerConfig.from_mapping({"server": {"signing_kee": "x"}})
    assert "signing_key" in str(err.value)  # listed among the known keys
    assert ServerConfig().signing_key is None


# ---------------------------------------------------------------------------
# frames: one signing link's parser fed directly


class Parser:
    """A MavlinkLink (udpin on a free port, never used for traffic) with signing; frames are
    fed to its pymavlink parser as ``recv`` would."""

    def __init__(self, policy: SigningPolicy) -> None:
        self.policy = policy
        self.link = MavlinkLink(f"udpin:127.0.0.1:{free_udp_port()}", 1, 1, signing=policy)
        self.mav = self.link._conn.mav

    def feed(self, frame: bytes):
        msg = self.mav.parse_char(bytes(frame))
        return None if msg is None or msg.get_type() == "BAD_DATA" else msg

    def close(self) -> None:
        self.link.close()


def packer(source=(250, 190), key: bytes | None = None, link_id: int = 3, stamp: int | None = None):
    mav = mavlink.MAVLink(None, srcSystem=source[0], srcComponent=source[1])
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = signing_timestamp() if stamp is None else stamp
    return mav


def arm() -> object:
    return mavlink.MAVLink_command_long_message(1, 1, MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)


def heartbeat() -> object:
    return mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)


def unknown_frame(mav, msg_id: int = 60123, payload: bytes = b"\x01\x02\x03") -> bytes:
    """A MAVLink 2 frame of a message id the dialect does not know (CRC unverifiable)."""
    body = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, mav.srcSystem, mav.srcComponent,
                       msg_id & 0xFFFF, msg_id >> 16) + payload
    frame = bytearray(body + b"\x00\x00")
    if mav.signing.sign_outgoing:
        frame[2] |= 1
        holder = mavlink.MAVLink_message(0, "X")
        holder._msgbuf = frame
        holder.sign_packet(mav)
        frame = holder._msgbuf
    return bytes(frame)


def test_parser_accepts_signed_refuses_forged_and_replayed() -> None:
    policy = SigningPolicy(KEY)
    p = Parser(policy)
    try:
        good = packer(key=KEY)
        signed = arm().pack(good)
        m = p.feed(signed)
        assert m is not None and m.get_type() == "COMMAND_LONG" and m.get_signed()
        assert p.feed(signed) is None                                   # the same packet again
        assert p.feed(arm().pack(packer())) is None                     # unsigned
        assert p.feed(arm().pack(packer(key=WRONG_KEY, link_id=9))) is None  # wrong key
        old = packer(key=KEY, link_id=4, stamp=signing_timestamp() - 2 * 60 * 100_000)
        assert p.feed(arm().pack(old)) is None                          # new stream, 2 min old
        tampered = bytearray(arm().pack(packer(key=KEY, link_id=5)))
        tampered[-1] ^= 0xFF
        assert p.feed(bytes(tampered)) is None                          # signature altered
        hb = p.feed(heartbeat().pack(packer(source=(251, 190))))        # unsigned telemetry
        assert hb is not None and hb.get_type() == "HEARTBEAT" and not hb.get_signed()
        bad_hb = p.feed(heartbeat().pack(packer(source=(251, 190), key=WRONG_KEY)))
        assert bad_hb is not None and not bad_hb.get_signed()           # telemetry, wrong key
        # message ids the dialect does not know: pymavlink skips their signature check
        assert p.feed(unknown_frame(packer())) is None
        unk = p.feed(unknown_frame(packer(key=KEY, link_id=6)))
        assert unk is not None and unk.get_signed()
        # SETUP_SIGNING carries a key: never accepted, even correctly signed
        setup = mavlink.MAVLink_setup_signing_message(1, 1, list(KEY), signing_timestamp())
        assert p.feed(setup.pack(packer(key=KEY, link_id=8))) is None
        # the next genuine packet of the first stream is still fine
        assert p.feed(arm().pack(good)) is not None
        refused = policy.refusals()
        print("\nparser refusals:", refused)
        assert refused["COMMAND_LONG"] == {"replay": 1, "unsigned": 1, "bad signature": 2,
                                           "stale timestamp": 1}
        assert refused["UNKNOWN_60123"] == {"unsigned": 1}
        assert refused["SETUP_SIGNING"] == {"never accepted": 1}
        assert policy.accepted_unsigned() == {"HEARTBEAT": {"unsigned": 1, "bad signature": 1}}
        assert policy.accepted_signed()["COMMAND_LONG"] == 2
    finally:
        p.close()


def test_forged_frame_cannot_block_a_stream() -> None:
    """pymavlink stores a frame's timestamp before checking its signature; a forged frame
    far in the future on the ground station's stream must not lock it out."""
    policy = SigningPolicy(KEY)
    p = Parser(policy)
    try:
        forger = packer(key=WRONG_KEY, link_id=3, stamp=2 ** 47)  # same stream as `good`
        assert p.feed(arm().pack(forger)) is None
        good = packer(key=KEY, link_id=3)
        assert p.feed(arm().pack(good)) is not None
        assert p.feed(arm().pack(good)) is not None
        assert policy.refusals() == {"COMMAND_LONG": {"bad signature": 1}}
    finally:
        p.close()


def test_sign_relayed_frames() -> None:
    policy = SigningPolicy(KEY)
    p = Parser(policy)
    verifier = Parser(SigningPolicy(KEY))  # a key holder receiving what the link sends
    try:
        signer = p.link._signer
        plain = packer(source=(1, 1))
        # a MAVLink 2 frame: flag set, CRC adjusted, verifiable; stripping gives it back
        frame = mavlink.MAVLink_attitude_message(1234, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(plain)
        out = signer.sign(frame)
        m = verifier.feed(out)
        assert m is not None and m.get_signed() and m.get_type() == "ATTITUDE"
        assert (m.get_srcSystem(), m.get_srcComponent(), m.time_boot_ms) == (1, 1, 1234)
        assert out[2] & 1 and len(out) == len(frame) + 13 and strip_signature(out) == frame
        # the CRC arithmetic agrees with pymavlink's own signed packing
        ref = packer(source=(1, 1), key=KEY)
        ref.seq = 7
        ref_signed = mavlink.MAVLink_attitude_message(1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(ref)
        unsigned = packer(source=(1, 1))
        unsigned.seq = 7
        assert strip_signature(ref_signed) == mavlink.MAVLink_attitude_message(
            1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(unsigned)
        # an unknown message keeps its (unverifiable) CRC and still verifies
        unk = signer.sign(unknown_frame(plain))
        m = verifier.feed(unk)
        assert m is not None and m.get_signed() and strip_signature(unk) == unknown_frame(plain)
        # a MAVLink 1 frame becomes a signed MAVLink 2 frame
        v1 = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(plain, force_mavlink1=True)
        assert v1[0] == 0xFE
        m = verifier.feed(signer.sign(v1))
        assert m is not None and m.get_signed() and m.get_type() == "HEARTBEAT" and m.autopilot == 12
        # a frame signed elsewhere (another key) gets our signature instead
        other = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(packer(source=(1, 1), key=WRONG_KEY))
        m = verifier.feed(signer.sign(other))
        assert m is not None and m.get_signed()
        # timestamps strictly increase and follow the clock
        stamps = [int.from_bytes(signer.sign(frame)[-12:-6], "little") for _ in range(5)]
        assert stamps == sorted(set(stamps)) and abs(stamps[0] - signing_timestamp()) < 10 * 100_000
        # not frames
        assert signer.sign(b"") is None and signer.sign(frame[:8]) is None and signer.sign(b"hello world!") is None
        assert signer.sign(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(plain)[:-3]) is None
    finally:
        p.close()
        verifier.close()


# ---------------------------------------------------------------------------
# the server on 127.0.0.1


class Setup:
    def __init__(self, tmp_path: Path, tlog: Path | None = None) -> None:
        self.vp, self.gp = free_udp_port(), free_udp_port()
        self.vehicle = VehiclePeer(self.vp)
        self.server = MissionServer(ServerConfig(
            vehicle=f"udpout:127.0.0.1:{self.vp}", gcs=f"udpin:127.0.0.1:{self.gp}",
            signing_key=str(key_file(tmp_path, PASSPHRASE + "\n")),
            tlog=str(tlog) if tlog else None))
        self.server.start()
        self.closers = [self.server.stop, self.vehicle.close]
        assert self.server.vehicle_seen.wait(20), "no heartbeat from the vehicle peer"

    def add(self, thing):
        self.closers.insert(0, thing.close)
        return thing

    def close(self) -> None:
        for c in self.closers:
            c()


@pytest.fixture
def setup(tmp_path: Path):
    s = Setup(tmp_path)
    yield s
    s.close()


def wait_for(pred, timeout: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


def plan_b() -> list[MissionItem]:
    return one_task_mission(-7.0, 4.0)


def xy(items) -> list[tuple[int, int, int]]:
    return [(int(it.seq), int(it.x), int(it.y)) for it in items]


@pytest.mark.slow
def test_forged_uploads_change_nothing_signed_upload_accepted(setup: Setup) -> None:
    good = setup.add(SignedGcs(setup.gp, KEY))
    assert good.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1, 20)
    plan_a, plan_c = one_task_mission(5.0, 3.0), one_task_mission(2.0, -6.0)

    # a signed upload is accepted; keep its frames to replay them later
    sent: list[bytes] = []

    def send_keep(msg):
        sent.append(good.send(msg))

    assert upload(good, send_keep, plan_a) == 0  # MAV_MISSION_ACCEPTED
    assert xy(setup.server.plan(0)) == xy(plan_a)
    assert upload(good, good.send, plan_c) == 0
    plan_id = setup.server.opaque_id(0)
    assert xy(download(good, good.send)) == xy(plan_c)

    # the forgeries: no answer to any of them, nothing changes
    unsigned = setup.add(Gcs(setup.gp))
    wrong = setup.add(SignedGcs(setup.gp, WRONG_KEY, accept_unsigned=True))
    watch_from = len(good.msgs), len(unsigned.msgs), len(wrong.msgs)
    assert upload(unsigned, unsigned.conn.mav.send, plan_b(), ignored_after=3.0) is None
    assert upload(wrong, wrong.send, plan_b(), ignored_after=3.0) is None
    replayer = setup.add(RawSender(setup.gp))
    for frame in sent:  # the old plan_a upload, byte for byte
        replayer.send_raw(frame)
        time.sleep(0.05)
    time.sleep(1.5)
    for rec, start in zip((good, unsigned, wrong), watch_from):
        kinds = [m.get_type() for m in rec.msgs[start:]]
        assert "MISSION_REQUEST_INT" not in kinds and "MISSION_REQUEST" not in kinds
        assert "MISSION_ACK" not in kinds  # no ACCEPTED (nor any other) ack
    assert xy(setup.server.plan(0)) == xy(plan_c) and setup.server.opaque_id(0) == plan_id
    assert xy(download(good, good.send)) == xy(plan_c)
    # the fence and rally plans were not touched either
    assert setup.server.plan(1) == () and setup.server.plan(2) == ()

    refused = setup.server.signing.refusals()
    print("\nupload refusals:", refused)
    assert refused["MISSION_COUNT"]["unsigned"] >= 1
    assert refused["MISSION_COUNT"]["bad signature"] >= 1
    assert refused["MISSION_COUNT"]["replay"] >= 1
    assert refused["MISSION_ITEM_INT"]["replay"] == sum(1 for f in sent if f[7] == 73)  # msg id 73
    # and the ground station with the key is told, on STATUSTEXT
    assert wait_for(lambda: any(t.startswith("Signing: refused") for t in good.texts()), 10)


def test_unsigned_commands_never_reach_the_vehicle(setup: Setup) -> None:
    veh = setup.vehicle
    unsigned = setup.add(Gcs(setup.gp))
    wrong = setup.add(RawSender(setup.gp, source=(252, 190), key=WRONG_KEY))
    assert unsigned.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1, 20)
    mav = unsigned.conn.mav
    for sender in (mav.send, wrong.send):
        sender(mavlink.MAVLink_command_long_message(1, 1, MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        sender(mavlink.MAVLink_command_int_message(1, 1, 6, MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 1, 0, 0, 0, 0, 0, 0))
        sender(mavlink.MAVLink_command_long_message(1, 1, MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0))
        sender(mavlink.MAVLink_command_long_message(1, 1, MAV_CMD_DO_SET_MODE, 0, 1, 4, 4, 0, 0, 0, 0))
        sender(mavlink.MAVLink_set_mode_message(1, 1, 0))
        sender(mavlink.MAVLink_param_set_message(1, 1, b"COM_RC_IN_MODE", 1.0, 6))
        sender(mavlink.MAVLink_param_request_list_message(1, 1))
        sender(mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 3576, 5, 5, -10,
                                                                     0, 0, 0, 0, 0, 0, 0, 0))
        sender(mavlink.MAVLink_manual_control_message(1, 500, 0, 500, 0, 0))
        sender(mavlink.MAVLink_mission_clear_all_message(1, 1, 0))
    unsigned.conn.write(unknown_frame(packer(source=(250, 190))))
    # the positive control: the same command signed reaches the vehicle
    good = setup.add(SignedGcs(setup.gp, KEY))
    time.sleep(2.0)
    good.send(mavlink.MAVLink_command_long_message(1, 1, MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    good.conn.write(unknown_frame(packer(source=(250, 190), key=KEY, link_id=77)))
    setup_signing = mavlink.MAVLink_setup_signing_message(1, 1, list(KEY), signing_timestamp())
    good.send(setup_signing)
    at = len(good.msgs)
    good.send(mavlink.MAVLink_command_long_message(1, 1, MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0))
    ack = wait_after(good, at, lambda m: m.get_type() == "COMMAND_ACK" and m.command == MAV_CMD_MISSION_START, 10)
    assert ack is not None and ack.get_signed()  # answered, signed
    assert ack.result == mavlink.MAV_RESULT_DENIED, ack  # DENIED: the server holds no mission to start
    assert wait_for(lambda: veh.got("COMMAND_LONG"), 10)
    assert wait_for(lambda: veh.got("UNKNOWN_60123"), 10)
    time.sleep(0.5)
    arms = veh.got("COMMAND_LONG")
    assert len(arms) == 1 and arms[0].get_srcSystem() == 250 and arms[0].command == MAV_CMD_COMPONENT_ARM_DISARM
    assert len(veh.got("UNKNOWN_60123")) == 1
    for kind in ("COMMAND_INT", "SET_MODE", "PARAM_SET", "PARAM_REQUEST_LIST", "MANUAL_CONTROL",
                 "SET_POSITION_TARGET_LOCAL_NED", "MISSION_CLEAR_ALL", "SETUP_SIGNING"):
        assert veh.got(kind) == [], f"{kind} reached the vehicle"
    # MISSION_START unsigned (from 250 and 252) got no answer: the one ACK is the signed one's
    # (the server's udpin link sends to every ground station, so `unsigned` sees it too)
    starts = [m for m in unsigned.msgs if m.get_type() == "COMMAND_ACK" and m.command == MAV_CMD_MISSION_START]
    assert len(starts) == 1 and starts[0].target_system == 250
    # unsigned heartbeats of a ground station are telemetry: accepted and relayed
    assert veh.got("HEARTBEAT", lambda m: m.get_srcSystem() == 250)
    refused = setup.server.signing.refusals()
    print("\ncommand refusals:", refused)
    for kind in ("COMMAND_LONG", "COMMAND_INT", "SET_MODE", "PARAM_SET", "PARAM_REQUEST_LIST",
                 "MANUAL_CONTROL", "SET_POSITION_TARGET_LOCAL_NED", "MISSION_CLEAR_ALL"):
        assert refused[kind].get("unsigned", 0) >= 1 and refused[kind].get("bad signature", 0) >= 1, kind
    assert refused["COMMAND_LONG"]["unsigned"] == 3 and refused["COMMAND_LONG"]["bad signature"] == 3
    assert refused["UNKNOWN_60123"] == {"unsigned": 1}
    assert refused["SETUP_SIGNING"] == {"never accepted": 1}


def test_telemetry_still_reaches_a_ground_station_without_the_key(setup: Setup) -> None:
    plain = setup.add(Gcs(setup.gp))
    assert plain.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1
                      and m.type == 2, 20), "no vehicle heartbeat at the unsigned ground station"
    assert plain.wait(lambda m: m.get_type() == "ATTITUDE", 10)
    assert plain.wait(lambda m: m.get_type() == "MISSION_CURRENT", 10)
    # the vehicle's telemetry keeps flowing while the ground station's commands are refused
    t0 = time.monotonic()
    for _ in range(30):
        plain.command(MAV_CMD_REQUEST_MESSAGE, 42)
        time.sleep(0.07)
    at = len(plain.msgs)
    assert wait_after(plain, at, lambda m: m.get_type() == "ATTITUDE", 10) is not None
    assert wait_for(lambda: any(t.startswith("Signing: refused") for t in plain.texts()), 10)
    elapsed = time.monotonic() - t0
    msgs = list(plain.msgs)
    # everything the server sent was signed (relayed vehicle frames included)
    assert msgs and all(m.get_header().incompat_flags & 1 for m in msgs)
    verifier = Parser(SigningPolicy(KEY))
    try:
        assert all(verifier.feed(m.get_msgbuf()) is not None for m in msgs[:200])
    finally:
        verifier.close()
    # the commands got no answer; the warning came at most once per 5 s
    assert not [m for m in msgs if m.get_type() == "COMMAND_ACK"]
    warnings = [t for t in plain.texts() if t.startswith("Signing: refused")]
    assert 1 <= len(warnings) <= 1 + elapsed / 5.0
    assert setup.server.signing.refusals()["COMMAND_LONG"]["unsigned"] == 30
    print(f"\nunsigned GCS: {len(msgs)} messages received, all signed; 30 commands refused in "
          f"{elapsed:.1f} s, {len(warnings)} warning(s): {warnings}")


def test_warning_reaches_a_forger_that_sends_nothing_else(setup: Setup) -> None:
    """The refusal warning does not wait for an accepted message: a sender whose only frame
    was refused still gets the STATUSTEXT (the server's udpin link answers every peer)."""
    forger = setup.add(RawSender(setup.gp, source=(253, 190)))
    forger.send(arm())
    t0 = time.monotonic()
    st = forger.wait_for(lambda m: m.get_type() == "STATUSTEXT", 15)
    assert st is not None and st.text == "Signing: refused 1 (COMMAND_LONG unsigned)"
    assert st.severity == 4 and st.get_header().incompat_flags & 1  # WARNING, signed
    assert setup.server.signing.last_refusal.source == (253, 190)
    print(f"\nwarning to a silent forger after {time.monotonic() - t0:.2f} s")


def test_the_key_appears_in_no_log_tlog_or_statustext(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    tlog = tmp_path / "flight.tlog"
    caplog.set_level(logging.DEBUG)
    s = Setup(tmp_path, tlog=tlog)
    try:
        good = s.add(SignedGcs(s.gp, KEY))
        assert good.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1, 20)
        assert upload(good, good.send, one_task_mission(3.0, 3.0)) == 0
        good.send(mavlink.MAVLink_setup_signing_message(1, 1, list(KEY), signing_timestamp()))
        forger = s.add(RawSender(s.gp, source=(251, 190)))
        forger.send(mavlink.MAVLink_mission_count_message(1, 1, 2, 0))
        forger.send(mavlink.MAVLink_setup_signing_message(1, 1, list(KEY), 0))
        assert wait_for(lambda: s.server.signing.refused_total >= 3, 10)
        assert wait_for(lambda: any(t.startswith("Signing") for t in good.texts()), 10)
        texts = good.texts()
        reprs = repr(s.server.signing) + repr(s.server.config) + str(s.server.signing.refusals())
    finally:
        s.close()
    assert_no_secret(caplog.text, "the log")
    for rec in caplog.records:
        assert_no_secret(rec.getMessage() + repr(rec.args), f"log record {rec.name}")
    assert_no_secret("\n".join(texts), "STATUSTEXT")
    assert_no_secret(reprs, "repr")
    data = tlog.read_bytes()
    assert data
    assert_no_secret(data, "the tlog")
    # the tlog reads back; refused frames are not in it
    log_conn = mavutil.mavlink_connection(str(tlog))
    kinds = []
    while (m := log_conn.recv_msg()) is not None:
        if m.get_type() != "BAD_DATA":
            kinds.append((m.get_type(), m.get_srcSystem()))
    log_conn.close()
    assert ("MISSION_ITEM_INT", 250) in kinds and ("HEARTBEAT", 1) in kinds
    assert ("MISSION_COUNT", 251) not in kinds and not [k for k in kinds if k[0] == "SETUP_SIGNING"]
    print(f"\ntlog: {len(kinds)} messages, no key, no refused frame")


def test_without_a_key_nothing_changes_but_setup_signing_is_not_relayed() -> None:
    vp, gp = free_udp_port(), free_udp_port()
    vehicle = VehiclePeer(vp)
    server = MissionServer(ServerConfig(vehicle=f"udpout:127.0.0.1:{vp}", gcs=f"udpin:127.0.0.1:{gp}"))
    server.start()
    gcs = None
    try:
        assert server.vehicle_seen.wait(20) and server.signing is None
        gcs = Gcs(gp)
        assert gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1, 20)
        assert upload(gcs, gcs.conn.mav.send, plan_b()) == 0  # unsigned, accepted
        gcs.conn.mav.send(mavlink.MAVLink_setup_signing_message(1, 1, list(KEY), signing_timestamp()))
        gcs.command(MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert wait_for(lambda: vehicle.got("COMMAND_LONG"), 10)
        time.sleep(0.3)
        assert vehicle.got("SETUP_SIGNING") == []  # the spec: never forwarded
        assert not any(m.get_header().incompat_flags & 1 for m in gcs.msgs)  # nothing signed
    finally:
        if gcs is not None:
            gcs.close()
        server.stop()
        vehicle.close()


# ---------------------------------------------------------------------------
# serve


def serve_cmd(*extra: str) -> list[str]:
    return [sys.executable, "-m", "mission_server", "serve", "--no-manager", "--state-dir", "none",
            "--tlog", "none", *extra]


@pytest.mark.parametrize("content, expected", [(None, "no such file"), ("", "empty"), ("dir", "is a directory")])
def test_serve_bad_key_file_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture, content, expected) -> None:
    from mission_server.commands.cli import main

    if content is None:
        path = tmp_path / "missing.key"
    elif content == "dir":
        path = tmp_path / "dir.key"
        path.mkdir()
    else:
        path = key_file(tmp_path, content)
    gp = free_udp_port()
    code = main(["serve", "--no-manager", "--state-dir", "none", "--tlog", "none", "--signing-key", str(path),
                 "--gcs", f"udpin:127.0.0.1:{gp}", "--vehicle", f"udpout:127.0.0.1:{free_udp_port()}",
                 "--duration", "0"])
    err = capsys.readouterr().err
    assert code == 2 and str(path) in err and expected in err


def test_serve_process_with_signing_key(tmp_path: Path) -> None:
    vp, gp = free_udp_port(), free_udp_port()
    kf = key_file(tmp_path, PASSPHRASE + "\n")
    missing = subprocess.run(serve_cmd("--signing-key", str(tmp_path / "nope.key"), "--duration", "0"),
                             cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert missing.returncode == 2 and str(tmp_path / "nope.key") in missing.stderr
    vehicle = VehiclePeer(vp)
    out_path, err_path = tmp_path / "serve.out", tmp_path / "serve.err"
    with open(out_path, "w") as out_f, open(err_path, "w") as err_f:
        proc = subprocess.Popen(serve_cmd("--signing-key", str(kf), "--vehicle", f"udpout:127.0.0.1:{vp}",
                                          "--gcs", f"udpin:127.0.0.1:{gp}", "--duration", "120",
                                          "--log-level", "DEBUG"),
                                cwd=ROOT, stdout=out_f, stderr=err_f)
    good = plain = None
    try:
        good = SignedGcs(gp, KEY)
        plain = Gcs(gp)
        assert good.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1, 60), \
            "no signed vehicle heartbeat from the serve process"
        assert upload(good, good.send, one_task_mission(4.0, 1.0)) == 0
        assert upload(plain, plain.conn.mav.send, plan_b(), ignored_after=3.0) is None
        assert xy(download(good, good.send)) == xy(one_task_mission(4.0, 1.0))
        assert all(m.get_header().incompat_flags & 1 for m in plain.msgs)
    finally:
        for c in (good, plain):
            if c is not None:
                c.close()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
        vehicle.close()
    out, err = out_path.read_text(), err_path.read_text()
    assert proc.returncode == 0, err[-2000:]
    assert "signing on the ground-station link" in err and "refused" in err
    assert_no_secret(out + err, "the serve output")


def test_a_frame_recorded_before_a_restart_is_a_replay_after_it(tmp_path: Path) -> None:
    """Stream timestamps live in the state directory, written before a signed command is
    acted on: a snapshot of the directory right after the upload is what a SIGKILL leaves."""
    import shutil

    from mission_server.mavlink.state_store import StateStore

    state = tmp_path / "state"
    vp, gp = free_udp_port(), free_udp_port()
    vehicle = VehiclePeer(vp)
    closers = [vehicle.close]

    def server(directory: Path) -> MissionServer:
        s = MissionServer(ServerConfig(vehicle=f"udpout:127.0.0.1:{vp}", gcs=f"udpin:127.0.0.1:{gp}",
                                       signing_key=str(key_file(tmp_path, PASSPHRASE + "\n")),
                                       state_dir=str(directory), tlog=None))
        s.start()
        closers.insert(0, s.stop)
        return s

    try:
        first = server(state)
        good = SignedGcs(gp, KEY)
        closers.insert(0, good.close)
        assert good.wait(lambda m: m.get_type() == "HEARTBEAT", 20)
        sent: list[bytes] = []
        plan_a = one_task_mission(5.0, 3.0)
        assert upload(good, lambda m: sent.append(good.send(m)), plan_a) == 0
        crashed = tmp_path / "crashed"
        shutil.copytree(state, crashed, ignore=shutil.ignore_patterns("*.lock", "lock"))
        streams = StateStore(crashed).load_signing_streams()
        assert streams and max(streams.values()) >= max(int.from_bytes(f[-12:-6], "little") for f in sent)
        first.stop()
        closers.remove(first.stop)
        good.close()
        closers.remove(good.close)

        second = server(crashed)
        assert xy(second.plan(0)) == xy(plan_a)
        second.set_plan(0, one_task_mission(-7.0, 4.0))  # so that a replayed upload would show
        replayer = RawSender(gp)
        closers.insert(0, replayer.close)
        for frame in sent:  # the recorded upload, byte for byte, after the "restart"
            replayer.send_raw(frame)
            time.sleep(0.05)
        assert wait_for(lambda: second.signing.refusals().get("MISSION_COUNT", {}).get("replay", 0) >= 1, 10)
        assert xy(second.plan(0)) == xy(plan_b())
        # the ground station with the key goes on as before
        again = SignedGcs(gp, KEY)
        closers.insert(0, again.close)
        assert again.wait(lambda m: m.get_type() == "HEARTBEAT", 20)
        assert upload(again, again.send, plan_a) == 0 and xy(second.plan(0)) == xy(plan_a)
    finally:
        for c in closers:
            c()
