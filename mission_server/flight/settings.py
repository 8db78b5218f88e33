"""The mission manager's settings: :class:`ManagerSettings` (what each one means: its
docstring and docs/flight.md), their
validation and :meth:`ManagerSettings.from_config` from a configuration mapping."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from encoders.solvers.backends import BACKENDS
from mission_server.flight.cycles import ResurveyError, parse_resurvey
from mission_server.flight.setpoints import TYPE_MASK_POSITION_VELOCITY_ACCELERATION, TYPE_MASKS
from mission_server.flight.traffic import TrafficError, TrafficSettings
from mission_server.missions.spec_settings import (
    MissionSpecError,
    MissionSpecSettings,
    MovingObstacle,
    parse_mission_config,
)
from mission_server.planning.receding import IMPROVEMENTS

__all__ = ["ManagerSettings", "ManagerSettingsError"]


class ManagerSettingsError(ValueError):
    """A setting of the mission manager is out of range (the message names it)."""


@dataclass
class ManagerSettings:
    """How the manager plans and flies (see docs/flight.md).

    ``spec``: :class:`~mission_server.missions.spec_settings.MissionSpecSettings` (None: defaults);
    ``moving_obstacles``: :class:`~mission_server.missions.spec_settings.MovingObstacle` list;
    ``home``: (lat, lon, alt) used when the vehicle tells none. ``backend``, ``time_limit``
    (s, everything included), ``gap``, ``threads``: the initial full-horizon plan;
    ``first_plan``: ``staged`` (:func:`staged_plan`, then it is improved for at most
    ``improve_time`` s with ``replan_backend``: its obstacle sides kept, then the full MILP,
    :func:`encoders.heuristics.side_search.solve_near`; stages of at most ``stage_time`` s) or ``milp``
    (the full MILP alone). ``margin`` (m) and ``derate``
    (factor in (0, 1]): the flight margins. ``replan`` with ``replan_backend`` and ``window``
    (steps); ``window_milp``: where each window's MILP runs, ``background`` (after the replan,
    which flies its warm start; what it finds starts the next one) or ``inline`` (inside it),
    :class:`~mission_server.planning.receding.RecedingSettings` ``improvement``. ``speedup``:
    vehicle seconds per wall second (None: measured). ``setpoint_rate``:
    setpoints per vehicle second. ``type_mask``: 3072 (position, velocity, acceleration; the
    default: without the acceleration feed-forward a position controller lags a / (kp kv)
    behind an accelerating reference), 3520 (position, velocity) or 3576 (position).
    ``offboard_warmup``: vehicle seconds of setpoints before OFFBOARD (more than 1: PX4
    takes OFFBOARD only from a stream it has had for more than a second). ``takeoff_altitude``
    (m above home; None: the NAV_TAKEOFF item's relative altitude, else the first task's, else
    the vehicle block's). ``end_action``: ``land`` or ``hold``. ``preplan_delay``: wall seconds
    of quiet after an upload before planning. ``start_tolerance`` (m): a plan made from
    farther away than this is made again at the start. ``command_timeout`` (wall s per try,
    3 tries), ``takeoff_timeout`` (vehicle s), ``offboard_grace`` (vehicle s),
    ``late_report_period`` (wall s). ``telemetry_rate``: wall Hz to ask of the vehicle for
    LOCAL_POSITION_NED and ATTITUDE (MAV_CMD_SET_MESSAGE_INTERVAL; None: its own rates).
    ``replan_nice``: the flight loop (monitor and replans) runs in a thread this much nicer
    than the setpoint stream (Linux; 0: same priority), so that a solver hogging the CPU does
    not starve the stream into the vehicle's offboard failsafe. ``resurvey``: None / false / 0
    (a single mission), true (cycles until stopped or cleared) or the number of cycles
    (``cycles`` gives None, -1 or N). ``traffic``: a :class:`~mission_server.flight.traffic.
    TrafficSettings` (the config's top-level ``traffic:`` section), False (ADSB_VEHICLE is
    ignored) or None (the defaults). ``traffic_replan_time``: wall seconds a plan around
    traffic may take in flight; ``traffic_hold_timeout``: vehicle seconds of holding for
    traffic before the mission is aborted. ``resume_wait``: wall seconds a restarted manager
    waits for the vehicle before it gives up resuming. Failures (docs/flight.md):
    ``vehicle_link_timeout`` wall seconds without a HEARTBEAT from the vehicle mean its link
    is lost (MAVSDK's 3 s); ``vehicle_link_wait`` wall seconds a flight waits for it to come
    back before the mission is aborted (the vehicle's own failsafe has it);
    ``gcs_link_timeout`` wall seconds without a ground station HEARTBEAT mean the ground
    station is gone (the mission goes on); ``solver_grace`` wall seconds a planning may run
    past its time limit before it is given up as hung; ``cycle_plan_tries`` tries, each
    ``cycle_retry_wait`` wall seconds after the last, to plan a cycle (or the rest of one
    after a link loss) that fails (solver timeout or error; traffic) before giving up.
    ``push_geofence``: the fence and rally plans accepted are uploaded to the autopilot too, so
    that its own failsafes know them (:mod:`~mission_server.flight.geofence_push`).
    """

    spec: Any = None
    moving_obstacles: tuple = ()
    home: tuple[float, float, float] | None = None
    backend: str = "scip"
    time_limit: float = 30.0
    first_plan: str = "staged"
    stage_time: float = 3.0
    improve_time: float = 15.0
    gap: float = 0.05
    threads: int = 1
    margin: float = 0.2
    derate: float = 0.75
    replan: bool = True
    replan_backend: str = "scip"
    window: int = 10
    window_milp: str = "background"
    measured_attitude: bool = False
    speedup: float | None = None
    setpoint_rate: float = 20.0
    type_mask: int = TYPE_MASK_POSITION_VELOCITY_ACCELERATION
    offboard_warmup: float = 1.5
    takeoff_altitude: float | None = None
    end_action: str = "land"
    preplan_delay: float = 1.5
    start_tolerance: float = 0.3
    command_timeout: float = 1.0
    takeoff_timeout: float = 30.0
    offboard_grace: float = 0.5
    late_report_period: float = 3.0
    telemetry_rate: float | None = None
    replan_nice: int = 5
    resurvey: Any = None
    traffic: Any = None
    traffic_replan_time: float = 1.0
    traffic_hold_timeout: float = 120.0
    resume_wait: float = 10.0
    vehicle_link_timeout: float = 3.0
    vehicle_link_wait: float = 60.0
    gcs_link_timeout: float = 5.0
    solver_grace: float = 5.0
    cycle_plan_tries: int = 3
    cycle_retry_wait: float = 2.0
    push_geofence: bool = False

    @property
    def cycles(self) -> int | None:
        """Cycles to fly: None = a single mission, -1 = until stopped or cleared, else N."""
        return parse_resurvey(self.resurvey)

    def __post_init__(self) -> None:
        if self.spec is None:
            self.spec = MissionSpecSettings()
        elif isinstance(self.spec, Mapping):
            self.spec = MissionSpecSettings.from_mapping(self.spec)
        obstacles = []
        for i, o in enumerate(self.moving_obstacles or ()):
            obstacles.append(o if isinstance(o, MovingObstacle)
                             else MovingObstacle.from_mapping(o, f"moving_obstacles[{i}]"))
        self.moving_obstacles = tuple(obstacles)
        if self.home is not None:
            if not isinstance(self.home, (list, tuple)) or len(self.home) != 3 \
                    or not all(finite_number(v) for v in self.home):
                raise ManagerSettingsError(f"home must be [lat, lon, alt] (three numbers), got {_show(self.home)}")
            self.home = tuple(float(v) for v in self.home)  # type: ignore[assignment]
        for name in ("backend", "replan_backend"):
            v = str(getattr(self, name)).lower()
            if v not in BACKENDS:
                raise ManagerSettingsError(f"{name}: unknown backend {_show(v)}; choose one of {', '.join(BACKENDS)}")
            setattr(self, name, v)
        if self.window_milp not in IMPROVEMENTS:
            raise ManagerSettingsError(f"window_milp must be one of {', '.join(IMPROVEMENTS)}, "
                                       f"got {_show(self.window_milp)}")
        if self.first_plan not in ("staged", "milp"):
            raise ManagerSettingsError(f"first_plan must be 'staged' or 'milp', got {_show(self.first_plan)}")
        for name in ("time_limit", "setpoint_rate", "command_timeout", "takeoff_timeout", "stage_time"):
            if not (finite_number(getattr(self, name)) and getattr(self, name) > 0):
                raise ManagerSettingsError(f"{name} must be a positive number, got {_show(getattr(self, name))}")
        for name in ("margin", "improve_time", "offboard_warmup", "preplan_delay", "start_tolerance", "offboard_grace",
                     "late_report_period"):
            if not (finite_number(getattr(self, name)) and getattr(self, name) >= 0):
                raise ManagerSettingsError(f"{name} must be a number >= 0, got {_show(getattr(self, name))}")
        if not self.offboard_warmup > 1.0:
            raise ManagerSettingsError(f"offboard_warmup must be more than 1 s of vehicle time (PX4 enters OFFBOARD "
                                       f"only after setpoints for more than 1 s), got {_show(self.offboard_warmup)}")
        if not (finite_number(self.gap) and 0 <= self.gap < 1):
            raise ManagerSettingsError(f"gap must be a relative gap in [0, 1), got {_show(self.gap)}")
        if not (finite_number(self.derate) and 0 < self.derate <= 1):
            raise ManagerSettingsError(f"derate must be a factor in (0, 1], got {_show(self.derate)}")
        for name, lo in (("threads", 1), ("window", 1), ("replan_nice", 0), ("cycle_plan_tries", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ManagerSettingsError(f"{name} must be an integer >= {lo}, got {_show(v)}")
        if self.speedup is not None and not (finite_number(self.speedup) and self.speedup > 0):
            raise ManagerSettingsError(f"speedup must be a positive number (or null: measured), "
                                       f"got {_show(self.speedup)}")
        if self.type_mask not in TYPE_MASKS:
            raise ManagerSettingsError(f"type_mask must be one of {', '.join(map(str, TYPE_MASKS))}, "
                                       f"got {_show(self.type_mask)}")
        if self.takeoff_altitude is not None \
                and not (finite_number(self.takeoff_altitude) and self.takeoff_altitude > 0):
            raise ManagerSettingsError(f"takeoff_altitude must be a positive number of metres, got "
                                       f"{_show(self.takeoff_altitude)}")
        if self.end_action not in ("land", "hold"):
            raise ManagerSettingsError(f"end_action must be 'land' or 'hold', got {_show(self.end_action)}")
        for name in ("replan", "push_geofence"):
            if not isinstance(getattr(self, name), bool):
                raise ManagerSettingsError(f"{name} must be true or false, got {_show(getattr(self, name))}")
        try:
            parse_resurvey(self.resurvey, "resurvey")
        except ResurveyError as e:
            raise ManagerSettingsError(str(e)) from None
        for name in ("traffic_replan_time", "traffic_hold_timeout", "resume_wait", "vehicle_link_timeout",
                     "vehicle_link_wait", "gcs_link_timeout", "solver_grace", "cycle_retry_wait"):
            if not (finite_number(getattr(self, name)) and getattr(self, name) > 0):
                raise ManagerSettingsError(f"{name} must be a positive number of seconds, "
                                           f"got {_show(getattr(self, name))}")
        self.traffic = _traffic_settings(self.traffic, "traffic")

    @classmethod
    def from_config(cls, data: Mapping[str, Any] | None, where: str = "config", **overrides: Any) -> ManagerSettings:
        """Settings from a configuration mapping: the ``mission_manager`` section (keys = the
        field names, except ``spec``, ``moving_obstacles`` and ``traffic``), the ``mission_spec``
        section (:func:`~mission_server.missions.spec_settings.parse_mission_config`) and the ``traffic``
        section (:meth:`~mission_server.flight.traffic.TrafficSettings.from_mapping`, or ``false``).
        ``overrides`` (e.g. from the command line) win; ``ordered=True`` sets ``spec.ordered``."""
        data = data or {}
        if not isinstance(data, Mapping):
            raise ManagerSettingsError(f"{where}: expected a mapping at the top level")
        try:
            spec, obstacles = parse_mission_config(data, where)
        except MissionSpecError as e:
            raise ManagerSettingsError(str(e)) from None
        section = data.get("mission_manager") or {}
        if not isinstance(section, Mapping):
            raise ManagerSettingsError(f"{where}: mission_manager must be a mapping of settings")
        known = [f.name for f in dataclasses.fields(cls) if f.name not in ("spec", "moving_obstacles", "traffic")]
        unknown = sorted(str(k) for k in section if k not in known)
        if unknown:
            raise ManagerSettingsError(f"{where}: mission_manager: unknown setting(s) {', '.join(unknown)}; "
                                       f"known: {', '.join(known)}")
        values = dict(section)
        if "traffic" in data:
            raw = data["traffic"]
            values["traffic"] = False if raw is False else _traffic_settings({} if raw is None else raw,
                                                                             f"{where}: traffic")
        ordered = overrides.pop("ordered", None)
        values.update({k: v for k, v in overrides.items() if v is not None})
        if ordered:
            spec = dataclasses.replace(spec, ordered=True)
        try:
            return cls(spec=spec, moving_obstacles=obstacles, **values)
        except MissionSpecError as e:
            raise ManagerSettingsError(str(e)) from None
        except TypeError as e:
            raise ManagerSettingsError(f"{where}: mission_manager: {e}") from None


def _show(v: Any, limit: int = 40) -> str:
    """``repr(v)`` cut to ``limit`` characters (a 400-digit number from a config file)."""
    try:
        text = repr(v)
    except ValueError:  # an int too large to print
        text = f"<{type(v).__name__} too large to print>"
    return text if len(text) <= limit else text[: limit - 4] + " ..."


def finite_number(v: Any) -> bool:
    """A real number (not a bool) that is finite as a float: a huge int (10**400) is not."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def _traffic_settings(value: Any, where: str) -> Any:
    """``traffic`` of the settings: False (ignore ADSB_VEHICLE), a TrafficSettings, or None
    (the defaults). A mapping is the config's ``traffic:`` section (TrafficSettings.from_mapping;
    its errors name the key)."""
    if value is False or value is None:
        return value
    if isinstance(value, TrafficSettings):
        return value
    if isinstance(value, Mapping):
        try:
            return TrafficSettings.from_mapping(value, where)
        except TrafficError as e:
            raise ManagerSettingsError(str(e)) from None
    raise ManagerSettingsError(f"{where} must be a mapping of traffic settings (radius, height, stale_after, "
                               f"replan_shift, lookahead, max_speed) or false, got {_show(value)}")
