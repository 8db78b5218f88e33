"""Position controllers of the stub vehicle, one per model, in the planner's ENU frame.

A :class:`Setpoint` carries a position, a velocity and an acceleration (three each, ENU),
a yaw and a yaw rate; NaN marks a field the sender asked to ignore (MAVLink's type_mask).
Every controller first forms a velocity command per axis,

    v_cmd = v_ff + kp (p_ref - p)   if the position is given (v_ff = 0 if not given),
    v_cmd = v_ff                    if only the velocity is given,
    v_cmd = 0                       if neither is (hold still on that axis),

clipped to the model's velocity bound, then an acceleration command

    a_cmd = kv (v_cmd - v) + a_ff   (a_cmd = a_ff on an axis with only an acceleration),

so that on an axis with position feedback the error obeys e'' + kv e' + kv kp e = 0 until a
bound is hit (damping ratio sqrt(kv / (4 kp))). Then, per model:

- Double integrator (x y vx vy; ax ay): u = a_cmd clipped to the acceleration bound.
- Quadrotor (x y z vx vy vz phi theta psi p q r; F - m g, torques): the desired
  acceleration is turned into a thrust direction. In the heading frame (world rotated by
  -psi), with R e3 = (cos phi sin theta, -sin phi, cos phi cos theta) and
  (ax', ay', g + az) = (F / m) R e3,

      theta_d = atan2(ax', g + az),   phi_d = atan2(-ay', hypot(ax', g + az)),
      F = m (g + az) / (cos phi cos theta),

  with ax', ay' clipped to g tan(angle bound), az to the thrust bound / m and the angles to
  the angle bound. Attitude: rate commands p_d = ka (phi_d - phi), q_d = ka (theta_d - theta),
  r_d = kpsi wrap(psi_d - psi) + r_ff (clipped to the rate bound), torques
  tau = J kr (rate_d - rate) clipped to the torque bound. Gains are chosen for a clear
  separation of loops: rate 20 /s, angle 6 /s, velocity 2.5 /s, position 1 /s.
- Car (unicycle x y theta; speed, turn rate): the horizontal v_cmd gives the heading to
  drive, theta_d = atan2(v_cmd), and

      turn_rate = clip(kh wrap(theta_d - theta) + r_ff),   speed = clip(|v_cmd| max(cos(err), 0)),

  so the car turns on the spot when the target is behind it and never reverses (the
  planner's speed bound is [0, 3]); a yaw rate in the setpoint is added to the turn rate as
  its feed-forward (the arcs of an exact unicycle plan). Within ``arrive_radius`` of a
  position target with no (or zero) velocity feed-forward it stops, turning to the requested
  yaw if one is given (turn_rate = kh wrap(yaw - theta) + the yaw rate feed-forward). A pose
  (a yaw with zero velocity feed-forward: a turn on the spot) farther than that is held the
  same way, the position error closed only along the heading (speed = the forward part of
  v_cmd): steering toward a point a few centimetres off would turn the car away from the
  heading it must leave with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sitl_stubs.geo import wrap_pi
from sitl_stubs.models import StubModel

_NAN3 = (math.nan, math.nan, math.nan)


def _vec3(v) -> np.ndarray:
    arr = np.array(v, dtype=float).reshape(3)
    return arr


@dataclass
class Setpoint:
    """Target of the position controller, ENU frame; NaN = not given (see module docstring).

    ``yaw`` is radians from east, counter-clockwise; ``yaw_rate`` rad/s about up.
    """

    position: np.ndarray = field(default_factory=lambda: np.array(_NAN3))
    velocity: np.ndarray = field(default_factory=lambda: np.array(_NAN3))
    acceleration: np.ndarray = field(default_factory=lambda: np.array(_NAN3))
    yaw: float = math.nan
    yaw_rate: float = math.nan

    def __post_init__(self) -> None:
        self.position = _vec3(self.position)
        self.velocity = _vec3(self.velocity)
        self.acceleration = _vec3(self.acceleration)
        self.yaw = float(self.yaw)
        self.yaw_rate = float(self.yaw_rate)

    @classmethod
    def hold(cls, position, yaw: float = math.nan) -> Setpoint:
        """Stay at ``position`` (ENU) with zero velocity."""
        return cls(position=position, velocity=(0.0, 0.0, 0.0), yaw=yaw)

    def wants_climb(self, threshold: float = 0.05) -> bool:
        """True when the setpoint asks an aerial vehicle on the ground to lift off."""
        pz, vz, az = self.position[2], self.velocity[2], self.acceleration[2]
        if math.isfinite(pz):
            return pz > threshold
        if math.isfinite(vz):
            return vz > threshold
        return math.isfinite(az) and az > 0.0


def velocity_command(p: np.ndarray, sp: Setpoint, kp: np.ndarray, vmax: np.ndarray,
                     axes: int) -> np.ndarray:
    """Per-axis velocity command (module docstring); NaN on acceleration-only axes."""
    vcmd = np.zeros(axes)
    for i in range(axes):
        pr, vr, ar = sp.position[i], sp.velocity[i], sp.acceleration[i]
        if math.isfinite(pr):
            vcmd[i] = (vr if math.isfinite(vr) else 0.0) + kp[i] * (pr - p[i])
        elif math.isfinite(vr):
            vcmd[i] = vr
        elif math.isfinite(ar):
            vcmd[i] = math.nan
        else:
            vcmd[i] = 0.0
        if math.isfinite(vcmd[i]):
            vcmd[i] = min(max(vcmd[i], -vmax[i]), vmax[i])
    return vcmd


def acceleration_command(v: np.ndarray, vcmd: np.ndarray, sp: Setpoint, kv: np.ndarray
                         ) -> np.ndarray:
    """a_cmd = kv (v_cmd - v) + a_ff per axis (a_ff alone where v_cmd is NaN)."""
    n = len(vcmd)
    a = np.zeros(n)
    for i in range(n):
        aff = sp.acceleration[i]
        aff = aff if math.isfinite(aff) else 0.0
        a[i] = aff if not math.isfinite(vcmd[i]) else kv[i] * (vcmd[i] - v[i]) + aff
    return a


class DoubleIntegratorController:
    """PD on acceleration for the planar point mass (module docstring)."""

    def __init__(self, model: StubModel, kp: float = 1.2, kv: float = 3.0) -> None:
        self.vmax = np.array([model.bound("vx", 5.0), model.bound("vy", 5.0)])
        self.amax = np.array([model.bound("ax", 5.0), model.bound("ay", 5.0)])
        self.kp = np.full(2, kp)
        self.kv = np.full(2, kv)

    def reset(self, x: np.ndarray) -> None:
        """Nothing to reset (the law has no memory)."""

    def control(self, x: np.ndarray, sp: Setpoint, dt: float) -> np.ndarray:
        vcmd = velocity_command(x[0:2], sp, self.kp, self.vmax, 2)
        a = acceleration_command(x[2:4], vcmd, sp, self.kv)
        return np.clip(a, -self.amax, self.amax)


class CarController:
    """Heading-and-speed law for the unicycle (module docstring)."""

    def __init__(self, model: StubModel, kp: float = 1.0, kh: float = 3.0,
                 arrive_radius: float = 0.05) -> None:
        lo, hi = model.bounds.get("speed", (0.0, 3.0))
        self.speed_lo = lo if math.isfinite(lo) else 0.0
        self.speed_hi = hi if math.isfinite(hi) else 3.0
        self.turn_max = model.bound("turn_rate", 2.0)
        self.kp = np.full(2, kp)
        self.kh = kh
        self.arrive_radius = arrive_radius

    def reset(self, x: np.ndarray) -> None:
        """Nothing to reset (the law has no memory)."""

    def control(self, x: np.ndarray, sp: Setpoint, dt: float) -> np.ndarray:
        p, th = x[0:2], x[2]
        vmax = np.full(2, self.speed_hi)
        vcmd = velocity_command(p, sp, self.kp, vmax, 2)
        vcmd = np.where(np.isfinite(vcmd), vcmd, 0.0)  # a unicycle takes no accelerations
        vff = np.where(np.isfinite(sp.velocity[0:2]), sp.velocity[0:2], 0.0)
        vff = np.where(np.abs(vff) < 1e-6, 0.0, vff)  # (a float's residue of a zero velocity is none)
        at_target = (np.all(np.isfinite(sp.position[0:2])) and not np.any(vff)
                     and math.hypot(*(sp.position[0:2] - p)) < self.arrive_radius)
        speed = math.hypot(vcmd[0], vcmd[1])
        rate_ff = sp.yaw_rate if math.isfinite(sp.yaw_rate) else 0.0
        pose = math.isfinite(sp.yaw) and not np.any(vff)  # a pose to hold (a turn on the spot)
        if at_target or speed < 1e-3 or pose:
            turn = rate_ff
            if math.isfinite(sp.yaw):
                turn += self.kh * wrap_pi(sp.yaw - th)
            turn = min(max(turn, -self.turn_max), self.turn_max)
            fwd = max(self.speed_lo, 0.0)
            if pose and not at_target:  # close the position error along the heading only
                along = float(vcmd @ np.array([math.cos(th), math.sin(th)]))
                fwd = min(max(along, self.speed_lo, 0.0), self.speed_hi)
            return np.array([fwd, turn])
        err = wrap_pi(math.atan2(vcmd[1], vcmd[0]) - th)
        turn = min(max(self.kh * err + rate_ff, -self.turn_max), self.turn_max)
        fwd = min(max(speed * max(math.cos(err), 0.0), self.speed_lo), self.speed_hi)
        return np.array([fwd, turn])


class QuadrotorController:
    """Cascaded position / velocity / attitude / rate controller (module docstring).

    Works on the 12 rigid-body states ``x y z vx vy vz phi theta psi p q r`` and returns
    ``(F - m g, torque_x, torque_y, torque_z)``.
    """

    def __init__(self, model: StubModel, kp=(1.0, 1.0, 1.5), kv=(2.5, 2.5, 3.0),
                 ka: float = 6.0, kr: float = 20.0, kpsi: float = 2.0,
                 yaw_rate_max: float = 1.0) -> None:
        self.m, self.g = model.mass, model.g
        self.J = np.array(model.inertia, dtype=float)
        self.vmax = np.array([model.bound(n, 5.0) for n in ("vx", "vy", "vz")])
        self.angle_max = np.array([model.bound("phi", 0.5), model.bound("theta", 0.5)])
        self.rate_max = np.array([model.bound("p", 3.0), model.bound("q", 3.0), yaw_rate_max])
        self.thrust_max = model.bound("thrust", 0.5 * self.m * self.g)
        self.torque_max = np.array([model.bound(n, 1.0)
                                    for n in ("torque_x", "torque_y", "torque_z")])
        self.kp, self.kv = np.array(kp, float), np.array(kv, float)
        self.ka, self.kr, self.kpsi = ka, kr, kpsi
        self.yaw_target = 0.0

    def reset(self, x: np.ndarray) -> None:
        """Hold the current yaw from now on."""
        self.yaw_target = float(x[8])

    def control(self, x: np.ndarray, sp: Setpoint, dt: float) -> np.ndarray:
        p, v = x[0:3], x[3:6]
        phi, theta, psi = x[6], x[7], x[8]
        rates = x[9:12]
        vcmd = velocity_command(p, sp, self.kp, self.vmax, 3)
        a = acceleration_command(v, vcmd, sp, self.kv)
        # yaw target: given yaw, else integrate a given yaw rate, else keep
        yaw_ff = 0.0
        if math.isfinite(sp.yaw):
            self.yaw_target = sp.yaw
        elif math.isfinite(sp.yaw_rate):
            yaw_ff = sp.yaw_rate
            self.yaw_target = wrap_pi(self.yaw_target + sp.yaw_rate * dt)
        c, s = math.cos(psi), math.sin(psi)
        ahx, ahy = c * a[0] + s * a[1], -s * a[0] + c * a[1]
        ax_max = self.g * math.tan(self.angle_max[1])   # pitch tilts forward
        ay_max = self.g * math.tan(self.angle_max[0])   # roll tilts sideways
        ahx, ahy = min(max(ahx, -ax_max), ax_max), min(max(ahy, -ay_max), ay_max)
        az_max = self.thrust_max / self.m
        az = min(max(a[2], -min(az_max, 0.9 * self.g)), az_max)
        gz = self.g + az
        theta_d = min(max(math.atan2(ahx, gz), -self.angle_max[1]), self.angle_max[1])
        phi_d = min(max(math.atan2(-ahy, math.hypot(ahx, gz)), -self.angle_max[0]),
                    self.angle_max[0])
        tilt = max(math.cos(phi) * math.cos(theta), 0.5)
        thrust = min(max(self.m * gz / tilt - self.m * self.g, -self.thrust_max), self.thrust_max)
        rate_d = np.array([self.ka * (phi_d - phi), self.ka * (theta_d - theta),
                           self.kpsi * wrap_pi(self.yaw_target - psi) + yaw_ff])
        rate_d = np.clip(rate_d, -self.rate_max, self.rate_max)
        torque = np.clip(self.J * self.kr * (rate_d - rates), -self.torque_max, self.torque_max)
        return np.array([thrust, torque[0], torque[1], torque[2]])


def make_controller(model: StubModel):
    """The position controller for ``model``."""
    if model.name == "quadrotor":
        return QuadrotorController(model)
    if model.name == "car":
        return CarController(model)
    return DoubleIntegratorController(model)
