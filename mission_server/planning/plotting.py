"""Paper-like figures of a plan: the workspace view and the time-space view, in one PNG.

Left panel (like the seed paper's Figs. 1, 4, 5, 6): the workspace outline, survey regions
(green), static obstacles (grey), each moving obstacle as a trail of its polygon at the sample
times (blue, more opaque as time goes on), the trajectory as dots joined by a line with the
start marked and, for a car, heading arrows. Right panel (like Figs. 2, 3, 7): the time-space
view (x, y, t): static obstacles and survey regions as prisms over [0, T], a moving obstacle as
the union of sheared prisms, one per step (its polygon at t and at t + dt joined side by side),
and the trajectory as a curve (x(t), y(t), t).

This module imports matplotlib (about 0.45 s), so its users import it only when they draw a
figure. The Agg canvas is used directly (no pyplot, no global backend switch), so this works
headless and inside servers.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.patches import Polygon as MplPolygon
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from encoders.regions import Region

if TYPE_CHECKING:  # pragma: no cover
    from mission_server.planning.scenario import Scenario

__all__ = ["plot_plan", "default_obstacles"]

SURVEY_COLOR = "#2ca02c"
STATIC_COLOR = "#7f7f7f"
MOVING_COLOR = "#1f77b4"
PATH_COLOR = "#d62728"
WORKSPACE_COLOR = "black"

# Moving-obstacle trails: at most this many snapshots in the 2-D panel, and opacity range.
_MAX_TRAIL = 60
_TRAIL_ALPHA = (0.05, 0.45)
_STAMP_BOX = dict(boxstyle="round,pad=0.15", facecolor="white", alpha=0.7, linewidth=0)


def default_obstacles(regions: dict[str, Region]) -> set[str]:
    """Regions drawn as obstacles when the caller does not say: a name starting with "O" or
    "M", or a moving region."""
    return {name for name, r in regions.items() if name[:1] in ("O", "M") or r.is_moving}


def headings_of(vehicle, states: np.ndarray) -> np.ndarray | None:
    """The headings to draw as arrows: theta of a ground vehicle (the car, the exact unicycle),
    None for the others (a quadrotor's theta is its pitch)."""
    if vehicle.name not in ("car", "unicycle"):
        return None
    return np.asarray(states)[:, vehicle.state_index("theta")]


def _ring(poly) -> np.ndarray:
    return np.asarray(poly.exterior.coords)[:-1]


def _prism_faces(xy: np.ndarray, z0: float, z1: float) -> list[np.ndarray]:
    """Faces (bottom, top, sides) of the prism polygon xy x [z0, z1]."""
    n = len(xy)
    bottom = np.column_stack([xy, np.full(n, z0)])
    top = np.column_stack([xy, np.full(n, z1)])
    faces = [bottom, top]
    for i in range(n):
        j = (i + 1) % n
        faces.append(np.array([bottom[i], bottom[j], top[j], top[i]]))
    return faces


def _sheared_faces(region: Region, t0: float, t1: float) -> list[np.ndarray]:
    """Side faces of the sheared prism swept by the region from t0 to t1 (polygon at t0 at
    height t0 joined to the polygon at t1 at height t1)."""
    a, b = _ring(region.polygon_at(t0)), _ring(region.polygon_at(t1))
    n = len(a)
    return [np.array([[*a[i], t0], [*a[(i + 1) % n], t0], [*b[(i + 1) % n], t1], [*b[i], t1]])
            for i in range(n)]


def _inside_box(face: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    return bool(np.all(face[:, :2] >= lo - 1e-9) and np.all(face[:, :2] <= hi + 1e-9))


def plot_plan(
    scenario: Scenario,
    positions: np.ndarray | Sequence[Sequence[float]],
    times: np.ndarray | Sequence[float],
    out_path: str | Path,
    title: str | None = None,
    headings: np.ndarray | Sequence[float] | None = None,
    obstacles: Collection[str] | None = None,
    dpi: int = 120,
) -> Path:
    """Write one PNG with the workspace view (left) and the time-space view (right).

    ``positions`` (N + 1, 2) are the planned (x, y) at ``times`` (N + 1,) seconds; ``headings``
    (N + 1,) radians draws an arrow per sample (car). ``obstacles`` names the regions drawn as
    obstacles (the planner passes the regions the spec always avoids); by default
    :func:`default_obstacles`. Moving regions are always drawn as moving obstacles' trails
    when they are obstacles, and as moving green trails otherwise. Returns the written path.
    """
    P = np.asarray(positions, dtype=float)
    T = np.asarray(times, dtype=float).reshape(-1)
    if P.ndim != 2 or P.shape[1] != 2 or P.shape[0] < 1:
        raise ValueError(f"positions must have shape (N + 1, 2), got {P.shape}")
    if T.shape != (P.shape[0],):
        raise ValueError(f"times must have one entry per position ({P.shape[0]}), got {T.shape}")
    H = None
    if headings is not None:
        H = np.asarray(headings, dtype=float).reshape(-1)
        if H.shape != T.shape:
            raise ValueError(f"headings must have one entry per position ({P.shape[0]}), got {H.shape}")
    regions = scenario.regions
    obstacle_names = set(default_obstacles(regions) if obstacles is None else obstacles)
    unknown = obstacle_names - set(regions)
    if unknown:
        raise ValueError(f"obstacles {sorted(unknown)} are not regions of the scenario ({', '.join(regions)})")

    t_end = float(T[-1]) if T[-1] > T[0] else float(T[0]) + scenario.dt
    t_start = float(T[0])
    wx0, wy0, wx1, wy1 = scenario.workspace.polygon.bounds
    pad = 0.03 * max(wx1 - wx0, wy1 - wy0)
    lo = np.array([wx0 - pad, wy0 - pad])
    hi = np.array([wx1 + pad, wy1 + pad])

    fig = Figure(figsize=(15, 7.5), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(1, 2, width_ratios=(1.0, 1.2))
    ax = fig.add_subplot(grid[0, 0])
    ax3 = fig.add_subplot(grid[0, 1], projection="3d")

    # ---------------------------------------------------------------- left: workspace view
    ws = _ring(scenario.workspace.polygon)
    ax.add_patch(MplPolygon(ws, closed=True, fill=False, edgecolor=WORKSPACE_COLOR, linewidth=1.5, zorder=1))

    def label(region_xy, text: str, color: str) -> None:
        x, y = region_xy
        if lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1]:
            ax.text(x, y, text, ha="center", va="center", fontsize=10, fontweight="bold", color=color, zorder=6)

    trail_times = T if len(T) <= _MAX_TRAIL else np.linspace(T[0], T[-1], _MAX_TRAIL)
    # time stamps shared by the path and the moving obstacles, so that they can be matched
    stride = max(1, int(round(len(T) / 6)))
    stamps = list(range(stride, len(T) - 1, stride))
    span = max(t_end - t_start, 1e-12)
    for name, r in regions.items():
        is_obstacle = name in obstacle_names
        if r.is_moving:
            color = MOVING_COLOR if is_obstacle else SURVEY_COLOR
            for t in trail_times:
                f = (t - t_start) / span
                a = _TRAIL_ALPHA[0] + (_TRAIL_ALPHA[1] - _TRAIL_ALPHA[0]) * f
                ax.add_patch(MplPolygon(_ring(r.polygon_at(t)), closed=True, facecolor=color, alpha=0.25 * a,
                                        edgecolor=color, linewidth=0.6, zorder=2))
                ax.add_patch(MplPolygon(_ring(r.polygon_at(t)), closed=True, fill=False, alpha=a,
                                        edgecolor=color, linewidth=0.6, zorder=2))
            for i in stamps:
                poly = r.polygon_at(T[i])
                ax.add_patch(MplPolygon(_ring(poly), closed=True, fill=False, edgecolor="navy", linewidth=1.0,
                                        linestyle="--", zorder=3))
                c = np.asarray(poly.centroid.coords[0])
                if np.all(c >= lo) and np.all(c <= hi):
                    ax.text(c[0], c[1], f"{T[i]:g} s", ha="center", va="center", fontsize=7, color="navy", zorder=6,
                            bbox=_STAMP_BOX)
            # name and direction of motion where the obstacle first is in view
            for t in trail_times:
                poly = r.polygon_at(t)
                c = np.asarray(poly.centroid.coords[0])
                if np.all(c >= lo) and np.all(c <= hi):
                    v = r.velocity / np.linalg.norm(r.velocity)
                    ext = 0.5 * max(poly.bounds[2] - poly.bounds[0], poly.bounds[3] - poly.bounds[1])
                    ax.annotate("", xy=c + 1.5 * ext * v, xytext=c + 0.3 * ext * v,
                                arrowprops=dict(arrowstyle="-|>", color="navy", lw=1.5), zorder=6)
                    ax.text(c[0], c[1], name, ha="center", va="center", fontsize=10, fontweight="bold",
                            color="navy", zorder=6)
                    break
        else:
            color = STATIC_COLOR if is_obstacle else SURVEY_COLOR
            ax.add_patch(MplPolygon(_ring(r.polygon), closed=True, facecolor=color,
                                    alpha=0.55 if is_obstacle else 0.4, edgecolor=color, linewidth=1.0, zorder=2))
            rp = r.polygon.representative_point()
            label((rp.x, rp.y), name, "black" if not is_obstacle else "white")

    ax.plot(P[:, 0], P[:, 1], "-", color=PATH_COLOR, linewidth=1.2, zorder=4)
    ax.plot(P[:, 0], P[:, 1], "o", color=PATH_COLOR, markersize=3.5, zorder=5)
    ax.plot(P[0, 0], P[0, 1], marker="*", color="gold", markeredgecolor="black", markersize=16, zorder=7)
    ax.plot(P[-1, 0], P[-1, 1], marker="s", color=PATH_COLOR, markeredgecolor="black", markersize=8, zorder=7)
    if H is not None:
        length = 0.04 * max(wx1 - wx0, wy1 - wy0)
        ax.quiver(P[:, 0], P[:, 1], np.cos(H), np.sin(H), color="navy", angles="xy", scale_units="xy",
                  scale=1.0 / length, width=0.003, zorder=6)
    for i in stamps:
        ax.annotate(f"{T[i]:g} s", P[i], textcoords="offset points", xytext=(5, -10), fontsize=7, color=PATH_COLOR,
                    zorder=7, bbox=_STAMP_BOX)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("workspace")
    ax.grid(True, linewidth=0.3, alpha=0.5)

    kinds = {("moving" if r.is_moving else "static") + (" obstacle" if n in obstacle_names else " survey")
             for n, r in regions.items()}
    handles = []
    if "static survey" in kinds or "moving survey" in kinds:
        handles.append(Patch(facecolor=SURVEY_COLOR, alpha=0.4, label="survey region"))
    if "static obstacle" in kinds:
        handles.append(Patch(facecolor=STATIC_COLOR, alpha=0.55, label="static obstacle"))
    if "moving obstacle" in kinds:
        handles.append(Patch(facecolor=MOVING_COLOR, alpha=0.35, edgecolor=MOVING_COLOR,
                             label="moving obstacle (darker = later)"))
        handles.append(Patch(fill=False, edgecolor="navy", linestyle="--",
                             label="moving obstacle at the stamped times"))
    handles += [
        Line2D([], [], color=PATH_COLOR, marker="o", markersize=3.5, label=f"trajectory (dt = {scenario.dt:g} s)"),
        Line2D([], [], color="gold", marker="*", markeredgecolor="black", markersize=12, linestyle="", label="start"),
        Line2D([], [], color=PATH_COLOR, marker="s", markeredgecolor="black", markersize=7, linestyle="", label="end"),
    ]
    if H is not None:
        handles.append(Line2D([], [], color="navy", marker=r"$\rightarrow$", markersize=10, linestyle="",
                              label="heading"))
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=3, fontsize=8, framealpha=0.9)

    # ---------------------------------------------------------------- right: time-space view
    def add_faces(faces: list[np.ndarray], color: str, alpha: float) -> None:
        faces = [f for f in faces if _inside_box(f, lo, hi)]
        if faces:
            # autolim=False: the limits are set below; matplotlib pads faces of unequal vertex
            # counts (a prism's caps and sides) with uninitialized memory and would scale the
            # axes to it (now and then an overflow, "Axis limits cannot be NaN or Inf")
            ax3.add_collection3d(Poly3DCollection(faces, facecolor=color, edgecolor=color, linewidths=0.2,
                                                  alpha=alpha), autolim=False)

    ws3 = np.vstack([ws, ws[:1]])
    ax3.plot(ws3[:, 0], ws3[:, 1], np.full(len(ws3), t_start), color=WORKSPACE_COLOR, linewidth=1.0)
    for name, r in regions.items():
        is_obstacle = name in obstacle_names
        if r.is_moving:
            color = MOVING_COLOR if is_obstacle else SURVEY_COLOR
            faces: list[np.ndarray] = []
            edges = np.concatenate([T, [t_end]]) if len(T) == 1 else T
            for t0, t1 in zip(edges[:-1], edges[1:]):
                faces += _sheared_faces(r, float(t0), float(t1))
            add_faces(faces, color, 0.25)
        else:
            color = STATIC_COLOR if is_obstacle else SURVEY_COLOR
            add_faces(_prism_faces(_ring(r.polygon), t_start, t_end), color, 0.3 if is_obstacle else 0.12)
            rp = r.polygon.representative_point()
            ax3.text(rp.x, rp.y, t_end, name, fontsize=8, ha="center", color="black")
    ax3.plot(P[:, 0], P[:, 1], T, "-", color=PATH_COLOR, linewidth=1.5)
    ax3.scatter(P[:, 0], P[:, 1], T, color=PATH_COLOR, s=6, depthshade=False)
    ax3.scatter([P[0, 0]], [P[0, 1]], [T[0]], color="gold", edgecolor="black", marker="*", s=120, depthshade=False)
    ax3.set_xlim(lo[0], hi[0])
    ax3.set_ylim(lo[1], hi[1])
    ax3.set_zlim(t_start, t_end)
    ax3.set_box_aspect((hi[0] - lo[0], hi[1] - lo[1], 0.9 * max(hi[0] - lo[0], hi[1] - lo[1])))
    ax3.set_xlabel("x (m)")
    ax3.set_ylabel("y (m)")
    ax3.set_zlabel("t (s)")
    ax3.set_title("time-space view")
    ax3.view_init(elev=22, azim=-60)

    fig.suptitle(title if title is not None else f"{scenario.name}:  {scenario.spec_text}", fontsize=11)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png", dpi=dpi)
    return out
