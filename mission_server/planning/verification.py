"""Independent check of a planned trajectory: what ``verified`` means in a plan file.

Nothing here goes through the MILP encoder: the trajectory (states x(0..N), inputs
u(0..N-1)) is checked against the scenario with the project's monitor and plain geometry.

* **spec**: ``holds(spec, labels, dt)`` with labels from the sampled positions (FORMAT.md
  semantics, boundary counts as inside); the robustness ``rho(0)`` (metres) is reported beside
  it. The verdict is the Boolean one: rho is 0 for a sample exactly on a face.
* **workspace**: every sample p(s) lies in the workspace polygon (boundary included). The
  workspace is convex and static, so the segments between samples then lie in it too.
* **inter-sample clearance**: for every region the spec always avoids (below), every segment
  between consecutive samples s, s+1 of the avoided window misses the region. For a region
  translating with velocity v, in the region's own frame the vehicle moves along

      q(tau) = p(s) - v s dt  ->  p(s+1) - v (s+1) dt,

  a straight segment when the vehicle moves straight between the samples (relative motion of
  two constant velocities), checked with ``shapely.intersects`` against the t = 0 polygon.
* **arcs** (the exact ``unicycle``): between samples the vehicle drives the arc of its held
  inputs, so instead of the chord, every arc must stay in the workspace and miss every avoided
  region (in a moving region's frame the relative path q(tau) = p(tau) - v tau). Each arc is
  cut into :data:`ARC_PIECES` chords at exact points of the arc (the plant's closed form); the
  path is within d = |u1 u2| (dt / n)^2 / 8 of that polyline (|q''| = |u1 u2|), so a polyline
  farther than d from a region, or inside the (convex) workspace at least d from its
  boundary, proves the arc clear. An arc whose triangle (tail, head, tangents' apex), which
  contains it, lies in the workspace passes that check exactly.
* **dynamics**: ``r = max_s ||x(s+1) - f(x(s), u(s))||_inf <= tol * max(1, ||x||_inf)``
  (tol = 1e-5), with f the model's discrete step. For a piecewise-affine model (the car) a
  step may use any mode whose heading interval contains theta(s) within 1e-6 rad, since the
  MILP may choose either mode on a shared boundary. For the ``unicycle`` f is the exact arc
  (:class:`vehicles.plants.UnicyclePlant`), and the states integrated from x(0) under all the
  inputs must also reproduce the trajectory to the same tolerance (no drift over the horizon).
* **bounds**: states and inputs within the model's bounds up to 1e-6 (scaled by
  max(1, |bound|)).
* **initial state**: x(0) equals the scenario's initial state up to 1e-6 (scaled).
* **loop** (when ``scenario.loop``): p(N) equals p(0) up to 1e-6 (scaled).

Regions the spec always avoids are read off the negation normal form of the spec: every
top-level conjunct ``G[a,b] body`` whose body is (a conjunction containing) ``!NAME`` avoids
NAME over the samples a .. min(b, N) (b = inf: N); a ``G[a,b]`` with b > N is skipped (the
spec check fails on it anyway). A caller may pass its own ``avoided`` mapping instead.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import shapely

from encoders.mtl import holds, robustness, to_nnf
from encoders.mtl.syntax import Always, And, Atom, Formula, Not
from encoders.regions import labels as region_labels
from encoders.regions import margins as region_margins
from vehicles.plants import UnicyclePlant

if TYPE_CHECKING:  # pragma: no cover
    from mission_server.planning.scenario import Scenario

__all__ = ["VerificationReport", "check_plan", "always_avoided_windows", "DYNAMICS_TOL", "BOUND_TOL"]

DYNAMICS_TOL = 1e-5  # relative to max(1, largest state magnitude)
BOUND_TOL = 1e-6  # relative to max(1, |bound|)
MODE_TOL = 1e-6  # radians: a theta this close to a mode boundary may use either mode
#: chords per step on which the unicycle's arcs are checked
ARC_PIECES = 256
# at most this many failing samples/segments are named per problem
_MAX_LISTED = 5

Windows = dict[str, list[tuple[int, int]]]


@dataclass
class VerificationReport:
    """Outcome of :func:`check_plan`; ``ok`` when every check passed.

    ``loop_ok`` is None when the scenario has no loop; ``robustness`` is rho(0) of the spec
    in metres (may be +-inf); ``avoided`` maps each region checked between samples to its
    windows of samples; ``problems`` lists every failure in words.
    """

    spec_holds: bool
    robustness: float
    workspace_ok: bool
    intersample_ok: bool
    dynamics_ok: bool
    bounds_ok: bool
    initial_ok: bool
    loop_ok: bool | None
    max_dynamics_residual: float = 0.0
    max_bound_violation: float = 0.0
    avoided: Windows = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return (self.spec_holds and self.workspace_ok and self.intersample_ok and self.dynamics_ok
                and self.bounds_ok and self.initial_ok and self.loop_ok is not False
                and not self.problems)

    def checks(self) -> dict[str, bool | None]:
        """Name -> outcome of each check (None: not applicable)."""
        return {
            "spec": self.spec_holds,
            "workspace": self.workspace_ok,
            "intersample": self.intersample_ok,
            "dynamics": self.dynamics_ok,
            "bounds": self.bounds_ok,
            "initial": self.initial_ok,
            "loop": self.loop_ok,
        }

    def to_json(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "spec_holds": self.spec_holds,
            "robustness": _finite_or_none(self.robustness),
            "workspace_ok": self.workspace_ok,
            "intersample_ok": self.intersample_ok,
            "dynamics_ok": self.dynamics_ok,
            "bounds_ok": self.bounds_ok,
            "initial_ok": self.initial_ok,
            "loop_ok": self.loop_ok,
            "max_dynamics_residual": float(self.max_dynamics_residual),
            "max_bound_violation": float(self.max_bound_violation),
            "intersample_regions": {k: [list(w) for w in v] for k, v in self.avoided.items()},
            "problems": list(self.problems),
        }

    def summary(self) -> str:
        """One line: what passed, or the first problems."""
        if self.ok:
            parts = [f"spec holds (robustness {_fmt_rho(self.robustness)})", "workspace"]
            if self.avoided:
                parts.append(f"inter-sample clearance ({', '.join(self.avoided)})")
            parts.append(f"dynamics (residual {self.max_dynamics_residual:.1e})")
            parts += ["bounds", "initial state"]
            if self.loop_ok is not None:
                parts.append("loop")
            return "yes: " + ", ".join(parts)
        return "NO: " + "; ".join(self.problems)


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _fmt_rho(x: float) -> str:
    return f"{x:.3g} m" if np.isfinite(x) else ("+inf" if x > 0 else "-inf")


def _listed(items: list[str]) -> str:
    extra = len(items) - _MAX_LISTED
    return ", ".join(items[:_MAX_LISTED]) + (f" and {extra} more" if extra > 0 else "")


def always_avoided_windows(spec: Formula, dt: float, horizon: int) -> Windows:
    """Regions the spec always avoids: name -> windows (first, last sample), see module doc."""
    nnf = to_nnf(spec)
    conjuncts = nnf.args if isinstance(nnf, And) else (nnf,)
    out: Windows = {}
    for c in conjuncts:
        if not isinstance(c, Always):
            continue
        a, b = c.interval.steps(dt)
        if b is not None and b > horizon:
            continue
        last = horizon if b is None else b
        if a > last:
            continue
        body = c.arg.args if isinstance(c.arg, And) else (c.arg,)
        for lit in body:
            if isinstance(lit, Not) and isinstance(lit.arg, Atom):
                out.setdefault(lit.arg.name, []).append((a, last))
    return out


def check_plan(
    scenario: Scenario,
    states: np.ndarray,
    inputs: np.ndarray,
    avoided: Collection[str] | Mapping[str, list[tuple[int, int]]] | None = None,
) -> VerificationReport:
    """Check a full-horizon trajectory against ``scenario`` (see the module docstring).

    ``states`` (N + 1, n) and ``inputs`` (N, m), ordered as the vehicle's names; N may differ
    from ``scenario.horizon`` (a plan for another horizon). ``avoided``: regions to check
    between samples, as names (whole horizon) or name -> windows; default from the spec.
    Raises ValueError when the arrays have the wrong shape (that is a caller's bug, not a
    failed plan).
    """
    model = scenario.vehicle
    X = np.asarray(states, dtype=float)
    U = np.asarray(inputs, dtype=float)
    if X.ndim != 2 or X.shape[1] != model.n_states or X.shape[0] < 1:
        raise ValueError(f"states must have shape (N + 1, {model.n_states}), got {X.shape}")
    N = X.shape[0] - 1
    if U.size == 0:
        U = U.reshape(0, model.n_inputs)
    if U.shape != (N, model.n_inputs):
        raise ValueError(f"inputs must have shape ({N}, {model.n_inputs}), got {U.shape}")
    dt = scenario.dt
    problems: list[str] = []

    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(U))):
        problems.append("the trajectory contains NaN or infinite values")
        return VerificationReport(False, float("-inf"), False, False, False, False, False,
                                  None if not scenario.loop else False,
                                  float("inf"), float("inf"), {}, problems)

    ix, iy = model.position_index
    P = X[:, [ix, iy]]
    times = np.arange(N + 1) * dt

    # -- spec (Boolean monitor on labels) and robustness
    labs = region_labels(scenario.regions, P, dt)
    spec_holds = bool(holds(scenario.spec, labs, dt))
    rho = float(robustness(scenario.spec, region_margins(scenario.regions, P, dt), dt)[0])
    if not spec_holds:
        problems.append(f"the specification does not hold on the sampled trajectory "
                        f"(robustness {_fmt_rho(rho)})")

    # -- workspace
    inside = scenario.workspace.contains(P, times)
    workspace_ok = bool(np.all(inside))
    if not workspace_ok:
        bad = [f"t={times[s]:g} s ({P[s, 0]:.3f}, {P[s, 1]:.3f})" for s in np.flatnonzero(~inside)]
        problems.append(f"outside the workspace at {_listed(bad)}")

    # -- inter-sample clearance
    windows = _windows(scenario, avoided, N)
    intersample_ok = True
    arcs = model.name == "unicycle"
    if arcs:
        arc_points, arc_dev = _arc_polylines(X, U, dt)
        outside = _arcs_outside(scenario.workspace.polygon, X, U, dt, arc_points, arc_dev)
        if outside:
            workspace_ok = False
            problems.append(f"the arc between samples leaves the workspace at "
                            f"{_listed([f'{times[k]:g}-{times[k + 1]:g} s' for k in outside])}")
    for name, wins in windows.items():
        region = scenario.regions[name]
        segs = sorted({s for a, b in wins for s in range(a, min(b, N))})
        if not segs:
            continue
        s = np.asarray(segs)
        v = region.velocity
        if arcs:
            tau = (s[:, None] + np.linspace(0.0, 1.0, ARC_PIECES + 1)[None, :]) * dt
            rel = arc_points[s] - tau[:, :, None] * v[None, None, :]
            hit = shapely.distance(region.polygon, shapely.linestrings(rel)) <= arc_dev[s]
            what = "arc"
        else:
            q0 = P[s] - (s[:, None] * dt) * v[None, :]
            q1 = P[s + 1] - ((s[:, None] + 1) * dt) * v[None, :]
            lines = shapely.linestrings(np.stack([q0, q1], axis=1))
            hit = shapely.intersects(region.polygon, lines)
            what = "segment"
        if np.any(hit):
            intersample_ok = False
            bad = [f"{times[k]:g}-{times[k + 1]:g} s" for k in s[hit]]
            problems.append(f"the {what} between samples crosses {name} at {_listed(bad)}")

    # -- dynamics
    resid = _arc_residuals(X, U, dt) if arcs else _dynamics_residuals(model, X, U)
    max_res = float(resid.max()) if resid.size else 0.0
    scale = max(1.0, float(np.max(np.abs(X))))
    dynamics_ok = max_res <= DYNAMICS_TOL * scale
    if not dynamics_ok:
        worst = np.argsort(-resid)[: _MAX_LISTED]
        bad = [f"t={times[k]:g} s ({resid[k]:.2e})" for k in sorted(worst) if resid[k] > DYNAMICS_TOL * scale]
        problems.append(f"the states do not follow the model's dynamics: residual {max_res:.2e} "
                        f"> {DYNAMICS_TOL * scale:.1e} at {_listed(bad)}")

    # -- bounds
    bound_msgs: list[str] = []
    max_viol = 0.0
    for what, arr, lo, hi, names in (("state", X, model.state_lower, model.state_upper, model.state_names),
                                     ("input", U, model.input_lower, model.input_upper, model.input_names)):
        if arr.size == 0:
            continue
        viol = np.maximum(lo[None, :] - arr, arr - hi[None, :])  # > 0 outside
        tol = BOUND_TOL * np.maximum(1.0, np.maximum(np.where(np.isfinite(lo), np.abs(lo), 0.0),
                                                     np.where(np.isfinite(hi), np.abs(hi), 0.0)))
        max_viol = max(max_viol, float(np.max(viol)) if viol.size else 0.0)
        for j in np.flatnonzero(np.any(viol > tol[None, :], axis=0)):
            k = int(np.argmax(viol[:, j]))
            bound_msgs.append(f"{what} {names[j]} = {arr[k, j]:.6g} at t={k * dt:g} s outside "
                              f"[{lo[j]:.6g}, {hi[j]:.6g}]")
    bounds_ok = not bound_msgs
    if bound_msgs:
        problems.append("bounds violated: " + _listed(bound_msgs))

    # -- initial state
    x0 = np.asarray(scenario.initial_state, dtype=float)
    d0 = np.abs(X[0] - x0)
    initial_ok = bool(np.all(d0 <= BOUND_TOL * np.maximum(1.0, np.abs(x0))))
    if not initial_ok:
        j = int(np.argmax(d0))
        problems.append(f"the plan does not start at the initial state: {model.state_names[j]} = "
                        f"{X[0, j]:.6g}, expected {x0[j]:.6g}")

    # -- loop
    loop_ok: bool | None = None
    if scenario.loop:
        gap = float(np.max(np.abs(P[-1] - P[0])))
        loop_ok = gap <= BOUND_TOL * max(1.0, float(np.max(np.abs(P[0]))))
        if not loop_ok:
            problems.append(f"loop: the last position ({P[-1, 0]:.4f}, {P[-1, 1]:.4f}) is not the "
                            f"first ({P[0, 0]:.4f}, {P[0, 1]:.4f})")

    return VerificationReport(
        spec_holds=spec_holds,
        robustness=rho,
        workspace_ok=workspace_ok,
        intersample_ok=intersample_ok,
        dynamics_ok=dynamics_ok,
        bounds_ok=bounds_ok,
        initial_ok=initial_ok,
        loop_ok=loop_ok,
        max_dynamics_residual=max_res,
        max_bound_violation=max(max_viol, 0.0),
        avoided=windows,
        problems=problems,
    )


def _windows(scenario: Scenario, avoided, N: int) -> Windows:
    if avoided is None:
        return always_avoided_windows(scenario.spec, scenario.dt, N)
    unknown = set(avoided) - set(scenario.regions)
    if unknown:
        raise ValueError(f"avoided regions {sorted(unknown)} are not regions of the scenario")
    if isinstance(avoided, Mapping):
        return {k: [(int(a), int(b)) for a, b in v] for k, v in avoided.items()}
    return {k: [(0, N)] for k in avoided}


def _arc_polylines(X: np.ndarray, U: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact points (N, ARC_PIECES + 1, 2) of each step's arc (from the sampled state under the
    held inputs) and the bound d (N,) on the distance of the path from their polyline."""
    plant = UnicyclePlant()
    N = U.shape[0]
    fractions = np.linspace(0.0, 1.0, ARC_PIECES + 1)
    pts = np.empty((N, ARC_PIECES + 1, 2))
    for s in range(N):
        pts[s, 0] = X[s, :2]
        for i, f in enumerate(fractions[1:], start=1):
            pts[s, i] = plant.step(X[s], U[s], f * dt)[:2]
    dev = np.abs(U[:, 0] * U[:, 1]) * (dt / ARC_PIECES) ** 2 / 8.0
    return pts, dev


