"""Three-valued truth of every subformula at every sample, known before solving.

For a formula in negation normal form every operator is monotone in its literals, so running
the Boolean monitor on *possible* literal labels gives an over-approximation of where a
subformula can hold, and on *certain* labels an under-approximation:

    certain(phi)[t]  =>  phi holds at t on every trajectory the model allows
    not possible(phi)[t]  =>  phi holds at t on no such trajectory

Literal labels come from the reachable position boxes: region R is possibly entered at t when
the box of t meets R(t) and certainly entered when the box lies inside R(t); samples in the
history are known exactly; samples after the planned window are possible and never certain.
The encoder emits nothing for certain subformulas and forbids impossible ones outright, which
is how reachability pruning removes binaries.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import shapely

from encoders.mtl.monitor import satisfaction
from encoders.mtl.syntax import Atom, Formula, Not
from encoders.regions import Region


def map_literals(formula: Formula, fn: Callable[[Formula], Formula]) -> Formula:
    """Replace every literal (Atom or Not(Atom)) of an NNF formula by fn(literal)."""
    if isinstance(formula, Atom) or (isinstance(formula, Not) and isinstance(formula.arg, Atom)):
        return fn(formula)
    changes = {}
    for f in dataclasses.fields(formula):
        value = getattr(formula, f.name)
        if isinstance(value, Formula):
            changes[f.name] = map_literals(value, fn)
        elif isinstance(value, tuple) and value and isinstance(value[0], Formula):
            changes[f.name] = tuple(map_literals(v, fn) for v in value)
    return dataclasses.replace(formula, **changes) if changes else formula


def literal_key(literal: Formula) -> str:
    """A label name for a literal: 'A' for Atom A, 'not_A' for Not(Atom A)."""
    if isinstance(literal, Atom):
        return literal.name
    return "not_" + literal.arg.name


@dataclass
class StaticTruth:
    """possible[t] / certain[t] for every subformula that was asked for."""

    literal_possible: dict[str, np.ndarray]
    literal_certain: dict[str, np.ndarray]
    dt: float
    horizon: int
    _cache: dict = dataclasses.field(default_factory=dict)

    def _relabel(self, formula: Formula, which: str) -> Formula:
        return map_literals(formula, lambda lit: Atom(f"{which}_{literal_key(lit)}"))

    def _labels(self) -> dict[str, np.ndarray]:
        out = {f"p_{k}": v for k, v in self.literal_possible.items()}
        out.update({f"c_{k}": v for k, v in self.literal_certain.items()})
        return out

    def possible(self, formula: Formula) -> np.ndarray:
        key = ("p", formula)
        if key not in self._cache:
            self._cache[key] = satisfaction(
                self._relabel(formula, "p"), self._labels(), self.dt, horizon=self.horizon
            )
        return self._cache[key]

    def certain(self, formula: Formula) -> np.ndarray:
        key = ("c", formula)
        if key not in self._cache:
            self._cache[key] = satisfaction(
                self._relabel(formula, "c"), self._labels(), self.dt, horizon=self.horizon
            )
        return self._cache[key]


def literal_truth(
    regions: Mapping[str, Region],
    names: set[str],
    horizon: int,
    dt: float,
    start: int,
    end: int,
    history: np.ndarray | None,
    box_lo: np.ndarray | None,
    box_hi: np.ndarray | None,
    first_position: np.ndarray,
    clearance: float = 0.0,
    tail: np.ndarray | None = None,
    inset: float = 0.0,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """possible / certain labels of the literals A and !A for every region name in ``names``.

    ``box_lo``/``box_hi`` (shape (end - start + 1, 2)) bound the position at samples
    start..end; None means no box is known (everything in the window is possible).
    ``tail``: known positions of the samples after ``end`` (a reference tail), if any.
    ``clearance``: A counts as possible wherever the box comes within this distance of the
    region, so that "certainly outside" always means outside by more than the clearance.
    """
    possible: dict[str, np.ndarray] = {}
    certain: dict[str, np.ndarray] = {}
    for name in names:
        region = regions[name]
        pin = np.ones(horizon + 1, dtype=bool)  # A possibly true
        cin = np.zeros(horizon + 1, dtype=bool)  # A certainly true
        if start > 0:
            inside = region.contains(np.asarray(history), np.arange(start) * dt)
            pin[:start] = inside
            cin[:start] = inside
        if tail is not None and end < horizon:
            inside = region.contains(np.asarray(tail), np.arange(end + 1, horizon + 1) * dt)
            pin[end + 1 :] = inside
            cin[end + 1 :] = inside
        at_start = bool(region.contains(np.asarray(first_position)[None, :], start * dt)[0])
        pin[start] = cin[start] = at_start
        if box_lo is not None and end > start:
            ts = np.arange(start + 1, end + 1)
            lo, hi = box_lo[1:], box_hi[1:]
            point = (hi[:, 0] - lo[:, 0] < 1e-12) & (hi[:, 1] - lo[:, 1] < 1e-12)
            if np.any(point):  # a box of one point: the point's truth
                pin[ts[point]] = cin[ts[point]] = region.contains(lo[point], ts[point] * dt)
            wide = ~point
            if region.is_moving:
                for t in ts[wide]:
                    poly = region.polygon_at(t * dt)
                    box = shapely.box(*box_lo[t - start], *box_hi[t - start])
                    # "inside" is planned `inset` deep, "outside" `clearance` beyond
                    pin[t] = bool(poly.distance(box) <= clearance)
                    cin[t] = bool(poly.buffer(-inset).covers(box)) if inset > 0 else bool(poly.covers(box))
            elif np.any(wide):
                boxes = shapely.box(lo[wide, 0], lo[wide, 1], hi[wide, 0], hi[wide, 1])
                deep = region.polygon.buffer(-inset) if inset > 0 else region.polygon
                pin[ts[wide]] = shapely.distance(region.polygon, boxes) <= clearance
                cin[ts[wide]] = shapely.covers(deep, boxes)
        possible[name] = pin
        certain[name] = cin
        possible["not_" + name] = ~cin
        certain["not_" + name] = ~pin
    return possible, certain
