"""Planning a mission for the mission manager: :class:`MissionPlanner` turns the uploaded
mission, fence and rally plans into a verified :class:`~mission_server.flight.records.
PlannedMission` (the scenario with the flight margins and the traffic, the staged first
plan improved by the full MILP unless a start waits for it, or the full MILP alone);
``traffic_regions`` gives the
traffic picture's obstacles for a plan."""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from pymavlink.dialects.v20.common import (
    MAV_CMD_NAV_LOITER_TIME,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_NAV_WAYPOINT,
    MAV_FRAME_GLOBAL_RELATIVE_ALT,
    MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
)

from encoders.bounds.decomposition import BOUND_GAP_SHARE, add_cost_cut
from encoders.bounds.relaxation import NotApplicable
from encoders.bounds.search import encoding_options, task_bound
from encoders.encoding.arc_lattice import is_arc_model
from encoders.encoding.encoder import encode
from encoders.encoding.problem import EncoderOptions, EncodingError
from encoders.heuristics.first_plan import task_by_task_plan
from encoders.heuristics.staged import rest_at_end
from encoders.regions import Region
from encoders.solvers.backends import get_backend, relative_gap
from mission_server.flight.cycles import rest_spec, shift_moving, with_avoided
from mission_server.flight.margins import derate_bounds, with_margin
from mission_server.flight.records import PlannedMission
from mission_server.flight.settings import ManagerSettings, finite_number
from mission_server.missions.items import MissionItem
from mission_server.missions.spec_settings import MissionSpecError
from mission_server.missions.translation import STEP_NOTE, mission_to_scenario, vehicle_block
from mission_server.planning.arc_start import completed_hint
from mission_server.planning.planner import PlanResult, PlanSettings, solve_encoding
from mission_server.planning.verification import always_avoided_windows, check_plan
from mission_server.planning.window_sweep import sweep_windows

log = logging.getLogger(__name__)

__all__ = ["MissionPlanner"]


def traffic_regions(pic: Any, t0: float | None, altitude: float, scenario: Any, duration: float
                     ) -> dict[str, Region]:
    """The picture's moving obstacles at plan time 0 = ``t0`` that can reach the scenario's
    workspace within ``duration`` s ({} without a picture)."""
    if pic is None or t0 is None:
        return {}
    return pic.obstacles(t0, altitude, horizon=max(float(duration), 0.0), area=scenario.workspace.polygon)


#: seconds at most for the task-structure bound of a plan (encoders.bounds.search)
TASK_BOUND_TIME = 5.0
#: the longest staged plan (steps) that the full MILP tries to improve: beyond it the MILP
#: (and its task bound) of the whole mission takes longer to build than the plan took
#: (docs/benchmarks.md, missions); the receding horizon improves the plan in flight
IMPROVE_MAX_STEPS = 200
#: seconds an improvement of the staged plan (the MILP, the window sweep) leaves before the time
#: limit for the verification of its plan
VERIFY_RESERVE = 0.5
#: missions of at most this many (estimated) steps are encoded whole before the staged plan, for
#: the encoder's infeasibility reasons; longer ones only when the staged plan fails
EARLY_ENCODE_MAX_STEPS = 400
#: the longest mission (steps) planned as one MILP when the staged plan fails
FULL_MILP_MAX_STEPS = 1500
#: seconds of the time limit that the staged plan leaves to its improvement at least (it
#: returns as soon as it has a plan: 3 s for the demo's quadrotor, 14 s for its car)
STAGED_RESERVE = 5.0


def _task_bound(planning: Any, horizon: int, budget: float, gap: float, options: Any = None) -> float | None:
    """A lower bound on the cost of any plan of ``planning`` over ``horizon`` steps, from
    :func:`encoders.bounds.search.task_bound` (the dwell tasks and the obstacles of the spec, without
    the flight margins and the stop at the end: a relaxation, so the bound holds for the plan
    the manager flies), or None when it does not apply (piecewise-affine car, no dwell task)
    or there is no time for it. ``options``: the :class:`~encoders.encoding.problem.EncoderOptions` of
    the plan's encoding (obstacle branching and inter-sample segments as it has them)."""
    options = options if options is not None else EncoderOptions()
    if budget < 0.2:
        return None
    try:
        tb = task_bound(planning.problem(horizon), gap=BOUND_GAP_SHARE * gap, time_limit=budget,
                        obstacle_time=budget / 2, **encoding_options(options))
    except NotApplicable as exc:
        log.debug("no task bound: %s", exc)
        return None
    except Exception:  # a bound is a bonus: the plan stands without it
        log.exception("the task bound failed")
        return None
    log.info("task bound %.6g (%s, %d boxes, %.2f s)", tb.bound, tb.status, tb.nodes, tb.time)
    return float(tb.bound) if np.isfinite(tb.bound) else None


