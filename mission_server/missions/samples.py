"""Regenerate the workspace 1 sample missions in this folder (``python -m mission_server.missions.samples``).

Workspace 1 of ``ws1-quadrotor-phi1.yaml`` placed around PX4 SITL's Zurich home
(47.397742 N, 8.545594 E, 488 m) so that home is the scenario's start (0.5, 0.5): scenario
coordinates = local east/north metres around home + (0.5, 0.5). Tasks A, B, C at the region
centres (radius 0.75 m, 2 s): A a NAV_WAYPOINT with hold, B a NAV_LOITER_TIME, C a
NAV_WAYPOINT with hold; O1..O3 exclusion polygons, the 10 m square the inclusion polygon, a
rally point at the start, and the moving obstacle M1 in the .plan's ``mtlObstacles``
extension. Writes ws1.plan, ws1.waypoints and ws1.fence.waypoints (fence + rally).
"""

from __future__ import annotations

import math
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from mission_server.missions.geodesy import LocalFrame
from mission_server.missions.items import MissionItem
from mission_server.missions.plan_file import save_plan_file
from mission_server.missions.spec_settings import MovingObstacle
from mission_server.missions.survey_generator import fence_polygon_items
from mission_server.missions.wpl_file import save_wpl

HERE = Path(__file__).resolve().parent
HOME = (47.397742, 8.545594, 488.0)
START = (0.5, 0.5)  # ws1 coordinates of home
ALT = 1.0           # m above home (the quadrotor's z in the scenario)

TASKS = [("waypoint", (1.75, 8.25)), ("loiter", (8.25, 1.75)), ("waypoint", (8.25, 8.25))]  # A, B, C
WORKSPACE = [(0.0, 0.0), (10.0, 0.0), (10.0, 10.0), (0.0, 10.0)]
OBSTACLES = [
    [(3.5, 3.5), (6.5, 3.5), (6.5, 6.5), (3.5, 6.5)],
    [(1.0, 3.0), (3.0, 3.0), (3.0, 4.5), (1.0, 4.5)],
    [(7.0, 4.5), (9.5, 4.5), (9.5, 5.5), (7.0, 5.5)],
]
M1 = ([(10.0, 1.5), (11.5, 1.5), (11.5, 3.0), (10.0, 3.0)], (-0.5, 0.0))


def main() -> None:
    frame = LocalFrame(*HOME)

    def degE7(p):
        lat, lon, _ = frame.to_global(p[0] - START[0], p[1] - START[1])
        return int(round(lat * 1e7)), int(round(lon * 1e7))

    hx, hy = degE7(START)
    rel_alt = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    mission = [MissionItem(0, rel_alt, mavlink.MAV_CMD_NAV_TAKEOFF, param4=math.nan, x=hx, y=hy, z=ALT)]
    for kind, c in TASKS:
        x, y = degE7(c)
        if kind == "waypoint":
            mission.append(MissionItem(len(mission), rel_alt, mavlink.MAV_CMD_NAV_WAYPOINT, param1=2.0, param2=0.75,
                                       param4=math.nan, x=x, y=y, z=ALT))
        else:
            mission.append(MissionItem(len(mission), rel_alt, mavlink.MAV_CMD_NAV_LOITER_TIME, param1=2.0,
                                       param3=0.75, param4=math.nan, x=x, y=y, z=ALT))
    mission.append(MissionItem(len(mission), mavlink.MAV_FRAME_MISSION, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH))

    fence = fence_polygon_items(WORKSPACE, OBSTACLES, degE7)
    rally = [MissionItem(0, rel_alt, mavlink.MAV_CMD_NAV_RALLY_POINT, x=hx, y=hy, z=ALT,
                         mission_type=mavlink.MAV_MISSION_TYPE_RALLY)]

    poly = []
    for v in M1[0]:
        x, y = degE7(v)
        poly.append((x / 1e7, y / 1e7))
    moving = [MovingObstacle(tuple(poly), M1[1], "M1")]

    save_plan_file(HERE / "ws1.plan", mission, fence, rally, HOME, moving)
    save_wpl(HERE / "ws1.waypoints", mission, HOME)
    save_wpl(HERE / "ws1.fence.waypoints", fence + rally)


if __name__ == "__main__":
    main()
