"""Telemetry logs (``.tlog``) of everything the server's two links receive and send.

Format: the one QGroundControl, MAVProxy and pymavlink write and read. Each record is an
8-byte big-endian unsigned integer, the wall-clock time in microseconds since the Unix
epoch, followed by one raw MAVLink packet exactly as it was on the wire (MAVLink 2 header,
payload, CRC and, for a signed packet, its 13-byte signature)::

    record = struct.pack(">Q", usec) + packet

The two low bits of the timestamp, which pymavlink reserves for a link number (it masks
them off when it writes, ``int(time.time() * 1e6) & ~3``, and hands them back as
``msg._link`` when it reads), tell where the packet went (the times stay exact to 4 us):

====  ======================================================
0     received from the vehicle
1     sent to the vehicle (the server's own messages and relayed ground station messages)
2     received from a ground station
3     sent to the ground stations (relayed vehicle messages and the server's answers)
====  ======================================================

So a relayed message appears twice (received on one link, sent on the other).
``mavlogdump.py FILE.tlog`` and ``mavutil.mavlink_connection("FILE.tlog")`` read the file as
it is; ``msg._link`` separates the directions.

Never in the way of the relay
-----------------------------
:meth:`TlogWriter.packet` only appends to an in-memory list (no I/O, never raises); a
writer thread writes the list every ``flush_interval`` seconds with plain ``os.write`` (so a
SIGKILL loses at most that much) and syncs the file when it is closed. A failed write (a
full disk) is logged once, reported once through ``on_error``, and the file is cut back to
its last complete record; the relay goes on, later batches are tried again, and logging
resumes by itself when space is back. Beyond ``max_pending_bytes`` of unwritten data (a
stalled disk) new packets are dropped and counted.

Secrets
-------
``SETUP_SIGNING`` (message id 256) carries a signing key in clear: it is never written,
whichever link or direction it passes.
"""

from __future__ import annotations

import logging
import os
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path

from mission_server.mavlink.links import mavlink

log = logging.getLogger(__name__)

__all__ = [
    "TlogError",
    "TlogWriter",
    "LINK_VEHICLE",
    "LINK_GCS",
    "DIRECTION_CODES",
    "SECRET_MESSAGE_IDS",
    "packet_message_id",
]

LINK_VEHICLE = 0
LINK_GCS = 1
DIRECTION_CODES = {(LINK_VEHICLE, "in"): 0, (LINK_VEHICLE, "out"): 1,
                   (LINK_GCS, "in"): 2, (LINK_GCS, "out"): 3}
"""(link, direction) -> the value of the timestamp's two low bits."""
SECRET_MESSAGE_IDS = frozenset({mavlink.MAVLINK_MSG_ID_SETUP_SIGNING})
_HEADER = struct.Struct(">Q")


class TlogError(RuntimeError):
    """The log file cannot be opened; names the file and why."""

    def __init__(self, path: str | Path, reason: str) -> None:
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"cannot open the telemetry log {self.path}: {reason}")


def packet_message_id(raw: bytes) -> int | None:
    """The message id in a raw MAVLink 1 or 2 packet, None when it is not one."""
    if len(raw) >= 12 and raw[0] == mavlink.PROTOCOL_MARKER_V2:
        return raw[7] | (raw[8] << 8) | (raw[9] << 16)
    if len(raw) >= 8 and raw[0] == mavlink.PROTOCOL_MARKER_V1:
        return raw[5]
    return None


