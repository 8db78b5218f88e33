"""``python -m mission_server bench``: the benchmark of :mod:`mission_server.simulation.bench`.

A line per cell on stderr while it runs (``--quiet``: none), then the markdown table and a
note on what the columns measure on stdout; ``--json FILE`` gets every figure. ``--receding``
runs the closed-loop section instead. Exit 0 when every cell ran and every plan verified
(``--receding``: every run satisfied its specification), 1 otherwise, 2 bad input.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
import time

from mission_server.commands.common import (
    BACKEND_NAMES,
    ENCODING_NAMES,
    eprint,
    gap,
    name_list,
    positive_float,
    positive_int,
    write_json,
)
from mission_server.planning.receding import IMPROVEMENTS
from mission_server.simulation.bench import (
    RECEDING_CONFIGS,
    BenchSettings,
    Cell,
    Job,
    format_receding_table,
    format_table,
    run_benchmark,
    run_receding_benchmark,
)
from mission_server.simulation.mission_bench import (
    MISSION_CASES,
    MissionRun,
    format_mission_table,
    run_mission_benchmark,
)

__all__ = ["add_bench_arguments", "run_bench"]


def add_bench_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``bench``."""
    p.description = ("Benchmark: model sizes, build time, time to the first verified plan and to the proven "
                     "optimum, beside the seed paper's times.")
    p.add_argument("--json", metavar="FILE", default=None, help="write all figures as JSON here")
    p.add_argument("--scenarios", nargs="+", metavar="NAME", default=None,
                   help="scenario names or files (default: every shipped scenario)")
    p.add_argument("--backends", type=name_list(BACKEND_NAMES), default=list(BACKEND_NAMES),
                   metavar="LIST", help="comma-separated backends (default scip,highs,cpsat)")
    p.add_argument("--encodings", type=name_list(ENCODING_NAMES), default=["default"],
                   metavar="LIST", help="comma-separated encodings (default: default; "
                                        "default,paper adds the comparison)")
    p.add_argument("--time-limit", type=positive_float, default=300.0, metavar="S",
                   help="time limit per solve, seconds (default 300)")
    p.add_argument("--gap", type=gap, default=0.01, metavar="G",
                   help="relative gap counted as the proven optimum (default 0.01)")
    p.add_argument("--threads", type=positive_int, default=2, metavar="K",
                   help="solver threads where supported (default 2)")
    p.add_argument("--quiet", action="store_true", help="no per-run lines on stderr")
    p.add_argument("--options", nargs="+", metavar="K=V[,K=V]", default=[""],
                   help="encoder option variants, one run each; '' is each encoding's default "
                        "(e.g. --options '' task_bound=off task_bound=cut)")
    p.add_argument("--receding", action="store_true",
                   help="run the receding-horizon section instead: closed-loop simulate per scenario "
                        "(quadrotor, double integrator), window 10/20/30, linear and nonlinear plant")
    p.add_argument("--improvement", choices=IMPROVEMENTS, default="background",
                   help="--receding: where each window's MILP runs, background (after the tick) or inline "
                        "(inside it); default background")
    p.add_argument("--missions", action="store_true",
                   help="run the missions section instead: generated QGC surveys (3-50 tasks, 10 m - 2 km) "
                        "planned as serve plans them, then their window replans; --time-limit per survey "
                        "(default there: 10 s up to 20 tasks over 500 m, 60 s beyond)")
    p.add_argument("--seeds", type=positive_int, default=1, metavar="N",
                   help="--missions: surveys per size (seeds 0..N-1, default 1)")
    p.add_argument("--plot", metavar="PNG", default=None, help="--missions: plot the time against the tasks here")
    p.add_argument("--fly", action="store_true",
                   help="--missions: also fly each survey of at most 900 s of flight with demo --mission (speedup 6)")


def run_bench(args: argparse.Namespace) -> int:
    """Run ``bench`` (module docstring); returns the exit code."""
    settings = BenchSettings(
        scenarios=args.scenarios,
        backends=args.backends,
        encodings=args.encodings,
        time_limit=args.time_limit,
        gap=args.gap,
        threads=args.threads,
        quiet=args.quiet,
        receding=args.receding,
        receding_improvement=args.improvement,
        options=list(args.options),
    )
    if settings.receding:
        return _run_receding(settings, args.json)
    if args.missions:
        return _run_missions(args)
    t_start = time.perf_counter()

    def started(paths: list[tuple[str, str]], jobs: list[Job]) -> None:
        nonlocal t_start
        t_start = time.perf_counter()
        if settings.quiet:
            return
        variants = ", ".join(repr(o) for o in (settings.options or [""]))
        eprint(f"bench: {len(jobs)} runs ({len(paths)} scenarios x {', '.join(settings.backends)} x "
                  f"{', '.join(settings.encodings)} x options {variants}), time limit "
                  f"{settings.time_limit:g} s per solve, gap {settings.gap:g}")

    def measured(i: int, n: int, cell: Cell) -> None:
        if settings.quiet:
            return
        limit = settings.time_limit
        if cell.error:
            what = f"ERROR {cell.error}"
        elif cell.status == "infeasible":
            what = f"infeasible, proven in {cell.solve_time_s:.2f} s"
        else:
            what = (f"{cell.status}, first verified plan {_seconds(cell.first_verified_plan_s, limit)} s, "
                    f"optimum {_seconds(cell.optimum_s, limit)} s, objective "
                    f"{'-' if cell.objective is None else f'{cell.objective:.4g}'}")
        eprint(f"[{i}/{n}] {cell.scenario} {cell.backend} {cell.encoding}: {what} (wall {cell.wall_s:.1f} s)")

    cells = run_benchmark(settings, json_path=args.json, on_start=started, on_cell=measured)
    print(format_table(cells, settings))
    print(f"\ntimes in seconds, solve only (build s apart); time limit {settings.time_limit:g} s per "
          f"solve, gap tolerance {settings.gap:g}; first verified plan: a solve stopping at the first "
          f"incumbent (with the task bound: the first plan of the proving run), then checked; optimum: a fresh "
          f"solve to the gap; paper s: the seed paper's "
          f"reported times (its machine and geometry); total {time.perf_counter() - t_start:.0f} s")
    sys.stdout.flush()
    bad = [c for c in cells if c.error or c.verified is False or c.first_verified is False]
    return 1 if bad else 0


