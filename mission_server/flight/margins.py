"""The flight margins of a plan (docs/flight.md, Flight margins):
the vehicle's velocity-type bounds derated (:func:`derate_bounds`) and the workspace shrunk by the
margin (:func:`with_margin`)."""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping
from typing import Any

from shapely.ops import polylabel

from encoders.mtl import atoms, parse
from encoders.regions import Region

#: bound keys of the vehicle blocks that ``derate`` scales (vehicles/*.py)
DERATED_BOUNDS = ("velocity", "angle", "acceleration", "speed", "turn_rate")


def derate_bounds(block: Mapping[str, Any], factor: float) -> dict:
    """The vehicle block with the velocity-type bounds (DERATED_BOUNDS) scaled by ``factor``."""
    out = copy.deepcopy(dict(block))
    bounds = out.get("bounds")
    if factor >= 1.0 or not isinstance(bounds, Mapping):
        return out
    bounds = dict(bounds)
    for key in DERATED_BOUNDS:
        v = bounds.get(key)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            bounds[key] = float(v) * factor
        elif isinstance(v, (list, tuple)) and all(isinstance(c, (int, float)) for c in v):
            bounds[key] = [float(c) * factor for c in v]
    out["bounds"] = bounds
    return out


def with_margin(scenario: Any, margin: float) -> tuple[Any, Any]:
    """(planning scenario, checking scenario): the workspace shrunk by ``margin`` for the
    encoder, and by ``margin`` less 1 mm for the plan's verification (the solver's feasibility
    tolerance must not make a plan on the shrunk edge fail its check)."""
    if margin <= 0:
        return scenario, scenario
    poly = scenario.workspace.polygon

    def shrunk(m: float) -> Region:
        inner = poly.buffer(-m, join_style="mitre")
        if inner.is_empty or inner.geom_type != "Polygon":
            raise ValueError(f"the workspace (inclusion fence) is thinner than twice the flight margin {margin:g} m")
        return Region("workspace", inner)

    _check_regions_keep_a_point(scenario, margin)
    plan = dataclasses.replace(scenario, workspace=shrunk(margin))
    check = dataclasses.replace(scenario, workspace=shrunk(max(margin - 1e-3, 0.0))) if margin > 1e-3 else scenario
    return plan, check


def inner_radius(region: Region) -> float:
    """The radius of the largest disc inside ``region`` (its polygon's pole of inaccessibility):
    the largest flight margin that leaves a point of it."""
    poly = region.polygon
    if poly.is_empty:
        return 0.0
    if poly.geom_type != "Polygon":
        return max(inner_radius(Region(region.name, g)) for g in poly.geoms)
    return float(polylabel(poly, tolerance=1e-3).distance(poly.exterior))


def _check_regions_keep_a_point(scenario: Any, margin: float) -> None:
    """Every task region, and one of the end regions, must keep a point ``margin`` inside it
    (the encoder asks the plan to be that deep in a region it visits): else ValueError naming
    the region, how deep it is, and what to change. Scenarios without task names (a plain
    FORMAT.md scenario) are left to the planner."""
    regions = scenario.regions

    def too_shallow(what: str, depth: float, fix: str) -> ValueError:
        return ValueError(f"{what} is at most {depth:.2f} m deep, so no point of it is the flight margin {margin:g} m "
                          f"inside; use a margin below {depth:.2f} m (mission_manager.margin) or {fix}")

    for name, seq in (getattr(scenario, "task_items", None) or {}).items():
        r = regions.get(name)
        if r is None or r.is_moving:
            continue
        depth = inner_radius(r)
        if depth <= margin:
            raise too_shallow(f"task {name} (mission item {seq})", depth, "a larger acceptance radius on the item")
    end = getattr(scenario, "end_region", None)
    if end:
        depths = [inner_radius(regions[n]) for n in atoms(parse(end)) if n in regions]
        if depths and max(depths) <= margin:
            raise too_shallow(f"the end region {end}", max(depths), "a larger mission_spec.home_radius")
