"""Thin wrapper over pymavlink ``mavutil`` connections, MAVLink 2 only.

* :class:`MavlinkLink` opens a connection from a URL string (``udpin:HOST:PORT``,
  ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:...``, serial paths: whatever
  :func:`pymavlink.mavutil.mavlink_connection` accepts), receives without blocking, sends
  messages under any source (system, component) id with one sequence counter per source,
  and relays raw frames unchanged.
* The installed pymavlink dialects predate the plan-id extension fields
  (``MISSION_ACK.opaque_id``, ``MISSION_COUNT.opaque_id``, ``MISSION_CURRENT.mission_id`` /
  ``fence_id`` / ``rally_points_id``). Extension fields do not enter the CRC_EXTRA, so
  :func:`mission_ack`, :func:`mission_count` and :func:`mission_current` build messages
  with those fields appended, and :func:`extension_fields` reads them from a received frame.
  pymavlink receivers without the fields simply ignore the extra bytes.
"""

from __future__ import annotations

import logging
import select
import struct
from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, Any

from pymavlink import mavutil

mavlink = mavutil.mavlink
"""The pymavlink dialect module in use: MAVLink 2, which ``mission_server/__init__.py`` chose
before pymavlink was imported."""

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from mission_server.mavlink.signing import SigningPolicy

__all__ = [
    "mavlink",
    "LinkError",
    "MavlinkLink",
    "MISSION_PROTOCOL_TYPES",
    "mission_ack",
    "mission_count",
    "mission_current",
    "extension_fields",
    "encode",
]

MISSION_PROTOCOL_TYPES = frozenset(
    {
        "MISSION_COUNT",
        "MISSION_REQUEST_LIST",
        "MISSION_REQUEST",
        "MISSION_REQUEST_INT",
        "MISSION_ITEM",
        "MISSION_ITEM_INT",
        "MISSION_ACK",
        "MISSION_CLEAR_ALL",
        "MISSION_SET_CURRENT",
        "MISSION_REQUEST_PARTIAL_LIST",
        "MISSION_WRITE_PARTIAL_LIST",
    }
)
"""Messages of the mission protocol that the server answers itself (GCS side)."""


class LinkError(RuntimeError):
    """A connection could not be opened."""


# ---------------------------------------------------------------------------
# messages with the plan-id extension fields


class _MissionAckExt(mavlink.MAVLink_mission_ack_message):
    fieldnames = ["target_system", "target_component", "type", "mission_type", "opaque_id"]
    ordered_fieldnames = fieldnames
    fieldtypes = ["uint8_t", "uint8_t", "uint8_t", "uint8_t", "uint32_t"]
    unpacker = struct.Struct("<BBBBI")

    def __init__(self, target_system: int, target_component: int, type: int,
                 mission_type: int = 0, opaque_id: int = 0) -> None:
        super().__init__(target_system, target_component, type, mission_type)
        self._fieldnames = _MissionAckExt.fieldnames
        self.opaque_id = opaque_id

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        payload = self.unpacker.pack(self.target_system, self.target_component, self.type,
                                     self.mission_type, self.opaque_id)
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)


class _MissionCountExt(mavlink.MAVLink_mission_count_message):
    fieldnames = ["target_system", "target_component", "count", "mission_type", "opaque_id"]
    ordered_fieldnames = ["count", "target_system", "target_component", "mission_type", "opaque_id"]
    fieldtypes = ["uint8_t", "uint8_t", "uint16_t", "uint8_t", "uint32_t"]
    unpacker = struct.Struct("<HBBBI")

    def __init__(self, target_system: int, target_component: int, count: int,
                 mission_type: int = 0, opaque_id: int = 0) -> None:
        super().__init__(target_system, target_component, count, mission_type)
        self._fieldnames = _MissionCountExt.fieldnames
        self.opaque_id = opaque_id

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        payload = self.unpacker.pack(self.count, self.target_system, self.target_component,
                                     self.mission_type, self.opaque_id)
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)


class _MissionCurrentExt(mavlink.MAVLink_mission_current_message):
    fieldnames = ["seq", "total", "mission_state", "mission_mode",
                  "mission_id", "fence_id", "rally_points_id"]
    ordered_fieldnames = fieldnames
    fieldtypes = ["uint16_t", "uint16_t", "uint8_t", "uint8_t", "uint32_t", "uint32_t", "uint32_t"]
    unpacker = struct.Struct("<HHBBIII")

    def __init__(self, seq: int, total: int = 0, mission_state: int = 0, mission_mode: int = 0,
                 mission_id: int = 0, fence_id: int = 0, rally_points_id: int = 0) -> None:
        super().__init__(seq, total, mission_state, mission_mode)
        self._fieldnames = _MissionCurrentExt.fieldnames
        self.mission_id = mission_id
        self.fence_id = fence_id
        self.rally_points_id = rally_points_id

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        payload = self.unpacker.pack(self.seq, self.total, self.mission_state, self.mission_mode,
                                     self.mission_id, self.fence_id, self.rally_points_id)
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)


