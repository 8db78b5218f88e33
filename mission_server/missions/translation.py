"""Mission items (mission, fence, rally plans) -> a scenario with an MTL specification.

:func:`mission_to_scenario` turns the three plans a ground station uploads into a
:class:`MissionScenario`: a :class:`~mission_server.planning.scenario.Scenario` (built with
``Scenario.from_mapping`` from a FORMAT.md mapping, so every check of the scenario loader
applies) that also records which mission item each task region came from.

The work is shared by four modules: :mod:`~mission_server.missions.spec_settings` (the
settings, moving obstacles and :class:`~mission_server.missions.spec_settings.MissionSpecError`),
:mod:`~mission_server.missions.plan_geometry` (the items as local task regions, fence shapes
and rally points), :mod:`~mission_server.missions.horizon` (the horizon estimate) and this one
(workspace, checks, the specification text and the scenario).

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
    * ``NAV_WAYPOINT`` without hold (QGroundControl's default, p1 = 0) is a pass-through
      point: a task Ti like the others (same radius rule: p2, or ``default_radius`` when 0)
      with dwell 0, ``F Ti`` (the path comes within the acceptance radius at some sample).
      Pass-through points keep their mission order, relative to each other and to the
      neighbouring tasks: ``{path}`` below. With ``waypoints_as_tasks: false`` they are
      ignored instead (noted) and the planner chooses the path. Any task of dwell 0 (a
      ``NAV_LOITER_TIME`` of 0 s too) is a pass-through point.
    * ``NAV_TAKEOFF`` (22), ``NAV_LAND`` (21), ``NAV_RETURN_TO_LAUNCH`` (20) are ignored
      (noted): the end of the mission is the end condition below, whatever RTL / LAND say.
      The commands >= 100 without a path meaning (camera, gimbal, ROI, payload, speed,
      ``CONDITION_DELAY``: :data:`~mission_server.missions.items.KEPT_COMMANDS`) are kept,
      not acted on: each is noted (``mission item 7 IMAGE_START_CAPTURE: kept, not acted
      on (...)``) and listed in ``kept_items``. ``DO_JUMP`` (177) is refused (a loop over
      items has no translation).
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
    * 5000 (fence return point) is kept, not acted on (noted, in ``kept_items``): the
      planned path never leaves the fence, the return point is the autopilot's business.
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
The default is ``{tasks} & {avoid} & {end} & {path}`` (``& {order}`` instead of
``{path}`` when ``ordered``):

* ``{tasks}``: ``F G[0,d1] T1 & F G[0,d2] T2 & ...``
* ``{avoid}``: ``G !(O1 | O2 | ... | M1 | ...)`` (``true`` without obstacles)
* ``{end}``: ``F G END`` as above (``true`` when ``end_at_home`` is false)
* ``{order}``: ``(!T2 U T1) & (!T3 U T2) & ...``: T_{i+1} is not entered before T_i has
  been entered, exactly the paper's phi2 ``!B U A``. Note: *entered*, not *dwell done*: the
  vehicle may touch T_i, visit T_{i+1} and come back to T_i for its dwell. A stricter order
  (no T_{i+1} before T_i's dwell) can be written with ``spec_template``, e.g.
  ``{tasks} & {avoid} & {end} & (!T2 U G[0,2] T1)``.
* ``{path}``: the clauses of ``{order}`` for the consecutive pairs (T_i, T_{i+1}) of which
  at least one is a pass-through point: a path through waypoints keeps their order, while
  two survey tasks with hold times stay unordered unless ``ordered``. A clause whose later
  region T_{i+1} contains the start (and T_i does not) could never hold (T_{i+1} is entered
  at sample 0) and is left out, with a note; the same holds for ``{order}``.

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

import copy
import dataclasses
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

import numpy as np
import shapely
import yaml
from pymavlink.dialects.v20 import common as mavlink
from shapely.geometry import Point, Polygon, box
from shapely.ops import unary_union

from encoders.mtl import MTLError, MTLSyntaxError, atoms, parse
from encoders.mtl.syntax import format_number
from encoders.regions import BOUNDARY_TOL, Region
from mission_server.missions.geodesy import GeodesyError, LocalFrame
from mission_server.missions.horizon import estimate_horizon, top_speed
from mission_server.missions.items import MissionItem, MissionType
from mission_server.missions.plan_geometry import (
    FenceShape,
    PlanReader,
    SurveyTask,
    command_name,
    regular_polygon,
    short_number,
)
from mission_server.missions.spec_settings import (
    AUTO_HORIZON,
    AUTO_STEPS,
    MissionSpecError,
    MissionSpecSettings,
    MovingObstacle,
    mission_model,
)
from mission_server.planning.scenario import MAX_HORIZON, Scenario, ScenarioError
from vehicles import build_model
from vehicles.base import ModelConfigError

__all__ = [
    "MissionScenario",
    "mission_to_scenario",
    "default_vehicle_block",
    "vehicle_block",
    "PLACEHOLDERS",
]

#: The placeholders of ``spec_template``.
PLACEHOLDERS = ("tasks", "avoid", "end", "order", "path", "default")
_PLACEHOLDER_RE = re.compile(r"\{([^{}]*)\}")
_RESERVED_RE = re.compile(r"[TO][0-9]+|RALLY[0-9]*|HOME")
_INCLUSION_FENCES = (mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION)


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
    frame; ``notes``: what was ignored, kept or rounded; ``kept_items``: (mission type, seq,
    command) of the items stored but not acted on (camera, gimbal, payload, speed items, the
    fence return point); ``pass_through``: the task names of dwell 0, in mission order;
    ``mapping``: the FORMAT.md mapping the scenario was validated from (write it as YAML to
    replay with ``plan``).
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
    kept_items: tuple[tuple[int, int, int], ...] = ()
    pass_through: tuple[str, ...] = ()
    mapping: Mapping[str, Any] = field(default_factory=dict)

    @property
    def task_names(self) -> tuple[str, ...]:
        return tuple(self.task_items)

    def to_yaml(self) -> str:
        """The scenario as a FORMAT.md YAML document (``python -m mission_server plan`` reads it)."""
        data = dict(self.mapping)
        data["horizon"] = int(self.horizon)
        return yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=120)


def default_vehicle_block(vehicle: str) -> tuple[dict[str, Any], Any, float]:
    """(vehicle block, cost.input_l1, dt) of the shipped ``ws1-<vehicle>-phi1.yaml`` (for the
    ``unicycle``: ``unicycle/ws1-unicycle-phi1.yaml``).

    Raises MissionSpecError when there is no such file (give ``vehicle_config`` then)."""
    shipped = resources.files("mission_server") / "scenarios"
    name = f"ws1-{vehicle}-phi1.yaml"
    try:  # the nine case studies, then the exact unicycle's folder (as in shared/scenarios)
        res = shipped / name if (shipped / name).is_file() else shipped / vehicle / name
        data = yaml.safe_load(res.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise MissionSpecError(f"no shipped vehicle configuration for {vehicle!r} (ws1-{vehicle}-phi1.yaml); "
                               "give settings.vehicle_config (a scenario 'vehicle' block)") from None
    return dict(data["vehicle"]), data.get("cost", {}).get("input_l1", 1.0), float(data["dt"])


def _merged(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with the keys of ``over`` put in, mappings merged key by key."""
    out = copy.deepcopy(dict(base))
    for k, v in over.items():
        out[k] = _merged(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else copy.deepcopy(v)
    return out


def vehicle_block(s: MissionSpecSettings) -> tuple[dict[str, Any], Any]:
    """(vehicle block, cost.input_l1) of the settings: ``vehicle_config`` merged key by key over
    the shipped block of the vehicle's model (:func:`mission_model`: a ``car`` is the exact
    ``unicycle``) (so ``{bounds: {velocity: 10}}`` changes the top speed
    alone), or as it is for a model without a shipped block; the cost is ``cost``, else the
    shipped one (1.0 without a shipped block)."""
    model = mission_model(s.vehicle)
    try:
        default, default_cost, _ = default_vehicle_block(model)
    except MissionSpecError:
        if s.vehicle_config is None:
            raise
        default, default_cost = {}, 1.0
    if s.vehicle_config is not None:
        over = dict(s.vehicle_config)
        if over.get("model", model) != default.get("model", model):
            default, default_cost = {}, 1.0  # another model's block: nothing to merge with
        block = _merged(default, over)
        block.setdefault("model", model)
    else:
        block = default
    return block, (s.cost if s.cost is not None else default_cost)


# ----------------------------------------------------------------------------- translation


def _round_coords(coords: Iterable[Sequence[float]]) -> list[list[float]]:
    return [[round(float(x), 6) + 0.0, round(float(y), 6) + 0.0] for x, y in coords]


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
    args = (mission_items, fence_items, rally_items, home, moving_obstacles, initial_state, name)
    try:
        return _mission_to_scenario(s, *args)
    except _TooLong as exc:
        long = exc
    steps = [dt for dt in AUTO_STEPS if dt > s.dt and long.flight / dt <= AUTO_HORIZON]
    if not s.auto_dt or not steps:
        raise long.error from None
    sc = _mission_to_scenario(dataclasses.replace(s, dt=steps[0]), *args)
    note = (f"{STEP_NOTE} {sc.dt:g} s ({sc.horizon} steps), not mission_spec.dt = {s.dt:g} s: the "
            f"mission is about {long.flight:.0f} s of flight, {long.horizon} steps of {s.dt:g} s, more than the "
            f"largest horizon ({MAX_HORIZON}); set mission_spec.auto_dt: false to refuse it instead")
    return dataclasses.replace(sc, notes=(*sc.notes, note))


#: how the note on a step lengthened by mission_spec.auto_dt begins
STEP_NOTE = "planned with steps of"


class _TooLong(Exception):
    """The estimated horizon exceeds MAX_HORIZON (``error``: the refusal, when nothing is done)."""

    def __init__(self, error: MissionSpecError, horizon: int, flight: float) -> None:
        super().__init__(str(error))
        self.error, self.horizon, self.flight = error, horizon, flight


def _mission_to_scenario(s: MissionSpecSettings, mission_items, fence_items, rally_items, home,
                         moving_obstacles, initial_state, name) -> MissionScenario:
    if home is None:
        raise MissionSpecError("no home position: the local frame needs home (lat, lon, alt)")
    tr = PlanReader(home, s)
    frame = tr.frame
    tasks = tr.tasks(mission_items)
    fences = tr.fences(fence_items)

    # -- vehicle and start
    block, cost = vehicle_block(s)
    if block.get("model") != mission_model(s.vehicle):
        raise MissionSpecError(f"vehicle_config.model is {block.get('model')!r} "
                               f"but the vehicle setting {s.vehicle!r} is planned as {mission_model(s.vehicle)!r}")
    try:
        model = build_model(mission_model(s.vehicle), block, s.dt)
    except ModelConfigError as e:
        raise MissionSpecError(f"vehicle configuration: {('vehicle.' + e.key) if e.key else 'vehicle'}: "
                               f"{e.message}") from None
    x0: dict[str, Any] = (dict(block.get("initial_state") or {}) if isinstance(block.get("initial_state"), Mapping)
                          else {})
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
    obstacle_polys: dict[str, tuple[Polygon, FenceShape]] = {}
    inclusion: list[FenceShape] = []
    for fz in fences:
        if fz.command in _INCLUSION_FENCES:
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
        region_coords[mname] = {"polygon": _round_coords(coords),
                                "velocity": [float(mo.velocity[0]), float(mo.velocity[1])]}
        obstacle_items[mname] = ()
        moving.append(mname)

    # -- rally and home
    rally: dict[str, tuple[np.ndarray, int]] = {}
    rally_list = [it for it in rally_items]
    for k, it in enumerate(rally_list):
        if it.command != mavlink.MAV_CMD_NAV_RALLY_POINT:
            raise MissionSpecError(f"{command_name(it.command)} ({it.command}) is not a rally point (5100)",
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
                        f"obstacles grown by {short_number(m)} m")

    # -- checks
    def check_point(p: np.ndarray, what: str, seq: int | None, mt: int | None) -> None:
        where = f"{what} at ({short_number(p[0])} m east, {short_number(p[1])} m north of home)"
        if not _inside(ws_poly, p):
            raise MissionSpecError(f"{where} lies outside the inclusion fence ({ws_label})", seq, mt)
        for oname, (poly, fz) in obstacle_polys.items():
            if _strictly_inside(poly, p):
                raise MissionSpecError(f"{where} lies inside obstacle {oname} (exclusion {fz.label})", seq, mt)

    if not tasks and s.spec_template is None:
        hint = ("add a NAV_WAYPOINT (16) or a NAV_LOITER_TIME (19)" if s.waypoints_as_tasks else
                "give a NAV_WAYPOINT a hold time (param 1 > 0), use NAV_LOITER_TIME (19), or set waypoints_as_tasks")
        raise MissionSpecError(f"the mission has no survey task: {hint}")
    static_union = unary_union([p for p, _ in obstacle_polys.values()]) if obstacle_polys else None
    for t in tasks:
        check_point(t.center, f"the task point of {t.name} ({command_name(t.command)})", t.seq, MissionType.MISSION)
        free = Polygon(t.coords).intersection(ws_poly)
        if static_union is not None:
            free = free.difference(static_union)
        if free.area <= 1e-9:
            raise MissionSpecError(f"the task region {t.name} (radius {short_number(t.radius)} m) has no free area "
                                   "inside the workspace outside the obstacles", t.seq, MissionType.MISSION)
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
    parts["tasks"] = " & ".join(f"F G[0,{format_number(t.dwell)}] {t.name}" if t.dwell > 0 else f"F {t.name}"
                                for t in tasks) or "true"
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
    order, path = _order_clauses(tasks, start, tr.notes)
    parts["order"] = " & ".join(order) if order else "true"
    parts["path"] = " & ".join(path) if path else "true"
    default = [parts["tasks"], parts["avoid"], parts["end"], parts["order"] if s.ordered else parts["path"]]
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
        speed = s.speed_fraction * top_speed(model)
        horizon = estimate_horizon(start, [(t.center, t.dwell) for t in tasks], end_point, speed, s.dt,
                                   ordered=s.ordered or any(t.pass_through for t in tasks))
        if horizon > MAX_HORIZON:
            flight = horizon * s.dt
            raise _TooLong(MissionSpecError(
                f"the mission is about {flight:.0f} s of flight ({flight / 60:.0f} min) at {speed:.3g} m/s, "
                f"{horizon} steps of {s.dt:g} s: more than the largest horizon, {MAX_HORIZON} steps. For this "
                f"aircraft set its speed (mission_spec.vehicle_config: {{bounds: {{velocity: ...}}}}) or a longer "
                f"step (mission_spec.dt, e.g. {s.dt * math.ceil(horizon / (0.8 * MAX_HORIZON)):g}); see "
                "docs/serve.example.yaml", None, None), int(horizon), flight)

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
        kept_items=tuple(tr.kept),
        pass_through=tuple(t.name for t in tasks if t.pass_through),
        mapping=_plain(mapping),
    )


