"""The items of the three plans as local geometry: survey tasks, fence shapes, rally points.

:class:`PlanReader` reads what a ground station uploaded, item by item, in the local frame
around home (x east, y north metres): mission items become :class:`SurveyTask` regions
(regular polygons inscribed in the item's acceptance or loiter circle, dwell rounded up to
whole steps), fence items become :class:`FenceShape` polygons (vertex sequences, circles as
inscribed or circumscribed polygons), rally points become points. It checks each item as it
goes and raises :class:`~mission_server.missions.spec_settings.MissionSpecError` naming the
item; what it ignores goes to ``notes``, and the items it keeps without acting on them (camera,
gimbal, payload, speed items, the fence return point) to ``kept`` as well. The rules are those of
:mod:`mission_server.missions.translation`, which turns the result into a scenario.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from encoders.regions import Region, RegionError
from mission_server.missions.geodesy import GeodesyError, LocalFrame
from mission_server.missions.items import MissionItem, MissionType
from mission_server.missions.spec_settings import MissionSpecError, MissionSpecSettings

__all__ = [
    "FenceShape",
    "PlanReader",
    "SurveyTask",
    "command_name",
    "regular_polygon",
    "short_number",
]

_IGNORED_NAV = {mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: "the end condition decides where the mission ends",
                mavlink.MAV_CMD_NAV_LAND: "the end condition decides where the mission ends",
                mavlink.MAV_CMD_NAV_TAKEOFF: "take-off is done by the mission manager before the plan starts"}
_FENCE_POLYGONS = (mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                   mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION)
_FENCE_CIRCLES = (mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION)
#: float and *_INT global frames (lat/lon in x/y)
_GLOBAL_FRAMES = frozenset({mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                            mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})


def command_name(cmd: int) -> str:
    """The MAV_CMD name of ``cmd`` without its prefix (``NAV_WAYPOINT``), or ``command <n>``."""
    try:
        entry = mavlink.enums["MAV_CMD"].get(int(cmd))
        if entry is not None and not entry.name.endswith("ENUM_END"):
            return entry.name[len("MAV_CMD_"):] if entry.name.startswith("MAV_CMD_") else entry.name
    except Exception:  # a name is a nicety
        pass
    return f"command {cmd}"


def short_number(x: float) -> str:
    """``x`` with 6 significant digits, for messages."""
    return f"{x:.6g}"


def regular_polygon(center: Sequence[float], radius: float, sides: int, *,
                    circumscribe: bool = False) -> list[list[float]]:
    """Vertices (counter-clockwise) of the regular ``sides``-gon centred at ``center``.

    Inscribed in the circle of ``radius`` (vertices on the circle, the polygon inside it), or,
    with ``circumscribe``, around it (vertices at radius / cos(pi / sides), edges tangent to
    the circle, the circle inside the polygon). Vertex k is at angle (2k + 1) pi / sides, so
    that an edge is horizontal (for sides divisible by 4 the polygon is symmetric about both
    axes).
    """
    r = radius / math.cos(math.pi / sides) if circumscribe else radius
    cx, cy = float(center[0]), float(center[1])
    return [[cx + r * math.cos((2 * k + 1) * math.pi / sides), cy + r * math.sin((2 * k + 1) * math.pi / sides)]
            for k in range(sides)]


@dataclass
class SurveyTask:
    """A survey task: region ``name`` around ``center`` (radius m), from mission item ``seq``;
    ``hold`` the time the item asked for, ``dwell`` that time rounded up to whole steps (s)."""

    name: str
    seq: int
    command: int
    center: np.ndarray
    radius: float
    hold: float
    dwell: float
    coords: list[list[float]]

    @property
    def pass_through(self) -> bool:
        """A point the path passes within ``radius`` of, without stopping (dwell 0)."""
        return self.dwell == 0


@dataclass
class FenceShape:
    """One fence: a vertex sequence or a circle (``command``), its item ``seqs``, the local
    polygon and the inclusion ``group``."""

    command: int
    seqs: tuple[int, ...]
    coords: list[list[float]]  # local polygon
    group: int = 0

    @property
    def label(self) -> str:
        return (f"fence item {self.seqs[0]}" if len(self.seqs) == 1
                else f"fence items {self.seqs[0]}-{self.seqs[-1]}")


class PlanReader:
    """Reads mission, fence and rally items in the local frame around ``home`` (see the module
    docstring); collects what it ignores or rounds in ``notes``, and (mission type, seq,
    command) of the items kept without acting on them in ``kept``."""

    def __init__(self, home: Sequence[float], settings: MissionSpecSettings) -> None:
        if home is None or len(home) not in (2, 3):
            raise MissionSpecError("home must be (lat, lon, alt) in degrees and metres")
        try:
            self.frame = LocalFrame(*[float(h) for h in home])
        except (GeodesyError, TypeError, ValueError) as e:
            raise MissionSpecError(f"home {tuple(home)!r}: {e}") from None
        self.s = settings
        self.notes: list[str] = []
        self.kept: list[tuple[int, int, int]] = []

    def _keep(self, item: MissionItem, mission_type: int, why: str) -> None:
        plan = "mission" if mission_type == MissionType.MISSION else MissionType(mission_type).name.lower()
        self.kept.append((int(mission_type), item.seq, item.command))
        self.notes.append(f"{plan} item {item.seq} {command_name(item.command)}: kept, not acted on ({why})")

    # -- coordinates
    def local_point(self, item: MissionItem, mission_type: int) -> np.ndarray:
        """(x east, y north) metres from home of a global-frame item; checks frame, range, distance."""
        if item.frame not in _GLOBAL_FRAMES:
            raise MissionSpecError(f"frame {item.frame} is not a global frame (lat/lon); use "
                                   "MAV_FRAME_GLOBAL_INT (5) or MAV_FRAME_GLOBAL_RELATIVE_ALT_INT (6)",
                                   item.seq, mission_type)
        lat, lon = item.x * 1e-7, item.y * 1e-7
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise MissionSpecError(f"latitude/longitude {lat:.7f}, {lon:.7f} out of range", item.seq, mission_type)
        x, y = self.frame.to_local(lat, lon)
        d = math.hypot(x, y)
        if d > self.s.max_distance:
            raise MissionSpecError(f"the position ({lat:.7f}, {lon:.7f}) is {d / 1000:.1f} km from home, farther "
                                   f"than max_distance = {self.s.max_distance / 1000:g} km (a missing or wrong "
                                   "position? lat/lon 0/0 is not 'here')", item.seq, mission_type)
        return np.array([x, y])

    # -- mission plan
    def tasks(self, items: Sequence[MissionItem]) -> list[SurveyTask]:
        """The survey tasks of the mission plan, in upload order."""
        out: list[SurveyTask] = []
        dt = self.s.dt
        mt = MissionType.MISSION
        for item in items:
            cmd = item.command
            if cmd in (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_LOITER_TIME):
                what = "hold time" if cmd == mavlink.MAV_CMD_NAV_WAYPOINT else "loiter time"
                hold = item.param1
                if not math.isfinite(hold) or hold < 0:
                    raise MissionSpecError(f"{command_name(cmd)}: param 1 ({what}) must be a finite number "
                                           f">= 0 s, got {hold!r}", item.seq, mt)
                if cmd == mavlink.MAV_CMD_NAV_WAYPOINT and hold == 0 and not self.s.waypoints_as_tasks:
                    self.notes.append(f"mission item {item.seq}: NAV_WAYPOINT without hold time ignored "
                                      "(not a survey task; waypoints_as_tasks is off)")
                    continue
                radius = item.param2 if cmd == mavlink.MAV_CMD_NAV_WAYPOINT else abs(item.param3)
                rparam = 2 if cmd == mavlink.MAV_CMD_NAV_WAYPOINT else 3
                if not math.isfinite(radius) or radius < 0:
                    raise MissionSpecError(f"{command_name(cmd)}: param {rparam} (radius) must be a finite number "
                                           f">= 0 m, got {radius!r}", item.seq, mt)
                if radius == 0:
                    radius = self.s.default_radius
                center = self.local_point(item, mt)
                steps = int(math.ceil(hold / dt - 1e-9)) if hold > 0 else 0
                dwell = steps * dt
                name = f"T{len(out) + 1}"
                if dwell != hold:
                    self.notes.append(f"mission item {item.seq}: {what} {short_number(hold)} s rounded up to "
                                      f"{short_number(dwell)} s "
                                      f"({steps} steps of dt = {short_number(dt)} s) for {name}")
                coords = regular_polygon(center, radius, self.s.task_sides)
                out.append(SurveyTask(name, item.seq, cmd, center, radius, hold, dwell, coords))
            elif cmd in _IGNORED_NAV:
                self.notes.append(f"mission item {item.seq}: {command_name(cmd)} ignored ({_IGNORED_NAV[cmd]})")
            elif cmd == mavlink.MAV_CMD_DO_JUMP:
                raise MissionSpecError("DO_JUMP (177) repeats part of the mission; the specification has no loops "
                                       "over items: write the repeated tasks out", item.seq, mt)
            elif cmd < 100 or command_name(cmd).startswith("NAV_"):
                raise MissionSpecError(f"{command_name(cmd)} ({cmd}) moves the vehicle in a way the mission-to-MTL "
                                       "translation cannot express; supported: NAV_WAYPOINT (16) with a hold time, "
                                       "NAV_LOITER_TIME (19); ignored: NAV_TAKEOFF, NAV_LAND, NAV_RETURN_TO_LAUNCH",
                                       item.seq, mt)
            else:
                self._keep(item, mt, "no effect on the path")
        return out

    # -- fence plan
    def fences(self, items: Sequence[MissionItem]) -> list[FenceShape]:
        """The fences of the fence plan (vertex runs and circles), in plan order."""
        out: list[FenceShape] = []
        mt = MissionType.FENCE
        i = 0
        items = list(items)
        while i < len(items):
            item = items[i]
            cmd = item.command
            if cmd in _FENCE_POLYGONS:
                n = item.param1
                if not (math.isfinite(n) and float(n).is_integer() and n >= 3):
                    raise MissionSpecError(f"{command_name(cmd)}: param 1 (vertex count) must be an integer >= 3, "
                                           f"got {n!r}: a fence polygon needs at least 3 vertices", item.seq, mt)
                n = int(n)
                if i + n > len(items):
                    raise MissionSpecError(f"fence polygon declares {n} vertices but the fence plan ends after "
                                           f"{len(items) - i}", item.seq, mt)
                group = items[i: i + n]
                for v in group[1:]:
                    if v.command != cmd or v.param1 != item.param1 or (
                            cmd == mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION and v.param2 != item.param2):
                        raise MissionSpecError(f"does not continue the fence polygon of {n} vertices starting at "
                                               f"item {item.seq} (same command and vertex count expected)", v.seq, mt)
                pts = [self.local_point(v, mt) for v in group]
                out.append(FenceShape(cmd, tuple(v.seq for v in group), [list(p) for p in pts],
                                  int(item.param2) if cmd == mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION and
                                  math.isfinite(item.param2) else 0))
                i += n
                continue
            if cmd in _FENCE_CIRCLES:
                r = item.param1
                if not (math.isfinite(r) and r > 0):
                    raise MissionSpecError(f"{command_name(cmd)}: param 1 (radius) must be > 0 m, got {r!r}",
                                           item.seq, mt)
                c = self.local_point(item, mt)
                incl = cmd == mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION
                coords = regular_polygon(c, r, self.s.circle_sides, circumscribe=not incl)
                grp = int(item.param2) if incl and math.isfinite(item.param2) else 0
                out.append(FenceShape(cmd, (item.seq,), coords, grp))
            elif cmd == mavlink.MAV_CMD_NAV_FENCE_RETURN_POINT:
                self._keep(item, mt, "the breach return point is the autopilot's; the plan never leaves the fence")
            else:
                raise MissionSpecError(f"{command_name(cmd)} ({cmd}) is not a fence item; fence plans hold "
                                       "5001-5004 (polygon vertices and circles) and 5000 (return point)",
                                       item.seq, mt)
            i += 1
        return out

    def region(self, name: str, coords: list[list[float]], fence: FenceShape | None,
               velocity: Sequence[float] | None = None) -> Region:
        """A region from local coordinates; a broken polygon names its fence item when it has one."""
        try:
            return Region.from_coords(name, coords, velocity)
        except RegionError as e:
            if fence is not None:
                raise MissionSpecError(f"fence polygon: {e.message}", fence.seqs[0], MissionType.FENCE) from None
            raise MissionSpecError(f"region {name}: {e.message}") from None
