"""Closed-loop simulation: receding-horizon planner + tracking controller + plant, one process.

``run_closed_loop(scenario, settings)``:

1. **Initial plan.** A full-horizon plan of the scenario, encoded with the closed-loop
   margins (``EncoderOptions(inset=margin, clearance=margin)``, default 0.1 m: "inside" a
   region is planned 0.1 m deep, "outside" 0.1 m clear), solved within ``time_limit`` and
   checked by :func:`mission_server.planning.verification.check_plan`. For the car and the
   exact unicycle the solve starts from :func:`mission_server.planning.planner.first_hint`
   (the car's guide; the unicycle's route driven with turns on the spot, then a tube of
   headings about it), computed first within a share of the time limit. It is the first reference of
   the :class:`~mission_server.planning.receding.RecedingHorizonPlanner` (whose window problems use the
   same margins) and its objective is the ``reference_cost``.
2. **Loop** k = 0 .. N-1, with x(k) the plant's state at sample k:

   * every ``replan_every`` samples: ``planner.make_step(k, x(k), positions 0..k-1)``;
   * u(k) = :class:`~mission_server.simulation.tracking.TrackingController` on the planner's current plan
     (u_p(k) + K (x_p(k) - x(k)), clipped to the input bounds);
   * x(k+1) = plant(x(k), u(k)) + w(k). Plant ``linear``: the scenario's discrete model
     (``model.step``); ``nonlinear``: the full model of :mod:`vehicles.plants` (the
     Newton-Euler quadrotor integrated by RK4 in substeps of at most 10 ms, the exact
     unicycle, the exact point mass), with u held over the step.
   * Disturbance w(k): Gaussian, standard deviation ``disturbance`` metres on each planar
     position state (x, y), independent per step; with the nonlinear plant also ``disturbance``
     m/s on each planar velocity state (vx, vy) where the model has them (the car has none).
     Seeded by ``seed``.
3. **Moving obstacles that depart from their prediction.** With ``obstacle_drift`` = d
   (m/s) every moving region of velocity v truly moves with v + d n, n = v / |v| turned
   90 degrees counter-clockwise (to the left of its motion; d < 0: to the right), from t = 0.
   The planner is told the true velocity (``planner.update_predictions``) at its first
   replanning tick at or after step ``drift_reveal_step`` (default 1: as soon as the obstacle
   has moved); before that it plans with the scenario's prediction.
4. **Verdict.** The flown positions at the sample times are checked by the MTL monitor
   against the scenario's spec with the TRUE regions (``satisfied``), with the robustness
   margin rho(0) (metres; > 0 satisfied, < 0 violated). Also reported: whether every flown
   position lies in the workspace, the flown cost sum_k w . |u(k)| of the inputs actually
   applied, and the replan latencies (build + solve of every tick: p50 / p95 / max).

Not checked on the flown trajectory: the segments between samples (the plans avoid the
obstacles between samples, the disturbed flight is only checked at the samples, as FORMAT.md's
semantics is).

The command ``python -m mission_server simulate`` (:mod:`mission_server.commands.simulate`)
flies it from the command line.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from encoders.encoding.encoder import encode
from encoders.encoding.problem import EncoderOptions
from encoders.mtl import holds, robustness
from encoders.regions import Region, labels, margins
from encoders.solvers.backends import BACKENDS
from mission_server.planning.json_numbers import json_number, json_rows
from mission_server.planning.planner import PlanResult, PlanSettings, first_hint, solve_encoding
from mission_server.planning.receding import IMPROVEMENTS, RecedingHorizonPlanner, RecedingSettings, ReplanRecord
from mission_server.planning.verification import always_avoided_windows
from mission_server.simulation.tracking import TrackingController
from vehicles.plants import plant_for

__all__ = [
    "PLANTS",
    "SimulateSettings",
    "SimulateSettingsError",
    "SimulationResult",
    "InitialPlanError",
    "initial_plan",
    "true_regions",
    "run_closed_loop",
]

PLANTS = ("linear", "nonlinear")


class SimulateSettingsError(ValueError):
    """A simulation setting is out of range (the message says which and why)."""


class InitialPlanError(RuntimeError):
    """No verified initial full-horizon plan; ``plan`` holds the planner's result."""

    def __init__(self, message: str, plan: PlanResult) -> None:
        super().__init__(message)
        self.plan = plan


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _is_count(v: Any, minimum: int) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= minimum


