"""Receding-horizon planning with mission history (do-mpc style ``make_step``).

The mission is one MTL formula over the whole mission horizon, samples 0..N, evaluated at
t = 0. At tick k the planner knows

* the history: positions flown at samples 0..k-1 (fixed data, not variables),
* the measured state x(k),
* the current predictions of the moving obstacles (regions with their velocity),
* the current plan: a full trajectory to N that was verified when it was made.

It optimises the window k..k+W (W = ``window``) of the PlanningProblem with

* the history as data: what it already satisfied is not asked again (an atom there is a
  constant), and a dwell begun in the past is continued (G[0,d] A requested at a past sample
  only constrains the samples of the window and after);
* deadlines that fall inside the window as constraints, like every other sample;
* a *reference tail*: the samples after the window are the current plan's, and the window
  must end in the current plan's state at k+W. So obligations beyond the window keep a way to
  be met, by the plan that was already verified to meet them.

Guarantee (nominal model, unchanged predictions): the current plan restricted to the window is
a feasible solution of the window problem, so every window problem is feasible (recursive
feasibility), and each accepted plan satisfies the whole specification on history + window +
tail, which the monitor checks before the plan is accepted. What is not guaranteed: with a
disturbance, x(k) differs from the plan and the window may be unable to rejoin the tail in W
steps; with new predictions the tail itself may collide. Then the planner replans the whole
remaining horizon (no tail; longer deadline), and if that also fails it keeps the last
verified plan, which the tracking controller goes on flying. A solve that misses its deadline
also keeps the last verified plan: the vehicle is never without one. So does, off the plan, a
window plan not proven optimal that costs more than :data:`COSTLIER` times the current plan
over the same window (a solve cut short can return one far from any optimum).

Tracking errors (``RecedingSettings.nominal_within``): a measured position within that distance
of the plan's starts the window from the plan's own state, as tube MPC does: the tracking
controller holds the vehicle near its plan, the margins every plan keeps are the tube, and the
plan changes only ahead of the vehicle and only for a better one (the current plan is then a
solution of the window, so only a cheaper plan is taken). Starting every window from the
measured state made the reference churn: each new plan starts where the error put it, the
window optimum moves with it, and after a staged plan around traffic (far from optimal) it
moved 0.3-0.9 m a tick, the tracking error grew to 0.8 m and the flight touched a no-fly zone
in 4 runs out of 5. Farther off, the window starts from the measured state as before.

Warm start (``RecedingSettings.warm_start``): every window is encoded afresh (its structure
depends on k, on x(k) through the reachable boxes, on the history and on the tail, so no
model of another tick fits it), and before the solve the current plan is turned into a
complete feasible point of *this* window's model
(:func:`encoders.solvers.warm_start.complete_point`): the plan's discrete choices, read off at
the plan's own states, with the continuous part re-solved as an LP from x(k). The solver starts
from that incumbent with its root cuts and heuristics off and light presolve (the settings
``warm_*``), which proves the small window's gap by branching much sooner; if it returns
nothing better, the warm point itself is the candidate plan, checked like any other. A warm
point that is not ready by the deadline is dropped, and without one the solve runs as before.

Improvement off the tick (``RecedingSettings.improvement``, default "background"): the tick
itself ends with the warm point. Encoded, completed and checked by the monitor like any other
plan, it is the tick's plan (or, on the plan and no cheaper, the current plan stays); the
window MILP that looks for a better one then runs in a thread of its own, from that point, with
the same settings and deadline, while the vehicle flies. What it finds, checked by the monitor
against the history it was planned with, is the next tick's starting point: that tick takes
its discrete choices, re-solves the continuous part from the new state (the same warm start)
and checks the result again, falling back on the current plan's choices when they do not fit.
A tick therefore costs the encoding, the warm start and the monitor, not the branch and bound
(p95 of the solve alone at W = 20: 95-127 ms on the paper's quadrotor windows); the better
choices arrive one tick later. Without a warm point (off the plan's choices, or none in time)
the MILP runs inside the tick as before, and full replans always do. "inline" keeps the MILP
inside every tick.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from encoders.encoding.arc_lattice import is_arc_model
from encoders.encoding.encoder import encode
from encoders.encoding.problem import EncoderOptions, EncodingError
from encoders.mtl import holds
from encoders.regions import Region, labels
from encoders.solvers.backends import BackendError, SolveResult, SolveSettings, get_backend
from encoders.solvers.warm_start import WarmStart, complete_point

log = logging.getLogger(__name__)

#: off the current plan, a window plan that is not proven optimal and costs more than this
#: many times the current plan over the same window is refused (the current plan is kept)
COSTLIER = 3.0


@dataclass
class RecedingSettings:
    """Settings of the receding-horizon planner."""

    window: int = 20
    replan_every: int = 1
    backend: str = "scip"
    deadline: float | None = None  # seconds per window solve; default 0.8 dt
    full_replan_deadline: float = 10.0
    #: a failed window falls back to a full replan of the rest only when the rest has at most
    #: this many steps: the MILP of a longer rest takes seconds to build (holding the
    #: interpreter, and with it the setpoint stream) and rarely finishes in time; the last
    #: verified plan is flown instead
    full_replan_max_steps: int = 200
    gap: float = 0.02
    threads: int = 1
    encoding: EncoderOptions = field(default_factory=EncoderOptions)
    #: start each window solve from a complete feasible point: the current plan's discrete
    #: choices with its continuous part re-solved from the measured state (see _warm_start)
    warm_start: bool = True
    #: the solver's cutting planes, primal heuristics and presolve when it starts from a warm
    #: point (None: the solver's default; names as in SolveSettings). The window MILPs are
    #: small and the warm point is a good incumbent, so branching alone proves the gap sooner
    #: than SCIP's root cuts and heuristics do; without a warm point the defaults are kept
    warm_cuts: str | None = "off"
    warm_heuristics: str | None = "off"
    warm_presolve: str | None = "low"
    #: the MILP solver that completes the warm point (its step 1, every continuous value fixed):
    #: on 200 captured windows HiGHS found the same points as SCIP 6-12 ms sooner (less setup)
    warm_backend: str = "highs"
    #: a measured position within this many metres of the plan's is a tracking error, left to
    #: the tracking controller: the window starts from the plan's own state (None: always from
    #: the measured one). The flight margin is the natural value: every plan keeps it clear.
    nominal_within: float | None = None
    #: "background": a tick's plan is its warm point, the window MILP runs after the tick and
    #: what it finds starts the next tick; "inline": the MILP runs inside the tick (module
    #: docstring, "Improvement off the tick")
    improvement: str = "background"
    #: a window that reaches the horizon ends in the plan's own final state (a stop at the end is
    #: kept); False: its final state is free, as the specification leaves it
    keep_end: bool = False

    def __post_init__(self) -> None:
        if self.improvement not in IMPROVEMENTS:
            raise ValueError(f"improvement must be one of {', '.join(IMPROVEMENTS)}, got {self.improvement!r}")


#: the values of RecedingSettings.improvement
IMPROVEMENTS = ("background", "inline")


@dataclass
class ReplanRecord:
    """One replanning tick."""

    step: int
    time: float
    status: str  # optimal / feasible / infeasible / unknown / skipped
    kind: str  # window / full / kept
    solve_time: float
    build_time: float
    objective: float | None
    accepted: bool
    message: str = ""
    plan_still_valid: bool = False  # not accepted, but the current plan is as good from here
    warm_time: float = 0.0  # seconds spent completing the warm start (before the solve)
    #: the window MILP run after the tick (improvement "background"): its seconds, and whether
    #: it found a better plan (checked by the monitor), which the next tick started from
    improve_time: float = 0.0
    improved_objective: float | None = None

    @property
    def improved(self) -> bool:
        return self.improved_objective is not None

    @property
    def latency(self) -> float:
        return self.solve_time + self.build_time + self.warm_time

    def to_json(self) -> dict:
        return {
            "step": self.step,
            "time": self.time,
            "status": self.status,
            "kind": self.kind,
            "solve_time_s": self.solve_time,
            "build_time_s": self.build_time,
            "warm_start_s": self.warm_time,
            "latency_s": self.latency,
            "objective": self.objective,
            "accepted": self.accepted,
            "plan_still_valid": self.plan_still_valid,
            "improve_time_s": self.improve_time,
            "improved": self.improved,
            "improved_objective": self.improved_objective,
            "message": self.message,
        }


#: seconds past its time limit that the MILP after a tick is waited for before it is stopped
IMPROVEMENT_GRACE = 0.05


@dataclass
class _Improvement:
    """The window MILP running after a tick: its thread, the tick's record, its plan if better."""

    record: ReplanRecord
    interrupter: object
    until: float  # monotonic time after which it is stopped
    thread: threading.Thread | None = None
    plan: tuple[np.ndarray, np.ndarray] | None = None


