"""A fast first plan for the piecewise-affine car: a point-mass plan, tracked by one LP.

The car's MILP (17 heading modes per step, convex-hull selection) gives the solver nothing to
dive on: SCIP finds no first solution for a far task within minutes. Without the mode
binaries the same problem is easy, so :func:`car_first_plan` splits it:

1. **Surrogate.** The same planning problem with a double integrator (per-axis velocity bound
   v, acceleration bound a, starting at rest), planned with extra margins: inset and clearance
   of the encoder options plus ``margin`` (0.2 m), by
   :func:`encoders.heuristics.staged.windowed_sequential_plan` (falling back to the full surrogate
   MILP, first solution). Several (v, a) are tried in turn.
2. **Robust literals.** A literal of the NNF spec is *robustly true* for the surrogate at
   sample t when R is entered at least ``options.inset + corridor_margin`` deep in one of its
   convex pieces, or left at least ``options.clearance + corridor_margin`` beyond a face of
   every piece. The spec with every literal L renamed to its own atom must hold on these
   labels (checked by the monitor); since an NNF formula is monotone in its literals, any
   trajectory on which every robustly true literal holds satisfies the spec too.
3. **Headings.** A mode k(s) per step by dynamic programming over the modes (Viterbi):
   cost sum_s |p_ref(s+1) - p_ref(s)| / dt * |wrap(theta_k - dir_ref(s))| (a stopped surrogate
   asks, weakly, for the direction of its next move, so the car turns while it dwells), a
   step may only go between modes whose theta intervals are within one step's largest turn,
   and k(0) is the mode of the initial state.
4. **Tracking LP.** With the modes fixed the dynamics are affine, x(s+1) = A_k(s) x(s) +
   B_k(s) u(s) + c_k(s) (the MILP's own rows), and theta(s) is kept strictly inside the
   interval of k(s) (by 1e-5 rad, so that ``model.step`` picks that same mode). The LP
   minimises the scenario cost sum_s w . |u(s)| + ``tracking_weight`` * sum_s |p(s) - p_ref(s)|_1
   subject to the input and state bounds, the workspace, the loop and the **corridor**:
   every robustly true literal at its sample (inside: all faces of the chosen piece with
   the encoder's inset; outside: beyond the surrogate's farthest face of each piece by the
   encoder's clearance), and, for every region the spec always avoids, both ends of every
   segment beyond the same face (the face the surrogate's segment clears most), which keeps
   the straight segment off the region even when it moves (see :mod:`encoders.encoding.safety`).
5. **Check.** The states are recomputed with ``model.simulate`` from the LP's inputs (so the
   dynamics hold to round-off), then the monitor (spec), the workspace, the inter-sample
   clearance (shapely) and the bounds are checked. The first plan that passes is returned.

Hand the result to :func:`encoders.heuristics.hints.complete_hint` (or use :func:`guided_hint`)
to get a complete solution vector of the full MILP for the solver.

**Improvement.** From a complete solution the solver alone improves slowly (its bound stays
near 0, so no gap closes). :func:`improve_car_plan` is a large-neighbourhood search on the
mode binaries: each round fixes to 0 the mode binaries more than ``band`` modes away from the
incumbent's mode at every step and lets the solver improve the incumbent (given as a hint) in
that restricted full MILP; an improvement re-centres the band. :func:`plan_car` strings it
together for a time budget: first plans from every surrogate, the search from each (best
first), then the solver on the full MILP from the best.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import shapely

from encoders.encoding.context import SOLVER_MARGIN, ModelContext
from encoders.encoding.encoder import Encoding, encode
from encoders.encoding.problem import EncoderOptions, PlanningProblem
from encoders.encoding.safety import always_avoided
from encoders.heuristics.hints import complete_hint
from encoders.heuristics.staged import margin_labels, relabel_literals, spec_literals, windowed_sequential_plan
from encoders.milp.model import INF, MilpModel
from encoders.mtl import holds
from encoders.mtl.nnf import to_nnf
from encoders.mtl.syntax import Formula, atoms
from encoders.regions import Region, labels
from encoders.solvers.backends import Backend, HighsBackend, SolveSettings
from vehicles import build_model

__all__ = [
    "Surrogate",
    "GuideSettings",
    "car_first_plan",
    "car_plans",
    "plan_car",
    "CarPlan",
    "guided_hint",
    "improve_car_plan",
    "mode_variables",
    "surrogate_problem",
    "heading_sequence",
    "tracking_lp",
    "robust_literals",
    "plan_problems",
]

#: theta is kept this far (rad) inside the interval of its step's mode
THETA_MARGIN = 1e-5
#: extra metres on top of the encoder's inset / clearance (and its SOLVER_MARGIN) in the LP's rows
ROW_MARGIN = 1e-4


@dataclass(frozen=True)
class Surrogate:
    """A double integrator standing in for the car: per-axis bounds (m/s, m/s^2)."""

    velocity: float
    acceleration: float


#: tried in this order; the car (3 m/s, 1.5 rad/s) can follow all of them
DEFAULT_SURROGATES = (Surrogate(2.0, 2.0), Surrogate(2.5, 2.5), Surrogate(1.5, 1.0))


@dataclass
class GuideSettings:
    """Knobs of :func:`car_first_plan` (metres, seconds)."""

    surrogates: tuple[Surrogate, ...] = DEFAULT_SURROGATES
    margin: float = 0.2  # extra inset / clearance of the surrogate plan
    corridor_margin: float = 0.1  # a surrogate literal is robust from this extra margin on
    tracking_weight: float = 0.01  # per metre of |p - p_ref|_1, beside the scenario's cost
    stage_time: float = 3.0  # per stage MILP of the windowed sequential surrogate plan
    full_fallback: bool = True  # full surrogate MILP when the sequential plan fails
    extra_surrogate_time: float = 10.0  # car_plans: at most this per surrogate after the first plan

    def __post_init__(self) -> None:
        if not self.surrogates:
            raise ValueError("GuideSettings.surrogates: give at least one surrogate")
        if not (self.margin > self.corridor_margin >= 0):
            raise ValueError("GuideSettings: need margin > corridor_margin >= 0 (metres)")
        if self.tracking_weight < 0 or self.stage_time <= 0:
            raise ValueError("GuideSettings: tracking_weight must be >= 0 and stage_time > 0")


# ----------------------------------------------------------------------------- surrogate
def surrogate_problem(problem: PlanningProblem, velocity: float, acceleration: float) -> PlanningProblem:
    """``problem`` with a double integrator (at rest at the car's position) for the vehicle."""
    di = build_model("double_integrator", {"bounds": {"velocity": velocity, "acceleration": acceleration}},
                     problem.dt)
    ix, iy = problem.vehicle.position_index
    x0 = np.asarray(problem.initial_state, dtype=float)
    return dataclasses.replace(
        problem,
        vehicle=di,
        initial_state=np.array([x0[ix], x0[iy], 0.0, 0.0]),
        cost_weights=np.ones(2),
        terminal_state=None,
    )


def _surrogate_plan(problem, sur: Surrogate, backend, options, settings, deadline, say):
    q = surrogate_problem(problem, sur.velocity, sur.acceleration)
    opts = dataclasses.replace(options, inset=options.inset + settings.margin,
                               clearance=options.clearance + settings.margin)
    left = deadline - time.perf_counter()
    plan = windowed_sequential_plan(q, backend, opts, time_budget=left, stage_time=settings.stage_time)
    if plan is not None:
        return plan[0]
    left = deadline - time.perf_counter()
    if not settings.full_fallback or left <= 1.0:
        return None
    say(f"surrogate {sur}: sequential plan failed, full surrogate MILP")
    enc = encode(q, opts)
    if enc.infeasible_reasons:
        return None
    res = backend.solve(enc.model, SolveSettings(time_limit=left, stop_at_first=True, threads=1))
    return enc.decode(res.x).states if res.has_solution else None


# --------------------------------------------------------------------------- literals
def _piece_offsets(region: Region, piece, times: np.ndarray) -> np.ndarray:
    """k_f(t) (T, F): the piece's offsets at the given times (a moving region translates)."""
    return piece.k[None, :] + (times[:, None] * region.velocity[None, :]) @ piece.H.T


def robust_literals(
    spec: Formula, regions, positions: np.ndarray, dt: float, inset: float, clearance: float
) -> dict[str, np.ndarray]:
    """Labels ``in_<literal>`` of the literals of ``spec`` (NNF) that hold with margins on
    ``positions``: :func:`encoders.heuristics.staged.margin_labels`."""
    return margin_labels(spec, regions, positions, dt, inset, clearance)


# ---------------------------------------------------------------------------- headings
def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _max_turn(model) -> float:
    """Largest change of the mode state in one step over the input box (inf if unbounded)."""
    s = model.mode_state
    rates = []
    for mode in model.modes:
        if np.any(np.abs(mode.A[s] - np.eye(model.n_states)[s]) > 1e-12) or abs(mode.c[s]) > 1e-12:
            return math.inf
        b = np.abs(mode.B[s])
        lim = np.maximum(np.abs(model.input_lower), np.abs(model.input_upper))
        rates.append(float(np.sum(np.where(b > 0, b * lim, 0.0))))
    return max(rates)


def heading_sequence(model, reference: np.ndarray, theta0: float) -> np.ndarray:
    """Mode k(s) for the steps s = 0..W-1 along ``reference`` positions (W+1, 2): Viterbi.

    Stage cost of mode k at step s: speed(s) * |wrap(heading_k - direction(s))| where
    direction(s) is the direction of reference(s+1) - reference(s); a step where the reference
    stands still (below 0.05 m/s) takes the direction of its next move at weight 0.05, and none
    after its last move. Moving between modes k, j costs 0.01 and is allowed when their theta
    intervals are at most one step's largest turn apart. k(0) is the mode of theta0.
    """
    headings = np.asarray(model.extras.get("headings", ()), dtype=float)
    if model.mode_state is None or headings.size != model.n_modes:
        raise ValueError("heading_sequence needs a model with one heading per mode (the car)")
    lo, hi = model.mode_lower, model.mode_upper
    K = headings.size
    d = np.diff(np.asarray(reference, dtype=float), axis=0)
    W = d.shape[0]
    speed = np.linalg.norm(d, axis=1) / model.dt
    moving = speed > 0.05
    direction = np.full(W, np.nan)
    weight = np.zeros(W)
    nxt = math.nan
    for s in range(W - 1, -1, -1):
        if moving[s]:
            nxt = math.atan2(d[s, 1], d[s, 0])
            direction[s], weight[s] = nxt, speed[s]
        elif not math.isnan(nxt):
            direction[s], weight[s] = nxt, 0.05
    err = np.abs(_wrap(headings[None, :] - np.nan_to_num(direction)[:, None]))
    cost = np.where(np.isnan(direction)[:, None], 0.0, weight[:, None] * err)
    cost += 1e-3 * np.abs(headings)[None, :]  # of equal modes, the smaller |theta|
    gap = np.maximum(lo[None, :] - hi[:, None], lo[:, None] - hi[None, :])
    move = np.where(gap <= _max_turn(model) + 1e-12, 0.01 * (1 - np.eye(K)), np.inf)  # [new, old]
    k0 = model.mode_of(np.where(np.arange(model.n_states) == model.mode_state, theta0, 0.0))
    value = np.full(K, np.inf)
    value[k0] = cost[0, k0]
    back = np.zeros((W, K), dtype=np.int64)
    for s in range(1, W):
        total = value[None, :] + move
        back[s] = np.argmin(total, axis=1)
        value = total[np.arange(K), back[s]] + cost[s]
    k = np.zeros(W, dtype=np.int64)
    k[-1] = int(np.argmin(value))
    for s in range(W - 1, 0, -1):
        k[s - 1] = back[s, k[s]]
    return k


# ----------------------------------------------------------------------------- tracking
class _Rows:
    """Single rows "lo <= a . x[cols] <= hi" collected, then added as one block each width."""

    def __init__(self) -> None:
        self.rows: dict[int, list] = {}

    def add(self, cols, coefs, lo=-INF, hi=INF) -> None:
        cols = np.atleast_1d(np.asarray(cols, dtype=np.int64))
        self.rows.setdefault(cols.size, []).append((cols, np.atleast_1d(np.asarray(coefs, float)), lo, hi))

    def emit(self, model: MilpModel, name: str) -> None:
        for rows in self.rows.values():
            model.add_rows(np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows]),
                           np.array([r[2] for r in rows]), np.array([r[3] for r in rows]), name=name)


