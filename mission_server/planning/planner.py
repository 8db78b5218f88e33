"""Full-horizon planning: scenario -> MILP -> solver -> trajectory -> independent check.

``plan_scenario(scenario, settings)`` builds the :class:`~encoders.encoding.problem.PlanningProblem`
of the scenario (horizon ``settings.horizon`` or the scenario's), encodes it
(:func:`encoders.encoding.encoder.encode`), solves it with the chosen backend, decodes the trajectory
and checks it with :func:`mission_server.planning.verification.check_plan`, which does not use the
encoder. ``PlanResult.verified`` is that check's verdict; a plan that fails it is still
returned (and written) with ``verified = False``: it is a bug to report, never to hide.

``search_horizon`` / ``find_horizon`` look for the smallest horizon N with a plan, by
feasibility solves (the solver stops at its first incumbent):

1. a sound static lower bound L (:func:`horizon_lower_bound`);
2. doubling N = L, 2L, 4L, ... until a probe finds a plan (hi);
3. bisection between the largest N known without a plan (lo) and hi.

A probe that ends without a plan and without a proof (time limit) is *unknown*: the search
treats it like "no plan" for the bisection, but it says so (``HorizonSearch.proven`` is False
and the probes list the unknown ones), since a plan may exist there. Bisection assumes that
feasibility is monotone in N, which holds whenever the vehicle can wait (all models here can
stop) and the spec has no obligation tied to the end of the horizon; the search reports the
probes so that the claim can be checked.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from encoders.bounds.decomposition import encode_with_task_bound
from encoders.encoding.encoder import Encoding
from encoders.encoding.problem import ENCODINGS, TASK_BOUND_MODES, EncoderOptions
from encoders.mtl.syntax import (
    Always,
    And,
    Atom,
    Const,
    Eventually,
    Formula,
    Next,
    Or,
    Until,
)
from encoders.solvers.backends import BACKENDS, Progress, SolveResult, SolveSettings, get_backend, relative_gap
from mission_server.planning.arc_start import arc_first_hint, arc_tube_start
from mission_server.planning.json_numbers import json_number, json_rows
from mission_server.planning.strategies import guide_budget, guided_first_hint, needs_guide, solve
from mission_server.planning.verification import VerificationReport, always_avoided_windows, check_plan

__all__ = [
    "PlanSettings",
    "PlanSettingsError",
    "PlanResult",
    "plan_scenario",
    "encode_scenario",
    "solve_encoding",
    "find_horizon",
    "search_horizon",
    "horizon_lower_bound",
    "HorizonProbe",
    "HorizonSearch",
]


#: The task-structure bound each encoding uses unless told otherwise: the default encoding
#: proves optimality through :func:`encoders.bounds.decomposition.solve_with_task_bound`
#: (the ws1 quadrotor cases are proven in seconds); the paper's encoding stays the plain
#: reference.
DEFAULT_TASK_BOUND = {"default": "prove", "paper": "off"}


class PlanSettingsError(ValueError):
    """A setting of the planner is out of range (the message says which and why)."""


@dataclass
class PlanSettings:
    """How to plan. ``time_limit`` seconds per solve; ``gap`` relative optimality gap at which
    the solver stops (reported optimal); ``horizon`` overrides the scenario's N; ``clearance``
    metres beyond a face that count as outside a region; ``quiet`` asks callers not to print
    progress (the planner itself never prints). ``task_bound`` (:mod:`encoders.bounds.search`): None
    = the encoding's default (:data:`DEFAULT_TASK_BOUND`: ``prove`` for the default encoding,
    ``off`` for the paper's reference), ``off``, ``cut`` or ``prove``."""

    backend: str = "scip"
    encoding: str = "default"
    time_limit: float = 300.0
    gap: float = 0.01
    threads: int = 2
    horizon: int | None = None
    clearance: float = 1e-3
    quiet: bool = False
    task_bound: str | None = None

    def __post_init__(self) -> None:
        if self.task_bound is None:
            self.task_bound = DEFAULT_TASK_BOUND.get(self.encoding, "off")
        if self.task_bound not in TASK_BOUND_MODES:
            raise PlanSettingsError(f"unknown task_bound {self.task_bound!r}; choose one of "
                                    f"{', '.join(TASK_BOUND_MODES)}")
        self.backend = str(self.backend).lower()
        if self.backend not in BACKENDS:
            raise PlanSettingsError(f"unknown backend {self.backend!r}; choose one of {', '.join(BACKENDS)}")
        if self.encoding not in ENCODINGS:
            raise PlanSettingsError(f"unknown encoding {self.encoding!r}; choose one of {', '.join(ENCODINGS)}")
        if not (isinstance(self.time_limit, (int, float)) and self.time_limit > 0 and math.isfinite(self.time_limit)):
            raise PlanSettingsError(f"time limit must be a positive number of seconds, got {self.time_limit!r}")
        if not (isinstance(self.gap, (int, float)) and 0 <= self.gap < 1):
            raise PlanSettingsError(f"gap must be a relative gap in [0, 1), got {self.gap!r}")
        if isinstance(self.threads, bool) or not isinstance(self.threads, int) or self.threads < 1:
            raise PlanSettingsError(f"threads must be a positive integer, got {self.threads!r}")
        if self.horizon is not None and (isinstance(self.horizon, bool) or not isinstance(self.horizon, int)
                                         or self.horizon < 1):
            raise PlanSettingsError(f"horizon must be a positive integer number of steps, got {self.horizon!r}")
        if not (isinstance(self.clearance, (int, float)) and self.clearance >= 0):
            raise PlanSettingsError(f"clearance must be >= 0 metres, got {self.clearance!r}")


