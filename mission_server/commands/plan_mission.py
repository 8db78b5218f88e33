"""``python -m mission_server plan-mission FILE``: plan a mission file without flying it.

::

    python -m mission_server plan-mission ws1.plan [--home LAT,LON,ALT] [--fence FENCEFILE]
        [--ordered] [--vehicle quadrotor|car|unicycle|car_linearized|double_integrator]
        [--horizon N] [--config server.yaml]
        [--time-limit S] [--backend scip|highs|cpsat] [--out plan.json] [--plot plan.png]
        [--scenario-out mission.yaml] [--quiet]
        [--bare [--find-horizon] [--first-plan] [--encoding default|paper]]

Loads the file (:mod:`mission_server.missions.files`: a QGroundControl .plan, or a QGC WPL 110
file with ``--fence`` for its fence / rally file), checks every plan as the server checks an
upload (:func:`~mission_server.missions.items.validate_plan`) and translates it
(:func:`~mission_server.missions.translation.mission_to_scenario`); the summary names the
tasks, obstacles and specification, ``--scenario-out`` writes the translated scenario.

**What serve would fly** (the default). The mission is planned by the mission manager's own
:class:`~mission_server.flight.mission_planner.MissionPlanner`, with the settings ``serve``
would use: the ``mission_manager`` and ``mission_spec`` sections of ``--config`` (else their
defaults), and the options given here over them. So the plan has the flight margins (the
workspace shrunk and regions entered ``margin`` deep, obstacles kept ``margin`` clear, the
velocity-type bounds derated by ``derate``), the quadrotor's take-off altitude, the stop at
rest at the end, and comes from the staged first plan improved by the MILP (or the MILP alone
with ``first_plan: milp``), from home (the vehicle on the ground there) within the manager's
time limit. There is no traffic before a flight.

**The bare plan** (``--bare``): the translated scenario as it is, planned by
:func:`~mission_server.planning.planner.plan_scenario` (no margins, no derating, the MILP
alone). Without ``--horizon`` the horizon is the config's, else
:func:`~mission_server.missions.horizon.estimate_horizon`'s (when the solver proves an
estimated horizon infeasible, it is doubled and the mission planned again, at most twice);
``--find-horizon`` searches the smallest one with a plan instead (several MILP solves),
``--first-plan`` stops at the first plan (a feasibility solve), ``--encoding`` chooses the
MILP encoding. These three apply to the bare plan only.

The plan file: FORMAT.md's keys, the planner's extras, and

* ``"tasks"``: {task region: mission item seq}
* ``"global_positions"``: [[lat, lon], ...], one per sample (the positions through the local
  frame around home); ``"home"``: [lat, lon, alt]
* ``"spec"``: the specification planned, ``"mission_file"``, ``"horizon_source"``
  (``option`` / ``config`` / ``estimate`` / ``search`` / ``staged``: the horizon the staged
  first plan chose)
* ``"planner"``: ``serve`` or ``bare``; with ``serve`` also ``"margin"`` (m) and ``"derate"``.

``--home`` wins over the file's home (a .plan's plannedHomePosition, a WPL item 0), which
wins over ``mission_manager.home``; one of them is needed.

Exit codes (as ``plan``): 0 a verified plan; 1 internal error (a plan failed verification);
2 bad input (file, home, mission, options); 3 proven infeasible; 4 no plan within the time limit.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np

from encoders.encoding.problem import EncodingError
from mission_server.commands.common import (
    BACKEND_NAMES,
    ENCODING_NAMES,
    EXIT_INFEASIBLE,
    EXIT_INTERNAL,
    EXIT_NO_PLAN,
    EXIT_OK,
    InputError,
    ProgressPrinter,
    eprint,
    gap,
    home_position,
    plan_exit_code,
    positive_float,
    positive_int,
    print_summary,
    read_config,
    write_json,
    write_plot,
)
from mission_server.flight.mission_planner import MissionPlanner, truth_and_planning
from mission_server.flight.records import PlannedMission
from mission_server.flight.settings import ManagerSettings
from mission_server.missions.files import load_mission_file
from mission_server.missions.items import ItemError, MissionType, validate_plan
from mission_server.missions.mission_file import MissionFile, MissionFileError
from mission_server.missions.spec_settings import (
    MISSION_VEHICLES,
    MissionSpecError,
    MissionSpecSettings,
    parse_mission_config,
)
from mission_server.missions.translation import MissionScenario, mission_to_scenario
from mission_server.planning.planner import PlanResult, PlanSettings, PlanSettingsError, plan_scenario, search_horizon

__all__ = ["add_plan_mission_arguments", "run_plan_mission", "plan_file_json"]

VEHICLES = MISSION_VEHICLES
RETRIES = 2  # an estimated horizon proven infeasible is doubled at most this many times

#: the options of the bare plan when they are not given (serve's come from its settings)
BARE_DEFAULTS = {"backend": "scip", "encoding": "default", "time_limit": 300.0, "gap": 0.01, "threads": 2}
#: options that only the bare plan has
BARE_ONLY = (("find_horizon", "--find-horizon"), ("first_plan", "--first-plan"), ("encoding", "--encoding"))


def add_plan_mission_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``plan-mission`` (see the module docstring)."""
    p.description = ("Plan a mission file (QGroundControl .plan or QGC WPL 110) without flying it: as serve "
                     "would fly it (the mission manager's planner: flight margins, derated bounds, staged "
                     "first plan), or with --bare the translated scenario as it is.")
    p.epilog = ("exit codes: 0 a verified plan, 1 internal error, 2 bad input, 3 proven infeasible, "
                "4 no plan within the time limit")
    p.add_argument("mission_file", metavar="FILE", help="mission file: .plan (JSON) or QGC WPL 110")
    p.add_argument("--home", type=home_position, default=None, metavar="LAT,LON,ALT",
                   help="home position (origin of the local frame, start of the vehicle); "
                        "default: the file's home")
    p.add_argument("--fence", metavar="FENCEFILE", default=None,
                   help="fence file in QGC WPL syntax (items 5001-5004, rally points 5100)")
    p.add_argument("--wpl-home", choices=("auto", "yes", "no"), default="auto",
                   help="WPL files: is item 0 the home position? (default auto: when it has the "
                        "Mission Planner home form)")
    p.add_argument("--config", metavar="YAML", default=None,
                   help="serve's configuration file: its mission_spec section (settings, moving obstacles) "
                        "and, unless --bare, its mission_manager section (margins, planner, time limit)")
    p.add_argument("--bare", action="store_true",
                   help="plan the translated scenario as it is (no flight margins, no derating, the MILP "
                        "alone) instead of as serve would fly it")
    p.add_argument("--ordered", action="store_true", default=None,
                   help="keep the upload order: each task not entered before the previous one was")
    p.add_argument("--vehicle", choices=VEHICLES, default=None,
                   help="vehicle (default quadrotor; car: planned as the exact unicycle; car_linearized: the seed "
                        "paper's linearized car)")
    p.add_argument("--default-radius", type=positive_float, default=None, metavar="M",
                   help="task radius when an item gives 0 (default 1.0 m)")
    p.add_argument("--spec", metavar="TEMPLATE", default=None,
                   help="specification template over T1.., O1.., M1.., RALLY, HOME and {tasks} {avoid} {end} "
                        "{order} {default}")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--horizon", type=positive_int, default=None, metavar="N",
                       help="number of steps N (default: the config's, else an estimate from distances; "
                            "serve's staged first plan may choose fewer)")
    group.add_argument("--find-horizon", action="store_true",
                       help="with --bare: search the smallest horizon with a plan, then plan with it")
    p.add_argument("--first-plan", action="store_true",
                   help="with --bare: stop at the first (verified) plan instead of optimising (a feasibility "
                        "solve)")
    p.add_argument("--backend", default=None, choices=BACKEND_NAMES,
                   help="MILP solver of the (first) plan (default: serve's mission_manager.backend, highs; "
                        "with --bare scip)")
    p.add_argument("--encoding", default=None, choices=ENCODING_NAMES, help="with --bare: MILP encoding")
    p.add_argument("--time-limit", type=positive_float, default=None, metavar="S",
                   help="seconds for the plan (default: serve's mission_manager.time_limit, 30; with --bare "
                        "300 per solve)")
    p.add_argument("--gap", type=gap, default=None, metavar="G",
                   help="relative gap (default: serve's mission_manager.gap, 0.05; with --bare 0.01)")
    p.add_argument("--threads", type=positive_int, default=None, metavar="K",
                   help="solver threads (default: serve's mission_manager.threads, 1; with --bare 2)")
    p.add_argument("--out", metavar="plan.json", default=None, help="write the plan file here")
    p.add_argument("--plot", metavar="plan.png", default=None, help="write the plot here")
    p.add_argument("--scenario-out", metavar="mission.yaml", default=None,
                   help="write the scenario translated from the mission (FORMAT.md YAML, without the flight "
                        "margins) here")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def plan_file_json(result: PlanResult, scenario: MissionScenario, *, mission_file: str = "",
                   horizon_source: str = "") -> dict[str, Any]:
    """The plan file of a mission: ``result.to_json()`` plus tasks, global positions, home, spec."""
    out = result.to_json()
    out["tasks"] = dict(scenario.task_items)
    frame = scenario.frame
    if frame is not None:
        out["home"] = list(frame.home)
        if result.has_plan:
            out["global_positions"] = frame.to_global_points(result.positions).tolist()
    out["spec"] = scenario.spec_text
    if mission_file:
        out["mission_file"] = mission_file
    if horizon_source:
        out["horizon_source"] = horizon_source
    return out


