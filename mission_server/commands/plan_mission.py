"""``python -m mission_server plan-mission FILE``: plan a mission file without flying it.

::

    python -m mission_server plan-mission ws1.plan [--home LAT,LON,ALT] [--fence FENCEFILE]
        [--ordered] [--vehicle quadrotor|car|double_integrator] [--horizon N | --find-horizon]
        [--time-limit S] [--first-plan] [--backend scip|highs|cpsat] [--config server.yaml]
        [--out plan.json] [--plot plan.png] [--scenario-out mission.yaml] [--quiet]

Loads the file (:mod:`mission_server.missions.files`: a QGroundControl .plan, or a QGC WPL 110
file with ``--fence`` for its fence / rally file), checks every plan as the server checks an
upload (:func:`~mission_server.missions.items.validate_plan`), builds the scenario
(:func:`~mission_server.missions.translation.mission_to_scenario`), plans it
(:func:`~mission_server.planning.planner.plan_scenario`) and writes the plan file: FORMAT.md's keys,
the planner's extras, and

* ``"tasks"``: {task region: mission item seq}
* ``"global_positions"``: [[lat, lon], ...], one per sample (the positions through the local
  frame around home); ``"home"``: [lat, lon, alt]
* ``"spec"``: the specification planned, ``"mission_file"``, ``"horizon_source"``
  (``option`` / ``config`` / ``search`` / ``estimate``).

``--home`` wins over the file's home (a .plan's plannedHomePosition, a WPL item 0); one of
them is needed. ``--config`` reads the ``mission_spec`` section of a YAML file (settings and
``moving_obstacles``, see :func:`~mission_server.missions.translation.parse_mission_config`); the
options given on the command line win over it. Without ``--horizon`` the horizon is the
config's, else :func:`~mission_server.missions.translation.estimate_horizon`'s (when the solver proves an
estimated horizon infeasible, it is doubled and the mission planned again, at most twice);
``--find-horizon`` searches the smallest one with a plan instead (several MILP solves).
``--first-plan`` stops at the first plan (a feasibility solve) instead of optimising.

Exit codes (as ``plan``): 0 a verified plan; 1 internal error (a plan failed verification);
2 bad input (file, home, mission, options); 3 proven infeasible; 4 no plan within the time limit.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["add_plan_mission_arguments", "run_plan_mission", "parse_home", "plan_file_json"]

EXIT_OK, EXIT_INTERNAL, EXIT_BAD_INPUT, EXIT_INFEASIBLE, EXIT_NO_PLAN = 0, 1, 2, 3, 4
VEHICLES = ("quadrotor", "car", "double_integrator")
BACKENDS = ("scip", "highs", "cpsat")
RETRIES = 2  # an estimated horizon proven infeasible is doubled at most this many times


def _eprint(*parts: object) -> None:
    print(*parts, file=sys.stderr, flush=True)


def parse_home(text: str) -> tuple[float, float, float]:
    """``"LAT,LON,ALT"`` (or ``"LAT,LON"``, altitude 0) -> (lat, lon, alt); ValueError if bad."""
    parts = [t.strip() for t in str(text).split(",")]
    if len(parts) not in (2, 3):
        raise ValueError(f"expected LAT,LON,ALT (degrees, degrees, metres), got {text!r}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"expected numbers LAT,LON,ALT, got {text!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"LAT,LON,ALT must be finite, got {text!r}")
    if not -90 <= vals[0] <= 90 or not -180 <= vals[1] <= 180:
        raise ValueError(f"latitude must be in [-90, 90] and longitude in [-180, 180], got {text!r}")
    if len(vals) == 2:
        vals.append(0.0)
    return (vals[0], vals[1], vals[2])


def _home_arg(text: str) -> tuple[float, float, float]:
    try:
        return parse_home(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive whole number, got {text!r}")
    return v


def _gap(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 <= v < 1:
        raise argparse.ArgumentTypeError(f"expected a relative gap in [0, 1), got {text!r}")
    return v


def add_plan_mission_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``plan-mission`` (see the module docstring)."""
    p.description = "Plan a mission file (QGroundControl .plan or QGC WPL 110) without flying it."
    p.add_argument("mission_file", metavar="FILE", help="mission file: .plan (JSON) or QGC WPL 110")
    p.add_argument("--home", type=_home_arg, default=None, metavar="LAT,LON,ALT",
                   help="home position (origin of the local frame, start of the vehicle); "
                        "default: the file's home")
    p.add_argument("--fence", metavar="FENCEFILE", default=None,
                   help="fence file in QGC WPL syntax (items 5001-5004, rally points 5100)")
    p.add_argument("--wpl-home", choices=("auto", "yes", "no"), default="auto",
                   help="WPL files: is item 0 the home position? (default auto: when it has the "
                        "Mission Planner home form)")
    p.add_argument("--config", metavar="YAML", default=None,
                   help="configuration file whose mission_spec section gives the settings and moving obstacles")
    p.add_argument("--ordered", action="store_true", default=None,
                   help="keep the upload order: each task not entered before the previous one was")
    p.add_argument("--vehicle", choices=VEHICLES, default=None, help="vehicle model (default quadrotor)")
    p.add_argument("--default-radius", type=_positive_float, default=None, metavar="M",
                   help="task radius when an item gives 0 (default 1.0 m)")
    p.add_argument("--spec", metavar="TEMPLATE", default=None,
                   help="specification template over T1.., O1.., M1.., RALLY, HOME and {tasks} {avoid} {end} "
                        "{order} {default}")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--horizon", type=_positive_int, default=None, metavar="N",
                       help="number of steps N (default: the config's, else an estimate from distances)")
    group.add_argument("--find-horizon", action="store_true",
                       help="search the smallest horizon with a plan, then plan with it")
    p.add_argument("--first-plan", action="store_true",
                   help="stop at the first (verified) plan instead of optimising (a feasibility solve)")
    p.add_argument("--backend", default="scip", choices=BACKENDS, help="MILP solver (default scip)")
    p.add_argument("--encoding", default="default", choices=("default", "paper"), help="MILP encoding")
    p.add_argument("--time-limit", type=_positive_float, default=300.0, metavar="S",
                   help="solver time limit per solve, seconds (default 300)")
    p.add_argument("--gap", type=_gap, default=0.01, metavar="G", help="relative gap (default 0.01)")
    p.add_argument("--threads", type=_positive_int, default=2, metavar="K", help="solver threads (default 2)")
    p.add_argument("--out", metavar="plan.json", default=None, help="write the plan file here")
    p.add_argument("--plot", metavar="plan.png", default=None, help="write the plot here")
    p.add_argument("--scenario-out", metavar="mission.yaml", default=None,
                   help="write the scenario built from the mission (FORMAT.md YAML) here")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