@dataclass
class PlanResult:
    """The outcome of :func:`plan_scenario`; ``to_json()`` is the plan file (FORMAT.md)."""

    scenario: str
    status: str
    verified: bool
    objective: float | None
    bound: float | None
    gap: float | None
    backend: str
    encoding: str
    solve_time: float
    build_time: float
    time_to_first: float | None
    time_limit: float
    dt: float
    horizon: int
    model: dict[str, int]
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    times: np.ndarray | None = None
    positions: np.ndarray | None = None
    states: np.ndarray | None = None
    inputs: np.ndarray | None = None
    infeasible_reasons: list[str] = field(default_factory=list)
    verification: VerificationReport | None = None
    obstacles: list[str] = field(default_factory=list)
    message: str = ""
    x: np.ndarray | None = field(default=None, repr=False)  # the solver's full solution vector
    #: the MILP searched only a subset of the model's motions (the unicycle's arc lattice): its
    #: bound and gap, valid for that subset only (FORMAT.md); ``bound`` is then one valid for the model
    subset_bound: float | None = None
    subset_gap: float | None = None
    subset_only: bool = False

    @property
    def has_plan(self) -> bool:
        return self.states is not None

    def to_json(self) -> dict[str, Any]:
        """The plan file: FORMAT.md's keys first, then extras."""
        out: dict[str, Any] = {
            "scenario": self.scenario,
            "status": self.status,
            "verified": bool(self.verified),
            "objective": json_number(self.objective),
            "gap": json_number(self.gap),
            "backend": self.backend,
            "solve_time_s": round(float(self.solve_time), 6),
            "dt": self.dt,
        }
        if self.has_plan:
            out["times"] = json_rows(self.times)
            out["positions"] = json_rows(self.positions)
            out["states"] = json_rows(self.states)
            out["inputs"] = json_rows(self.inputs)
        out["model"] = dict(self.model)
        out.update({
            "encoding": self.encoding,
            "horizon": self.horizon,
            "bound": json_number(self.bound),
            "build_time_s": round(float(self.build_time), 6),
            "time_to_first_s": json_number(self.time_to_first),
            "time_limit_s": self.time_limit,
            "state_names": list(self.state_names),
            "input_names": list(self.input_names),
            "obstacles": list(self.obstacles),
        })
        if self.subset_only:
            out["subset_bound"] = json_number(self.subset_bound)
            out["subset_gap"] = json_number(self.subset_gap)
        if self.verification is not None:
            out["verification"] = self.verification.to_json()
        if self.infeasible_reasons:
            out["infeasible_reason"] = "; ".join(self.infeasible_reasons)
        if self.message:
            out["solver_message"] = self.message
        return out


# --------------------------------------------------------------------------- planning


def encode_scenario(scenario, settings: PlanSettings, horizon: int | None = None) -> Encoding:
    """The MILP of ``scenario`` at ``horizon`` (default: settings.horizon, then the scenario's).

    Raises EncodingError when the problem cannot be encoded."""
    n = horizon or settings.horizon or scenario.horizon
    problem = scenario.problem(n)
    problem.validate()
    return encode_with_task_bound(problem, EncoderOptions(encoding=settings.encoding, clearance=settings.clearance,
                                                          task_bound=settings.task_bound))


