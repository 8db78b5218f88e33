"""Mission files: QGroundControl ``.plan`` (JSON) and QGC WPL 110 text (with a fence file).

Both load into a :class:`~mission_server.missions.mission_file.MissionFile`: three lists of
:class:`~mission_server.missions.items.MissionItem` (mission, fence, rally) exactly as the
server's mission protocol stores an upload (*_INT global frames, lat/lon in degE7, ``seq`` =
index from 0, ``current`` = 0), the home position (lat, lon, alt) when the file has one, and
the extension data. The same mission written in both formats loads into the same lists.

:func:`load_mission_file` recognises the format and reads it with
:mod:`~mission_server.missions.plan_file` or :mod:`~mission_server.missions.wpl_file`; what the
two share (the loaded form, the rows, the limits, the error) is in
:mod:`~mission_server.missions.mission_file`.

.plan (QGroundControl JSON, ``fileType: Plan``)
    ``mission.items``: ``SimpleItem`` entries (``command``, ``frame``, ``params`` [p1..p4,
    lat deg, lon deg, alt]; ``null`` params are NaN, ``autoContinue``). A transect-style
    ``ComplexItem`` (survey, corridor scan) becomes the simple items QGroundControl saved with
    it (``TransectStyleComplexItem.Items``, exactly what it uploads); another ``ComplexItem``
    (structure scan, or one without those items) is refused: it is a pattern QGroundControl
    expands only when it uploads. ``mission.plannedHomePosition`` [lat, lon, alt] is the home.
    ``geoFence.polygons`` [{inclusion, polygon [[lat, lon], ...]}] become 5001 / 5002 vertex
    items (p1 = vertex count, frame 5, z 0), then ``geoFence.circles``
    [{inclusion, circle {center [lat, lon], radius}}] 5003 / 5004 items (p1 = radius), in
    that order (QGroundControl's upload order; a fence plan that interleaves circles and
    polygons is saved in that order), then ``geoFence.breachReturn`` [lat, lon, alt] as one
    5000 item (fence return point, frame 6). ``rallyPoints.points`` [[lat, lon, alt]] become 5100
    items (frame 6, relative altitude). Float global frames in the file (0, 3, 10) map to
    their *_INT twins (5, 6, 11); saving maps them back.

    Extension: a top-level ``"mtlObstacles"`` list of moving obstacles, which MAVLink fence
    plans cannot express (QGroundControl keeps unknown top-level keys out of its way)::

        "mtlObstacles": [{"name": "M1", "polygon": [[lat, lon], ...], "velocity": [v_east, v_north]}]

    polygon at planning time 0 in degrees, velocity in m/s (see
    :class:`~mission_server.missions.spec_settings.MovingObstacle`).

QGC WPL 110 (read with ``pymavlink.mavwp``)
    ``QGC WPL 110`` then one tab-separated line per item: INDEX CURRENT FRAME COMMAND P1 P2 P3
    P4 LAT LON ALT AUTOCONTINUE. Mission Planner (and QGroundControl's WPL export) write the
    home position as item 0; with ``wpl_home="auto"`` item 0 is taken as home when it is a
    NAV_WAYPOINT in MAV_FRAME_GLOBAL (0, absolute altitude) with params 1-4 all zero, the
    form those tools write; ``"yes"`` / ``"no"`` force the choice. The home item is removed
    and the other items renumbered from 0.

    The fence file has the same syntax (MAVProxy's ``fence save`` format): items 5001-5004
    in fence-plan order, and rally points (5100) may follow in the same file; 5000 (fence
    return point) is kept as a fence item. pymavlink's own ``save`` prints lat/lon with 6 decimals
    (~0.1 m), which does not round-trip degE7;
    :func:`~mission_server.missions.wpl_file.save_wpl` writes the same layout with 8 decimals.

``current`` is not kept (always 0): it is transfer state, not part of the plan.

Broken and hostile files raise :class:`~mission_server.missions.mission_file.MissionFileError`
naming the file and where in it (a key path such as ``mission.items[3].params[4]`` for a
.plan, ``line 7`` for WPL), never another exception: files over ``MAX_FILE_BYTES``, bytes
that are not UTF-8 (line and column given), JSON nested deeper than ``MAX_JSON_DEPTH``,
duplicate JSON keys, integers too long for a float (read as floats, so they fail the range
checks by name), booleans written as anything but ``true`` / ``false``, more than
``MAX_ITEMS`` items in a plan (MAVLink counts are 16-bit; the limits are in
:mod:`~mission_server.missions.mission_file`), lat / lon out of range. What the protocol refuses item by item
(commands, frames, params) is left to :func:`~mission_server.missions.items.validate_plan`.
"""

from __future__ import annotations

from pathlib import Path

from mission_server.missions.mission_file import MissionFile, MissionFileError, read_text
from mission_server.missions.plan_file import load_plan_file
from mission_server.missions.wpl_file import load_wpl, load_wpl_fence

__all__ = ["load_mission_file"]


def _first_line(p: Path) -> str:
    for line in read_text(p).splitlines():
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