def truth_and_planning(items: tuple, home: Any, spec_settings: Any, derate: float, moving_obstacles: Any,
                       start: Any, name: str | None = None) -> tuple[Any, Any]:
    """The mission's scenario as the vehicle flies it (the truth) and the one it is planned on (the
    velocity bounds derated by ``derate``), both from ``start`` (x, y) and at one step. The
    planning scenario is translated first: its horizon is the longer one, so mission_spec.auto_dt
    chooses the step there, and its note goes to the truth too. Raises MissionSpecError."""
    mission, fence, rally = items
    block, cost = vehicle_block(spec_settings)
    at = {"x": float(start[0]), "y": float(start[1])}
    derated = dataclasses.replace(spec_settings, vehicle_config=derate_bounds(block, derate), cost=cost)
    planning = mission_to_scenario(mission, fence, rally, home, derated, moving_obstacles, initial_state=at,
                                   name=name)
    truth = mission_to_scenario(
        mission, fence, rally, home,
        dataclasses.replace(spec_settings, vehicle_config=block, cost=cost, dt=planning.dt, auto_dt=False),
        moving_obstacles, initial_state=at, name=name)
    step_notes = tuple(n for n in planning.notes if n.startswith(STEP_NOTE))
    if step_notes:
        truth = dataclasses.replace(truth, notes=(*truth.notes, *step_notes))
    return truth, planning


