"""The benchmark (not a test): ``python -m mission_server bench``.

For every scenario, backend and encoding (one *cell*), in a fresh subprocess (multiprocessing
``spawn``, so a crash or a hang of a solver cannot take the bench down; a wall-clock guard of
2 x time limit + 120 s kills a hung cell):

1. build the MILP: binaries, continuous variables, constraints, build time;
2. a feasibility solve that stops at the first incumbent, whose plan is then checked by
   :func:`mission_server.verification.check_plan`: *time to the first verified plan* (solve
   time; not counted when the plan fails its check);
3. a fresh optimising solve to the relative gap (default 1%): *time to the proven optimum*
   when the solver stops with gap <= tolerance, else ">= limit"; objective and gap of the
   best plan, which is verified too. Skipped when step 2 proved infeasibility, or found no
   plan within the limit.

Prints a markdown table on stdout with the seed paper's times beside ours (YALMIP + CPLEX on
a 3.4 GHz machine; its own geometry) and, when both encodings run, the ratio of the paper
encoding's time to the default's (a time limit counts as at least the limit: ">= x").
``--json FILE`` gets every figure, rewritten after each cell.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import platform
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

#: The seed paper's reported solve times (seconds).
PAPER_TIMES: dict[str, float] = {
    "ws1-quadrotor-phi1": 20.8,
    "ws1-quadrotor-phi2": 34.7,
    "ws1-car-phi1": 150.0,
    "ws2-quadrotor-phi3": 138.8,
    "ws2-car-phi3": 500.0,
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


# --------------------------------------------------------------------------- the worker


def _measure(path: str, backend: str, encoding: str, time_limit: float, gap: float, threads: int) -> dict:
    """One cell, in the current process (the subprocess's job)."""
    from mission_server.planner import PlanSettings, encode_scenario, solve_encoding
    from mission_server.scenario import load_scenario

    sc = load_scenario(path)
    settings = PlanSettings(backend=backend, encoding=encoding, time_limit=time_limit, gap=gap,
                            threads=threads)
    enc = encode_scenario(sc, settings)
    out: dict[str, Any] = {"horizon": enc.problem.horizon, "build_time_s": enc.build_time}
    out.update(enc.model.summary())
    first = solve_encoding(sc, settings, enc, stop_at_first=True)
    out["first_status"] = first.status
    out["first_solve_s"] = first.solve_time
    if first.has_plan:
        out["first_verified"] = first.verified
        if first.verified:
            out["first_verified_plan_s"] = first.solve_time
        else:
            out["problems"] = ["first plan: " + p for p in first.verification.problems]
    if first.status == "infeasible" or not first.has_plan:
        out["status"] = first.status
        out["solve_time_s"] = first.solve_time
        return out
    full = solve_encoding(sc, settings, enc)
    out.update(status=full.status, solve_time_s=full.solve_time, time_to_first_s=full.time_to_first,
               objective=full.objective, bound=full.bound, gap=full.gap)
    if full.status == "optimal":
        out["optimum_s"] = full.solve_time
    if full.has_plan:
        out["verified"] = full.verified
        if not full.verified:
            out.setdefault("problems", []).extend(full.verification.problems)
    return out


def _worker(conn, *args) -> None:
    try:
        conn.send(("ok", _measure(*args)))
    except BaseException as exc:  # noqa: BLE001 - everything goes back to the parent
        conn.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
    finally:
        conn.close()


def run_cell(path: str, name: str, backend: str, encoding: str, settings: BenchSettings) -> Cell:
    """Measure one cell in a fresh spawned subprocess, guarded by a wall-clock limit."""
    cell = Cell(scenario=name, backend=backend, encoding=encoding, path=path, paper_s=PAPER_TIMES.get(name))
    guard = settings.guard or (2 * settings.time_limit + GUARD_EXTRA_S)
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_worker, name=f"bench-{name}-{backend}-{encoding}",
                       args=(child, path, backend, encoding, settings.time_limit, settings.gap,
                             settings.threads), daemon=True)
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


COLUMNS = ("scenario", "backend", "encoding", "binaries", "continuous", "constraints", "build s",
           "first verified plan s", "optimum (gap <= tol) s", "status", "objective", "gap",
           "verified", "paper s", "paper enc / default")