def tracking_lp(
    problem: PlanningProblem,
    reference: np.ndarray,
    modes: np.ndarray,
    options: EncoderOptions,
    *,
    corridor_margin: float = 0.1,
    tracking_weight: float = 0.01,
    time_limit: float = 30.0,
) -> tuple[np.ndarray, np.ndarray] | None:
    """States (N+1, n) and inputs (N, m) of the car along ``reference`` (N+1, 2) with the mode
    of every step fixed to ``modes`` (N,): the LP of the module docstring (step 4), solved by
    HiGHS; the states are then recomputed by ``model.simulate``. None when the LP has no
    solution (the corridor cannot be followed with these modes)."""
    model = problem.vehicle
    N = problem.horizon
    n, m = model.n_states, model.n_inputs
    ix, iy = model.position_index
    ref = np.asarray(reference, dtype=float)
    modes = np.asarray(modes, dtype=np.int64)
    if ref.shape != (N + 1, 2) or modes.shape != (N,):
        raise ValueError(f"tracking_lp: need {N + 1} reference positions and {N} modes, "
                         f"got {ref.shape} and {modes.shape}")
    x0 = np.asarray(problem.initial_state, dtype=float)
    if model.mode_of(x0) != modes[0]:
        raise ValueError("tracking_lp: the first mode must be the mode of the initial state")
    lp = MilpModel("car_tracking")
    s_lo = np.tile(model.state_lower, (N + 1, 1))
    s_hi = np.tile(model.state_upper, (N + 1, 1))
    th = model.mode_state
    s_lo[:N, th] = np.maximum(s_lo[:N, th], model.mode_lower[modes] + THETA_MARGIN)
    s_hi[:N, th] = np.minimum(s_hi[:N, th], model.mode_upper[modes] - THETA_MARGIN)
    s_lo[0], s_hi[0] = x0, x0
    X = lp.add_variables((N + 1, n), s_lo, s_hi, name="x")
    U = lp.add_variables((N, m), np.tile(model.input_lower, (N, 1)), np.tile(model.input_upper, (N, 1)), name="u")
    A = np.stack([model.modes[k].A for k in modes])
    B = np.stack([model.modes[k].B for k in modes])
    C = np.stack([model.modes[k].c for k in modes])
    cols = np.concatenate([X[1:][:, :, None], np.broadcast_to(X[:-1][:, None, :], (N, n, n)),
                           np.broadcast_to(U[:, None, :], (N, n, m))], axis=2).reshape(N * n, -1)
    coefs = np.concatenate([np.ones((N, n, 1)), -A, -B], axis=2).reshape(N * n, -1)
    lp.add_rows(cols, coefs, C.ravel(), C.ravel(), name="dynamics")
    # cost: sum w |u| (+ tracking)
    S = lp.add_variables((N, m), 0.0, INF, name="abs_u")
    pair = np.stack([S.ravel(), U.ravel()], 1)
    lp.add_rows(pair, np.array([[1.0, -1.0]]), lo=0.0, name="abs_pos")
    lp.add_rows(pair, np.array([[1.0, 1.0]]), lo=0.0, name="abs_neg")
    lp.add_objective(S.ravel(), np.tile(problem.weights, N))
    P = X[:, [ix, iy]]
    if tracking_weight > 0:
        E = lp.add_variables((N + 1, 2), 0.0, INF, name="err")
        pe = np.stack([E.ravel(), P.ravel()], 1)
        lp.add_rows(pe, np.array([[1.0, -1.0]]), lo=-ref.ravel(), name="err_pos")
        lp.add_rows(pe, np.array([[1.0, 1.0]]), lo=ref.ravel(), name="err_neg")
        lp.add_objective(E[1:].ravel(), tracking_weight)
    rows = _Rows()
    if problem.workspace is not None:
        (piece,) = problem.workspace.pieces
        for s in range(1, N + 1):
            for f in range(piece.H.shape[0]):
                rows.add(P[s], piece.H[f], hi=piece.k[f] - ROW_MARGIN)  # > the encoder's SOLVER_MARGIN
    if problem.loop:
        goal = x0[[ix, iy]] if problem.loop_position is None else np.asarray(problem.loop_position, float)
        for j in range(2):
            rows.add(P[N, j], 1.0, lo=goal[j], hi=goal[j])
    if not _corridor(problem, ref, P, options, corridor_margin, rows):
        return None
    rows.emit(lp, "corridor")
    res = HighsBackend().solve(lp, SolveSettings(time_limit=time_limit, threads=1, relative_gap=1e-6))
    if not res.has_solution:
        return None
    inputs = np.clip(res.x[U], model.input_lower, model.input_upper)
    states = model.simulate(x0, inputs)
    if any(model.mode_of(x) != k for x, k in zip(states[:-1], modes)):
        return None  # the LP's theta left its interval (numerically): give up on this one
    return states, inputs


