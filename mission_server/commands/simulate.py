"""``python -m mission_server simulate SCENARIO``: fly a scenario in closed loop.

The closed loop of :mod:`mission_server.simulation.closed_loop` (receding-horizon planner,
tracking controller, plant): one line per replanning tick on stderr (``--quiet``: none), a
summary on stdout, the run file (``--out``) and the plot of the flown trajectory with the
true obstacles (``--plot``).

Exit codes: 0 the flown trajectory satisfies the spec, 5 it does not, 1 internal error (the
initial plan failed its verification), 2 bad input, 3 the initial plan is infeasible, 4 no
initial plan within the time limit.
"""

from __future__ import annotations

import argparse

from mission_server.commands.common import (
    BACKEND_NAMES,
    EXIT_INFEASIBLE,
    EXIT_INTERNAL,
    EXIT_NO_PLAN,
    EXIT_OK,
    EXIT_VIOLATED,
    InputError,
    eprint,
    finite_float,
    load_scenario,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
    print_summary,
    write_json,
)
from mission_server.planning.receding import IMPROVEMENTS, ReplanRecord, describe_improvement
from mission_server.simulation.closed_loop import (
    PLANTS,
    SimulateSettings,
    SimulateSettingsError,
    initial_plan,
    plot_result,
    run_closed_loop,
)

__all__ = ["add_simulate_arguments", "run_simulate"]


