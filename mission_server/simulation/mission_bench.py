"""The missions benchmark (``bench --missions``): generated surveys planned as ``serve`` plans them.

Each case is a survey of :func:`~mission_server.missions.survey_generator.generate_survey`
(K loiter tasks of 2 s and 0.75 m, Z no-fly boxes in a square of ``size`` m, home in a corner,
the square as fence, rally at home), planned by the mission manager's
:class:`~mission_server.flight.mission_planner.MissionPlanner` with its default settings (the
quadrotor, flight margins, staged plan along the task route). Each case is planned twice:

* as when a start waits for the plan (``hurry``): the time to the first *verified* plan, its cost;
* as when the upload comes first, with the case's time limit (issue 18's targets: 10 s up to 20
  tasks over 500 m, 60 s beyond): the plan at the limit (the full MILP's improvement up to 200
  steps, the window sweep beyond), its cost, the task bound and the gap where the bound is
  computed (plans of at most 200 steps), and whether the gap was within 5 % by then.

Then the in-flight window replans of that plan: the receding planner with the flight's settings
(:func:`~mission_server.flight.cycle_flight.flight_receding_settings`) for 4 runs of
:data:`LATENCY_TICKS` consecutive ticks, at 0, 1/4, 1/2 and 3/4 of the plan, from the plan's own
states: their latency p50 / p95. With ``fly``, the survey is flown by ``demo --mission`` (the stub
vehicle, MAVSDK upload and start) when its flight is at most ``fly_max`` s: the flown outcome,
the tasks held, the monitor's robustness on the flown samples and the replans' latency.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mission_server.flight.cycle_flight import flight_receding_settings
from mission_server.flight.mission_planner import MissionPlanner
from mission_server.flight.settings import ManagerSettings
from mission_server.missions.survey_generator import HOME, generate_survey, save_survey
from mission_server.planning.receding import RecedingHorizonPlanner, latency_stats

__all__ = ["MISSION_CASES", "LATENCY_TICKS", "MissionCase", "MissionRun", "run_mission_case", "run_mission_benchmark",
           "format_mission_table"]

#: consecutive window replans per latency run (4 runs per plan)
LATENCY_TICKS = 10
#: gap counted as "within 5 % of the bound"
NEAR_GAP = 0.05


@dataclass(frozen=True)
class MissionCase:
    """A generated survey: ``k`` tasks in a ``size`` m square with ``zones`` no-fly boxes."""

    k: int
    size: float
    zones: int = 3
    seed: int = 0

    @property
    def target(self) -> float:
        """Issue 18's time to a verified plan: 10 s up to 20 tasks over 500 m, 60 s beyond."""
        return 10.0 if self.k <= 20 and self.size <= 500.0 else 60.0


#: the default cases: K = 3, 5, 10, 20, 50 over 10 m to 2 km
MISSION_CASES = (MissionCase(3, 10.0), MissionCase(5, 14.0), MissionCase(10, 30.0), MissionCase(20, 100.0),
                 MissionCase(20, 500.0), MissionCase(50, 500.0, zones=6), MissionCase(50, 2000.0, zones=6))


@dataclass
class MissionRun:
    """The figures of one case (module docstring); ``message`` the planner's verdict."""

    case: MissionCase
    ok: bool
    verified: bool
    seconds: float  # to the first verified plan (a start waits)
    cost: float | None
    steps: int | None
    flight_s: float | None
    message: str
    limit: float = 0.0
    planned_s: float | None = None  # the plan at the limit (the upload first)
    planned_cost: float | None = None
    planned_verified: bool = False
    planned_by: str = ""
    bound: float | None = None
    gap: float | None = None
    latency_p50: float | None = None
    latency_p95: float | None = None
    flown: dict[str, Any] | None = field(default=None)

    @property
    def near(self) -> bool:
        """The plan at the limit is within 5 % of the bound."""
        return self.gap is not None and self.gap <= NEAR_GAP


def _plan(case: MissionCase, time_limit: float, hurry: bool) -> tuple[Any, float]:
    mission, fence, rally = generate_survey(case.k, case.size, zones=case.zones, seed=case.seed)
    settings = dataclasses.replace(ManagerSettings(), time_limit=float(time_limit))
    planner = MissionPlanner(settings, telemetry=None, traffic_picture=lambda: None, epoch=lambda: None,
                             hurry=lambda: hurry)
    t0 = time.perf_counter()
    pm = planner.plan((tuple(mission), tuple(fence), tuple(rally)), HOME, (), np.zeros(2))
    return pm, time.perf_counter() - t0


def window_latency(pm: Any, settings: ManagerSettings, ticks: int = LATENCY_TICKS) -> dict[str, float]:
    """p50 / p95 (s) of the flight's window replans along the plan of ``pm`` (module docstring)."""
    r = pm.plan
    X, U = np.asarray(r.states, dtype=float), np.asarray(r.inputs, dtype=float)
    n = U.shape[0]
    sc = pm.planning.with_horizon(n)
    records = []
    for first in sorted({int(n * q) for q in (0.0, 0.25, 0.5, 0.75)}):
        planner = RecedingHorizonPlanner(sc, flight_receding_settings(settings), X, U)
        try:
            for k in range(first, min(first + ticks, n - 1)):
                records.append(planner.make_step_on_plan(k))
        finally:
            planner.close()
    return latency_stats(records)


