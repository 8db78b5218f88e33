"""The staged first plan: :func:`staged_plan` does the tasks of a specification one at a
time, nearest first, each a small MILP, then stops at rest in the end region
(:func:`_rest_at_end`); with the planning problem it solves (:func:`_problem`)."""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from typing import Any, Callable

import numpy as np

from encoders.mtl import holds, parse
from encoders.regions import labels

log = logging.getLogger(__name__)

__all__ = ["staged_plan"]


def _problem(scenario: Any, **kw: Any) -> Any:
    from encoders.encoding.problem import PlanningProblem

    p = PlanningProblem(vehicle=scenario.vehicle, horizon=kw.pop("horizon", scenario.horizon),
                        initial_state=np.asarray(kw.pop("initial_state", scenario.initial_state), dtype=float),
                        spec=kw.pop("spec", scenario.spec), regions=scenario.regions, workspace=scenario.workspace,
                        cost_weights=scenario.cost_weights, loop=scenario.loop, **kw)
    p.validate()
    return p


def _extent(f: Any) -> float:
    """Seconds into the future the truth of ``f`` depends on (inf for unbounded operators)."""
    from encoders.mtl.syntax import Always, Eventually, Next, Release, Until, children

    own = 0.0
    if isinstance(f, (Eventually, Always, Until, Release)):
        own = f.interval.hi
    elif isinstance(f, Next):
        own = math.nan  # dt-dependent; not used by mission specs
    sub = max((_extent(c) for c in children(f)), default=0.0)
    return own + sub if not math.isnan(own) else math.inf


