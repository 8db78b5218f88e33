"""How an encoding is solved: the named solve strategies and the one rule that picks one.

- :data:`PLAIN`: the backend's solve of the MILP as it is (from its hint, stopping at the first
  plan when asked).
- :data:`TASK_BOUND`: :func:`encoders.bounds.decomposition.solve_with_task_bound`: the
  task-structure lower bound, the MILP restricted to the relaxation's dwell starts, then the
  full MILP with the row cost >= bound. The default encoding proves its optimum this way
  (``EncoderOptions.task_bound == "prove"``).
- :data:`NEAR`: :func:`encoders.heuristics.side_search.solve_near`: the MILP with the obstacle
  sides of a given plan fixed, round after round, then the full MILP from the best round (the
  mission manager improving its staged first plan).

:func:`choose_strategy` is the rule: NEAR when a plan to start from is given, TASK_BOUND when
the encoding asks for the proof and the solve has no hint of its own, PLAIN otherwise; a
feasibility solve (stop at the first plan) is always PLAIN.

Before the solve, a piecewise-affine model (the car) gets a complete hint from the guided first
plan (:func:`guided_first_hint`, :mod:`encoders.heuristics.car_guide`): open solvers find no first
solution of its full MILP within minutes. :func:`needs_guide` says when, :func:`guide_budget`
for how long.
"""

from __future__ import annotations

import numpy as np

from encoders.bounds.decomposition import solve_with_task_bound
from encoders.bounds.search import TaskBound
from encoders.encoding.encoder import Encoding
from encoders.heuristics.car_guide import guided_hint
from encoders.heuristics.side_search import solve_near
from encoders.solvers.backends import Backend, SolveResult, SolveSettings, get_backend

__all__ = [
    "PLAIN",
    "TASK_BOUND",
    "NEAR",
    "STRATEGIES",
    "choose_strategy",
    "run_strategy",
    "solve",
    "needs_guide",
    "guide_budget",
    "guided_first_hint",
]

PLAIN = "plain"
TASK_BOUND = "task_bound"
NEAR = "near"
STRATEGIES = (PLAIN, TASK_BOUND, NEAR)

#: seconds at most for the car's guided first plan, and the share of the time limit it may take
GUIDE_TIME = 60.0
GUIDE_SHARE = 0.5


def choose_strategy(enc: Encoding, *, hint: np.ndarray | None, stop_at_first: bool,
                    near: np.ndarray | None = None) -> str:
    """The strategy for a solve of ``enc`` (module docstring): ``near`` is the states of a plan
    to start from, ``hint`` the solve's own starting solution."""
    if stop_at_first:
        return PLAIN
    if near is not None:
        return NEAR
    if enc.options.task_bound == "prove" and hint is None:
        return TASK_BOUND
    return PLAIN


def run_strategy(strategy: str, enc: Encoding, backend: Backend, settings: SolveSettings, *,
                 near: np.ndarray | None = None, bound: float | None = None
                 ) -> tuple[SolveResult, TaskBound | None]:
    """Solve ``enc``'s MILP with ``strategy``: the solver's result and, for TASK_BOUND, the task
    bound it computed (None otherwise). NEAR starts from the states ``near``, with ``bound`` a
    valid lower bound on the cost when known."""
    if strategy == NEAR:
        if near is None:
            raise ValueError("the near strategy needs the states of a plan to start from")
        return solve_near(enc, backend, settings, near, settings.hint, bound=bound), None
    if strategy == TASK_BOUND:
        return solve_with_task_bound(enc, backend, settings)
    if strategy == PLAIN:
        return backend.solve(enc.model, settings), None
    raise ValueError(f"unknown solve strategy {strategy!r}; choose one of {', '.join(STRATEGIES)}")


def solve(enc: Encoding, backend: Backend, settings: SolveSettings, *, near: np.ndarray | None = None,
          bound: float | None = None) -> tuple[SolveResult, TaskBound | None]:
    """:func:`run_strategy` with the strategy :func:`choose_strategy` picks for ``settings``."""
    strategy = choose_strategy(enc, hint=settings.hint, stop_at_first=settings.stop_at_first, near=near)
    return run_strategy(strategy, enc, backend, settings, near=near, bound=bound)


def needs_guide(enc: Encoding) -> bool:
    """Whether a solve of ``enc`` should start from the guided first plan: the vehicle is
    piecewise affine (the car; the unicycle has no affine modes)."""
    return enc.problem.vehicle.n_modes > 1


def guide_budget(time_limit: float) -> float:
    """Seconds for the guided first plan within a solve of ``time_limit`` seconds."""
    return min(GUIDE_TIME, GUIDE_SHARE * time_limit)


def guided_first_hint(enc: Encoding, backend: str, budget: float) -> np.ndarray | None:
    """A complete solution of ``enc``'s MILP from :func:`encoders.heuristics.car_guide.guided_hint`
    within ``budget`` seconds, or None (no plan found, or a model the guide does not plan)."""
    try:
        found = guided_hint(enc, get_backend(backend), budget)
    except ValueError:
        return None
    return None if found is None else found[0]