def mission_ack(target_system: int, target_component: int, result: int, mission_type: int,
                opaque_id: int = 0) -> Any:
    """MISSION_ACK with ``opaque_id`` (the id of the new plan in the final ACK of an upload)."""
    return _MissionAckExt(target_system, target_component, int(result), int(mission_type),
                          int(opaque_id) & 0xFFFFFFFF)


def mission_count(target_system: int, target_component: int, count: int, mission_type: int,
                  opaque_id: int = 0) -> Any:
    """MISSION_COUNT with ``opaque_id`` (the id of the plan being downloaded)."""
    return _MissionCountExt(target_system, target_component, int(count), int(mission_type),
                            int(opaque_id) & 0xFFFFFFFF)


def mission_current(seq: int, total: int, mission_state: int, mission_mode: int,
                    mission_id: int, fence_id: int, rally_points_id: int) -> Any:
    """MISSION_CURRENT with the three plan ids."""
    return _MissionCurrentExt(int(seq), int(total), int(mission_state), int(mission_mode),
                              int(mission_id) & 0xFFFFFFFF, int(fence_id) & 0xFFFFFFFF,
                              int(rally_points_id) & 0xFFFFFFFF)


_EXTENSIONS = {
    "MISSION_ACK": (_MissionAckExt.unpacker, _MissionAckExt.ordered_fieldnames),
    "MISSION_COUNT": (_MissionCountExt.unpacker, _MissionCountExt.ordered_fieldnames),
    "MISSION_CURRENT": (_MissionCurrentExt.unpacker, _MissionCurrentExt.ordered_fieldnames),
}


def extension_fields(msg: Any) -> dict[str, int]:
    """All fields of a received MISSION_ACK / MISSION_COUNT / MISSION_CURRENT, including the
    plan-id extensions this pymavlink does not decode (missing trailing bytes read as 0).
    Other messages give their ordinary fields."""
    if msg.get_type() not in _EXTENSIONS:
        return {name: getattr(msg, name) for name in msg.get_fieldnames()}
    unpacker, names = _EXTENSIONS[msg.get_type()]
    if all(hasattr(msg, name) for name in names):  # built here, not received
        return {name: getattr(msg, name) for name in names}
    buf = bytes(msg.get_msgbuf())
    if len(buf) < 2:
        return {name: getattr(msg, name, 0) for name in names}
    if buf[:1] == b"\xfd":
        payload = buf[10:10 + buf[1]]
    else:
        payload = buf[6:6 + buf[1]]
    payload = payload[: unpacker.size].ljust(unpacker.size, b"\x00")
    return dict(zip(names, unpacker.unpack(payload)))


def encode(msg: Any, source_system: int, source_component: int, seq: int = 0) -> bytes:
    """Pack ``msg`` into a MAVLink 2 frame with the given source ids and sequence number."""
    encoder = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
    encoder.seq = seq & 0xFF
    return bytes(msg.pack(encoder))


# ---------------------------------------------------------------------------
# links


