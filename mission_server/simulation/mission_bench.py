"""The missions benchmark (``bench --missions``): generated surveys planned as ``serve`` plans them.

Each case is a survey of :func:`~mission_server.missions.survey_generator.generate_survey`
(K loiter tasks of 2 s and 0.75 m, Z no-fly boxes in a square of ``size`` m, home in a corner,
the square as fence, rally at home), planned by the mission manager's
:class:`~mission_server.flight.mission_planner.MissionPlanner` with its default settings (the
quadrotor, flight margins, staged plan along the task route) as when a start waits for the plan,
so the time measured is the time to the first *verified* plan. Reported: that time, the plan's
cost, its horizon (steps and seconds of flight), the length of the route and whether the
verification passed.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from mission_server.flight.mission_planner import MissionPlanner
from mission_server.flight.settings import ManagerSettings
from mission_server.missions.survey_generator import HOME, generate_survey

__all__ = ["MISSION_CASES", "MissionCase", "MissionRun", "run_mission_benchmark", "format_mission_table"]


@dataclass(frozen=True)
class MissionCase:
    """A generated survey: ``k`` tasks in a ``size`` m square with ``zones`` no-fly boxes."""

    k: int
    size: float
    zones: int = 3
    seed: int = 0


#: the default cases: the shared surveys' sizes, then 10-50 tasks over 30-500 m (50 tasks over 2 km at the
#: quadrotor's default speeds is a flight of 20 000 steps, more than a scenario's largest horizon)
MISSION_CASES = (MissionCase(3, 10.0), MissionCase(5, 14.0), MissionCase(10, 30.0), MissionCase(20, 100.0),
                 MissionCase(20, 500.0), MissionCase(50, 500.0, zones=6))


@dataclass
class MissionRun:
    """The figures of one case (see the module docstring); ``message`` the planner's verdict."""

    case: MissionCase
    ok: bool
    verified: bool
    seconds: float
    cost: float | None
    steps: int | None
    flight_s: float | None
    message: str


def run_mission_case(case: MissionCase, time_limit: float) -> MissionRun:
    """Plan one generated survey (module docstring)."""
    mission, fence, rally = generate_survey(case.k, case.size, zones=case.zones, seed=case.seed)
    settings = dataclasses.replace(ManagerSettings(), time_limit=float(time_limit))
    planner = MissionPlanner(settings, telemetry=None, traffic_picture=lambda: None, epoch=lambda: None,
                             hurry=lambda: True)
    t0 = time.perf_counter()
    pm = planner.plan((tuple(mission), tuple(fence), tuple(rally)), HOME, (), np.zeros(2))
    took = time.perf_counter() - t0
    r = pm.plan if pm.ok else None
    return MissionRun(case, pm.ok, bool(r is not None and r.verified), took, None if r is None else r.objective,
                      None if r is None else r.horizon, None if r is None else r.horizon * r.dt, pm.message)


def run_mission_benchmark(cases: Sequence[MissionCase] = MISSION_CASES, time_limit: float = 60.0,
                          progress: Callable[[int, int, MissionRun], None] | None = None) -> list[MissionRun]:
    """Every case in turn; ``progress(i, n, run)`` after each."""
    out = []
    for i, case in enumerate(cases):
        run = run_mission_case(case, time_limit)
        out.append(run)
        if progress is not None:
            progress(i + 1, len(cases), run)
    return out


def format_mission_table(runs: Sequence[MissionRun], time_limit: float) -> str:
    """The markdown table of ``runs``."""
    lines = ["| tasks | square | zones | seed | first verified plan | cost | horizon | flight | result |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        c = r.case
        if r.ok:
            lines.append(f"| {c.k} | {c.size:g} m | {c.zones} | {c.seed} | {r.seconds:.2f} s | {r.cost:.4g} | "
                         f"{r.steps} | {r.flight_s:g} s | {'verified' if r.verified else 'NOT verified'} |")
        else:
            lines.append(f"| {c.k} | {c.size:g} m | {c.zones} | {c.seed} | none ({r.seconds:.1f} s) | - | - | - | "
                         f"{r.message} |")
    lines.append("")
    lines.append(f"Planned as serve plans when a start waits (time limit {time_limit:g} s): the time is to the first "
                 "verified plan, the staged plan along the task route; the flight is the plan's duration.")
    return "\n".join(lines)