def _corridor(problem, ref, P, options, corridor_margin, rows: _Rows) -> bool:
    """Corridor rows (module docstring, step 4); False when the reference is not robust."""
    spec = to_nnf(problem.spec)
    N, dt = problem.horizon, problem.dt
    times = np.arange(N + 1) * dt
    inset = max(options.inset, SOLVER_MARGIN) + ROW_MARGIN
    clear = options.clearance + ROW_MARGIN
    thr_in = options.inset + corridor_margin
    thr_out = options.clearance + corridor_margin
    avoided = always_avoided(spec, dt, N)
    for positive, name in spec_literals(spec):
        region = problem.regions[name]
        offsets = [_piece_offsets(region, pc, times) for pc in region.pieces]
        margins = [ref @ pc.H.T - k for pc, k in zip(region.pieces, offsets)]  # > 0 beyond
        if positive:
            for t in range(1, N + 1):
                deep = [(-mg[t]).min() for mg in margins]
                j = int(np.argmax(deep))
                if deep[j] >= thr_in:
                    H, k = region.pieces[j].H, offsets[j][t]
                    for f in range(H.shape[0]):
                        rows.add(P[t], H[f], hi=k[f] - inset)
            continue
        first, last = avoided.get(name, (N + 1, N + 1))
        segments = range(max(first, 0), min(last, N))
        covered = set(segments) | {s + 1 for s in segments}
        for t in range(1, N + 1):
            if t in covered:
                continue  # done by the segment rows below
            for pc, k, mg in zip(region.pieces, offsets, margins):
                f = int(np.argmax(mg[t]))
                if mg[t, f] >= thr_out:
                    rows.add(P[t], -pc.H[f], hi=-(k[t, f] + clear))
        for s in segments:
            for pc, k, mg in zip(region.pieces, offsets, margins):
                both = np.minimum(mg[s], mg[s + 1])
                f = int(np.argmax(both))
                if both[f] < thr_out:
                    return False
                for t in (s, s + 1):
                    if t > 0:
                        rows.add(P[t], -pc.H[f], hi=-(k[t, f] + clear))
    return True