@dataclass
class SimulateSettings:
    """Settings of :func:`run_closed_loop` (see the module docstring).

    ``window`` and ``replan_every`` in steps; ``disturbance`` metres (and m/s, nonlinear);
    ``obstacle_drift`` m/s; ``time_limit`` seconds for the initial full plan; ``deadline``
    seconds per window replan (None: 0.8 dt); ``full_replan_deadline`` seconds for a replan of
    the whole remaining horizon (when the window cannot rejoin its reference); ``margin``
    metres (the encoder's inset and clearance, initial plan and replans); ``nominal_within``
    metres: a window starts from the plan's own state while the vehicle is that close to its
    plan (:class:`~mission_server.planning.receding.RecedingSettings`; the mission manager
    uses its margin), None: always from the measured state. ``improvement``: where each
    window's MILP runs, "background" (after the tick; the tick flies its warm point) or
    "inline" (inside the tick), as RecedingSettings.improvement.
    """

    window: int = 20
    replan_every: int = 1
    plant: str = "linear"
    disturbance: float = 0.0
    obstacle_drift: float = 0.0
    drift_reveal_step: int = 1
    seed: int = 0
    backend: str = "scip"
    time_limit: float = 60.0
    deadline: float | None = None
    full_replan_deadline: float = 10.0
    margin: float = 0.1
    gap: float = 0.02
    threads: int = 1
    nominal_within: float | None = None
    improvement: str = "background"

    def __post_init__(self) -> None:
        self.backend = str(self.backend).lower()
        problems = []
        if not _is_count(self.window, 1):
            problems.append(f"window must be a whole number of steps >= 1, got {self.window!r}")
        if not _is_count(self.replan_every, 1):
            problems.append(f"replan_every must be a whole number of steps >= 1, got {self.replan_every!r}")
        if self.plant not in PLANTS:
            problems.append(f"plant must be one of {', '.join(PLANTS)}, got {self.plant!r}")
        if not (_is_number(self.disturbance) and self.disturbance >= 0):
            problems.append(f"disturbance must be a standard deviation >= 0 (metres), got {self.disturbance!r}")
        if not _is_number(self.obstacle_drift):
            problems.append(f"obstacle_drift must be a finite speed (m/s), got {self.obstacle_drift!r}")
        if not _is_count(self.drift_reveal_step, 0):
            problems.append(f"drift_reveal_step must be a step >= 0, got {self.drift_reveal_step!r}")
        if not _is_count(self.seed, 0):
            problems.append(f"seed must be a whole number >= 0, got {self.seed!r}")
        if self.backend not in BACKENDS:
            problems.append(f"unknown backend {self.backend!r}; choose one of {', '.join(BACKENDS)}")
        if not (_is_number(self.time_limit) and self.time_limit > 0):
            problems.append(f"time_limit must be a positive number of seconds, got {self.time_limit!r}")
        if self.deadline is not None and not (_is_number(self.deadline) and self.deadline > 0):
            problems.append(f"deadline must be a positive number of seconds, got {self.deadline!r}")
        if not (_is_number(self.full_replan_deadline) and self.full_replan_deadline > 0):
            problems.append(f"full_replan_deadline must be a positive number of seconds, "
                            f"got {self.full_replan_deadline!r}")
        if not (_is_number(self.margin) and self.margin >= 0):
            problems.append(f"margin must be >= 0 metres, got {self.margin!r}")
        if not (_is_number(self.gap) and 0 <= self.gap < 1):
            problems.append(f"gap must be a relative gap in [0, 1), got {self.gap!r}")
        if self.nominal_within is not None and not (_is_number(self.nominal_within) and self.nominal_within >= 0):
            problems.append(f"nominal_within must be >= 0 metres (or None), got {self.nominal_within!r}")
        if not _is_count(self.threads, 1):
            problems.append(f"threads must be a whole number >= 1, got {self.threads!r}")
        if self.improvement not in IMPROVEMENTS:
            problems.append(f"improvement must be one of {', '.join(IMPROVEMENTS)}, got {self.improvement!r}")
        if problems:
            raise SimulateSettingsError("; ".join(problems))

    @property
    def encoder_options(self) -> EncoderOptions:
        return EncoderOptions(inset=self.margin, clearance=self.margin)