class MavlinkLink:
    """One MAVLink 2 connection opened from a URL string.

    ``source_system``/``source_component`` are the ids of messages sent with :meth:`send`
    when no other source is given. Receiving never blocks; use :func:`wait_readable` to sleep
    until data arrives. A ``udpin`` link sends to every peer heard from in the last
    ``udp_timeout`` seconds (the most recent one is always kept).

    ``on_packet(direction, raw_bytes)``, when set, sees every packet as it is on the wire:
    ``"in"`` for each decoded message received (BAD_DATA excluded), ``"out"`` for each frame
    written (not called when a ``udpin`` link has no peer yet). It must be quick and must not
    raise (e.g. :meth:`mission_server.mavlink.tlog.TlogWriter.sink`); exceptions are logged and ignored.

    ``signing`` (a :class:`~mission_server.mavlink.signing.SigningPolicy`) turns MAVLink 2 signing
    on: every frame written is signed (relayed ones too), and :meth:`recv` returns only the
    messages the policy accepts (correctly signed with a fresh timestamp, or unsigned of a
    type it allows); the others are dropped inside pymavlink's parser and counted.
    """

    on_packet: Callable[[str, bytes], None] | None = None

    def __init__(self, url: str, source_system: int, source_component: int, name: str = "",
                 udp_timeout: float = 10.0, signing: SigningPolicy | None = None) -> None:
        self.url = url
        self.name = name or url
        self.source = (int(source_system), int(source_component))
        try:
            self._conn = mavutil.mavlink_connection(
                url, source_system=self.source[0], source_component=self.source[1],
                autoreconnect=True, udp_timeout=udp_timeout,
            )
        except Exception as exc:  # pymavlink raises bare OSError / ValueError / SerialException
            raise LinkError(f"cannot open MAVLink connection {url!r}: {exc}") from exc
        self._encoders: dict[tuple[int, int], Any] = {}
        self.closed = False
        self.signing = signing
        """The :class:`~mission_server.mavlink.signing.SigningPolicy` of this link, or None."""
        self._signer = signing.attach(self._conn) if signing is not None else None

    @property
    def signer(self) -> Any:
        """The link's :class:`~mission_server.mavlink.signing.LinkSigning` (stream timestamps), or None."""
        return self._signer

    # -- receive -----------------------------------------------------------
    def recv(self, max_messages: int = 200) -> list[Any]:
        """Up to ``max_messages`` messages already received (BAD_DATA dropped), never blocks."""
        out: list[Any] = []
        for _ in range(max_messages):  # bounded even if every frame fails to decode
            if self.closed:
                break
            try:
                msg = self._conn.recv_msg()
            except OSError as exc:  # socket trouble: try again on the next call
                log.debug("%s: receive error: %s", self.name, exc)
                break
            except Exception as exc:  # a frame pymavlink fails to decode (already consumed)
                log.debug("%s: undecodable frame: %s", self.name, exc)
                continue
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                continue
            if self.on_packet is not None:
                self._tell_packet("in", bytes(msg.get_msgbuf()))
            out.append(msg)
        return out

    def fileno(self) -> int | None:
        fd = getattr(self._conn, "fd", None)
        if fd is None:
            port = getattr(self._conn, "port", None)
            if port is not None and hasattr(port, "fileno"):
                try:
                    return port.fileno()
                except Exception:
                    return None
        return fd

    # -- send --------------------------------------------------------------
    def send(self, msg: Any, source: tuple[int, int] | None = None) -> None:
        """Pack and send ``msg`` as ``source`` (system, component), default :attr:`source`."""
        src = self.source if source is None else (int(source[0]), int(source[1]))
        encoder = self._encoders.get(src)
        if encoder is None:
            encoder = mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
            self._encoders[src] = encoder
        buf = bytes(msg.pack(encoder))
        encoder.seq = (encoder.seq + 1) % 256
        self.send_raw(buf)

    def send_raw(self, buf: bytes) -> None:
        """Write one ready-made frame (a relayed message) unchanged; with signing, signed
        first (a frame that cannot be signed is not sent)."""
        if self.closed:
            return
        if self._signer is not None:
            signed = self._signer.sign(buf)
            if signed is None:
                log.debug("%s: frame not sent: cannot sign it", self.name)
                return
            buf = signed
        try:
            self._conn.write(buf)
        except Exception as exc:  # a closed peer or a full buffer must not stop the server
            log.debug("%s: send error: %s", self.name, exc)
            return
        if self.on_packet is not None and not (getattr(self._conn, "udp_server", False)
                                               and not getattr(self._conn, "clients", True)):
            self._tell_packet("out", bytes(buf))

    def _tell_packet(self, direction: str, raw: bytes) -> None:
        try:
            self.on_packet(direction, raw)  # type: ignore[misc]
        except Exception:
            log.exception("%s: on_packet hook failed", self.name)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self._conn.close()
            except Exception:
                pass

    def __enter__(self) -> MavlinkLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def wait_readable(links: Iterable[MavlinkLink], timeout: float) -> None:
    """Sleep until one of ``links`` has data or ``timeout`` seconds pass."""
    fds = [fd for fd in (link.fileno() for link in links) if fd is not None]
    if not fds:
        select.select([], [], [], max(0.0, timeout))
        return
    try:
        select.select(fds, [], [], max(0.0, timeout))
    except (OSError, ValueError):
        pass


def message_names(msgs: Sequence[Any]) -> list[str]:
    """Types of a list of messages (handy in logs and tests)."""
    return [m.get_type() for m in msgs]