def add_simulate_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``simulate``."""
    p.description = ("Fly a scenario in closed loop: receding-horizon planner, LQR tracking "
                     "controller, plant; check the flown trajectory against the spec.")
    p.epilog = ("exit codes: 0 the flown trajectory satisfies the spec, 5 it does not, 1 internal "
                "error, 2 bad input, 3 the initial plan is infeasible, 4 no initial plan within "
                "the time limit")
    p.add_argument("scenario", help="scenario file, or the name of a shipped scenario")
    p.add_argument("--window", type=positive_int, default=20, metavar="W",
                   help="replanning window, steps (default 20)")
    p.add_argument("--replan-every", type=positive_int, default=1, metavar="K",
                   help="replan every K steps (default 1)")
    p.add_argument("--plant", choices=PLANTS, default="linear",
                   help="linear: the scenario's model; nonlinear: the full model (default linear)")
    p.add_argument("--disturbance", type=non_negative_float, default=0.0, metavar="SIGMA",
                   help="std. dev. (m) of the Gaussian position disturbance per step; nonlinear "
                        "plant: also SIGMA m/s on the planar velocities (default 0)")
    p.add_argument("--obstacle-drift", type=finite_float, default=0.0, metavar="V",
                   help="m/s added to each moving obstacle's velocity, perpendicular to it "
                        "(to its left; negative: right); the planner learns it at its next tick")
    p.add_argument("--seed", type=non_negative_int, default=0, metavar="S", help="random seed (default 0)")
    p.add_argument("--backend", default="scip", choices=BACKEND_NAMES, help="MILP solver (default scip)")
    p.add_argument("--time-limit", type=positive_float, default=60.0, metavar="S",
                   help="time limit of the initial full-horizon plan, seconds (default 60)")
    p.add_argument("--deadline", type=positive_float, default=None, metavar="S",
                   help="deadline of each window replan, seconds (default 0.8 dt)")
    p.add_argument("--margin", type=non_negative_float, default=0.1, metavar="M",
                   help="planned inset into regions and clearance from obstacles, m (default 0.1)")
    p.add_argument("--improvement", choices=IMPROVEMENTS, default="background",
                   help="where each window's MILP runs: background (after the tick, which flies its warm "
                        "point; what it finds starts the next tick) or inline (inside the tick); default "
                        "background")
    p.add_argument("--nominal-within", type=non_negative_float, default=None, metavar="M",
                   help="start a window from the plan's own state while the vehicle is within M m of its plan "
                        "(as the mission manager does with its margin; default: always from the measured state)")
    p.add_argument("--car-model", choices=("unicycle", "car"), default="unicycle",
                   help="a car scenario on the nonlinear plant (the exact unicycle) is planned as: unicycle, "
                        "the exact model it drives (default), or car, the seed paper's linearization")
    p.add_argument("--out", metavar="run.json", default=None, help="write the run file here")
    p.add_argument("--plot", metavar="run.png", default=None, help="write the plot here")
    p.add_argument("--quiet", action="store_true", help="no per-tick progress on stderr")


def run_simulate(args: argparse.Namespace) -> int:
    """Run ``simulate`` (module docstring); returns the exit code."""
    scenario = load_scenario(args.scenario)
    if args.plant == "nonlinear" and args.car_model == "unicycle" and scenario.vehicle.name == "car":
        scenario = scenario.as_exact_unicycle()  # plan what the plant drives (--car-model car: the paper's)
        if not args.quiet:
            eprint(f"{scenario.name}: the car is planned as the exact unicycle it drives (--car-model car: "
                   "the seed paper's linearization)")
    try:
        settings = SimulateSettings(
            window=args.window, replan_every=args.replan_every, plant=args.plant,
            disturbance=args.disturbance, obstacle_drift=args.obstacle_drift, seed=args.seed,
            backend=args.backend, time_limit=args.time_limit, deadline=args.deadline,
            margin=args.margin, nominal_within=args.nominal_within, improvement=args.improvement,
        )
    except SimulateSettingsError as exc:
        raise InputError(str(exc)) from None
    N = scenario.horizon
    if not args.quiet:
        eprint(f"{scenario.name}: initial full-horizon plan ({settings.backend}, margin "
               f"{settings.margin:g} m, time limit {settings.time_limit:g} s) ...")
    plan = initial_plan(scenario, settings)
    if not args.quiet:
        eprint(f"initial plan: {plan.status}, objective {plan.objective}, {plan.solve_time:.1f} s")
    if not plan.has_plan:
        if plan.status == "infeasible":
            eprint("no initial plan: the problem is infeasible"
                   + (": " + "; ".join(plan.infeasible_reasons) if plan.infeasible_reasons else ""))
            return EXIT_INFEASIBLE
        eprint(f"no initial plan within the time limit ({settings.time_limit:g} s)")
        return EXIT_NO_PLAN
    if not plan.verified:
        eprint("internal error: the initial plan failed verification: "
               + "; ".join(plan.verification.problems))
        return EXIT_INTERNAL

    def tick(k: int, rec: ReplanRecord) -> None:
        if args.quiet:
            return
        mark = "accepted" if rec.accepted else ("plan still valid" if rec.plan_still_valid else "kept last plan")
        msg = f"  ({rec.message})" if rec.message and not rec.accepted and not rec.plan_still_valid else ""
        eprint(f"step {k:3d}/{N}  t = {k * scenario.dt:6.2f} s  {rec.kind:6s} {rec.status:10s} {mark:16s} "
               f"latency {1000 * rec.latency:7.1f} ms{msg}")

    result = run_closed_loop(scenario, settings, plan=plan, progress=tick)
    lat = result.latency
    lines = [
        ("scenario", f"{scenario.name}  ({scenario.source})"),
        ("closed loop", f"window {settings.window}, replan every {settings.replan_every}, {settings.plant} "
                        f"plant, disturbance {settings.disturbance:g} m, obstacle drift "
                        f"{settings.obstacle_drift:g} m/s, seed {settings.seed}"),
        ("initial plan", f"{plan.status}, objective {plan.objective:.4g}, solve {plan.solve_time:.1f} s "
                         f"(margin {settings.margin:g} m)"),
        ("replans", f"{len(result.replans)} ticks: {result.accepted_replans} new plans accepted "
                    f"({result.count('window')} window, {result.count('full')} full), "
                    f"{result.count('still_valid')} on the plan with no cheaper one, "
                    f"{result.count('fallback')} without a new plan (flew on the last one); "
                    f"{result.count('full_attempts')} full replans tried"),
        ("latency", f"p50 {1000 * lat['p50']:.1f} ms, p95 {1000 * lat['p95']:.1f} ms, max "
                    f"{1000 * lat['max']:.1f} ms (control period {1000 * scenario.dt:g} ms)"),
        *([("window MILP", after)] if (after := describe_improvement(result.replans)) else []),
        ("cost", f"flown {result.flown_cost:.4g}, initial plan {plan.objective:.4g}"),
        ("verdict", f"{'satisfied' if result.satisfied else 'VIOLATED'} (robustness "
                    f"{result.robustness:.4g} m; inside the workspace: "
                    f"{'yes' if result.inside_workspace else 'NO'})"),
    ]
    if result.prediction_update_step is not None:
        lines.insert(4, ("predictions", f"true obstacle velocities given to the planner at step "
                                        f"{result.prediction_update_step}"))
    if args.out:
        lines.append(("run file", str(write_json(args.out, result.to_json()))))
    if args.plot:
        try:
            lines.append(("plot", str(plot_result(scenario, result, args.plot))))
        except OSError as exc:
            raise InputError(f"{args.plot}: cannot write the plot: {exc.strerror or exc}") from None
    print_summary(lines)
    return EXIT_OK if result.satisfied else EXIT_VIOLATED
