"""The task-by-task first plan of a vehicle: its staged plan, or the exact unicycle's route.

One entry point for the flight's first plans (the mission manager's, the traffic response's):
:func:`encoders.heuristics.staged.staged_plan` (stage MILPs, one task at a time) for the models
with affine dynamics, and for the exact unicycle, whose stage MILPs over the arc lattice rarely
find a plan within their seconds,
:func:`encoders.heuristics.stop_turn_go.stop_turn_go_plan` (the task route driven with turns on
the spot). Both choose the horizon N themselves and return states (N+1, n) and inputs (N, m),
or None; the caller checks the plan against the specification.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from encoders.encoding.arc_lattice import is_arc_model
from encoders.encoding.problem import EncoderOptions, PlanningProblem
from encoders.heuristics.staged import staged_plan
from encoders.heuristics.stop_turn_go import stop_turn_go_plan

__all__ = ["task_by_task_plan"]


def task_by_task_plan(problem: PlanningProblem, options: EncoderOptions, backend: str, *, stage_time: float = 3.0,
                      deadline: float | None = None,
                      rest: Callable[[np.ndarray], np.ndarray | None] | None = None,
                      max_horizon: int | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """The first plan of ``problem``'s vehicle (module docstring); the arguments are those of
    :func:`~encoders.heuristics.staged.staged_plan` (the unicycle's route uses ``max_horizon``
    alone: it takes milliseconds and stops by itself)."""
    if is_arc_model(problem.vehicle):
        return stop_turn_go_plan(problem, options, max_steps=max_horizon)
    return staged_plan(problem, options, backend, stage_time=stage_time, deadline=deadline, rest=rest,
                       max_horizon=max_horizon)
