"""Small pure checks of the flight loop: a plan that holds still (:func:`plan_holding`), a dwell
done (:func:`dwell_done`)."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["dwell_done", "plan_holding"]


def plan_holding(model: Any, states: np.ndarray, speed: float = 0.1) -> bool:
    """The plan from here on stays put: every planar speed (velocity states, else the step
    displacement / dt) below ``speed`` m/s."""
    X = np.asarray(states, dtype=float)
    names = list(model.state_names)
    if "vx" in names and "vy" in names:
        v = np.hypot(X[:, names.index("vx")], X[:, names.index("vy")])
    else:
        ix, iy = model.position_index
        v = np.hypot(np.diff(X[:, ix]), np.diff(X[:, iy])) / model.dt if len(X) > 1 else np.zeros(1)
    return bool(np.all(v < speed))


def dwell_done(inside: np.ndarray, steps: int) -> int | None:
    """First sample c with inside[c - steps .. c] all true (the dwell of F G[0,d] done at c)."""
    run = 0
    for c, v in enumerate(np.asarray(inside, dtype=bool)):
        run = run + 1 if v else 0
        if run >= steps + 1:
            return c
    return None
