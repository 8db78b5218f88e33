"""The benchmark (not a test): ``python -m mission_server bench``.

For every scenario, backend and encoding (one *cell*), in a fresh subprocess (multiprocessing
``spawn``, so a crash or a hang of a solver cannot take the bench down; a wall-clock guard of
2 x time limit + 120 s kills a hung cell):

1. build the MILP: binaries, continuous variables, constraints, build time;
2. a feasibility solve that stops at the first incumbent, whose plan is then checked by
   :func:`mission_server.planning.verification.check_plan`: *time to the first verified plan* (solve
   time; not counted when the plan fails its check). With ``task_bound=prove`` (the default
   encoding's default) it is the first plan of step 3's run instead (the restricted MILP's,
   checked the same way), since that is the first plan ``plan`` gives;
3. a fresh optimising solve to the relative gap (default 1%): *time to the proven optimum*
   when the solver stops with gap <= tolerance, else ">= limit"; objective and gap of the
   best plan, which is verified too. Skipped when step 2 proved infeasibility, or found no
   plan within the limit.

The markdown table (:func:`format_table`, printed by :mod:`mission_server.commands.bench`) has
the seed paper's times beside ours (YALMIP + CPLEX on a 3.4 GHz machine; its own geometry) and, when
both encodings run, the ratio of the paper encoding's time to the default's (a time limit counts
as at least the limit: ">= x").
``--json FILE`` gets every figure, rewritten after each cell.

**Encoder options** (``BenchSettings.options``): each entry is one variant of the encoder
options, ``key=value`` pairs separated by commas (keys of
:class:`encoders.encoding.problem.EncoderOptions`, e.g. ``task_bound=prove`` or
``task_bound=cut,task_bound_time=20``; the empty string is the plain encoding). Every
encoding runs once per variant; the cell is labelled ``encoding+variant``. With
``task_bound=prove`` step 3 is :func:`encoders.bounds.decomposition.solve_with_task_bound`
(its time includes the bound's branch and bound); with ``task_bound=cut`` the bound is computed
while encoding (the build time includes it). Each cell also records the MILP's root LP bound.
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing as mp
import os
import platform
import time
import traceback
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from importlib.metadata import version
from pathlib import Path
from typing import Any

from encoders.bounds.decomposition import encode_with_task_bound
from encoders.encoding.problem import EncoderOptions, EncodingError
from encoders.solvers.backends import BackendError, SolveSettings, get_backend, solve_lp_relaxation
from mission_server.planning.planner import PlanSettings, first_hint, plan_result, solve_encoding
from mission_server.planning.scenario import embedded_scenario_names, load_scenario, resolve_scenario
from mission_server.planning.strategies import (
    TASK_BOUND,
    choose_strategy,
    needs_guide,
    run_strategy,
)
from mission_server.simulation.closed_loop import InitialPlanError, SimulateSettings, initial_plan, run_closed_loop

#: The seed paper's reported solve times (seconds).
PAPER_TIMES: dict[str, float] = {
    "ws1-quadrotor-phi1": 20.8,
    "ws1-quadrotor-phi2": 34.7,
    "ws1-car-phi1": 150.0,
    "ws2-quadrotor-phi3": 138.8,
    "ws2-car-phi3": 500.0,
    # the exact unicycle's cases: the car cases' geometry and specs, so the paper's car times
    "ws1-unicycle-phi1": 150.0,
    "ws2-unicycle-phi3": 500.0,
}

GUARD_EXTRA_S = 120.0


class BenchError(ValueError):
    """Bad benchmark input (e.g. a JSON path that cannot be written)."""


@dataclass
class BenchSettings:
    scenarios: list[str] | None = None  # names or paths; None: every shipped scenario
    backends: list[str] = field(default_factory=lambda: ["scip", "highs", "cpsat"])
    encodings: list[str] = field(default_factory=lambda: ["default"])
    time_limit: float = 300.0
    gap: float = 0.01
    threads: int = 2
    quiet: bool = False
    guard: float | None = None  # wall-clock seconds per cell; default 2 x limit + 120
    receding: bool = False  # run the receding-horizon section instead (see its section below)
    receding_windows: tuple[int, ...] = (10, 20, 30)
    receding_improvement: str = "background"  # RecedingSettings.improvement of the closed loops
    options: list[str] = field(default_factory=lambda: [""])  # encoder option variants

    def __post_init__(self) -> None:
        for text in self.options:
            parse_options(text)  # bad input fails before any solve


def parse_options(text: str) -> dict[str, Any]:
    """``"key=value,key=value"`` -> EncoderOptions keyword arguments (values converted to the
    field's type). Raises BenchError naming the key or value that is wrong."""
    fields = {f.name: f for f in dataclasses.fields(EncoderOptions)}
    fields.pop("encoding")  # chosen by --encodings
    out: dict[str, Any] = {}
    for item in filter(None, (x.strip() for x in str(text).split(","))):
        key, sep, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not key:
            raise BenchError(f"encoder option {item!r}: expected key=value")
        if key not in fields:
            raise BenchError(f"unknown encoder option {key!r}; choose from {', '.join(sorted(fields))}")
        default = fields[key].default
        try:
            if isinstance(default, bool):
                low = value.lower()
                if low not in ("1", "0", "true", "false", "yes", "no", "on", "off"):
                    raise ValueError(value)
                out[key] = low in ("1", "true", "yes", "on")
            elif isinstance(default, float):
                out[key] = float(value)
            else:
                out[key] = value
        except ValueError:
            raise BenchError(f"encoder option {key}: {value!r} is not a "
                             f"{type(default).__name__}") from None
    try:
        EncoderOptions(**out)
    except (EncodingError, TypeError) as exc:
        raise BenchError(f"encoder options {text!r}: {exc}") from None
    return out


def variant_label(encoding: str, options: str) -> str:
    """The cell label of an encoding with an option variant: ``default+task_bound=prove``."""
    text = ",".join(filter(None, (x.strip() for x in str(options).split(","))))
    return encoding if not text else f"{encoding}+{text}"


@dataclass
class Cell:
    """Figures of one scenario x backend x encoding run (None: not measured / not reached)."""

    scenario: str
    backend: str
    encoding: str
    path: str = ""
    horizon: int | None = None
    binaries: int | None = None
    continuous: int | None = None
    constraints: int | None = None
    build_time_s: float | None = None
    first_status: str | None = None  # outcome of the stop-at-first solve
    first_solve_s: float | None = None
    first_verified: bool | None = None
    first_verified_plan_s: float | None = None  # the time to the first verified plan
    status: str | None = None  # outcome of the optimising solve
    solve_time_s: float | None = None
    optimum_s: float | None = None  # reached gap <= tolerance
    time_to_first_s: float | None = None  # first incumbent of the optimising solve
    objective: float | None = None
    bound: float | None = None
    gap: float | None = None
    verified: bool | None = None
    problems: list[str] = field(default_factory=list)
    paper_s: float | None = None
    wall_s: float | None = None
    error: str | None = None
    options: str = ""
    root_bound: float | None = None  # LP relaxation of the MILP as built (with a cut if any)
    subset_bound: float | None = None  # the exact unicycle: the bound of the motions searched only
    solved_binaries: int | None = None  # binaries of the MILP solved when it is not the one built
    task_bound: float | None = None  # encoders.bounds.search lower bound, when used
    task_bound_s: float | None = None
    message: str = ""


# --------------------------------------------------------------------------- the worker


def _measure(path: str, backend: str, encoding: str, time_limit: float, gap: float, threads: int,
             options: str = "") -> dict:
    """One cell, in the current process (the subprocess's job)."""
    sc = load_scenario(path)
    settings = PlanSettings(backend=backend, encoding=encoding, time_limit=time_limit, gap=gap,
                            threads=threads)
    chosen = parse_options(options)
    chosen.setdefault("task_bound", settings.task_bound)  # the encoding's default (planner.DEFAULT_TASK_BOUND)
    opts = EncoderOptions(encoding=encoding, clearance=settings.clearance, **chosen)
    enc = encode_with_task_bound(sc.problem(), opts)
    out: dict[str, Any] = {"horizon": enc.problem.horizon, "build_time_s": enc.build_time}
    out.update(enc.model.summary())
    if enc.task_bound is not None:
        out["task_bound"] = enc.task_bound.bound
        out["task_bound_s"] = enc.task_bound.time
    if enc.notes:
        out["message"] = "; ".join(enc.notes)
    try:
        out["root_bound"] = solve_lp_relaxation(enc.model)
        _solve_both(sc, settings, enc, out)
    except BackendError as exc:  # the solver refused or crashed: keep the sizes measured so far
        out["error"] = str(exc)
    return out


def _solve_both(sc, settings, enc, out: dict) -> None:
    """Steps 2 and 3 of the module docstring, filling ``out``."""
    prove = enc.options.task_bound == "prove"
    hint, guide_s = None, 0.0
    if (needs_guide(enc) or enc.lattice is not None) and enc.options.encoding == "default":
        # as `plan` does (planner.first_hint): the car's guided first plan as a complete hint,
        # the exact unicycle's route driven with turns on the spot and the tube of headings
        # about it as the MILP solved; its time is counted in both solves' times (the paper's
        # encoding stays the unaided reference)
        t0 = time.perf_counter()
        solved, hint = first_hint(enc, settings.backend, settings.time_limit)
        guide_s = time.perf_counter() - t0
        out["guide_s"] = guide_s
        if solved is not enc:
            enc = solved
            out["solved_binaries"] = enc.model.num_binaries
    proving = choose_strategy(enc, hint=hint, stop_at_first=False) == TASK_BOUND
    if proving:
        # the decomposition's own first plan (the restricted MILP's, after the bound) is the
        # first plan a user of `plan` gets: it is timed and checked from the same run
        full, res = _prove(sc, settings, enc, out)
        first = _first_of_prove(sc, settings, enc, full, res)
        if first is None:  # its first plan came from the full MILP: a separate timed solve
            first = solve_encoding(sc, settings, enc, stop_at_first=True)
    else:
        first = solve_encoding(sc, settings, enc, stop_at_first=True, hint=hint)
        first.solve_time += guide_s
    out["first_status"] = first.status
    out["first_solve_s"] = first.solve_time
    if first.has_plan:
        out["first_verified"] = first.verified
        if first.verified:
            out["first_verified_plan_s"] = first.solve_time
        else:
            out["problems"] = ["first plan: " + p for p in first.verification.problems]
    if first.status == "infeasible" or (not first.has_plan and not prove):
        out["status"] = first.status
        out["solve_time_s"] = first.solve_time
        return
    if not proving:
        full = solve_encoding(sc, settings, enc, hint=hint)
        full.solve_time += guide_s
    out.update(status=full.status, solve_time_s=full.solve_time, time_to_first_s=full.time_to_first,
               objective=full.objective, bound=full.bound, gap=full.gap, subset_bound=full.subset_bound)
    if full.status == "optimal":
        out["optimum_s"] = full.solve_time
    if full.has_plan:
        out["verified"] = full.verified
        if not full.verified:
            out.setdefault("problems", []).extend(full.verification.problems)


def _prove(sc, settings, enc, out: dict):
    """Step 3 with ``task_bound=prove``: the decomposition of encoders.bounds.decomposition.
    Returns the decoded, checked plan and the solver result."""
    res, tb = run_strategy(TASK_BOUND, enc, get_backend(settings.backend),
                           SolveSettings(time_limit=settings.time_limit, relative_gap=settings.gap,
                                         threads=settings.threads))
    if tb is not None:
        out["task_bound"] = tb.bound
        out["task_bound_s"] = tb.time
    out["message"] = "; ".join(filter(None, [out.get("message", ""), res.message]))
    return plan_result(sc, settings, enc, res, enc.problem.horizon), res


def _first_of_prove(sc, settings, enc, full, res):
    """The first plan of a ``prove`` run as a checked PlanResult timed at ``res.time_to_first``:
    the final plan when it was the first one, else ``res.first_x`` decoded; None when the run
    did not keep its first plan (it came from the full MILP)."""
    if res.time_to_first is None or res.first_x is None:
        return None
    if res.x is not None and res.first_x is res.x:
        return dataclasses.replace(full, solve_time=res.time_to_first)
    first = dataclasses.replace(res, status="feasible", x=res.first_x,
                                objective=enc.model.objective_value(res.first_x),
                                solve_time=res.time_to_first, first_x=None)
    return plan_result(sc, settings, enc, first, enc.problem.horizon)


def _worker(conn, *args) -> None:
    try:
        conn.send(("ok", _measure(*args)))
    except BaseException as exc:  # everything goes back to the parent
        conn.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
    finally:
        conn.close()


def run_cell(path: str, name: str, backend: str, encoding: str, settings: BenchSettings,
             options: str = "") -> Cell:
    """Measure one cell in a fresh spawned subprocess, guarded by a wall-clock limit."""
    cell = Cell(scenario=name, backend=backend, encoding=variant_label(encoding, options), path=path,
                paper_s=PAPER_TIMES.get(name), options=options)
    guard = settings.guard or (2 * settings.time_limit + GUARD_EXTRA_S)
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_worker, name=f"bench-{name}-{backend}-{encoding}",
                       args=(child, path, backend, encoding, settings.time_limit, settings.gap,
                             settings.threads, options), daemon=True)
    t0 = time.perf_counter()
    proc.start()
    child.close()
    try:
        if parent.poll(guard):
            kind, payload = parent.recv()
            if kind == "ok":
                for k, v in payload.items():
                    setattr(cell, k, v)
            else:
                cell.error = payload.strip().splitlines()[0] if payload.strip() else "error"
                cell.problems.append(payload)
        else:
            cell.error = f"no answer within the wall-clock guard of {guard:g} s (hang); killed"
    except EOFError:
        proc.join(5.0)
        cell.error = f"the subprocess died (exit code {proc.exitcode})"
    finally:
        proc.join(5.0)
        if proc.is_alive():
            proc.terminate()
            proc.join(5.0)
        if proc.is_alive():
            proc.kill()
            proc.join()
        parent.close()
    cell.wall_s = time.perf_counter() - t0
    return cell