# -------------------------------------------------------------------------------- checks
def plan_problems(problem: PlanningProblem, states: np.ndarray, inputs: np.ndarray) -> list[str]:
    """What is wrong with a full-horizon car plan (empty list: nothing): exact dynamics,
    bounds, workspace, the spec (monitor) and the inter-sample clearance of the regions the
    spec always avoids."""
    model = problem.vehicle
    N, dt = problem.horizon, problem.dt
    out: list[str] = []
    X, U = np.asarray(states, float), np.asarray(inputs, float)
    sim = model.simulate(X[0], U)
    res = float(np.max(np.abs(sim - X)))
    if res > 1e-6 * max(1.0, float(np.max(np.abs(X)))):
        out.append(f"dynamics residual {res:.2e}")
    if not np.allclose(X[0], problem.initial_state, atol=1e-9):
        out.append("initial state differs")
    tol = 1e-7
    if np.any(U < model.input_lower - tol) or np.any(U > model.input_upper + tol):
        out.append("input out of bounds")
    if np.any(X < model.state_lower - tol) or np.any(X > model.state_upper + tol):
        out.append("state out of bounds")
    pos = X[:, list(model.position_index)]
    if problem.workspace is not None and not np.all(problem.workspace.contains(pos, 0.0)):
        out.append("leaves the workspace")
    if not holds(problem.spec, labels(problem.regions, pos, dt), dt):
        out.append("the spec does not hold (monitor)")
    for name, (a, b) in always_avoided(to_nnf(problem.spec), dt, N).items():
        region = problem.regions[name]
        for s in range(max(a, 0), min(b, N)):
            seg = shapely.LineString([pos[s] - region.velocity * s * dt,
                                      pos[s + 1] - region.velocity * (s + 1) * dt])
            if seg.intersects(region.polygon):
                out.append(f"segment {s}-{s + 1} touches {name}")
                break
    return out


