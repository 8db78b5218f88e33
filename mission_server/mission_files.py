"""Mission files: QGroundControl ``.plan`` (JSON) and QGC WPL 110 text (with a fence file).

Both load into a :class:`MissionFile`: three lists of
:class:`~mission_server.mission_items.MissionItem` (mission, fence, rally) exactly as the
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
    :class:`~mission_server.mission_spec.MovingObstacle`).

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
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import mission_server.mavlink_links  # noqa: F401  (sets up the MAVLink 2 dialect before mavwp)
from mission_server.mission_items import MissionItem, MissionType
from mission_server.mission_spec import MissionSpecError, MovingObstacle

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


class MissionFileError(ValueError):
    """A mission file that cannot be read or written: ``path``, ``key`` (where in the file,
    may be empty) and ``message``; ``str(e) == "path: key: message"``."""

    def __init__(self, path: str | Path, message: str, key: str = "") -> None:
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
        raise MissionFileError(path, f"expected a number, got {value!r}", key)
    return float(value)


def _latlon(value: Any, path: Path, key: str, n: int = 2) -> list[float]:
    if not isinstance(value, (list, tuple)) or len(value) < n:
        raise MissionFileError(path, f"expected [lat, lon{', alt' if n == 3 else ''}], got {value!r}", key)
    out = [_num(v, path, f"{key}[{i}]") for i, v in enumerate(value[:n])]
    if not (-90 <= out[0] <= 90 and -180 <= out[1] <= 180):
        raise MissionFileError(path, f"[lat, lon] = {out[:2]} out of range", key)
    return out


def load_plan_file(path: str | Path) -> MissionFile:
    """Read a QGroundControl .plan file (see the module docstring). Raises MissionFileError."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8-sig"))
    except OSError as e:
        raise MissionFileError(p, f"cannot read the file: {e.strerror or e}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise MissionFileError(p, f"not valid JSON: {e}") from None
    return plan_from_json(data, p)


def plan_from_json(data: Any, path: str | Path = "<plan>") -> MissionFile:
    """A MissionFile from the parsed JSON of a .plan file."""
    p = Path(path)
    if not isinstance(data, Mapping) or data.get("fileType") != "Plan":
        raise MissionFileError(p, "not a QGroundControl plan: expected a JSON object with \"fileType\": \"Plan\"")
    notes: list[str] = []
    mission = data.get("mission") or {}
    if not isinstance(mission, Mapping):
        raise MissionFileError(p, "must be an object", "mission")
    rows: list[WaypointRow] = []
    raw_items = mission.get("items") or []
    if not isinstance(raw_items, list):
        raise MissionFileError(p, "must be a list", "mission.items")
    for i, it in enumerate(raw_items):
        key = f"mission.items[{i}]"
        if not isinstance(it, Mapping):
            raise MissionFileError(p, "must be an object", key)
        kind = it.get("type", "SimpleItem")
        if kind == "ComplexItem":
            what = it.get("complexItemType", "complex item")
            raise MissionFileError(p, f"{what!s} (ComplexItem) is not supported: it is a pattern QGroundControl "
                                      "expands on upload; upload it from QGroundControl, or replace it by simple "
                                      "waypoints", key)
        if kind != "SimpleItem":
            raise MissionFileError(p, f"unknown item type {kind!r} (expected SimpleItem)", key)
        for k in ("command", "params"):
            if k not in it:
                raise MissionFileError(p, "required key is missing", f"{key}.{k}")
        params = it["params"]
        if not isinstance(params, list) or len(params) != 7:
            raise MissionFileError(p, f"expected a list of 7 params, got {params!r}", f"{key}.params")
        vals = [_num(v, p, f"{key}.params[{j}]", allow_null=True) for j, v in enumerate(params)]
        command = it["command"]
        frame = it.get("frame", 3)
        for k, v in (("command", command), ("frame", frame)):
            if isinstance(v, bool) or not isinstance(v, int):
                raise MissionFileError(p, f"expected an integer, got {v!r}", f"{key}.{k}")
        if command in FENCE_COMMANDS or command == CMD_RALLY:
            raise MissionFileError(p, f"command {command} is a fence / rally item; put it in geoFence / rallyPoints",
                                   key)
        auto = it.get("autoContinue", True)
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
    geofence = data.get("geoFence") or {}
    if not isinstance(geofence, Mapping):
        raise MissionFileError(p, "must be an object", "geoFence")
    for i, poly in enumerate(geofence.get("polygons") or []):
        key = f"geoFence.polygons[{i}]"
        if not isinstance(poly, Mapping) or not isinstance(poly.get("polygon"), list):
            raise MissionFileError(p, "expected {inclusion, polygon: [[lat, lon], ...]}", key)
        verts = [_latlon(v, p, f"{key}.polygon[{j}]") for j, v in enumerate(poly["polygon"])]
        if len(verts) < 3:
            raise MissionFileError(p, f"a fence polygon needs at least 3 vertices, got {len(verts)}", key)
        cmd = CMD_POLY_IN if poly.get("inclusion", True) else CMD_POLY_OUT
        fence_rows += [WaypointRow(5, cmd, float(len(verts)), lat=la, lon=lo) for la, lo in verts]
    for i, circ in enumerate(geofence.get("circles") or []):
        key = f"geoFence.circles[{i}]"
        c = circ.get("circle") if isinstance(circ, Mapping) else None
        if not isinstance(c, Mapping):
            raise MissionFileError(p, "expected {inclusion, circle: {center: [lat, lon], radius}}", key)
        la, lo = _latlon(c.get("center"), p, f"{key}.circle.center")
        r = _num(c.get("radius"), p, f"{key}.circle.radius")
        cmd = CMD_CIRCLE_IN if circ.get("inclusion", True) else CMD_CIRCLE_OUT
        fence_rows.append(WaypointRow(5, cmd, r, lat=la, lon=lo))
    if geofence.get("breachReturn") is not None:
        notes.append("geoFence.breachReturn ignored")
    rally_rows = []
    rp = data.get("rallyPoints") or {}
    if not isinstance(rp, Mapping):
        raise MissionFileError(p, "must be an object", "rallyPoints")
    for i, pt in enumerate(rp.get("points") or []):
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
    return MissionFile(mission_items, to_mavlink_items(fence_rows, MissionType.FENCE),
                       to_mavlink_items(rally_rows, MissionType.RALLY), home, extras, obstacles, notes,
                       str(p), "plan")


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


def _read_wpl(loader: Any, p: Path) -> list[Any]:
    try:
        loader.load(str(p))
    except FileNotFoundError:
        raise MissionFileError(p, "no such file") from None
    except OSError as e:
        raise MissionFileError(p, f"cannot read the file: {e.strerror or e}") from None
    except (mavwp.MAVWPError, ValueError, IndexError) as e:
        raise MissionFileError(p, f"not a valid QGC WPL file: {e}") from None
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
    try:
        with p.open("r", encoding="utf-8-sig") as f:
            for line in f:
                if line.strip():
                    return line.strip()
    except FileNotFoundError:
        raise MissionFileError(p, "no such file") from None
    except IsADirectoryError:
        raise MissionFileError(p, "is a directory, not a mission file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise MissionFileError(p, f"cannot read the file: {e}") from None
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
