"""A sampled plan -> a continuous reference -> a SET_POSITION_TARGET_LOCAL_NED stream.

The reference
-------------
A plan gives positions p_k and velocities v_k (ENU: x east, y north, z up) at the sample
times t_k = t0 + k dt, k = 0..N. :class:`PlanReference` turns them into a reference defined
at every time t by the cubic Hermite interpolant of each segment [t_k, t_k+1] (h = dt,
s = (t - t_k) / h):

    p(t) = h00(s) p_k + h h10(s) v_k + h01(s) p_k+1 + h h11(s) v_k+1,
    v(t) = (h00'(s) p_k + h h10'(s) v_k + h01'(s) p_k+1 + h h11'(s) v_k+1) / h,

    h00 = 2s^3 - 3s^2 + 1,  h10 = s^3 - 2s^2 + s,  h01 = -2s^3 + 3s^2,  h11 = s^3 - s^2,

so position and velocity are continuous and match the plan at every sample; a plan of the
double integrator (piecewise-quadratic positions under zero-order hold) is reproduced
exactly. The acceleration is the second derivative a(t) = (h00'' p_k + h h10'' v_k +
h01'' p_k+1 + h h11'' v_k+1) / h^2 (for the double integrator: its input). Before t0 the
reference is the first sample, after the last one the last position with zero velocity and
acceleration (hold).

Where the velocities come from (:func:`plan_motion`): the model's ``vx``/``vy``/``vz`` states
when it has them (quadrotor, double integrator); otherwise (car: x, y, heading; inputs speed,
turn rate) the positions are interpolated linearly and the velocity is the chord velocity
(p_k+1 - p_k) / dt of the segment (``hermite = False``). The height is the model's ``z``
state when it has one, else the given altitude (0 for ground vehicles, whose height the
autopilot ignores).

The stream
----------
MAVLink's MAV_FRAME_LOCAL_NED is x north, y east, z down: (n, e, d) = (y, x, -z), the same
map for velocities and accelerations. :func:`setpoint_message` builds
SET_POSITION_TARGET_LOCAL_NED with ``type_mask`` :data:`TYPE_MASK_POSITION_VELOCITY` (3520:
acceleration, yaw and yaw rate ignored), :data:`TYPE_MASK_POSITION` (3576) or
:data:`TYPE_MASK_POSITION_VELOCITY_ACCELERATION` (3072: the acceleration as feed-forward).
Why the feed-forward matters: a position controller v_cmd = v_ref + kp (p_ref - p),
a_cmd = kv (v_cmd - v) (PX4's and the stub's structure) tracking a reference that accelerates
at a lags behind it by e = a / (kp kv) in steady state (PX4 defaults kp = 0.95, kv = 1.8 and
the stub's kp = 1, kv = 2.5: 0.4 m per m/s^2); with a_ff = a the lag is only that of the
attitude loop. :class:`SetpointStreamer` sends one
message every 1 / rate wall seconds from a thread, asking a callable for the setpoint of
"now" each time; PX4 needs more than 2 Hz and a stream for about 1 s before the switch to
offboard, and the stub vehicle's failsafe under ``--speedup X`` needs more than X messages
per wall second (its 1 s timeout is simulated time).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mission_server.mavlink.links import mavlink
from vehicles.unicycle import arc_inputs, arc_step

__all__ = [
    "TYPE_MASK_POSITION_VELOCITY",
    "TYPE_MASK_POSITION",
    "TYPE_MASK_POSITION_VELOCITY_ACCELERATION",
    "TYPE_MASKS",
    "MAV_FRAME_LOCAL_NED",
    "Setpoint",
    "PlanReference",
    "ArcReference",
    "plan_motion",
    "setpoint_message",
    "SetpointStreamer",
]

_YAW_IGNORED = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
_ACCELERATION_IGNORED = (mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
                         | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE)
_VELOCITY_IGNORED = (mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
                     | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
#: position and velocity: acceleration (64 | 128 | 256), yaw (1024) and yaw rate (2048) ignored (3520)
TYPE_MASK_POSITION_VELOCITY = _ACCELERATION_IGNORED | _YAW_IGNORED
#: position only: the velocity (8 | 16 | 32) ignored too (3576)
TYPE_MASK_POSITION = TYPE_MASK_POSITION_VELOCITY | _VELOCITY_IGNORED
#: position, velocity and acceleration (not as a force); yaw and yaw rate ignored (3072)
TYPE_MASK_POSITION_VELOCITY_ACCELERATION = _YAW_IGNORED
TYPE_MASKS = (TYPE_MASK_POSITION_VELOCITY, TYPE_MASK_POSITION, TYPE_MASK_POSITION_VELOCITY_ACCELERATION)
MAV_FRAME_LOCAL_NED = mavlink.MAV_FRAME_LOCAL_NED


def _enu_to_ned(v: np.ndarray) -> np.ndarray:
    return np.array([v[1], v[0], -v[2]], dtype=float)


@dataclass(frozen=True)
class Setpoint:
    """A reference point: ``time`` (plan seconds), ENU ``position``, ``velocity`` and
    ``acceleration`` (3,); ``yaw`` (ENU heading, radians from east counter-clockwise) and
    ``yaw_rate`` (rad/s, counter-clockwise) when the reference has them (NaN: none)."""

    time: float
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw: float = math.nan
    yaw_rate: float = math.nan

    @property
    def position_ned(self) -> np.ndarray:
        """(north, east, down) metres."""
        return _enu_to_ned(self.position)

    @property
    def velocity_ned(self) -> np.ndarray:
        """(v_north, v_east, v_down) m/s."""
        return _enu_to_ned(self.velocity)

    @property
    def acceleration_ned(self) -> np.ndarray:
        """(a_north, a_east, a_down) m/s^2."""
        return _enu_to_ned(self.acceleration)


def plan_motion(model: Any, states: np.ndarray, altitude: float = 0.0) -> tuple[np.ndarray, np.ndarray, bool]:
    """ENU positions (N+1, 3), velocities (N+1, 3) of a plan's states, and whether they are
    the model's own velocities (Hermite interpolation) or chord velocities (linear); see the
    module docstring. ``model`` needs ``state_names``, ``position_index`` and ``dt``."""
    X = np.asarray(states, dtype=float)
    if X.ndim != 2 or X.shape[0] < 1:
        raise ValueError(f"states must have shape (N + 1, n), got {X.shape}")
    names = list(model.state_names)
    ix, iy = model.position_index
    n = X.shape[0]
    P = np.zeros((n, 3))
    P[:, 0], P[:, 1] = X[:, ix], X[:, iy]
    P[:, 2] = X[:, names.index("z")] if "z" in names else float(altitude)
    V = np.zeros((n, 3))
    hermite = "vx" in names and "vy" in names
    if hermite:
        V[:, 0], V[:, 1] = X[:, names.index("vx")], X[:, names.index("vy")]
        if "vz" in names:
            V[:, 2] = X[:, names.index("vz")]
    elif n > 1:
        V[:-1] = np.diff(P, axis=0) / float(model.dt)
    return P, V, hermite


class PlanReference:
    """The continuous reference of a sampled plan (module docstring).

    ``positions``/``velocities`` (N+1, 3) ENU at times ``t0 + k dt``; ``hermite`` False: linear
    positions and the velocity of ``velocities[k]`` on segment k (chord velocities)."""

    def __init__(self, positions: np.ndarray, velocities: np.ndarray, dt: float, t0: float = 0.0,
                 *, hermite: bool = True) -> None:
        P = np.asarray(positions, dtype=float)
        V = np.asarray(velocities, dtype=float)
        if P.ndim != 2 or P.shape[1] != 3 or P.shape[0] < 1:
            raise ValueError(f"positions must have shape (N + 1, 3), got {P.shape}")
        if V.shape != P.shape:
            raise ValueError(f"velocities must have the shape of the positions {P.shape}, got {V.shape}")
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
        if not (np.all(np.isfinite(P)) and np.all(np.isfinite(V))):
            raise ValueError("a plan with non-finite positions or velocities cannot be flown")
        self.positions, self.velocities = P, V
        self.dt, self.t0, self.hermite = float(dt), float(t0), bool(hermite)

    @classmethod
    def from_plan(cls, model: Any, states: np.ndarray, altitude: float = 0.0, t0: float = 0.0) -> PlanReference:
        """The reference of a plan's states (see :func:`plan_motion`); for the exact unicycle
        its arcs (:class:`ArcReference`)."""
        if getattr(model, "name", None) == "unicycle":
            return ArcReference(states, model.dt, t0, altitude)
        P, V, hermite = plan_motion(model, states, altitude)
        return cls(P, V, model.dt, t0, hermite=hermite)

    @property
    def steps(self) -> int:
        return self.positions.shape[0] - 1

    @property
    def end_time(self) -> float:
        return self.t0 + self.steps * self.dt

    def sample(self, t: float) -> Setpoint:
        """The setpoint at plan time ``t`` (seconds)."""
        P, h = self.positions, self.dt
        u = (float(t) - self.t0) / h
        if not math.isfinite(u) or u <= 0.0:
            if self.steps > 0 and u == 0.0:
                return self._segment(float(t), 0, 0.0)
            return Setpoint(float(t), P[0].copy(), np.zeros(3))
        if u >= self.steps:
            return Setpoint(float(t), P[-1].copy(), np.zeros(3))
        k = min(int(math.floor(u)), self.steps - 1)
        return self._segment(float(t), k, u - k)

    def _segment(self, t: float, k: int, s: float) -> Setpoint:
        P, V, h = self.positions, self.velocities, self.dt
        if not self.hermite:
            return Setpoint(t, P[k] + s * (P[k + 1] - P[k]), V[k].copy())
        s2, s3 = s * s, s * s * s
        h00, h10, h01, h11 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2
        d00, d10, d01, d11 = 6 * s2 - 6 * s, 3 * s2 - 4 * s + 1, -6 * s2 + 6 * s, 3 * s2 - 2 * s
        a00, a10, a01, a11 = 12 * s - 6, 6 * s - 4, 6 - 12 * s, 6 * s - 2
        pos = h00 * P[k] + h * h10 * V[k] + h01 * P[k + 1] + h * h11 * V[k + 1]
        vel = (d00 * P[k] + h * d10 * V[k] + d01 * P[k + 1] + h * d11 * V[k + 1]) / h
        acc = (a00 * P[k] + h * a10 * V[k] + a01 * P[k + 1] + h * a11 * V[k + 1]) / (h * h)
        return Setpoint(t, pos, vel, acc)


class ArcReference(PlanReference):
    """The reference of an exact unicycle plan (states x, y, theta at t0 + k dt): on step k the
    vehicle drives the arc of the step's inputs, u2 = (theta_k+1 - theta_k) / dt and u1 from
    the chord c = |p_k+1 - p_k| = u1 dt sinc(u2 dt / 2), so at s dt into the step

        theta(s) = theta_k + s dt u2,  p(s) = the arc from p_k (vehicles.unicycle.arc_step),
        v(s) = u1 (cos theta(s), sin theta(s)),

    with the heading theta(s) and the turn rate u2 in the setpoint (a turn on the spot is a
    fixed position with a turning heading). Before t0 the first pose at rest, after the last
    sample the last pose at rest."""

    def __init__(self, states: np.ndarray, dt: float, t0: float = 0.0, altitude: float = 0.0) -> None:
        X = np.asarray(states, dtype=float)
        if X.ndim != 2 or X.shape[1] < 3 or X.shape[0] < 1:
            raise ValueError(f"unicycle states must have shape (N + 1, 3), got {X.shape}")
        P = np.column_stack([X[:, 0], X[:, 1], np.full(X.shape[0], float(altitude))])
        super().__init__(P, np.zeros_like(P), dt, t0, hermite=False)
        self.theta = X[:, 2].copy()
        self.speed, self.turn = arc_inputs(X, self.dt)  # a turn on the spot: exactly at rest

    def sample(self, t: float) -> Setpoint:
        u = (float(t) - self.t0) / self.dt
        if not math.isfinite(u) or u < 0.0:
            return Setpoint(float(t), self.positions[0].copy(), np.zeros(3), yaw=float(self.theta[0]), yaw_rate=0.0)
        if u >= self.steps:
            return Setpoint(float(t), self.positions[-1].copy(), np.zeros(3), yaw=float(self.theta[-1]),
                            yaw_rate=0.0)
        k = min(int(math.floor(u)), self.steps - 1)
        tau = (u - k) * self.dt
        u1, u2 = float(self.speed[k]), float(self.turn[k])
        x = arc_step(np.array([self.positions[k, 0], self.positions[k, 1], self.theta[k]]), (u1, u2), tau)
        pos = np.array([x[0], x[1], self.positions[k, 2]])
        vel = np.array([u1 * math.cos(x[2]), u1 * math.sin(x[2]), 0.0])
        return Setpoint(float(t), pos, vel, yaw=float(x[2]), yaw_rate=u2)


def setpoint_message(sp: Setpoint, time_boot_ms: int, target_system: int = 1, target_component: int = 1,
                     type_mask: int = TYPE_MASK_POSITION_VELOCITY) -> Any:
    """SET_POSITION_TARGET_LOCAL_NED (frame LOCAL_NED) of ``sp``, ENU converted to NED; the
    fields ``type_mask`` ignores are sent as 0."""
    if type_mask not in TYPE_MASKS:
        raise ValueError(f"type_mask must be {TYPE_MASK_POSITION_VELOCITY} (position + velocity), "
                         f"{TYPE_MASK_POSITION} (position only) or {TYPE_MASK_POSITION_VELOCITY_ACCELERATION} "
                         f"(position + velocity + acceleration), got {type_mask!r}")
    n, e, d = sp.position_ned
    vn, ve, vd = sp.velocity_ned if type_mask != TYPE_MASK_POSITION else (0.0, 0.0, 0.0)
    an, ae, ad = sp.acceleration_ned if type_mask == TYPE_MASK_POSITION_VELOCITY_ACCELERATION else (0.0, 0.0, 0.0)
    yaw = yaw_rate = 0.0
    if math.isfinite(sp.yaw):  # a pose reference (the unicycle's): the heading is part of it
        type_mask &= ~mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
        yaw = (math.pi / 2.0 - sp.yaw + math.pi) % (2.0 * math.pi) - math.pi  # ENU from east -> NED from north
    if math.isfinite(sp.yaw_rate):
        type_mask &= ~mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
        yaw_rate = -sp.yaw_rate  # counter-clockwise seen from above -> clockwise (about down)
    return mavlink.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF, int(target_system), int(target_component), MAV_FRAME_LOCAL_NED,
        int(type_mask), float(n), float(e), float(d), float(vn), float(ve), float(vd),
        float(an), float(ae), float(ad), float(yaw), float(yaw_rate))


class SetpointStreamer:
    """Sends ``make_message()`` every 1 / ``rate_hz()`` wall seconds from its own thread.

    ``make_message`` returns the message of "now" (or None to skip a tick); ``send`` puts it on
    the link. ``rate_hz`` is a number or a callable (re-read every tick, so the rate can follow
    the vehicle's speedup). A failing callable is counted in ``errors`` and the stream goes on.
    ``intervals`` keeps the last 1000 wall intervals between sends (for the rate check).
    """

    def __init__(self, send: Callable[[Any], None], make_message: Callable[[], Any],
                 rate_hz: float | Callable[[], float], *, name: str = "setpoints") -> None:
        self._send = send
        self._make = make_message
        self._rate = rate_hz
        self._name = name
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.count = 0
        self.errors = 0
        self.last_error: BaseException | None = None
        self.intervals: list[float] = []
        self._last_sent: float | None = None

    def rate(self) -> float:
        r = float(self._rate() if callable(self._rate) else self._rate)
        return r if math.isfinite(r) and r > 0 else 10.0

    def start(self) -> SetpointStreamer:
        if self._thread is not None:
            raise RuntimeError("the setpoint streamer is already running")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def max_interval(self) -> float:
        return max(self.intervals) if self.intervals else 0.0

    def _run(self) -> None:
        next_at = time.monotonic()
        while not self._stop.is_set():
            try:
                msg = self._make()
                if msg is not None:
                    self._send(msg)
                    now = time.monotonic()
                    if self._last_sent is not None:
                        self.intervals.append(now - self._last_sent)
                        if len(self.intervals) > 1000:
                            del self.intervals[:-1000]
                    self._last_sent = now
                    self.count += 1
            except Exception as exc:  # the stream must go on
                self.errors += 1
                self.last_error = exc
            period = 1.0 / self.rate()
            next_at = max(next_at + period, time.monotonic() - period)  # no burst after a stall
            self._stop.wait(max(0.0, next_at - time.monotonic()))