def _order_clauses(tasks: Sequence[SurveyTask], start: np.ndarray, notes: list[str]) -> tuple[list[str], list[str]]:
    """(``{order}``, ``{path}``) clauses: ``(!b U a)`` for consecutive tasks (a, b), all pairs for
    ``{order}``, the pairs with a pass-through point for ``{path}``. A pair whose region b
    contains the start while a does not is left out of both (``!b`` fails at sample 0 before
    ``a`` can hold), with a note."""
    order: list[str] = []
    path: list[str] = []
    for a, b in zip(tasks, tasks[1:], strict=False):
        if _inside(Polygon(b.coords), start) and not _inside(Polygon(a.coords), start):
            notes.append(f"mission item {b.seq}: the start lies in {b.name}, so '{a.name} before {b.name}' "
                         f"(!{b.name} U {a.name}) cannot hold and is left out")
            continue
        clause = f"(!{b.name} U {a.name})"
        order.append(clause)
        if a.pass_through or b.pass_through:
            path.append(clause)
    return order, path


def _ordered_regions(coords: Mapping[str, Any], tasks: Sequence[SurveyTask]) -> dict[str, Any]:
    """Tasks first, then obstacles, rally regions and HOME (creation order otherwise)."""
    names = [t.name for t in tasks]
    return {**{n: coords[n] for n in names}, **{n: c for n, c in coords.items() if n not in names}}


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
