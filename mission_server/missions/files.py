"""Mission files: QGroundControl ``.plan`` (JSON) and QGC WPL 110 text (with a fence file).

Both load into a :class:`MissionFile`: three lists of
:class:`~mission_server.missions.items.MissionItem` (mission, fence, rally) exactly as the
server's mission protocol stores an upload (*_INT global frames, lat/lon in degE7, ``seq`` =
index from 0, ``current`` = 0), the home position (lat, lon, alt) when the file has one, and
the extension data. The same mission written in both formats loads into the same lists.

.plan (QGroundControl JSON, ``fileType: Plan``)
    ``mission.items``: ``SimpleItem`` entries (``command``, ``frame``, ``params`` [p1..p4,
    lat deg, lon deg, alt]; ``null`` params are NaN, ``autoContinue``). ``ComplexItem``
    (survey, corridor scan, structure scan) is refused: it is a pattern QGroundControl
    expands only when it uploads. ``mission.plannedHomePosition`` [lat, lon, alt] is the home.
    ``geoFence.polygons`` [{inclusion, polygon [[lat, lon], ...]}] become 5001 / 5002 vertex
    items (p1 = vertex count, frame 5, z 0), then ``geoFence.circles``
    [{inclusion, circle {center [lat, lon], radius}}] 5003 / 5004 items (p1 = radius), in
    that order (QGroundControl's upload order; a fence plan that interleaves circles and
    polygons is saved in that order). ``rallyPoints.points`` [[lat, lon, alt]] become 5100
    items (frame 6, relative altitude). Float global frames in the file (0, 3, 10) map to
    their *_INT twins (5, 6, 11); saving maps them back.

    Extension: a top-level ``"mtlObstacles"`` list of moving obstacles, which MAVLink fence
    plans cannot express (QGroundControl keeps unknown top-level keys out of its way)::

        "mtlObstacles": [{"name": "M1", "polygon": [[lat, lon], ...], "velocity": [v_east, v_north]}]

    polygon at planning time 0 in degrees, velocity in m/s (see
    :class:`~mission_server.missions.translation.MovingObstacle`).

QGC WPL 110 (read with ``pymavlink.mavwp``)
    ``QGC WPL 110`` then one tab-separated line per item: INDEX CURRENT FRAME COMMAND P1 P2 P3
    P4 LAT LON ALT AUTOCONTINUE. Mission Planner (and QGroundControl's WPL export) write the
    home position as item 0; with ``wpl_home="auto"`` item 0 is taken as home when it is a
    NAV_WAYPOINT in MAV_FRAME_GLOBAL (0, absolute altitude) with params 1-4 all zero, the
    form those tools write; ``"yes"`` / ``"no"`` force the choice. The home item is removed
    and the other items renumbered from 0.

    The fence file has the same syntax (MAVProxy's ``fence save`` format): items 5001-5004
    in fence-plan order, and rally points (5100) may follow in the same file; 5000 (fence
    return point) is ignored. pymavlink's own ``save`` prints lat/lon with 6 decimals
    (~0.1 m), which does not round-trip degE7; :func:`save_wpl` writes the same layout with
    8 decimals.

``current`` is not kept (always 0): it is transfer state, not part of the plan.

Broken and hostile files raise :class:`MissionFileError` naming the file and where in it
(a key path such as ``mission.items[3].params[4]`` for a .plan, ``line 7`` for WPL), never
another exception: files over :data:`MAX_FILE_BYTES`, bytes that are not UTF-8 (line and
column given), JSON nested deeper than :data:`MAX_JSON_DEPTH`, duplicate JSON keys, integers
too long for a float (read as floats, so they fail the range checks by name), booleans
written as anything but ``true`` / ``false``, more than :data:`MAX_ITEMS` items in a plan
(MAVLink counts are 16-bit), lat / lon out of range. What the protocol refuses item by item
(commands, frames, params) is left to :func:`~mission_server.missions.items.validate_plan`.
"""

from __future__ import annotations

import json
import math
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import mission_server.mavlink.links  # noqa: F401  (sets up the MAVLink 2 dialect before mavwp)
from mission_server.missions.items import MissionItem, MissionType
from mission_server.missions.translation import MissionSpecError, MovingObstacle