def staged_plan(scenario: Any, options: Any, backend: str, *, stage_time: float = 3.0,
                deadline: float | None = None, speed_fraction: float = 0.5,
                rest: Callable[[np.ndarray], np.ndarray | None] | None = None,
                max_horizon: int | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """A plan that does the tasks one at a time: states (N+1, n) and inputs (N, m), N chosen here.

    The specification's top-level conjuncts (negation normal form) are split into *tasks*
    (``F[a,b] phi`` with phi of bounded extent e, e.g. ``F G[0,d] T``), *end conditions*
    (``F`` of an unbounded phi, e.g. ``F G RALLY``) and the rest (``G !(O1 | ...)``,
    orderings). Stage j starts at sample s with the state reached so far (earlier samples are
    history, fixed data) and plans a window s..s+W for

        rest & (tasks done so far) & F[a, min(b, (s+W) dt - e)] phi_j,

    i.e. the nearest task not yet done (by the distance to its region at time s dt) must be
    done inside the window; W starts at the straight-line estimate (distance / (speed_fraction
    * top speed) + e, in steps, + 2) and grows by half until the stage is feasible. The stage's
    trajectory is kept up to the first sample c at which the task holds on the prefix, and the
    next stage starts at c + 1 (sample c stays history, so the next stage does not re-impose
    the margins on a sample the solver put on their edge). Stage j's margins (inset and
    clearance) are the options' plus (J - j) 1e-4 m, J the number of stages, so that each
    stage's fixed first sample lies strictly inside the next stage's, smaller, margins. A last
    stage plans ``rest & tasks & end conditions``, its window grown until feasible, and ends
    in the state ``rest(position)`` when that gives one (e.g. at rest in the end region); N is
    its end. None when a stage stays infeasible (its end beyond ``max_horizon``, default 4 x
    the scenario's horizon + 8) or the ``deadline`` (time.monotonic()) passes. The plan
    satisfies the specification with the options' margins (each stage's monitor-checked
    prefix does) -- the caller verifies it.
    """
    import shapely

    from encoders.solvers.backends import SolveSettings, get_backend
    from encoders.encoding.encoder import encode
    from encoders.mtl.nnf import to_nnf
    from encoders.mtl.syntax import And, Const, Eventually, Interval, atoms

    be = get_backend(backend)
    nnf = to_nnf(scenario.spec)
    conjuncts = list(nnf.args) if isinstance(nnf, And) else [nnf]
    tasks = [c for c in conjuncts if isinstance(c, Eventually) and math.isfinite(_extent(c.arg))]
    ends = [c for c in conjuncts if isinstance(c, Eventually) and not math.isfinite(_extent(c.arg))]
    rest_parts = [c for c in conjuncts if not isinstance(c, Eventually)]
    model, dt = scenario.vehicle, scenario.dt
    ix, iy = model.position_index
    n_stages = len(tasks) + 1
    limit = int(max_horizon) if max_horizon is not None else 4 * scenario.horizon + 8
    X = np.zeros((limit + 2, model.n_states))
    U = np.zeros((limit + 1, model.n_inputs))
    lo, hi = np.asarray(model.state_lower, float), np.asarray(model.state_upper, float)
    X[0] = np.clip(np.asarray(scenario.initial_state, dtype=float), lo, hi)
    speed = speed_fraction * _top_speed_of(model)

    def conj(parts: list) -> Any:
        return Const(True) if not parts else parts[0] if len(parts) == 1 else And(tuple(parts))

    def distance(f: Any, s: int) -> float:
        names = [n for n in atoms(f) if n in scenario.regions]
        p = shapely.Point(X[s, [ix, iy]])
        return min((scenario.regions[n].polygon_at(s * dt).distance(p) for n in names), default=0.0)

    def solve(parts: list, s: int, end: int, j: int, terminal: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray] | None:
        bump = (n_stages - j) * 1e-4
        opts = dataclasses.replace(options, inset=options.inset + bump, clearance=options.clearance + bump)
        x0 = np.clip(X[s], lo, hi)
        extra = {} if terminal is None else {"tail_positions": np.zeros((0, 2)), "terminal_state": terminal}
        try:
            enc = encode(_problem(scenario, horizon=end, initial_state=x0, spec=conj(parts), start=s,
                                  history=X[:s, [ix, iy]] if s else None, **extra), opts)
        except Exception:  # noqa: BLE001 - a stage that cannot be encoded is a failed stage
            log.debug("stage encoding failed", exc_info=True)
            return None
        if enc.infeasible_reasons:
            return None
        tl = stage_time if deadline is None else min(stage_time, deadline - time.monotonic())
        if tl <= 0.05:
            return None
        r = be.solve(enc.model, SolveSettings(time_limit=tl, relative_gap=0.2, threads=1, callbacks=False))
        if r.x is None:
            return None
        tr = enc.decode(r.x)
        return tr.states, tr.inputs

    s, done, todo = 0, [], list(tasks)
    j = 0
    while todo:
        todo.sort(key=lambda f: distance(f, s))
        progressed = False
        for task in todo:
            e = _extent(task.arg)
            w = int(math.ceil((distance(task, s) / speed + e) / dt)) + 2
            stage = None
            while stage is None and w <= limit - s:
                if deadline is not None and time.monotonic() >= deadline:
                    return None
                end = s + w
                last = end * dt - e
                if last >= task.interval.lo:
                    bounded = Eventually(task.arg, Interval(task.interval.lo, min(task.interval.hi, last)))
                    stage = solve(rest_parts + done + [bounded], s, end, j)
                if stage is None:
                    w = int(w * 1.5) + 1
            if stage is None:
                continue
            st, inp = stage
            full = np.vstack([X[:s, [ix, iy]], st[:, [ix, iy]]])
            c = next((c for c in range(s, s + len(st))
                      if holds(task, labels(scenario.regions, full[: c + 1], dt), dt)), None)
            if c is None:
                continue
            c1 = min(c + 1, s + len(st) - 1)
            X[s:c1 + 1] = st[: c1 - s + 1]
            U[s:c1] = inp[: c1 - s]
            s = c1
            done.append(task)
            todo.remove(task)
            j += 1
            progressed = True
            break
        if not progressed:
            return None
    # the last stage: every task done (history), the end conditions
    target = [n for f in ends for n in atoms(f) if n in scenario.regions]
    p = shapely.Point(X[s, [ix, iy]])
    dist = min((scenario.regions[n].polygon.distance(p) for n in target), default=0.0)
    w = int(math.ceil(dist / speed / dt)) + 3
    terminal = rest(X[s, [ix, iy]]) if rest is not None else None
    while w <= limit - s:
        if deadline is not None and time.monotonic() >= deadline:
            return None
        final = solve(rest_parts + done + ends, s, s + w, n_stages, terminal)
        if final is not None:
            st, inp = final
            X[s:s + w + 1], U[s:s + w] = st, inp
            return X[:s + w + 1].copy(), U[:s + w].copy()
        w = int(w * 1.5) + 1
    return None


def _top_speed_of(model: Any) -> float:
    """Largest speed along one axis the model allows (m/s); 1 when unbounded."""
    names = list(model.state_names)
    speeds = [min(abs(model.state_lower[names.index(v)]), abs(model.state_upper[names.index(v)]))
              for v in ("vx", "vy") if v in names]
    if not speeds and "speed" in model.input_names:
        speeds.append(abs(model.input_upper[list(model.input_names).index("speed")]))
    v = min(speeds) if speeds else math.inf
    return v if math.isfinite(v) and v > 0 else 1.0


def _rest_at_end(scenario: Any, end_region: str | None, altitude: float
                 ) -> Callable[[np.ndarray], np.ndarray | None]:
    """``rest(position)``: the state at rest (velocities, tilts, rates 0) at the centroid of the
    static end region nearest ``position``, at ``altitude`` (z); None for a model without
    velocity states (the car stops by itself) or without an end region."""
    from encoders.mtl import atoms
    from shapely.geometry import Point

    model = scenario.vehicle
    names = list(model.state_names)
    regions = []
    if end_region and "vx" in names and "vy" in names:
        try:
            regions = [scenario.regions[n] for n in sorted(atoms(parse(end_region)))
                       if n in scenario.regions and not scenario.regions[n].is_moving]
        except Exception:  # noqa: BLE001 - no stop then
            regions = []
    ix, iy = model.position_index
    lo, hi = np.asarray(model.state_lower, float), np.asarray(model.state_upper, float)

    def rest(position: np.ndarray) -> np.ndarray | None:
        if not regions:
            return None
        p = Point(float(position[0]), float(position[1]))
        r = min(regions, key=lambda r: r.polygon.distance(p))
        c = r.polygon.centroid
        x = np.zeros(len(names))
        x[ix], x[iy] = c.x, c.y
        if "z" in names:
            x[names.index("z")] = altitude
        return np.clip(x, lo, hi)

    return rest
