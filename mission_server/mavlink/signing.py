"""MAVLink 2 message signing on the ground-station link.

What a server with a key does (the MAVLink signing spec, "Message Signing"):

* everything it sends to the ground station is signed: its own messages and the vehicle
  messages it relays (:meth:`LinkSigning.sign` re-signs ready-made frames);
* from the ground station it accepts a message when its signature verifies with the key and
  its timestamp is newer than the last one of its stream ``(link id, system, component)``
  (a new stream: not more than one minute behind the local clock). Unsigned, badly signed
  and replayed messages are refused, except the telemetry-type messages of
  :data:`DEFAULT_UNSIGNED` (HEARTBEAT, RADIO_STATUS, RADIO), which are accepted even
  unsigned so that a ground station without the key still appears on the link and keeps
  receiving telemetry. Mission, command, parameter, ``SET_*`` and other commanding
  messages can never be accepted unsigned (:data:`COMMANDING_PREFIXES`,
  :data:`COMMANDING_MESSAGES`); SETUP_SIGNING is never accepted at all (the spec forbids
  forwarding it, and it carries a key).

The checks are pymavlink's: :meth:`pymavlink.mavutil.mavfile.setup_signing`, the
``allow_unsigned_callback`` and ``MAVLink.check_signature`` of the generated dialect
(signature = the first 48 bits of SHA-256(secret key + frame + link id + timestamp),
timestamps in 10 us since 2015-01-01 UTC). :class:`LinkSigning` wraps them to close three
gaps of that code:

1. ``check_signature`` stores the frame's timestamp as the stream's before comparing the
   signature, so one forged frame with a large timestamp would make every later genuine
   frame of that stream look like a replay. The spec says the stream timestamp must never
   move for an incorrectly signed frame: the wrapper restores it.
2. ``decode`` returns frames of message ids the dialect does not know without any
   signature check: the wrapper checks them (with ``check_signature``) and refuses them
   unless they are correctly signed.
3. the local timestamp only moves forward with sent and received frames; the spec wants it
   to follow the clock (``max(clock, last timestamp)``), which is what makes a replayed
   frame of a new stream older than one minute fail. The wrapper advances it.

A refused frame never leaves pymavlink's parser (robust parsing turns it into BAD_DATA,
which :class:`~mission_server.mavlink.links.MavlinkLink` drops), so no code downstream of
the link, a telemetry log included, ever sees it. :meth:`SigningPolicy.admit` is a second
gate the server applies to every message from the ground station.

Keys. A key file holds either 64 hexadecimal digits (the 32-byte secret) or a passphrase,
turned into the secret by SHA-256 exactly as MAVProxy's ``signing setup PASSPHRASE`` does,
so a MAVProxy or pymavlink ground station set up with the same passphrase talks to the
server. The key never appears in logs, STATUSTEXT, exception messages or ``repr``; a short
fingerprint (first 8 hex digits of SHA-256 of the secret) identifies it.

Re-signing a ready-made MAVLink 2 frame sets the "signed" incompatibility flag, which is
covered by the frame's CRC (X.25 / CRC-16-MCRF4XX over the bytes after the magic byte plus
the message's CRC_EXTRA byte). That CRC is affine over GF(2): for two inputs of equal
length, ``crc(a xor d) = crc(a) xor crc(d) xor crc(0...0)``. Setting the flag is ``xor d``
with ``d`` all zero except the flag byte, so the new CRC is the old one xor a constant that
depends only on the payload length; no CRC_EXTRA is needed (frames of unknown messages can
be re-signed too) and a frame whose CRC was wrong stays wrong.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
import stat
import struct
import threading
import time
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pymavlink import mavutil

mavlink = mavutil.mavlink  # the MAVLink 2 dialect (mission_server/__init__.py); links imports this module

log = logging.getLogger(__name__)

__all__ = [
    "SigningError",
    "SigningPolicy",
    "LinkSigning",
    "Refusal",
    "DEFAULT_UNSIGNED",
    "COMMANDING_PREFIXES",
    "COMMANDING_MESSAGES",
    "KEY_BYTES",
    "load_signing_key",
    "key_from_passphrase",
    "signing_timestamp",
    "strip_signature",
    "key_fingerprint",
    "message_name",
]

KEY_BYTES = 32
SIGNING_EPOCH = 1420070400
"""2015-01-01 00:00:00 UTC in Unix seconds: the origin of signing timestamps."""
TIMESTAMP_UNITS_PER_SECOND = 100_000
"""Signing timestamps count 10 us units."""
NEW_STREAM_WINDOW = 6_000_000
"""A new stream's first timestamp may lag the local one by at most this (one minute)."""