def run_plan_mission(args: argparse.Namespace) -> int:
    """Run ``plan-mission`` (module docstring); returns the exit code."""
    if not args.bare:
        given = [option for name, option in BARE_ONLY if getattr(args, name, None)]
        if given:
            raise InputError(f"{', '.join(given)}: only for the bare plan (add --bare); serve's mission planner "
                             "chooses the horizon with its staged first plan and always optimises")
    mf = _load(args)
    config = _read_config(args)
    manager = None if args.bare else ManagerSettings.from_config(
        config, str(args.config or "config"), ordered=bool(args.ordered),
        **{k: getattr(args, k) for k in ("backend", "time_limit", "gap", "threads")})
    if manager is not None:
        spec, obstacles = manager.spec, manager.moving_obstacles
    else:
        try:
            spec, obstacles = parse_mission_config(config, str(args.config or "config"))
        except MissionSpecError as e:
            raise InputError(str(e)) from None
        if args.ordered:
            spec = dataclasses.replace(spec, ordered=True)
    spec = _with_options(spec, args)
    obstacles = tuple(mf.moving_obstacles) + tuple(obstacles)
    home = args.home or mf.home or (manager.home if manager is not None else None)
    if home is None:
        raise InputError(f"{args.mission_file}: the file has no home position; give --home LAT,LON,ALT")
    try:
        if manager is None:
            scenario = mission_to_scenario(mf.mission, mf.fence, mf.rally, home, spec, obstacles,
                                           name=Path(args.mission_file).stem)
        else:  # the truth serve checks its plan against (its step chosen with the derated speeds)
            scenario, _ = truth_and_planning((mf.mission, mf.fence, mf.rally), home, spec, manager.derate, obstacles,
                                             (0.0, 0.0), name=Path(args.mission_file).stem)
    except MissionSpecError as e:
        raise InputError(f"{args.mission_file}: {e}") from None
    if args.horizon is not None:
        horizon_source = "option"
    elif spec.horizon is not None:
        horizon_source = "config"
    else:
        horizon_source = "estimate"

    lines = _mission_lines(args, mf, home, scenario)
    if args.scenario_out:
        try:
            Path(args.scenario_out).parent.mkdir(parents=True, exist_ok=True)
            Path(args.scenario_out).write_text(scenario.to_yaml(), encoding="utf-8")
        except OSError as e:
            raise InputError(f"{args.scenario_out}: cannot write: {e.strerror or e}") from None
        lines.append(("scenario", args.scenario_out))
    if manager is None:
        return _plan_bare(args, scenario, lines, horizon_source)
    manager.spec = spec
    manager.moving_obstacles = obstacles
    return _plan_as_serve(args, mf, home, manager, lines, horizon_source)


