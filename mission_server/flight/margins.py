"""The flight margins of a plan (docs/flight.md, Flight margins):
the vehicle's velocity-type bounds derated (:func:`derate_bounds`) and the workspace shrunk by the
margin (:func:`with_margin`)."""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping
from typing import Any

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

    plan = dataclasses.replace(scenario, workspace=shrunk(margin))
    check = dataclasses.replace(scenario, workspace=shrunk(max(margin - 1e-3, 0.0))) if margin > 1e-3 else scenario
    return plan, check