class _BadInput(Exception):
    pass


def _settings(args: argparse.Namespace):
    from mission_server.missions.translation import MissionSpecError, parse_mission_config

    data: Any = None
    if args.config:
        from mission_server.planning.scenario import ScenarioError, read_yaml

        try:
            data, _ = read_yaml(args.config, "config")  # size, UTF-8, depth and alias limits
        except ScenarioError as e:
            raise _BadInput(str(e)) from None
    try:
        settings, obstacles = parse_mission_config(data, str(args.config or "config"))
        changes: dict[str, Any] = {}
        if args.ordered:
            changes["ordered"] = True
        if args.vehicle is not None:
            changes["vehicle"] = args.vehicle
            if settings.vehicle_config is not None and settings.vehicle_config.get("model") != args.vehicle:
                changes["vehicle_config"] = None
                changes["cost"] = None
        if args.default_radius is not None:
            changes["default_radius"] = args.default_radius
        if args.spec is not None:
            changes["spec_template"] = args.spec
        if args.horizon is not None:
            changes["horizon"] = args.horizon
        return dataclasses.replace(settings, **changes), obstacles
    except MissionSpecError as e:
        raise _BadInput(str(e)) from None


def plan_file_json(result, scenario, *, mission_file: str = "", horizon_source: str = "") -> dict[str, Any]:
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


def _write_json(path: str, data: dict) -> Path:
    out = Path(path)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    except OSError as exc:
        raise _BadInput(f"{path}: cannot write: {exc.strerror or exc}") from None
    return out


def _summary(lines: list[tuple[str, str]]) -> None:
    width = max(len(k) for k, _ in lines) + 2
    for k, v in lines:
        print(f"{k:<{width}}{v}")
    sys.stdout.flush()


def run_plan_mission(args: argparse.Namespace) -> int:
    """Run ``plan-mission`` (see the module docstring); returns the exit code."""
    try:
        return _run(args)
    except _BadInput as e:
        _eprint(f"error: {e}")
        return EXIT_BAD_INPUT