# --------------------------------------------------------------------------- the mission and its settings


def _load(args: argparse.Namespace) -> MissionFile:
    """The mission file, every plan checked as an upload is (InputError naming the file)."""
    try:
        mf = load_mission_file(args.mission_file, args.fence, wpl_home=args.wpl_home)
    except MissionFileError as e:
        raise InputError(str(e)) from None
    for mt in MissionType:
        try:
            validate_plan(mf.items(mt), mt)
        except ItemError as e:
            raise InputError(f"{args.mission_file}: {mt.name.lower()} plan: {e}") from None
    return mf


def _read_config(args: argparse.Namespace) -> Any:
    """The parsed ``--config`` file (None without one)."""
    return read_config(args.config) if args.config else None


def _with_options(spec: MissionSpecSettings, args: argparse.Namespace) -> MissionSpecSettings:
    """The mission settings with the command line's over them (a vehicle other than the
    config's drops the config's vehicle block and cost)."""
    changes: dict[str, Any] = {}
    if args.vehicle is not None:
        changes["vehicle"] = args.vehicle
        if spec.vehicle_config is not None and spec.vehicle_config.get("model") != args.vehicle:
            changes["vehicle_config"] = None
            changes["cost"] = None
    if args.default_radius is not None:
        changes["default_radius"] = args.default_radius
    if args.spec is not None:
        changes["spec_template"] = args.spec
    if args.horizon is not None:
        changes["horizon"] = args.horizon
    try:
        return dataclasses.replace(spec, **changes)
    except MissionSpecError as e:
        raise InputError(str(e)) from None


