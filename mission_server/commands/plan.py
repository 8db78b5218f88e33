"""``python -m mission_server plan [SCENARIO]``: plan one scenario over its full horizon.

Prints a summary on stdout (scenario, MILP sizes, status, objective, bound and gap, times,
the independent verification, the files written) and the solver's progress on stderr;
``--out`` writes the plan file (FORMAT.md's keys), ``--plot`` the plot.
``--find-horizon`` first searches the smallest horizon with a plan
(:func:`~mission_server.planning.planner.search_horizon`), then plans with it.

Exit codes: 0 a verified plan was found; 1 internal error (a plan failed its independent
verification, or the solver crashed); 2 bad input (scenario file, arguments, specification;
a message on stderr, no traceback); 3 proven infeasible; 4 no plan within the time limit.
"""

from __future__ import annotations

import argparse
import time

from encoders.solvers.backends import BackendError, get_backend
from mission_server.commands.common import (
    BACKEND_NAMES,
    DEFAULT_SCENARIO,
    ENCODING_NAMES,
    EXIT_INFEASIBLE,
    EXIT_INTERNAL,
    EXIT_NO_PLAN,
    ProgressPrinter,
    eprint,
    fmt_num,
    fmt_pct,
    fmt_s,
    gap,
    load_scenario,
    plan_exit_code,
    positive_float,
    positive_int,
    print_summary,
    write_json,
    write_plot,
)
from mission_server.planning.planner import PlanSettings, plan_scenario, search_horizon

__all__ = ["add_plan_arguments", "run_plan"]


