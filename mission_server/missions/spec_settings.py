"""What a user sets for the translation of a mission into a scenario, and its error.

:class:`MissionSpecSettings` holds the knobs of
:func:`~mission_server.missions.translation.mission_to_scenario` (task radius, order, end
condition, vehicle, horizon, polygon sides, ...), checked when built; :class:`MovingObstacle`
is an obstacle a MAVLink plan cannot carry (a polygon in lat/lon and a velocity), from a
.plan's ``mtlObstacles`` or a configuration; :func:`parse_mission_config` reads both from the
``mission_spec`` section of a configuration. :class:`MissionSpecError` is what every step of
the translation raises: a message a user can act on, naming the plan item when there is one.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from encoders.mtl.syntax import KEYWORDS, NAME_RE
from mission_server.missions.items import MissionType
from vehicles import MODEL_NAMES

__all__ = [
    "MissionSpecError",
    "MissionSpecSettings",
    "MovingObstacle",
    "parse_mission_config",
]

_BOOL_KEYS = ("ordered", "end_at_home", "waypoints_as_tasks", "auto_dt")


#: the steps (s) a mission too long for its ``dt`` may be planned at (``auto_dt``), and the horizon
#: it is brought under. Longer steps than 2 s are not tried: at 3 s the staged plan of a 50-task
#: 2 km survey found nothing in 60 s (docs/benchmarks.md, "Long missions at a longer step")
AUTO_STEPS = (1.0, 1.5, 2.0)
AUTO_HORIZON = 8000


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


#: the planning model of a mission's vehicle where it is not the vehicle's own name: a ground
#: robot (``car``) drives what it plans only with the exact unicycle (FORMAT.md ``unicycle``);
#: the seed paper's linearization (FORMAT.md ``car``) lets it slide sideways at zero cost
VEHICLE_MODELS = {"car": "unicycle", "car_linearized": "car"}
#: the vehicle names a mission takes
MISSION_VEHICLES = tuple(MODEL_NAMES) + ("car_linearized",)


def mission_model(vehicle: str) -> str:
    """The model (vehicles.MODEL_NAMES) a mission's ``vehicle`` is planned with."""
    return VEHICLE_MODELS.get(vehicle, vehicle)


@dataclass
class MissionSpecSettings:
    """How a mission becomes a scenario (the rules: :mod:`mission_server.missions.translation`).

    ``default_radius`` (m): task radius when the item gives 0. ``ordered``: add the
    precedence clauses. ``end_at_home``: add the end condition. ``home_radius`` (m): radius of
    HOME and RALLY regions. ``spec_template``: a formula replacing the default. ``vehicle``:
    model name (:data:`MISSION_VEHICLES`: a ``car`` is planned as the exact ``unicycle``, the
    seed paper's linearized car is ``car_linearized``, :func:`mission_model`);
    ``vehicle_config``: the scenario ``vehicle`` block (default: the block of the shipped
    ``ws1-<model>-phi1.yaml``); ``cost``: ``cost.input_l1`` (default: that file's, else
    1.0). ``dt`` (s). ``auto_dt``: a mission whose estimated horizon at ``dt`` exceeds the largest
    horizon is planned at the shortest longer step of :data:`AUTO_STEPS` that brings it under
    :data:`AUTO_HORIZON` steps (a note says so; false: it is refused). ``horizon``: steps N (None:
    :func:`~mission_server.missions.horizon.estimate_horizon`). ``altitude``: the quadrotor's
    initial z (m above home; None: the vehicle block's). ``workspace_margin`` (m): margin of the
    bounding-box workspace. ``task_sides`` / ``circle_sides``: polygon sides of task / HOME /
    RALLY regions and of fence circles. ``waypoints_as_tasks``: waypoints without hold are
    pass-through points of the path, in mission order (default; false: they are ignored).
    ``speed_fraction``: fraction of the top speed assumed by the horizon
    estimate. ``max_distance`` (m): farthest position from home accepted.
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
    auto_dt: bool = True
    horizon: int | None = None
    altitude: float | None = None
    workspace_margin: float = 2.0
    task_sides: int = 8
    circle_sides: int = 16
    waypoints_as_tasks: bool = True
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
        if self.vehicle not in MISSION_VEHICLES:
            raise MissionSpecError(f"setting vehicle: unknown model {self.vehicle!r}; known models: "
                                   f"{', '.join(MISSION_VEHICLES)}")
        if self.vehicle_config is not None and not isinstance(self.vehicle_config, Mapping):
            raise MissionSpecError("setting vehicle_config must be a mapping (a scenario 'vehicle' block)")
        if self.spec_template is not None and (not isinstance(self.spec_template, str)
                                               or not self.spec_template.strip()):
            raise MissionSpecError("setting spec_template must be a non-empty MTL formula text")
        if not isinstance(self.name, str) or not self.name.strip():
            raise MissionSpecError(f"setting name must be a non-empty string, got {self.name!r}")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any] | None, where: str = "mission_spec") -> MissionSpecSettings:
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
    def from_mapping(cls, data: Any, where: str = "mtlObstacles[0]") -> MovingObstacle:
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
                    or not all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c)
                               for c in p)):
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
