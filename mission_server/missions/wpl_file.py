"""QGC WPL 110 mission and fence files (Mission Planner, MAVProxy): reading, checking and writing.

The layout, the home row and the fence file are described in
:mod:`mission_server.missions.files`; lines are parsed by pymavlink's ``mavwp`` after this
module's own checks, and written with 8 decimals so that degE7 round-trips.
"""

from __future__ import annotations

import math
import re
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pymavlink import mavwp
from pymavlink.dialects.v20 import common as mavlink

from mission_server.missions.items import MissionItem, MissionType
from mission_server.missions.mission_file import (
    FENCE_COMMANDS,
    GLOBAL_FRAMES_FLOAT_OR_INT,
    MAX_ITEMS,
    MissionFileError,
    WaypointRow,
    cut_text,
    from_mavlink_items,
    read_text,
    to_mavlink_items,
)

__all__ = ["load_wpl", "load_wpl_fence", "save_wpl"]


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
        raise MissionFileError(p, f"not a valid QGC WPL file: the first line is {cut_text(header)!r}, expected "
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
                                              f"got {cut_text(f, 30)!r}", where) from None
                lo, hi = _WPL_INTS[i]
                if not lo <= v <= hi:
                    raise MissionFileError(p, f"not a valid QGC WPL file: {_WPL_FIELDS[i]} = {cut_text(f, 30)} is "
                                              f"outside {lo}..{hi}", where)
                values.append(float(v))
            else:
                try:
                    values.append(float(f))
                except ValueError:
                    raise MissionFileError(p, f"not a valid QGC WPL file: {_WPL_FIELDS[i]} must be a number, "
                                              f"got {cut_text(f, 30)!r}", where) from None
        if int(values[2]) in GLOBAL_FRAMES_FLOAT_OR_INT:
            for i, limit in ((8, 90.0), (9, 180.0)):
                what = "latitude" if i == 8 else "longitude"
                if not math.isfinite(values[i]) or abs(values[i]) > limit:
                    raise MissionFileError(p, f"{what} {fields[i]} is not a finite number in "
                                              f"[-{limit:g}, {limit:g}] (frame {int(values[2])} is global)", where)
        count += 1
        if count > MAX_ITEMS:
            raise MissionFileError(p, f"more than {MAX_ITEMS} items (MAVLink counts are 16-bit)", where)


def _read_wpl(loader: Any, p: Path) -> list[Any]:
    text = read_text(p, "QGC WPL")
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
    except Exception as e:  # pymavlink's reader on input the checks above let through
        raise MissionFileError(p, f"not a valid QGC WPL file (pymavlink: {type(e).__name__}: {e})") from None
    return [loader.wp(i) for i in range(loader.count())]


def _row(msg: Any) -> WaypointRow:
    return WaypointRow(int(msg.frame), int(msg.command), float(msg.param1), float(msg.param2), float(msg.param3),
                       float(msg.param4), lat=float(msg.x), lon=float(msg.y), alt=float(msg.z),
                       autocontinue=int(msg.autocontinue))


def _is_home_row(r: WaypointRow) -> bool:
    return (r.command == mavlink.MAV_CMD_NAV_WAYPOINT and r.frame == mavlink.MAV_FRAME_GLOBAL
            and (r.param1, r.param2, r.param3, r.param4) == (0, 0, 0, 0))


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
        if r.command in FENCE_COMMANDS or r.command == mavlink.MAV_CMD_NAV_RALLY_POINT:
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
        if r.command in FENCE_COMMANDS or r.command == mavlink.MAV_CMD_NAV_FENCE_RETURN_POINT:
            fence_rows.append(r)
        elif r.command == mavlink.MAV_CMD_NAV_RALLY_POINT:
            rally_rows.append(r)
        else:
            raise MissionFileError(p, f"command {r.command} is not a fence (5000-5004) or rally (5100) item",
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
        lines.append(f"0\t1\t{mavlink.MAV_FRAME_GLOBAL}\t{mavlink.MAV_CMD_NAV_WAYPOINT}\t0\t0\t0\t0\t"
                     f"{_wfloat(lat)}\t{_wfloat(lon)}\t{_wfloat(alt)}\t1")
        offset = 1
    for k, (it, r) in enumerate(zip(items, from_mavlink_items(items))):
        glob = it.frame in GLOBAL_FRAMES_FLOAT_OR_INT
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
