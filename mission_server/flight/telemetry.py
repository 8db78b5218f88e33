"""What the vehicle tells the mission manager: :class:`VehicleTelemetry` (vehicle time and
its speedup, positions, attitude, mode, home, COMMAND_ACKs; thread-safe) and
:func:`planner_state` (telemetry -> the planner's state vector)."""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from mission_server.flight.autopilot import PX4, AutopilotProfile, profile_for
from mission_server.mavlink.links import mavlink

__all__ = ["VehicleTelemetry", "PositionSample", "planner_state"]


@dataclass(frozen=True)
class PositionSample:
    """One LOCAL_POSITION_NED, in ENU."""

    t: float      # vehicle seconds (time_boot_ms)
    wall: float   # monotonic wall time of receipt
    pos: np.ndarray  # ENU
    vel: np.ndarray  # ENU


class VehicleTelemetry:
    """What the vehicle tells, kept from the messages the server relays (thread-safe).

    Vehicle time and its speedup (docs/flight.md), LOCAL_POSITION_NED in ENU with its
    times, the last ATTITUDE, armed state, autopilot and its custom mode (decoded by the
    autopilot's :class:`~mission_server.flight.autopilot.AutopilotProfile`; an autopilot
    the server does not fly is read as PX4 and refused at the start) from the HEARTBEAT, the home
    (HOME_POSITION) and origin (GPS_GLOBAL_ORIGIN), and COMMAND_ACKs addressed to the
    manager's ids.
    """

    def __init__(self, own_ids: tuple[int, int], speedup: float | None = None, keep: int = 6000) -> None:
        self.own_ids = own_ids
        self.fixed_speedup = speedup
        self._lock = threading.Condition()
        self._samples: deque[PositionSample] = deque(maxlen=keep)
        self._clock: deque[tuple[float, float]] = deque(maxlen=400)  # (wall, vehicle t)
        self.attitude: tuple[float, float, float, float, float, float] | None = None  # NED roll pitch yaw, rates
        self.armed = False
        self.custom_main = -1
        self.custom_sub = -1
        self.heartbeat_wall = -math.inf
        self.mav_type = -1
        self.autopilot = -1  # HEARTBEAT.autopilot (MAV_AUTOPILOT_*), -1 before the first
        self.profile: AutopilotProfile | None = None  # None: not seen yet, or not one the server flies
        self.home: tuple[float, float, float] | None = None
        self.origin: tuple[float, float, float] | None = None
        self.landed_state = 0
        self._acks: dict[int, int] = {}
        self._ack_count = 0
        self.recording: list[tuple[float, float, float, float]] | None = None  # (t, n, e, d) during a flight
        self.last_wall = -math.inf  # monotonic time of the last message of any kind from the vehicle
        self.last_gap: tuple[float, float] = (-math.inf, 0.0)  # (end, length) of the last silence > 0.3 s

    # -- input (server thread)
    def update(self, msg: Any) -> None:
        kind = msg.get_type()
        now = time.monotonic()
        with self._lock:
            if now - self.last_wall > 0.3 and math.isfinite(self.last_wall):
                self.last_gap = (now, now - self.last_wall)
            self.last_wall = now
            if kind == "LOCAL_POSITION_NED":
                t = float(msg.time_boot_ms) / 1000.0
                pos = np.array([msg.y, msg.x, -msg.z], dtype=float)
                vel = np.array([msg.vy, msg.vx, -msg.vz], dtype=float)
                if self._samples and t < self._samples[-1].t - 1.0:  # the vehicle rebooted
                    self._samples.clear()
                    self._clock.clear()
                if not self._samples or t > self._samples[-1].t:
                    self._samples.append(PositionSample(t, now, pos, vel))
                self._tick(now, t)
                if self.recording is not None:
                    self.recording.append((t, float(msg.x), float(msg.y), float(msg.z)))
            elif kind == "ATTITUDE":
                self.attitude = (float(msg.roll), float(msg.pitch), float(msg.yaw),
                                 float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed))
                self._tick(now, float(msg.time_boot_ms) / 1000.0)
            elif kind == "HEARTBEAT":
                if int(msg.autopilot) != mavlink.MAV_AUTOPILOT_INVALID and int(msg.type) != mavlink.MAV_TYPE_GCS \
                        and msg.get_srcComponent() == 1:
                    self.armed = bool(int(msg.base_mode) & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                    self.autopilot = int(msg.autopilot)
                    self.profile = profile_for(self.autopilot)
                    self.custom_main, self.custom_sub = (self.profile or PX4).decode(int(msg.custom_mode))
                    self.heartbeat_wall = now
                    self.mav_type = int(msg.type)
            elif kind == "HOME_POSITION":
                self.home = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)
            elif kind == "GPS_GLOBAL_ORIGIN":
                self.origin = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)
            elif kind == "EXTENDED_SYS_STATE":
                self.landed_state = int(msg.landed_state)
            elif kind == "COMMAND_ACK":
                ts, tc = int(getattr(msg, "target_system", 0)), int(getattr(msg, "target_component", 0))
                if ts in (0, self.own_ids[0]) and tc in (0, self.own_ids[1]):
                    self._acks[int(msg.command)] = int(msg.result)
                    self._ack_count += 1
            else:
                return
            self._lock.notify_all()

    def _tick(self, wall: float, t: float) -> None:
        if not self._clock or t > self._clock[-1][1]:
            self._clock.append((wall, t))

    # -- queries
    @property
    def speedup(self) -> float:
        """Vehicle seconds per wall second (fixed, or measured over the last few seconds)."""
        if self.fixed_speedup is not None:
            return float(self.fixed_speedup)
        with self._lock:
            if len(self._clock) < 2:
                return 1.0
            w1, t1 = self._clock[-1]
            # the oldest sample at most 4 s before the newest (at worst the newest itself)
            w0, t0 = next(c for c in self._clock if w1 - c[0] <= 4.0)
            if w1 - w0 < 0.5:
                return 1.0
            return min(max((t1 - t0) / (w1 - w0), 0.05), 200.0)

    def now(self) -> float | None:
        """The vehicle's time now (seconds since its boot), None before any telemetry."""
        s = self.speedup
        with self._lock:
            if not self._clock:
                return None
            w, t = self._clock[-1]
        return t + s * (time.monotonic() - w)

    def has_position(self) -> bool:
        with self._lock:
            return bool(self._samples)

    def position(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Latest ENU position and velocity."""
        with self._lock:
            if not self._samples:
                return None
            s = self._samples[-1]
            return s.pos.copy(), s.vel.copy()

    def latest(self) -> PositionSample | None:
        """The latest LOCAL_POSITION_NED (None before the first); safe in a :meth:`wait_for`
        predicate (the lock is re-entrant)."""
        with self._lock:
            return self._samples[-1] if self._samples else None

    def latest_time(self) -> float:
        with self._lock:
            return self._samples[-1].t if self._samples else -math.inf

    def position_age(self) -> float:
        """Wall seconds since the last LOCAL_POSITION_NED (inf before the first)."""
        with self._lock:
            return time.monotonic() - self._samples[-1].wall if self._samples else math.inf

    def state_at(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """ENU position and velocity at vehicle time ``t``: interpolated between the messages
        around it, extrapolated with the last velocity after the last one."""
        with self._lock:
            if not self._samples:
                return None
            samples = self._samples
            last = samples[-1]
            if t >= last.t:
                return last.pos + last.vel * (t - last.t), last.vel.copy()
            # newest first: the sample times asked for are recent
            after = last
            for s in reversed(samples):
                if s.t <= t:
                    w = (t - s.t) / (after.t - s.t) if after.t > s.t else 0.0
                    return s.pos + w * (after.pos - s.pos), s.vel + w * (after.vel - s.vel)
                after = s
            first = samples[0]
            return first.pos.copy(), first.vel.copy()

    def mode(self) -> tuple[int, int]:
        with self._lock:
            return self.custom_main, self.custom_sub

    def in_offboard(self) -> bool:
        """In the mode that flies the server's setpoints (PX4 OFFBOARD, ArduCopter GUIDED)."""
        with self._lock:
            return (self.profile or PX4).in_setpoint_mode((self.custom_main, self.custom_sub))

    def in_hold(self) -> bool:
        """In one of the autopilot's own holds (PX4 AUTO.LOITER / READY, ArduCopter BRAKE / LOITER)."""
        with self._lock:
            return (self.profile or PX4).in_own_hold((self.custom_main, self.custom_sub))

    def mode_name(self) -> str:
        """The vehicle's mode as a message says it (``PX4 mode 4/3``, ``ArduCopter BRAKE``)."""
        with self._lock:
            return (self.profile or PX4).mode_name((self.custom_main, self.custom_sub))

    def clear_ack(self, command: int) -> None:
        with self._lock:
            self._acks.pop(int(command), None)

    def wait_ack(self, command: int, timeout: float) -> int | None:
        deadline = time.monotonic() + timeout
        with self._lock:
            while int(command) not in self._acks:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._lock.wait(left)
            return self._acks.pop(int(command))

    def wait_for(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Wait (wall seconds) until ``predicate()`` (called under the lock) is true."""
        deadline = time.monotonic() + timeout
        with self._lock:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._lock.wait(min(left, 0.05))
            return True


def planner_state(model: Any, reference: np.ndarray, pos: np.ndarray, vel: np.ndarray,
                  attitude: tuple[float, ...] | None) -> np.ndarray:
    """The planner's state vector from telemetry; states telemetry does not give keep the
    value of ``reference`` (the plan's state at that sample).

    ``pos``/``vel``: ENU. ``attitude``: ATTITUDE's (roll, pitch, yaw, p, q, r) in NED /
    forward-right-down. In ENU / forward-left-up: roll = roll, pitch = -pitch,
    yaw = pi/2 - yaw, body rates (p, -q, -r). The quadrotor model's phi / theta / p / q are
    tilts about the world axes (its yaw is 0: body x = east); for a vehicle with yaw psi the
    small-angle tilt (theta, -phi) is rotated by psi into the world frame, rates likewise.
    The car's heading theta is the ENU yaw.
    """
    x = np.array(reference, dtype=float)
    names = list(model.state_names)
    ix, iy = model.position_index
    x[ix], x[iy] = pos[0], pos[1]
    for i, n in enumerate(("vx", "vy", "vz")):
        if n in names:
            x[names.index(n)] = vel[i]
    if "z" in names:
        x[names.index("z")] = pos[2]
    if attitude is not None:
        roll, pitch, yaw, p, q, r = attitude
        pitch, q = -pitch, -q
        psi = math.pi / 2.0 - yaw
        c, s = math.cos(psi), math.sin(psi)
        if "phi" in names and "theta" in names:
            # (theta_w, -phi_w) = Rz(psi) (theta, -phi)
            theta_w = c * pitch + s * roll
            phi_w = c * roll - s * pitch
            x[names.index("phi")], x[names.index("theta")] = phi_w, theta_w
            if "p" in names and "q" in names:
                x[names.index("q")] = c * q + s * p
                x[names.index("p")] = c * p - s * q
        elif "theta" in names:  # car heading
            ref = x[names.index("theta")]
            x[names.index("theta")] = ref + math.remainder(psi - ref, 2 * math.pi)
    lo, hi = np.asarray(model.state_lower, dtype=float), np.asarray(model.state_upper, dtype=float)
    return np.clip(x, lo, hi)  # a measured state slightly beyond a bound would make the window infeasible
