"""A first plan of the unicycle's arc lattice, leg by leg between given dwell starts.

The full lattice MILP of a survey mission is large and solvers find no first plan of it for a
long time. With the dwells' first samples given (e.g. those of a relaxation's best plan), the
mission falls apart into legs: leg i runs from the end of the previous dwell (or the start) to
the end of dwell i, and its MILP (a window of the same encoding, the samples before it as
fixed history) is small; its lattice edges are fixed by diving in its LP relaxation
(:func:`dive`), which is tight, and the rest (the spec's and the obstacles' binaries) is then
solved as a MILP; where the dive fails within its share of the leg's time, the solver is given
the leg's whole MILP. Each leg is held inside its dwell's convex region (with the encoder's
margin) on the dwell's samples; the legs are solved in time order, each from the exact state
the previous one ended in (each within an even share of the time left, its best plan then;
a leg without a plan, e.g. too early for the unicycle, which must turn, is retried one step
later),
and a last window runs from the last dwell to the end. The concatenation is a
plan of the full problem's lattice (each leg's rows are those of the full encoding on its
samples, the spec checked with the history), to be used as a hint; the caller verifies it.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

import numpy as np

from encoders.encoding.context import SOLVER_MARGIN
from encoders.encoding.encoder import encode
from encoders.encoding.problem import EncoderOptions, EncodingError, PlanningProblem
from encoders.solvers.backends import Backend, SolveSettings
from encoders.solvers.highs_lp import Lp

#: a binary further than this from 0 and 1 is fractional
FRACTIONAL = 1e-6
#: binaries fixed per LP of the dive (one at a time after a batch made the LP infeasible)
BATCH = 1
#: share of a leg's time for the dive; a leg whose dive fails is solved by the MILP solver
DIVE_SHARE = 0.5
#: infeasible LPs after which a dive gives up (the leg's MILP gets the rest of its time): a
#: dive that has to back off this often is lost in a search the MILP solver does better
MAX_BACKTRACKS = 40


def leg_plan(problem: PlanningProblem, dwells: Sequence[tuple[str, int, int]], backend: Backend,
             time_budget: float, options: EncoderOptions | None = None, gap: float = 0.02
             ) -> tuple[np.ndarray, np.ndarray] | None:
    """(states (N+1, 3), inputs (N, 2)) of a lattice plan whose dwell (region, first sample,
    length) of ``dwells`` each hold, or None when a leg has no plan within the budget."""
    options = dataclasses.replace(options or EncoderOptions(), task_bound="off")
    deadline = time.perf_counter() + time_budget
    N = problem.horizon
    x = np.asarray(problem.initial_state, dtype=float)
    states, inputs = [x], []
    a = 0
    order = sorted(dwells, key=lambda d: d[1])
    for i, (region_name, first, length) in enumerate(order):
        delay = max(0, a + 1 - first)
        share = time.perf_counter() + (deadline - time.perf_counter()) / (len(order) - i + 0.5)
        traj = None
        while traj is None:
            b = first + delay + length - 1
            if b > N or time.perf_counter() >= share:
                return None
            if b <= a:
                break
            positions = np.array([s[:2] for s in states[:a]]).reshape(a, 2)
            leg = dataclasses.replace(problem, start=a, initial_state=x, window_end=b,
                                      history=positions if a > 0 else None)
            traj = _solve_leg(leg, options, backend, share, gap, (region_name, first + delay, b))
            if traj is None:
                delay += 1  # too early for the unicycle (it must turn): one step later
        if traj is None:
            continue
        states.extend(traj.states[1:])
        inputs.extend(traj.inputs)
        x, a = traj.states[-1], b
    if a < N:  # after the last dwell: the cheapest safe way to the end (usually a stop)
        leg = dataclasses.replace(problem, start=a, initial_state=x, window_end=N,
                                  history=np.array([s[:2] for s in states[:a]]).reshape(a, 2))
        traj = _solve_leg(leg, options, backend, deadline, gap, None)
        if traj is None:
            return None
        states.extend(traj.states[1:])
        inputs.extend(traj.inputs)
    return np.array(states), np.array(inputs)


def _solve_leg(leg: PlanningProblem, options: EncoderOptions, backend: Backend, deadline: float, gap: float,
               dwell: tuple[str, int, int] | None):
    """The trajectory of one leg's window, held in the dwell's region (name, first, last
    sample) when given; None without a plan."""
    try:
        enc = encode(leg, options)
    except EncodingError:
        return None
    if dwell is not None:
        name, first, last = dwell
        region = leg.regions[name]
        if len(region.pieces) == 1:
            H, k = region.pieces[0].H, region.pieces[0].k
            times = np.arange(max(first, leg.start + 1), last + 1)
            if times.size:
                P = enc.states[times - leg.start][:, :2]
                enc.model.add_rows(np.repeat(P, H.shape[0], axis=0), np.tile(H, (times.size, 1)),
                                   hi=np.tile(k - SOLVER_MARGIN, times.size), name=f"leg_{name}")
    dive(enc, dive_deadline(deadline))  # on failure the MILP is solved as it is
    left = deadline - time.perf_counter()
    if left <= 0:
        return None
    res = backend.solve(enc.model, SolveSettings(time_limit=left, relative_gap=gap, threads=2))
    return enc.decode(res.x) if res.has_solution else None


def dive_deadline(deadline: float) -> float:
    """The dive's share of a leg's time: :data:`DIVE_SHARE` of what is left."""
    now = time.perf_counter()
    return now + DIVE_SHARE * max(deadline - now, 0.0)


def dive(enc, deadline: float) -> bool:
    """Fix the binaries of ``enc``'s MILP by diving in its LP relaxation: solve the LP, fix to 1
    the largest edge of each of the :data:`BATCH` earliest steps whose lattice edges are
    fractional (when none is, the other fractional binaries closest to 1), repeat; an
    infeasible LP undoes the last batch and goes on one binary at a time, and forbids a single
    binary whose fixing made it infeasible (a depth-first search: what was forbidden below a
    fixing is allowed again when that fixing is undone, since it was infeasible only with
    it). True when the LP solution is integral (its binaries then fixed as bounds of
    ``enc.model``); False (bounds unchanged) when the LP is infeasible, the time is up or the
    search backed off :data:`MAX_BACKTRACKS` times."""
    m = enc.model
    lp = Lp(m.objective, m.matrix, m.row_lower, m.row_upper, m.lower_bounds, m.upper_bounds)
    every = np.arange(m.num_variables)
    lb, ub = m.lower_bounds.copy(), m.upper_bounds.copy()
    binaries = np.flatnonzero(m.integrality)
    y, step = enc.lattice.y, enc.lattice.edges.step
    step_of = np.full(m.num_variables, -1, dtype=np.int64)
    step_of[y] = step
    fixed: list[list[int]] = []  # the batches fixed to 1, in order
    forbidden: list[list[int]] = [[]]  # forbidden[d]: binaries ruled out with fixed[:d] fixed
    batch, backtracks = BATCH, 0
    for _ in range(4 * binaries.size + 10):
        if time.perf_counter() >= deadline:
            return False
        lp.set_cols(every, lb, ub)
        status, _, x = lp.solve()
        if status == "error" or time.perf_counter() >= deadline:
            return False
        if x is None:
            backtracks += 1
            if not fixed or backtracks > MAX_BACKTRACKS:
                return False
            released = forbidden.pop()  # ruled out only under the fixing undone now
            ub[released] = m.upper_bounds[released]
            last = fixed.pop()
            lb[last] = m.lower_bounds[last]
            if len(last) > 1:  # undo the batch, go on one at a time
                batch = 1
                continue
            ub[last] = 0.0  # that choice leads nowhere: forbid it
            forbidden[-1].extend(last)
            continue
        v = x[binaries]
        frac = (v > FRACTIONAL) & (v < 1.0 - FRACTIONAL)
        if not np.any(frac):
            on = np.where(v > 0.5, 1.0, 0.0)
            m.set_bounds(binaries, on, on)
            return True
        cand = binaries[frac]
        lattice = cand[step_of[cand] >= 0]
        if lattice.size:  # the largest edge of each of the earliest fractional steps
            pick = []
            for t in np.unique(step_of[lattice])[:batch]:
                at = np.flatnonzero(step == t)
                pick.append(int(y[at[np.argmax(x[y[at]])]]))
        else:  # the other binaries closest to 1
            pick = [int(j) for j in cand[np.argsort(-x[cand])[:batch]]]
        lb[pick] = 1.0
        fixed.append(pick)
        forbidden.append([])
    return False