@dataclass
class SimulationResult:
    """The outcome of :func:`run_closed_loop`; ``to_json()`` is the run file."""

    scenario: str
    settings: SimulateSettings
    dt: float
    times: np.ndarray  # (N+1,)
    positions: np.ndarray  # (N+1, 2) flown
    states: np.ndarray  # (N+1, n) flown
    inputs: np.ndarray  # (N, m) applied
    replans: list[ReplanRecord]
    latency: dict[str, float]
    improvement: dict[str, float]  # receding.improvement_stats of the replans
    satisfied: bool
    robustness: float
    inside_workspace: bool
    flown_cost: float
    reference_cost: float | None
    reference_positions: np.ndarray  # the initial plan's positions
    regions: dict[str, Region]  # the true regions the verdict was made with
    initial_plan_status: str = ""
    initial_plan_time: float = 0.0
    prediction_update_step: int | None = None
    wall_time: float = 0.0
    controller_unstabilizable_modes: list[int] = field(default_factory=list)

    @property
    def accepted_replans(self) -> int:
        return sum(1 for r in self.replans if r.accepted)

    def count(self, kind: str) -> int:
        """Ticks of ``kind``: ``window`` / ``full`` (accepted plans of that kind), ``still_valid``
        (on the plan, no cheaper one), ``fallback`` (no new plan: the last one is flown on),
        ``full_attempts`` (ticks whose window failed, so the whole remainder was replanned)."""
        if kind == "still_valid":
            return sum(1 for r in self.replans if r.plan_still_valid)
        if kind == "fallback":
            return sum(1 for r in self.replans if not r.accepted and not r.plan_still_valid)
        if kind == "full_attempts":
            return sum(1 for r in self.replans if r.message.startswith("window:"))
        return sum(1 for r in self.replans if r.accepted and r.kind == kind)

    def to_json(self) -> dict[str, Any]:
        s = dataclasses.asdict(self.settings)
        return {
            "scenario": self.scenario,
            "dt": self.dt,
            "times": json_rows(self.times),
            "positions": json_rows(self.positions),
            "states": json_rows(self.states),
            "inputs": json_rows(self.inputs),
            "replans": [r.to_json() for r in self.replans],
            "latency": {k: float(v) for k, v in self.latency.items()},
            "window_milp_after_tick": {k: float(v) for k, v in self.improvement.items()},
            "satisfied": bool(self.satisfied),
            "robustness": json_number(self.robustness),
            "inside_workspace": bool(self.inside_workspace),
            "flown_cost": float(self.flown_cost),
            "reference_cost": json_number(self.reference_cost),
            "reference_positions": json_rows(self.reference_positions),
            "initial_plan": {"status": self.initial_plan_status, "solve_time_s": self.initial_plan_time},
            "prediction_update_step": self.prediction_update_step,
            "replan_counts": {
                "ticks": len(self.replans),
                "accepted": self.accepted_replans,
                "window": self.count("window"),
                "full": self.count("full"),
                "still_valid": self.count("still_valid"),
                "fallback": self.count("fallback"),
                "full_attempts": self.count("full_attempts"),
            },
            "true_velocities": {n: r.velocity.tolist() for n, r in self.regions.items() if r.is_moving},
            "wall_time_s": self.wall_time,
            "settings": s,
        }