def _run(args: argparse.Namespace) -> int:
    from mission_server.commands.cli import ProgressPrinter, write_plot
    from mission_server.missions.files import MissionFileError, load_mission_file
    from mission_server.missions.items import ItemError, MissionType, validate_plan
    from mission_server.missions.translation import MissionSpecError, mission_to_scenario
    from mission_server.planning.planner import PlanSettings, PlanSettingsError, plan_scenario, search_horizon
    from encoders.encoding.problem import EncodingError

    try:
        mf = load_mission_file(args.mission_file, args.fence, wpl_home=args.wpl_home)
    except MissionFileError as e:
        raise _BadInput(str(e)) from None
    home = args.home or mf.home
    if home is None:
        raise _BadInput(f"{args.mission_file}: the file has no home position; give --home LAT,LON,ALT")
    for mt in MissionType:
        try:
            validate_plan(mf.items(mt), mt)
        except ItemError as e:
            raise _BadInput(f"{args.mission_file}: {mt.name.lower()} plan: {e}") from None
    settings, cfg_obstacles = _settings(args)
    obstacles = tuple(mf.moving_obstacles) + tuple(cfg_obstacles)
    try:
        scenario = mission_to_scenario(mf.mission, mf.fence, mf.rally, home, settings, obstacles,
                                       name=Path(args.mission_file).stem)
    except MissionSpecError as e:
        raise _BadInput(f"{args.mission_file}: {e}") from None
    if args.horizon is not None:
        horizon_source = "option"
    elif settings.horizon is not None:
        horizon_source = "config"
    else:
        horizon_source = "estimate"

    lines: list[tuple[str, str]] = []
    lines.append(("mission", f"{args.mission_file} ({mf.format}): {len(mf.mission)} mission, {len(mf.fence)} fence, "
                             f"{len(mf.rally)} rally items"))
    lines.append(("home", f"{home[0]:.7f}, {home[1]:.7f}, {home[2]:g} m" +
                          (" (from --home)" if args.home else " (from the file)")))
    tasks = ", ".join(f"{n} <- item {q} ({scenario.task_dwell[n]:g} s)" for n, q in scenario.task_items.items())
    lines.append(("tasks", tasks or "none"))
    obst = ", ".join(f"{n} <- fence {q[0]}-{q[-1]}" if q else f"{n} (moving)"
                     for n, q in scenario.obstacle_items.items())
    lines.append(("obstacles", obst or "none"))
    lines.append(("spec", scenario.spec_text))
    for note in list(mf.notes) + list(scenario.notes):
        lines.append(("note", note))
    model = scenario.vehicle
    lines.append(("vehicle", f"{model.name} ({model.n_states} states, {model.n_inputs} inputs), dt = {scenario.dt:g} s"))

    if args.scenario_out:
        try:
            Path(args.scenario_out).parent.mkdir(parents=True, exist_ok=True)
            Path(args.scenario_out).write_text(scenario.to_yaml(), encoding="utf-8")
        except OSError as e:
            raise _BadInput(f"{args.scenario_out}: cannot write: {e.strerror or e}") from None
        lines.append(("scenario", args.scenario_out))

    try:
        plan_settings = PlanSettings(backend=args.backend, encoding=args.encoding, time_limit=args.time_limit,
                                     gap=args.gap, threads=args.threads, horizon=scenario.horizon, quiet=args.quiet)
    except PlanSettingsError as e:
        raise _BadInput(str(e)) from None

    hint = None
    try:
        if args.find_horizon:
            if not args.quiet:
                _eprint(f"searching the smallest horizon (feasibility solves of at most {args.time_limit:g} s) ...")
            t0 = time.perf_counter()
            search = search_horizon(scenario, dataclasses.replace(plan_settings, horizon=None),
                                    report=None if args.quiet else (lambda p: _eprint(f"  probe {p}")))
            probes = " ".join(f"{p.horizon}:{ {'feasible': 'yes', 'infeasible': 'no'}.get(p.outcome, '?')}"
                              for p in search.probes)
            if search.horizon is None:
                lines.append(("horizon", f"no plan for any N up to {search.max_horizon} (probes {probes}; "
                                         f"{time.perf_counter() - t0:.1f} s)"))
                _summary(lines)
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
                    _eprint(f"MILP (N = {enc.problem.horizon}): {s['binaries']} binaries, {s['continuous']} "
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
        raise _BadInput(f"the mission cannot be encoded: {e}") from None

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
    if args.out:
        data = plan_file_json(result, scenario, mission_file=str(args.mission_file), horizon_source=horizon_source)
        lines.append(("plan file", str(_write_json(args.out, data))))
    if args.plot:
        if result.has_plan:
            lines.append(("plot", str(write_plot(scenario, result, args.plot))))
        else:
            lines.append(("plot", "not written: no plan"))
    _summary(lines)

    if result.has_plan and not result.verified:
        _eprint("internal error: plan failed verification: " + "; ".join(result.verification.problems))
        return EXIT_INTERNAL
    if result.has_plan:
        return EXIT_OK
    if status == "infeasible":
        _eprint("no plan: the mission is infeasible" +
                (": " + "; ".join(result.infeasible_reasons) if result.infeasible_reasons else ""))
        return EXIT_INFEASIBLE
    _eprint(f"no plan within the time limit ({plan_settings.time_limit:g} s)")
    return EXIT_NO_PLAN


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (``python -m mission_server.commands.plan_mission``) until cli.py lists the command."""
    parser = argparse.ArgumentParser(prog="python -m mission_server plan-mission")
    add_plan_mission_arguments(parser)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0) if isinstance(exc.code, int) else EXIT_BAD_INPUT
    return run_plan_mission(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