from pymavlink import mavwp  # noqa: E402

__all__ = [
    "MissionFileError",
    "MissionFile",
    "WaypointRow",
    "load_mission_file",
    "load_plan_file",
    "load_wpl",
    "load_wpl_fence",
    "save_plan_file",
    "save_wpl",
    "plan_json",
    "to_mavlink_items",
    "from_mavlink_items",
    "items_equal",
]

FLOAT_TO_INT_FRAME = {0: 5, 3: 6, 10: 11}
INT_TO_FLOAT_FRAME = {v: k for k, v in FLOAT_TO_INT_FRAME.items()}
_GLOBAL_FLOAT_OR_INT = frozenset(FLOAT_TO_INT_FRAME) | frozenset(INT_TO_FLOAT_FRAME)
FRAME_MISSION = 2

CMD_NAV_WAYPOINT = 16
CMD_FENCE_RETURN_POINT = 5000
CMD_POLY_IN, CMD_POLY_OUT, CMD_CIRCLE_IN, CMD_CIRCLE_OUT = 5001, 5002, 5003, 5004
CMD_RALLY = 5100
FENCE_COMMANDS = frozenset({CMD_POLY_IN, CMD_POLY_OUT, CMD_CIRCLE_IN, CMD_CIRCLE_OUT})

#: Limits on broken or hostile files (see the module docstring).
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


# ----------------------------------------------------------------------------- conversion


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
    degE7 (rounded); for other frames params 5 / 6 are rounded to integers (NaN -> 0).
    Raises ValueError for a global frame whose lat / lon is not finite.
    """
    out = []
    for seq, r in enumerate(rows):
        frame = FLOAT_TO_INT_FRAME.get(int(r.frame), int(r.frame))
        if int(r.frame) in _GLOBAL_FLOAT_OR_INT:
            x, y = _degE7(r.lat, "latitude", seq), _degE7(r.lon, "longitude", seq)
        else:
            x = int(round(r.lat)) if math.isfinite(r.lat) else 0
            y = int(round(r.lon)) if math.isfinite(r.lon) else 0
        z = float(r.alt)
        if math.isnan(z) and int(r.frame) not in _GLOBAL_FLOAT_OR_INT:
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
        glob = it.frame in _GLOBAL_FLOAT_OR_INT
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


# ----------------------------------------------------------------------------- .plan


def _num(value: Any, path: Path, key: str, *, allow_null: bool = False) -> float:
    if value is None and allow_null:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise MissionFileError(path, f"expected a number, got {_short(value)}", key)
    return float(value)


def _int(value: Any, path: Path, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise MissionFileError(path, f"expected an integer, got {_short(value)}", key)
    return int(value)


def _bool(value: Any, path: Path, key: str) -> bool:
    """true / false (QGroundControl writes JSON booleans); 0 and 1 are taken too. Anything
    else is refused: a string "false" would otherwise read as true."""
    if isinstance(value, bool):
        return value
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    raise MissionFileError(path, f"expected true or false, got {_short(value)}", key)


def _list(value: Any, path: Path, key: str, what: str) -> list:
    """A JSON array (null or missing: empty), at most MAX_ITEMS long."""
    if value is None:
        return []
    if not isinstance(value, list):
        raise MissionFileError(path, f"expected a list of {what}, got {_kind(value)}", key)
    if len(value) > MAX_ITEMS:
        raise MissionFileError(path, f"{len(value)} entries is more than {MAX_ITEMS} (MAVLink counts are 16-bit)", key)
    return value


def _mapping(value: Any, path: Path, key: str) -> Mapping:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise MissionFileError(path, f"must be an object, got {_kind(value)}", key)
    return value


def _kind(value: Any) -> str:
    if isinstance(value, Mapping):
        return "an object"
    if isinstance(value, list):
        return f"a list of length {len(value)}"
    return _short(value)


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 4] + " ..."


def _latlon(value: Any, path: Path, key: str, n: int = 2) -> list[float]:
    if not isinstance(value, (list, tuple)) or len(value) < n:
        raise MissionFileError(path, f"expected [lat, lon{', alt' if n == 3 else ''}], got {_kind(value)}", key)
    out = [_num(v, path, f"{key}[{i}]") for i, v in enumerate(value[:n])]
    if not all(math.isfinite(v) for v in out):
        raise MissionFileError(path, f"[lat, lon{', alt' if n == 3 else ''}] must be finite, got {out}", key)
    if not (-90 <= out[0] <= 90 and -180 <= out[1] <= 180):
        raise MissionFileError(path, f"[lat, lon] = {out[:2]} out of range", key)
    return out


def _big_int(text: str) -> int | float:
    """JSON integers longer than 18 digits are read as floats (inf beyond the float range), so
    that they fail the checks by name instead of Python's int limits."""
    return int(text) if len(text) <= 19 else float(text)


