"""The simulated vehicle: plant, position controller and a small PX4-like mode machine.

No MAVLink here: :class:`VehicleSim` is advanced one fixed physics step at a time by
:meth:`VehicleSim.step` and commanded through methods that return ``(accepted, reason)``.
Everything runs on simulated time ``t`` (seconds since boot); status messages for the
ground station queue up in :attr:`VehicleSim.messages` as ``(severity, text)``.

Modes (PX4 names):

- ``HOLD`` (AUTO_LOITER): hold the position where the mode was entered (an aerial vehicle
  on the ground stays idle there). ``MISSION`` behaves like HOLD: missions run on the
  mission server, which flies the vehicle in OFFBOARD.
- ``OFFBOARD``: track the last setpoint. Entering it needs a setpoint received within the
  offboard timeout. Failsafe: when no setpoint has arrived for ``offboard_timeout`` seconds
  of *simulated* time, the vehicle switches to HOLD where it is and says so. Under a
  speedup X the timeout is ``offboard_timeout / X`` seconds of wall time, so a client must
  stream faster than X / offboard_timeout setpoints per wall second (MAVSDK streams at
  20 Hz, enough for X up to about 10).
- ``TAKEOFF``: climb to the takeoff altitude above the current point, then HOLD.
  Ground models accept it and go straight to HOLD.
- ``LAND``: descend at ``land_speed``; after ``land_disarm_delay`` s on the ground the
  vehicle disarms and goes to HOLD. Ground models stop and HOLD.
- ``RTL``: go to home (at the current altitude, at least 1 m), then LAND (ground models:
  HOLD).

Ground contact (aerial models): the ground is z = 0. A step that ends below it, or on it
and descending, leaves the vehicle resting on the ground: z = 0, level, at rest.
"""

from __future__ import annotations

import enum
import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sitl_stubs.control import Setpoint, make_controller
from sitl_stubs.geo import wrap_pi
from sitl_stubs.models import StubModel


class FlightMode(str, enum.Enum):
    HOLD = "HOLD"
    OFFBOARD = "OFFBOARD"
    MISSION = "MISSION"
    TAKEOFF = "TAKEOFF"
    LAND = "LAND"
    RTL = "RTL"