# --------------------------------------------------------------------------------- entry
def car_plans(
    problem: PlanningProblem,
    backend: Backend,
    options: EncoderOptions | None = None,
    time_budget: float = 60.0,
    *,
    settings: GuideSettings | None = None,
    log: Callable[[str], None] | None = None,
) -> Iterator[tuple[Surrogate, np.ndarray, np.ndarray]]:
    """(surrogate, states (N+1, n), inputs (N, m)) of a checked car plan for each surrogate of
    ``settings`` that leads to one within ``time_budget`` seconds, in the settings' order.
    The full surrogate MILP fallback is used only until a first plan has been found."""
    options = options or EncoderOptions()
    settings = settings or GuideSettings()
    say = log or (lambda msg: None)
    model = problem.vehicle
    if model.is_lti or len(model.extras.get("headings", ())) != model.n_modes:
        raise ValueError("car_first_plan needs a piecewise-affine model with heading modes (the car)")
    if problem.start != 0 or problem.end != problem.horizon:
        raise ValueError("car_first_plan plans the full horizon only (start 0, no window end)")
    missing = atoms(problem.spec) - set(problem.regions)
    if missing:
        raise ValueError(f"the specification names unknown regions: {', '.join(sorted(missing))}")
    t0 = time.perf_counter()
    deadline = t0 + time_budget
    spec = to_nnf(problem.spec)
    relabelled = relabel_literals(spec)
    theta0 = float(np.asarray(problem.initial_state, float)[model.mode_state])
    found = False
    for sur in settings.surrogates:
        if time.perf_counter() >= deadline:
            break
        ts = time.perf_counter()
        sur_settings = settings if not found else dataclasses.replace(settings, full_fallback=False)
        sur_deadline = deadline if not found else min(deadline, ts + settings.extra_surrogate_time)
        ref_states = _surrogate_plan(problem, sur, backend, options, sur_settings, sur_deadline, say)
        if ref_states is None:
            say(f"surrogate {sur}: no plan ({time.perf_counter() - ts:.1f} s)")
            continue
        ref = ref_states[:, :2]
        robust = robust_literals(spec, problem.regions, ref, problem.dt,
                                 options.inset + settings.corridor_margin,
                                 options.clearance + settings.corridor_margin)
        if not holds(relabelled, robust, problem.dt):
            say(f"surrogate {sur}: its plan is not robust enough for a corridor")
            continue
        modes = heading_sequence(model, ref, theta0)
        plan = tracking_lp(problem, ref, modes, options, corridor_margin=settings.corridor_margin,
                           tracking_weight=settings.tracking_weight,
                           time_limit=max(1.0, deadline - time.perf_counter()))
        if plan is None:
            say(f"surrogate {sur}: the car cannot follow its corridor")
            continue
        problems = plan_problems(problem, *plan)
        if problems:
            say(f"surrogate {sur}: tracked plan rejected: {'; '.join(problems)}")
            continue
        say(f"surrogate {sur}: car plan after {time.perf_counter() - t0:.1f} s "
            f"(surrogate {time.perf_counter() - ts:.1f} s), "
            f"cost {float(np.sum(np.abs(plan[1]) @ problem.weights)):.3f}")
        found = True
        yield sur, plan[0], plan[1]


