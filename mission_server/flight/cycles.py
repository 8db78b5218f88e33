"""Pieces of the resurvey loop that need no MAVLink: cycle records, clearances, rest-of-cycle
specifications, traffic in a scenario, progress for a resume.

The mission manager (:mod:`mission_server.flight.resurvey_loop`) flies the cycles; this module
holds what it computes about them, as plain functions that tests can call directly.

Clearance
---------
The clearance of a flown trajectory to a region is measured as
:mod:`mission_server.planning.verification` checks plans, on the samples *and* between them:

* at a sample p(t): ``-signed_distance`` (metres; > 0 outside the region, < 0 inside);
* between consecutive samples (t0, p0), (t1, p1): in the frame of a region translating with
  velocity v the vehicle moves along the straight segment q0 = p0 - v t0 -> q1 = p1 - v t1
  (relative motion of two constant velocities); its distance to the t = 0 polygon is the
  clearance of the segment (``shapely.distance``). A segment that crosses the polygon gets
  the most negative clearance of 16 points along it.

For an aircraft of the traffic picture (a protection cylinder of radius r around its
constant-velocity prediction c(t), half height h) the clearance at a sample is
``|p(t) - c(t)| - r`` (horizontal) when the vehicle's altitude lies in the aircraft's
vertical band ``|z - c_up(t)| <= h``, else the aircraft does not count at that sample.
Between samples the relative position d(t) = p(t) - c(t) is linear in t, so the smallest
distance on the segment is the distance of the segment d0 -> d1 to the origin,
``|d0 + u (d1 - d0)|`` with ``u = clip(-d0 . (d1 - d0) / |d1 - d0|^2, 0, 1)``.

Rest of a cycle
---------------
:func:`rest_spec` drops from the top-level conjuncts of a mission specification those a
part of the cycle already flown has settled: the task formula ``F G[0,d] Ti`` (or ``F Ti``)
of each task done, and the ordering clauses ``!Tj U Ti`` whose right side is a task done
(Ti was entered before Tj, or the history violated the order already). Everything else
stays (``G !(O1 | ...)``, ``F G HOME``, a template's other clauses), so the rest plan still
avoids the obstacles and ends in the end region.

Traffic in a scenario
---------------------
:func:`with_avoided` adds regions (the traffic picture's moving obstacles) to a scenario
and the conjunct ``G[a,inf] !(ADSB1 | ADSB2 ...)`` to its specification: avoided from
plan time a on (a replan at sample k avoids the aircraft from sample k on: before k the
samples are history, and a prediction extrapolated backwards means nothing).
:func:`shift_moving` moves the time origin of a scenario's moving regions by s seconds
(polygon translated by v s), so that a plan starting later sees them where they will be.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely
from shapely import affinity

from encoders.mtl import parse
from encoders.mtl.syntax import And, Atom, Eventually, Formula, Until, format_number
from encoders.regions import Region

__all__ = [
    "CycleRecord",
    "ResurveyError",
    "parse_resurvey",
    "cycles_text",
    "region_clearance",
    "traffic_clearance",
    "rest_spec",
    "with_avoided",
    "shift_moving",
    "braking_states",
    "first_conflict",
    "PROGRESS_VERSION",
    "make_progress",
    "check_progress",
]

PROGRESS_VERSION = 1


class ResurveyError(ValueError):
    """A resurvey setting or a progress record the manager cannot use (the message says why)."""


# ----------------------------------------------------------------------------- the setting


def parse_resurvey(value: Any, where: str = "mission_manager.resurvey") -> int | None:
    """The number of cycles to fly: None = a single mission (no resurvey: ``None``,
    ``False``, 0), -1 = until stopped or cleared (``True``), else the positive integer given.
    Raises :class:`ResurveyError` naming ``where`` for anything else."""
    if value is None or value is False:
        return None
    if value is True:
        return -1
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        if int(value) == 0:
            return None
        if int(value) > 0:
            return int(value)
    raise ResurveyError(f"{where} must be a positive number of cycles, or true (until stopped or cleared), "
                        f"or false; got {value!r}")


def cycles_text(n: int, total: int | None) -> str:
    """``2/3`` or ``2`` (until stopped)."""
    return f"{n}/{total}" if total is not None and total > 0 else f"{n}"


# ----------------------------------------------------------------------------- records


@dataclass
class CycleRecord:
    """What one cycle of the resurvey loop (or the single mission) did.

    ``cycle`` (1-based) of ``cycles`` (None: until stopped); ``wall_start`` / ``wall_end``:
    UTC seconds since the epoch; ``duration`` vehicle seconds flown; ``plan_cost``,
    ``plan_steps``, ``dt``: the cycle's first plan; ``replans`` / ``accepted`` / ``late``:
    receding-horizon replans; ``traffic_replans`` (plans spliced in around traffic),
    ``holds`` (times the vehicle stopped for traffic), ``traffic_seen`` (ICAO addresses in
    the picture during the cycle); ``min_clearance`` (m, to any obstacle: static, moving,
    traffic; inf without obstacles) and the name of that obstacle, ``traffic_clearance``
    (m, to the protection volumes; None without traffic); ``satisfied`` / ``robustness``:
    the monitor on the flown samples (true regions, the mission's specification without the
    traffic); ``tasks_done``: task -> (item seq, cycle seconds); ``outcome``: complete /
    aborted; ``resumed``: the cycle was continued after a restart of the server (then
    ``tasks_before_restart`` lists what was done before it, and the verdict is that of the
    rest of the cycle); ``plan_key``: CRC32 of the mission, fence and rally plans flown;
    ``link_losses``: vehicle link outages that cut the cycle (then the rest of it was planned
    again from where the vehicle held, ``tasks_before_outage`` were done before the last one,
    the verdict is that of the rest, and ``outage`` wall seconds passed from the cut to the
    new plan).
    """

    cycle: int
    cycles: int | None
    wall_start: float
    wall_end: float = 0.0
    duration: float = 0.0
    plan_cost: float | None = None
    plan_steps: int = 0
    dt: float = 0.0
    replans: int = 0
    accepted: int = 0
    late: int = 0
    traffic_replans: int = 0
    holds: int = 0
    traffic_seen: list[str] = field(default_factory=list)
    min_clearance: float = math.inf
    min_clearance_to: str | None = None
    traffic_clearance: float | None = None
    satisfied: bool | None = None
    robustness: float | None = None
    tasks_done: dict[str, tuple[int, float]] = field(default_factory=dict)
    outcome: str = "flying"
    message: str = ""
    resumed: bool = False
    tasks_before_restart: list[str] = field(default_factory=list)
    plan_key: tuple[int, ...] = ()
    link_losses: int = 0
    outage: float = 0.0
    tasks_before_outage: list[str] = field(default_factory=list)

    def summary(self) -> str:
        """``cycle 2/3 complete: spec satisfied (margin 0.31 m), min clearance 1.2 m``."""
        head = f"cycle {cycles_text(self.cycle, self.cycles)}"
        if self.outcome != "complete":
            return f"{head} {self.outcome}: {self.message}"
        if self.satisfied:
            verdict = f"spec satisfied (margin {self.robustness:.2f} m)"
        else:
            verdict = f"spec VIOLATED (by {-(self.robustness or 0.0):.2f} m)"
        clear = (f"min clearance {self.min_clearance:.2f} m" if math.isfinite(self.min_clearance)
                 else "no obstacles")
        return f"{head} complete: {verdict}, {clear}"

    def to_json(self) -> dict[str, Any]:
        def num(x: float | None) -> float | None:
            return None if x is None or not math.isfinite(x) else float(x)

        return {
            "cycle": self.cycle,
            "cycles": self.cycles,
            "wall_start": self.wall_start,
            "wall_end": self.wall_end,
            "start_utc": _utc(self.wall_start),
            "end_utc": _utc(self.wall_end) if self.wall_end else None,
            "duration_s": self.duration,
            "plan_cost": num(self.plan_cost),
            "plan_steps": self.plan_steps,
            "dt": self.dt,
            "replans": self.replans,
            "replans_accepted": self.accepted,
            "replans_late": self.late,
            "traffic_replans": self.traffic_replans,
            "traffic_holds": self.holds,
            "traffic_seen": list(self.traffic_seen),
            "min_clearance_m": num(self.min_clearance),
            "min_clearance_to": self.min_clearance_to,
            "traffic_clearance_m": num(self.traffic_clearance),
            "satisfied": self.satisfied,
            "robustness_m": num(self.robustness),
            "tasks_done": {k: {"seq": int(v[0]), "t": float(v[1])} for k, v in self.tasks_done.items()},
            "outcome": self.outcome,
            "message": self.message,
            "resumed": self.resumed,
            "tasks_before_restart": list(self.tasks_before_restart),
            "plan_key": [int(c) for c in self.plan_key],
            "link_losses": self.link_losses,
            "outage_s": num(self.outage),
            "tasks_before_outage": list(self.tasks_before_outage),
        }


def _utc(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int((t % 1) * 1000):03d}Z"


# ----------------------------------------------------------------------------- clearance


def region_clearance(regions: Mapping[str, Region], names: Iterable[str], positions: np.ndarray,
                     times: np.ndarray) -> tuple[float, str | None]:
    """Smallest clearance (m) of the trajectory (positions (n, 2) at ``times`` (n,), seconds
    in the regions' time) to the regions ``names``, on the samples and between them (module
    docstring), and the region where it occurs; (inf, None) without regions or samples."""
    P = np.asarray(positions, dtype=float).reshape(-1, 2)
    T = np.asarray(times, dtype=float).reshape(-1)
    if P.shape[0] != T.shape[0]:
        raise ValueError(f"positions ({P.shape[0]}) and times ({T.shape[0]}) differ in length")
    best, where = math.inf, None
    if P.shape[0] == 0:
        return best, where
    for name in names:
        r = regions[name]
        d = -r.signed_distance(P, T)
        c = float(np.min(d))
        if P.shape[0] > 1:
            v = r.velocity
            Q = P - T[:, None] * v[None, :]
            lines = shapely.linestrings(np.stack([Q[:-1], Q[1:]], axis=1))
            seg = shapely.distance(r.polygon, lines)
            c = min(c, float(np.min(seg)))
            crossing = np.flatnonzero(seg <= 0.0)
            u = np.linspace(0.0, 1.0, 33)
            for i in crossing:  # how deep: 33 points along each part of the segment inside
                inside = shapely.intersection(lines[i], r.polygon)
                for part in getattr(inside, "geoms", [inside]):
                    if part.is_empty or part.length <= 0:
                        continue
                    pts = np.array([part.interpolate(f, normalized=True).coords[0] for f in u])
                    c = min(c, float(np.min(-r.signed_distance(pts, 0.0))))
        if c < best:
            best, where = c, name
    return best, where


def traffic_clearance(intruders: Sequence[Any], radius: float, height: float | Sequence[float],
                      positions: np.ndarray, times: np.ndarray, altitudes: np.ndarray | float) -> tuple[float, Any]:
    """Smallest horizontal clearance (m) of the trajectory to the protection cylinders of
    ``intruders`` (objects with ``predict(t) -> (n, 3)`` ENU and ``icao``; an unknown altitude,
    NaN, counts at every height), on the samples and between them (module docstring);
    ``height``: the half height, one for all or one per intruder; ``times`` in the intruders'
    clock, ``altitudes`` the vehicle's height (m up in the frame) per sample. Returns
    (clearance, icao) or (inf, None)."""
    P = np.asarray(positions, dtype=float).reshape(-1, 2)
    T = np.asarray(times, dtype=float).reshape(-1)
    Z = np.broadcast_to(np.asarray(altitudes, dtype=float), T.shape)
    heights = np.broadcast_to(np.asarray(height, dtype=float), (len(intruders),))
    best, who = math.inf, None
    if P.shape[0] == 0:
        return best, who
    for ac, h in zip(intruders, heights):
        C = np.asarray(ac.predict(T), dtype=float).reshape(-1, 3)
        # an aircraft of unknown altitude (no valid altitude in its reports: NaN) counts at every height
        band = np.ones(T.shape, bool) if not np.isfinite(C[0, 2]) else np.abs(Z - C[:, 2]) <= h
        if not np.any(band):
            continue
        D = P - C[:, :2]
        dist = np.hypot(D[:, 0], D[:, 1])
        c = float(np.min(dist[band]))
        if P.shape[0] > 1:
            seg_band = band[:-1] | band[1:]
            d0, d1 = D[:-1][seg_band], D[1:][seg_band]
            e = d1 - d0
            ee = np.einsum("ij,ij->i", e, e)
            u = np.where(ee > 0, np.clip(-np.einsum("ij,ij->i", d0, e) / np.where(ee > 0, ee, 1.0), 0.0, 1.0), 0.0)
            closest = d0 + u[:, None] * e
            if closest.size:
                c = min(c, float(np.min(np.hypot(closest[:, 0], closest[:, 1]))))
        c -= float(radius)
        if c < best:
            best, who = c, getattr(ac, "icao", None)
    return best, who


def first_conflict(positions: np.ndarray, regions: Mapping[str, Region], dt: float, from_step: int,
                   margin: float = 0.0) -> tuple[int, str] | None:
    """First sample s >= from_step (of positions (N+1, 2) at s dt) at which the trajectory comes
    closer than ``margin`` to one of ``regions`` (at the sample, or on the segment from s - 1
    to s), with that region's name; None when it keeps clear."""
    P = np.asarray(positions, dtype=float).reshape(-1, 2)
    n = P.shape[0]
    if from_step >= n or not regions:
        return None
    best: tuple[int, str] | None = None
    lo = max(from_step - 1, 0)
    s = np.arange(lo, n)
    T = s * float(dt)
    for name, r in regions.items():
        d = -r.signed_distance(P[s], T)
        bad = d < margin
        Q = P[s] - T[:, None] * r.velocity[None, :]
        if len(s) > 1:
            lines = shapely.linestrings(np.stack([Q[:-1], Q[1:]], axis=1))
            seg_bad = shapely.distance(r.polygon, lines) < margin
            bad[1:] |= seg_bad
        if s[0] < from_step:
            bad[0] = False  # the sample before from_step is only a segment start
        idx = np.flatnonzero(bad)
        if idx.size:
            k = int(s[idx[0]])
            if best is None or k < best[0]:
                best = (k, name)
    return best


