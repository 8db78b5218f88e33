"""A first plan of the exact unicycle in milliseconds: drive the task route, turning on the spot.

The arc lattice's MILP (:mod:`encoders.encoding.arc_lattice`) gives good unicycle plans but
open solvers often find none in the seconds a flight allows (the mission manager's staged
stages on the lattice: none within 3 s each on workspace 1). A unicycle can also turn on the
spot (u1 = 0), which gives a plan by construction:

1. the route of the tasks (:func:`encoders.heuristics.task_route.route_of`): their order and
   the shortest polylines start -> task targets -> end point around the static avoided
   regions grown by the clearance, inside the workspace shrunk by it;
2. along each polyline, at every corner the vehicle stops and turns to the next segment's
   heading, n = ceil(|dtheta| / (w dt)) steps of u2 = dtheta / (n dt), then drives the
   segment straight, n = ceil(L / (s dt)) steps of u1 = L / (n dt) (s the top speed);
3. at a task's target it stays for the dwell (u = 0), turning to the next leg meanwhile;
4. a moving avoided region: a segment is started only when each of its steps, and the wait
   before it, is clear of the region as the lattice's rows ask (both ends of the step beyond
   one face of each convex piece by the clearance, the face at the later of its two offsets
   over the step), waiting one more step at a time, at most MAX_WAIT steps.

Every step is an exact unicycle step (a straight chord or a turn on the spot), so the states
are those of the exact model, and the straight chords lie on the route's polylines, clear of
the static regions by the clearance. The cost is that of the route's length and turns,
sum_t w1 |u1| + w2 |u2| = (w1 L + w2 sum |dtheta|) / dt, what any plan along the same
polyline pays; only its time is longer than an arc plan's. The timing is not optimised, so a
deadline, an order by ``U`` not given by the route, or a moving region the waits do not clear
can still fail: the caller checks the plan against the specification with its own monitor.
"""

from __future__ import annotations

import math

import numpy as np

from encoders.encoding.problem import EncoderOptions, PlanningProblem
from encoders.heuristics.staged import formula_reach, split_tasks
from encoders.heuristics.task_route import avoided_regions, nearest_target, route_of
from encoders.mtl import atoms
from encoders.regions import Region
from vehicles.unicycle import arc_step

__all__ = ["stop_turn_go_plan"]

#: metres added to the route's clearance (the polylines pass the grown corners within 1e-3 m)
ROUTE_EXTRA = 0.02
#: steps of waiting at most before one segment, for a moving region to pass
MAX_WAIT = 60
#: steps at rest in the end region after arriving there
END_REST = 2