def car_first_plan(
    problem: PlanningProblem,
    backend: Backend,
    options: EncoderOptions | None = None,
    time_budget: float = 60.0,
    *,
    settings: GuideSettings | None = None,
    log: Callable[[str], None] | None = None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """States (N+1, n) and inputs (N, m) of a car plan that satisfies ``problem`` (checked:
    :func:`plan_problems` is empty), or None when no surrogate led to one within
    ``time_budget`` seconds. ``options`` are those of the full encoding that the plan will be
    handed to (its inset and clearance are met). See the module docstring for the method.

    Raises ValueError for a model without heading modes, or a receding-horizon window
    (``start`` > 0 or ``window_end`` < horizon), which this planner does not cover.
    """
    for _, states, inputs in car_plans(problem, backend, options, time_budget, settings=settings, log=log):
        return states, inputs
    return None


def guided_hint(
    encoding: Encoding,
    backend: Backend,
    time_budget: float = 60.0,
    *,
    settings: GuideSettings | None = None,
    log: Callable[[str], None] | None = None,
) -> tuple[np.ndarray, float] | None:
    """A complete solution vector of ``encoding`` (every variable, binaries included) from
    :func:`car_first_plan`, and its objective; None when no plan was found."""
    t0 = time.perf_counter()
    plan = car_first_plan(encoding.problem, backend, encoding.options, time_budget, settings=settings, log=log)
    if plan is None:
        return None
    left = max(5.0, time_budget - (time.perf_counter() - t0))
    return complete_hint(encoding, backend, plan[0], plan[1], time_limit=left)


# --------------------------------------------------------------------------- improvement
def mode_variables(encoding: Encoding) -> np.ndarray:
    """Indices (W, K) of the mode binaries of ``encoding`` (-1 where a step has none).

    Taken from ``encoding.mode_vars`` when the encoder provides it; otherwise rebuilt: the
    encoder creates a :class:`~encoders.encoding.context.ModelContext` before anything else, so a fresh
    context of the same problem and options numbers its variables the same way (checked on
    the variable blocks; RuntimeError when they differ)."""
    mv = getattr(encoding, "mode_vars", None)
    if mv is not None:
        return np.asarray(mv, dtype=np.int64)
    ctx = ModelContext(encoding.problem, encoding.options, name=encoding.options.encoding)
    if ctx.mode_vars is None:
        return np.zeros((encoding.problem.end - encoding.problem.start, 0), dtype=np.int64)
    ours = ctx.model.variable_block_names()
    theirs = encoding.model.variable_block_names()[: len(ours)]
    if ours != theirs:
        raise RuntimeError("mode_variables: the encoding's variable layout differs from a fresh "
                           "ModelContext; expose ctx.mode_vars as Encoding.mode_vars")
    return ctx.mode_vars


def improve_car_plan(
    encoding: Encoding,
    backend: Backend,
    x: np.ndarray,
    time_budget: float,
    *,
    band: int = 1,
    max_band: int = 2,
    round_time: float = 30.0,
    patience: int = 2,
    log: Callable[[str], None] | None = None,
) -> tuple[np.ndarray, float]:
    """Large-neighbourhood search on the mode binaries, from the complete solution ``x``.

    A round restricts the mode of every step to within ``band`` modes of the incumbent's
    (the other mode binaries fixed to 0; every other variable stays free) and lets the solver
    improve the incumbent, handed over as a hint, for at most ``round_time`` seconds. An
    improvement (by more than 0.1 %) is kept and the next round starts from it (re-centred);
    ``patience`` rounds in a row without one widen the band, up to ``max_band``, then the
    search stops. Every round's
    model is the full MILP with some binaries fixed, so each incumbent is a feasible point of
    the full MILP. Returns the best (x, objective).
    """
    say = log or (lambda msg: None)
    model = encoding.model
    x = np.asarray(x, dtype=float)
    obj = model.objective_value(x)
    mv = mode_variables(encoding)
    if mv.size == 0:
        return x, obj
    deadline = time.perf_counter() + time_budget
    K = mv.shape[1]
    has = mv >= 0
    lb, ub = model.lower_bounds.copy(), model.upper_bounds.copy()
    misses = 0
    while band <= max_band:
        left = deadline - time.perf_counter()
        if left < 1.0:
            break
        current = np.argmax(np.where(has, x[np.where(has, mv, 0)], -1.0), axis=1)
        off = has & (np.abs(np.arange(K)[None, :] - current[:, None]) > band)
        model.set_bounds(mv[off], 0.0, 0.0)
        try:
            res = backend.solve(model, SolveSettings(time_limit=min(round_time, left), relative_gap=1e-3,
                                                     threads=1, hint=x))
        finally:
            model.set_bounds(np.arange(model.num_variables), lb, ub)
        if res.has_solution and res.objective < obj - 1e-3 * max(1.0, abs(obj)):
            x, obj = res.x, float(res.objective)
            misses = 0
            say(f"mode band {band}: {obj:.4g}")
        else:
            misses += 1
            say(f"mode band {band}: no improvement ({res.status})")
            if misses >= patience:
                band, misses = band + 1, 0
    return x, obj


@dataclass
class CarPlan:
    """Outcome of :func:`plan_car`: the best complete solution vector and how it was found."""

    x: np.ndarray
    objective: float
    first_time: float  # seconds to the first complete solution
    first_objective: float
    starts: list[float]  # objective of the complete solution from each surrogate
    history: list[tuple[float, float]]  # (seconds, best objective) after each phase
    bound: float | None = None  # the solver's bound from the last phase (full MILP), if run


def plan_car(
    encoding: Encoding,
    backend: Backend,
    time_budget: float = 300.0,
    *,
    first_phase: float = 40.0,
    settings: GuideSettings | None = None,
    round_time: float = 30.0,
    max_band: int = 2,
    patience: int = 2,
    final_gap: float = 0.01,
    log: Callable[[str], None] | None = None,
) -> CarPlan | None:
    """First plans from every surrogate, then :func:`improve_car_plan` from each of them.

    Phase 1 (at most ``first_phase`` s): :func:`car_plans`, each completed by
    :func:`encoders.heuristics.hints.complete_hint`. Phase 2: the starts, best first, each improved
    with an equal share of the time left (the search from a start ends early when its
    neighbourhoods are exhausted, and its time passes on). Phase 3, when time is left: the
    solver on the full MILP from the best solution (relative gap ``final_gap``). Returns the
    best, or None when phase 1 found nothing."""
    t0 = time.perf_counter()
    elapsed = lambda: time.perf_counter() - t0  # noqa: E731
    say = log or (lambda msg: None)
    starts: list[tuple[np.ndarray, float]] = []
    first_time = None
    for _, states, inputs in car_plans(encoding.problem, backend, encoding.options,
                                       min(first_phase, time_budget), settings=settings, log=log):
        full = complete_hint(encoding, backend, states, inputs, time_limit=max(5.0, time_budget - elapsed()))
        if full is None:
            say("complete_hint failed on a checked plan (should not happen)")
            continue
        starts.append((full[0], float(full[1])))
        if first_time is None:
            first_time = elapsed()
    if not starts:
        return None
    first_objective = starts[0][1]
    starts.sort(key=lambda z: z[1])
    best_x, best = starts[0]
    history = [(elapsed(), best)]
    for i, (x, obj) in enumerate(starts):
        left = time_budget - elapsed()
        if left < 2.0:
            break
        x2, o2 = improve_car_plan(encoding, backend, x, left / (len(starts) - i), round_time=round_time,
                                  max_band=max_band, patience=patience, log=log)
        if o2 < best:
            best_x, best = x2, o2
        history.append((elapsed(), best))
        say(f"start {i}: {obj:.4g} -> {o2:.4g}; best {best:.4g} at {elapsed():.0f} s")
    bound = None
    left = time_budget - elapsed()
    if left >= 2.0:  # every neighbourhood exhausted early: the solver on the full MILP
        res = backend.solve(encoding.model, SolveSettings(time_limit=left, relative_gap=final_gap,
                                                          threads=1, hint=best_x))
        bound = res.bound
        if res.has_solution and res.objective < best:
            best_x, best = res.x, float(res.objective)
        history.append((elapsed(), best))
        say(f"full MILP from the best: {best:.4g} (bound {bound}) at {elapsed():.0f} s")
    return CarPlan(best_x, best, first_time, first_objective, [o for _, o in starts], history, bound)