class _DuplicateKey(ValueError):
    pass


def _unique_object(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise _DuplicateKey(k)
        out[k] = v
    return out


def _json_depth(data: Any) -> int:
    """Nesting depth of parsed JSON (iterative: safe on any input)."""
    deepest = 0
    stack = [(data, 1)]
    while stack:
        node, d = stack.pop()
        if isinstance(node, (dict, list)):
            deepest = max(deepest, d)
            if d > MAX_JSON_DEPTH:
                return d
            stack.extend((v, d + 1) for v in (node.values() if isinstance(node, dict) else node))
    return deepest


def _read_text(p: Path, what: str = "mission") -> str:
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


def _parse_json(text: str, p: Path) -> Any:
    try:
        data = json.loads(text, object_pairs_hook=_unique_object, parse_int=_big_int)
    except json.JSONDecodeError as e:
        raise MissionFileError(p, f"not valid JSON: {e.msg} at line {e.lineno}, column {e.colno}") from None
    except _DuplicateKey as e:
        raise MissionFileError(p, f"not a usable plan: duplicate key {str(e)!r} in a JSON object "
                                  "(which one counts is ambiguous)") from None
    except RecursionError:
        raise MissionFileError(p, f"not a usable plan: JSON nested deeper than {MAX_JSON_DEPTH} levels") from None
    except ValueError as e:
        raise MissionFileError(p, f"not valid JSON: {e}") from None
    if _json_depth(data) > MAX_JSON_DEPTH:
        raise MissionFileError(p, f"not a usable plan: JSON nested deeper than {MAX_JSON_DEPTH} levels")
    return data


def load_plan_file(path: str | Path) -> MissionFile:
    """Read a QGroundControl .plan file (see the module docstring). Raises MissionFileError."""
    p = Path(path)
    return plan_from_json(_parse_json(_read_text(p, "plan"), p), p)


def plan_from_json(data: Any, path: str | Path = "<plan>") -> MissionFile:
    """A MissionFile from the parsed JSON of a .plan file."""
    p = Path(path)
    if not isinstance(data, Mapping) or data.get("fileType") != "Plan":
        raise MissionFileError(p, "not a QGroundControl plan: expected a JSON object with \"fileType\": \"Plan\"")
    notes: list[str] = []
    mission = _mapping(data.get("mission"), p, "mission")
    rows: list[WaypointRow] = []
    raw_items = _list(mission.get("items"), p, "mission.items", "mission items")
    for i, it in enumerate(raw_items):
        key = f"mission.items[{i}]"
        if not isinstance(it, Mapping):
            raise MissionFileError(p, f"must be an object, got {_kind(it)}", key)
        kind = it.get("type", "SimpleItem")
        if kind == "ComplexItem":
            what = it.get("complexItemType", "complex item")
            raise MissionFileError(p, f"{_cut(what)} (ComplexItem) is not supported: it is a pattern QGroundControl "
                                      "expands on upload; upload it from QGroundControl, or replace it by simple "
                                      "waypoints", key)
        if kind != "SimpleItem":
            raise MissionFileError(p, f"unknown item type {_short(kind)} (expected SimpleItem)", f"{key}.type")
        for k in ("command", "params"):
            if k not in it:
                raise MissionFileError(p, "required key is missing", f"{key}.{k}")
        params = it["params"]
        if not isinstance(params, list) or len(params) != 7:
            raise MissionFileError(p, f"expected a list of 7 params, got {_kind(params)}", f"{key}.params")
        vals = [_num(v, p, f"{key}.params[{j}]", allow_null=True) for j, v in enumerate(params)]
        command = _int(it["command"], p, f"{key}.command")
        frame = _int(it.get("frame", 3), p, f"{key}.frame")
        if command in FENCE_COMMANDS or command == CMD_RALLY:
            raise MissionFileError(p, f"command {command} is a fence / rally item; put it in geoFence / rallyPoints",
                                   key)
        if frame in _GLOBAL_FLOAT_OR_INT:
            for j, (what, limit) in ((4, ("latitude", 90)), (5, ("longitude", 180))):
                if not math.isfinite(vals[j]):
                    raise MissionFileError(p, f"{what} must be a finite number in a global frame, got "
                                              f"{_short(params[j])}", f"{key}.params[{j}]")
                if abs(vals[j]) > limit:
                    raise MissionFileError(p, f"{what} {vals[j]:.7g} deg is out of range [-{limit}, {limit}]",
                                           f"{key}.params[{j}]")
        auto = _bool(it.get("autoContinue", True), p, f"{key}.autoContinue")
        rows.append(WaypointRow(frame, command, *vals[:4], lat=vals[4], lon=vals[5], alt=vals[6],
                                autocontinue=1 if auto else 0))
    try:
        mission_items = to_mavlink_items(rows, MissionType.MISSION)
    except ValueError as e:
        raise MissionFileError(p, str(e), "mission.items") from None

    home = None
    if mission.get("plannedHomePosition") is not None:
        home = tuple(_latlon(mission["plannedHomePosition"], p, "mission.plannedHomePosition", 3))

    fence_rows: list[WaypointRow] = []
    geofence = _mapping(data.get("geoFence"), p, "geoFence")
    for i, poly in enumerate(_list(geofence.get("polygons"), p, "geoFence.polygons", "polygons")):
        key = f"geoFence.polygons[{i}]"
        if not isinstance(poly, Mapping) or not isinstance(poly.get("polygon"), list):
            raise MissionFileError(p, "expected {inclusion, polygon: [[lat, lon], ...]}", key)
        verts = [_latlon(v, p, f"{key}.polygon[{j}]")
                 for j, v in enumerate(_list(poly["polygon"], p, f"{key}.polygon", "[lat, lon] vertices"))]
        if len(verts) < 3:
            raise MissionFileError(p, f"a fence polygon needs at least 3 vertices, got {len(verts)}", key)
        cmd = CMD_POLY_IN if _bool(poly.get("inclusion", True), p, f"{key}.inclusion") else CMD_POLY_OUT
        fence_rows += [WaypointRow(5, cmd, float(len(verts)), lat=la, lon=lo) for la, lo in verts]
    for i, circ in enumerate(_list(geofence.get("circles"), p, "geoFence.circles", "circles")):
        key = f"geoFence.circles[{i}]"
        c = circ.get("circle") if isinstance(circ, Mapping) else None
        if not isinstance(c, Mapping):
            raise MissionFileError(p, "expected {inclusion, circle: {center: [lat, lon], radius}}", key)
        la, lo = _latlon(c.get("center"), p, f"{key}.circle.center")
        r = _num(c.get("radius"), p, f"{key}.circle.radius")
        cmd = CMD_CIRCLE_IN if _bool(circ.get("inclusion", True), p, f"{key}.inclusion") else CMD_CIRCLE_OUT
        fence_rows.append(WaypointRow(5, cmd, r, lat=la, lon=lo))
    if len(fence_rows) > MAX_ITEMS:
        raise MissionFileError(p, f"{len(fence_rows)} fence items is more than {MAX_ITEMS} (MAVLink counts are 16-bit)",
                               "geoFence")
    if geofence.get("breachReturn") is not None:
        notes.append("geoFence.breachReturn ignored")
    rally_rows = []
    rp = _mapping(data.get("rallyPoints"), p, "rallyPoints")
    for i, pt in enumerate(_list(rp.get("points"), p, "rallyPoints.points", "[lat, lon, alt] points")):
        la, lo, al = _latlon(pt, p, f"rallyPoints.points[{i}]", 3)
        rally_rows.append(WaypointRow(6, CMD_RALLY, lat=la, lon=lo, alt=al))

    obstacles: tuple[MovingObstacle, ...] = ()
    raw_obs = data.get("mtlObstacles")
    if raw_obs is not None:
        if not isinstance(raw_obs, list):
            raise MissionFileError(p, "must be a list of {name, polygon, velocity}", "mtlObstacles")
        try:
            obstacles = tuple(MovingObstacle.from_mapping(o, f"mtlObstacles[{i}]") for i, o in enumerate(raw_obs))
        except MissionSpecError as e:
            raise MissionFileError(p, str(e)) from None
    known = {"fileType", "mission", "geoFence", "rallyPoints", "mtlObstacles", "version", "groundStation"}
    extras = {k: v for k, v in data.items() if k not in known}
    try:
        return MissionFile(mission_items, to_mavlink_items(fence_rows, MissionType.FENCE),
                           to_mavlink_items(rally_rows, MissionType.RALLY), home, extras, obstacles, notes,
                           str(p), "plan")
    except ValueError as e:
        raise MissionFileError(p, str(e)) from None


def _cut(value: Any, limit: int = 60) -> str:
    text = " ".join(str(value).split())
    return text if len(text) <= limit else text[: limit - 4] + " ..."


def _json_num(v: float) -> float | None:
    return None if math.isnan(v) else float(v)


def _fence_groups(fence: Sequence[MissionItem]) -> list[tuple[int, list[MissionItem]]]:
    """(command, items) per polygon or circle; raises ValueError on a broken vertex sequence."""
    out = []
    i = 0
    while i < len(fence):
        it = fence[i]
        if it.command in (CMD_POLY_IN, CMD_POLY_OUT):
            n = int(it.param1) if math.isfinite(it.param1) and float(it.param1).is_integer() else 0
            if n < 3 or i + n > len(fence) or any(v.command != it.command for v in fence[i:i + n]):
                raise ValueError(f"fence item {it.seq}: broken polygon (vertex count {it.param1!r})")
            out.append((it.command, list(fence[i:i + n])))
            i += n
        elif it.command in (CMD_CIRCLE_IN, CMD_CIRCLE_OUT):
            out.append((it.command, [it]))
            i += 1
        else:
            raise ValueError(f"fence item {it.seq}: command {it.command} is not a fence polygon or circle")
    return out


def plan_json(mission: Sequence[MissionItem], fence: Sequence[MissionItem] = (),
              rally: Sequence[MissionItem] = (), home: Sequence[float] | None = None,
              moving_obstacles: Sequence[MovingObstacle] = (), *, vehicle_type: int = 2) -> dict[str, Any]:
    """The .plan JSON object of three plans (raises ValueError for what a .plan cannot hold)."""
    items = []
    for it, row in zip(mission, from_mavlink_items(mission)):
        glob = it.frame in _GLOBAL_FLOAT_OR_INT
        entry: dict[str, Any] = {}
        if glob:
            entry.update({"AMSLAltAboveTerrain": None, "Altitude": row.alt,
                          "AltitudeMode": 1 if row.frame == 3 else 2})
        entry.update({
            "autoContinue": bool(row.autocontinue), "command": row.command, "doJumpId": it.seq + 1,
            "frame": row.frame,
            "params": [_json_num(v) for v in (row.param1, row.param2, row.param3, row.param4, row.lat, row.lon,
                                              row.alt)],
            "type": "SimpleItem",
        })
        items.append(entry)
    polygons, circles = [], []
    for cmd, group in _fence_groups(list(fence)):
        if cmd in (CMD_POLY_IN, CMD_POLY_OUT):
            if cmd == CMD_POLY_IN and group[0].param2 != 0:
                raise ValueError(f"fence item {group[0].seq}: inclusion group {group[0].param2:g} cannot be "
                                 "written to a .plan (no inclusion groups there)")
            polygons.append({"inclusion": cmd == CMD_POLY_IN,
                             "polygon": [[v.x / 1e7, v.y / 1e7] for v in group], "version": 1})
        else:
            c = group[0]
            circles.append({"circle": {"center": [c.x / 1e7, c.y / 1e7], "radius": c.param1},
                            "inclusion": cmd == CMD_CIRCLE_IN, "version": 1})
    data: dict[str, Any] = {
        "fileType": "Plan",
        "geoFence": {"circles": circles, "polygons": polygons, "version": 2},
        "groundStation": "mtl-mission-server",
        "mission": {
            "cruiseSpeed": 15, "firmwareType": 12, "globalPlanAltitudeMode": 1, "hoverSpeed": 5,
            "items": items,
            "plannedHomePosition": list(home) if home is not None else None,
            "vehicleType": vehicle_type, "version": 2,
        },
        "rallyPoints": {"points": [[r.x / 1e7, r.y / 1e7, r.z] for r in rally], "version": 2},
        "version": 1,
    }
    if home is None:
        del data["mission"]["plannedHomePosition"]
    if moving_obstacles:
        data["mtlObstacles"] = [o.to_mapping() for o in moving_obstacles]
    return data


def save_plan_file(path: str | Path, mission: Sequence[MissionItem], fence: Sequence[MissionItem] = (),
                   rally: Sequence[MissionItem] = (), home: Sequence[float] | None = None,
                   moving_obstacles: Sequence[MovingObstacle] = ()) -> Path:
    """Write a QGroundControl .plan file (polygons before circles, see the module docstring)."""
    p = Path(path)
    try:
        data = plan_json(mission, fence, rally, home, moving_obstacles)
    except ValueError as e:
        raise MissionFileError(p, str(e)) from None
    try:
        p.write_text(json.dumps(data, indent=4, allow_nan=False) + "\n", encoding="utf-8")
    except OSError as e:
        raise MissionFileError(p, f"cannot write: {e.strerror or e}") from None
    return p


# ----------------------------------------------------------------------------- WPL


_WPL_FIELDS = ("INDEX", "CURRENT", "FRAME", "COMMAND", "P1", "P2", "P3", "P4", "X/LAT", "Y/LON", "Z/ALT",
               "AUTOCONTINUE")
_WPL_INTS = {0: (0, 65535), 1: (0, 255), 2: (0, 255), 3: (0, 65535), 11: (0, 255)}  # MAVLink field widths


def _check_wpl(p: Path, text: str, fence: bool = False) -> None:
    """Check a QGC WPL 110 text line by line (as ``mavwp`` reads it: '#' lines are comments,
    blank lines skipped, 12 whitespace-separated fields), so that a broken line is reported
    with its number and field instead of pymavlink's bare exception; lat / lon of global frames
    must be in range, and there must be at most MAX_ITEMS items."""
    lines = re.split(r"\r\n|\r|\n", text)
    header = lines[0].strip() if lines else ""
    if header == "QGC WPL PB 110":
        raise MissionFileError(p, "QGC WPL PB 110 (protobuf) files are not supported; save the mission as "
                                  "QGC WPL 110 text")
    if header != "QGC WPL 110":
        if header == "QGC WPL 100" and not fence:
            return  # the old layout: pymavlink's reader checks it
        if header == "QGC WPL 100":  # pymavlink's fence reader has no reader for it (AttributeError)
            raise MissionFileError(p, "QGC WPL 100 fence files are not supported; save the fence as QGC WPL 110",
                                   "line 1")
        raise MissionFileError(p, f"not a valid QGC WPL file: the first line is {_cut(header)!r}, expected "
                                  "'QGC WPL 110'", "line 1")
    count = 0
    for number, line in enumerate(lines[1:], start=2):
        if line.startswith("#") or not line.strip():
            continue
        fields = line.split()
        where = f"line {number}"
        if len(fields) != 12:
            raise MissionFileError(p, f"not a valid QGC WPL file: {len(fields)} fields, expected 12 "
                                      f"({' '.join(_WPL_FIELDS)})", where)
        values: list[float] = []
        for i, f in enumerate(fields):
            if i in _WPL_INTS:
                try:
                    v = int(f)
                except ValueError:
                    raise MissionFileError(p, f"not a valid QGC WPL file: {_WPL_FIELDS[i]} must be an integer, "
                                              f"got {_cut(f, 30)!r}", where) from None
                lo, hi = _WPL_INTS[i]
                if not lo <= v <= hi:
                    raise MissionFileError(p, f"not a valid QGC WPL file: {_WPL_FIELDS[i]} = {_cut(f, 30)} is "
                                              f"outside {lo}..{hi}", where)
                values.append(float(v))
            else:
                try:
                    values.append(float(f))
                except ValueError:
                    raise MissionFileError(p, f"not a valid QGC WPL file: {_WPL_FIELDS[i]} must be a number, "
                                              f"got {_cut(f, 30)!r}", where) from None
        if int(values[2]) in _GLOBAL_FLOAT_OR_INT:
            for i, limit in ((8, 90.0), (9, 180.0)):
                what = "latitude" if i == 8 else "longitude"
                if not math.isfinite(values[i]) or abs(values[i]) > limit:
                    raise MissionFileError(p, f"{what} {fields[i]} is not a finite number in "
                                              f"[-{limit:g}, {limit:g}] (frame {int(values[2])} is global)", where)
        count += 1
        if count > MAX_ITEMS:
            raise MissionFileError(p, f"more than {MAX_ITEMS} items (MAVLink counts are 16-bit)", where)


def _read_wpl(loader: Any, p: Path) -> list[Any]:
    text = _read_text(p, "QGC WPL")
    _check_wpl(p, text, fence=isinstance(loader, mavwp.MissionItemProtocol_Fence))
    try:
        with p.open("rb") as fh:
            bom = fh.read(3) == b"\xef\xbb\xbf"
        if bom:  # pymavlink would read the BOM as part of the header: give it the text without
            with tempfile.TemporaryDirectory() as tmp:
                clean = Path(tmp) / p.name
                clean.write_text(text, encoding="utf-8")
                loader.load(str(clean))
        else:
            loader.load(str(p))
    except FileNotFoundError:
        raise MissionFileError(p, "no such file") from None
    except OSError as e:
        raise MissionFileError(p, f"cannot read the file: {e.strerror or e}") from None
    except (mavwp.MAVWPError, ValueError, IndexError) as e:
        raise MissionFileError(p, f"not a valid QGC WPL file: {e}") from None
    except Exception as e:  # noqa: BLE001 - pymavlink's reader on input the checks above let through
        raise MissionFileError(p, f"not a valid QGC WPL file (pymavlink: {type(e).__name__}: {e})") from None
    return [loader.wp(i) for i in range(loader.count())]


def _row(msg: Any) -> WaypointRow:
    return WaypointRow(int(msg.frame), int(msg.command), float(msg.param1), float(msg.param2), float(msg.param3),
                       float(msg.param4), lat=float(msg.x), lon=float(msg.y), alt=float(msg.z),
                       autocontinue=int(msg.autocontinue))


def _is_home_row(r: WaypointRow) -> bool:
    return r.command == CMD_NAV_WAYPOINT and r.frame == 0 and (r.param1, r.param2, r.param3, r.param4) == (0, 0, 0, 0)


def load_wpl(path: str | Path, *, wpl_home: str = "auto") \
        -> tuple[list[MissionItem], tuple[float, float, float] | None, list[str]]:
    """(mission items, home or None, notes) of a QGC WPL mission file."""
    p = Path(path)
    if wpl_home not in ("auto", "yes", "no"):
        raise ValueError(f"wpl_home must be 'auto', 'yes' or 'no', got {wpl_home!r}")
    rows = [_row(m) for m in _read_wpl(mavwp.MAVWPLoader(), p)]
    notes: list[str] = []
    home = None
    if rows and (wpl_home == "yes" or (wpl_home == "auto" and _is_home_row(rows[0]))):
        h = rows.pop(0)
        home = (h.lat, h.lon, h.alt)
        notes.append(f"item 0 of {p.name} taken as the home position (Mission Planner convention)")
    elif wpl_home == "yes":
        raise MissionFileError(p, "the file has no items, so no home item")
    for i, r in enumerate(rows):
        if r.command in FENCE_COMMANDS or r.command == CMD_RALLY:
            raise MissionFileError(p, f"command {r.command} is a fence / rally item; put it in the fence file",
                                   f"item {i + (1 if home else 0)}")
    try:
        return to_mavlink_items(rows, MissionType.MISSION), home, notes
    except ValueError as e:
        raise MissionFileError(p, str(e)) from None


def load_wpl_fence(path: str | Path) -> tuple[list[MissionItem], list[MissionItem], list[str]]:
    """(fence items, rally items, notes) of a fence file in QGC WPL syntax."""
    p = Path(path)
    rows = [_row(m) for m in _read_wpl(mavwp.MissionItemProtocol_Fence(), p)]
    fence_rows, rally_rows, notes = [], [], []
    for i, r in enumerate(rows):
        if r.command in FENCE_COMMANDS:
            fence_rows.append(r)
        elif r.command == CMD_RALLY:
            rally_rows.append(r)
        elif r.command == CMD_FENCE_RETURN_POINT:
            notes.append(f"{p.name} item {i}: FENCE_RETURN_POINT ignored")
        else:
            raise MissionFileError(p, f"command {r.command} is not a fence (5001-5004) or rally (5100) item",
                                   f"item {i}")
    try:
        return to_mavlink_items(fence_rows, MissionType.FENCE), to_mavlink_items(rally_rows, MissionType.RALLY), notes
    except ValueError as e:
        raise MissionFileError(p, str(e)) from None


def _wfloat(v: float) -> str:
    return repr(float(v))


def save_wpl(path: str | Path, items: Sequence[MissionItem], home: Sequence[float] | None = None) -> Path:
    """Write items (any plans, in order) as QGC WPL 110; ``home`` (lat, lon, alt) first as
    item 0 in the Mission Planner form. Lat / lon with 8 decimals (exact for degE7)."""
    p = Path(path)
    lines = ["QGC WPL 110"]
    offset = 0
    if home is not None:
        lat, lon, alt = (list(home) + [0.0])[:3]
        lines.append(f"0\t1\t0\t{CMD_NAV_WAYPOINT}\t0\t0\t0\t0\t{_wfloat(lat)}\t{_wfloat(lon)}\t{_wfloat(alt)}\t1")
        offset = 1
    for k, (it, r) in enumerate(zip(items, from_mavlink_items(items))):
        glob = it.frame in _GLOBAL_FLOAT_OR_INT
        lat = f"{r.lat:.8f}" if glob else _wfloat(r.lat)
        lon = f"{r.lon:.8f}" if glob else _wfloat(r.lon)
        lines.append("\t".join([str(k + offset), "0", str(r.frame), str(r.command), _wfloat(r.param1),
                                _wfloat(r.param2), _wfloat(r.param3), _wfloat(r.param4), lat, lon,
                                _wfloat(r.alt), str(r.autocontinue)]))
    try:
        p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    except OSError as e:
        raise MissionFileError(p, f"cannot write: {e.strerror or e}") from None
    return p


# ----------------------------------------------------------------------------- dispatch


def _first_line(p: Path) -> str:
    for line in _read_text(p).splitlines():
        if line.strip():
            return line.strip()
    return ""


def load_mission_file(path: str | Path, fence_path: str | Path | None = None, *,
                      wpl_home: str = "auto") -> MissionFile:
    """Load a .plan or QGC WPL mission file, and a WPL fence file (fence and rally items).

    The format is recognised from the content (``QGC WPL`` first line, or a JSON object).
    A fence file replaces the .plan's own geoFence / rallyPoints (when it has rally points).
    Raises :class:`MissionFileError`.
    """
    p = Path(path)
    first = _first_line(p)
    if first.startswith("QGC WPL"):
        mission, home, notes = load_wpl(p, wpl_home=wpl_home)
        mf = MissionFile(mission, home=home, notes=notes, source=str(p), format="wpl")
    elif first.startswith("{"):
        mf = load_plan_file(p)
    else:
        raise MissionFileError(p, "not a mission file: expected a QGroundControl .plan (JSON) or a QGC WPL 110 file")
    if fence_path is not None:
        fp = Path(fence_path)
        if not _first_line(fp).startswith("QGC WPL"):
            raise MissionFileError(fp, "a fence file must be in QGC WPL 110 syntax (items 5001-5004, 5100)")
        fence, rally, notes = load_wpl_fence(fp)
        if mf.fence:
            mf.notes.append(f"the geofence of {p.name} replaced by {fp.name}")
        mf.fence = fence
        if rally:
            if mf.rally:
                mf.notes.append(f"the rally points of {p.name} replaced by {fp.name}")
            mf.rally = rally
        mf.notes += notes
    return mf