def stop_turn_go_plan(problem: PlanningProblem, options: EncoderOptions, *, max_steps: int | None = None,
                      route_time: float | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """States (N+1, 3) and inputs (N, 2) of the route driven with turns on the spot (module
    docstring), N chosen here (at most ``max_steps``, default 4 x the problem's horizon), or
    None when there is no route. With an end region the plan stays at rest there END_REST
    steps more (within ``max_steps``). ``route_time``: seconds of the routing solver (default
    0.2 + 0.02 per task, at most 2, as the staged plan's). The plan is not checked against the
    specification."""
    v = problem.vehicle
    dt = float(problem.dt)
    speed = float(v.input_upper[0])
    turn = float(v.input_upper[1])
    if not (speed > 0 and turn > 0 and math.isfinite(speed) and math.isfinite(turn)):
        return None
    eventually, _ = split_tasks(problem.spec)
    tasks = [c for c in eventually if math.isfinite(formula_reach(c.arg, dt))]
    ends = [c for c in eventually if not math.isfinite(formula_reach(c.arg, dt))]
    regions = problem.regions
    x0 = np.asarray(problem.initial_state, dtype=float)
    end_names = [n for f in ends for n in sorted(atoms(f)) if n in regions and not regions[n].is_moving]
    end_point = nearest_target(regions, end_names, x0[:2], options.inset)
    clearance = options.clearance + ROUTE_EXTRA
    if route_time is None:
        route_time = min(0.2 + 0.02 * len(tasks), 2.0)
    route = route_of(regions, problem.workspace, problem.spec, tasks, x0[:2], end_point, clearance=clearance,
                     speed=speed, inset=options.inset, time_limit=route_time,
                     dwell=[formula_reach(t.arg, dt) for t in tasks])
    if route is None:
        return None
    moving = [regions[n] for n in sorted(avoided_regions(problem.spec)) if n in regions and regions[n].is_moving]
    limit = int(max_steps) if max_steps is not None else 4 * problem.horizon + 8
    drive = _Drive(x0, dt, speed, turn, moving, options.clearance)
    for i, leg in enumerate(route.legs):
        for a, b in zip(leg[:-1], leg[1:], strict=False):
            if not drive.segment(np.asarray(a, float), np.asarray(b, float)):
                return None
            if drive.steps > limit:
                return None
        if i < len(route.order):  # at a task's target: the dwell, turning to the next leg meanwhile
            dwell = int(round(formula_reach(tasks[route.order[i]].arg, dt) / dt))
            nxt = route.legs[i + 1] if i + 1 < len(route.legs) else None
            drive.dwell(dwell, None if nxt is None or len(nxt) < 2 else np.asarray(nxt[1], float))
    if drive.steps > limit:
        return None
    if end_point is not None:  # at rest in the end region a little longer: a vehicle that lags
        for _ in range(min(END_REST, limit - drive.steps)):  # its reference still ends inside it
            drive.rest()
    return drive.result()


class _Drive:
    """The growing plan of :func:`stop_turn_go_plan`."""

    def __init__(self, x0: np.ndarray, dt: float, speed: float, turn: float, moving: list[Region],
                 clearance: float) -> None:
        self.X = [np.asarray(x0, dtype=float).copy()]
        self.U: list[np.ndarray] = []
        self.dt, self.speed, self.turn = dt, speed, turn
        self.moving, self.clearance = moving, clearance

    @property
    def steps(self) -> int:
        return len(self.U)

    def _step(self, u1: float, u2: float) -> None:
        """One exact step (here a straight drive or a turn on the spot)."""
        self.X.append(arc_step(self.X[-1], (u1, u2), self.dt))
        self.U.append(np.array([u1, u2]))

    def _turn_to(self, heading: float) -> None:
        d = (heading - self.X[-1][2] + math.pi) % (2.0 * math.pi) - math.pi
        if abs(d) < 1e-12:
            return
        n = max(1, math.ceil(abs(d) / (self.turn * self.dt) - 1e-9))
        for _ in range(n):
            self._step(0.0, d / (n * self.dt))

    def _clear(self, a: np.ndarray, b: np.ndarray, t0: int, n: int) -> bool:
        """The drive a -> b over steps t0 .. t0 + n clear of the moving regions, by the rule of
        the lattice's rows (:func:`encoders.encoding.arc_lattice.add_arc_clearance`): per step
        and convex piece, both ends of the step's chord beyond one face by the clearance, the
        face taken at the later of its two offsets over the step."""
        if not self.moving:
            return True
        f = np.arange(n + 1) / n
        pts = a[None, :] + f[:, None] * (b - a)[None, :]
        t = (t0 + np.arange(n + 1)) * self.dt
        for r in self.moving:
            for piece in r.pieces:
                H, k = piece.H, piece.k
                off = k[None, :] + (t[:, None] * r.velocity[None, :]) @ H.T  # (n + 1, faces)
                kk = np.maximum(off[:-1], off[1:]) + self.clearance
                hp = pts @ H.T
                beyond = np.minimum(hp[:-1], hp[1:]) >= kk
                if not np.all(np.any(beyond, axis=1)):
                    return False
        return True

    def segment(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Turn to a -> b and drive it (waiting for the moving regions); False when they never clear."""
        L = float(np.linalg.norm(b - a))
        if L < 1e-9:
            return True
        self._turn_to(math.atan2(b[1] - a[1], b[0] - a[0]))
        n = max(1, math.ceil(L / (self.speed * self.dt) - 1e-9))
        for _ in range(MAX_WAIT + 1):
            if self._clear(a, b, self.steps, n):
                break
            if not self._clear(a, a, self.steps, 1):  # waiting here is not safe either
                return False
            self._step(0.0, 0.0)
        else:
            return False
        u1 = L / (n * self.dt)
        for _ in range(n):
            self._step(u1, 0.0)
        self.X[-1][:2] = b  # (the sum of the chords, exactly the corner)
        return True

    def dwell(self, steps: int, toward: np.ndarray | None) -> None:
        """Stay ``steps`` steps, turning toward ``toward`` (the next corner) meanwhile."""
        start = self.steps
        if toward is not None and np.linalg.norm(toward - self.X[-1][:2]) > 1e-9:
            p = self.X[-1]
            self._turn_to(math.atan2(toward[1] - p[1], toward[0] - p[0]))
        while self.steps - start < steps:
            self._step(0.0, 0.0)

    def rest(self) -> None:
        """One step at rest."""
        self._step(0.0, 0.0)

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self.X), np.array(self.U).reshape(-1, 2)
