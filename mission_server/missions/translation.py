"""Mission items (mission, fence, rally plans) -> a scenario with an MTL specification.

:func:`mission_to_scenario` turns the three plans a ground station uploads into a
:class:`MissionScenario`: a :class:`~mission_server.planning.scenario.Scenario` (built with
``Scenario.from_mapping`` from a FORMAT.md mapping, so every check of the scenario loader
applies) that also records which mission item each task region came from.

Coordinates
-----------
Latitudes / longitudes go to local metres (x east, y north) around home with
:class:`~mission_server.missions.geodesy.LocalFrame`. The vehicle starts at home (0, 0) unless
``initial_state`` says otherwise. Item altitudes are not used: the specification is planar
(the quadrotor's initial height is ``settings.altitude`` or the vehicle block's).

Translation rules
-----------------
mission plan
    * ``NAV_WAYPOINT`` (16) with hold time p1 > 0 and every ``NAV_LOITER_TIME`` (19) is a
      survey task T1, T2, ... (in upload order). Its region is the regular polygon with
      ``task_sides`` sides *inscribed* in the circle of radius r around the item's point
      (every point of the region is within the acceptance radius), r = p2 (acceptance
      radius) for a waypoint, |p3| (loiter radius; its sign is the loiter direction) for
      a loiter, or ``default_radius`` when that is 0. Its dwell d is the hold / loiter time
      rounded UP to a whole number of steps of dt (2.2 s at dt = 0.5 -> 2.5 s; the rounding is
      listed in ``notes``). The task is ``F G[0,d] Ti``: some sample s with Ti at every
      sample of [s, s + d/dt], i.e. d seconds inside.
    * ``NAV_WAYPOINT`` without hold: ignored by default (the planner chooses the path);
      with ``waypoints_as_tasks`` it is a pass-through task ``F Ti`` (dwell 0).
    * ``NAV_TAKEOFF`` (22), ``NAV_LAND`` (21), ``NAV_RETURN_TO_LAUNCH`` (20) and the
      commands >= 100 without a path meaning (``DO_*``, ``CONDITION_*``) are ignored (noted).
      The end of the mission is the end condition below, whatever RTL / LAND say.
      ``DO_JUMP`` (177) is refused (a loop over items has no translation).
    * any other ``NAV_*`` command (< 100) moves the vehicle in a way the specification
      cannot express: :class:`MissionSpecError`.
fence plan
    * exclusion polygons (5002) are obstacles O1, O2, ... (fence order); exclusion circles
      (5004) are obstacles too, as the regular ``circle_sides``-gon *circumscribing* the
      circle (vertices at r / cos(pi / n)), so the whole circle is avoided.
    * the inclusion fence is the workspace: inclusion polygons (5001) must be convex (a
      non-convex one is refused, naming its first item: model the concave part with an
      exclusion polygon instead); an inclusion circle (5003) becomes the ``circle_sides``-gon
      *inscribed* in it, so the vehicle stays inside the circle. Several inclusion fences of
      one inclusion group (p2) are intersected (MAVLink: inside all fences of a group);
      several groups (inside any one group: a union, not convex) are refused.
    * no inclusion fence: the workspace is the bounding box of home, the start, the tasks,
      the rally regions and the static obstacles, grown by ``workspace_margin`` metres.
    * 5000 (fence return point) is ignored (noted).
rally plan and the end
    * each rally point (5100) is a region RALLY (one point) or RALLY1, RALLY2, ... (several):
      the regular ``task_sides``-gon inscribed in the circle of radius ``home_radius``.
    * HOME is that polygon around home; it is part of the scenario only when the
      specification names it.
    * ``end_at_home``: the mission ends in the rally region (any of them), or in HOME when
      there is no rally point: ``F G END`` with END = ``RALLY`` / ``(RALLY1 | RALLY2 ...)`` /
      ``HOME``. Under FORMAT.md's semantics ``G p`` (unbounded) at sample s holds when p holds
      at every sample s..N, so ``F G p`` holds at 0 exactly when p holds at the last sample N:
      "the last position lies in END", without naming N (the spec stays valid for any
      horizon, and a longer horizon keeps every plan of a shorter one when the vehicle can
      wait in END). FORMAT's ``loop`` (last position = first position) is not used: it is an
      equality, stronger than ending inside a region.
moving obstacles
    A plain mission cannot carry one. ``moving_obstacles`` (:class:`MovingObstacle`: a
    polygon in lat/lon at planning time 0 and a velocity [v_east, v_north] m/s; from the
    ``mtlObstacles`` key of a .plan file or ``mission_spec.moving_obstacles`` of the
    server configuration) become regions M1, M2, ... (or their own names) avoided like the
    obstacles.

The specification
-----------------
The default is ``{tasks} & {avoid} & {end}`` (``& {order}`` too when ``ordered``):

* ``{tasks}``: ``F G[0,d1] T1 & F G[0,d2] T2 & ...``
* ``{avoid}``: ``G !(O1 | O2 | ... | M1 | ...)`` (``true`` without obstacles)
* ``{end}``: ``F G END`` as above (``true`` when ``end_at_home`` is false)
* ``{order}``: ``(!T2 U T1) & (!T3 U T2) & ...``: T_{i+1} is not entered before T_i has
  been entered, exactly the paper's phi2 ``!B U A``. Note: *entered*, not *dwell done*: the
  vehicle may touch T_i, visit T_{i+1} and come back to T_i for its dwell. A stricter order
  (no T_{i+1} before T_i's dwell) can be written with ``spec_template``, e.g.
  ``{tasks} & {avoid} & {end} & (!T2 U G[0,2] T1)``.

Staying in the workspace is not a formula: the workspace constraint of FORMAT.md holds at
every sample. ``spec_template`` replaces the default with any formula of the MTL grammar
over the region names (T1.., O1.., M1.., RALLY.., HOME) and the placeholders above plus
``{default}`` (the default specification); each placeholder expands in parentheses, or to
``true`` when empty. ``{`` / ``}`` are not part of the MTL grammar, so there is no escaping.

Errors
------
A mission that cannot be translated raises :class:`MissionSpecError` naming the item
(``fence item 7: ...``): no task, a fence polygon of fewer than 3 vertices or with a broken
vertex sequence, a self-intersecting polygon, a non-convex inclusion polygon, a task, rally
point or start outside the workspace or inside a static obstacle, a task farther than
``max_distance`` from home, a position in a non-global frame, a NAV command without a
translation, a template naming an unknown region.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

import numpy as np
import shapely
import yaml
from shapely.geometry import Point, Polygon, box
from shapely.ops import unary_union

from encoders.mtl import MTLError, MTLSyntaxError, atoms, parse
from encoders.mtl.syntax import KEYWORDS, NAME_RE
from encoders.regions import BOUNDARY_TOL, Region, RegionError
from mission_server.missions.geodesy import GeodesyError, LocalFrame
from mission_server.missions.items import MissionItem, MissionType
from mission_server.planning.scenario import Scenario, ScenarioError
from vehicles import MODEL_NAMES, build_model
from vehicles.base import ModelConfigError, VehicleModel

__all__ = [
    "MissionSpecError",
    "MissionSpecSettings",
    "MovingObstacle",
    "MissionScenario",
    "mission_to_scenario",
    "parse_mission_config",
    "default_vehicle_block",
    "regular_polygon",
    "estimate_horizon",
    "PLACEHOLDERS",
]

CMD_NAV_WAYPOINT = 16
CMD_NAV_LOITER_TIME = 19
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_JUMP = 177
CMD_FENCE_RETURN_POINT = 5000
CMD_FENCE_POLYGON_INCLUSION = 5001
CMD_FENCE_POLYGON_EXCLUSION = 5002
CMD_FENCE_CIRCLE_INCLUSION = 5003
CMD_FENCE_CIRCLE_EXCLUSION = 5004
CMD_RALLY_POINT = 5100
_IGNORED_NAV = {CMD_NAV_RETURN_TO_LAUNCH: "the end condition decides where the mission ends",
                CMD_NAV_LAND: "the end condition decides where the mission ends",
                CMD_NAV_TAKEOFF: "take-off is done by the mission manager before the plan starts"}
_GLOBAL_FRAMES = frozenset({0, 3, 5, 6})  # float and *_INT global frames (lat/lon in x/y)

#: The placeholders of ``spec_template``.
PLACEHOLDERS = ("tasks", "avoid", "end", "order", "default")
_PLACEHOLDER_RE = re.compile(r"\{([^{}]*)\}")
_RESERVED_RE = re.compile(r"[TO][0-9]+|RALLY[0-9]*|HOME")

_BOOL_KEYS = ("ordered", "end_at_home", "waypoints_as_tasks")


class MissionSpecError(ValueError):
    """A mission that cannot be turned into a specification.

    ``seq`` and ``mission_type`` name the offending item when there is one; ``str(e)``
    starts with ``"<plan> item <seq>: "`` then.
    """

    def __init__(self, message: str, seq: int | None = None, mission_type: int | None = None) -> None:
        self.reason = message
        self.seq = seq
        self.mission_type = mission_type
        where = ""
        if seq is not None:
            where = f"{_plan_name(mission_type)} item {seq}: "
        super().__init__(where + message)


def _plan_name(mission_type: int | None) -> str:
    try:
        return MissionType(int(mission_type)).name.lower() if mission_type is not None else "mission"
    except ValueError:
        return f"type {mission_type}"


def _command_name(cmd: int) -> str:
    try:
        from pymavlink.dialects.v20 import common

        entry = common.enums["MAV_CMD"].get(int(cmd))
        if entry is not None and not entry.name.endswith("ENUM_END"):
            return entry.name[len("MAV_CMD_"):] if entry.name.startswith("MAV_CMD_") else entry.name
    except Exception:  # noqa: BLE001 - a name is a nicety
        pass
    return f"command {cmd}"


def _f(x: float) -> str:
    return f"{x:.6g}"


# ----------------------------------------------------------------------------- settings


@dataclass
class MissionSpecSettings:
    """How a mission becomes a scenario (see the module docstring).

    ``default_radius`` (m): task radius when the item gives 0. ``ordered``: add the
    precedence clauses. ``end_at_home``: add the end condition. ``home_radius`` (m): radius of
    HOME and RALLY regions. ``spec_template``: a formula replacing the default. ``vehicle``:
    model name; ``vehicle_config``: the scenario ``vehicle`` block (default: the block of the
    shipped ``ws1-<vehicle>-phi1.yaml``); ``cost``: ``cost.input_l1`` (default: that file's, else
    1.0). ``dt`` (s). ``horizon``: steps N (None: :func:`estimate_horizon`). ``altitude``: the
    quadrotor's initial z (m above home; None: the vehicle block's). ``workspace_margin`` (m):
    margin of the bounding-box workspace. ``task_sides`` / ``circle_sides``: polygon sides of
    task / HOME / RALLY regions and of fence circles. ``waypoints_as_tasks``: waypoints without
    hold become pass-through tasks. ``speed_fraction``: fraction of the top speed assumed by
    :func:`estimate_horizon`. ``max_distance`` (m): farthest position from home accepted.
    ``name``: scenario name.
    """

    default_radius: float = 1.0
    ordered: bool = False
    end_at_home: bool = True
    home_radius: float = 0.5
    spec_template: str | None = None
    vehicle: str = "quadrotor"
    vehicle_config: Mapping[str, Any] | None = None
    cost: Any = None
    dt: float = 0.5
    horizon: int | None = None
    altitude: float | None = None
    workspace_margin: float = 2.0
    task_sides: int = 8
    circle_sides: int = 16
    waypoints_as_tasks: bool = False
    speed_fraction: float = 0.75
    max_distance: float = 20_000.0
    name: str = "mission"

    def __post_init__(self) -> None:
        def positive(name: str, allow_zero: bool = False) -> None:
            v = getattr(self, name)
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and (
                v >= 0 if allow_zero else v > 0)
            if not ok:
                raise MissionSpecError(f"setting {name} must be a {'non-negative' if allow_zero else 'positive'} "
                                       f"finite number, got {v!r}")
            setattr(self, name, float(v))

        for name in ("default_radius", "home_radius", "dt", "max_distance"):
            positive(name)
        positive("workspace_margin", allow_zero=True)
        if not (isinstance(self.speed_fraction, (int, float)) and 0 < self.speed_fraction <= 1):
            raise MissionSpecError(f"setting speed_fraction must be in (0, 1], got {self.speed_fraction!r}")
        for name in _BOOL_KEYS:
            if not isinstance(getattr(self, name), bool):
                raise MissionSpecError(f"setting {name} must be true or false, got {getattr(self, name)!r}")
        for name, lo in (("task_sides", 3), ("circle_sides", 3)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise MissionSpecError(f"setting {name} must be an integer >= {lo}, got {v!r}")
        if self.horizon is not None and (isinstance(self.horizon, bool) or not isinstance(self.horizon, int)
                                         or self.horizon < 1):
            raise MissionSpecError(f"setting horizon must be a positive integer number of steps, got {self.horizon!r}")
        if self.altitude is not None:
            if isinstance(self.altitude, bool) or not isinstance(self.altitude, (int, float)) \
                    or not math.isfinite(self.altitude):
                raise MissionSpecError(f"setting altitude must be a finite number of metres, got {self.altitude!r}")
            self.altitude = float(self.altitude)
        if self.vehicle not in MODEL_NAMES:
            raise MissionSpecError(f"setting vehicle: unknown model {self.vehicle!r}; known models: "
                                   f"{', '.join(MODEL_NAMES)}")
        if self.vehicle_config is not None and not isinstance(self.vehicle_config, Mapping):
            raise MissionSpecError("setting vehicle_config must be a mapping (a scenario 'vehicle' block)")
        if self.spec_template is not None and (not isinstance(self.spec_template, str)
                                               or not self.spec_template.strip()):
            raise MissionSpecError("setting spec_template must be a non-empty MTL formula text")
        if not isinstance(self.name, str) or not self.name.strip():
            raise MissionSpecError(f"setting name must be a non-empty string, got {self.name!r}")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any] | None, where: str = "mission_spec") -> "MissionSpecSettings":
        """Settings from a configuration mapping (keys = the field names); unknown keys are errors."""
        if data is None:
            return cls()
        if not isinstance(data, Mapping):
            raise MissionSpecError(f"{where}: expected a mapping of settings, got {type(data).__name__}")
        known = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(str(k) for k in data if k not in known)
        if unknown:
            raise MissionSpecError(f"{where}: unknown setting(s) {', '.join(unknown)}; known: {', '.join(known)}")
        return cls(**dict(data))


@dataclass(frozen=True)
class MovingObstacle:
    """An obstacle the mission plans cannot express: ``polygon`` ((lat, lon) degrees, at
    planning time 0), translating with ``velocity`` (v_east, v_north) m/s. ``name`` None:
    M1, M2, ... in order. JSON / YAML form (the ``.plan`` key ``mtlObstacles`` and the config
    key ``mission_spec.moving_obstacles``)::

        {"name": "M1", "polygon": [[lat, lon], ...], "velocity": [v_east, v_north]}
    """

    polygon: tuple[tuple[float, float], ...]
    velocity: tuple[float, float] = (0.0, 0.0)
    name: str | None = None

    @classmethod
    def from_mapping(cls, data: Any, where: str = "mtlObstacles[0]") -> "MovingObstacle":
        if not isinstance(data, Mapping):
            raise MissionSpecError(f"{where}: expected a mapping with polygon and velocity, got {type(data).__name__}")
        unknown = sorted(str(k) for k in data if k not in ("name", "polygon", "velocity"))
        if unknown:
            raise MissionSpecError(f"{where}: unknown key(s) {', '.join(unknown)}; allowed: name, polygon, velocity")
        if "polygon" not in data:
            raise MissionSpecError(f"{where}.polygon: required key is missing ([[lat, lon], ...] in degrees)")
        pts = []
        poly = data["polygon"]
        if not isinstance(poly, (list, tuple)):
            raise MissionSpecError(f"{where}.polygon: expected a list of [lat, lon] pairs")
        for i, p in enumerate(poly):
            if (not isinstance(p, (list, tuple)) or len(p) != 2
                    or not all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in p)):
                raise MissionSpecError(f"{where}.polygon[{i}]: expected [lat, lon] in degrees, got {p!r}")
            if not (-90 <= p[0] <= 90 and -180 <= p[1] <= 180):
                raise MissionSpecError(f"{where}.polygon[{i}]: [lat, lon] = {list(p)} out of range")
            pts.append((float(p[0]), float(p[1])))
        if len(pts) < 3:
            raise MissionSpecError(f"{where}.polygon: a polygon needs at least 3 vertices, got {len(pts)}")
        v = data.get("velocity", (0.0, 0.0))
        if (not isinstance(v, (list, tuple)) or len(v) != 2
                or not all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in v)):
            raise MissionSpecError(f"{where}.velocity: expected [v_east, v_north] in m/s, got {v!r}")
        name = data.get("name")
        if name is not None and (not isinstance(name, str) or not NAME_RE.match(name) or name in KEYWORDS):
            raise MissionSpecError(f"{where}.name: {name!r} is not an MTL name (letters, digits, _; not a keyword)")
        return cls(tuple(pts), (float(v[0]), float(v[1])), name)

    def to_mapping(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.name is not None:
            out["name"] = self.name
        out["polygon"] = [list(p) for p in self.polygon]
        out["velocity"] = list(self.velocity)
        return out


def parse_mission_config(data: Mapping[str, Any] | None, where: str = "config") \
        -> tuple[MissionSpecSettings, tuple[MovingObstacle, ...]]:
    """The ``mission_spec`` section of a configuration file (the server's YAML or
    ``plan-mission --config``): settings plus ``moving_obstacles`` (a list of
    :class:`MovingObstacle` mappings). A mapping without that section gives the defaults::

        mission_spec:
          default_radius: 1.0
          ordered: false
          spec_template: "{tasks} & {avoid} & F G HOME"
          vehicle: double_integrator
          moving_obstacles:
            - {name: M1, polygon: [[47.39775, 8.54572], ...], velocity: [-0.5, 0.0]}
    """
    if data is None:
        return MissionSpecSettings(), ()
    if not isinstance(data, Mapping):
        raise MissionSpecError(f"{where}: expected a mapping at the top level")
    section = data.get("mission_spec")
    if section is None:
        return MissionSpecSettings(), ()
    if not isinstance(section, Mapping):
        raise MissionSpecError(f"{where}: mission_spec must be a mapping of settings")
    section = dict(section)
    raw = section.pop("moving_obstacles", None) or []
    if not isinstance(raw, (list, tuple)):
        raise MissionSpecError(f"{where}: mission_spec.moving_obstacles must be a list")
    obstacles = tuple(MovingObstacle.from_mapping(o, f"{where}: mission_spec.moving_obstacles[{i}]")
                      for i, o in enumerate(raw))
    return MissionSpecSettings.from_mapping(section, f"{where}: mission_spec"), obstacles


# ----------------------------------------------------------------------------- result


@dataclass(frozen=True, eq=False)
class MissionScenario(Scenario):
    """A :class:`Scenario` built from a mission, with where its parts came from.

    ``task_items``: task region name -> mission item seq (for MISSION_ITEM_REACHED);
    ``task_dwell``: name -> dwell in seconds (rounded up to whole steps); ``task_hold``: name
    -> the time the item asked for; ``obstacle_items``: obstacle name -> fence item seqs (empty
    for moving obstacles); ``workspace_items``: the inclusion fence seqs (empty: bounding box);
    ``rally_items``: rally region -> rally item seq; ``end_region``: the END formula text
    (None without end condition); ``spec_parts``: placeholder -> text; ``frame``: the local
    frame; ``notes``: what was ignored or rounded; ``mapping``: the FORMAT.md mapping the
    scenario was validated from (write it as YAML to replay with ``plan``).
    """

    task_items: Mapping[str, int] = field(default_factory=dict)
    task_dwell: Mapping[str, float] = field(default_factory=dict)
    task_hold: Mapping[str, float] = field(default_factory=dict)
    obstacle_items: Mapping[str, tuple[int, ...]] = field(default_factory=dict)
    workspace_items: tuple[int, ...] = ()
    rally_items: Mapping[str, int] = field(default_factory=dict)
    end_region: str | None = None
    spec_parts: Mapping[str, str] = field(default_factory=dict)
    frame: LocalFrame | None = None
    notes: tuple[str, ...] = ()
    mapping: Mapping[str, Any] = field(default_factory=dict)

    @property
    def task_names(self) -> tuple[str, ...]:
        return tuple(self.task_items)

    def to_yaml(self) -> str:
        """The scenario as a FORMAT.md YAML document (``python -m mission_server plan`` reads it)."""
        data = dict(self.mapping)
        data["horizon"] = int(self.horizon)
        return yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=120)


# ----------------------------------------------------------------------------- geometry


def regular_polygon(center: Sequence[float], radius: float, sides: int, *, circumscribe: bool = False) -> list[list[float]]:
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


def _round_coords(coords: Iterable[Sequence[float]]) -> list[list[float]]:
    return [[round(float(x), 6) + 0.0, round(float(y), 6) + 0.0] for x, y in coords]


# ----------------------------------------------------------------------------- vehicle


def default_vehicle_block(vehicle: str) -> tuple[dict[str, Any], Any, float]:
    """(vehicle block, cost.input_l1, dt) of the shipped ``ws1-<vehicle>-phi1.yaml``.

    Raises MissionSpecError when there is no such file (give ``vehicle_config`` then)."""
    res = resources.files("mission_server") / "scenarios" / f"ws1-{vehicle}-phi1.yaml"
    try:
        data = yaml.safe_load(res.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise MissionSpecError(f"no shipped vehicle configuration for {vehicle!r} (ws1-{vehicle}-phi1.yaml); "
                               "give settings.vehicle_config (a scenario 'vehicle' block)") from None
    return dict(data["vehicle"]), data.get("cost", {}).get("input_l1", 1.0), float(data["dt"])


def _top_speed(model: VehicleModel) -> float:
    """Largest speed along one axis the model allows (m/s); 1.0 when unbounded or unknown."""
    names = list(model.state_names)
    speeds = []
    for s in ("vx", "vy"):
        if s in names:
            i = names.index(s)
            speeds.append(min(abs(model.state_lower[i]), abs(model.state_upper[i])))
    if not speeds and "speed" in model.input_names:
        speeds.append(abs(model.input_upper[list(model.input_names).index("speed")]))
    v = min(speeds) if speeds else math.inf
    return v if math.isfinite(v) and v > 0 else 1.0


def estimate_horizon(start: Sequence[float], tasks: Sequence[tuple[Sequence[float], float]],
                     end: Sequence[float] | None, speed: float, dt: float, *, ordered: bool) -> int:
    """An estimate (not a bound) of the horizon a mission needs, in steps.

    T = L / speed + sum_i (d_i + dt) + 2 s, N = ceil(T / dt), where L is the length of the
    shortest straight-line tour start -> tasks -> end (upload order when ``ordered``; the best
    order over all permutations up to 7 tasks, nearest neighbour beyond) through the task
    centres, d_i the dwells, and ``speed`` the assumed mean speed. Obstacles are ignored.
    ``tasks``: (centre, dwell seconds) pairs.
    """
    pts = [np.asarray(c, dtype=float) for c, _ in tasks]
    s = np.asarray(start, dtype=float)
    e = None if end is None else np.asarray(end, dtype=float)

    def length(order: Sequence[int]) -> float:
        total, cur = 0.0, s
        for i in order:
            total += float(np.linalg.norm(pts[i] - cur))
            cur = pts[i]
        if e is not None:
            total += float(np.linalg.norm(e - cur))
        return total

    n = len(pts)
    if ordered or n <= 1:
        best = length(range(n))
    elif n <= 7:
        best = min(length(p) for p in itertools.permutations(range(n)))
    else:
        left, order, cur = set(range(n)), [], s
        while left:
            j = min(left, key=lambda i: float(np.linalg.norm(pts[i] - cur)))
            order.append(j)
            left.remove(j)
            cur = pts[j]
        best = length(order)
    seconds = best / speed + sum(d + dt for _, d in tasks) + 2.0
    return max(1, int(math.ceil(seconds / dt - 1e-9)))


# ----------------------------------------------------------------------------- translation


@dataclass
class _Task:
    name: str
    seq: int
    command: int
    center: np.ndarray
    radius: float
    hold: float
    dwell: float
    coords: list[list[float]]


@dataclass
class _Fence:
    command: int
    seqs: tuple[int, ...]
    coords: list[list[float]]  # local polygon
    group: int = 0

    @property
    def label(self) -> str:
        return (f"fence item {self.seqs[0]}" if len(self.seqs) == 1
                else f"fence items {self.seqs[0]}-{self.seqs[-1]}")


class _Translator:
    def __init__(self, home: Sequence[float], settings: MissionSpecSettings) -> None:
        if home is None or len(home) not in (2, 3):
            raise MissionSpecError("home must be (lat, lon, alt) in degrees and metres")
        try:
            self.frame = LocalFrame(*[float(h) for h in home])
        except (GeodesyError, TypeError, ValueError) as e:
            raise MissionSpecError(f"home {tuple(home)!r}: {e}") from None
        self.s = settings
        self.notes: list[str] = []

    # -- coordinates
    def local_point(self, item: MissionItem, mission_type: int) -> np.ndarray:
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
    def tasks(self, items: Sequence[MissionItem]) -> list[_Task]:
        out: list[_Task] = []
        dt = self.s.dt
        mt = MissionType.MISSION
        for item in items:
            cmd = item.command
            if cmd in (CMD_NAV_WAYPOINT, CMD_NAV_LOITER_TIME):
                what = "hold time" if cmd == CMD_NAV_WAYPOINT else "loiter time"
                hold = item.param1
                if not math.isfinite(hold) or hold < 0:
                    raise MissionSpecError(f"{_command_name(cmd)}: param 1 ({what}) must be a finite number "
                                           f">= 0 s, got {hold!r}", item.seq, mt)
                if cmd == CMD_NAV_WAYPOINT and hold == 0 and not self.s.waypoints_as_tasks:
                    self.notes.append(f"mission item {item.seq}: NAV_WAYPOINT without hold time ignored "
                                      "(not a survey task)")
                    continue
                radius = item.param2 if cmd == CMD_NAV_WAYPOINT else abs(item.param3)
                rparam = 2 if cmd == CMD_NAV_WAYPOINT else 3
                if not math.isfinite(radius) or radius < 0:
                    raise MissionSpecError(f"{_command_name(cmd)}: param {rparam} (radius) must be a finite number "
                                           f">= 0 m, got {radius!r}", item.seq, mt)
                if radius == 0:
                    radius = self.s.default_radius
                center = self.local_point(item, mt)
                steps = int(math.ceil(hold / dt - 1e-9)) if hold > 0 else 0
                dwell = steps * dt
                name = f"T{len(out) + 1}"
                if dwell != hold:
                    self.notes.append(f"mission item {item.seq}: {what} {_f(hold)} s rounded up to {_f(dwell)} s "
                                      f"({steps} steps of dt = {_f(dt)} s) for {name}")
                coords = regular_polygon(center, radius, self.s.task_sides)
                out.append(_Task(name, item.seq, cmd, center, radius, hold, dwell, coords))
            elif cmd in _IGNORED_NAV:
                self.notes.append(f"mission item {item.seq}: {_command_name(cmd)} ignored ({_IGNORED_NAV[cmd]})")
            elif cmd == CMD_DO_JUMP:
                raise MissionSpecError("DO_JUMP (177) repeats part of the mission; the specification has no loops "
                                       "over items: write the repeated tasks out", item.seq, mt)
            elif cmd < 100 or _command_name(cmd).startswith("NAV_"):
                raise MissionSpecError(f"{_command_name(cmd)} ({cmd}) moves the vehicle in a way the mission-to-MTL "
                                       "translation cannot express; supported: NAV_WAYPOINT (16) with a hold time, "
                                       "NAV_LOITER_TIME (19); ignored: NAV_TAKEOFF, NAV_LAND, NAV_RETURN_TO_LAUNCH",
                                       item.seq, mt)
            else:
                self.notes.append(f"mission item {item.seq}: {_command_name(cmd)} ({cmd}) ignored (no effect on "
                                  "the path)")
        return out

    # -- fence plan
    def fences(self, items: Sequence[MissionItem]) -> list[_Fence]:
        out: list[_Fence] = []
        mt = MissionType.FENCE
        i = 0
        items = list(items)
        while i < len(items):
            item = items[i]
            cmd = item.command
            if cmd in (CMD_FENCE_POLYGON_INCLUSION, CMD_FENCE_POLYGON_EXCLUSION):
                n = item.param1
                if not (math.isfinite(n) and float(n).is_integer() and n >= 3):
                    raise MissionSpecError(f"{_command_name(cmd)}: param 1 (vertex count) must be an integer >= 3, "
                                           f"got {n!r}: a fence polygon needs at least 3 vertices", item.seq, mt)
                n = int(n)
                if i + n > len(items):
                    raise MissionSpecError(f"fence polygon declares {n} vertices but the fence plan ends after "
                                           f"{len(items) - i}", item.seq, mt)
                group = items[i: i + n]
                for v in group[1:]:
                    if v.command != cmd or v.param1 != item.param1 or (
                            cmd == CMD_FENCE_POLYGON_INCLUSION and v.param2 != item.param2):
                        raise MissionSpecError(f"does not continue the fence polygon of {n} vertices starting at "
                                               f"item {item.seq} (same command and vertex count expected)", v.seq, mt)
                pts = [self.local_point(v, mt) for v in group]
                out.append(_Fence(cmd, tuple(v.seq for v in group), [list(p) for p in pts],
                                  int(item.param2) if cmd == CMD_FENCE_POLYGON_INCLUSION and
                                  math.isfinite(item.param2) else 0))
                i += n
                continue
            if cmd in (CMD_FENCE_CIRCLE_INCLUSION, CMD_FENCE_CIRCLE_EXCLUSION):
                r = item.param1
                if not (math.isfinite(r) and r > 0):
                    raise MissionSpecError(f"{_command_name(cmd)}: param 1 (radius) must be > 0 m, got {r!r}",
                                           item.seq, mt)
                c = self.local_point(item, mt)
                incl = cmd == CMD_FENCE_CIRCLE_INCLUSION
                coords = regular_polygon(c, r, self.s.circle_sides, circumscribe=not incl)
                grp = int(item.param2) if incl and math.isfinite(item.param2) else 0
                out.append(_Fence(cmd, (item.seq,), coords, grp))
            elif cmd == CMD_FENCE_RETURN_POINT:
                self.notes.append(f"fence item {item.seq}: FENCE_RETURN_POINT ignored")
            else:
                raise MissionSpecError(f"{_command_name(cmd)} ({cmd}) is not a fence item; fence plans hold "
                                       "5001-5004 (polygon vertices and circles)", item.seq, mt)
            i += 1
        return out

    def region(self, name: str, coords: list[list[float]], fence: _Fence | None,
               velocity: Sequence[float] | None = None) -> Region:
        try:
            return Region.from_coords(name, coords, velocity)
        except RegionError as e:
            if fence is not None:
                raise MissionSpecError(f"fence polygon: {e.message}", fence.seqs[0], MissionType.FENCE) from None
            raise MissionSpecError(f"region {name}: {e.message}") from None


def _inside(poly: Polygon, p: np.ndarray) -> bool:
    return poly.distance(Point(float(p[0]), float(p[1]))) <= BOUNDARY_TOL


def _strictly_inside(poly: Polygon, p: np.ndarray) -> bool:
    pt = Point(float(p[0]), float(p[1]))
    return poly.contains(pt) and poly.exterior.distance(pt) > BOUNDARY_TOL


def mission_to_scenario(
    mission_items: Sequence[MissionItem],
    fence_items: Sequence[MissionItem] = (),
    rally_items: Sequence[MissionItem] = (),
    home: Sequence[float] | None = None,
    settings: MissionSpecSettings | None = None,
    moving_obstacles: Iterable[MovingObstacle | Mapping[str, Any]] = (),
    *,
    initial_state: Mapping[str, float] | None = None,
    name: str | None = None,
) -> MissionScenario:
    """The scenario of a mission (see the module docstring for the rules).

    ``home``: (lat, lon, alt), the origin of the local frame. ``initial_state``: state name ->
    value in the local frame (x east, y north metres from home, z up; e.g. the vehicle's
    position when the mission starts); not named: x = y = 0 (home), the rest from the vehicle
    block (and ``settings.altitude`` for the quadrotor's z). Raises :class:`MissionSpecError`.
    """
    s = settings or MissionSpecSettings()
    if home is None:
        raise MissionSpecError("no home position: the local frame needs home (lat, lon, alt)")
    tr = _Translator(home, s)
    frame = tr.frame
    tasks = tr.tasks(mission_items)
    fences = tr.fences(fence_items)

    # -- vehicle and start
    if s.vehicle_config is not None:
        block = dict(s.vehicle_config)
        block.setdefault("model", s.vehicle)
        cost = s.cost if s.cost is not None else 1.0
    else:
        block, cost, _ = default_vehicle_block(s.vehicle)
        if s.cost is not None:
            cost = s.cost
    if block.get("model") != s.vehicle:
        raise MissionSpecError(f"vehicle_config.model is {block.get('model')!r} but the vehicle setting is {s.vehicle!r}")
    try:
        model = build_model(s.vehicle, block, s.dt)
    except ModelConfigError as e:
        raise MissionSpecError(f"vehicle configuration: {('vehicle.' + e.key) if e.key else 'vehicle'}: {e.message}") from None
    x0: dict[str, Any] = dict(block.get("initial_state") or {}) if isinstance(block.get("initial_state"), Mapping) else {}
    ix, iy = model.position_index
    xname, yname = model.state_names[ix], model.state_names[iy]
    x0[xname], x0[yname] = 0.0, 0.0
    if s.altitude is not None and "z" in model.state_names:
        x0["z"] = s.altitude
    for k, v in (initial_state or {}).items():
        if k not in model.state_names:
            raise MissionSpecError(f"initial_state: unknown state {k!r} of model {model.name} "
                                   f"(states: {', '.join(model.state_names)})")
        x0[k] = float(v)
    block["initial_state"] = {k: float(v) for k, v in x0.items()}
    start = np.array([x0[xname], x0[yname]], dtype=float)

    # -- regions: obstacles
    regions: dict[str, Region] = {}
    region_coords: dict[str, dict[str, Any]] = {}
    obstacle_items: dict[str, tuple[int, ...]] = {}
    obstacle_polys: dict[str, tuple[Polygon, _Fence]] = {}
    inclusion: list[_Fence] = []
    for fz in fences:
        if fz.command in (CMD_FENCE_POLYGON_INCLUSION, CMD_FENCE_CIRCLE_INCLUSION):
            inclusion.append(fz)
            continue
        oname = f"O{len(obstacle_items) + 1}"
        reg = tr.region(oname, fz.coords, fz)
        regions[oname] = reg
        region_coords[oname] = {"polygon": _round_coords(fz.coords)}
        obstacle_items[oname] = fz.seqs
        obstacle_polys[oname] = (reg.polygon, fz)

    moving: list[str] = []
    for k, mo in enumerate(moving_obstacles):
        if isinstance(mo, Mapping):
            mo = MovingObstacle.from_mapping(mo, f"moving obstacle {k}")
        mname = mo.name or f"M{len(moving) + 1}"
        if mname in regions or _RESERVED_RE.fullmatch(mname):
            raise MissionSpecError(f"moving obstacle name {mname!r} is already used or reserved (tasks are T1.., "
                                   "obstacles O1.., rally regions RALLY / RALLY1.., and HOME)")
        try:
            local = frame.to_local_points(np.asarray(mo.polygon, dtype=float))
        except GeodesyError as e:
            raise MissionSpecError(f"moving obstacle {mname}: {e}") from None
        coords = local.tolist()
        regions[mname] = tr.region(mname, coords, None, mo.velocity)
        region_coords[mname] = {"polygon": _round_coords(coords), "velocity": [float(mo.velocity[0]), float(mo.velocity[1])]}
        obstacle_items[mname] = ()
        moving.append(mname)

    # -- rally and home
    rally: dict[str, tuple[np.ndarray, int]] = {}
    rally_list = [it for it in rally_items]
    for k, it in enumerate(rally_list):
        if it.command != CMD_RALLY_POINT:
            raise MissionSpecError(f"{_command_name(it.command)} ({it.command}) is not a rally point (5100)",
                                   it.seq, MissionType.RALLY)
        rname = "RALLY" if len(rally_list) == 1 else f"RALLY{k + 1}"
        rally[rname] = (tr.local_point(it, MissionType.RALLY), it.seq)
    home_coords = regular_polygon((0.0, 0.0), s.home_radius, s.task_sides)

    # -- workspace
    workspace_items: tuple[int, ...] = ()
    if inclusion:
        groups = sorted({fz.group for fz in inclusion})
        if len(groups) > 1:
            other = next(fz for fz in inclusion if fz.group != groups[0])
            raise MissionSpecError(f"inclusion fences of several inclusion groups ({', '.join(map(str, groups))}) "
                                   "mean 'inside any one group', a union that is not a convex workspace; "
                                   "use one group", other.seqs[0], MissionType.FENCE)
        ws_poly: Polygon | None = None
        for fz in inclusion:
            reg = tr.region("workspace", fz.coords, fz)
            if not reg.is_convex:
                raise MissionSpecError(f"the inclusion polygon ({fz.label}) is not convex: the workspace must be "
                                       "convex; cut the concave part out with an exclusion polygon instead",
                                       fz.seqs[0], MissionType.FENCE)
            ws_poly = reg.polygon if ws_poly is None else ws_poly.intersection(reg.polygon)
            workspace_items += fz.seqs
        if ws_poly is None or ws_poly.is_empty or ws_poly.area <= 0 or not isinstance(ws_poly, Polygon):
            raise MissionSpecError("the inclusion fences do not overlap: the workspace (their intersection) is empty",
                                   inclusion[-1].seqs[0], MissionType.FENCE)
        ws_coords = [list(c) for c in shapely.get_coordinates(ws_poly.exterior)[:-1]]
        ws_label = ", ".join(fz.label for fz in inclusion)
    else:
        shapes = [Point(0.0, 0.0), Point(*start)] + [Polygon(t.coords) for t in tasks]
        shapes += [Point(*p).buffer(s.home_radius) for p, _ in rally.values()]
        shapes += [p for p, _ in obstacle_polys.values()]
        x_lo, y_lo, x_hi, y_hi = unary_union(shapes).bounds
        m = s.workspace_margin
        ws_poly = box(x_lo - m, y_lo - m, x_hi + m, y_hi + m)
        ws_coords = [list(c) for c in shapely.get_coordinates(ws_poly.exterior)[:-1]]
        ws_label = "the bounding-box workspace"
        tr.notes.append(f"no inclusion fence: workspace = bounding box of home, start, tasks, rally points and "
                        f"obstacles grown by {_f(m)} m")

    # -- checks
    def check_point(p: np.ndarray, what: str, seq: int | None, mt: int | None) -> None:
        if not _inside(ws_poly, p):
            raise MissionSpecError(f"{what} at ({_f(p[0])} m east, {_f(p[1])} m north of home) lies outside the "
                                   f"inclusion fence ({ws_label})", seq, mt)
        for oname, (poly, fz) in obstacle_polys.items():
            if _strictly_inside(poly, p):
                raise MissionSpecError(f"{what} at ({_f(p[0])} m east, {_f(p[1])} m north of home) lies inside "
                                       f"obstacle {oname} (exclusion {fz.label})", seq, mt)

    if not tasks and s.spec_template is None:
        raise MissionSpecError("the mission has no survey task: give a NAV_WAYPOINT a hold time (param 1 > 0) "
                               "or use NAV_LOITER_TIME (19)")
    static_union = unary_union([p for p, _ in obstacle_polys.values()]) if obstacle_polys else None
    for t in tasks:
        check_point(t.center, f"the task point of {t.name} ({_command_name(t.command)})", t.seq, MissionType.MISSION)
        free = Polygon(t.coords).intersection(ws_poly)
        if static_union is not None:
            free = free.difference(static_union)
        if free.area <= 1e-9:
            raise MissionSpecError(f"the task region {t.name} (radius {_f(t.radius)} m) has no free area inside the "
                                   "workspace outside the obstacles", t.seq, MissionType.MISSION)
    for rname, (p, seq) in rally.items():
        check_point(p, f"rally point {rname}", seq, MissionType.RALLY)
    check_point(start, "the start position", None, None)

    for t in tasks:
        regions[t.name] = tr.region(t.name, t.coords, None)
        region_coords[t.name] = {"polygon": _round_coords(t.coords)}
    for rname, (p, _) in rally.items():
        coords = regular_polygon(p, s.home_radius, s.task_sides)
        regions[rname] = tr.region(rname, coords, None)
        region_coords[rname] = {"polygon": _round_coords(coords)}
    home_region = tr.region("HOME", home_coords, None)

    # -- specification
    parts: dict[str, str] = {}
    parts["tasks"] = " & ".join(f"F G[0,{_num(t.dwell)}] {t.name}" if t.dwell > 0 else f"F {t.name}" for t in tasks) or "true"
    avoid = list(obstacle_items)
    parts["avoid"] = f"G !({' | '.join(avoid)})" if len(avoid) > 1 else (f"G !{avoid[0]}" if avoid else "true")
    end_region: str | None = None
    if rally:
        end_text = next(iter(rally)) if len(rally) == 1 else "(" + " | ".join(rally) + ")"
    else:
        end_text = "HOME"
    if s.end_at_home:
        end_region = end_text
        parts["end"] = f"F G {end_text}"
    else:
        parts["end"] = "true"
    order = [f"(!{b.name} U {a.name})" for a, b in zip(tasks, tasks[1:])]
    parts["order"] = " & ".join(order) if order else "true"
    default = [parts["tasks"], parts["avoid"], parts["end"]] + ([parts["order"]] if s.ordered else [])
    parts["default"] = " & ".join(p for p in default if p != "true") or "true"
    if s.spec_template is None:
        spec_text = parts["default"]
    else:
        spec_text = _expand_template(s.spec_template, parts)

    try:
        formula = parse(spec_text)
    except MTLSyntaxError as e:
        raise MissionSpecError(f"the specification does not parse: {e}") from None
    except MTLError as e:
        raise MissionSpecError(f"the specification is invalid: {e}") from None
    named = atoms(formula)
    if "HOME" in named and "HOME" not in regions:
        regions["HOME"] = home_region
        region_coords["HOME"] = {"polygon": _round_coords(home_coords)}
        if not _inside(ws_poly, np.zeros(2)):
            raise MissionSpecError(f"home lies outside the inclusion fence ({ws_label}) but the specification "
                                   "ends the mission there")
    unknown = sorted(named - set(regions))
    if unknown:
        raise MissionSpecError(f"the specification names unknown region(s) {', '.join(unknown)}; known: "
                               f"{', '.join(list(regions) + (['HOME'] if 'HOME' not in regions else []))}")

    # -- horizon
    if s.horizon is not None:
        horizon = s.horizon
    else:
        end_point = None
        if end_region is not None:
            end_point = next(iter(rally.values()))[0] if rally else np.zeros(2)
        horizon = estimate_horizon(start, [(t.center, t.dwell) for t in tasks], end_point,
                                   s.speed_fraction * _top_speed(model), s.dt, ordered=s.ordered)

    scen_name = name or s.name
    mapping: dict[str, Any] = {
        "name": scen_name,
        "dt": s.dt,
        "horizon": int(horizon),
        "workspace": {"polygon": _round_coords(ws_coords)},
        "vehicle": block,
        "cost": {"input_l1": cost},
        "regions": _ordered_regions(region_coords, tasks),
        "spec": spec_text,
    }
    try:
        sc = Scenario.from_mapping(_plain(mapping), source=f"<mission {scen_name}>")
    except ScenarioError as e:
        raise MissionSpecError(f"the scenario built from the mission is invalid: {e.key}: {e.message}") from None
    base = {f.name: getattr(sc, f.name) for f in dataclasses.fields(Scenario)}
    return MissionScenario(
        **base,
        task_items={t.name: t.seq for t in tasks},
        task_dwell={t.name: t.dwell for t in tasks},
        task_hold={t.name: t.hold for t in tasks},
        obstacle_items=obstacle_items,
        workspace_items=workspace_items,
        rally_items={k: v[1] for k, v in rally.items()},
        end_region=end_region,
        spec_parts=parts,
        frame=frame,
        notes=tuple(tr.notes),
        mapping=_plain(mapping),
    )


def _ordered_regions(coords: Mapping[str, Any], tasks: Sequence[_Task]) -> dict[str, Any]:
    """Tasks first, then obstacles, rally regions and HOME (creation order otherwise)."""
    names = [t.name for t in tasks]
    return {**{n: coords[n] for n in names}, **{n: c for n, c in coords.items() if n not in names}}


def _num(x: float) -> str:
    if float(x).is_integer():
        return str(int(x))
    return f"{x:.12g}"


def _expand_template(template: str, parts: Mapping[str, str]) -> str:
    def sub(m: re.Match) -> str:
        key = m.group(1).strip()
        if key not in parts:
            raise MissionSpecError(f"spec_template: unknown placeholder {{{m.group(1)}}}; placeholders: "
                                   f"{', '.join('{' + p + '}' for p in PLACEHOLDERS)}")
        text = parts[key]
        return text if text == "true" or _one_group(text) else f"({text})"

    out = _PLACEHOLDER_RE.sub(sub, template)
    if "{" in out or "}" in out:
        raise MissionSpecError("spec_template: unbalanced '{' or '}' (placeholders are written {tasks}, {avoid}, ...)")
    return out


def _one_group(text: str) -> bool:
    """True when ``text`` is one parenthesised group, e.g. ``(!T2 U T1)``."""
    if not (text.startswith("(") and text.endswith(")")):
        return False
    depth = 0
    for i, ch in enumerate(text):
        depth += ch == "("
        depth -= ch == ")"
        if depth == 0 and i < len(text) - 1:
            return False
    return True


def _plain(value: Any) -> Any:
    """Plain Python data (no numpy scalars, tuples or mapping proxies) for validation and YAML."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    return value