def _mission_lines(args: argparse.Namespace, mf: MissionFile, home: tuple[float, float, float],
                   scenario: MissionScenario) -> list[tuple[str, str]]:
    """The summary's lines on the mission: file, home, tasks, obstacles, spec, notes, vehicle."""
    lines: list[tuple[str, str]] = []
    lines.append(("mission", f"{args.mission_file} ({mf.format}): {len(mf.mission)} mission, {len(mf.fence)} fence, "
                             f"{len(mf.rally)} rally items"))
    where = " (from --home)" if args.home else (" (from the file)" if mf.home else " (from the config)")
    lines.append(("home", f"{home[0]:.7f}, {home[1]:.7f}, {home[2]:g} m" + where))
    tasks = ", ".join(f"{n} <- item {q} ({scenario.task_dwell[n]:g} s)" for n, q in scenario.task_items.items())
    lines.append(("tasks", tasks or "none"))
    obst = ", ".join(f"{n} <- fence {q[0]}-{q[-1]}" if q else f"{n} (moving)"
                     for n, q in scenario.obstacle_items.items())
    lines.append(("obstacles", obst or "none"))
    lines.append(("spec", scenario.spec_text))
    for note in list(mf.notes) + list(scenario.notes):
        lines.append(("note", note))
    model = scenario.vehicle
    lines.append(("vehicle", f"{model.name} ({model.n_states} states, {model.n_inputs} inputs), "
                             f"dt = {scenario.dt:g} s"))
    return lines


def _files(args: argparse.Namespace, lines: list[tuple[str, str]], result: PlanResult, scenario: MissionScenario,
           horizon_source: str, extra: dict[str, Any]) -> None:
    """Write the plan file and the plot that were asked for; their lines go to ``lines``."""
    if args.out:
        data = plan_file_json(result, scenario, mission_file=str(args.mission_file), horizon_source=horizon_source)
        data.update(extra)
        lines.append(("plan file", str(write_json(args.out, data))))
    if args.plot:
        if result.has_plan:
            lines.append(("plot", str(write_plot(scenario, result, args.plot))))
        else:
            lines.append(("plot", "not written: no plan"))


# --------------------------------------------------------------------------- as serve would fly it


def _plan_as_serve(args: argparse.Namespace, mf: MissionFile, home: tuple[float, float, float],
                   settings: ManagerSettings, lines: list[tuple[str, str]], horizon_source: str) -> int:
    """Plan with the mission manager's planner from home; print, write, return the exit code."""
    s = settings
    first = (f"staged first plan ({s.backend}), improved for at most {s.improve_time:g} s with {s.replan_backend}"
             if s.first_plan == "staged" else f"the MILP ({s.backend})")
    lines.append(("planner", f"as serve: {first}; flight margins {s.margin:g} m, velocity bounds derated to "
                             f"{100 * s.derate:g} %; time limit {s.time_limit:g} s"))
    if not args.quiet:
        eprint(f"planning as serve would fly it ({first}, margins {s.margin:g} m, time limit {s.time_limit:g} s) ...")
    items = (tuple(mf.mission), tuple(mf.fence), tuple(mf.rally))
    planner = MissionPlanner(s, telemetry=None, traffic_picture=lambda: None, epoch=lambda: None)
    t0 = time.perf_counter()
    pm: PlannedMission = planner.plan(items, tuple(home), (), np.zeros(2))
    took = time.perf_counter() - t0
    if pm.status == "refused":  # what the translation accepted, the encoder refused
        raise InputError(f"{args.mission_file}: {pm.message}")
    result = pm.plan
    if pm.planning is not None:
        n = pm.planning.horizon
        if s.spec.horizon is None and result is not None and result.backend.startswith("staged"):
            horizon_source = "staged"
        lines.append(("horizon", f"N = {n} steps ({n * pm.planning.dt:g} s, {horizon_source})"))
    if pm.ok:
        bound = "" if result.bound is None else f" (bound {result.bound:.6g}, gap {100 * (result.gap or 0):.2f}%)"
        lines.append(("status", f"{result.status}, {result.backend}, planned in {took:.2f} s, objective "
                                f"{result.objective:.6g}{bound}"))
        lines.append(("verified", result.verification.summary()))
    else:
        lines.append(("status", pm.message))
    if result is not None:
        _files(args, lines, result, pm.scenario, horizon_source,
               {"planner": "serve", "margin": s.margin, "derate": s.derate})
    elif args.out or args.plot:
        lines.append(("files", "none written: no plan"))
    print_summary(lines)

    if pm.ok:
        return EXIT_OK
    if pm.status == "infeasible":
        eprint(f"no plan: {pm.message}")
        return EXIT_INFEASIBLE
    if result is not None and result.has_plan and not result.verified:
        eprint(f"internal error: {pm.message}")
        return EXIT_INTERNAL
    eprint(pm.message)
    return EXIT_NO_PLAN