def format_table(cells: list[Cell], settings: BenchSettings) -> str:
    """The markdown table of ``cells``."""
    by_key = {(c.scenario, c.backend, c.encoding): c for c in cells}
    lim = settings.time_limit
    rows = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for c in cells:
        if c.error:
            cols = [c.scenario, c.backend, c.encoding] + ["-"] * 6 + [f"error: {c.error}"] + ["-"] * 3 + [
                _t(c.paper_s, lim), "-"]
            rows.append("| " + " | ".join(cols) + " |")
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
        if c.encoding == "paper" and (c.scenario, c.backend, "default") in by_key:
            ratio = _ratio(c, by_key[(c.scenario, c.backend, "default")], lim)
        verified = {True: "yes", False: "NO", None: "-"}[c.verified if c.verified is not None else c.first_verified]
        cols = [c.scenario, c.backend, c.encoding, str(c.binaries), str(c.continuous), str(c.constraints),
                _t(c.build_time_s, lim), first, opt, str(c.status),
                "-" if c.objective is None else f"{c.objective:.4g}",
                "-" if c.gap is None else f"{100 * c.gap:.1f}%",
                verified, _t(c.paper_s, lim), ratio]
        rows.append("| " + " | ".join(cols) + " |")
    return "\n".join(rows)


def _machine() -> dict[str, Any]:
    try:
        from importlib.metadata import version

        ortools = version("ortools")
    except Exception:  # noqa: BLE001
        ortools = "?"
    return {"platform": platform.platform(), "python": platform.python_version(),
            "cpus": os.cpu_count(), "ortools": ortools}


def _scenario_paths(names: list[str] | None) -> list[tuple[str, str]]:
    from mission_server.scenario import embedded_scenario_names, load_scenario, resolve_scenario

    out = []
    for n in names or embedded_scenario_names():
        path = str(resolve_scenario(n))
        sc = load_scenario(path)  # validate up front: bad input fails before any solve
        out.append((path, sc.name))
    return out


def run_benchmark(settings: BenchSettings, json_path: str | None = None) -> int:
    """Run every cell, print the table; 0 when every cell ran and every plan verified, else 1.

    Raises ScenarioError for a bad scenario (before any solve)."""
    paths = _scenario_paths(settings.scenarios)
    if json_path:
        try:
            _write(json_path, settings, [], 0.0)
        except OSError as exc:
            raise BenchError(f"{json_path}: cannot write: {exc.strerror or exc}") from None
    jobs = [(p, n, b, e) for p, n in paths for b in settings.backends for e in settings.encodings]
    if not settings.quiet:
        print(f"bench: {len(jobs)} runs ({len(paths)} scenarios x {', '.join(settings.backends)} x "
              f"{', '.join(settings.encodings)}), time limit {settings.time_limit:g} s per solve, "
              f"gap {settings.gap:g}", file=sys.stderr, flush=True)
    cells: list[Cell] = []
    t_start = time.perf_counter()
    for i, (path, name, backend, encoding) in enumerate(jobs, 1):
        cell = run_cell(path, name, backend, encoding, settings)
        cells.append(cell)
        if not settings.quiet:
            if cell.error:
                what = f"ERROR {cell.error}"
            elif cell.status == "infeasible":
                what = f"infeasible, proven in {cell.solve_time_s:.2f} s"
            else:
                what = (f"{cell.status}, first verified plan {_t(cell.first_verified_plan_s, settings.time_limit, False)} s, "
                        f"optimum {_t(cell.optimum_s, settings.time_limit, False)} s, objective "
                        f"{'-' if cell.objective is None else f'{cell.objective:.4g}'}")
            print(f"[{i}/{len(jobs)}] {name} {backend} {encoding}: {what} (wall {cell.wall_s:.1f} s)",
                  file=sys.stderr, flush=True)
        if json_path:
            _write(json_path, settings, cells, time.perf_counter() - t_start)
    print(format_table(cells, settings))
    print(f"\ntime limit {settings.time_limit:g} s per solve, gap tolerance {settings.gap:g}; "
          f"paper s: the seed paper's reported times (its machine and geometry); total "
          f"{time.perf_counter() - t_start:.0f} s")
    sys.stdout.flush()
    bad = [c for c in cells if c.error or c.verified is False or c.first_verified is False]
    return 1 if bad else 0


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