# ----------------------------------------------------------------------------- specifications


def _conjuncts(f: Formula) -> list[Formula]:
    return list(f.args) if isinstance(f, And) else [f]


def rest_spec(spec: Formula, done: Mapping[str, float] | Iterable[str], dwell: Mapping[str, float]) -> Formula:
    """The specification of the rest of a cycle once the tasks ``done`` are done (module
    docstring); ``dwell``: task -> dwell seconds (``MissionScenario.task_dwell``)."""
    done_set = set(done)
    drop = set()
    for name in done_set:
        d = float(dwell.get(name, 0.0))
        drop.add(parse(f"F G[0,{format_number(d)}] {name}" if d > 0 else f"F {name}"))
    kept = []
    for c in _conjuncts(spec):
        if c in drop:
            continue
        if isinstance(c, Until) and isinstance(c.right, Atom) and c.right.name in done_set:
            continue
        if isinstance(c, Eventually) and isinstance(c.arg, Atom) and c.arg.name in done_set:
            continue
        kept.append(c)
    if not kept:
        return parse("true")
    return kept[0] if len(kept) == 1 else And(tuple(kept))


def with_avoided(scenario: Any, regions: Mapping[str, Region], from_time: float = 0.0,
                 spec: Formula | None = None) -> Any:
    """``scenario`` (a frozen Scenario dataclass) with ``regions`` added and avoided from plan
    time ``from_time`` on (module docstring); ``spec`` replaces the scenario's own first."""
    base = spec if spec is not None else scenario.spec
    if not regions:
        if spec is None:
            return scenario
        return dataclasses.replace(scenario, spec=base, spec_text=str(base))
    names = sorted(regions)
    clash = [n for n in names if n in scenario.regions]
    if clash:
        raise ValueError(f"region name(s) {', '.join(clash)} already used by the scenario")
    body = names[0] if len(names) == 1 else "(" + " | ".join(names) + ")"
    itv = "" if from_time <= 0 else f"[{format_number(from_time)},inf]"
    avoid = parse(f"G{itv} !{body}")
    combined = And(tuple(_conjuncts(base) + [avoid]))
    allr = dict(scenario.regions)
    allr.update(regions)
    return dataclasses.replace(scenario, regions=allr, spec=combined, spec_text=str(combined))


