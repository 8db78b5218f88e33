"""Generated QGroundControl surveys, the kind ``../shared/missions`` holds, of any size.

:func:`generate_survey` draws, from a seed, K loiter tasks (NAV_LOITER_TIME, ``dwell`` s,
radius ``radius`` m) and Z rectangular exclusion zones in a square of side ``size`` m with
home near its south-west corner, the square as the inclusion fence, a rally point at home and
RTL at the end; it returns the mission, fence and rally items. The zones are boxes of
0.08-0.18 ``size`` per side, kept 1 m + radius from the tasks, home and each other, the tasks
2 radii + 0.5 m apart and 1 m inside the fence. :func:`save_survey` writes the .plan file.
``python -m mission_server.missions.survey_generator K SIZE [--zones Z] [--seed S] OUT``.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink
from shapely.geometry import Point, box

from mission_server.missions.geodesy import LocalFrame
from mission_server.missions.items import MissionItem
from mission_server.missions.plan_file import save_plan_file

__all__ = ["HOME", "Survey", "fence_polygon_items", "generate_survey", "save_survey"]

HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL's home
ALTITUDE = 1.0  # m above home
MAX_TRIES = 20000

Survey = tuple[list[MissionItem], list[MissionItem], list[MissionItem]]


def generate_survey(k: int, size: float, *, zones: int = 3, seed: int = 0, dwell: float = 2.0,
                    radius: float = 0.75, altitude: float = ALTITUDE, home: tuple[float, float, float] = HOME
                    ) -> Survey:
    """(mission, fence, rally) items of a generated survey (module docstring). Raises
    ValueError when ``k`` tasks and ``zones`` zones do not fit in the square."""
    if k < 1 or size <= 4 * radius + 2 or zones < 0:
        raise ValueError(f"no survey of {k} tasks and {zones} zones in a {size:g} m square")
    rng = np.random.default_rng(seed)
    lo, hi = -1.0, size - 1.0  # local metres (east, north) of the square's corners, home at the origin
    homept = Point(0.0, 0.0)
    boxes = []
    for _ in range(MAX_TRIES):
        if len(boxes) == zones:
            break
        w, h = rng.uniform(0.08, 0.18, 2) * size
        x0, y0 = rng.uniform(lo + 1.0, hi - 1.0 - w), rng.uniform(lo + 1.0, hi - 1.0 - h)
        b = box(x0, y0, x0 + w, y0 + h)
        if b.distance(homept) > 1.0 + radius and all(b.distance(o) > 2.0 for o in boxes):
            boxes.append(b)
    tasks: list[np.ndarray] = []
    for _ in range(MAX_TRIES):
        if len(tasks) == k:
            break
        p = rng.uniform(lo + 1.0 + radius, hi - 1.0 - radius, 2)
        q = Point(*p)
        if (all(o.distance(q) > 1.0 + radius for o in boxes) and q.distance(homept) > 2 * radius + 0.5
                and all(np.linalg.norm(p - t) > 2 * radius + 0.5 for t in tasks)):
            tasks.append(p)
    if len(boxes) < zones or len(tasks) < k:
        raise ValueError(f"no survey of {k} tasks and {zones} zones in a {size:g} m square (seed {seed})")
    frame = LocalFrame(*home)

    def lat_lon(p: np.ndarray | tuple[float, float]) -> tuple[int, int]:
        lat, lon, _ = frame.to_global(float(p[0]), float(p[1]))
        return int(round(lat * 1e7)), int(round(lon * 1e7))

    rel = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    hx, hy = lat_lon((0.0, 0.0))
    mission = [MissionItem(0, rel, mavlink.MAV_CMD_NAV_TAKEOFF, param4=math.nan, x=hx, y=hy, z=altitude)]
    for t in tasks:
        x, y = lat_lon(t)
        mission.append(MissionItem(len(mission), rel, mavlink.MAV_CMD_NAV_LOITER_TIME, param1=dwell, param3=radius,
                                   param4=math.nan, x=x, y=y, z=altitude))
    mission.append(MissionItem(len(mission), mavlink.MAV_FRAME_MISSION, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH))
    square = [(lo, lo), (hi, lo), (hi, hi), (lo, hi)]
    fence = fence_polygon_items(square, [list(b.exterior.coords)[:-1] for b in boxes], lat_lon)
    rally = [MissionItem(0, rel, mavlink.MAV_CMD_NAV_RALLY_POINT, x=hx, y=hy, z=altitude,
                         mission_type=mavlink.MAV_MISSION_TYPE_RALLY)]
    return mission, fence, rally


def fence_polygon_items(inclusion: Sequence[tuple[float, float]], exclusions: Sequence[Sequence[tuple[float, float]]],
                        lat_lon: Callable[[tuple[float, float]], tuple[int, int]]) -> list[MissionItem]:
    """The fence plan of one inclusion polygon and exclusion polygons (local vertices;
    ``lat_lon`` gives a vertex's lat/lon in degE7): a FENCE_POLYGON_VERTEX item per vertex,
    param1 the polygon's vertex count."""
    polys = [(mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, list(inclusion))]
    polys += [(mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION, list(o)) for o in exclusions]
    fence: list[MissionItem] = []
    for cmd, poly in polys:
        for v in poly:
            x, y = lat_lon(v)
            fence.append(MissionItem(len(fence), mavlink.MAV_FRAME_GLOBAL_INT, cmd, param1=float(len(poly)), x=x, y=y,
                                     mission_type=mavlink.MAV_MISSION_TYPE_FENCE))
    return fence


def save_survey(path: str | Path, survey: Survey, home: tuple[float, float, float] = HOME) -> Path:
    """Write ``survey`` as a QGroundControl .plan file at ``path``."""
    mission, fence, rally = survey
    save_plan_file(Path(path), mission, fence, rally, home)
    return Path(path)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Write a generated QGroundControl survey (.plan).")
    ap.add_argument("k", type=int, help="number of loiter tasks")
    ap.add_argument("size", type=float, help="side of the square (m)")
    ap.add_argument("out", help="the .plan file to write")
    ap.add_argument("--zones", type=int, default=3, help="exclusion zones (default 3)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    try:
        survey = generate_survey(a.k, a.size, zones=a.zones, seed=a.seed)
    except ValueError as e:
        ap.error(str(e))  # exit 2 with the reason, no traceback
    print(save_survey(a.out, survey))


if __name__ == "__main__":
    main()
