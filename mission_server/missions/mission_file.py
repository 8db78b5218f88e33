"""What the mission file formats share: the loaded mission, its rows, the conversion to the
protocol's items, the limits on hostile files, and the error.

A :class:`MissionFile` holds three lists of :class:`~mission_server.missions.items.MissionItem`
(mission, fence, rally) exactly as the server's mission protocol stores an upload (*_INT
global frames, lat/lon in degE7, ``seq`` = index from 0, ``current`` = 0), the home position
and the extension data. The readers of :mod:`~mission_server.missions.plan_file` (.plan) and
:mod:`~mission_server.missions.wpl_file` (QGC WPL 110) both go through :class:`WaypointRow`
(degrees, float or *_INT frames) and :func:`to_mavlink_items`; both read the file with
:func:`read_text` and raise :class:`MissionFileError`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from mission_server.missions.items import COMMANDS, MissionItem, MissionType
from mission_server.missions.spec_settings import MovingObstacle

__all__ = [
    "MissionFileError",
    "MissionFile",
    "WaypointRow",
    "read_text",
    "to_mavlink_items",
    "from_mavlink_items",
    "items_equal",
]

#: float global frames -> their *_INT twins (the protocol stores the *_INT ones)
FLOAT_TO_INT_FRAME = {mavlink.MAV_FRAME_GLOBAL: mavlink.MAV_FRAME_GLOBAL_INT,
                      mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT: mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                      mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT: mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT}
INT_TO_FLOAT_FRAME = {v: k for k, v in FLOAT_TO_INT_FRAME.items()}
#: frames whose x / y are lat / lon
GLOBAL_FRAMES_FLOAT_OR_INT = frozenset(FLOAT_TO_INT_FRAME) | frozenset(INT_TO_FLOAT_FRAME)
#: the fence plan's commands: polygon vertices and circles, inclusion and exclusion
FENCE_COMMANDS = frozenset({mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                            mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION,
                            mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION})

#: Limits on broken or hostile files (see :mod:`mission_server.missions.files`).
MAX_FILE_BYTES = 16 * 1024 * 1024
MAX_JSON_DEPTH = 64
MAX_ITEMS = 65535
_MAX_MESSAGE = 300


class MissionFileError(ValueError):
    """A mission file that cannot be read or written: ``path``, ``key`` (where in the file,
    may be empty) and ``message``; ``str(e) == "path: key: message"``."""

    def __init__(self, path: str | Path, message: str, key: str = "") -> None:
        message = " ".join(str(message).split())  # one line, and not a whole file's worth of it
        if len(message) > _MAX_MESSAGE:
            message = message[: _MAX_MESSAGE - 4] + " ..."
        self.path = str(path)
        self.key = key
        self.message = message
        super().__init__(f"{self.path}: {key + ': ' if key else ''}{message}")


@dataclass(frozen=True)
class WaypointRow:
    """One item as the files write it: lat / lon in degrees (or param 5 / 6 for frames
    without a position), altitude (param 7), float or *_INT frame."""

    frame: int
    command: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    lat: float = 0.0
    lon: float = 0.0
    alt: float = 0.0
    autocontinue: int = 1


@dataclass
class MissionFile:
    """A loaded mission: the three plans as the server stores them, home, and extensions.

    ``extras``: top-level keys of a .plan this module does not interpret (kept as they are);
    ``moving_obstacles``: the ``mtlObstacles`` extension; ``notes``: what was ignored;
    ``format``: ``"plan"`` or ``"wpl"``.
    """

    mission: list[MissionItem]
    fence: list[MissionItem] = field(default_factory=list)
    rally: list[MissionItem] = field(default_factory=list)
    home: tuple[float, float, float] | None = None
    extras: dict[str, Any] = field(default_factory=dict)
    moving_obstacles: tuple[MovingObstacle, ...] = ()
    notes: list[str] = field(default_factory=list)
    source: str = ""
    format: str = ""

    def items(self, mission_type: int) -> list[MissionItem]:
        return {MissionType.MISSION: self.mission, MissionType.FENCE: self.fence,
                MissionType.RALLY: self.rally}[MissionType(mission_type)]


def _degE7(value: float, what: str, seq: int) -> int:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"item {seq}: {what} is not a finite number ({value!r})")
    limit = 90.0 if what == "latitude" else 180.0
    if abs(v) > limit:
        raise ValueError(f"item {seq}: {what} {v:.7g} deg is out of range [-{limit:g}, {limit:g}]")
    return int(round(v * 1e7))


def to_mavlink_items(rows: Iterable[WaypointRow], mission_type: int) -> list[MissionItem]:
    """Rows (degrees, float or *_INT frames) -> MissionItems as the protocol stores them.

    ``seq`` = index from 0; frames 0 / 3 / 10 -> 5 / 6 / 11; lat / lon of global frames ->
    degE7 (rounded); for other frames params 5 / 6 are rounded to integers (NaN -> 0), and a
    NaN param 7 becomes 0 unless the command lets it be NaN (the reserved param 7 of the
    camera items QGroundControl writes as null).
    Raises ValueError for a global frame whose lat / lon is not finite.
    """
    out = []
    for seq, r in enumerate(rows):
        frame = FLOAT_TO_INT_FRAME.get(int(r.frame), int(r.frame))
        if int(r.frame) in GLOBAL_FRAMES_FLOAT_OR_INT:
            x, y = _degE7(r.lat, "latitude", seq), _degE7(r.lon, "longitude", seq)
        else:
            x = int(round(r.lat)) if math.isfinite(r.lat) else 0
            y = int(round(r.lon)) if math.isfinite(r.lon) else 0
        z = float(r.alt)
        spec = COMMANDS.get(int(r.command))
        if math.isnan(z) and int(r.frame) not in GLOBAL_FRAMES_FLOAT_OR_INT and (spec is None or 7 not in spec.nan_ok):
            z = 0.0
        out.append(MissionItem(
            seq=seq, frame=frame, command=int(r.command), current=0, autocontinue=int(r.autocontinue),
            param1=float(r.param1), param2=float(r.param2), param3=float(r.param3), param4=float(r.param4),
            x=x, y=y, z=z, mission_type=int(mission_type),
        ))
    return out


def from_mavlink_items(items: Iterable[MissionItem], *, float_frames: bool = True) -> list[WaypointRow]:
    """MissionItems -> rows in degrees; ``float_frames`` maps 5 / 6 / 11 back to 0 / 3 / 10."""
    out = []
    for it in items:
        glob = it.frame in GLOBAL_FRAMES_FLOAT_OR_INT
        frame = INT_TO_FLOAT_FRAME.get(it.frame, it.frame) if float_frames else it.frame
        out.append(WaypointRow(
            frame=frame, command=it.command, param1=it.param1, param2=it.param2, param3=it.param3,
            param4=it.param4, lat=it.x / 1e7 if glob else float(it.x), lon=it.y / 1e7 if glob else float(it.y),
            alt=it.z, autocontinue=it.autocontinue,
        ))
    return out


def items_equal(a: Sequence[MissionItem], b: Sequence[MissionItem]) -> bool:
    """Item lists equal field by field, NaN equal to NaN (MissionItem == says NaN != NaN)."""
    if len(a) != len(b):
        return False
    for x, y in zip(a, b):
        for name, u in x.to_dict().items():
            v = getattr(y, name)
            if isinstance(u, float) and isinstance(v, float) and math.isnan(u) and math.isnan(v):
                continue
            if u != v:
                return False
    return True


def read_text(p: Path, what: str = "mission") -> str:
    """The UTF-8 text of a file (a BOM dropped); MissionFileError when it cannot be read, is
    bigger than MAX_FILE_BYTES, or is not UTF-8 (with the line and column of the first bad byte)."""
    try:
        if p.is_dir():
            raise MissionFileError(p, f"is a directory, not a {what} file")
        size = p.stat().st_size
        if size > MAX_FILE_BYTES:
            raise MissionFileError(p, f"is {size} bytes, more than {MAX_FILE_BYTES}: not a {what} file?")
        with p.open("rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise MissionFileError(p, "no such file") from None
    except (OSError, ValueError) as e:  # permissions, a NUL in the name, a name too long ...
        if isinstance(e, MissionFileError):
            raise
        reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        raise MissionFileError(p, f"cannot read the file: {reason}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise MissionFileError(p, f"is more than {MAX_FILE_BYTES} bytes: not a {what} file?")
    bom = 3 if raw.startswith(b"\xef\xbb\xbf") else 0
    try:
        return raw[bom:].decode("utf-8")
    except UnicodeDecodeError as e:
        at = e.start + bom
        line = raw.count(b"\n", 0, at) + 1
        column = at - (raw.rfind(b"\n", 0, at) + 1) + 1
        raise MissionFileError(p, f"not UTF-8 text: byte 0x{raw[at]:02x} at line {line}, column {column}") from None


def cut_text(value: Any, limit: int = 60) -> str:
    """``value`` as one line of at most ``limit`` characters, for messages."""
    text = " ".join(str(value).split())
    return text if len(text) <= limit else text[: limit - 4] + " ..."