# --------------------------------------------------------------------------- pieces


def true_regions(regions: dict[str, Region], drift: float) -> dict[str, Region]:
    """The regions as they truly move: each moving region's velocity v becomes v + drift n,
    n = v / |v| turned 90 degrees counter-clockwise (module docstring); static ones unchanged."""
    out: dict[str, Region] = {}
    for name, r in regions.items():
        if r.is_moving and drift != 0.0:
            v = np.asarray(r.velocity, dtype=float)
            n = np.array([-v[1], v[0]]) / np.linalg.norm(v)
            out[name] = Region(name, r.polygon, v + drift * n)
        else:
            out[name] = r
    return out


def initial_plan(scenario, settings: SimulateSettings, *, stop_at_first: bool = False) -> PlanResult:
    """The full-horizon plan with the closed-loop margins (never raises for a failed plan;
    raises EncodingError for a problem that cannot be encoded). ``stop_at_first``: the first
    verified plan, not the best one within the time limit (a flight check that does not need
    the optimum)."""
    problem = scenario.problem()
    problem.validate()
    # the default encoding proves its optimum through the task bound (planner.DEFAULT_TASK_BOUND)
    enc = encode(problem, dataclasses.replace(settings.encoder_options, task_bound="prove"))
    plan_settings = PlanSettings(backend=settings.backend, time_limit=settings.time_limit,
                                 gap=0.01, threads=max(settings.threads, 1), clearance=settings.margin)
    t0 = time.perf_counter()
    enc, hint = first_hint(enc, settings.backend, settings.time_limit, stop_at_first=stop_at_first)
    spent = time.perf_counter() - t0
    if spent > 1e-3:
        plan_settings = dataclasses.replace(plan_settings, time_limit=max(settings.time_limit - spent, 1.0))
    return solve_encoding(scenario, plan_settings, enc, hint=hint, stop_at_first=stop_at_first)


class _Plant:
    """x(k+1) = plant(x(k), u(k)) + w(k) (module docstring)."""

    def __init__(self, model, kind: str, sigma: float, rng: np.random.Generator) -> None:
        self.model = model
        self.kind = kind
        self.sigma = sigma
        self.rng = rng
        self.nonlinear = plant_for(model) if kind == "nonlinear" else None
        self.pos = list(model.position_index)
        self.vel = [model.state_names.index(n) for n in ("vx", "vy") if n in model.state_names]

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        if self.nonlinear is None:
            nxt = self.model.step(x, u)
        else:
            nxt = np.asarray(self.nonlinear.step(x, u, self.model.dt), dtype=float)
        if self.sigma > 0:
            nxt = nxt.copy()
            nxt[self.pos] += self.rng.normal(0.0, self.sigma, size=2)
            if self.nonlinear is not None and self.vel:
                nxt[self.vel] += self.rng.normal(0.0, self.sigma, size=len(self.vel))
        return nxt


# --------------------------------------------------------------------------- the loop


