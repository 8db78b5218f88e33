"""Load and validate scenario YAML files (the contract of scenarios/FORMAT.md).

A scenario fixes the planning problem: the sample time ``dt``, the horizon N (samples
t = 0 .. N at times t * dt), a convex workspace, a vehicle model with its initial state, the
input cost weights, named regions (possibly moving), an MTL specification over the region
names and the optional ``loop`` flag (x(N) position = x(0) position).

Every problem is reported as :class:`ScenarioError` naming the file, the dotted key and what
is wrong (``ws1.yaml: regions.B.polygon: polygon is self-intersecting at (2, 2) (line 24)``).
The first problem found is reported. Besides FORMAT.md, this loader:

- accepts clockwise region vertices (they are reoriented; the orientation carries no
  information for a simple polygon) and a repeated closing vertex;
- accepts ``vehicle.initial_state`` as a full-length list for any model (FORMAT.md asks for
  a list only for ``linear``), and a missing ``initial_state`` (every state starts at 0);
- refuses duplicate keys in a mapping (YAML would silently keep the last one), region names
  that are not MTL names (``[A-Za-z_][A-Za-z0-9_]*``, not a keyword), negative cost weights and
  an initial position outside the workspace.

Hostile files get a ScenarioError too, never an exception of another type, a hang or a
scenario that the planner then cannot handle. Limits (module constants):

- the file: at most :data:`MAX_FILE_BYTES`, UTF-8 (a byte that is not is reported with its
  line and column), YAML nesting at most :data:`MAX_YAML_DEPTH` levels, anchors and aliases
  expanding to at most :data:`MAX_YAML_NODES` values (a "billion laughs" file is refused
  before anything walks it), no recursive alias;
- numbers: ``dt`` in [:data:`MIN_DT`, :data:`MAX_DT`] s, ``horizon`` at most
  :data:`MAX_HORIZON` steps, coordinates within +-:data:`MAX_COORDINATE` m, region speeds at
  most :data:`MAX_SPEED` m/s, cost weights at most :data:`MAX_WEIGHT`, finite interval bounds
  of the spec at most :data:`MAX_HORIZON` steps (``inf`` is the way to say "no bound");
- size: at most :data:`MAX_REGIONS` regions, :data:`MAX_VERTICES` vertices per polygon,
  :data:`MAX_NONCONVEX_VERTICES` for a non-convex one and :data:`MAX_NONCONVEX_TOTAL` over all
  the non-convex ones (the time of a convex decomposition grows like n^2.5 with the vertex
  count n: about 2.5 s at 64 vertices); the spec's nesting is limited by the parser
  (:data:`encoders.mtl.parser.MAX_DEPTH`);
- a vehicle block whose numbers make the model itself fail (e.g. a mass of 1e-308 that
  overflows the dynamics), or give discrete dynamics (A, B, c) with an entry beyond
  +-:data:`MAX_COEFFICIENT` (no MILP solver computes reliably with those; the shipped models
  stay below 100), is reported at ``vehicle``.

:func:`read_yaml` is the same careful reader for other YAML files (server configuration),
with the same ScenarioError(path, key, message).

Why one module of about 860 lines: it is one contract, the scenario file. The reader (YAML
limits, key -> line map), the validator (one method per top-level key) and the
:class:`Scenario` they produce share one error type whose dotted key and line number come from
both the reader and the validator, and one set of limits the module docstring states; split,
each part would import the others' private helpers. :meth:`Scenario.problem` is the one place a
scenario becomes a :class:`~encoders.encoding.problem.PlanningProblem`.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from numbers import Real
from pathlib import Path
from typing import Any

import numpy as np
import shapely
import yaml
from shapely.geometry import LinearRing, Polygon

from encoders.encoding.problem import PlanningProblem
from encoders.mtl import MTLError, MTLSyntaxError, atoms, parse
from encoders.mtl.syntax import KEYWORDS, NAME_RE, Formula, Interval
from encoders.regions import Region, RegionError
from vehicles import MODEL_NAMES, build_model
from vehicles.base import ModelConfigError, VehicleModel

__all__ = [
    "Scenario",
    "ScenarioError",
    "embedded_scenario_names",
    "load_scenario",
    "read_yaml",
    "resolve_scenario",
    "TOP_LEVEL_KEYS",
    "REQUIRED_KEYS",
    "MAX_FILE_BYTES",
    "MAX_YAML_DEPTH",
    "MAX_YAML_NODES",
    "MIN_DT",
    "MAX_DT",
    "MAX_HORIZON",
    "MAX_COORDINATE",
    "MAX_SPEED",
    "MAX_WEIGHT",
    "MAX_COEFFICIENT",
    "MAX_REGIONS",
    "MAX_VERTICES",
    "MAX_NONCONVEX_VERTICES",
    "MAX_NONCONVEX_TOTAL",
]

#: Keys allowed at the top level of a scenario, and the ones that must be present.
TOP_LEVEL_KEYS = ("name", "dt", "horizon", "workspace", "vehicle", "cost", "regions", "spec", "loop")
REQUIRED_KEYS = ("name", "dt", "horizon", "workspace", "vehicle", "cost", "regions", "spec")
_WORKSPACE_KEYS = ("polygon",)
_REGION_KEYS = ("polygon", "velocity")
_COST_KEYS = ("input_l1",)

#: Key used for problems that concern the whole file rather than one entry.
FILE_KEY = "<file>"
YAML_KEY = "<yaml>"
DOCUMENT_KEY = "<document>"

EMBEDDED = "<embedded>"

_BOUND_TOL = 1e-9

#: Limits on hostile or broken files (see the module docstring).
MAX_FILE_BYTES = 4 * 1024 * 1024
MAX_YAML_DEPTH = 64
MAX_YAML_NODES = 200_000
MIN_DT = 1e-4
MAX_DT = 3600.0
MAX_HORIZON = 10_000
MAX_COORDINATE = 1e6
MAX_SPEED = 1e4
MAX_WEIGHT = 1e6
MAX_COEFFICIENT = 1e6
MAX_REGIONS = 2048
MAX_VERTICES = 1000
MAX_NONCONVEX_VERTICES = 64
MAX_NONCONVEX_TOTAL = 256
_MAX_REPR = 60
_MAX_MESSAGE = 300


class ScenarioError(ValueError):
    """An invalid scenario: ``path`` (file or "<embedded>"), ``key`` (dotted, e.g.
    ``regions.B.polygon``), ``message`` (what is wrong) and ``line`` (1-based line of the key
    in the file, None when unknown; already part of ``message``).
    ``str(e) == f"{path}: {key}: {message}"``.
    """

    def __init__(self, path: str, key: str, message: str, line: int | None = None) -> None:
        first, newline, rest = str(message).partition("\n")
        if len(first) > _MAX_MESSAGE:  # e.g. the repr of a 400-digit number in a vertex
            message = f"{first[: _MAX_MESSAGE - 4]} ...{newline}{rest}"
        if line is not None:
            first, newline, rest = message.partition("\n")
            message = f"{first} (line {line}){newline}{rest}"
        self.path = str(path)
        self.key = key
        self.message = message
        self.line = line
        super().__init__(f"{self.path}: {key}: {message}")

    def __reduce__(self):  # keep the attributes through pickling
        return (_rebuild_error, (self.path, self.key, self.message, self.line))


def _rebuild_error(path: str, key: str, message: str, line: int | None) -> ScenarioError:
    err = ScenarioError(path, key, message)
    err.line = line
    return err


# ----------------------------------------------------------------------------- Scenario


@dataclass(frozen=True, eq=False)
class Scenario:
    """A validated scenario; see the module docstring and FORMAT.md for the meaning."""

    name: str
    dt: float
    horizon: int
    workspace: Region
    vehicle: VehicleModel
    initial_state: np.ndarray
    cost_weights: np.ndarray
    regions: dict[str, Region]
    spec_text: str
    spec: Formula
    loop: bool = False
    source: str = EMBEDDED

    # -- conveniences
    @property
    def duration(self) -> float:
        """T = N * dt, seconds."""
        return self.horizon * self.dt

    @property
    def times(self) -> np.ndarray:
        """Sample times t * dt for t = 0 .. N, shape (N + 1,)."""
        return np.arange(self.horizon + 1, dtype=float) * self.dt

    @property
    def initial_position(self) -> np.ndarray:
        """(x, y) of the initial state."""
        ix, iy = self.vehicle.position_index
        return np.array([self.initial_state[ix], self.initial_state[iy]])

    @property
    def static_regions(self) -> dict[str, Region]:
        """Regions with zero velocity, in file order."""
        return {k: r for k, r in self.regions.items() if not r.is_moving}

    @property
    def moving_regions(self) -> dict[str, Region]:
        """Regions with a non-zero velocity, in file order."""
        return {k: r for k, r in self.regions.items() if r.is_moving}

    def problem(self, horizon: int | None = None, **fields: Any) -> PlanningProblem:
        """The planning problem of this scenario over ``horizon`` steps (default: the scenario's),
        from its initial state; ``fields`` set or override other fields of
        :class:`~encoders.encoding.problem.PlanningProblem` (``spec``, ``regions``, ``start``,
        ``history``, ``window_end``, ``tail_positions``, ``terminal_state`` ...). Not validated
        here: the encoder validates what it encodes."""
        values: dict[str, Any] = dict(vehicle=self.vehicle, horizon=self.horizon if horizon is None else horizon,
                                      spec=self.spec, regions=self.regions, workspace=self.workspace,
                                      cost_weights=self.cost_weights, loop=self.loop)
        values.update(fields)
        values["initial_state"] = np.asarray(fields.get("initial_state", self.initial_state), dtype=float)
        return PlanningProblem(**values)

    def with_horizon(self, horizon: int) -> Scenario:
        """A copy with another horizon N (a positive integer)."""
        return dataclasses.replace(self, horizon=_check_horizon(horizon, self.source))

    def as_exact_unicycle(self) -> Scenario:
        """The same case with the seed paper's linearized ``car`` replaced by the exact
        ``unicycle`` of FORMAT.md (the same states x, y, theta, inputs and bounds), which is
        what a car drives; a scenario of another vehicle is returned as it is."""
        v = self.vehicle
        if v.name != "car":
            return self
        cfg = {"model": "unicycle",
               "bounds": {"speed": [float(v.input_lower[0]), float(v.input_upper[0])],
                          "turn_rate": float(v.input_upper[1])}}
        return dataclasses.replace(self, vehicle=build_model("unicycle", cfg, self.dt))

    def with_initial_state(self, state: np.ndarray | list[float]) -> Scenario:
        """A copy starting from another full state vector (ordered as vehicle.state_names)."""
        x0 = np.asarray(state, dtype=float)
        n = self.vehicle.n_states
        if x0.shape != (n,) or not np.all(np.isfinite(x0)):
            raise ScenarioError(self.source, "vehicle.initial_state",
                                f"expected {n} finite numbers ({', '.join(self.vehicle.state_names)}), "
                                f"got shape {x0.shape}")
        x0 = x0.copy()
        x0.setflags(write=False)
        return dataclasses.replace(self, initial_state=x0)

    # -- construction
    @classmethod
    def from_mapping(cls, data: Any, source: str = EMBEDDED, *,
                     lines: Mapping[str, int] | None = None) -> Scenario:
        """Validate a parsed scenario mapping; ``source`` names it in errors.

        ``lines`` (dotted key -> 1-based line), filled by :func:`load_scenario`, adds line
        numbers to the messages.
        """
        return _Validator(str(source), lines or {}).scenario(data)


def _check_horizon(value: Any, source: str, line: int | None = None, limit: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ScenarioError(source, "horizon", f"must be a positive integer number of steps, got {_describe(value)}",
                            line)
    if value < 1:
        raise ScenarioError(source, "horizon", f"must be a positive integer number of steps, got {_short(value)}", line)
    if limit is not None and value > limit:
        raise ScenarioError(source, "horizon", f"{_short(value)} steps is more than the largest horizon, {limit} steps "
                                               "(the MILP grows with N; plan longer missions in a receding horizon)",
                            line)
    return int(value)


def _short(value: Any, limit: int = _MAX_REPR) -> str:
    """repr of a value, cut to about ``limit`` characters (messages stay one short line)."""
    try:
        text = repr(value)
    except Exception:  # a repr that fails (huge int, odd object) must not hide the error
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else f"{text[: limit - 4]} ..."


def _cut(text: str, limit: int) -> str:
    """``text`` on one line, cut to about ``limit`` characters."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else f"{text[: limit - 4]} ..."


def _describe(value: Any) -> str:
    if isinstance(value, Mapping):
        return "a mapping"
    if isinstance(value, (list, tuple)):
        return f"a list of length {len(value)}"
    if value is None:
        return "nothing (null)"
    return f"{type(value).__name__} {_short(value)}"


def _number(value: Any) -> float | None:
    """The value as a float when it is a real number (bool refused), else None; an integer
    too large for a float is +-inf (so that it fails the finiteness checks by name)."""
    if isinstance(value, bool) or not isinstance(value, Real):
        return None
    try:
        return float(value)
    except OverflowError:
        return math.inf if value > 0 else -math.inf


def _fmt(x: float) -> str:
    return f"{x:.6g}"


def _walk_intervals(formula: Formula):
    """Every Interval in a formula tree (generic walk over the dataclass fields)."""
    stack: list[Any] = [formula]
    while stack:
        node = stack.pop()
        if isinstance(node, Interval):
            yield node
        elif isinstance(node, Formula) and dataclasses.is_dataclass(node):
            for f in dataclasses.fields(node):
                stack.append(getattr(node, f.name))
        elif isinstance(node, (tuple, list)):
            stack.extend(node)


class _Validator:
    """Turns a parsed mapping into a Scenario, raising the first ScenarioError found."""

    def __init__(self, source: str, lines: Mapping[str, int]) -> None:
        self.source = source
        self.lines = lines
        self.nonconvex_vertices = 0  # over the polygons validated so far

    def line(self, key: str) -> int | None:
        k = key
        while k:
            if k in self.lines:
                return self.lines[k]
            k = re.sub(r"(\[\d+\]|\.[^.\[]*)$", "", k) if ("." in k or "[" in k) else ""
        return None

    def error(self, key: str, message: str) -> ScenarioError:
        return ScenarioError(self.source, key, message, self.line(key))

    def mapping(self, value: Any, key: str, allowed: tuple[str, ...], required: tuple[str, ...] = ()) -> Mapping:
        if not isinstance(value, Mapping):
            raise self.error(key, f"expected a mapping with keys {', '.join(allowed)}, got {_describe(value)}")
        for k in value:
            if k not in allowed:
                raise self.error(f"{key}.{k}", f"unknown key; allowed in {key}: {', '.join(allowed)}")
        for k in required:
            if k not in value:
                raise self.error(f"{key}.{k}", "required key is missing")
        return value

    # -- top level
    def scenario(self, data: Any) -> Scenario:
        if data is None:
            raise self.error(DOCUMENT_KEY,
                             f"the scenario is empty; expected a mapping with keys {', '.join(REQUIRED_KEYS)}")
        if not isinstance(data, Mapping):
            raise self.error(DOCUMENT_KEY, f"the top level must be a mapping with keys {', '.join(REQUIRED_KEYS)}, "
                                           f"got {_describe(data)}")
        for k in data:
            if k not in TOP_LEVEL_KEYS:
                raise self.error(str(k), f"unknown top-level key; allowed: {', '.join(TOP_LEVEL_KEYS)}")
        missing = [k for k in REQUIRED_KEYS if k not in data]
        if missing:
            raise self.error(missing[0], f"required top-level key is missing (missing: {', '.join(missing)})")

        name = data["name"]
        if not isinstance(name, str) or not name.strip():
            raise self.error("name", f"must be a non-empty string, got {_describe(name)}")
        dt = self.dt(data["dt"])
        horizon = _check_horizon(data["horizon"], self.source, self.line("horizon"), limit=MAX_HORIZON)
        workspace = self.workspace(data["workspace"])
        regions = self.regions(data["regions"])
        vehicle, x0 = self.vehicle(data["vehicle"], dt, workspace)
        weights = self.cost(data["cost"], vehicle)
        spec_text, spec = self.spec(data["spec"], regions, dt)
        loop = data.get("loop", False)
        if not isinstance(loop, bool):
            raise self.error("loop", f"must be true or false, got {_describe(loop)}")
        return Scenario(name=name, dt=dt, horizon=horizon, workspace=workspace, vehicle=vehicle,
                        initial_state=x0, cost_weights=weights, regions=regions, spec_text=spec_text,
                        spec=spec, loop=loop, source=self.source)

    def dt(self, value: Any) -> float:
        v = _number(value)
        if v is None:
            hint = ""
            if isinstance(value, str):
                try:
                    float(value)
                    hint = " (YAML reads a number like 1e-1 without a decimal point as text; write 1.0e-1)"
                except ValueError:
                    pass
            raise self.error("dt", f"must be a positive number of seconds, got {_describe(value)}{hint}")
        if not math.isfinite(v) or v <= 0:
            raise self.error("dt", f"must be a positive finite number of seconds, got {_short(value)}")
        if not MIN_DT <= v <= MAX_DT:
            raise self.error("dt", f"{_fmt(v)} s is outside the supported range [{_fmt(MIN_DT)}, {_fmt(MAX_DT)}] s")
        return v

    # -- geometry
    def polygon(self, name: str, entry: Mapping, key: str, *, convex: bool = False) -> Region:
        """The region of ``entry``; ``convex``: only a convex polygon will do (the workspace)."""
        self.polygon_limits(entry["polygon"], f"{key}.polygon", convex)
        try:
            region = Region.from_coords(name, entry["polygon"], entry.get("velocity"))
        except RegionError as e:
            raise self.error(f"{key}.{e.field}", e.message) from None
        except (ValueError, ArithmeticError) as e:  # a numeric failure the checks above did not foresee
            raise self.error(f"{key}.polygon", f"cannot use this polygon: {e}") from None
        speed = float(np.hypot(*region.velocity))
        if speed > MAX_SPEED:
            raise self.error(f"{key}.velocity", f"speed {_fmt(speed)} m/s is more than {_fmt(MAX_SPEED)} m/s")
        return region

    def polygon_limits(self, coords: Any, key: str, convex: bool) -> None:
        """Refuse what Region would take too long on or what is out of range: too many vertices,
        coordinates beyond MAX_COORDINATE, a big non-convex polygon (slow decomposition). Any
        other problem is left to Region.from_coords, which names it."""
        if not isinstance(coords, (list, tuple)):
            return
        if len(coords) > MAX_VERTICES:
            raise self.error(key, f"{len(coords)} vertices is more than {MAX_VERTICES}; simplify the polygon")
        pts = []
        for i, c in enumerate(coords):
            xy = [_number(v) for v in c] if isinstance(c, (list, tuple)) and len(c) == 2 else [None]
            if any(v is None for v in xy):
                raise self.error(key, f"vertex {i} must be a pair of numbers [x, y], got {_short(c)}")
            if not all(math.isfinite(v) for v in xy):
                raise self.error(f"{key}[{i}]",
                                 f"vertex {i} must be finite, got [{_short(c[0], 24)}, {_short(c[1], 24)}]")
            if max(abs(xy[0]), abs(xy[1])) > MAX_COORDINATE:
                raise self.error(f"{key}[{i}]", f"vertex {i} = ({_fmt(xy[0])}, {_fmt(xy[1])}) is farther than "
                                                f"{_fmt(MAX_COORDINATE)} m from the origin along an axis "
                                                "(local metres)")
            pts.append((xy[0], xy[1]))
        if len(set(pts)) <= 3:
            return
        try:
            ring = LinearRing(pts)
            if not ring.is_simple:
                return  # Region.from_coords says where it crosses itself, before any decomposition
            poly = Polygon(ring)
            hull = float(shapely.convex_hull(poly).area)
            if hull <= 0 or hull - poly.area <= 1e-9 * hull:
                return
        except (ValueError, shapely.errors.ShapelyError):
            return
        if convex:
            raise self.error(key, "the workspace must be a convex polygon (model non-convex free space with "
                                  "obstacle regions instead)")
        if len(pts) > MAX_NONCONVEX_VERTICES:
            raise self.error(key, f"a non-convex polygon may have at most {MAX_NONCONVEX_VERTICES} vertices, this one "
                                  f"has {len(pts)}; split it into several regions or simplify it")
        self.nonconvex_vertices += len(pts)
        if self.nonconvex_vertices > MAX_NONCONVEX_TOTAL:
            raise self.error(key, f"the non-convex polygons have more than {MAX_NONCONVEX_TOTAL} vertices in all "
                                  "(each one is split into convex pieces, slowly); simplify them or split them "
                                  "into convex regions")

    def workspace(self, value: Any) -> Region:
        entry = self.mapping(value, "workspace", _WORKSPACE_KEYS, required=("polygon",))
        ws = self.polygon("workspace", entry, "workspace", convex=True)
        if not ws.is_convex:
            raise self.error("workspace.polygon",
                             f"the workspace must be a convex polygon; this one needs {len(ws.pieces)} convex pieces "
                             "(model non-convex free space with obstacle regions instead)")
        return ws

    def regions(self, value: Any) -> dict[str, Region]:
        if value is None:
            return {}
        if not isinstance(value, Mapping):
            raise self.error("regions",
                             f"expected a mapping of region name to {{polygon, velocity}}, got {_describe(value)}")
        if len(value) > MAX_REGIONS:
            raise self.error("regions", f"{len(value)} regions is more than {MAX_REGIONS}")
        out: dict[str, Region] = {}
        for name, entry in value.items():
            key = f"regions.{name}"
            if not isinstance(name, str):
                hint = " (YAML reads yes/no/on/off/true/false/null unquoted as values; quote the name)"
                raise self.error(key, f"region names must be strings, got {_describe(name)}{hint}")
            if name in KEYWORDS:
                raise self.error(key, f"region name {name!r} is an MTL keyword ({', '.join(sorted(KEYWORDS))}); "
                                      "rename the region")
            if not NAME_RE.match(name):
                raise self.error(key, f"region name {_short(name, 40)} is not an MTL name: use letters, digits and _ , "
                                      "not starting with a digit")
            entry = self.mapping(entry, key, _REGION_KEYS, required=("polygon",))
            out[name] = self.polygon(name, entry, key)
        return out

    # -- vehicle
    def vehicle(self, value: Any, dt: float, workspace: Region) -> tuple[VehicleModel, np.ndarray]:
        if not isinstance(value, Mapping):
            raise self.error("vehicle", f"expected a mapping with at least 'model', got {_describe(value)}")
        if "model" not in value:
            raise self.error("vehicle.model", f"required key is missing ({', '.join(MODEL_NAMES)})")
        model_name = value["model"]
        if not isinstance(model_name, str):
            raise self.error("vehicle.model", f"must be a model name, got {_describe(model_name)}")
        try:
            model = build_model(model_name, value, dt)
        except ModelConfigError as e:
            key = f"vehicle.{e.key}" if e.key else "vehicle"
            raise self.error(key, e.message) from None
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as e:
            # numbers each in range that together break the model (e.g. a tiny mass overflows)
            raise self.error("vehicle", f"the {_short(model_name, 30)} model cannot be built from these values "
                                        f"(dt = {_fmt(dt)} s): {_cut(str(e), 120)}") from None
        biggest = max(float(np.max(np.abs(np.concatenate([m.A.ravel(), m.B.ravel(), np.ravel(m.c)]))))
                      for m in model.modes) if model.modes else 0.0  # the unicycle has no affine modes
        if not biggest <= MAX_COEFFICIENT:
            raise self.error("vehicle", f"the {model.name} model's discrete dynamics (dt = {_fmt(dt)} s) have an entry "
                                        f"of {_fmt(biggest)}, more than {_fmt(MAX_COEFFICIENT)}: check the values "
                                        "(masses, inertias, matrices)")
        x0 = self.initial_state(value.get("initial_state"), model)
        ix, iy = model.position_index
        if not workspace.contains(np.array([[x0[ix], x0[iy]]]), 0.0)[0]:
            raise self.error("vehicle.initial_state",
                             f"the initial position ({_fmt(x0[ix])}, {_fmt(x0[iy])}) is outside the workspace")
        return model, x0

    def initial_state(self, value: Any, model: VehicleModel) -> np.ndarray:
        names = model.state_names
        n = len(names)
        key = "vehicle.initial_state"
        x0 = np.zeros(n)
        item_keys = [f"{key}.{s}" for s in names]
        if value is None:
            pass
        elif isinstance(value, Mapping):
            for s, v in value.items():
                if s not in names:
                    raise self.error(f"{key}.{s}", f"unknown state {s!r} of model {model.name}; "
                                                   f"states: {', '.join(names)}")
                num = _number(v)
                if num is None or not math.isfinite(num):
                    raise self.error(f"{key}.{s}", f"must be a finite number, got {_describe(v)}")
                x0[names.index(s)] = num
        elif isinstance(value, (list, tuple)):
            if len(value) != n:
                raise self.error(key, f"expected {n} values ({', '.join(names)}), got a list of length {len(value)}")
            item_keys = [f"{key}[{i}]" for i in range(n)]
            for i, v in enumerate(value):
                num = _number(v)
                if num is None or not math.isfinite(num):
                    raise self.error(item_keys[i], f"must be a finite number, got {_describe(v)}")
                x0[i] = num
        else:
            raise self.error(key, f"expected a mapping of state name to value (states: {', '.join(names)}), "
                                  f"got {_describe(value)}")
        lo, hi = model.state_lower, model.state_upper
        for i in range(n):
            tol_lo = _BOUND_TOL * max(1.0, abs(lo[i])) if math.isfinite(lo[i]) else 0.0
            tol_hi = _BOUND_TOL * max(1.0, abs(hi[i])) if math.isfinite(hi[i]) else 0.0
            if x0[i] < lo[i] - tol_lo or x0[i] > hi[i] + tol_hi:
                unnamed = isinstance(value, Mapping) and names[i] not in value or value is None
                where = "(not named, so 0) " if unnamed else ""
                raise self.error(item_keys[i], f"{names[i]} = {_fmt(x0[i])} {where}is outside its bounds "
                                               f"[{_fmt(lo[i])}, {_fmt(hi[i])}]")
        x0.setflags(write=False)
        return x0

    def cost(self, value: Any, model: VehicleModel) -> np.ndarray:
        entry = self.mapping(value, "cost", _COST_KEYS, required=("input_l1",))
        w = entry["input_l1"]
        m = model.n_inputs
        key = "cost.input_l1"
        inputs = ", ".join(model.input_names)
        if isinstance(w, (list, tuple)):
            if len(w) != m:
                raise self.error(key, f"expected one weight or {m} weights (inputs {inputs}), "
                                      f"got a list of length {len(w)}")
            vals = [(_number(v), f"{key}[{i}]", v) for i, v in enumerate(w)]
        else:
            vals = [(_number(w), key, w)] * m
        out = np.empty(m)
        for i, (num, k, raw) in enumerate(vals):
            if num is None or not math.isfinite(num):
                raise self.error(k, f"weights must be finite numbers, got {_describe(raw)}")
            if num < 0:
                raise self.error(k, f"weights must be >= 0 (the cost is minimised), got {_fmt(num)}")
            if num > MAX_WEIGHT:
                raise self.error(k, f"weight {_fmt(num)} is more than {_fmt(MAX_WEIGHT)}; scale the weights down "
                                    "(only their ratios matter)")
            out[i] = num
        out.setflags(write=False)
        return out

    # -- specification
    def spec(self, value: Any, regions: Mapping[str, Region], dt: float) -> tuple[str, Formula]:
        if not isinstance(value, str):
            raise self.error("spec", f"must be an MTL formula written as a string, got {_describe(value)}")
        try:
            formula = parse(value)
        except MTLSyntaxError as e:
            col = max(1, int(e.column))
            text, caret = _caret_window(value, col)
            raise self.error("spec",
                             f"syntax error at column {col}: {e.message}\n    {text}\n    {' ' * caret}^") from None
        except MTLError as e:
            raise self.error("spec", str(e)) from None
        unknown = sorted(atoms(formula) - set(regions))
        if unknown:
            known = ", ".join(regions) if regions else "none"
            which = ", ".join(repr(u) for u in unknown)
            plural = "regions" if len(unknown) > 1 else "region"
            raise self.error("spec", f"unknown {plural} {which} (known regions: {known})")
        for itv in _walk_intervals(formula):
            try:
                steps = itv.steps(dt)
            except MTLError as e:
                raise self.error("spec", str(e)) from None
            if max(s for s in steps if s is not None) > MAX_HORIZON:
                raise self.error("spec", f"interval {itv} is more than {MAX_HORIZON} steps of dt = {_fmt(dt)} s, the "
                                         "largest horizon; write inf for no upper bound")
        return value, formula


def _caret_window(text: str, col: int, width: int = 76) -> tuple[str, int]:
    """(the part of ``text`` shown under an error, caret offset in it): the formula on one line,
    cut to ``width`` characters around the 1-based column ``col`` with "..." where cut."""
    line = text.replace("\n", " ").replace("\t", " ").replace("\r", " ")
    if len(line) <= width:
        return line, col - 1
    start = max(0, min(col - 1 - width // 2, len(line) - width))
    shown = line[start:start + width]
    caret = col - 1 - start
    if start > 0:
        shown, caret = "..." + shown, caret + 3
    if start + width < len(line):
        shown += "..."
    return shown, caret


# ----------------------------------------------------------------------------- YAML


class _DepthError(yaml.composer.ComposerError):
    """Nesting deeper than MAX_YAML_DEPTH (a limit, not a syntax error)."""


class _Loader(yaml.SafeLoader):
    """SafeLoader that refuses nesting deeper than MAX_YAML_DEPTH while composing (PyYAML's
    composer recurses, 3 frames per level) and integers too long for Python's int() (a
    ConstructorError with the position instead of a bare ValueError); kept separate so that
    nothing leaks into SafeLoader."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent, index):  # PyYAML's signature
        self._depth += 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                raise _DepthError(None, None, f"nesting deeper than {MAX_YAML_DEPTH} levels",
                                  self.peek_event().start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_yaml_int(self, node):  # PyYAML's signature
        try:
            return super().construct_yaml_int(node)
        except ValueError:
            raise yaml.constructor.ConstructorError(
                None, None, f"an integer of {len(node.value)} characters is too long", node.start_mark) from None


_Loader.add_constructor("tag:yaml.org,2002:int", _Loader.construct_yaml_int)


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    return []


def _check_expansion(root: yaml.Node, source: str) -> None:
    """Refuse a node graph that aliases make huge or deep (more than MAX_YAML_NODES values
    or MAX_YAML_DEPTH levels once every alias is expanded) or cyclic (a recursive alias).

    Iterative post-order walk over the distinct nodes: size(n) = 1 + sum of the children's,
    depth(n) = 1 + max of the children's, so a "billion laughs" file costs its own size here."""
    size: dict[int, int] = {}
    depth: dict[int, int] = {}
    on_path: set[int] = set()
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, finished = stack.pop()
        nid = id(node)
        if finished:
            kids = _children(node)
            size[nid] = 1 + sum(size[id(k)] for k in kids)
            depth[nid] = 1 + max((depth[id(k)] for k in kids), default=0)
            on_path.discard(nid)
            where = f" (the node at line {node.start_mark.line + 1}, column {node.start_mark.column + 1})"
            if size[nid] > MAX_YAML_NODES:
                raise ScenarioError(source, YAML_KEY, f"anchors and aliases expand the document to more than "
                                                      f"{MAX_YAML_NODES} values{where}")
            if depth[nid] > MAX_YAML_DEPTH:
                raise ScenarioError(source, YAML_KEY, f"aliases nest the document deeper than {MAX_YAML_DEPTH} "
                                                      f"levels{where}")
            continue
        if nid in size:
            continue
        if nid in on_path:
            raise ScenarioError(source, YAML_KEY, f"recursive alias: the node at line {node.start_mark.line + 1}, "
                                                  f"column {node.start_mark.column + 1} contains itself")
        on_path.add(nid)
        stack.append((node, True))
        stack.extend((k, False) for k in _children(node) if id(k) not in size)


def _key_lines(node: yaml.Node, source: str) -> dict[str, int]:
    """Dotted key -> 1-based line for every mapping key; refuses duplicate keys.

    Call after :func:`_check_expansion` (the walk follows aliases)."""
    lines: dict[str, int] = {}

    def walk(n: yaml.Node, prefix: str) -> None:
        if isinstance(n, yaml.MappingNode):
            seen: dict[str, int] = {}
            for k, v in n.value:
                if isinstance(k, yaml.ScalarNode):
                    if k.tag == "tag:yaml.org,2002:merge":
                        walk(v, prefix)
                        continue
                    text = k.value
                    dotted = f"{prefix}.{text}" if prefix else text
                    line = k.start_mark.line + 1
                    if text in seen:
                        raise ScenarioError(source, dotted, f"duplicate key (first at line {seen[text]})", line)
                    seen[text] = line
                    lines[dotted] = line
                    walk(v, dotted)
        elif isinstance(n, yaml.SequenceNode):
            for i, item in enumerate(n.value):
                dotted = f"{prefix}[{i}]"
                lines.setdefault(dotted, item.start_mark.line + 1)
                walk(item, dotted)

    walk(node, "")
    return lines


def _where(text: str, index: int) -> str:
    """'line L, column C' (1-based) of the character ``index`` of ``text``."""
    line = text.count("\n", 0, index) + 1
    column = index - (text.rfind("\n", 0, index) + 1) + 1
    return f"line {line}, column {column}"


def _parse_yaml(text: str, source: str) -> tuple[Any, dict[str, int]]:
    loader: _Loader | None = None
    try:
        loader = _Loader(text)  # the reader checks the characters here already
        node = loader.get_single_node()
        if node is None:
            return None, {}
        _check_expansion(node, source)
        lines = _key_lines(node, source)
        return loader.construct_document(node), lines
    except ScenarioError:
        raise
    except _DepthError as e:
        mark = e.problem_mark
        raise ScenarioError(source, YAML_KEY, f"nesting deeper than {MAX_YAML_DEPTH} levels at line {mark.line + 1}, "
                                              f"column {mark.column + 1}") from None
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        what = _cut(" ".join(s for s in (e.context, e.problem) if s), 200)
        kind = "YAML value that cannot be read" if isinstance(e, yaml.constructor.ConstructorError) \
            else "YAML syntax error"
        raise ScenarioError(source, YAML_KEY, f"{kind}{where}: {what}") from None
    except yaml.reader.ReaderError as e:
        char = f"U+{e.character:04X}" if isinstance(e.character, int) else repr(e.character)
        raise ScenarioError(source, YAML_KEY, f"character {char} at {_where(text, e.position)} is not allowed in "
                                              "YAML (a control character: is this a text file?)") from None
    except yaml.YAMLError as e:
        raise ScenarioError(source, YAML_KEY, f"YAML error: {_cut(str(e), 200)}") from None
    except ValueError as e:  # PyYAML's int() of a number with more than 4300 digits
        raise ScenarioError(source, YAML_KEY, f"a value cannot be read: {_cut(str(e), 120)}") from None
    except RecursionError:  # a safety net: the depth limits above should make this unreachable
        raise ScenarioError(source, YAML_KEY, "the document is nested too deeply") from None
    finally:
        if loader is not None:
            loader.dispose()


def _read_text(path: str | Path, what: str) -> str:
    """The UTF-8 text of a file (a BOM is dropped); ScenarioError(key "<file>") when it cannot be
    read, is too big, or is not UTF-8 (with the line and column of the first bad byte)."""
    p = Path(path)
    try:
        size = p.stat().st_size
        if p.is_dir():
            raise ScenarioError(str(path), FILE_KEY, f"is a directory, not a {what} file")
        if size > MAX_FILE_BYTES:
            raise ScenarioError(str(path), FILE_KEY, f"is {size} bytes, more than {MAX_FILE_BYTES} bytes: "
                                                     f"not a {what} file?")
        with p.open("rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)  # a file that grows while read still has a bound
    except FileNotFoundError:
        raise ScenarioError(str(path), FILE_KEY, "no such file") from None
    except IsADirectoryError:
        raise ScenarioError(str(path), FILE_KEY, f"is a directory, not a {what} file") from None
    except (OSError, ValueError) as e:  # permissions, a NUL in the path, a name too long ...
        reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        raise ScenarioError(str(path), FILE_KEY, f"cannot read the file: {reason}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise ScenarioError(str(path), FILE_KEY, f"is more than {MAX_FILE_BYTES} bytes: not a {what} file?")
    bom = 3 if raw.startswith(b"\xef\xbb\xbf") else 0
    try:
        return raw[bom:].decode("utf-8")
    except UnicodeDecodeError as e:
        start = e.start + bom
        line = raw.count(b"\n", 0, start) + 1
        column = start - (raw.rfind(b"\n", 0, start) + 1) + 1
        raise ScenarioError(str(path), FILE_KEY, f"not UTF-8 text: byte 0x{raw[start]:02x} at line {line}, column "
                                                 f"{column} (save the file as UTF-8)") from None


def read_yaml(path: str | Path, what: str = "YAML") -> tuple[Any, dict[str, int]]:
    """(parsed document, dotted key -> 1-based line) of a YAML file, read with the limits of the
    module docstring (size, UTF-8, nesting, aliases, duplicate keys). An empty document is None.
    ``what`` names the kind of file in messages. Raises ScenarioError(path, key, message) with
    key "<file>" (reading) or "<yaml>" (syntax and limits), or the duplicated key."""
    return _parse_yaml(_read_text(path, what), str(path))


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; raises ScenarioError(path, key, message)."""
    data, lines = read_yaml(path, "scenario")
    return Scenario.from_mapping(data, str(path), lines=lines)


# ----------------------------------------------------------------------------- shipped scenarios


#: the sub-folder of the shipped scenarios with the exact unicycle's cases (as in shared/scenarios)
UNICYCLE_FOLDER = "unicycle"


def _embedded_dir():
    return resources.files("mission_server") / "scenarios"


def embedded_scenario_names() -> list[str]:
    """Names (file stems) of the scenarios shipped in mission_server/scenarios, sorted."""
    return sorted(p.name[: -len(".yaml")] for p in _embedded_dir().iterdir()
                  if p.is_file() and p.name.endswith(".yaml"))


def resolve_scenario(name_or_path: str | Path) -> Path:
    """The path of a scenario given as a file path or as the name of a shipped scenario.

    An existing file wins; otherwise ``name`` or ``name.yaml`` of a shipped scenario.
    Raises ScenarioError(key "<file>") listing the shipped names when it is neither.
    """
    p = Path(name_or_path)
    text = str(name_or_path)
    try:
        if p.is_file():
            return p
        is_dir = p.is_dir()
    except (OSError, ValueError) as e:  # a name too long, a NUL byte ...
        reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        raise ScenarioError(text, FILE_KEY, f"not a usable file name: {reason}") from None
    stem = text[: -len(".yaml")] if text.endswith(".yaml") else text
    names = embedded_scenario_names()
    if stem in names and len(p.parts) == 1:
        res = _embedded_dir() / f"{stem}.yaml"
        return Path(str(res))
    unicycle = _embedded_dir() / UNICYCLE_FOLDER
    arcs = sorted(q.name[: -len(".yaml")] for q in unicycle.iterdir() if q.name.endswith(".yaml"))
    if stem in arcs and len(p.parts) == 1:
        return Path(str(unicycle / f"{stem}.yaml"))
    what = "is a directory" if is_dir else "no such file"
    raise ScenarioError(text, FILE_KEY, f"{what}, and not the name of a shipped scenario; "
                                        f"shipped scenarios: {', '.join(names + arcs)}")