DEFAULT_UNSIGNED = frozenset({"HEARTBEAT", "RADIO_STATUS", "RADIO"})
"""Telemetry-type messages accepted from the ground station even unsigned: a heartbeat
(so that a ground station without the key still shows up) and the radio link reports
that telemetry radios inject unsigned (the spec's suggestion)."""

COMMANDING_PREFIXES = ("MISSION_", "COMMAND_", "PARAM_", "SET_", "FENCE_", "RALLY_", "LOG_",
                       "GIMBAL_MANAGER_SET", "GIMBAL_DEVICE_SET", "MOUNT_", "DIGICAM_")
COMMANDING_MESSAGES = frozenset({
    "SETUP_SIGNING", "MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE", "REQUEST_DATA_STREAM",
    "FILE_TRANSFER_PROTOCOL", "GPS_INJECT_DATA", "GPS_RTCM_DATA", "SERIAL_CONTROL",
    "V2_EXTENSION", "TUNNEL", "PLAY_TUNE", "PLAY_TUNE_V2", "FOLLOW_TARGET", "LANDING_TARGET",
    "GPS_INPUT", "HIL_GPS", "HIL_STATE", "HIL_STATE_QUATERNION", "HIL_SENSOR",
    "HIL_CONTROLS", "HIL_ACTUATOR_CONTROLS", "CHANGE_OPERATOR_CONTROL", "AUTH_KEY",
    "SAFETY_SET_ALLOWED_AREA", "SECURE_COMMAND", "LED_CONTROL", "DEVICE_OP_WRITE",
    "REMOTE_LOG_BLOCK_STATUS", "ADSB_VEHICLE", "ODOMETRY",
    "VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE", "ATT_POS_MOCAP",
    "GLOBAL_VISION_POSITION_ESTIMATE", "VICON_POSITION_ESTIMATE", "DISTANCE_SENSOR",
    "OBSTACLE_DISTANCE",
})
"""Messages that change what the vehicle does or believes: never accepted unsigned, even
when named in ``allow_unsigned``."""

REASON_UNSIGNED = "unsigned"
REASON_BAD_SIGNATURE = "bad signature"
REASON_REPLAY = "replay"
REASON_STALE = "stale timestamp"
REASON_NEVER = "never accepted"


class SigningError(ValueError):
    """A signing key or signing setting that cannot be used; the message names the file
    or the setting, never the key."""