def _arcs_outside(workspace, X: np.ndarray, U: np.ndarray, dt: float, pts: np.ndarray,
                  dev: np.ndarray) -> list[int]:
    """Steps whose arc is not proven inside the convex ``workspace`` (module docstring)."""
    out = []
    boundary = workspace.exterior
    for s in range(U.shape[0]):
        w = U[s, 1] * dt
        if abs(w) > 1e-12 and abs(w) < np.pi:
            ahead = U[s, 0] * dt * np.tan(w / 2.0) / w
            apex = X[s, :2] + ahead * np.array([np.cos(X[s, 2]), np.sin(X[s, 2])])
            tri = shapely.points(np.array([X[s, :2], pts[s, -1], apex]))
            if np.all(shapely.covers(workspace, tri)):
                continue
        line = shapely.linestrings(pts[s])
        if not (shapely.covers(workspace, line) and (dev[s] == 0 or shapely.distance(boundary, line) >= dev[s])):
            out.append(s)
    return out


def _arc_residuals(X: np.ndarray, U: np.ndarray, dt: float) -> np.ndarray:
    """Per step, the larger of ||x(s+1) - f(x(s), u(s))||_inf (f the exact arc) and the
    distance of x(s+1) from the state integrated from x(0) under all inputs up to s."""
    plant = UnicyclePlant()
    N = U.shape[0]
    out = np.zeros(N)
    x = X[0].copy()
    for s in range(N):
        x = plant.step(x, U[s], dt)
        out[s] = max(float(np.max(np.abs(X[s + 1] - plant.step(X[s], U[s], dt)))),
                     float(np.max(np.abs(X[s + 1] - x))))
    return out


def _dynamics_residuals(model, X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """||x(s+1) - f_k(x(s), u(s))||_inf per step, minimised over the admissible modes k."""
    N = U.shape[0]
    if N == 0:
        return np.zeros(0)
    best = np.full(N, np.inf)
    if model.mode_state is None:
        admissible = np.ones((N, 1), dtype=bool)
    else:
        v = X[:-1, model.mode_state]
        admissible = ((model.mode_lower[None, :] - MODE_TOL <= v[:, None])
                      & (v[:, None] <= model.mode_upper[None, :] + MODE_TOL))
        # outside every interval: the model's own choice (clamped to the first / last mode)
        for s in np.flatnonzero(~admissible.any(axis=1)):
            admissible[s, model.mode_of(X[s])] = True
    for k, mode in enumerate(model.modes):
        rows = admissible[:, k]
        if not rows.any():
            continue
        pred = X[:-1][rows] @ mode.A.T + U[rows] @ mode.B.T + mode.c[None, :]
        best[rows] = np.minimum(best[rows], np.max(np.abs(X[1:][rows] - pred), axis=1))
    return best