class _Throttle:
    """Forwards a progress report when it brings news: a new incumbent, or at most one report
    every ``every`` seconds. Cheap enough for SCIP's many callbacks (the solver's thread)."""

    def __init__(self, callback: Callable[[Progress], None], every: float) -> None:
        self.callback = callback
        self.every = every
        self.last_time = -math.inf
        self.last_incumbent: float | None = None
        self.lock = threading.Lock()

    def __call__(self, p: Progress) -> None:
        with self.lock:
            new_inc = p.incumbent is not None and p.incumbent != self.last_incumbent
            if not new_inc and p.elapsed - self.last_time < self.every:
                return
            self.last_time = p.elapsed
            self.last_incumbent = p.incumbent
        try:
            self.callback(p)
        except Exception:  # a printing error must not kill the solve
            pass


def plan_scenario(
    scenario,
    settings: PlanSettings | None = None,
    progress: Callable[[Progress], None] | None = None,
    *,
    on_built: Callable[[Encoding], None] | None = None,
    hint: np.ndarray | None = None,
    stop_at_first: bool = False,
    progress_every: float = 1.0,
) -> PlanResult:
    """Plan ``scenario`` (see the module docstring); never raises for a failed plan.

    ``progress`` receives solver reports (throttled: a new incumbent, else at most one per
    ``progress_every`` seconds), from the solver's thread. ``on_built(encoding)`` is called once
    the MILP is built, before the solve. ``hint``: a solution vector of the same MILP (NaN =
    free). ``stop_at_first``: a feasibility solve that stops at the first plan.
    Raises EncodingError (bad problem) and BackendError (solver crashed).
    """
    settings = settings or PlanSettings()
    enc = encode_scenario(scenario, settings)
    if on_built is not None:
        on_built(enc)
    if hint is None:
        t0 = time.perf_counter()
        enc, hint = first_hint(enc, settings.backend, settings.time_limit, stop_at_first=stop_at_first)
        spent = time.perf_counter() - t0
        if spent > 1e-3:
            settings = dataclasses.replace(settings, time_limit=max(settings.time_limit - spent, 1.0))
    return solve_encoding(scenario, settings, enc, progress, hint=hint, stop_at_first=stop_at_first,
                          progress_every=progress_every)


def first_hint(enc: Encoding, backend: str, time_limit: float, *, stop_at_first: bool = False
               ) -> tuple[Encoding, np.ndarray | None]:
    """(the encoding to solve, a first solution hint for it or None) for models whose MILP
    rarely finds a first plan alone, within a share of ``time_limit``
    (:func:`mission_server.planning.strategies.guide_budget`): the car's guide
    (:func:`mission_server.planning.strategies.guided_first_hint`); the exact unicycle's route
    driven with turns on the spot, whose tube of headings is then the encoding
    (:func:`mission_server.planning.arc_start.arc_tube_start`), else its leg-by-leg lattice
    plan (:func:`mission_server.planning.arc_start.arc_first_hint`; not for ``stop_at_first``)."""
    if needs_guide(enc):  # the car (mission_server.planning.strategies)
        return enc, guided_first_hint(enc, backend, guide_budget(time_limit))
    if enc.lattice is not None:  # the exact unicycle
        start = arc_tube_start(enc, guide_budget(time_limit))
        if start is not None:  # the route driven with turns on the spot, improved over a tube about it
            return start
        if not stop_at_first:
            return enc, arc_first_hint(enc, backend, guide_budget(time_limit))
    return enc, None


def solve_encoding(
    scenario,
    settings: PlanSettings,
    enc: Encoding,
    progress: Callable[[Progress], None] | None = None,
    *,
    hint: np.ndarray | None = None,
    stop_at_first: bool = False,
    progress_every: float = 1.0,
    near: np.ndarray | None = None,
    bound: float | None = None,
) -> PlanResult:
    """Solve an encoding of ``scenario`` (from :func:`encode_scenario`), decode and verify;
    the arguments are those of :func:`plan_scenario`. The solve strategy is chosen by
    :func:`mission_server.planning.strategies.choose_strategy`. ``near``: the states (N+1, n) of a
    plan to start from (its obstacle sides first, then the full MILP), with ``bound`` a valid
    lower bound on the cost when known."""
    backend = get_backend(settings.backend)
    solve_settings = SolveSettings(
        time_limit=settings.time_limit,
        relative_gap=settings.gap,
        threads=settings.threads,
        hint=hint,
        progress=_Throttle(progress, progress_every) if progress is not None else None,
        stop_at_first=stop_at_first,
    )
    res, _ = solve(enc, backend, solve_settings, near=near, bound=bound)
    return plan_result(scenario, settings, enc, res, enc.problem.horizon)