# --------------------------------------------------------------------------- table


def _t(x: float | None, limit: float, reached: bool = True) -> str:
    if x is not None:
        return f"{x:.2f}"
    return f">= {limit:g}" if not reached else "-"


def _ratio(paper: Cell, default: Cell, limit: float) -> str:
    """Time of the paper encoding over the default's (optimum; time limit counts as >= limit)."""
    a, b = paper.optimum_s, default.optimum_s
    a_capped = a is None and paper.status in ("feasible", "unknown")
    b_capped = b is None and default.status in ("feasible", "unknown")
    if a is not None and b is not None:
        return f"{a / max(b, 1e-9):.2f}"
    if a_capped and b is not None:
        return f">= {limit / max(b, 1e-9):.2f}"
    if b_capped and a is not None:
        return f"<= {a / limit:.2f}"
    return "-"


def _n(x: int | None) -> str:
    return "-" if x is None else str(x)


COLUMNS = ("scenario", "backend", "encoding", "binaries", "continuous", "constraints", "build s",
           "first verified plan s", "optimum (gap <= tol) s", "status", "objective", "gap",
           "verified", "paper s", "paper enc / default", "root LP bound", "final bound", "subset bound")


def _g(x: float | None) -> str:
    return "-" if x is None else f"{x:.4g}"