def add_plan_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``plan``."""
    p.description = "Plan one scenario over its full horizon and check the plan independently."
    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO,
                   help=f"scenario file, or the name of a shipped scenario (default {DEFAULT_SCENARIO})")
    p.add_argument("--backend", default="scip", choices=BACKEND_NAMES, help="MILP solver (default scip)")
    p.add_argument("--encoding", default="default", choices=ENCODING_NAMES,
                   help="MILP encoding: default (polarity) or paper (the seed paper's reference)")
    p.add_argument("--task-bound", default=None, choices=("off", "cut", "prove"),
                   help="task-structure lower bound (encoders.bounds.search): prove (the default encoding's "
                        "default: bound, restricted MILP, then the MILP with the cut), cut, or off")
    p.add_argument("--time-limit", type=positive_float, default=300.0, metavar="S",
                   help="solver time limit in seconds, per solve (default 300)")
    p.add_argument("--gap", type=gap, default=0.01, metavar="G",
                   help="relative optimality gap at which to stop (default 0.01)")
    p.add_argument("--threads", type=positive_int, default=2, metavar="K",
                   help="solver threads where supported (default 2)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--horizon", type=positive_int, default=None, metavar="N",
                       help="number of steps N (default: the scenario's)")
    group.add_argument("--find-horizon", action="store_true",
                       help="search the smallest horizon with a plan (doubling, then bisection), "
                            "then plan with it")
    p.add_argument("--out", metavar="plan.json", default=None, help="write the plan file here")
    p.add_argument("--plot", metavar="plan.png", default=None, help="write the plot here")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def run_plan(args: argparse.Namespace) -> int:
    """Run ``plan`` (module docstring); returns the exit code."""
    scenario = load_scenario(args.scenario)
    settings = PlanSettings(backend=args.backend, encoding=args.encoding, time_limit=args.time_limit,
                            gap=args.gap, threads=args.threads, horizon=args.horizon, quiet=args.quiet,
                            task_bound=getattr(args, "task_bound", None))
    lines: list[tuple[str, str]] = []
    model = scenario.vehicle
    lines.append(("scenario", f"{scenario.name}  ({scenario.source})"))
    lines.append(("", f"{model.name} ({model.n_states} states, {model.n_inputs} inputs), "
                      f"dt = {scenario.dt:g} s, spec: {scenario.spec_text}"))
    hint = None
    if args.find_horizon:
        if not args.quiet:
            eprint(f"searching the smallest horizon ({settings.backend}, feasibility solves of at most "
                   f"{settings.time_limit:g} s each) ...")
        t0 = time.perf_counter()
        search = search_horizon(scenario, settings,
                                report=None if args.quiet else (lambda p: eprint(f"  probe {p}")))
        took = time.perf_counter() - t0
        marks = {"feasible": "yes", "infeasible": "no"}
        probes = " ".join(f"{p.horizon}:{marks.get(p.outcome, '?')}" for p in search.probes)
        if search.horizon is None:
            lines.append(("horizon", f"no plan found for any N up to {search.max_horizon} "
                                     f"(probes {probes}: yes = plan, no = proven infeasible, "
                                     f"? = unknown; {took:.1f} s)"))
            if args.out or args.plot:
                lines.append(("files", "none written: no horizon with a plan"))
            print_summary(lines)
            if search.unknown:
                eprint(f"no plan found: the probes at N = {', '.join(map(str, search.unknown))} "
                       f"reached the time limit ({settings.time_limit:g} s) without a plan or a proof")
                return EXIT_NO_PLAN
            eprint(f"no plan: every horizon up to {search.max_horizon} is infeasible")
            return EXIT_INFEASIBLE
        below = [n for n in search.unknown if n < search.horizon]
        claim = ("the smallest" if search.proven
                 else f"smallest found, not proven: no answer at N = {', '.join(map(str, below))}")
        lines.append(("horizon", f"N = {search.horizon} ({search.horizon * scenario.dt:g} s), {claim}; "
                                 f"lower bound {search.lower_bound}, probes {probes} "
                                 f"(yes = plan, no = proven infeasible, ? = unknown); search {took:.1f} s"))
        settings.horizon = search.horizon
        hint = search.plan.x if search.plan is not None else None

    printer = ProgressPrinter(settings.backend, enabled=not args.quiet,
                              reports=get_backend(settings.backend).supports_callbacks)

    def on_built(enc) -> None:
        s = enc.model.summary()
        if not args.quiet:
            eprint(f"MILP ({settings.encoding} encoding, N = {enc.problem.horizon}): {s['binaries']} binaries, "
                   f"{s['continuous']} continuous, {s['constraints']} constraints, built in "
                   f"{enc.build_time:.2f} s; solving with {settings.backend} "
                   f"(time limit {settings.time_limit:g} s, gap {settings.gap:g}) ...")
        printer.start()

    try:
        result = plan_scenario(scenario, settings, progress=printer.update, on_built=on_built, hint=hint)
    except BackendError as exc:  # the solver refused the model or crashed: no plan, exit 1
        lines.append(("status", f"solver error ({settings.backend})"))
        print_summary(lines)
        eprint(f"error: {exc}")
        return EXIT_INTERNAL
    finally:
        printer.stop()

    N = result.horizon
    m = result.model
    if not args.find_horizon:
        lines.append(("horizon", f"N = {N} steps ({N * scenario.dt:g} s)"))
    lines.append(("MILP", f"{m['binaries']} binaries, {m['continuous']} continuous, {m['constraints']} "
                          f"constraints ({result.encoding} encoding, built in {result.build_time:.2f} s)"))
    status = result.status
    if result.has_plan:
        how = "optimal (gap within the tolerance)" if status == "optimal" else "feasible (time limit reached)"
        lines.append(("status", f"{how}, {result.backend}, solve {result.solve_time:.2f} s, "
                                f"first plan after {fmt_s(result.time_to_first)}"))
        lines.append(("objective", f"{fmt_num(result.objective)}  (bound {fmt_num(result.bound)}, "
                                   f"gap {fmt_pct(result.gap)})"))
        if result.subset_only:  # the MILP searched a subset of the model's motions (FORMAT.md)
            lines.append(("subset", f"bound {fmt_num(result.subset_bound)}, gap {fmt_pct(result.subset_gap)}: "
                                    "valid only for the motions the encoder searched"))
        lines.append(("verified", result.verification.summary()))
    elif status == "infeasible":
        lines.append(("status", f"infeasible: proven by {result.backend} in {result.solve_time:.2f} s"))
        for r in result.infeasible_reasons:
            lines.append(("reason", r))
    else:
        lines.append(("status", f"no plan within the time limit of {settings.time_limit:g} s "
                                f"({result.backend}, status {status})"))
    if args.out:
        path = write_json(args.out, result.to_json())
        lines.append(("plan file", str(path)))
    if args.plot:
        if result.has_plan:
            lines.append(("plot", str(write_plot(scenario, result, args.plot))))
        else:
            lines.append(("plot", "not written: no plan"))
    print_summary(lines)

    return plan_exit_code(result, settings.time_limit, "problem", written=bool(args.out))