def run_closed_loop(
    scenario,
    settings: SimulateSettings | None = None,
    *,
    plan: PlanResult | None = None,
    progress: Callable[[int, ReplanRecord], None] | None = None,
) -> SimulationResult:
    """Fly ``scenario`` in closed loop (module docstring).

    ``plan``: a verified full-horizon plan to start from (default: :func:`initial_plan`, made
    with the margins). ``progress(k, record)`` is called after every replanning tick.
    Raises :class:`InitialPlanError` when there is no verified initial plan.
    """
    settings = settings or SimulateSettings()
    t_wall = time.perf_counter()
    model = scenario.vehicle
    N, dt = scenario.horizon, scenario.dt
    if plan is None:
        plan = initial_plan(scenario, settings)
    if not plan.has_plan:
        raise InitialPlanError(f"no initial plan: {plan.status}", plan)
    if not plan.verified:
        raise InitialPlanError("the initial plan failed its verification: "
                               + "; ".join(plan.verification.problems), plan)
    if plan.states.shape[0] != N + 1:
        raise InitialPlanError(f"the initial plan has {plan.states.shape[0] - 1} steps, the scenario {N}", plan)

    planner = RecedingHorizonPlanner(
        scenario,
        RecedingSettings(window=settings.window, replan_every=settings.replan_every,
                         backend=settings.backend, deadline=settings.deadline,
                         full_replan_deadline=settings.full_replan_deadline, gap=settings.gap,
                         threads=settings.threads, encoding=settings.encoder_options,
                         nominal_within=settings.nominal_within, improvement=settings.improvement),
        plan.states, plan.inputs,
    )
    controller = TrackingController(model, position_tolerance=max(settings.margin, 0.05))
    truth = true_regions(scenario.regions, settings.obstacle_drift)
    changed = {n: r for n, r in truth.items() if r is not scenario.regions[n]}
    plant = _Plant(model, settings.plant, settings.disturbance, np.random.default_rng(settings.seed))

    ix, iy = model.position_index
    X = np.zeros((N + 1, model.n_states))
    U = np.zeros((N, model.n_inputs))
    X[0] = np.asarray(scenario.initial_state, dtype=float)
    update_step: int | None = None
    for k in range(N):
        if k % settings.replan_every == 0:
            if changed and update_step is None and k >= settings.drift_reveal_step:
                planner.update_predictions(changed)
                update_step = k
            rec = planner.make_step(k, X[k], X[:k][:, [ix, iy]])
            if progress is not None:
                progress(k, rec)
        U[k] = controller.control(X[k], planner.plan_states[k], planner.plan_inputs[k])
        X[k + 1] = plant.step(X[k], U[k])
    planner.close()

    P = X[:, [ix, iy]]
    ok = bool(holds(scenario.spec, labels(truth, P, dt), dt))
    rho = float(robustness(scenario.spec, margins(truth, P, dt), dt)[0])
    inside = bool(np.all(scenario.workspace.contains(P, 0.0))) if scenario.workspace is not None else True
    w = np.broadcast_to(np.asarray(scenario.cost_weights, dtype=float), (model.n_inputs,))
    return SimulationResult(
        scenario=scenario.name,
        settings=settings,
        dt=dt,
        times=np.arange(N + 1) * dt,
        positions=P,
        states=X,
        inputs=U,
        replans=list(planner.records),
        latency=planner.latency_stats(),
        improvement=planner.improvement_stats(),
        satisfied=ok,
        robustness=rho,
        inside_workspace=inside,
        flown_cost=float(np.sum(np.abs(U) @ w)),
        reference_cost=plan.objective,
        reference_positions=np.asarray(plan.positions, dtype=float),
        regions=truth,
        initial_plan_status=plan.status,
        initial_plan_time=float(plan.solve_time),
        prediction_update_step=update_step,
        wall_time=time.perf_counter() - t_wall,
        controller_unstabilizable_modes=list(controller.unstabilizable),
    )


def plot_result(scenario, result: SimulationResult, path: str):
    """The flown trajectory on the paper-like figure, with the TRUE obstacles."""
    from mission_server.planning.plotting import headings_of, plot_plan  # noqa: PLC0415 - matplotlib, only when a figure is drawn

    shown = dataclasses.replace(scenario, regions=result.regions)
    headings = headings_of(scenario.vehicle, result.states)
    s = result.settings
    verdict = "satisfied" if result.satisfied else "VIOLATED"
    title = (f"{scenario.name}: closed loop, window {s.window}, {s.plant} plant, disturbance "
             f"{s.disturbance:g} m, drift {s.obstacle_drift:g} m/s: {verdict}, "
             f"rho = {result.robustness:.3g} m, J = {result.flown_cost:.4g}")
    obstacles = list(always_avoided_windows(scenario.spec, scenario.dt, scenario.horizon)) or None
    return plot_plan(shown, result.positions, result.times, path, title=title, headings=headings,
                     obstacles=obstacles)