def format_table(cells: list[Cell], settings: BenchSettings) -> str:
    """The markdown table of ``cells``."""
    by_key = {(c.scenario, c.backend, c.encoding): c for c in cells}
    # the reference for "paper enc / default": the plain default cell, else the first default variant
    for c in cells:
        if c.encoding.startswith("default"):
            by_key.setdefault((c.scenario, c.backend, "default"), c)
    lim = settings.time_limit
    rows = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for c in cells:
        if c.error:
            err = c.error if len(c.error) <= 90 else c.error[:87] + "..."
            cols = [c.scenario, c.backend, c.encoding, _n(c.binaries), _n(c.continuous), _n(c.constraints),
                    "-" if c.build_time_s is None else f"{c.build_time_s:.2f}", "-", "-",
                    f"error: {err}", "-", "-", "-", _t(c.paper_s, lim), "-", _g(c.root_bound), "-", "-"]
            rows.append("| " + " | ".join(cols).replace("\n", " ") + " |")
            continue
        first_reached = c.first_verified_plan_s is not None or c.first_status == "infeasible"
        if c.first_status == "infeasible":
            first = "- (infeasible)"
        elif c.first_verified is False:
            first = "FAILED check"
        else:
            first = _t(c.first_verified_plan_s, lim, first_reached)
        if c.status == "infeasible":
            opt = f"infeasible ({c.solve_time_s:.2f})"
        else:
            opt = _t(c.optimum_s, lim, reached=False)
        ratio = "-"
        if c.encoding.startswith("paper") and (c.scenario, c.backend, "default") in by_key:
            ratio = _ratio(c, by_key[(c.scenario, c.backend, "default")], lim)
        verified = {True: "yes", False: "NO", None: "-"}[c.verified if c.verified is not None else c.first_verified]
        binaries = str(c.binaries) if c.solved_binaries is None else f"{c.binaries} (solved: {c.solved_binaries})"
        cols = [c.scenario, c.backend, c.encoding, binaries, str(c.continuous), str(c.constraints),
                _t(c.build_time_s, lim), first, opt, str(c.status),
                "-" if c.objective is None else f"{c.objective:.4g}",
                "-" if c.gap is None else f"{100 * c.gap:.1f}%",
                verified, _t(c.paper_s, lim), ratio, _g(c.root_bound), _g(c.bound), _g(c.subset_bound)]
        rows.append("| " + " | ".join(cols) + " |")
    return "\n".join(rows)