def shift_moving(scenario: Any, seconds: float) -> Any:
    """``scenario`` with the time origin of its moving regions moved ``seconds`` later (each
    moving polygon translated by its velocity times ``seconds``); static ones unchanged."""
    if seconds == 0:
        return scenario
    regions = {}
    changed = False
    for name, r in scenario.regions.items():
        if r.is_moving:
            dx, dy = (r.velocity * float(seconds)).tolist()
            regions[name] = Region(name, affinity.translate(r.polygon, xoff=dx, yoff=dy), r.velocity)
            changed = True
        else:
            regions[name] = r
    return dataclasses.replace(scenario, regions=regions) if changed else scenario


# ----------------------------------------------------------------------------- holding


def braking_states(model: Any, state: np.ndarray, dt: float, deceleration: float = 1.0
                   ) -> tuple[np.ndarray, np.ndarray]:
    """States (n + 1, n_states) that bring the vehicle from ``state`` to rest along a straight
    line at constant ``deceleration`` (m/s^2), one per dt (the last at rest, tilts and rates
    0), and zero inputs (n, n_inputs); n >= 1. For a model without velocity states (the car)
    one step to the same position. Used as the reference while holding for traffic."""
    x = np.asarray(state, dtype=float)
    names = list(model.state_names)
    ix, iy = model.position_index
    has_v = "vx" in names and "vy" in names
    v = np.array([x[names.index("vx")], x[names.index("vy")]]) if has_v else np.zeros(2)
    speed = float(np.hypot(*v))
    n = max(1, int(math.ceil(speed / max(deceleration, 1e-3) / dt)))
    T = n * dt
    out = np.zeros((n + 1, len(names)))
    for j in range(n + 1):
        tau = j * dt
        row = np.zeros(len(names))
        p = x[[ix, iy]] + v * (tau - tau * tau / (2 * T))
        row[ix], row[iy] = p
        if has_v:
            row[names.index("vx")], row[names.index("vy")] = v * (1 - tau / T)
        if "z" in names:
            row[names.index("z")] = x[names.index("z")]
        if not has_v:  # keep the heading of the car
            row = x.copy()
        out[j] = row
    lo, hi = np.asarray(model.state_lower, float), np.asarray(model.state_upper, float)
    return np.clip(out, lo, hi), np.zeros((n, model.n_inputs))


