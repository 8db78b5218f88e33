"""A verified plan improved by MILP windows swept along it: the receding horizon at plan time.

A long mission's first plan is made stage by stage along the task route
(:func:`encoders.heuristics.staged.staged_plan`); each stage ends at rest, so the plan stops
after every stage and its cost is many times what the mission needs. The whole mission is too
long for one MILP, but every window of it is small. :func:`sweep_windows` re-plans the windows

    k .. k + W,   k = o, o + W/2, o + W, ...   (one pass; the offset o is 0, then W/4, 0, ...)

one after the other, each with the receding planner's own machinery
(:meth:`~mission_server.planning.receding.RecedingHorizonPlanner.make_step_on_plan`):
the window starts in the current plan's state at k, ends in its state at k + W (the plan after
the window is the reference tail; the last window ends in the plan's final state, its stop),
the samples before k are history, and the window MILP starts from the plan's own choices. A
window plan is taken only when it is cheaper and the monitor accepts the whole plan (history,
window, tail) against the specification; the current plan is a solution of every window, so no
window can make the plan worse or infeasible. Consecutive
windows overlap by half, so a stop at the end of one window lies inside the next. A pass takes
its windows in the order of their cost in the plan at the pass's start, the costliest first
(the stops), so that a sweep cut short by its time has spent it where the cost is. Passes
continue while one still lowers the cost by 1 % and time is left (``until``, or ``stop()``).

The result is the last plan taken: it satisfies the same dynamics (every window is the model's
discrete dynamics between two states of the plan) and the monitor's verdict on it was checked
after its last window. The caller still verifies it as a whole
(:func:`~mission_server.planning.verification.check_plan`) before it is flown.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from encoders.encoding.problem import EncoderOptions
from mission_server.planning.receding import RecedingHorizonPlanner, RecedingSettings

__all__ = ["SWEEP_WINDOW", "SWEEP_DEADLINE", "SWEEP_MIN_GAIN", "SweepResult", "sweep_windows"]

#: steps per window: 40 (20 s at dt 0.5) removes a stage's stop and the speed-up around it;
#: W = 20 left 4 of 5 of the cost (docs/benchmarks.md, "Long plans swept by MILP windows")
SWEEP_WINDOW = 40
#: seconds per window MILP (its warm start included)
SWEEP_DEADLINE = 0.5
#: a pass that lowers the cost by less than this share is the last
SWEEP_MIN_GAIN = 0.01


@dataclass
class SweepResult:
    """The swept plan and what the sweep did; ``cost_before`` / ``cost_after`` are the input
    costs sum_t w . |u(t)| of the plan given and of the plan returned."""

    states: np.ndarray
    inputs: np.ndarray
    cost_before: float
    cost_after: float
    windows: int
    accepted: int
    passes: int
    seconds: float

    @property
    def improved(self) -> bool:
        return self.cost_after < self.cost_before

    def describe(self) -> str:
        return (f"{self.windows} MILP windows in {self.passes} pass{'es' if self.passes != 1 else ''} "
                f"({self.accepted} taken, {self.seconds:.1f} s): cost {self.cost_before:.4g} -> {self.cost_after:.4g}")


def _cost(inputs: np.ndarray, weights: np.ndarray) -> float:
    return float(np.sum(np.abs(inputs) @ weights))


def sweep_windows(scenario, states: np.ndarray, inputs: np.ndarray, *, until: float,
                  encoding: EncoderOptions | None = None, backend: str = "scip", window: int = SWEEP_WINDOW,
                  deadline: float = SWEEP_DEADLINE, min_gain: float = SWEEP_MIN_GAIN,
                  stop: Callable[[], bool] | None = None) -> SweepResult:
    """Sweep MILP windows along the verified plan (``states`` (N+1, n), ``inputs`` (N, m)) of
    ``scenario`` (a planning scenario: ``problem``, ``horizon``, ``cost_weights``...) until the
    monotonic time ``until`` or ``stop()`` (module docstring). ``encoding``: the options of the
    plan's own encoding (its margins). The passes end once one lowers the cost by less than
    the share ``min_gain``."""
    if window < 2:
        raise ValueError(f"a sweep window needs at least 2 steps, got {window}")
    t0 = time.monotonic()
    states, inputs = np.asarray(states, dtype=float), np.asarray(inputs, dtype=float)
    n = inputs.shape[0]
    weights = np.broadcast_to(np.asarray(scenario.cost_weights, dtype=float).reshape(-1), (inputs.shape[1],))
    before = _cost(inputs, weights)
    planner = RecedingHorizonPlanner(
        scenario.with_horizon(n),
        RecedingSettings(window=window, backend=backend, deadline=deadline, improvement="inline", threads=1,
                         full_replan_max_steps=0, keep_end=True,
                         encoding=encoding if encoding is not None else EncoderOptions()),
        states, inputs)
    step = max(window // 2, 1)
    windows = accepted = passes = 0
    offsets = (0, max(step // 2, 1))
    out_of_time = False
    while not out_of_time:
        taken = 0
        per_step = np.abs(planner.plan_inputs) @ weights
        pass_before = float(per_step.sum())
        starts = np.arange(offsets[passes % 2], n - 1, step)
        load = np.array([per_step[k : k + window].sum() for k in starts])
        for k in starts[np.argsort(-load, kind="stable")]:  # the costliest windows first
            k = int(k)
            if time.monotonic() + deadline > until or (stop is not None and stop()):
                out_of_time = True
                break
            rec = planner.make_step_on_plan(k)
            windows += 1
            taken += bool(rec.accepted)
        passes += 1
        accepted += taken
        if not taken or _cost(planner.plan_inputs, weights) > (1.0 - min_gain) * pass_before:
            break
    planner.close()
    return SweepResult(planner.plan_states.copy(), planner.plan_inputs.copy(), before,
                       _cost(planner.plan_inputs, weights), windows, accepted, passes, time.monotonic() - t0)
