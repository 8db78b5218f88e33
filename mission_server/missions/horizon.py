"""How many steps a mission needs: an estimate of the horizon from a straight-line tour.

The translation (:func:`~mission_server.missions.translation.mission_to_scenario`) uses it when
the settings give no horizon: the mission's tasks, start and end region, and the vehicle's top
speed go in, a number of planning steps N comes out (see :func:`estimate_horizon`).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np

from vehicles.base import VehicleModel

__all__ = ["estimate_horizon", "top_speed"]


def top_speed(model: VehicleModel) -> float:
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
