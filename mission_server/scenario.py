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
import yaml

from encoders.mtl import MTLError, MTLSyntaxError, atoms, parse
from encoders.mtl.syntax import KEYWORDS, NAME_RE, Formula, Interval
from encoders.regions import Region, RegionError
from vehicles import build_model
from vehicles.base import ModelConfigError, VehicleModel

__all__ = [
    "Scenario",
    "ScenarioError",
    "embedded_scenario_names",
    "load_scenario",
    "resolve_scenario",
    "TOP_LEVEL_KEYS",
    "REQUIRED_KEYS",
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


class ScenarioError(ValueError):
    """An invalid scenario: ``path`` (file or "<embedded>"), ``key`` (dotted, e.g.
    ``regions.B.polygon``), ``message`` (what is wrong) and ``line`` (1-based line of the key
    in the file, None when unknown; already part of ``message``).
    ``str(e) == f"{path}: {key}: {message}"``.
    """

    def __init__(self, path: str, key: str, message: str, line: int | None = None) -> None:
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

    def with_horizon(self, horizon: int) -> "Scenario":
        """A copy with another horizon N (a positive integer)."""
        return dataclasses.replace(self, horizon=_check_horizon(horizon, self.source))

    def with_initial_state(self, state: np.ndarray | list[float]) -> "Scenario":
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
                     lines: Mapping[str, int] | None = None) -> "Scenario":
        """Validate a parsed scenario mapping; ``source`` names it in errors.

        ``lines`` (dotted key -> 1-based line), filled by :func:`load_scenario`, adds line
        numbers to the messages.
        """
        return _Validator(str(source), lines or {}).scenario(data)


def _check_horizon(value: Any, source: str, line: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ScenarioError(source, "horizon", f"must be a positive integer number of steps, got {_describe(value)}", line)
    if value < 1:
        raise ScenarioError(source, "horizon", f"must be a positive integer number of steps, got {value}", line)
    return int(value)


def _describe(value: Any) -> str:
    if isinstance(value, Mapping):
        return "a mapping"
    if isinstance(value, (list, tuple)):
        return f"a list of length {len(value)}"
    if value is None:
        return "nothing (null)"
    return f"{type(value).__name__} {value!r}"


def _number(value: Any) -> float | None:
    """The value as a float when it is a real number (bool refused), else None."""
    if isinstance(value, bool) or not isinstance(value, Real):
        return None
    return float(value)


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
            raise self.error(DOCUMENT_KEY, f"the scenario is empty; expected a mapping with keys {', '.join(REQUIRED_KEYS)}")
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
        horizon = _check_horizon(data["horizon"], self.source, self.line("horizon"))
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
            raise self.error("dt", f"must be a positive finite number of seconds, got {value!r}")
        return v

    # -- geometry
    def polygon(self, name: str, entry: Mapping, key: str) -> Region:
        try:
            return Region.from_coords(name, entry["polygon"], entry.get("velocity"))
        except RegionError as e:
            raise self.error(f"{key}.{e.field}", e.message) from None

    def workspace(self, value: Any) -> Region:
        entry = self.mapping(value, "workspace", _WORKSPACE_KEYS, required=("polygon",))
        ws = self.polygon("workspace", entry, "workspace")
        if not ws.is_convex:
            raise self.error("workspace.polygon",
                             f"the workspace must be a convex polygon; this one needs {len(ws.pieces)} convex pieces "
                             "(model non-convex free space with obstacle regions instead)")
        return ws

    def regions(self, value: Any) -> dict[str, Region]:
        if value is None:
            return {}
        if not isinstance(value, Mapping):
            raise self.error("regions", f"expected a mapping of region name to {{polygon, velocity}}, got {_describe(value)}")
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
                raise self.error(key, f"region name {name!r} is not an MTL name: use letters, digits and _ , "
                                      "not starting with a digit")
            entry = self.mapping(entry, key, _REGION_KEYS, required=("polygon",))
            out[name] = self.polygon(name, entry, key)
        return out

    # -- vehicle
    def vehicle(self, value: Any, dt: float, workspace: Region) -> tuple[VehicleModel, np.ndarray]:
        if not isinstance(value, Mapping):
            raise self.error("vehicle", f"expected a mapping with at least 'model', got {_describe(value)}")
        if "model" not in value:
            raise self.error("vehicle.model", "required key is missing (quadrotor, car, double_integrator or linear)")
        model_name = value["model"]
        if not isinstance(model_name, str):
            raise self.error("vehicle.model", f"must be a model name, got {_describe(model_name)}")
        try:
            model = build_model(model_name, value, dt)
        except ModelConfigError as e:
            key = f"vehicle.{e.key}" if e.key else "vehicle"
            raise self.error(key, e.message) from None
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
                where = "(not named, so 0) " if isinstance(value, Mapping) and names[i] not in value or value is None else ""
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
                raise self.error(key, f"expected one weight or {m} weights (inputs {inputs}), got a list of length {len(w)}")
            vals = [(_number(v), f"{key}[{i}]", v) for i, v in enumerate(w)]
        else:
            vals = [(_number(w), key, w)] * m
        out = np.empty(m)
        for i, (num, k, raw) in enumerate(vals):
            if num is None or not math.isfinite(num):
                raise self.error(k, f"weights must be finite numbers, got {_describe(raw)}")
            if num < 0:
                raise self.error(k, f"weights must be >= 0 (the cost is minimised), got {_fmt(num)}")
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
            text = value.replace("\n", " ").replace("\t", " ")
            col = max(1, int(e.column))
            raise self.error("spec", f"syntax error at column {col}: {e.message}\n    {text}\n    {' ' * (col - 1)}^") from None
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
                itv.steps(dt)
            except MTLError as e:
                raise self.error("spec", str(e)) from None
        return value, formula


# ----------------------------------------------------------------------------- YAML


class _Loader(yaml.SafeLoader):
    """SafeLoader; kept separate so that nothing registered here leaks into yaml.SafeLoader."""


def _key_lines(node: yaml.Node, source: str) -> dict[str, int]:
    """Dotted key -> 1-based line for every mapping key; refuses duplicate keys."""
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


def _parse_yaml(text: str, source: str) -> tuple[Any, dict[str, int]]:
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None, {}
        lines = _key_lines(node, source)
        return loader.construct_document(node), lines
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        what = " ".join(s for s in (e.context, e.problem) if s)
        raise ScenarioError(source, YAML_KEY, f"YAML syntax error{where}: {what}") from None
    except yaml.YAMLError as e:
        raise ScenarioError(source, YAML_KEY, f"YAML error: {e}") from None
    finally:
        loader.dispose()


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; raises ScenarioError(path, key, message)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(str(path), FILE_KEY, "no such file") from None
    except IsADirectoryError:
        raise ScenarioError(str(path), FILE_KEY, "is a directory, not a scenario file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(str(path), FILE_KEY, f"cannot read the file: {e}") from None
    data, lines = _parse_yaml(text, str(path))
    return Scenario.from_mapping(data, str(path), lines=lines)


# ----------------------------------------------------------------------------- shipped scenarios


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
    if p.is_file():
        return p
    text = str(name_or_path)
    stem = text[: -len(".yaml")] if text.endswith(".yaml") else text
    names = embedded_scenario_names()
    if stem in names and len(p.parts) == 1:
        res = _embedded_dir() / f"{stem}.yaml"
        return Path(str(res))
    what = "is a directory" if p.is_dir() else "no such file"
    raise ScenarioError(text, FILE_KEY, f"{what}, and not the name of a shipped scenario; "
                                        f"shipped scenarios: {', '.join(names)}")