# ----------------------------------------------------------------------------- progress


def make_progress(*, phase: str, cycle: int, cycles: int | None, plan_key: Sequence[int],
                  home: Sequence[float], tasks_done: Mapping[str, tuple[int, float]],
                  cycle_wall_start: float, vehicle_epoch: float | None, altitude: float,
                  task_wall: Mapping[str, float] | None = None) -> dict[str, Any]:
    """The manager's in-flight state as JSON-ready data (see :func:`check_progress`)."""
    if phase not in ("cycle", "between"):
        raise ValueError(f"phase must be 'cycle' or 'between', got {phase!r}")
    task_wall = task_wall or {}
    return {
        "version": PROGRESS_VERSION,
        "phase": phase,
        "cycle": int(cycle),
        "cycles": None if cycles is None or cycles < 0 else int(cycles),
        "until_stopped": cycles is not None and cycles < 0,
        "plan_key": [int(c) for c in plan_key],
        "home": [float(h) for h in home],
        "tasks_done": {k: {"seq": int(v[0]), "t": float(v[1]), "wall": task_wall.get(k)}
                       for k, v in tasks_done.items()},
        "cycle_wall_start": float(cycle_wall_start),
        "vehicle_epoch": None if vehicle_epoch is None else float(vehicle_epoch),
        "altitude": float(altitude),
        "saved_wall": time.time(),
    }


