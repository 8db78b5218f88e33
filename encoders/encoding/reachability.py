"""Boxes that contain every reachable state, by interval propagation through the dynamics.

For an affine step x+ = A x + B u + c with x in [xl, xu] and u in [ul, uu], with centres
m_x, m_u and radii r_x, r_u, the image lies in the box with centre A m_x + B m_u + c and radius
|A| r_x + |B| r_u. For a piecewise-affine model the boxes of every mode whose selector interval
meets the current box are joined. Each box is intersected with the state bounds and, for the
position, with the workspace's bounding box (the vehicle stays in the workspace at every
sample). The boxes are sound over-approximations; the encoder uses them to tighten big-M
constants and to skip regions that cannot be reached at a step.
"""

from __future__ import annotations

import numpy as np

from vehicles.base import VehicleModel


def reachable_boxes(
    model: VehicleModel,
    x0: np.ndarray,
    steps: int,
    position_box: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper state boxes, shape (steps+1, n), for samples 0..steps after x0."""
    n = model.n_states
    lo = np.empty((steps + 1, n))
    hi = np.empty((steps + 1, n))
    lo[0] = hi[0] = np.asarray(x0, dtype=float)
    mu, ru = _centre_radius(model.input_lower, model.input_upper)
    ix, iy = model.position_index
    for t in range(steps):
        m, r = _centre_radius(lo[t], hi[t])
        new_lo = np.full(n, np.inf)
        new_hi = np.full(n, -np.inf)
        for k, mode in enumerate(model.modes):
            if model.mode_state is not None:
                s = model.mode_state
                if model.mode_upper[k] < lo[t, s] or model.mode_lower[k] > hi[t, s]:
                    continue
            with np.errstate(invalid="ignore"):
                centre = mode.A @ m + mode.B @ mu + mode.c
                radius = _abs_matvec(mode.A, r) + _abs_matvec(mode.B, ru)
            new_lo = np.minimum(new_lo, centre - radius)
            new_hi = np.maximum(new_hi, centre + radius)
        new_lo = np.maximum(new_lo, model.state_lower)
        new_hi = np.minimum(new_hi, model.state_upper)
        if position_box is not None:
            (bx0, by0), (bx1, by1) = position_box
            new_lo[ix] = max(new_lo[ix], bx0)
            new_hi[ix] = min(new_hi[ix], bx1)
            new_lo[iy] = max(new_lo[iy], by0)
            new_hi[iy] = min(new_hi[iy], by1)
        # an empty box means the bounds cannot be kept: leave it to the solver to say so
        new_hi = np.maximum(new_hi, new_lo)
        lo[t + 1], hi[t + 1] = new_lo, new_hi
    return lo, hi


def _centre_radius(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre and radius of a box; an unbounded side gives centre 0 and radius inf."""
    finite = np.isfinite(lo) & np.isfinite(hi)
    safe_lo, safe_hi = np.where(finite, lo, 0.0), np.where(finite, hi, 0.0)
    return (safe_lo + safe_hi) / 2, np.where(finite, (safe_hi - safe_lo) / 2, np.inf)


def _abs_matvec(M: np.ndarray, r: np.ndarray) -> np.ndarray:
    """|M| r with 0 * inf = 0 (a zero coefficient ignores an unbounded radius)."""
    absm = np.abs(M)
    out = np.zeros(M.shape[0])
    for j in range(M.shape[1]):
        nz = absm[:, j] != 0
        out[nz] += absm[nz, j] * r[j]
    return out