def plan_result(scenario, settings: PlanSettings, enc: Encoding, res: SolveResult, horizon: int) -> PlanResult:
    model = scenario.vehicle
    windows = always_avoided_windows(scenario.spec, scenario.dt, horizon)
    out = PlanResult(
        scenario=scenario.name,
        status=res.status,
        verified=False,
        objective=res.objective if res.has_solution else None,
        bound=res.bound,
        gap=res.gap if res.has_solution else None,
        backend=settings.backend,
        encoding=settings.encoding,
        solve_time=res.solve_time,
        build_time=enc.build_time,
        time_to_first=res.time_to_first if res.has_solution else None,
        time_limit=settings.time_limit,
        dt=scenario.dt,
        horizon=horizon,
        model=enc.model.summary(),
        state_names=tuple(model.state_names),
        input_names=tuple(model.input_names),
        infeasible_reasons=list(enc.infeasible_reasons),
        obstacles=list(windows),
        message=res.message,
    )
    if res.has_solution:
        traj = enc.decode(res.x)
        if traj.states.shape[0] != horizon + 1:  # the full-horizon planner plans every sample
            raise RuntimeError(f"decoded {traj.states.shape[0]} samples, expected {horizon + 1}")
        out.states = np.asarray(traj.states, dtype=float)
        out.inputs = np.asarray(traj.inputs, dtype=float)
        out.positions = np.asarray(traj.positions, dtype=float)
        out.times = np.asarray(traj.times, dtype=float)
        out.verification = check_plan(scenario, out.states, out.inputs, avoided=windows)
        out.verified = out.verification.ok
        out.x = np.asarray(res.x)
        # the plan's cost is that of its inputs, sum_t w . |u(t)|: the MILP's objective sum w . S
        # with S >= |u| can be a little above it where S is not tight (a CP-SAT plan on its
        # quantum grid: 7.096 for inputs costing 7.088), and the gap follows the plan
        cost = float(np.sum(np.abs(out.inputs) @ enc.problem.weights))
        if cost < out.objective:
            out.objective = cost
            out.gap = relative_gap(cost, out.bound)
    if enc.bound_is_subset:  # the solver's bound holds for the lattice only; bound: the model's
        out.subset_only = True
        out.subset_bound, out.subset_gap = out.bound, out.gap
        out.bound = enc.model_bound
        out.gap = relative_gap(out.objective, out.bound) if out.objective is not None else None
        if out.status == "optimal" and not (out.gap is not None and out.gap <= settings.gap):
            out.status = "feasible"
        elif out.status == "infeasible" and not enc.infeasible_reasons:
            out.status = "unknown"  # no lattice plan, which does not prove that no unicycle plan exists
    return out


# --------------------------------------------------------------------------- horizon search


def _min_steps(f: Formula, dt: float) -> int:
    """A lower bound on the horizon N needed for ``f`` to hold at t = 0, from its intervals
    alone (no geometry). Sound by induction on FORMAT.md's semantics: ``F[a,b] p`` needs a
    sample t+a <= N where p holds, ``G[a,b] p`` (b finite) needs t+b <= N and p at t+b,
    ``X p`` needs t+1 <= N, ``p U[a,b] q`` needs q at some s >= t+a; ``&`` needs every
    conjunct, ``|`` some disjunct; everything else (negations, implications, R, unbounded G,
    which hold vacuously on short horizons) gets 0."""
    if isinstance(f, (Atom, Const)):
        return 0
    if isinstance(f, And):
        return max(_min_steps(g, dt) for g in f.args)
    if isinstance(f, Or):
        return min(_min_steps(g, dt) for g in f.args)
    if isinstance(f, Eventually):
        a, _ = f.interval.steps(dt)
        return a + _min_steps(f.arg, dt)
    if isinstance(f, Always):
        a, b = f.interval.steps(dt)
        return 0 if b is None else b + _min_steps(f.arg, dt)
    if isinstance(f, Next):
        return 1 + _min_steps(f.arg, dt)
    if isinstance(f, Until):
        a, _ = f.interval.steps(dt)
        return a + _min_steps(f.right, dt)
    return 0


def _dwell(f: Formula, dt: float) -> tuple[str, int] | None:
    """(region, samples) when ``f`` is ``F[a,b] G[lo,hi] NAME`` (hi finite): the vehicle must
    be inside NAME on hi - lo + 1 consecutive samples."""
    if isinstance(f, Eventually) and isinstance(f.arg, Always) and isinstance(f.arg.arg, Atom):
        lo, hi = f.arg.interval.steps(dt)
        if hi is not None:
            return f.arg.arg.name, hi - lo + 1
    return None