class RecedingHorizonPlanner:
    """Replans a window of the mission at every tick; see the module docstring."""

    def __init__(self, scenario, settings: RecedingSettings, states: np.ndarray, inputs: np.ndarray):
        """``states`` (N+1, n) and ``inputs`` (N, m): a verified full-horizon plan to start from."""
        self.scenario = scenario
        self.settings = settings
        self.model = scenario.vehicle
        self.N = scenario.horizon
        self.dt = scenario.dt
        self.plan_states = np.array(states, dtype=float)
        self.plan_inputs = np.array(inputs, dtype=float)
        self.regions: dict[str, Region] = dict(scenario.regions)
        self.records: list[ReplanRecord] = []
        self.backend = get_backend(settings.backend)
        ix, iy = self.model.position_index
        self._pos = [ix, iy]
        self._improving: _Improvement | None = None

    # ------------------------------------------------------------ predictions
    def update_predictions(self, regions: Mapping[str, Region]) -> None:
        """New predictions of (moving) regions, used from the next tick on."""
        self.regions.update(regions)

    def plan_positions(self) -> np.ndarray:
        return self.plan_states[:, self._pos]

    # ------------------------------------------------------------------- step
    def make_step(self, k: int, x_meas: np.ndarray, history: np.ndarray) -> ReplanRecord:
        """Replan at sample k from the measured state; ``history`` = positions 0..k-1."""
        better = self._collect()
        if k >= self.N:
            rec = ReplanRecord(k, k * self.dt, "skipped", "kept", 0.0, 0.0, None, False, "horizon reached")
            self.records.append(rec)
            return rec
        deadline = self.settings.deadline if self.settings.deadline is not None else 0.8 * self.dt
        tol = self.settings.nominal_within
        off = float(np.linalg.norm(np.asarray(x_meas)[self._pos] - self.plan_states[k, self._pos]))
        if tol is not None and off <= tol:
            x_meas = self.plan_states[k].copy()  # a tracking error: the controller's (module docstring)
        end = min(k + self.settings.window, self.N)
        rec = self._solve(k, x_meas, history, end, use_tail=end < self.N, deadline=deadline, kind="window",
                          better=better)
        if (not rec.accepted and not rec.plan_still_valid and end < self.N
                and self.N - k <= self.settings.full_replan_max_steps):
            full = self._solve(
                k, x_meas, history, self.N, use_tail=False,
                deadline=self.settings.full_replan_deadline, kind="full",
            )
            full.message = f"window: {rec.status} {rec.message}; " + full.message
            full.build_time += rec.build_time
            full.warm_time += rec.warm_time
            full.solve_time += rec.solve_time
            rec = full
        if not rec.accepted:
            rec.kind = "kept"
        self.records.append(rec)
        return rec

    def make_step_on_plan(self, k: int) -> ReplanRecord:
        """:meth:`make_step` at sample k as if the vehicle had flown the current plan exactly: its
        state at k measured, its positions before k the history (a plan improved ahead of time,
        or the replans' latency measured along a plan)."""
        return self.make_step(k, self.plan_states[k].copy(), self.plan_states[:k, self._pos])

    def _solve(self, k, x_meas, history, end, use_tail, deadline, kind, better=None) -> ReplanRecord:
        """One window (or full, ``use_tail`` False) replan from sample k. ``better``: the states
        and inputs of a plan the last tick's background MILP found, whose discrete choices are
        tried first for the warm start."""
        sc = self.scenario
        tail = self.plan_positions()[end + 1 :] if use_tail else None
        problem = sc.problem(
            self.N,
            initial_state=x_meas,
            regions=self.regions,
            start=k,
            history=np.asarray(history, dtype=float).reshape(k, 2),
            window_end=end,
            tail_positions=tail,
            terminal_state=self.plan_states[end] if use_tail or self.settings.keep_end else None,
            loop_position=self.plan_states[0, self._pos] if sc.loop else None,
            # the exact unicycle: its lattice is a tube of headings about the current plan, which
            # is then among the window's solutions (encoders.encoding.arc_lattice)
            heading_guide=self.plan_states[k : end + 1, 2].copy() if is_arc_model(self.model) else None,
        )
        t0 = time.perf_counter()
        try:
            enc = encode(problem, self.settings.encoding)
        except EncodingError as exc:
            return ReplanRecord(k, k * self.dt, "infeasible", kind, 0.0, time.perf_counter() - t0, None, False,
                                str(exc))
        build = time.perf_counter() - t0
        if enc.infeasible_reasons:
            return ReplanRecord(k, k * self.dt, "infeasible", kind, 0.0, build, None, False, enc.infeasible_reasons[0])
        hint = enc.hint_from(self.plan_states[k : end + 1], self.plan_inputs[k:end])
        # when the vehicle is on its plan, the plan is a solution of this window: only a
        # better one is worth taking, and the first one found is taken
        # the current plan still counts only if it satisfies the spec under the current
        # predictions (update_predictions may have moved an obstacle onto it)
        on_plan = np.allclose(x_meas, self.plan_states[k], atol=1e-6) and self._plan_holds(k, history)
        # the current plan's cost over the window
        planned = float(np.sum(np.abs(self.plan_inputs[k:end]) @ sc.cost_weights.reshape(-1)))
        current = planned if on_plan else None
        warm, warm_time = None, 0.0
        if self.settings.warm_start and deadline - build > 0:
            t_warm = time.perf_counter()
            if better is not None:
                warm = self._warm_start(enc, enc.hint_from(better[0][k : end + 1], better[1][k:end]), deadline - build)
            if warm is None:
                warm = self._warm_start(enc, hint, deadline - build)
            warm_time = time.perf_counter() - t_warm
            if build + warm_time > deadline:
                warm = None  # past the deadline: the tick is as late as a solve that missed it
        if warm is not None:
            hint = warm.x

        def record(status, solve_time, objective, accepted, message="", still_valid=False) -> ReplanRecord:
            return ReplanRecord(k, k * self.dt, status, kind, solve_time, build, objective, accepted, message,
                                plan_still_valid=still_valid, warm_time=warm_time)

        settings = SolveSettings(
            time_limit=max(deadline - build - warm_time, 0.02),
            relative_gap=self.settings.gap,
            threads=self.settings.threads,
            hint=hint,
            objective_limit=None if current is None else current * (1 - self.settings.gap),
            callbacks=False,  # (the objective limit registers them when SCIP needs them for it)
            cuts=None if warm is None else self.settings.warm_cuts,
            heuristics=None if warm is None else self.settings.warm_heuristics,
            presolve=None if warm is None else self.settings.warm_presolve,
        )
        # off the plan, a warm point that costs more than COSTLIER times the plan over the window
        # would be refused unproven (see _take): the MILP runs inside the tick, as "inline"
        background = (self.settings.improvement == "background" and kind == "window" and warm is not None
                      and (on_plan or warm.objective <= COSTLIER * planned))
        if background:
            res = SolveResult(status="feasible", x=warm.x, objective=warm.objective, bound=None, solve_time=0.0,
                              backend=self.backend.name, message="the warm start (the tick's plan; the MILP "
                              "runs after the tick)")
        else:
            res = self.backend.solve(enc.model, settings)
        if warm is not None and (not res.has_solution or warm.objective < res.objective - 1e-9):
            # the solver returned nothing better than its starting point: that point is the plan
            res = dataclasses.replace(
                res, x=warm.x, objective=warm.objective, status=res.status if res.has_solution else "feasible",
                message="the warm start (the current plan's choices from the measured state)"
                + (f"; solver: {res.message}" if res.message else ""),
            )
        rec = self._take(res, enc, k, end, history, use_tail, on_plan, current, planned, record)
        if background:  # from the plan after the tick, for a plan cheaper than the tick's
            self._improve_after(rec, enc, settings, k, end, history,
                                baseline=current if not rec.accepted and current is not None else warm.objective)
        return rec

    def _take(self, res, enc, k, end, history, use_tail, on_plan, current, planned, record) -> ReplanRecord:
        """The tick's record for the solve result ``res``; a plan taken (``accepted``) becomes the
        planner's current plan."""
        if on_plan and (not res.has_solution or res.objective >= current * (1 - 1e-6)):
            return record(res.status, res.solve_time, current, False, "no better plan than the current one",
                          still_valid=True)
        if not res.has_solution:
            return record(res.status, res.solve_time, None, False, res.message)
        if not on_plan and res.status != "optimal" and res.objective > COSTLIER * planned:
            # off the plan, a solve cut short by its deadline can return a plan far from any
            # optimum (the demo: 0.16 where the plan's window costs about 0.01, flown fast
            # through the 0.1 m gap between O3 and the fence); the verified plan is kept and
            # the tracking controller brings the vehicle back onto it
            return record(
                res.status, res.solve_time, res.objective, False,
                f"a plan of cost {res.objective:.4g}, not proven optimal, where the current one costs "
                f"{planned:.4g} over the window; kept the current plan", still_valid=True,
            )
        states, inputs = self._spliced(enc, res.x, k, end, self.plan_states, self.plan_inputs)
        if not use_tail and end < self.N:
            return record(res.status, res.solve_time, res.objective, False, "no tail")
        if not self._holds(states, k, history, self.regions):
            return record(res.status, res.solve_time, res.objective, False,
                          "BUG: the window plan failed its own monitor; kept the last verified plan")
        self.plan_states, self.plan_inputs = states, inputs
        return record(res.status, res.solve_time, res.objective, True)

    def _spliced(self, enc, x, k, end, states, inputs) -> tuple[np.ndarray, np.ndarray]:
        """The plan ``states``, ``inputs`` with samples k..end replaced by the window solution ``x``."""
        traj = enc.decode(x)
        states, inputs = states.copy(), inputs.copy()
        states[k : end + 1] = traj.states
        inputs[k:end] = traj.inputs
        return states, inputs

    def _holds(self, states: np.ndarray, k: int, history: np.ndarray, regions) -> bool:
        """The monitor's verdict on ``history`` then the plan ``states`` from sample k."""
        positions = np.vstack([np.asarray(history).reshape(k, 2), states[k:, self._pos]])
        return holds(self.scenario.spec, labels(regions, positions, self.dt), self.dt)

    # ------------------------------------------------------- the MILP off the tick
    def _improve_after(self, rec, enc, settings, k, end, history, baseline: float) -> None:
        """Run the window MILP of tick k in a thread of its own (module docstring, "Improvement
        off the tick"); a plan cheaper than ``baseline`` that the monitor accepts is kept for
        the next tick (:meth:`_collect`), spliced into the current plan (the one after the tick)."""
        from ortools.util.python.pybind_solve_interrupter import PySolveInterrupter  # noqa: PLC0415 - heavy

        interrupter = PySolveInterrupter()
        job = _Improvement(record=rec, interrupter=interrupter,
                           until=time.monotonic() + settings.time_limit + IMPROVEMENT_GRACE)
        regions = dict(self.regions)
        history = np.asarray(history, dtype=float).copy()
        base = (self.plan_states.copy(), self.plan_inputs.copy())
        settings = dataclasses.replace(settings, interrupter=interrupter)

        def work() -> None:
            t0 = time.perf_counter()
            try:
                try:
                    res = self.backend.solve(enc.model, settings)
                finally:
                    rec.improve_time = time.perf_counter() - t0
                if not res.has_solution or res.objective >= baseline * (1 - 1e-6):
                    return
                states, inputs = self._spliced(enc, res.x, k, end, *base)
                if self._holds(states, k, history, regions):
                    job.plan = (states, inputs)
                    rec.improved_objective = res.objective
            except BackendError:
                pass  # no plan from it: the tick's stands
            except Exception:  # a fault here must not end anything: the tick's plan stands
                log.exception("the window MILP after tick %d failed", k)

        job.thread = threading.Thread(target=work, name="window-milp", daemon=True)
        self._improving = job
        job.thread.start()

    def _collect(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The plan the last tick's MILP found (None: none better, or none ran). It is given
        until its time limit (a real-time tick comes later than that); past it, it is stopped."""
        job, self._improving = self._improving, None
        if job is None:
            return None
        job.thread.join(max(job.until - time.monotonic(), 0.0))
        if job.thread.is_alive():
            job.interrupter.interrupt()
            job.thread.join()
        return job.plan

    def close(self, wait: bool = True) -> None:
        """Stop the MILP running after the last tick; with ``wait``, until it has returned (its
        record is complete then). The thread is named ``window-milp`` (serve waits for it)."""
        job, self._improving = self._improving, None
        if job is not None:
            job.interrupter.interrupt()
            if wait:
                job.thread.join()

    def _warm_start(self, enc, hint: np.ndarray, budget: float) -> WarmStart | None:
        """A complete feasible point of the window from the current plan (or None).

        The hint holds the current plan's states and inputs over the window. Its initial state
        may differ from the measured one (a disturbance), so the plan's own initial state is
        allowed while the binaries are chosen (:func:`encoders.solvers.warm_start.complete_point`);
        the continuous part is then re-solved as an LP from the measured state with those
        binaries fixed. The point is made for this model only: nothing is kept between ticks.
        """
        return complete_point(enc.model, hint, relax=enc.states[0], time_limit=max(0.25 * budget, 0.01),
                              backend=self.settings.warm_backend)

    def _plan_holds(self, k: int, history: np.ndarray) -> bool:
        return self._holds(self.plan_states, k, history, self.regions)

    # ---------------------------------------------------------------- figures
    def latency_stats(self) -> dict[str, float]:
        return latency_stats(self.records)

    def improvement_stats(self) -> dict[str, float]:
        return improvement_stats(self.records)


def latency_stats(records: Sequence[ReplanRecord]) -> dict[str, float]:
    """p50 / p95 / max latency (s) of the replan ``records`` that ran (zeros for none): the
    tick's encoding, warm start and solve, not the MILP run after the tick."""
    lat = np.array([r.latency for r in records if r.status != "skipped"])
    if lat.size == 0:
        return {"p50": 0.0, "p95": 0.0, "max": 0.0}
    return {
        "p50": float(np.percentile(lat, 50)),
        "p95": float(np.percentile(lat, 95)),
        "max": float(lat.max()),
    }


def improvement_stats(records: Sequence[ReplanRecord]) -> dict[str, float]:
    """The window MILPs run after their ticks (improvement "background"): how many ran, how many
    found a better plan, their p50 / p95 / max seconds (zeros for none)."""
    t = np.array([r.improve_time for r in records if r.improve_time > 0])
    out = {"ran": float(t.size), "improved": float(sum(1 for r in records if r.improved))}
    if t.size == 0:
        return {**out, "p50": 0.0, "p95": 0.0, "max": 0.0}
    return {**out, "p50": float(np.percentile(t, 50)), "p95": float(np.percentile(t, 95)), "max": float(t.max())}


def describe_improvement(records: Sequence[ReplanRecord]) -> str | None:
    """One line on the MILPs after the ticks, or None when none ran."""
    st = improvement_stats(records)
    if not st["ran"]:
        return None
    return (f"after {st['ran']:.0f} of {len(records)} ticks, off the tick: p50 {1000 * st['p50']:.0f} ms, "
            f"p95 {1000 * st['p95']:.0f} ms; {st['improved']:.0f} found a better plan, which the next tick "
            "started from")