# --------------------------------------------------------------------------- the bare plan


def _plan_bare(args: argparse.Namespace, scenario: MissionScenario, lines: list[tuple[str, str]],
               horizon_source: str) -> int:
    """Plan the translated scenario as it is; print, write, return the exit code."""
    options = {k: getattr(args, k) if getattr(args, k) is not None else v for k, v in BARE_DEFAULTS.items()}
    try:
        plan_settings = PlanSettings(horizon=scenario.horizon, quiet=args.quiet, **options)
    except PlanSettingsError as e:
        raise InputError(str(e)) from None

    hint = None
    try:
        if args.find_horizon:
            if not args.quiet:
                eprint(f"searching the smallest horizon (feasibility solves of at most "
                       f"{plan_settings.time_limit:g} s) ...")
            t0 = time.perf_counter()
            search = search_horizon(scenario, dataclasses.replace(plan_settings, horizon=None),
                                    report=None if args.quiet else (lambda p: eprint(f"  probe {p}")))
            probes = " ".join(f"{p.horizon}:{ {'feasible': 'yes', 'infeasible': 'no'}.get(p.outcome, '?')}"
                              for p in search.probes)
            if search.horizon is None:
                lines.append(("horizon", f"no plan for any N up to {search.max_horizon} (probes {probes}; "
                                         f"{time.perf_counter() - t0:.1f} s)"))
                print_summary(lines)
                return EXIT_NO_PLAN if search.unknown else EXIT_INFEASIBLE
            claim = "the smallest" if search.proven else "smallest found (some smaller N timed out)"
            lines.append(("horizon", f"N = {search.horizon} ({search.horizon * scenario.dt:g} s), {claim}; "
                                     f"probes {probes}"))
            plan_settings.horizon = search.horizon
            scenario = scenario.with_horizon(search.horizon)
            hint = search.plan.x if search.plan is not None else None
            horizon_source = "search"
        else:
            lines.append(("horizon", f"N = {scenario.horizon} steps ({scenario.duration:g} s, {horizon_source})"))

        retries = RETRIES if horizon_source == "estimate" else 0
        while True:
            printer = ProgressPrinter(plan_settings.backend, enabled=not args.quiet)

            def on_built(enc, printer=printer) -> None:
                s = enc.model.summary()
                if not args.quiet:
                    eprint(f"MILP (N = {enc.problem.horizon}): {s['binaries']} binaries, {s['continuous']} "
                           f"continuous, {s['constraints']} constraints; solving with {plan_settings.backend} "
                           f"(time limit {plan_settings.time_limit:g} s) ...")
                printer.start()

            try:
                result = plan_scenario(scenario, plan_settings, progress=printer.update, on_built=on_built,
                                       hint=hint, stop_at_first=bool(args.first_plan))
            finally:
                printer.stop()
            if result.status != "infeasible" or retries == 0:
                break
            retries -= 1
            longer = 2 * scenario.horizon
            lines.append(("horizon", f"N = {scenario.horizon} is proven infeasible; the estimate was short, "
                                     f"retrying with N = {longer}"))
            scenario = scenario.with_horizon(longer)
            plan_settings.horizon = longer
    except EncodingError as e:
        raise InputError(f"the mission cannot be encoded: {e}") from None

    status = result.status
    if result.has_plan:
        lines.append(("status", f"{status}, {result.backend}, solve {result.solve_time:.2f} s, objective "
                                f"{result.objective:.6g}"))
        lines.append(("verified", result.verification.summary()))
    elif status == "infeasible":
        lines.append(("status", f"infeasible (proven by {result.backend} in {result.solve_time:.2f} s)"))
        for r in result.infeasible_reasons:
            lines.append(("reason", r))
    else:
        lines.append(("status", f"no plan within the time limit of {plan_settings.time_limit:g} s ({status})"))
    _files(args, lines, result, scenario, horizon_source, {"planner": "bare"})
    print_summary(lines)

    return plan_exit_code(result, plan_settings.time_limit, "mission")
