"""MAVLink FTP (https://mavlink.io/en/services/ftp.html) for a vehicle with no files.

QGroundControl 4.3+ first asks an ArduPilot vehicle for its parameters as a file
(``@PARAM/param.pck``, OpenFileRO over FILE_TRANSFER_PROTOCOL) and, while it waits, ignores the
PARAM_VALUEs of that component; without an answer it retries for about 15-20 s before it falls back
to PARAM_REQUEST_LIST. A NAK with FileNotFound makes it fall back at once. :func:`reply` answers
every request that names a file or directory that way, ends sessions with an ACK (none is ever
open) and refuses the rest: what a vehicle with an empty file system says.

The payload (251 bytes): seq_number u16, session u8, opcode u8, size u8, req_opcode u8,
burst_complete u8, padding u8, offset u32, data[239]; the reply's seq_number is the request's + 1.
"""

from __future__ import annotations

import struct

HEADER = struct.Struct("<HBBBBBBI")
PAYLOAD_SIZE = 251

# opcodes
TERMINATE_SESSION, RESET_SESSIONS = 1, 2
LIST_DIRECTORY, OPEN_FILE_RO, READ_FILE, CREATE_FILE, WRITE_FILE, REMOVE_FILE = 3, 4, 5, 6, 7, 8
CREATE_DIRECTORY, REMOVE_DIRECTORY, OPEN_FILE_WO, TRUNCATE_FILE, RENAME, CALC_FILE_CRC32, BURST_READ_FILE = (
    9, 10, 11, 12, 13, 14, 15)
ACK, NAK = 128, 129

# NAK error codes
FAIL, INVALID_SESSION, UNKNOWN_COMMAND, FILE_NOT_FOUND = 1, 4, 7, 10

_BY_PATH = {LIST_DIRECTORY, OPEN_FILE_RO, CREATE_FILE, REMOVE_FILE, CREATE_DIRECTORY, REMOVE_DIRECTORY,
            OPEN_FILE_WO, TRUNCATE_FILE, RENAME, CALC_FILE_CRC32}
_BY_SESSION = {READ_FILE, WRITE_FILE, BURST_READ_FILE}


def reply(request: bytes) -> bytes | None:
    """The reply payload to an FTP request payload (None for a reply, or a payload too short)."""
    if len(request) < HEADER.size:
        return None
    seq, session, opcode, _size, _req, _burst, _pad, offset = HEADER.unpack_from(request)
    if opcode in (ACK, NAK):
        return None
    if opcode in (TERMINATE_SESSION, RESET_SESSIONS):
        kind, data = ACK, b""
    elif opcode in _BY_PATH:
        kind, data = NAK, bytes([FILE_NOT_FOUND])
    elif opcode in _BY_SESSION:
        kind, data = NAK, bytes([INVALID_SESSION])
    else:
        kind, data = NAK, bytes([UNKNOWN_COMMAND])
    head = HEADER.pack((seq + 1) & 0xFFFF, session, kind, len(data), opcode, 0, 0, offset)
    return (head + data).ljust(PAYLOAD_SIZE, b"\x00")