def _machine() -> dict[str, Any]:
    try:
        ortools = version("ortools")
    except Exception:
        ortools = "?"
    return {"platform": platform.platform(), "python": platform.python_version(),
            "cpus": os.cpu_count(), "ortools": ortools}


def _scenario_paths(names: list[str] | None) -> list[tuple[str, str]]:
    out = []
    for n in names or embedded_scenario_names():
        path = str(resolve_scenario(n))
        sc = load_scenario(path)  # validate up front: bad input fails before any solve
        out.append((path, sc.name))
    return out


#: one cell to measure: (path, scenario name, backend, encoding, option variant)
Job = tuple[str, str, str, str, str]


def bench_jobs(settings: BenchSettings, paths: list[tuple[str, str]]) -> list[Job]:
    """(path, scenario name, backend, encoding, option variant) of every cell, in the order they run."""
    return [(p, n, b, e, o) for p, n in paths for b in settings.backends for e in settings.encodings
            for o in (settings.options or [""])]


def run_benchmark(settings: BenchSettings, json_path: str | None = None, *,
                  on_start: Callable[[list[tuple[str, str]], list[Job]], None] | None = None,
                  on_cell: Callable[[int, int, Cell], None] | None = None) -> list[Cell]:
    """Measure every cell (:func:`bench_jobs`, each by :func:`run_cell`), rewriting
    ``json_path`` after each; returns the cells in their order.

    ``on_start(paths, jobs)`` is called once the scenarios are loaded and the JSON file is
    written, ``on_cell(i, n, cell)`` after cell i of n. Raises ScenarioError for a bad
    scenario and BenchError for a JSON file that cannot be written, before any solve."""
    paths = _scenario_paths(settings.scenarios)
    if json_path:
        try:
            _write(json_path, settings, [], 0.0)
        except OSError as exc:
            raise BenchError(f"{json_path}: cannot write: {exc.strerror or exc}") from None
    jobs = bench_jobs(settings, paths)
    if on_start is not None:
        on_start(paths, jobs)
    cells: list[Cell] = []
    t_start = time.perf_counter()
    for i, (path, name, backend, encoding, options) in enumerate(jobs, 1):
        cell = run_cell(path, name, backend, encoding, settings, options)
        cells.append(cell)
        if on_cell is not None:
            on_cell(i, len(jobs), cell)
        if json_path:
            _write(json_path, settings, cells, time.perf_counter() - t_start)
    return cells


