"""A lower bound valid for the exact unicycle: the task bound of its chord relaxation.

Over a step the exact unicycle moves its position by a chord c with |c|_2 <= dt |u1| (a chord
is no longer than its arc) and pays w1 |u1| + w2 |u2| >= w1 |c|_2 / dt. The chord relaxation
is the linear model p(t+1) = p(t) + dt sum_i v_i e_i over the M directions
e_i = (cos(i pi / M), sin(i pi / M)), each |v_i| <= s_max, with cost
w1 cos(pi / (2M)) sum_i |v_i|. For a chord c = dt v, the least sum |v_i| is the gauge of v of
the regular 2M-gon with vertices +-e_i, which is at most |v|_2 / cos(pi / (2M)) (the polygon's
inradius), so the relaxed cost of the same samples is at most w1 |v|_2 <= the unicycle's cost.
Its reachable chords contain the disk of radius dt s_max. The spec, the workspace and the
avoided regions hold at the same samples; between samples the relaxation is not asked to
clear anything (the chord of a clear arc may cut a corner). So every exact unicycle plan
maps to a relaxed plan of no greater cost, and the task bound of the relaxation
(:func:`encoders.bounds.search.task_bound` with obstacles at the samples only, clearance 0)
is a lower bound for the exact model, not only for a lattice of its motions.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from encoders.bounds.search import TaskBound, task_bound
from encoders.encoding.problem import PlanningProblem
from vehicles import build_model

#: directions of the chord relaxation (cost within cos(pi / 16) = 0.981 of the chord's length)
DIRECTIONS = 8


def chord_problem(problem: PlanningProblem, directions: int = DIRECTIONS, speed_scale: float = 1.0) -> PlanningProblem:
    """The chord relaxation of a unicycle ``problem`` (module docstring). A ``speed_scale`` < 1
    bounds each direction's speed by that share of the unicycle's: no longer a relaxation, a
    slower point vehicle whose dwell timings leave the unicycle time to turn."""
    v = problem.vehicle
    s_max = speed_scale * max(abs(float(v.input_lower[0])), abs(float(v.input_upper[0])))
    if not math.isfinite(s_max):
        raise ValueError("the chord relaxation needs a finite speed bound")
    dt = v.dt
    angles = np.arange(directions) * math.pi / directions
    B = dt * np.stack([np.cos(angles), np.sin(angles)])
    lin = build_model("linear", {"A": [[1.0, 0.0], [0.0, 1.0]], "B": B.tolist(), "position": [0, 1],
                                 "input_bounds": [[-s_max, s_max]] * directions}, dt)
    w1 = float(problem.weights[0]) * math.cos(math.pi / (2 * directions))
    x0 = np.asarray(problem.initial_state, dtype=float)[list(v.position_index)]
    return dataclasses.replace(problem, vehicle=lin, initial_state=x0, cost_weights=np.full(directions, w1),
                               terminal_state=None)


def chord_task_bound(problem: PlanningProblem, time_limit: float, gap: float = 0.005) -> TaskBound:
    """The task bound of the chord relaxation: ``bound`` is valid for the exact unicycle; the
    dwell ``starts`` and ``states`` (positions) are the relaxation's best plan. Raises
    :class:`~encoders.bounds.relaxation.NotApplicable` when the task bound does not cover it."""
    return task_bound(chord_problem(problem), gap=gap, time_limit=time_limit, obstacles=True,
                      obstacle_time=time_limit, intersample=False, clearance=0.0)


def slow_task_plan(problem: PlanningProblem, time_limit: float, speed_scale: float = 0.6) -> TaskBound:
    """The task bound's best plan of a slower point vehicle (two axes, each at most
    ``speed_scale`` times the unicycle's speed; its bound is not one of the unicycle): dwell
    starts the unicycle can usually keep."""
    return task_bound(chord_problem(problem, directions=2, speed_scale=speed_scale), gap=0.02,
                      time_limit=time_limit, obstacles=True, obstacle_time=time_limit, intersample=True,
                      clearance=0.0)