def fly_case(case: MissionCase, speedup: float, timeout: float) -> dict[str, Any]:
    """Fly the survey with ``demo --mission`` (a process of its own) and read its flight log."""
    with tempfile.TemporaryDirectory(prefix="bench-fly-") as tmp:
        plan = Path(tmp) / "survey.plan"
        save_survey(plan, generate_survey(case.k, case.size, zones=case.zones, seed=case.seed))
        out = Path(tmp) / "out"
        cmd = [sys.executable, "-m", "mission_server", "demo", "--mission", str(plan), "--speedup", repr(speedup),
               "--out", str(out), "--timeout", repr(timeout)]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout + 60.0, check=False)
        except subprocess.TimeoutExpired:
            return {"outcome": "timeout", "tasks": 0, "robustness": None, "p95": None}
        log_path = out / "demo_flight.json"
        if not log_path.exists():
            tail = (proc.stdout + proc.stderr).strip().splitlines()[-1:] or ["no output"]
            return {"outcome": f"demo exit {proc.returncode}: {tail[0]}", "tasks": 0, "robustness": None, "p95": None}
        log = json.loads(log_path.read_text(encoding="utf-8"))
    lat = [r["latency_s"] for r in log["replans"] if r["status"] != "skipped"]
    return {"outcome": log["outcome"], "satisfied": log["satisfied"], "tasks": len(log["tasks_done"]),
            "robustness": log["robustness"], "p95": float(np.percentile(lat, 95)) if lat else None,
            "late": log["late_replans"], "wall_s": log["wall_time_s"]}


def run_mission_case(case: MissionCase, time_limit: float | None = None, *, fly: bool = False,
                     fly_max: float = 900.0, speedup: float = 6.0) -> MissionRun:
    """Plan (and with ``fly`` fly) one generated survey (module docstring); ``time_limit``
    None: the case's target."""
    limit = case.target if time_limit is None else float(time_limit)
    pm, took = _plan(case, limit, hurry=True)
    r = pm.plan if pm.ok else None
    run = MissionRun(case, pm.ok, bool(r is not None and r.verified), took, None if r is None else r.objective,
                     None if r is None else r.horizon, None if r is None else r.horizon * r.dt, pm.message, limit)
    pm2, took2 = _plan(case, limit, hurry=False)
    if pm2.ok:
        r2 = pm2.plan
        run.planned_s, run.planned_cost, run.planned_verified = took2, r2.objective, bool(r2.verified)
        run.planned_by, run.bound, run.gap = r2.backend, r2.bound, r2.gap
        lat = window_latency(pm2, ManagerSettings())
        run.latency_p50, run.latency_p95 = lat["p50"], lat["p95"]
    if fly and run.flight_s is not None and run.flight_s <= fly_max:
        run.flown = fly_case(case, speedup, timeout=run.flight_s / speedup + 120.0)
    return run


def run_mission_benchmark(cases: Sequence[MissionCase] = MISSION_CASES, time_limit: float | None = None,
                          progress: Callable[[int, int, MissionRun], None] | None = None, *, fly: bool = False,
                          fly_max: float = 900.0, speedup: float = 6.0) -> list[MissionRun]:
    """Every case in turn; ``progress(i, n, run)`` after each."""
    out = []
    for i, case in enumerate(cases):
        run = run_mission_case(case, time_limit, fly=fly, fly_max=fly_max, speedup=speedup)
        out.append(run)
        if progress is not None:
            progress(i + 1, len(cases), run)
    return out


def _ms(x: float | None) -> str:
    return "-" if x is None else f"{x * 1e3:.0f}"


def _flown(f: dict[str, Any] | None, k: int) -> str:
    if f is None:
        return "-"
    rob = "" if f.get("robustness") is None else f", robustness {f['robustness']:.2f} m"
    p95 = "" if f.get("p95") is None else f", p95 {f['p95'] * 1e3:.0f} ms"
    return f"{f['outcome']}, {f['tasks']}/{k} tasks{rob}{p95}"


def format_mission_table(runs: Sequence[MissionRun], time_limit: float | None = None) -> str:
    """The markdown table of ``runs`` (``time_limit``: the one given to every case, None: each
    case's target)."""
    lines = ["| tasks | square | zones | seed | horizon | first verified plan | cost | limit | plan at the limit "
             "| cost | bound | gap | within 5 % | window p50 / p95 ms | flown |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        c = r.case
        head = f"| {c.k} | {c.size:g} m | {c.zones} | {c.seed} |"
        if not r.ok:
            lines.append(f"{head} - | none ({r.seconds:.1f} s): {r.message} | - | {r.limit:g} s | - | - | - | - | - "
                         f"| - | - |")
            continue
        first = f"{r.seconds:.2f} s" + ("" if r.verified else " (NOT verified)")
        if r.planned_s is None:
            later = "none | - | - | - | no"
        else:
            bound = "-" if r.bound is None else f"{r.bound:.3g}"
            gap = "-" if r.gap is None else f"{100 * r.gap:.1f} %"
            later = (f"{r.planned_s:.2f} s{'' if r.planned_verified else ' (NOT verified)'} | {r.planned_cost:.4g} | "
                     f"{bound} | {gap} | {'yes' if r.near else 'no'}")
        lines.append(f"{head} {r.steps} ({r.flight_s:g} s) | {first} | {r.cost:.4g} | {r.limit:g} s | {later} | "
                     f"{_ms(r.latency_p50)} / {_ms(r.latency_p95)} | {_flown(r.flown, c.k)} |")
    lines.append("")
    limits = (f"time limit {time_limit:g} s" if time_limit is not None
              else "time limit 10 s up to 20 tasks over 500 m, 60 s beyond")
    lines.append(f"Planned as serve plans ({limits}). First verified plan: a start waits, the staged plan along the "
                 "task route. Plan at the limit: the upload comes first; improved by the full MILP up to 200 steps, "
                 "by MILP windows swept along it beyond (its backend says which). Bound: the task bound (computed "
                 "up to 200 steps). Window: the flight's replans along that plan (4 x 10 ticks). Flown: "
                 "demo --mission (with --fly).")
    return "\n".join(lines)