def _write(path: str, settings: BenchSettings, cells: list[Cell], total: float) -> None:
    data = {"settings": asdict(settings), "machine": _machine(), "total_s": total,
            "paper_times_s": PAPER_TIMES, "results": [asdict(c) for c in cells]}
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(_clean(data), indent=1, allow_nan=False) + "\n", encoding="utf-8")
    tmp.replace(out)


def _clean(x: Any) -> Any:
    """JSON-ready: non-finite floats -> None, numpy -> Python, tuples -> lists."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if hasattr(x, "tolist"):
        return _clean(x.tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


# --------------------------------------------------------------------------- receding horizon
# ``bench --receding``: the closed loop of :mod:`mission_server.simulation.closed_loop` per scenario, window
# and plant configuration, instead of the full-horizon table. One spawned subprocess per
# scenario: one initial full-horizon plan (with the closed-loop margins, ``time_limit``
# seconds), then every window x configuration flown from it. Figures per run: satisfied,
# robustness, replan latency p50 / p95 / max (build, warm start and solve of each tick), ticks
# accepted / full replans / fallbacks, the window MILPs run after their ticks (how many, how many
# found a better plan, p95 seconds), flown cost against the initial full-horizon plan's cost.

#: (plant, disturbance sigma) flown per scenario and window
RECEDING_CONFIGS: tuple[tuple[str, float], ...] = (("linear", 0.0), ("nonlinear", 0.02))
#: the vehicle models of the default receding section (the car's closed loop falls back on
#: 10 s full replans at most ticks, about 10 min per run, and fails under disturbance: see
#: docs/receding_horizon.md; name a car scenario with --scenarios to run it anyway)
RECEDING_MODELS = ("quadrotor", "double_integrator")


def _measure_receding(path: str, windows: list[int], configs: list[tuple[str, float]],
                      time_limit: float, backend: str, improvement: str = "background") -> dict:
    sc = load_scenario(path)
    base = SimulateSettings(backend=backend, time_limit=time_limit)
    plan = initial_plan(sc, base)
    out: dict[str, Any] = {"plan_status": plan.status, "plan_objective": plan.objective,
                           "plan_gap": plan.gap, "plan_solve_s": plan.solve_time,
                           "plan_verified": plan.verified, "runs": []}
    if not (plan.has_plan and plan.verified):
        return out
    for w in windows:
        for plant, sigma in configs:
            s = SimulateSettings(window=w, plant=plant, disturbance=sigma, backend=backend,
                                 time_limit=time_limit, improvement=improvement)
            try:
                r = run_closed_loop(sc, s, plan=plan)
            except InitialPlanError as exc:  # pragma: no cover - checked above
                out["runs"].append({"window": w, "plant": plant, "disturbance": sigma, "error": str(exc)})
                continue
            out["runs"].append({
                "window": w, "plant": plant, "disturbance": sigma, "satisfied": r.satisfied,
                "robustness": r.robustness if math.isfinite(r.robustness) else None,
                "inside_workspace": r.inside_workspace,
                "latency_p50_s": r.latency["p50"], "latency_p95_s": r.latency["p95"],
                "latency_max_s": r.latency["max"], "ticks": len(r.replans),
                "accepted": r.accepted_replans,
                "full": r.count("full_attempts"),
                "fallback": r.count("fallback"),
                "flown_cost": r.flown_cost, "reference_cost": r.reference_cost, "wall_s": r.wall_time,
                "improvement": improvement, "milp_after_tick_ran": int(r.improvement["ran"]),
                "milp_after_tick_improved": int(r.improvement["improved"]),
                "milp_after_tick_p95_s": r.improvement["p95"],
            })
    return out


def _receding_worker(conn, *args) -> None:
    try:
        conn.send(("ok", _measure_receding(*args)))
    except BaseException as exc:  # everything goes back to the parent
        conn.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
    finally:
        conn.close()


def _run_receding_scenario(path: str, name: str, settings: BenchSettings) -> dict:
    windows = list(settings.receding_windows)
    configs = list(RECEDING_CONFIGS)
    backend = settings.backends[0] if settings.backends else "scip"
    guard = settings.guard or (2 * settings.time_limit + 900.0 * len(windows) * len(configs))
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_receding_worker, name=f"bench-receding-{name}",
                       args=(child, path, windows, configs, settings.time_limit, backend,
                             settings.receding_improvement),
                       daemon=True)
    t0 = time.perf_counter()
    proc.start()
    child.close()
    result: dict[str, Any] = {"scenario": name, "path": path, "backend": backend}
    try:
        if parent.poll(guard):
            kind, payload = parent.recv()
            if kind == "ok":
                result.update(payload)
            else:
                result["error"] = payload.strip().splitlines()[0] if payload.strip() else "error"
                result["traceback"] = payload
        else:
            result["error"] = f"no answer within the wall-clock guard of {guard:g} s (hang); killed"
    except EOFError:
        proc.join(5.0)
        result["error"] = f"the subprocess died (exit code {proc.exitcode})"
    finally:
        proc.join(5.0)
        if proc.is_alive():
            proc.terminate()
            proc.join(5.0)
        if proc.is_alive():
            proc.kill()
            proc.join()
        parent.close()
    result["wall_s"] = time.perf_counter() - t0
    return result


RECEDING_COLUMNS = ("scenario", "plant", "sigma m", "window", "satisfied", "robustness m",
                    "latency p50 ms", "p95 ms", "max ms", "ticks accepted / full / fallback",
                    "MILP after the tick: ran / better, p95 ms", "flown cost", "full-horizon plan cost", "flown / plan")


def format_receding_table(results: list[dict]) -> str:
    """The markdown table of the receding-horizon section."""
    rows = ["| " + " | ".join(RECEDING_COLUMNS) + " |", "|" + "---|" * len(RECEDING_COLUMNS)]
    ms = lambda s: f"{1000 * s:.0f}"  # noqa: E731
    for res in results:
        if res.get("error") or not res.get("runs"):
            why = res.get("error") or f"initial plan: {res.get('plan_status')}"
            rows.append("| " + " | ".join([res["scenario"], "-", "-", "-", f"no run: {why}"] + ["-"] * 9) + " |")
            continue
        ref = res.get("plan_objective")
        ref_txt = "-" if ref is None else f"{ref:.4g} ({res.get('plan_status')})"
        for r in res["runs"]:
            if "error" in r:
                rows.append("| " + " | ".join([res["scenario"], r["plant"], f"{r['disturbance']:g}",
                                               str(r["window"]), f"error: {r['error']}"] + ["-"] * 9) + " |")
                continue
            rho = "-" if r["robustness"] is None else f"{r['robustness']:.3g}"
            ratio = "-" if not ref else f"{r['flown_cost'] / ref:.3f}"
            rows.append("| " + " | ".join([
                res["scenario"], r["plant"], f"{r['disturbance']:g}", str(r["window"]),
                "yes" if r["satisfied"] else "NO", rho, ms(r["latency_p50_s"]), ms(r["latency_p95_s"]),
                ms(r["latency_max_s"]), f"{r['ticks']}: {r['accepted']} / {r['full']} / {r['fallback']}",
                (f"{r['milp_after_tick_ran']} / {r['milp_after_tick_improved']}, {ms(r['milp_after_tick_p95_s'])}"
                 if r.get("milp_after_tick_ran") else "-"),
                f"{r['flown_cost']:.4g}", ref_txt, ratio]) + " |")
    return "\n".join(rows)


def run_receding_benchmark(settings: BenchSettings, json_path: str | None = None, *,
                           on_start: Callable[[list[tuple[str, str]]], None] | None = None,
                           on_result: Callable[[int, int, dict], None] | None = None) -> list[dict]:
    """The receding-horizon section (``bench --receding``): every scenario (default: the
    shipped ones of :data:`RECEDING_MODELS`) flown by :func:`_run_receding_scenario`,
    rewriting ``json_path`` after each; returns the results in their order.

    ``on_start(paths)`` is called once the scenarios are loaded, ``on_result(i, n, result)`` after
    scenario i of n. Raises ScenarioError / BenchError as :func:`run_benchmark` does."""
    paths = _scenario_paths(settings.scenarios)
    if settings.scenarios is None:
        paths = [(p, n) for p, n in paths if load_scenario(p).vehicle.name in RECEDING_MODELS]
    if on_start is not None:
        on_start(paths)
    results: list[dict] = []
    t_start = time.perf_counter()

    def dump() -> None:
        if json_path:
            data = {"settings": asdict(settings), "machine": _machine(),
                    "total_s": time.perf_counter() - t_start, "receding": results}
            out = Path(json_path)
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp = out.with_name(out.name + ".tmp")
            tmp.write_text(json.dumps(_clean(data), indent=1, allow_nan=False) + "\n", encoding="utf-8")
            tmp.replace(out)

    try:
        dump()
    except OSError as exc:
        raise BenchError(f"{json_path}: cannot write: {exc.strerror or exc}") from None
    for i, (path, name) in enumerate(paths, 1):
        res = _run_receding_scenario(path, name, settings)
        results.append(res)
        if on_result is not None:
            on_result(i, len(paths), res)
        dump()
    return results