def _run_receding(settings: BenchSettings, json_path: str | None) -> int:
    """``bench --receding``: 0 when every run satisfied its specification, else 1."""
    t_start = time.perf_counter()

    def started(paths: list[tuple[str, str]]) -> None:
        nonlocal t_start
        t_start = time.perf_counter()
        if not settings.quiet:
            eprint(f"bench --receding: {len(paths)} scenarios x windows {list(settings.receding_windows)} x "
                      f"{', '.join(f'{p} plant sigma {s:g} m' for p, s in RECEDING_CONFIGS)}; initial plan "
                      f"time limit {settings.time_limit:g} s")

    def flown(i: int, n: int, res: dict) -> None:
        if settings.quiet:
            return
        if res.get("error"):
            what = f"ERROR {res['error']}"
        else:
            runs = res.get("runs", [])
            what = (f"initial plan {res.get('plan_status')} ({res.get('plan_solve_s', 0):.1f} s), "
                    f"{sum(1 for r in runs if r.get('satisfied'))}/{len(runs)} runs satisfied")
        eprint(f"[{i}/{n}] {res['scenario']}: {what} (wall {res['wall_s']:.1f} s)")

    results = run_receding_benchmark(settings, json_path, on_start=started, on_result=flown)
    print(format_receding_table(results))
    print(f"\nclosed loop (mission_server.simulation.closed_loop): margin 0.1 m, deadline 0.8 dt per window "
          f"replan, full replan 10 s; window MILP {settings.receding_improvement}; latency = model build, "
          f"warm start and solve inside each tick (not the MILP after it); full-horizon plan: one solve "
          f"with the margins, time limit {settings.time_limit:g} s (its status in brackets); "
          f"total {time.perf_counter() - t_start:.0f} s")
    sys.stdout.flush()
    ok = all(not r.get("error") and r.get("runs") and all(x.get("satisfied") for x in r["runs"])
             for r in results)
    return 0 if ok else 1


def _run_missions(args: argparse.Namespace) -> int:
    """``bench --missions``: 0 when every survey got a verified plan, else 1."""
    limit = args.time_limit if args.time_limit != 300.0 else None  # None: each case's target
    cases = [dataclasses.replace(c, seed=seed) for c in MISSION_CASES for seed in range(args.seeds)]
    if not args.quiet:
        eprint(f"bench --missions: {len(cases)} generated surveys, "
               + (f"time limit {limit:g} s each" if limit is not None else "time limits 10 / 60 s (issue 18)")
               + (", flown by demo" if args.fly else ""))

    def done(i: int, n: int, run: MissionRun) -> None:
        if not args.quiet:
            what = f"verified plan in {run.seconds:.2f} s, cost {run.cost:.4g}, {run.steps} steps" if run.ok \
                else f"no plan ({run.message})"
            if run.planned_s is not None:
                what += f"; at the limit {run.planned_cost:.4g} in {run.planned_s:.2f} s"
            if run.flown is not None:
                what += f"; flown: {run.flown['outcome']}, {run.flown['tasks']}/{run.case.k} tasks"
            eprint(f"[{i}/{n}] {run.case.k} tasks, {run.case.size:g} m, seed {run.case.seed}: {what}")

    runs = run_mission_benchmark(cases, limit, progress=done, fly=args.fly)
    print(format_mission_table(runs, limit))
    if args.json:
        write_json(args.json, {"machine": platform.platform(), "time_limit_s": limit,
                               "runs": [dataclasses.asdict(r) for r in runs]})
    if args.plot:
        _plot_missions(runs, args.plot)
        eprint(f"plot {args.plot}")
    sys.stdout.flush()
    return 0 if all(r.ok and r.verified and (r.planned_s is None or r.planned_verified)
                   and (r.flown is None or r.flown["outcome"] == "complete") for r in runs) else 1


def _plot_missions(runs: list[MissionRun], path: str) -> None:
    """Time to the first verified plan against the number of tasks (one point per survey)."""
    import matplotlib  # noqa: PLC0415 - only for --plot

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(figsize=(6, 4))
    for size in sorted({r.case.size for r in runs}):
        rs = [r for r in runs if r.case.size == size and r.ok]
        ax.scatter([r.case.k for r in rs], [r.seconds for r in rs], label=f"{size:g} m")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ks = sorted({r.case.k for r in runs})
    ax.set_xticks(ks, [str(k) for k in ks])
    ax.set_xticks([], minor=True)
    ax.set_xlabel("tasks")
    ax.set_ylabel("first verified plan (s)")
    ax.legend(title="square")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _seconds(x: float | None, limit: float) -> str:
    """A time of the progress line: two decimals, ``>= limit`` when not reached."""
    return f"{x:.2f}" if x is not None else f">= {limit:g}"
