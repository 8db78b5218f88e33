"""QGroundControl ``.plan`` files (JSON): reading, checking and writing.

The layout, the ``mtlObstacles`` extension and the checks on broken or hostile files are
described in :mod:`mission_server.missions.files`; the loaded form is
:class:`~mission_server.missions.mission_file.MissionFile`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from mission_server.missions.items import MissionItem, MissionType
from mission_server.missions.mission_file import (
    FENCE_COMMANDS,
    GLOBAL_FRAMES_FLOAT_OR_INT,
    MAX_ITEMS,
    MAX_JSON_DEPTH,
    MissionFile,
    MissionFileError,
    WaypointRow,
    cut_text,
    from_mavlink_items,
    read_text,
    to_mavlink_items,
)
from mission_server.missions.spec_settings import MissionSpecError, MovingObstacle

__all__ = ["load_plan_file", "plan_from_json", "plan_json", "save_plan_file"]

_POLYGON_IN = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
_POLYGON_OUT = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
_CIRCLE_IN = mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION
_CIRCLE_OUT = mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION


def _parse_number(value: Any, path: Path, key: str, *, allow_null: bool = False) -> float:
    """``value`` read from the file at ``key`` as a float (NaN for null when ``allow_null``);
    MissionFileError when it is not a number."""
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
    out = [_parse_number(v, path, f"{key}[{i}]") for i, v in enumerate(value[:n])]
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
    return plan_from_json(_parse_json(read_text(p, "plan"), p), p)


def plan_from_json(data: Any, path: str | Path = "<plan>") -> MissionFile:
    """A MissionFile from the parsed JSON of a .plan file."""
    p = Path(path)
    if not isinstance(data, Mapping) or data.get("fileType") != "Plan":
        raise MissionFileError(p, "not a QGroundControl plan: expected a JSON object with \"fileType\": \"Plan\"")
    notes: list[str] = []
    mission = _mapping(data.get("mission"), p, "mission")
    rows: list[WaypointRow] = []
    raw_items = _list(mission.get("items"), p, "mission.items", "mission items")
    for key, it in _simple_items(raw_items, p):
        kind = it.get("type", "SimpleItem")
        if kind != "SimpleItem":
            raise MissionFileError(p, f"unknown item type {_short(kind)} (expected SimpleItem)", f"{key}.type")
        for k in ("command", "params"):
            if k not in it:
                raise MissionFileError(p, "required key is missing", f"{key}.{k}")
        params = it["params"]
        if not isinstance(params, list) or len(params) != 7:
            raise MissionFileError(p, f"expected a list of 7 params, got {_kind(params)}", f"{key}.params")
        vals = [_parse_number(v, p, f"{key}.params[{j}]", allow_null=True) for j, v in enumerate(params)]
        command = _int(it["command"], p, f"{key}.command")
        frame = _int(it.get("frame", 3), p, f"{key}.frame")
        if command in FENCE_COMMANDS or command == mavlink.MAV_CMD_NAV_RALLY_POINT:
            raise MissionFileError(p, f"command {command} is a fence / rally item; put it in geoFence / rallyPoints",
                                   key)
        if frame in GLOBAL_FRAMES_FLOAT_OR_INT:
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
        cmd = _POLYGON_IN if _bool(poly.get("inclusion", True), p, f"{key}.inclusion") else _POLYGON_OUT
        fence_rows += [WaypointRow(mavlink.MAV_FRAME_GLOBAL_INT, cmd, float(len(verts)), lat=la, lon=lo)
                       for la, lo in verts]
    for i, circ in enumerate(_list(geofence.get("circles"), p, "geoFence.circles", "circles")):
        key = f"geoFence.circles[{i}]"
        c = circ.get("circle") if isinstance(circ, Mapping) else None
        if not isinstance(c, Mapping):
            raise MissionFileError(p, "expected {inclusion, circle: {center: [lat, lon], radius}}", key)
        la, lo = _latlon(c.get("center"), p, f"{key}.circle.center")
        r = _parse_number(c.get("radius"), p, f"{key}.circle.radius")
        cmd = _CIRCLE_IN if _bool(circ.get("inclusion", True), p, f"{key}.inclusion") else _CIRCLE_OUT
        fence_rows.append(WaypointRow(mavlink.MAV_FRAME_GLOBAL_INT, cmd, r, lat=la, lon=lo))
    if len(fence_rows) > MAX_ITEMS:
        raise MissionFileError(p, f"{len(fence_rows)} fence items is more than {MAX_ITEMS} (MAVLink counts are 16-bit)",
                               "geoFence")
    if geofence.get("breachReturn") is not None:
        la, lo, al = _latlon(geofence["breachReturn"], p, "geoFence.breachReturn", 3)
        fence_rows.append(WaypointRow(mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_NAV_FENCE_RETURN_POINT,
                                      lat=la, lon=lo, alt=al))
    rally_rows = []
    rp = _mapping(data.get("rallyPoints"), p, "rallyPoints")
    for i, pt in enumerate(_list(rp.get("points"), p, "rallyPoints.points", "[lat, lon, alt] points")):
        la, lo, al = _latlon(pt, p, f"rallyPoints.points[{i}]", 3)
        rally_rows.append(WaypointRow(mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_NAV_RALLY_POINT,
                                      lat=la, lon=lo, alt=al))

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


def _simple_items(raw_items: Sequence[Any], p: Path) -> list[tuple[str, Mapping[str, Any]]]:
    """(key, item) of the mission's items, a transect-style ``ComplexItem`` (survey, corridor
    scan) replaced by the simple items QGroundControl stored with it
    (``TransectStyleComplexItem.Items``: what it uploads); another ``ComplexItem`` is refused."""
    out: list[tuple[str, Mapping[str, Any]]] = []
    for i, it in enumerate(raw_items):
        key = f"mission.items[{i}]"
        if not isinstance(it, Mapping):
            raise MissionFileError(p, f"must be an object, got {_kind(it)}", key)
        if it.get("type", "SimpleItem") != "ComplexItem":
            out.append((key, it))
            continue
        what = it.get("complexItemType", "complex item")
        inner = it.get("TransectStyleComplexItem")
        stored = inner.get("Items") if isinstance(inner, Mapping) else None
        if not isinstance(stored, list):
            raise MissionFileError(p, f"{cut_text(what)} (ComplexItem) is not supported: it is a pattern "
                                      "QGroundControl expands on upload and this one carries no expanded items "
                                      "(TransectStyleComplexItem.Items); upload it from QGroundControl, "
                                      "or replace it by simple waypoints", key)
        for j, sub in enumerate(stored):
            sub_key = f"{key}.TransectStyleComplexItem.Items[{j}]"
            if not isinstance(sub, Mapping):
                raise MissionFileError(p, f"must be an object, got {_kind(sub)}", sub_key)
            out.append((sub_key, sub))
    return out


def _json_num(v: float) -> float | None:
    return None if math.isnan(v) else float(v)


def _fence_groups(fence: Sequence[MissionItem]) -> list[tuple[int, list[MissionItem]]]:
    """(command, items) per polygon or circle; raises ValueError on a broken vertex sequence."""
    out = []
    i = 0
    while i < len(fence):
        it = fence[i]
        if it.command in (_POLYGON_IN, _POLYGON_OUT):
            n = int(it.param1) if math.isfinite(it.param1) and float(it.param1).is_integer() else 0
            if n < 3 or i + n > len(fence) or any(v.command != it.command for v in fence[i:i + n]):
                raise ValueError(f"fence item {it.seq}: broken polygon (vertex count {it.param1!r})")
            out.append((it.command, list(fence[i:i + n])))
            i += n
        elif it.command in (_CIRCLE_IN, _CIRCLE_OUT, mavlink.MAV_CMD_NAV_FENCE_RETURN_POINT):
            out.append((it.command, [it]))
            i += 1
        else:
            raise ValueError(f"fence item {it.seq}: command {it.command} is not a fence polygon, circle or "
                             "return point")
    return out


def plan_json(mission: Sequence[MissionItem], fence: Sequence[MissionItem] = (),
              rally: Sequence[MissionItem] = (), home: Sequence[float] | None = None,
              moving_obstacles: Sequence[MovingObstacle] = (), *, vehicle_type: int = 2) -> dict[str, Any]:
    """The .plan JSON object of three plans (raises ValueError for what a .plan cannot hold)."""
    items = []
    for it, row in zip(mission, from_mavlink_items(mission)):
        glob = it.frame in GLOBAL_FRAMES_FLOAT_OR_INT
        entry: dict[str, Any] = {}
        if glob:
            entry.update({"AMSLAltAboveTerrain": None, "Altitude": row.alt,
                          "AltitudeMode": 1 if row.frame == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT else 2})
        entry.update({
            "autoContinue": bool(row.autocontinue), "command": row.command, "doJumpId": it.seq + 1,
            "frame": row.frame,
            "params": [_json_num(v) for v in (row.param1, row.param2, row.param3, row.param4, row.lat, row.lon,
                                              row.alt)],
            "type": "SimpleItem",
        })
        items.append(entry)
    polygons, circles = [], []
    breach_return: list[float] | None = None
    for cmd, group in _fence_groups(list(fence)):
        if cmd == mavlink.MAV_CMD_NAV_FENCE_RETURN_POINT:
            if breach_return is not None:
                raise ValueError(f"fence item {group[0].seq}: a second fence return point (a .plan holds one)")
            breach_return = [group[0].x / 1e7, group[0].y / 1e7, group[0].z]
        elif cmd in (_POLYGON_IN, _POLYGON_OUT):
            if cmd == _POLYGON_IN and group[0].param2 != 0:
                raise ValueError(f"fence item {group[0].seq}: inclusion group {group[0].param2:g} cannot be "
                                 "written to a .plan (no inclusion groups there)")
            polygons.append({"inclusion": cmd == _POLYGON_IN,
                             "polygon": [[v.x / 1e7, v.y / 1e7] for v in group], "version": 1})
        else:
            c = group[0]
            circles.append({"circle": {"center": [c.x / 1e7, c.y / 1e7], "radius": c.param1},
                            "inclusion": cmd == _CIRCLE_IN, "version": 1})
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
    if breach_return is not None:
        data["geoFence"]["breachReturn"] = breach_return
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