# ---------------------------------------------------------------------------
# keys


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte secret of a passphrase: SHA-256 of its UTF-8 bytes (for ASCII
    passphrases the same as MAVProxy's ``signing setup``)."""
    if not isinstance(passphrase, str) or not passphrase:
        raise SigningError("a signing passphrase must be a non-empty string")
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def load_signing_key(path: str | os.PathLike[str]) -> bytes:
    """The 32-byte signing secret stored in the file ``path``.

    The file holds one line: 64 hexadecimal digits (optionally prefixed ``0x``) are the
    secret itself; anything else is a passphrase (surrounding whitespace removed), hashed
    with SHA-256 as MAVProxy's ``signing setup`` does. Raises :class:`SigningError` naming
    the file when it is missing, unreadable, empty, not text, several lines, a hex string of
    the wrong length, or the all-zero key (which means "signing off" in SETUP_SIGNING).
    A file readable by other users gets a logged warning."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except IsADirectoryError:
        raise SigningError(f"signing key file {p}: is a directory, expected a file holding "
                           f"64 hex digits or a passphrase") from None
    except FileNotFoundError:
        raise SigningError(f"signing key file {p}: no such file") from None
    except OSError as exc:
        raise SigningError(f"signing key file {p}: cannot read it ({exc.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise SigningError(f"signing key file {p}: not text; expected 64 hex digits or a "
                           f"passphrase on one line") from None
    text = text.strip()
    if not text:
        raise SigningError(f"signing key file {p}: empty; expected 64 hex digits or a passphrase")
    if "\n" in text or "\r" in text:
        raise SigningError(f"signing key file {p}: holds several lines; expected one line "
                           f"(64 hex digits or a passphrase)")
    digits = text[2:] if text[:2].lower() == "0x" else text
    if _is_hex(digits) and len(digits) == 2 * KEY_BYTES:
        key = bytes.fromhex(digits)
    elif _is_hex(digits) and len(digits) >= KEY_BYTES:
        raise SigningError(f"signing key file {p}: looks like a hex key but has {len(digits)} "
                           f"digits, a key has {2 * KEY_BYTES}")
    else:
        key = key_from_passphrase(text)
    if key == bytes(KEY_BYTES):
        raise SigningError(f"signing key file {p}: the all-zero key means 'signing off' in "
                           f"MAVLink; choose another key")
    _warn_if_shared(p)
    return key


def _is_hex(text: str) -> bool:
    return bool(text) and all(c in "0123456789abcdefABCDEF" for c in text)


def _warn_if_shared(p: Path) -> None:
    try:
        mode = p.stat().st_mode
    except OSError:
        return
    if mode & (stat.S_IRGRP | stat.S_IROTH):
        log.warning("signing key file %s is readable by other users (mode %03o); "
                    "`chmod 600 %s` keeps it private", p, stat.S_IMODE(mode), p)


def signing_timestamp(now: float | None = None) -> int:
    """The signing timestamp of the Unix time ``now`` (default: the clock): 10 us units
    since 2015-01-01 UTC."""
    t = time.time() if now is None else float(now)
    return int(max(t - SIGNING_EPOCH, 0.0) * TIMESTAMP_UNITS_PER_SECOND)


def key_fingerprint(key: bytes) -> str:
    """First 8 hex digits of SHA-256 of the secret: tells keys apart, reveals nothing
    a signed frame does not already."""
    return hashlib.sha256(bytes(key)).hexdigest()[:8]


# ---------------------------------------------------------------------------
# frames


@functools.lru_cache(maxsize=256)
def _flag_crc_delta(payload_len: int) -> int:
    """crc(d) xor crc(0...0) for d = the CRC input of a MAVLink 2 frame with a payload of
    ``payload_len`` bytes (9 header bytes, the payload, the CRC_EXTRA byte) that is zero
    except the signed flag in the incompat byte (index 1)."""
    n = 9 + payload_len + 1
    d = bytearray(n)
    d[1] = mavlink.MAVLINK_IFLAG_SIGNED
    return mavlink.x25crc(bytes(d)).crc ^ mavlink.x25crc(bytes(n)).crc


def _toggle_signed_flag(core: bytearray) -> None:
    """Flip the signed flag of a MAVLink 2 frame without signature (``core`` = header,
    payload and CRC) and fix its CRC (see the module docstring)."""
    plen = core[1]
    core[2] ^= mavlink.MAVLINK_IFLAG_SIGNED
    crc = struct.unpack_from("<H", core, mavlink.HEADER_LEN_V2 + plen)[0] ^ _flag_crc_delta(plen)
    struct.pack_into("<H", core, mavlink.HEADER_LEN_V2 + plen, crc)


def strip_signature(frame: bytes) -> bytes:
    """A signed MAVLink 2 frame with its signature removed and the signed flag cleared
    (CRC fixed): what the spec asks a telemetry log to keep. Other frames unchanged."""
    buf = bytes(frame)
    if (len(buf) < mavlink.HEADER_LEN_V2 + 2 or buf[0] != mavlink.PROTOCOL_MARKER_V2
            or not buf[2] & mavlink.MAVLINK_IFLAG_SIGNED):
        return buf
    end = mavlink.HEADER_LEN_V2 + buf[1] + 2
    if len(buf) < end:
        return buf
    core = bytearray(buf[:end])
    _toggle_signed_flag(core)
    return bytes(core)


@dataclass(frozen=True)
class _Frame:
    signed: bool
    source: tuple[int, int]
    msg_id: int


def _frame_header(buf: bytes | bytearray) -> _Frame:
    if len(buf) >= mavlink.HEADER_LEN_V2 and buf[0] == mavlink.PROTOCOL_MARKER_V2:
        return _Frame(bool(buf[2] & mavlink.MAVLINK_IFLAG_SIGNED), (buf[5], buf[6]),
                      buf[7] | (buf[8] << 8) | (buf[9] << 16))
    if len(buf) >= mavlink.HEADER_LEN_V1:
        return _Frame(False, (buf[3], buf[4]), buf[5])
    return _Frame(False, (0, 0), -1)


def message_name(msg_id: int) -> str:
    """The dialect's name of a message id, ``UNKNOWN_<id>`` when it has none."""
    cls = mavlink.mavlink_map.get(msg_id)
    return cls.msgname if cls is not None else f"UNKNOWN_{msg_id}"


# ---------------------------------------------------------------------------
# policy


@dataclass(frozen=True)
class Refusal:
    """One refused message: its type, why, and its source (system, component)."""

    kind: str
    reason: str
    source: tuple[int, int]


class SigningPolicy:
    """What the server accepts from the ground station when signing is on, and the
    counts of what it refused.

    ``key``: the 32-byte secret. ``allow_unsigned``: message names accepted without a
    valid signature (default :data:`DEFAULT_UNSIGNED`); commanding messages are rejected
    here with :class:`SigningError`. ``warn_interval``: seconds between two refusal
    warnings (STATUSTEXT and log). ``link_id``: the link id of outgoing signatures.

    One policy may be attached to several links (:meth:`attach`); the counts then cover
    them all. Thread-safe.
    """

    def __init__(self, key: bytes, *, allow_unsigned: Iterable[str] = DEFAULT_UNSIGNED,
                 warn_interval: float = 5.0, link_id: int = 0, origin: str = "") -> None:
        if not isinstance(key, (bytes, bytearray)) or len(key) != KEY_BYTES:
            raise SigningError(f"a signing key must be {KEY_BYTES} bytes")
        if bytes(key) == bytes(KEY_BYTES):
            raise SigningError("the all-zero signing key means 'signing off' in MAVLink")
        if isinstance(allow_unsigned, str):
            allow_unsigned = [allow_unsigned]
        names = frozenset(str(n).upper() for n in allow_unsigned)
        known = {cls.msgname for cls in mavlink.mavlink_map.values()}
        for name in sorted(names):
            if name not in known:
                raise SigningError(f"allow_unsigned: {name!r} is not a MAVLink message of the "
                                   f"dialect in use")
            if name in COMMANDING_MESSAGES or name.startswith(COMMANDING_PREFIXES):
                raise SigningError(f"allow_unsigned: {name} commands the vehicle and is never "
                                   f"accepted unsigned")
        if isinstance(warn_interval, bool) or not isinstance(warn_interval, (int, float)) \
                or not 0.0 <= float(warn_interval) <= 3600.0:
            raise SigningError(f"warn_interval must be a number of seconds in 0..3600, "
                               f"got {warn_interval!r}")
        if isinstance(link_id, bool) or not isinstance(link_id, int) or not 0 <= link_id <= 255:
            raise SigningError(f"link_id must be an integer 0..255, got {link_id!r}")
        self.__key = bytes(key)
        self.allow_unsigned = names
        self.warn_interval = float(warn_interval)
        self.link_id = link_id
        self.origin = origin
        self.fingerprint = key_fingerprint(self.__key)
        self._lock = threading.Lock()
        self._refused: Counter[tuple[str, str]] = Counter()
        self._unsigned: Counter[tuple[str, str]] = Counter()
        self._signed: Counter[str] = Counter()
        self._pending: Counter[tuple[str, str]] = Counter()
        self._pending_sources: set[tuple[int, int]] = set()
        self._next_warning = float("-inf")
        self._last: Refusal | None = None

    @classmethod
    def from_file(cls, path: str | os.PathLike[str], **kwargs: Any) -> SigningPolicy:
        """A policy with the key of ``path`` (:func:`load_signing_key`)."""
        return cls(load_signing_key(path), origin=str(path), **kwargs)

    @property
    def secret_key(self) -> bytes:
        """The 32-byte secret (handed to pymavlink; never log it)."""
        return self.__key

    def __repr__(self) -> str:
        where = f", file={self.origin!r}" if self.origin else ""
        return (f"SigningPolicy(key=<secret {self.fingerprint}>{where}, "
                f"allow_unsigned={sorted(self.allow_unsigned)})")

    __str__ = __repr__

    def __reduce__(self) -> Any:  # never pickle the key into a file or a queue by accident
        raise TypeError("a SigningPolicy holds a secret key and cannot be pickled")

    # -- decisions -----------------------------------------------------------
    def allows_unsigned(self, kind: str) -> bool:
        """True when a message of this type is accepted without a valid signature."""
        return kind in self.allow_unsigned

    def admit(self, msg: Any) -> bool:
        """The server's gate for a decoded message from the ground station: a message whose
        signature pymavlink verified (``msg.get_signed()``), or an unsigned one of
        :attr:`allow_unsigned`. SETUP_SIGNING is never admitted. A refusal is counted."""
        kind = msg.get_type()
        source = (int(msg.get_srcSystem()), int(msg.get_srcComponent()))
        if kind == "SETUP_SIGNING":
            self.record_refusal(kind, REASON_NEVER, source)
            return False
        if msg.get_signed() or self.allows_unsigned(kind):
            return True
        self.record_refusal(kind, REASON_UNSIGNED, source)
        return False

    # -- counts ------------------------------------------------------------
    def record_refusal(self, kind: str, reason: str, source: tuple[int, int]) -> None:
        with self._lock:
            self._refused[(kind, reason)] += 1
            self._pending[(kind, reason)] += 1
            self._pending_sources.add(source)
            self._last = Refusal(kind, reason, source)
        log.debug("signing: refused %s from %d/%d (%s)", kind, source[0], source[1], reason)

    def _record_unsigned(self, kind: str, reason: str) -> None:
        with self._lock:
            self._unsigned[(kind, reason)] += 1

    def _record_signed(self, kind: str) -> None:
        with self._lock:
            self._signed[kind] += 1

    def refusals(self) -> dict[str, dict[str, int]]:
        """Refused messages so far: ``{message type: {reason: count}}``; reasons are
        ``unsigned``, ``bad signature``, ``replay``, ``stale timestamp``, ``never accepted``."""
        with self._lock:
            out: dict[str, dict[str, int]] = {}
            for (kind, reason), n in sorted(self._refused.items()):
                out.setdefault(kind, {})[reason] = n
            return out

    @property
    def refused_total(self) -> int:
        with self._lock:
            return sum(self._refused.values())

    def accepted_unsigned(self) -> dict[str, dict[str, int]]:
        """Messages of :attr:`allow_unsigned` accepted without a valid signature."""
        with self._lock:
            out: dict[str, dict[str, int]] = {}
            for (kind, reason), n in sorted(self._unsigned.items()):
                out.setdefault(kind, {})[reason] = n
            return out

    def accepted_signed(self) -> dict[str, int]:
        """Correctly signed messages accepted, by type."""
        with self._lock:
            return dict(sorted(self._signed.items()))

    @property
    def last_refusal(self) -> Refusal | None:
        with self._lock:
            return self._last

    def take_warning(self, now: float) -> str | None:
        """When messages were refused since the last warning and ``warn_interval`` seconds
        have passed (``now``: any monotonic clock): log them and return a STATUSTEXT text
        (at most 50 characters) for the ground station; otherwise None."""
        with self._lock:
            if not self._pending or now < self._next_warning:
                return None
            self._next_warning = now + self.warn_interval
            pending, self._pending = self._pending, Counter()
            sources, self._pending_sources = self._pending_sources, set()
        total = sum(pending.values())
        (kind, reason), _ = pending.most_common(1)[0]
        detail = ", ".join(f"{n} {k} ({r})" for (k, r), n in pending.most_common())
        who = ", ".join(f"{s}/{c}" for s, c in sorted(sources))
        log.warning("signing: refused %d message(s) from the ground station link (from %s): %s",
                    total, who, detail)
        for text in (f"Signing: refused {total} ({kind} {reason})",
                     f"Signing: refused {total} ({kind})",
                     f"Signing: refused {total} unsigned/forged msgs"):
            if len(text) <= 50:
                return text
        return f"Signing: refused {total}"[:50]

    # -- pymavlink ---------------------------------------------------------
    def attach(self, conn: Any) -> LinkSigning:
        """Turn signing on for a pymavlink connection (``mavutil.mavfile``): see
        :class:`LinkSigning`."""
        return LinkSigning(self, conn)


class LinkSigning:
    """Signing on one pymavlink connection, following a :class:`SigningPolicy`.

    Sets up pymavlink's signing (``setup_signing`` with the key, the policy's link id, a
    timestamp from the clock and an ``allow_unsigned_callback``) and wraps the parser's
    ``decode`` and ``check_signature`` (see the module docstring). :meth:`sign` signs
    ready-made frames for sending.
    """

    def __init__(self, policy: SigningPolicy, conn: Any) -> None:
        self.policy = policy
        self.unsignable = 0
        """Frames :meth:`sign` could not sign (and that were therefore not sent)."""
        conn.setup_signing(policy.secret_key, sign_outgoing=True,
                           allow_unsigned_callback=self._allow_unsigned,
                           initial_timestamp=signing_timestamp(), link_id=policy.link_id)
        mav = conn.mav
        self._mav = mav
        self._decode = mav.decode
        self._check = mav.check_signature
        mav.decode = self._decode_frame
        mav.check_signature = self._check_signature
        self._frame = _Frame(False, (0, 0), -1)
        self._check_reason = REASON_UNSIGNED

    def __repr__(self) -> str:
        return f"LinkSigning({self.policy!r})"

    @property
    def timestamp(self) -> int:
        """The link's current signing timestamp."""
        return int(self._mav.signing.timestamp)

    def streams(self) -> dict[str, int]:
        """The last accepted timestamp of every incoming stream, ``"link/system/component"``
        -> 10 us units (what :meth:`restore` takes back after a restart)."""
        return {f"{l}/{s}/{c}": int(t) for (l, s, c), t in dict(self._mav.signing.stream_timestamps).items()}

    def restore(self, streams: Mapping[str, int]) -> None:
        """Take back :meth:`streams` saved before a restart: a frame at or before a stream's
        saved timestamp is a replay, and the link's own timestamp moves past every one of
        them (the spec: timestamps never go back)."""
        sig = self._mav.signing
        for name, stamp in streams.items():
            try:
                link, system, comp = (int(v) for v in str(name).split("/"))
            except ValueError:
                continue
            key = (link, system, comp)
            sig.stream_timestamps[key] = max(int(stamp), int(sig.stream_timestamps.get(key, 0)))
        if streams:
            sig.timestamp = max(int(sig.timestamp), max(int(v) for v in streams.values()) + 1)

    def _advance_clock(self) -> None:
        sig = self._mav.signing
        sig.timestamp = max(int(sig.timestamp), signing_timestamp())

    # -- receive -----------------------------------------------------------
    def _decode_frame(self, msgbuf: bytearray) -> Any:
        self._advance_clock()
        frame = _frame_header(msgbuf)
        self._frame = frame
        self._check_reason = REASON_BAD_SIGNATURE if frame.signed else REASON_UNSIGNED
        if frame.msg_id == mavlink.MAVLINK_MSG_ID_SETUP_SIGNING:
            self.policy.record_refusal("SETUP_SIGNING", REASON_NEVER, frame.source)
            raise mavlink.MAVError("SETUP_SIGNING is never accepted on a signing link")
        msg = self._decode(msgbuf)  # pymavlink: signature, timestamp, allow_unsigned_callback
        if frame.msg_id not in mavlink.mavlink_map:
            # pymavlink returns unknown messages before looking at their signature
            ok = frame.signed and len(msgbuf) > mavlink.MAVLINK_SIGNATURE_BLOCK_LEN \
                and self._check_signature(msgbuf, frame.source[0], frame.source[1])
            if not ok:
                self.policy.record_refusal(msg.get_type(), self._check_reason, frame.source)
                raise mavlink.MAVError("Invalid signature")
            msg._signed = True
            msg._link_id = msgbuf[-mavlink.MAVLINK_SIGNATURE_BLOCK_LEN]
        if msg.get_signed():
            self.policy._record_signed(msg.get_type())
        return msg

    def _check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        sig = self._mav.signing
        link_id = msgbuf[-mavlink.MAVLINK_SIGNATURE_BLOCK_LEN]
        stamp = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
        stream = (link_id, src_system, src_component)
        known = stream in sig.stream_timestamps
        before = sig.stream_timestamps.get(stream)
        if self._check(msgbuf, src_system, src_component):
            return True
        # pymavlink moved the stream's timestamp before comparing the signature: undo it
        if known:
            sig.stream_timestamps[stream] = before
        else:
            sig.stream_timestamps.pop(stream, None)
        if known and before is not None and stamp <= before:
            self._check_reason = REASON_REPLAY
        elif not known and stamp + NEW_STREAM_WINDOW < int(sig.timestamp):
            self._check_reason = REASON_STALE
        else:
            self._check_reason = REASON_BAD_SIGNATURE
        return False

    def _allow_unsigned(self, mav: Any, msg_id: int) -> bool:
        kind = message_name(msg_id)
        reason = self._check_reason if self._frame.signed else REASON_UNSIGNED
        if self.policy.allows_unsigned(kind):
            self.policy._record_unsigned(kind, reason)
            return True
        self.policy.record_refusal(kind, reason, self._frame.source)
        return False

    # -- send --------------------------------------------------------------
    def sign(self, frame: bytes | bytearray) -> bytes | None:
        """``frame`` (one MAVLink 2 or 1 frame, signed or not) signed with the key, with the
        link's next timestamp; None when it cannot be signed (not a complete frame, or a
        MAVLink 1 frame of a message the dialect does not know). A MAVLink 1 frame becomes
        a MAVLink 2 frame; an already signed frame gets a new signature."""
        buf = bytes(frame)
        core: bytearray
        if len(buf) >= mavlink.HEADER_LEN_V2 + 2 and buf[0] == mavlink.PROTOCOL_MARKER_V2:
            end = mavlink.HEADER_LEN_V2 + buf[1] + 2
            if len(buf) < end:
                self.unsignable += 1
                return None
            core = bytearray(buf[:end])
            if not core[2] & mavlink.MAVLINK_IFLAG_SIGNED:
                _toggle_signed_flag(core)
        elif len(buf) >= mavlink.HEADER_LEN_V1 + 2 and buf[0] == mavlink.PROTOCOL_MARKER_V1:
            plen, seq, sysid, compid, msg_id = buf[1], buf[2], buf[3], buf[4], buf[5]
            cls = mavlink.mavlink_map.get(msg_id)
            if cls is None or len(buf) < mavlink.HEADER_LEN_V1 + plen + 2:
                self.unsignable += 1
                return None
            core = bytearray(struct.pack("<BBBBBBBHB", mavlink.PROTOCOL_MARKER_V2, plen,
                                         mavlink.MAVLINK_IFLAG_SIGNED, 0,
                                         seq, sysid, compid, msg_id, 0))
            core += buf[mavlink.HEADER_LEN_V1:mavlink.HEADER_LEN_V1 + plen]
            crc = mavlink.x25crc(bytes(core[1:]))
            crc.accumulate(bytes([cls.crc_extra]))
            core += struct.pack("<H", crc.crc)
        else:
            self.unsignable += 1
            return None
        self._advance_clock()
        holder = mavlink.MAVLink_message(0, "SIGNING")
        holder._msgbuf = core
        holder.sign_packet(self._mav)  # pymavlink: link id, timestamp, SHA-256 signature
        return bytes(holder._msgbuf)