class TlogWriter:
    """Append-only ``.tlog`` writer fed from any thread (see the module docstring).

    ::

        writer = TlogWriter("flight.tlog").start()      # raises TlogError
        link.on_packet = writer.sink(LINK_VEHICLE)       # on_packet(direction, raw_bytes)
        ...
        writer.close()                                   # drains, syncs, closes
    """

    def __init__(self, path: str | Path, *, flush_interval: float = 0.2,
                 max_pending_bytes: int = 16 << 20, clock: Callable[[], float] = time.time,
                 on_error: Callable[[str], None] | None = None) -> None:
        if not float(flush_interval) > 0:
            raise ValueError(f"flush_interval must be > 0 s, got {flush_interval!r}")
        self.path = Path(path).expanduser()
        self.flush_interval = float(flush_interval)
        self.max_pending_bytes = int(max_pending_bytes)
        self.on_error = on_error
        self._clock = clock
        self._lock = threading.Lock()
        self._pending: list[bytes] = []
        self._pending_bytes = 0
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._fd: int | None = None
        self._good_size = 0
        self._failing = False
        self._warned_full = False
        self._warned_drop = False
        self.written = 0
        """Records written to the file."""
        self.dropped = 0
        """Records lost (failed writes, or over ``max_pending_bytes``)."""
        self.filtered = 0
        """Packets never logged on purpose (SETUP_SIGNING, not MAVLink)."""

    # ------------------------------------------------------------------ life cycle
    def start(self) -> TlogWriter:
        if self._fd is not None:
            return self
        if self.path.exists() and not (self.path.is_file() or self.path.is_char_device()):
            raise TlogError(self.path, "not a regular file")  # a directory, a FIFO (would block)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        except OSError as exc:
            raise TlogError(self.path, exc.strerror or str(exc)) from exc
        self._fd = fd
        try:
            self._good_size = os.fstat(fd).st_size
        except OSError:
            self._good_size = 0
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="tlog-writer", daemon=True)
        self._thread.start()
        log.info("telemetry log: %s", self.path)
        return self

    def close(self, timeout: float = 5.0) -> None:
        """Write what is pending, sync and close (idempotent)."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        fd, self._fd = self._fd, None
        if fd is not None:
            self._write_pending(fd)
            try:
                os.fsync(fd)
            except OSError:
                pass
            os.close(fd)

    def __enter__(self) -> TlogWriter:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ feeding
    def sink(self, link: int) -> Callable[[str, bytes], None]:
        """A ``on_packet(direction, raw_bytes)`` callback for one link (LINK_VEHICLE or
        LINK_GCS); ``direction`` is ``"in"`` (received) or ``"out"`` (sent)."""
        if link not in (LINK_VEHICLE, LINK_GCS):
            raise ValueError(f"link must be LINK_VEHICLE (0) or LINK_GCS (1), got {link!r}")

        def on_packet(direction: str, raw: bytes) -> None:
            self.packet(link, direction, raw)

        return on_packet

    def packet(self, link: int, direction: str, raw: bytes) -> None:
        """Queue one packet seen on ``link`` in ``direction``; never blocks, never raises."""
        try:
            code = DIRECTION_CODES[(link, direction)]
            msg_id = packet_message_id(raw)
            if msg_id is None or msg_id in SECRET_MESSAGE_IDS:
                self.filtered += 1
                return
            usec = (int(self._clock() * 1e6) & ~3) | code
            record = _HEADER.pack(usec) + bytes(raw)
            with self._lock:
                if self._pending_bytes + len(record) > self.max_pending_bytes:
                    self.dropped += 1
                    warn = not self._warned_drop
                    self._warned_drop = True
                else:
                    self._pending.append(record)
                    self._pending_bytes += len(record)
                    warn = False
            if warn:
                log.warning("telemetry log %s: writing falls behind, packets are dropped", self.path)
        except Exception:  # the relay must never notice the log
            log.debug("telemetry log: packet not logged", exc_info=True)

    # ------------------------------------------------------------------ writer thread
    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self.flush_interval)
            self._wake.clear()
            fd = self._fd
            if fd is not None:
                self._write_pending(fd)

    def _write_pending(self, fd: int) -> None:
        with self._lock:
            batch, self._pending, self._pending_bytes = self._pending, [], 0
        if not batch:
            return
        data = memoryview(b"".join(batch))
        try:
            while data:
                n = os.write(fd, data)
                data = data[n:]
        except OSError as exc:
            self.dropped += len(batch)
            self._fail(fd, exc)
            return
        self._good_size += sum(len(r) for r in batch)
        self.written += len(batch)
        if self._failing:
            self._failing = False
            log.info("telemetry log %s: writing again", self.path)

    def _fail(self, fd: int, exc: OSError) -> None:
        try:  # no half record: readers would have to resynchronise
            os.ftruncate(fd, self._good_size)
        except OSError:
            pass
        self._failing = True
        if self._warned_full:
            return
        self._warned_full = True
        why = exc.strerror or str(exc)
        log.warning("telemetry log %s: cannot write (%s); the server goes on without it and "
                    "retries", self.path, why)
        if self.on_error is not None:
            try:
                self.on_error(f"tlog not written: {why}")
            except Exception:
                log.debug("telemetry log: on_error failed", exc_info=True)