def horizon_lower_bound(scenario) -> int:
    """A sound lower bound on the smallest horizon with a plan (at least 1).

    The larger of (i) the interval bound of :func:`_min_steps` and (ii) when every top-level
    dwell task ``F G[lo,hi] R_i`` names a static region and these regions are pairwise disjoint
    (not even touching), the samples they need in total: sum_i (hi_i - lo_i + 1) <= N + 1,
    since a sample lies in at most one of them.
    """
    dt = scenario.dt
    bound = _min_steps(scenario.spec, dt)
    conjuncts = scenario.spec.args if isinstance(scenario.spec, And) else (scenario.spec,)
    need: dict[str, int] = {}
    for c in conjuncts:
        d = _dwell(c, dt)
        if d is not None:
            need[d[0]] = max(need.get(d[0], 0), d[1])
    if len(need) > 1:
        regs = [scenario.regions[n] for n in need]
        static = all(not r.is_moving for r in regs)
        disjoint = all(not regs[i].polygon.intersects(regs[j].polygon)
                       for i in range(len(regs)) for j in range(i + 1, len(regs)))
        if static and disjoint:
            bound = max(bound, sum(need.values()) - 1)
    return max(1, bound)


@dataclass
class HorizonProbe:
    """One feasibility solve of the horizon search: ``outcome`` feasible / infeasible / unknown."""

    horizon: int
    outcome: str
    solve_time: float
    build_time: float
    verified: bool | None = None

    def __str__(self) -> str:
        v = "" if self.verified is None else (", verified" if self.verified else ", FAILED verification")
        return (f"N = {self.horizon:4d}: {self.outcome}{v} "
                f"(build {self.build_time:.2f} s, solve {self.solve_time:.2f} s)")


@dataclass
class HorizonSearch:
    """Result of :func:`search_horizon`. ``horizon``: the smallest N found with a plan (None
    when none); ``proven``: every smaller N probed was proven infeasible (no unknown probe
    below ``horizon``, and ``horizon`` is the lower bound or just above a proven-infeasible N);
    ``plan``: the feasibility plan found at ``horizon``."""

    horizon: int | None
    lower_bound: int
    probes: list[HorizonProbe]
    proven: bool
    plan: PlanResult | None = None
    max_horizon: int = 0

    @property
    def unknown(self) -> list[int]:
        return sorted(p.horizon for p in self.probes if p.outcome == "unknown")


def search_horizon(
    scenario,
    settings: PlanSettings | None = None,
    report: Callable[[HorizonProbe], None] | None = None,
    max_horizon: int | None = None,
) -> HorizonSearch:
    """Smallest horizon with a plan by doubling then bisection (see the module docstring).

    Each probe is a feasibility solve with ``settings.time_limit``; ``report`` is called after
    each. ``max_horizon`` caps the doubling (default max(4 x the scenario's N, 2 x the lower
    bound)). A plan that fails verification counts as no plan (and is reported as such).
    """
    settings = settings or PlanSettings()
    lower = horizon_lower_bound(scenario)
    cap = max_horizon or max(4 * scenario.horizon, 2 * lower)
    cap = max(cap, lower)
    probes: list[HorizonProbe] = []
    plans: dict[int, PlanResult] = {}
    outcome: dict[int, str] = {}

    def probe(n: int) -> str:
        s = dataclasses.replace(settings, horizon=n)
        r = plan_scenario(scenario, s, stop_at_first=True)
        if r.has_plan and r.verified:
            result = "feasible"
            plans[n] = r
        elif r.has_plan:
            result = "unknown"  # a plan that fails its check is a bug; do not build on it
        else:
            result = "infeasible" if r.status == "infeasible" else "unknown"
        p = HorizonProbe(n, result, r.solve_time, r.build_time,
                         verified=r.verified if r.has_plan else None)
        probes.append(p)
        outcome[n] = result
        if report is not None:
            report(p)
        return result

    # doubling
    n = lower
    hi: int | None = None
    lo = lower - 1  # largest N known (or treated as) without a plan
    while True:
        if probe(n) == "feasible":
            hi = n
            break
        lo = n
        if n >= cap:
            break
        n = min(2 * n, cap)
    if hi is None:
        return HorizonSearch(None, lower, probes, proven=False, max_horizon=cap)
    # bisection on (lo, hi]
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if probe(mid) == "feasible":
            hi = mid
        else:
            lo = mid
    proven = hi == lower or outcome.get(hi - 1) == "infeasible"

    return HorizonSearch(hi, lower, probes, proven=proven, plan=plans[hi], max_horizon=cap)


def find_horizon(scenario, settings: PlanSettings | None = None,
                 report: Callable[[HorizonProbe], None] | None = None) -> int | None:
    """The smallest horizon N with a plan found by :func:`search_horizon` (None when none)."""
    return search_horizon(scenario, settings, report).horizon