class Severity(enum.IntEnum):
    """MAV_SEVERITY values."""

    EMERGENCY = mavlink.MAV_SEVERITY_EMERGENCY
    ALERT = mavlink.MAV_SEVERITY_ALERT
    CRITICAL = mavlink.MAV_SEVERITY_CRITICAL
    ERROR = mavlink.MAV_SEVERITY_ERROR
    WARNING = mavlink.MAV_SEVERITY_WARNING
    NOTICE = mavlink.MAV_SEVERITY_NOTICE
    INFO = mavlink.MAV_SEVERITY_INFO
    DEBUG = mavlink.MAV_SEVERITY_DEBUG


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE values."""

    UNDEFINED = mavlink.MAV_LANDED_STATE_UNDEFINED
    ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
    IN_AIR = mavlink.MAV_LANDED_STATE_IN_AIR
    TAKEOFF = mavlink.MAV_LANDED_STATE_TAKEOFF
    LANDING = mavlink.MAV_LANDED_STATE_LANDING


Result = tuple[bool, str]


class VehicleSim:
    """Plant + controller + modes on simulated time (module docstring).

    ``heading`` is the initial yaw in radians from east, counter-clockwise (ENU).
    """

    def __init__(self, model: StubModel, *, physics_dt: float = 0.01,
                 offboard_timeout: float = 1.0, takeoff_altitude: float = 2.5,
                 land_speed: float = 0.5, land_disarm_delay: float = 1.0,
                 heading: float = 0.0) -> None:
        if not (physics_dt > 0 and math.isfinite(physics_dt)):
            raise ValueError(f"physics_dt must be a positive number of seconds, got {physics_dt}")
        if not (offboard_timeout > 0 and math.isfinite(offboard_timeout)):
            raise ValueError(f"offboard_timeout must be positive seconds, got {offboard_timeout}")
        self.model = model
        self.dt = float(physics_dt)
        self.offboard_timeout = float(offboard_timeout)
        self.takeoff_altitude = float(takeoff_altitude)
        self.land_speed = float(land_speed)
        self.land_disarm_delay = float(land_disarm_delay)
        self.t = 0.0
        self.x = model.initial_state(heading)
        self.u = np.zeros(len(model.input_names))
        self.controller = make_controller(model)
        self.armed = False
        self.mode = FlightMode.HOLD
        self.failsafe = False
        #: False (PX4): setpoint loss is a failsafe into HOLD at the current position. True
        #: (ArduCopter's GUIDED): the vehicle stops at the last position target and holds
        #: there, quietly; the autopilot's dialect still calls it its setpoint mode
        self.setpoint_loss_holds_in_mode = False
        self.messages: list[tuple[int, str]] = []
        self._offboard_sp: Setpoint | None = None
        self._offboard_t = -math.inf
        self._mode_sp = Setpoint.hold(self.position)
        self._ground_time = 0.0
        self._di_heading = heading
        self.controller.reset(self.x)

    # ---- state in a model-independent form (ENU) -----------------------------------------
    @property
    def aerial(self) -> bool:
        return self.model.aerial

    @property
    def position(self) -> np.ndarray:
        """(x east, y north, z up) in metres from home."""
        x = self.x
        if self.model.name == "quadrotor":
            return x[0:3].copy()
        return np.array([x[0], x[1], 0.0])

    @property
    def velocity(self) -> np.ndarray:
        """ENU velocity in m/s."""
        x, name = self.x, self.model.name
        if name == "quadrotor":
            return x[3:6].copy()
        if name == "double_integrator":
            return np.array([x[2], x[3], 0.0])
        speed = self.u[0]
        return np.array([speed * math.cos(x[2]), speed * math.sin(x[2]), 0.0])

    @property
    def attitude(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) in radians: forward-left-up body in ENU, yaw from east."""
        x, name = self.x, self.model.name
        if name == "quadrotor":
            return float(x[6]), float(x[7]), wrap_pi(float(x[8]))
        if name == "car":
            return 0.0, 0.0, wrap_pi(float(x[2]))
        return 0.0, 0.0, wrap_pi(self._di_heading)

    @property
    def body_rates(self) -> tuple[float, float, float]:
        """(p, q, r) in rad/s about forward-left-up body axes."""
        if self.model.name == "quadrotor":
            return float(self.x[9]), float(self.x[10]), float(self.x[11])
        if self.model.name == "car":
            return 0.0, 0.0, float(self.u[1])
        return 0.0, 0.0, 0.0

    @property
    def on_ground(self) -> bool:
        return not self.aerial or self.x[2] <= 1e-3

    @property
    def landed_state(self) -> LandedState:
        if not self.aerial:
            return LandedState.ON_GROUND
        if self.mode == FlightMode.TAKEOFF and self.armed:
            return LandedState.TAKEOFF
        if self.on_ground:
            return LandedState.ON_GROUND
        if self.mode == FlightMode.LAND:
            return LandedState.LANDING
        return LandedState.IN_AIR

    @property
    def throttle(self) -> float:
        """Fraction of full power in [0, 1] (for VFR_HUD)."""
        if not self.armed:
            return 0.0
        if self.model.name == "quadrotor":
            return min(max((self.u[0] + self.model.mass * self.model.g)
                           / (2.0 * self.model.mass * self.model.g), 0.0), 1.0)
        if self.model.name == "car":
            hi = self.model.bounds.get("speed", (0.0, 3.0))[1]
            return min(abs(self.u[0]) / hi, 1.0) if math.isfinite(hi) and hi > 0 else 0.0
        amax = self.model.bound("ax", 5.0)
        return min(float(np.hypot(*self.u)) / (amax * math.sqrt(2.0)), 1.0)

    @property
    def offboard_setpoint(self) -> Setpoint | None:
        return self._offboard_sp

    def _say(self, severity: Severity, text: str) -> None:
        self.messages.append((int(severity), text))

    def pop_messages(self) -> list[tuple[int, str]]:
        """Status messages since the last call, oldest first."""
        out, self.messages = self.messages, []
        return out

    # ---- commands -------------------------------------------------------------------------
    def arm(self) -> Result:
        if self.armed:
            return True, "already armed"
        self.armed = True
        self._ground_time = 0.0
        self.controller.reset(self.x)
        if self.mode in (FlightMode.HOLD, FlightMode.MISSION):
            self._enter_hold()
        self._say(Severity.INFO, "Armed")
        return True, "armed"

    def disarm(self, force: bool = False) -> Result:
        if not self.armed:
            return True, "already disarmed"
        if self.aerial and not self.on_ground and not force:
            self._say(Severity.CRITICAL, "Disarming denied: not landed")
            return False, "not landed"
        self.armed = False
        self._say(Severity.INFO, "Disarmed")
        if self.mode != FlightMode.HOLD:
            self.mode = FlightMode.HOLD
        self._enter_hold()
        return True, "disarmed"

    def set_mode(self, mode: FlightMode) -> Result:
        """Switch mode; TAKEOFF, LAND, RTL go through :meth:`takeoff`, :meth:`land`,
        :meth:`return_to_launch` with their defaults."""
        mode = FlightMode(mode)
        if mode == FlightMode.TAKEOFF:
            return self.takeoff()
        if mode == FlightMode.LAND:
            return self.land()
        if mode == FlightMode.RTL:
            return self.return_to_launch()
        if mode == FlightMode.OFFBOARD:
            if self._offboard_sp is None or self.t - self._offboard_t > self.offboard_timeout:
                self._say(Severity.CRITICAL, "Offboard denied: no setpoint stream")
                return False, "no recent offboard setpoint"
            self.failsafe = False
            if self.mode != FlightMode.OFFBOARD:
                self.controller.reset(self.x)
            self.mode = mode
            return True, "offboard"
        self.failsafe = False
        if self.mode != mode or mode == FlightMode.HOLD:
            self.mode = mode
            self._enter_hold()
        return True, mode.value.lower()

    def takeoff(self, altitude: float | None = None) -> Result:
        """Climb to ``altitude`` metres above home (default ``takeoff_altitude``)."""
        if not self.armed:
            self._say(Severity.CRITICAL, "Takeoff denied: disarmed")
            return False, "disarmed"
        self.failsafe = False
        if not self.aerial:
            self.mode = FlightMode.HOLD
            self._enter_hold()
            return True, "ground vehicle: takeoff has nothing to do"
        alt = self.takeoff_altitude if altitude is None or not math.isfinite(altitude) else altitude
        if alt <= 0.1:
            self._say(Severity.CRITICAL, "Takeoff denied: altitude must be > 0.1 m")
            return False, "takeoff altitude too low"
        p = self.position
        self._mode_sp = Setpoint.hold((p[0], p[1], alt))
        self.controller.reset(self.x)
        self.mode = FlightMode.TAKEOFF
        self._say(Severity.INFO, f"Takeoff to {alt:.1f} m")
        return True, "takeoff"

    def land(self) -> Result:
        self.failsafe = False
        if not self.aerial:
            self.mode = FlightMode.HOLD
            self._enter_hold()
            return True, "ground vehicle: stopped"
        p = self.position
        self._mode_sp = Setpoint(position=(p[0], p[1], math.nan),
                                 velocity=(0.0, 0.0, -self.land_speed))
        self._ground_time = 0.0
        self.mode = FlightMode.LAND
        return True, "land"

    def return_to_launch(self) -> Result:
        self.failsafe = False
        z = max(self.position[2], 1.0) if self.aerial else 0.0
        if self.aerial and self.on_ground:
            return self.land()
        self._mode_sp = Setpoint.hold((0.0, 0.0, z))
        self.mode = FlightMode.RTL
        self._say(Severity.INFO, "Returning to launch")
        return True, "rtl"

    def reposition(self, position: np.ndarray) -> Result:
        """HOLD at ``position`` (ENU; NaN z keeps the altitude)."""
        target = np.array(position, dtype=float)
        if not math.isfinite(target[2]):
            target[2] = self.position[2]
        if not self.aerial:
            target[2] = 0.0
        self.failsafe = False
        self.mode = FlightMode.HOLD
        self._mode_sp = Setpoint.hold(target)
        return True, "reposition"

    def set_setpoint(self, sp: Setpoint) -> None:
        """Receive an offboard setpoint (used while in OFFBOARD)."""
        self._offboard_sp = sp
        self._offboard_t = self.t

    @property
    def offboard_age(self) -> float:
        """Simulated seconds since the last offboard setpoint (inf if none yet)."""
        return self.t - self._offboard_t

    def _enter_hold(self) -> None:
        p = self.position
        if self.aerial and self.on_ground:
            p[2] = 0.0
        self._mode_sp = Setpoint.hold(p)
        self.controller.reset(self.x)

    def _hold_last_target(self) -> None:
        """HOLD at the last setpoint's position (its axes not given: where the vehicle is)."""
        p = self.position
        if self._offboard_sp is not None:
            target = self._offboard_sp.position
            p = np.where(np.isfinite(target), target, p)
        self.mode = FlightMode.HOLD
        self._mode_sp = Setpoint.hold(p)
        self.controller.reset(self.x)

    # ---- one physics step ---------------------------------------------------------------------
    def active_setpoint(self) -> Setpoint:
        if self.mode == FlightMode.OFFBOARD and self._offboard_sp is not None:
            return self._offboard_sp
        return self._mode_sp

    def step(self) -> None:
        """Advance ``dt`` seconds: failsafe check, control, plant, ground, mode progress."""
        if self.mode == FlightMode.OFFBOARD and self.offboard_age > self.offboard_timeout \
                and self.setpoint_loss_holds_in_mode:
            self._hold_last_target()
        elif self.mode == FlightMode.OFFBOARD and self.offboard_age > self.offboard_timeout:
            self.mode = FlightMode.HOLD
            self.failsafe = True
            self._enter_hold()
            self._say(Severity.WARNING,
                      f"Offboard lost: no setpoint for {self.offboard_timeout:g} s, holding")
        sp = self.active_setpoint()
        self.u = self._control(sp)
        self.x = np.asarray(self.model.plant.step(self.x, self.u, self.dt), dtype=float)
        self.t += self.dt
        if self.aerial:
            self._ground_contact()
        elif self.model.name == "double_integrator":
            v = self.x[2:4]
            if math.hypot(v[0], v[1]) > 0.05:
                self._di_heading = math.atan2(v[1], v[0])
        self._progress()

    def _control(self, sp: Setpoint) -> np.ndarray:
        m = self.model
        if m.name == "quadrotor":
            if not self.armed or (self.on_ground and not sp.wants_climb()):
                return np.array([-m.mass * m.g, 0.0, 0.0, 0.0])  # motors off / idle
            return self.controller.control(self.x, sp, self.dt)
        if not self.armed:
            if m.name == "car":
                return np.zeros(2)
            # a point mass with its motors off would coast for ever: brake it
            return self.controller.control(self.x, Setpoint(velocity=(0.0, 0.0, 0.0)), self.dt)
        return self.controller.control(self.x, sp, self.dt)

    def _ground_contact(self) -> None:
        x = self.x
        if x[2] < 0.0 or (x[2] <= 0.0 and x[5] <= 0.0):
            x[2] = 0.0
            x[3:6] = 0.0
            x[6:8] = 0.0
            x[9:12] = 0.0

    def _progress(self) -> None:
        if self.mode == FlightMode.TAKEOFF:
            target = self._mode_sp.position[2]
            if abs(self.x[2] - target) < 0.1 and abs(self.x[5]) < 0.3:
                self.mode = FlightMode.HOLD  # and keep holding the takeoff target
                self._say(Severity.INFO, "Takeoff complete")
        elif self.mode == FlightMode.LAND:
            if self.on_ground:
                self._ground_time += self.dt
                if self._ground_time >= self.land_disarm_delay:
                    self._say(Severity.INFO, "Landing detected")
                    self.armed = False
                    self._say(Severity.INFO, "Disarmed")
                    self.mode = FlightMode.HOLD
                    self._enter_hold()
            else:
                self._ground_time = 0.0
        elif self.mode == FlightMode.RTL:
            p, v = self.position, self.velocity
            if math.hypot(p[0], p[1]) < 0.3 and math.hypot(v[0], v[1]) < 0.3:
                if self.aerial:
                    self.land()
                else:
                    self.mode = FlightMode.HOLD
                    self._enter_hold()