class MissionPlanner:
    """Plans the current plans of a mission manager (its :meth:`plan`).

    ``settings``: the manager's :class:`~mission_server.flight.settings.ManagerSettings`;
    ``telemetry``: its :class:`~mission_server.flight.telemetry.VehicleTelemetry` (the vehicle's
    time); ``traffic_picture()``: the traffic picture now (None: no traffic); ``epoch()``: the
    vehicle time of the first cycle's time 0 (None before the first flight), where the
    moving obstacles are placed from; ``hurry()``: True when a start waits for this plan (a
    verified staged plan is then flown as it is, without the improvement: the receding
    horizon improves it in flight, each replan from a future sample and verified).
    """

    def __init__(self, settings: ManagerSettings, telemetry: Any, traffic_picture: Callable[[], Any],
                 epoch: Callable[[], float | None], hurry: Callable[[], bool] | None = None) -> None:
        self.settings = settings
        self.telemetry = telemetry
        self._traffic_picture = traffic_picture
        self._epoch = epoch
        self._hurry = hurry if hurry is not None else (lambda: False)

    def plan(self, items: tuple[tuple[MissionItem, ...], ...], home: tuple[float, float, float], key: tuple,
             start: np.ndarray, *, t0: float | None = None, done: tuple[str, ...] = ()) -> PlannedMission:
        """Plan ``items`` (mission, fence, rally) from ``start`` (docs/flight.md,
        Life cycle 1 and Flight margins): the
        :class:`PlannedMission` says ``ok`` with a verified plan, or why there is none.
        ``t0``: the vehicle time the plan starts at (moving obstacles and traffic are placed
        for it); ``done``: tasks already done (a resumed cycle: only the rest is planned)."""
        plan_t0 = t0  # (t0 is reused below for the wall clock)
        s = self.settings
        mission, fence, rally = items
        if not mission:
            return PlannedMission(key, "refused", MAV_RESULT_DENIED, "mission refused: no mission uploaded", start,
                                  items=items)
        spec_settings = s.spec
        altitude = self._altitude(mission, spec_settings)
        if altitude is not None:
            spec_settings = dataclasses.replace(spec_settings, altitude=altitude)
        try:
            truth, planning = truth_and_planning(items, home, spec_settings, s.derate, s.moving_obstacles, start)
        except MissionSpecError as e:
            return PlannedMission(key, "refused", MAV_RESULT_DENIED, f"mission refused: {e}", start, items=items)
        z_names = list(truth.vehicle.state_names)
        alt = float(truth.initial_state[z_names.index("z")]) if "z" in z_names else 0.0
        done = tuple(n for n in done if n in truth.task_items)
        if done:  # a resumed cycle: only the rest
            spec = rest_spec(truth.spec, done, truth.task_dwell)
            truth = dataclasses.replace(truth, spec=spec, spec_text=str(spec))
            planning = dataclasses.replace(planning, spec=spec, spec_text=str(spec))
        epoch = self._epoch()
        if t0 is not None and epoch is not None:  # moving obstacles where they are at t0
            truth, planning = shift_moving(truth, t0 - epoch), shift_moving(planning, t0 - epoch)
        try:
            planning, check = with_margin(planning, s.margin)
        except ValueError as e:
            return PlannedMission(key, "infeasible", MAV_RESULT_DENIED, f"mission infeasible: {e}", start, truth,
                                  items=items)
        base_planning, base_check = planning, check
        pic = self._traffic_picture()
        traffic_version, traffic = 0, {}
        if pic is not None:
            now = self.telemetry.now()
            if now is not None:
                pic.prune(now)  # aircraft gone silent are dropped before the picture is read
            traffic_version = pic.version()
            t_traffic = t0 if t0 is not None else now
            if t_traffic is not None:
                traffic = traffic_regions(pic, t_traffic, alt, planning, planning.horizon * planning.dt + 30.0)
            planning, check = with_avoided(planning, traffic), with_avoided(check, traffic)
        if not planning.workspace.contains(np.atleast_2d(start), 0.0)[0]:
            return PlannedMission(key, "infeasible", MAV_RESULT_DENIED,
                                  f"mission infeasible: the vehicle at ({start[0]:.2f}, {start[1]:.2f}) m is less "
                                  f"than the flight margin {s.margin:g} m inside the inclusion fence", start,
                                  truth, planning, items=items)
        options = EncoderOptions(inset=s.margin, clearance=max(s.margin, 1e-3))
        t0 = time.monotonic()
        fixed_horizon = s.spec.horizon is not None

        def encode_whole() -> tuple[Any, PlannedMission | None]:
            """(the whole mission's encoding, None), or (None, the refusal naming the encoder's error)."""
            try:
                return encode(planning.problem(), options), None
            except EncodingError as e:
                return None, PlannedMission(key, "refused", MAV_RESULT_DENIED, f"mission refused: {e}", start, truth,
                                            planning, items=items)

        enc, reasons = None, []
        if fixed_horizon or s.first_plan != "staged" or planning.horizon <= EARLY_ENCODE_MAX_STEPS:
            enc, refused = encode_whole()
            if refused is not None:
                return refused
            reasons = list(enc.infeasible_reasons)
        if reasons and fixed_horizon:  # a horizon the user set: proven for it
            return PlannedMission(key, "infeasible", MAV_RESULT_DENIED,
                                  "mission infeasible: " + "; ".join(reasons), start, truth, planning, items=items)
        result = None
        rest = rest_at_end(planning.vehicle, planning.regions, truth.end_region, alt)
        if s.first_plan == "staged":  # it chooses the horizon (at most the user's)
            # a mission too long for the full MILP has no plan but the staged one: all the time is its
            reserve = 0.0 if planning.horizon > IMPROVE_MAX_STEPS else min(s.improve_time, STAGED_RESERVE)
            staged = task_by_task_plan(planning.problem(), options, s.backend, stage_time=s.stage_time,
                                       deadline=t0 + max(s.time_limit - reserve, 0.5 * s.time_limit), rest=rest,
                                       max_horizon=planning.horizon if fixed_horizon else None)
            log.info("staged first plan: %s in %.1f s", "found" if staged is not None else "none",
                     time.monotonic() - t0)
            if staged is not None:
                ix, iy = planning.vehicle.position_index
                result, planning, check = self._improve(planning, check, options, staged, t0 + s.time_limit,
                                                        keep_end=rest(staged[0][-1, [ix, iy]]) is not None)
        if result is None and enc is None:  # a long mission whose staged plan failed
            if planning.horizon > FULL_MILP_MAX_STEPS:
                return PlannedMission(key, "failed", MAV_RESULT_FAILED,
                                      f"no plan: the task-by-task plan found none within the time limit of "
                                      f"{s.time_limit:g} s, and the mission's {planning.horizon} steps are too many "
                                      f"for one MILP (at most {FULL_MILP_MAX_STEPS}); try a longer time limit",
                                      start, truth, planning, items=items)
            enc, refused = encode_whole()
            if refused is not None:
                return refused
            reasons = list(enc.infeasible_reasons)
        if result is None and reasons:  # only an estimated horizon, but nothing better found
            return PlannedMission(key, "infeasible", MAV_RESULT_DENIED,
                                  f"mission infeasible within the estimated {planning.horizon} steps: "
                                  + "; ".join(reasons), start, truth, planning, items=items)
        if result is None:
            left = max(s.time_limit - (time.monotonic() - t0), 1.0)
            settings = PlanSettings(backend=s.backend, time_limit=left, gap=s.gap, threads=s.threads,
                                    clearance=max(s.margin, 1e-3))
            term = rest(np.asarray(start, dtype=float))
            if term is not None:
                enc = encode(planning.problem(tail_positions=np.zeros((0, 2)), terminal_state=term), options)
            result = solve_encoding(check, settings, enc)
        if not result.has_plan:
            if result.status == "infeasible":
                why = "; ".join(result.infeasible_reasons) or (
                    f"no trajectory of {planning.horizon} steps satisfies {planning.spec_text} with "
                    f"{s.margin:g} m margins (proven by {s.backend})")
                return PlannedMission(key, "infeasible", MAV_RESULT_DENIED, f"mission infeasible: {why}", start,
                                      truth, planning, result, items=items)
            return PlannedMission(key, "failed", MAV_RESULT_FAILED,
                                  f"no plan: none found within the time limit of {s.time_limit:g} s "
                                  f"({result.status}); try a longer horizon or time limit", start, truth, planning,
                                  result, items=items)
        if not result.verified:
            problems = "; ".join(result.verification.problems) if result.verification else "?"
            return PlannedMission(key, "failed", MAV_RESULT_FAILED,
                                  f"no plan: internal error, the plan failed its verification: {problems}", start,
                                  truth, planning, result, items=items)
        n = planning.horizon
        return PlannedMission(key, "ok", MAV_RESULT_ACCEPTED, "plan found", start, truth, planning, result, alt,
                              items=items, check=check, base_planning=base_planning.with_horizon(n),
                              base_check=base_check.with_horizon(n), t0=plan_t0, traffic_version=traffic_version,
                              traffic_names=tuple(sorted(traffic)), done=done)

    def _improve(self, planning: Any, check: Any, options: Any, staged: tuple[np.ndarray, np.ndarray],
                 deadline: float, keep_end: bool = False) -> tuple[Any, Any, Any]:
        """(PlanResult, planning, check) at the staged plan's horizon: the staged plan itself
        (verified by :func:`~mission_server.planning.verification.check_plan`), or the full MILP's
        better plan found with it as hint before ``deadline`` (ending in the staged plan's
        final state, at rest, when ``keep_end``)."""
        s = self.settings
        X, U = staged
        n = U.shape[0]
        planning, check = planning.with_horizon(n), check.with_horizon(n)
        t0 = time.monotonic()
        model = planning.vehicle
        ix, iy = model.position_index
        windows = always_avoided_windows(check.spec, check.dt, n)
        report = check_plan(check, X, U, avoided=windows)
        w = np.broadcast_to(np.asarray(planning.cost_weights, dtype=float), (model.n_inputs,))
        cost = float(np.sum(np.abs(U) @ w))
        best = PlanResult(
            scenario=planning.name, status="feasible", verified=report.ok, objective=cost, bound=None, gap=None,
            backend=f"staged/{s.backend}", encoding=options.encoding, solve_time=0.0, build_time=0.0,
            time_to_first=0.0, time_limit=s.time_limit, dt=planning.dt, horizon=n, model={},
            state_names=tuple(model.state_names), input_names=tuple(model.input_names),
            times=np.arange(n + 1) * planning.dt, positions=X[:, [ix, iy]].copy(), states=X.copy(), inputs=U.copy(),
            verification=report, obstacles=list(windows))
        if report.ok and self._hurry():  # a start waits: fly the verified staged plan now
            log.info("a start waits: the staged plan (cost %.4g) is flown without improvement", cost)
            best.solve_time = time.monotonic() - t0
            return best, planning, check
        if report.ok and n > IMPROVE_MAX_STEPS:  # too long for one MILP: MILP windows swept along it
            return self._swept(best, planning, check, options, windows,
                               min(deadline - VERIFY_RESERVE, t0 + s.improve_time), t0), planning, check
        extra = {}
        if keep_end:  # keep the staged plan's stop at the end
            extra = {"tail_positions": np.zeros((0, 2)), "terminal_state": X[-1].copy()}
        hint = None
        if is_arc_model(model):  # the exact unicycle: a tube of headings about the first plan
            extra["heading_guide"] = X[:, 2].copy()
        enc = encode(planning.problem(**extra), options)
        best.build_time, best.model = enc.build_time, enc.model.summary()
        if enc.lattice is not None:  # its spec's binaries and speeds solved for, its edges fixed
            hint = completed_hint(enc, enc.hint_from(X, U), get_backend("highs"),
                                  max(min(deadline - time.monotonic(), s.improve_time) / 4, 0.5))
        left = min(deadline - VERIFY_RESERVE - time.monotonic(), s.improve_time)
        bound = _task_bound(planning, n, min(max(left, 0.0) / 4, TASK_BOUND_TIME), s.gap, options)
        if bound is not None:
            best.bound = bound
            best.gap = relative_gap(cost, bound)
            if best.gap is not None and best.gap <= s.gap:
                best.status = "optimal"  # the staged plan is within the gap of the bound
                left = 0.0
            else:
                add_cost_cut(enc.model, bound)  # the MILP's root bound is the bound, not ~0
                left = min(deadline - VERIFY_RESERVE - time.monotonic(), s.improve_time)
        if left >= 1.0:
            settings = PlanSettings(backend=s.replan_backend, time_limit=left, gap=s.gap, threads=s.threads,
                                    clearance=max(s.margin, 1e-3))
            try:  # the staged plan's obstacle sides first (encoders.heuristics.side_search), then the full MILP
                r = solve_encoding(check, settings, enc, hint=hint if hint is not None else enc.hint_from(X, U),
                                   near=X, bound=bound)
            except Exception:  # the staged plan stands
                log.exception("improving the staged plan failed")
                r = None
            if r is not None and r.has_plan and r.verified and (not best.verified or r.objective < cost - 1e-9):
                r.backend = f"staged/{s.backend} + {s.replan_backend}"
                if bound is not None:
                    r.bound = bound if r.bound is None else max(r.bound, bound)
                    r.gap = relative_gap(r.objective, r.bound)
                    if r.gap is not None and r.gap <= s.gap:
                        r.status = "optimal"
                best = r
        best.solve_time = time.monotonic() - t0 if best.solve_time == 0.0 else best.solve_time
        return best, planning, check

    def _swept(self, best: Any, planning: Any, check: Any, options: Any, windows: Any, until: float,
               t0: float) -> Any:
        """The verified staged plan ``best`` of a mission too long for one MILP, improved until
        ``until`` by MILP windows swept along it
        (:func:`~mission_server.planning.window_sweep.sweep_windows`); the swept plan replaces it
        only when cheaper and verified as a whole (:func:`check_plan`)."""
        s = self.settings
        sweep = sweep_windows(planning, best.states, best.inputs, until=until, encoding=options,
                              backend=s.replan_backend, stop=self._hurry)
        log.info("the staged plan of %d steps swept: %s", best.horizon, sweep.describe())
        if sweep.improved:
            report = check_plan(check, sweep.states, sweep.inputs, avoided=windows)
            if report.ok:
                ix, iy = planning.vehicle.position_index
                best = dataclasses.replace(
                    best, objective=sweep.cost_after, states=sweep.states, inputs=sweep.inputs,
                    positions=sweep.states[:, [ix, iy]].copy(), verification=report,
                    backend=f"{best.backend} + windows/{s.replan_backend}",
                    message=f"the staged plan improved by {sweep.describe()}")
            else:  # the staged plan stands
                log.error("BUG: the swept plan failed its verification: %s", "; ".join(report.problems))
        best.solve_time = time.monotonic() - t0
        return best

    def _altitude(self, mission: Sequence[MissionItem], spec_settings: Any) -> float | None:
        """Take-off altitude (m above home) for the quadrotor (see ManagerSettings)."""
        if spec_settings.vehicle != "quadrotor":
            return None
        if self.settings.takeoff_altitude is not None:
            alt = self.settings.takeoff_altitude
        elif spec_settings.altitude is not None:
            alt = spec_settings.altitude
        else:
            relative = (MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
            cands = [it.z for it in mission if it.command == MAV_CMD_NAV_TAKEOFF and it.frame in relative]
            cands += [it.z for it in mission if it.command in (MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_LOITER_TIME)
                      and it.frame in relative]
            alt = next((float(z) for z in cands if finite_number(z) and z > 0), None)
            if alt is None:
                return None
        return float(alt)