def check_progress(data: Any, where: str = "progress") -> dict[str, Any]:
    """Validate progress loaded from the state store; returns it with ``cycles`` as the
    manager's count (None: single mission, -1: until stopped). Raises ResurveyError naming
    the key that is wrong."""
    if not isinstance(data, Mapping):
        raise ResurveyError(f"{where}: expected a mapping, got {type(data).__name__}")
    if data.get("version") != PROGRESS_VERSION:
        raise ResurveyError(f"{where}: unknown version {data.get('version')!r} (this manager reads "
                            f"{PROGRESS_VERSION})")
    out = dict(data)
    if out.get("phase") not in ("cycle", "between"):
        raise ResurveyError(f"{where}.phase: expected 'cycle' or 'between', got {out.get('phase')!r}")
    c = out.get("cycle")
    if isinstance(c, bool) or not isinstance(c, int) or c < 1:
        raise ResurveyError(f"{where}.cycle: expected a cycle number >= 1, got {c!r}")
    if out.get("until_stopped"):
        out["cycles"] = -1
    elif out.get("cycles") is not None and (isinstance(out["cycles"], bool) or not isinstance(out["cycles"], int)
                                            or out["cycles"] < 1):
        raise ResurveyError(f"{where}.cycles: expected a positive number or null, got {out['cycles']!r}")
    key = out.get("plan_key")
    if not isinstance(key, list) or len(key) != 3 or not all(isinstance(k, int) for k in key):
        raise ResurveyError(f"{where}.plan_key: expected three plan CRCs, got {key!r}")
    home = out.get("home")
    if not isinstance(home, list) or len(home) != 3 or not all(isinstance(h, (int, float)) for h in home):
        raise ResurveyError(f"{where}.home: expected [lat, lon, alt], got {home!r}")
    tasks = out.get("tasks_done")
    if not isinstance(tasks, Mapping):
        raise ResurveyError(f"{where}.tasks_done: expected a mapping task -> {{seq, t}}, got {tasks!r}")
    done: dict[str, tuple[int, float]] = {}
    for name, v in tasks.items():
        if not isinstance(v, Mapping) or not isinstance(v.get("seq"), int) \
                or not isinstance(v.get("t"), (int, float)):
            raise ResurveyError(f"{where}.tasks_done.{name}: expected {{seq, t}}, got {v!r}")
        done[str(name)] = (int(v["seq"]), float(v["t"]))
    out["tasks_done"] = done
    return out
