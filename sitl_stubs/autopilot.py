"""The MAVLink side of the stub vehicle: a PX4-like (or ArduCopter-like) autopilot around :class:`VehicleSim`.

:class:`StubVehicle` owns one pymavlink connection (MAVLink 2, system 1, component 1) and
one worker thread that does everything in turn: advance the physics to the simulated time
``speedup * wall time``, read and answer incoming messages, send the telemetry streams
that are due, then sleep until the next event. Other threads only read the state through
the properties (under a lock) or call the few command methods.

What a client sees (see docs in :mod:`sitl_stubs.vehicle` for the command line):

- HEARTBEAT at 1 Hz (MAV_AUTOPILOT_PX4, MAV_TYPE_QUADROTOR or MAV_TYPE_GROUND_ROVER,
  PX4 custom modes, MAV_MODE_FLAG_SAFETY_ARMED when armed).
- Streams (wall-clock rates, changeable with MAV_CMD_SET_MESSAGE_INTERVAL): SYS_STATUS,
  EXTENDED_SYS_STATE, GLOBAL_POSITION_INT, LOCAL_POSITION_NED, ATTITUDE, GPS_RAW_INT,
  VFR_HUD, HOME_POSITION, GPS_GLOBAL_ORIGIN, SYSTEM_TIME. ``time_boot_ms`` and
  ``time_usec`` are simulated time.
- Commands (COMMAND_LONG and COMMAND_INT), each answered by COMMAND_ACK: 400 arm/disarm
  (param2 = 21196 forces a disarm in the air), 22 takeoff (param7 altitude AMSL; NaN or 0
  -> MIS_TAKEOFF_ALT), 21 land, 20 return to launch, 176 DO_SET_MODE (PX4 main/sub mode
  in param2/param3; OFFBOARD without a recent setpoint: TEMPORARILY_REJECTED, as PX4),
  300 mission start, 17 loiter, 192 reposition (no position: hold where the vehicle is, as
  PX4's Pause from QGroundControl), 92 guided enable,
  511/510 set/get message interval, 512 request message, 520 autopilot capabilities,
  410 home position. Anything else: MAV_RESULT_UNSUPPORTED.
- SET_POSITION_TARGET_LOCAL_NED (frames LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED,
  BODY_OFFSET_NED) and SET_POSITION_TARGET_GLOBAL_INT; type_mask bits set = field ignored.
- Parameters (:mod:`sitl_stubs.parameters`): every one QGroundControl's setup pages read for
  a PX4 multicopter, at PX4's types, bytewise-encoded; the stub acts on MIS_TAKEOFF_ALT,
  COM_OF_LOSS_T and MPC_LAND_SPEED and keeps the rest (the failsafe choices NAV_DLL_ACT,
  COM_DLL_EXCEPT, COM_RCL_EXCEPT, COM_OBL_RC_ACT at PX4's defaults among them). MAVLink FTP
  requests are answered as by a vehicle with no files (:mod:`sitl_stubs.ftp`).
- ``autopilot="ardupilot"``: ArduCopter instead (:mod:`sitl_stubs.ardupilot_modes`):
  HEARTBEAT autopilot MAV_AUTOPILOT_ARDUPILOTMEGA with ArduCopter's mode numbers and base
  mode, its rules for modes, arming (GUIDED), take-off (param7 above home, in GUIDED),
  setpoints (GUIDED only, GUID_TIMEOUT hold), LAND / RTL / LOITER_UNLIM as mode changes,
  MISSION_START FAILED (no on-board mission), and ArduCopter's parameters (typed, C-cast).
- Missions: none on board (the mission server runs them): an upload of n > 0 mission items
  gets MISSION_ACK UNSUPPORTED, a download MISSION_COUNT 0. Fence and rally plans are taken
  and kept, as an autopilot keeps them for its failsafes (:mod:`sitl_stubs.onboard_plans`;
  ``stub.onboard.plans``); a clear MISSION_ACK ACCEPTED.
- STATUSTEXT for arming, takeoff, landing, refusals and the offboard failsafe
  ("Offboard lost: no setpoint for 1 s, holding").

Why one module of this size: it is one class, the stub's MAVLink face, and its sections (the
worker loop and streams, the telemetry messages, commands, setpoints, parameters, the
on-board mission refusals) all work on the same connection, lock and simulation inside the one
worker thread. The jobs with a life of their own already live beside it: the physics
(:mod:`sitl_stubs.sim`), the controllers (:mod:`sitl_stubs.control`), the frames
(:mod:`sitl_stubs.geo`) and the PX4 mode table (:mod:`sitl_stubs.px4_modes`). Cutting the
class into mixins would spread one object's state over several files without giving any part
a job of its own.
"""

from __future__ import annotations

import logging
import math
import os
import select
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink picks its dialect

import numpy as np
from pymavlink import mavutil

from sitl_stubs.ardupilot_modes import FLIGHT_SW_VERSION as ARDUCOPTER_SW_VERSION
from sitl_stubs.ardupilot_modes import ArduCopterDialect
from sitl_stubs.control import Setpoint
from sitl_stubs.ftp import reply as ftp_reply
from sitl_stubs.geo import LocalFrame, attitude_enu_to_ned, enu_to_ned, ned_to_enu, rates_flu_to_frd, yaw_ned_to_enu
from sitl_stubs.models import load_stub_model
from sitl_stubs.onboard_plans import KEPT_TYPES, OnboardPlans
from sitl_stubs.parameters import ardupilot_parameters, px4_parameters
from sitl_stubs.px4_modes import MANUAL_MAIN_MODES, custom_mode, decode_custom_mode, mode_from_px4
from sitl_stubs.sim import FlightMode, Severity, VehicleSim

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # pymavlink was imported before us
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect(mavutil.current_dialect)

mavlink = mavutil.mavlink
log = logging.getLogger("sitl_stubs")

#: PX4 SITL's default home (Zurich), used when none is given
DEFAULT_HOME = (47.397742, 8.545594, 488.0)

FORCE_DISARM_MAGIC = 21196
_INT32_MAX = 2**31 - 1

CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)

#: PX4 version reported in AUTOPILOT_VERSION: 1.15.0 release (major, minor, patch, type)
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255

#: the dialects the stub speaks: name -> HEARTBEAT.autopilot
AUTOPILOTS = {"px4": mavlink.MAV_AUTOPILOT_PX4, "ardupilot": mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA}

#: default stream periods in wall seconds, by message name
DEFAULT_STREAMS = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 0.5,
    "GLOBAL_POSITION_INT": 0.1,
    "LOCAL_POSITION_NED": 0.05,
    "ATTITUDE": 0.05,
    "GPS_RAW_INT": 0.5,
    "VFR_HUD": 0.25,
    "HOME_POSITION": 2.0,
    "GPS_GLOBAL_ORIGIN": 5.0,
    "SYSTEM_TIME": 1.0,
}

_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
            | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mavlink.MAV_SYS_STATUS_SENSOR_GPS
            | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
            | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | mavlink.MAV_SYS_STATUS_AHRS
            | mavlink.MAV_SYS_STATUS_PREARM_CHECK)

#: SET_POSITION_TARGET_* type_mask bits of the position, velocity and acceleration axes
_MASK_POS = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE, mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE,
             mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE)
_MASK_VEL = (mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE, mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE,
             mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
_MASK_ACC = (mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE, mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE,
             mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE)
_MASK_YAW = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
_MASK_YAW_RATE = mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE


def _normalize_url(url: str) -> str:
    """Accept MAVSDK-style ``udpin://host:port`` as well as pymavlink's ``udpin:host:port``."""
    if "://" in url:
        scheme, rest = url.split("://", 1)
        if rest.startswith(":"):
            rest = "0.0.0.0" + rest
        return f"{scheme}:{rest}"
    return url


def _int(value: float, default: int = 0) -> int:
    """A command parameter as an integer; NaN (parameter unused) gives ``default``."""
    return int(round(value)) if math.isfinite(value) else default


def _masked(values: Sequence[float], bits: Sequence[int], type_mask: int) -> list[float]:
    return [math.nan if type_mask & b else float(v) for v, b in zip(values, bits)]


class StubVehicle:
    """A simulated PX4-like vehicle on a MAVLink connection (module docstring).

    ``model``: quadrotor | car | double_integrator. ``mavlink_url``: a pymavlink connection
    string, e.g. ``udpin:127.0.0.1:14560`` (bind and answer whoever talks to it; MAVSDK
    then connects with ``udpout://127.0.0.1:14560``). ``home``: (lat deg, lon deg, alt m
    AMSL) of the local origin. ``speedup``: simulated seconds per wall second.
    ``scenario``: YAML file whose vehicle block sets the model parameters (default: the
    embedded ws1-<model>-phi1.yaml). ``offboard_timeout``: simulated seconds without
    setpoints before the offboard failsafe. ``heading_deg``: initial heading, degrees from
    north clockwise (default 90: facing east, the planner's yaw 0).
    """

    def __init__(self, model: str = "quadrotor", mavlink_url: str = "udpin:127.0.0.1:14560",
                 home: Sequence[float] = DEFAULT_HOME, speedup: float = 1.0, *,
                 scenario: str | Path | None = None, offboard_timeout: float = 1.0,
                 physics_rate: float = 100.0, heading_deg: float = 90.0,
                 takeoff_altitude: float = 2.5, system_id: int = 1,
                 component_id: int = 1, autopilot: str = "px4") -> None:
        if not (speedup > 0 and math.isfinite(speedup)):
            raise ValueError(f"speedup must be a positive number, got {speedup}")
        if not (physics_rate > 0 and math.isfinite(physics_rate)):
            raise ValueError(f"physics_rate must be a positive number of Hz, got {physics_rate}")
        if len(home) != 3:
            raise ValueError(f"home must be (lat, lon, alt), got {home!r}")
        if autopilot not in AUTOPILOTS:
            raise ValueError(f"autopilot must be one of {', '.join(AUTOPILOTS)}, got {autopilot!r}")
        self.model_name = model
        self.url = _normalize_url(mavlink_url)
        self.speedup = float(speedup)
        self.frame = LocalFrame(*home)
        self.system_id = int(system_id)
        self.component_id = int(component_id)
        stub_model = load_stub_model(model, scenario)
        self.sim = VehicleSim(stub_model, physics_dt=1.0 / physics_rate,
                              offboard_timeout=offboard_timeout,
                              takeoff_altitude=takeoff_altitude,
                              heading=yaw_ned_to_enu(math.radians(heading_deg)))
        self.mav_type = (mavlink.MAV_TYPE_QUADROTOR if stub_model.aerial
                         else mavlink.MAV_TYPE_GROUND_ROVER)
        self.autopilot = autopilot
        #: HEARTBEAT.autopilot (a test may set another to play an autopilot the server does not fly)
        self.mav_autopilot = AUTOPILOTS[autopilot]
        self._ardu = ArduCopterDialect(self.sim) if autopilot == "ardupilot" else None
        self.onboard = OnboardPlans()  # fence and rally uploads (the mission server's push)
        self._params = (ardupilot_parameters if self._ardu is not None else px4_parameters)(self.sim, self.system_id)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn = None
        self._periods = dict(DEFAULT_STREAMS)
        self._next_due: dict[str, float] = {}
        self._statustext_id = 0
        self._warned_frames: set[int] = set()
        self._lagging_warned = False
        self._last_status: tuple | None = None
        self._clients = 0
        self.error: BaseException | None = None

    # ---- lifecycle --------------------------------------------------------------------------
    def start(self) -> StubVehicle:
        """Open the connection and start the worker thread. Raises OSError if the address
        cannot be bound."""
        if self._thread is not None:
            raise RuntimeError("the stub vehicle is already running")
        self._conn = mavutil.mavlink_connection(
            self.url, source_system=self.system_id, source_component=self.component_id,
            udp_timeout=10)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="stub-vehicle", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the worker thread and close the connection (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> StubVehicle:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ---- true state (thread-safe snapshots) ---------------------------------------------------
    @property
    def sim_time(self) -> float:
        """Simulated seconds since boot."""
        with self._lock:
            return self.sim.t

    @property
    def armed(self) -> bool:
        with self._lock:
            return self.sim.armed

    @property
    def mode(self) -> str:
        """HOLD, OFFBOARD, MISSION, TAKEOFF, LAND or RTL (the simulation's mode, either dialect)."""
        with self._lock:
            return self.sim.mode.value

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode now (PX4 main/sub bytes, or the ArduCopter mode number)."""
        with self._lock:
            return self._ardu.custom_mode() if self._ardu is not None else custom_mode(self.sim.mode)

    @property
    def failsafe(self) -> bool:
        """True after the offboard failsafe, until the next mode command."""
        with self._lock:
            return self.sim.failsafe

    @property
    def position_ned(self) -> np.ndarray:
        """True (north, east, down) in metres from home."""
        with self._lock:
            return enu_to_ned(self.sim.position)

    @property
    def velocity_ned(self) -> np.ndarray:
        with self._lock:
            return enu_to_ned(self.sim.velocity)

    @property
    def attitude_ned(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) radians, forward-right-down body in NED."""
        with self._lock:
            return attitude_enu_to_ned(*self.sim.attitude)

    @property
    def state(self) -> np.ndarray:
        """Copy of the plant state (ENU, in the order of :attr:`state_names`)."""
        with self._lock:
            return self.sim.x.copy()

    @property
    def state_names(self) -> tuple[str, ...]:
        return self.sim.model.state_names

    @property
    def global_position(self) -> tuple[float, float, float]:
        """(lat deg, lon deg, alt m AMSL)."""
        n, e, d = self.position_ned
        return self.frame.to_global(n, e, d)

    # ---- worker ------------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # keep the reason for the owner, then stop
            self.error = exc
            log.exception("stub vehicle stopped on an error")

    def _loop(self) -> None:
        wall0 = time.monotonic()
        with self._lock:
            sim0 = self.sim.t
        dt = self.sim.dt
        max_lag = 0.25  # wall seconds the physics may fall behind before time is dropped
        for name in self._periods:
            self._next_due[name] = wall0
        while not self._stop.is_set():
            now = time.monotonic()
            with self._lock:
                target = sim0 + (now - wall0) * self.speedup
                while self.sim.t + 0.5 * dt <= target:
                    self.sim.step()
                    if time.monotonic() - now > max_lag:
                        break
                if target - self.sim.t > max_lag * self.speedup:
                    if not self._lagging_warned:
                        log.warning("physics cannot keep up with speedup %g; simulated time "
                                    "now runs slower", self.speedup)
                        self._lagging_warned = True
                    wall0, sim0 = time.monotonic(), self.sim.t
                messages = self.sim.pop_messages()
            for severity, text in messages:
                self._send_statustext(severity, text)
            self._receive()
            now = time.monotonic()
            with self._lock:
                status = (self.sim.armed, self.sim.mode)
            if status != self._last_status:  # tell clients about arm/mode changes at once
                self._last_status = status
                self._next_due["HEARTBEAT"] = now
            self._send_streams(now)
            next_physics = wall0 + (self.sim.t + dt - sim0) / self.speedup
            next_stream = min(self._next_due.values(), default=now + 0.05)
            wait = min(next_physics, next_stream) - time.monotonic()
            wait = min(max(wait, 0.0), 0.02)
            try:
                select.select([self._conn.fd], [], [], wait)
            except (OSError, ValueError):
                time.sleep(wait)

    def _receive(self) -> None:
        for _ in range(200):
            msg = self._conn.recv_msg()
            if msg is None:
                break
            try:
                self._dispatch(msg)
            except Exception:  # one bad message must not kill the vehicle
                log.exception("while handling %s", msg.get_type())
        # a udpin link answers every address it has heard from: greet a new one at once
        clients = len(getattr(self._conn, "clients", ()))
        if clients > self._clients:
            self._next_due["HEARTBEAT"] = time.monotonic()
        self._clients = clients

    # ---- sending ----------------------------------------------------------------------------
    def _send(self, msg) -> None:
        self._conn.mav.send(msg)

    def _send_statustext(self, severity: int, text: str) -> None:
        data = text.encode("utf-8")
        if len(data) <= 50:
            self._send(self._conn.mav.statustext_encode(severity, data))
            return
        self._statustext_id = self._statustext_id % 65535 + 1
        for seq, start in enumerate(range(0, len(data), 50)):
            self._send(self._conn.mav.statustext_encode(
                severity, data[start:start + 50], id=self._statustext_id, chunk_seq=seq))

    def _send_streams(self, now: float) -> None:
        for name, period in self._periods.items():
            if period is None or period <= 0:
                continue
            due = self._next_due.get(name, now)
            if now >= due:
                self._send_message(name)
                # keep the phase, but never queue a burst after a stall
                self._next_due[name] = max(due + period, now)

    def _send_message(self, name: str) -> bool:
        """Send one message by name; False if the stub has no such message."""
        builder = getattr(self, f"_msg_{name.lower()}", None)
        if builder is None:
            return False
        with self._lock:
            msg = builder()
        self._send(msg)
        return True

    def _time_boot_ms(self) -> int:
        return int(self.sim.t * 1000.0) & 0xFFFFFFFF

    def _msg_heartbeat(self):
        s = self.sim
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if s.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if s.mode == FlightMode.OFFBOARD:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        else:
            base |= (mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
                     | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)
        status = mavlink.MAV_STATE_ACTIVE if s.armed else mavlink.MAV_STATE_STANDBY
        if self._ardu is not None:
            return self._conn.mav.heartbeat_encode(self.mav_type, self.mav_autopilot, self._ardu.base_mode(),
                                                   self._ardu.custom_mode(), status)
        return self._conn.mav.heartbeat_encode(self.mav_type, self.mav_autopilot, base,
                                               custom_mode(s.mode), status)

    def _msg_sys_status(self):
        return self._conn.mav.sys_status_encode(
            _SENSORS, _SENSORS, _SENSORS, 100, 16800, -1, 100, 0, 0, 0, 0, 0, 0)

    def _msg_extended_sys_state(self):
        return self._conn.mav.extended_sys_state_encode(
            mavlink.MAV_VTOL_STATE_UNDEFINED, int(self.sim.landed_state))

    def _global(self):
        n, e, d = enu_to_ned(self.sim.position)
        return self.frame.to_global(n, e, d), (n, e, d)

    def _msg_global_position_int(self):
        (lat, lon, alt), (_, _, d) = self._global()
        vn, ve, vd = enu_to_ned(self.sim.velocity)
        yaw = attitude_enu_to_ned(*self.sim.attitude)[2]
        hdg = int(round(math.degrees(yaw) * 100.0)) % 36000
        return self._conn.mav.global_position_int_encode(
            self._time_boot_ms(), int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round(alt * 1000.0)), int(round(-d * 1000.0)),
            int(round(vn * 100.0)), int(round(ve * 100.0)), int(round(vd * 100.0)), hdg)

    def _msg_local_position_ned(self):
        n, e, d = enu_to_ned(self.sim.position)
        vn, ve, vd = enu_to_ned(self.sim.velocity)
        return self._conn.mav.local_position_ned_encode(self._time_boot_ms(), n, e, d, vn, ve, vd)

    def _msg_attitude(self):
        roll, pitch, yaw = attitude_enu_to_ned(*self.sim.attitude)
        p, q, r = rates_flu_to_frd(*self.sim.body_rates)
        return self._conn.mav.attitude_encode(self._time_boot_ms(), roll, pitch, yaw, p, q, r)

    def _msg_gps_raw_int(self):
        (lat, lon, alt), _ = self._global()
        vn, ve, _ = enu_to_ned(self.sim.velocity)
        speed = math.hypot(vn, ve)
        cog = int(round(math.degrees(math.atan2(ve, vn)) * 100.0)) % 36000 if speed > 0.1 else 65535
        return self._conn.mav.gps_raw_int_encode(
            int(self.sim.t * 1e6), mavlink.GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)),
            int(round(lon * 1e7)), int(round(alt * 1000.0)), 80, 120,
            int(round(speed * 100.0)), cog, 14)

    def _msg_vfr_hud(self):
        (_, _, alt), _ = self._global()
        vn, ve, vd = enu_to_ned(self.sim.velocity)
        yaw = attitude_enu_to_ned(*self.sim.attitude)[2]
        speed = math.hypot(vn, ve)
        return self._conn.mav.vfr_hud_encode(speed, speed, int(round(math.degrees(yaw))) % 360,
                                             int(round(100 * self.sim.throttle)), alt, -vd)

    def _msg_home_position(self):
        f = self.frame
        return self._conn.mav.home_position_encode(
            int(round(f.home_lat * 1e7)), int(round(f.home_lon * 1e7)),
            int(round(f.home_alt * 1000.0)), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            int(self.sim.t * 1e6))

    def _msg_gps_global_origin(self):
        f = self.frame
        return self._conn.mav.gps_global_origin_encode(
            int(round(f.home_lat * 1e7)), int(round(f.home_lon * 1e7)),
            int(round(f.home_alt * 1000.0)), int(self.sim.t * 1e6))

    def _msg_system_time(self):
        return self._conn.mav.system_time_encode(int(time.time() * 1e6), self._time_boot_ms())

    def _msg_autopilot_version(self):
        uid = 0x5354554200000000 | (self.system_id << 8) | self.component_id  # "STUB"
        version = FLIGHT_SW_VERSION if self._ardu is None else ARDUCOPTER_SW_VERSION
        return self._conn.mav.autopilot_version_encode(
            CAPABILITIES | self._params.capability, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid)

    # ---- receiving --------------------------------------------------------------------------
    def _for_me(self, msg, component: bool = True) -> bool:
        ts = getattr(msg, "target_system", 0)
        if ts not in (0, self.system_id):
            return False
        if component:
            tc = getattr(msg, "target_component", 0)
            return tc in (0, self.component_id)
        return True

    def _dispatch(self, msg) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA" or msg.get_srcSystem() == self.system_id and \
                msg.get_srcComponent() == self.component_id:
            return
        handler = getattr(self, f"_on_{kind.lower()}", None)
        if handler is not None:
            handler(msg)

    def _ack(self, msg, command: int, result: int) -> None:
        self._send(self._conn.mav.command_ack_encode(
            command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_command_long(self, msg) -> None:
        if not self._for_me(msg):
            return
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                  msg.param7]
        self._command(msg, msg.command, params, None)

    def _on_command_int(self, msg) -> None:
        if not self._for_me(msg):
            return
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z]
        self._command(msg, msg.command, params, msg.frame)

    def _command(self, msg, cmd: int, p: list, frame: int | None) -> None:
        R = mavlink
        result = R.MAV_RESULT_UNSUPPORTED
        after: Callable[[], None] | None = None
        with self._lock:
            s = self.sim
            ardu = self._ardu.command(cmd, p) if self._ardu is not None else None
            if ardu is not None:
                result = ardu
            elif cmd == R.MAV_CMD_COMPONENT_ARM_DISARM:
                if p[0] >= 0.5:
                    ok, _ = s.arm()
                else:
                    ok, _ = s.disarm(force=_int(p[1]) == FORCE_DISARM_MAGIC)
                result = R.MAV_RESULT_ACCEPTED if ok else R.MAV_RESULT_DENIED
            elif cmd == R.MAV_CMD_NAV_TAKEOFF:
                alt = None
                if math.isfinite(p[6]) and p[6] != 0.0:
                    alt = p[6] - self.frame.home_alt
                ok, _ = s.takeoff(alt)
                result = R.MAV_RESULT_ACCEPTED if ok else R.MAV_RESULT_DENIED
            elif cmd == R.MAV_CMD_NAV_LAND:
                ok, _ = s.land()
                result = R.MAV_RESULT_ACCEPTED if ok else R.MAV_RESULT_DENIED
            elif cmd == R.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                ok, _ = s.return_to_launch()
                result = R.MAV_RESULT_ACCEPTED if ok else R.MAV_RESULT_DENIED
            elif cmd == R.MAV_CMD_DO_SET_MODE:
                result = self._set_mode_px4(_int(p[0]), _int(p[1]), _int(p[2]))
            elif cmd == R.MAV_CMD_MISSION_START:
                ok, _ = s.set_mode(FlightMode.MISSION)
                result = R.MAV_RESULT_ACCEPTED
            elif cmd == R.MAV_CMD_NAV_LOITER_UNLIM:
                s.set_mode(FlightMode.HOLD)
                result = R.MAV_RESULT_ACCEPTED
            elif cmd == R.MAV_CMD_NAV_GUIDED_ENABLE:
                ok, _ = s.set_mode(FlightMode.OFFBOARD if p[0] > 0.5 else FlightMode.HOLD)
                result = R.MAV_RESULT_ACCEPTED if ok else R.MAV_RESULT_DENIED
            elif cmd == R.MAV_CMD_DO_REPOSITION:
                result = self._reposition(p, frame)
            elif cmd == R.MAV_CMD_SET_MESSAGE_INTERVAL:
                result = self._set_interval(_int(p[0], -1), p[1])
            elif cmd == R.MAV_CMD_GET_MESSAGE_INTERVAL:
                name = self._message_name(_int(p[0], -1))
                if name is not None:
                    period = self._periods.get(name)
                    us = -1 if not period else int(period * 1e6)
                    mid = _int(p[0])
                    reply = self._conn.mav.message_interval_encode(mid, us)
                    after = lambda: self._send(reply)  # noqa: E731
                    result = R.MAV_RESULT_ACCEPTED
            elif cmd == R.MAV_CMD_REQUEST_MESSAGE:
                name = self._message_name(_int(p[0], -1))
                if name is not None and hasattr(self, f"_msg_{name.lower()}"):
                    result = R.MAV_RESULT_ACCEPTED
                    after = lambda: self._send_message(name)  # noqa: E731
            elif cmd == R.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
                result = R.MAV_RESULT_ACCEPTED
                after = lambda: self._send_message("AUTOPILOT_VERSION")  # noqa: E731
            elif cmd == R.MAV_CMD_GET_HOME_POSITION:
                result = R.MAV_RESULT_ACCEPTED
                after = lambda: self._send_message("HOME_POSITION")  # noqa: E731
            messages = s.pop_messages()
        log.debug("command %d %s -> result %d", cmd, [round(v, 3) for v in p], result)
        self._ack(msg, cmd, result)
        if after is not None:
            after()
        for severity, text in messages:
            self._send_statustext(severity, text)

    def _set_mode_px4(self, base: int, main: int, sub: int) -> int:
        R = mavlink
        if not base & R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self.sim.messages.append((int(Severity.WARNING),
                                      "Only PX4 custom modes are supported"))
            return R.MAV_RESULT_UNSUPPORTED
        if main in MANUAL_MAIN_MODES:
            self.sim.messages.append((int(Severity.CRITICAL),
                                      f"{MANUAL_MAIN_MODES[main]} needs a pilot: denied"))
            return R.MAV_RESULT_DENIED
        mode = mode_from_px4(main, sub)
        if mode is None:
            return R.MAV_RESULT_UNSUPPORTED
        ok, _ = self.sim.set_mode(mode)
        if ok:
            return R.MAV_RESULT_ACCEPTED
        # PX4 answers a mode its checks refuse now (OFFBOARD without a setpoint stream) so
        return R.MAV_RESULT_TEMPORARILY_REJECTED if mode == FlightMode.OFFBOARD else R.MAV_RESULT_DENIED

    def _reposition(self, p: list, frame: int | None) -> int:
        R = mavlink
        if frame is None:  # COMMAND_LONG: degrees, altitude AMSL
            lat, lon, alt = p[4], p[5], p[6]
            frame = R.MAV_FRAME_GLOBAL
        elif int(p[4]) in (0, _INT32_MAX) and int(p[5]) in (0, _INT32_MAX):
            lat, lon, alt = math.nan, math.nan, p[6]
        else:
            lat, lon, alt = p[4] / 1e7, p[5] / 1e7, p[6]
        if frame in (R.MAV_FRAME_GLOBAL_RELATIVE_ALT, R.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            alt = alt + self.frame.home_alt if math.isfinite(alt) else alt
        if math.isfinite(lat) and math.isfinite(lon):
            n, e, d = self.frame.to_local(lat, lon, alt if math.isfinite(alt) else math.nan)
        else:  # PX4: no position (NaN, or 0/INT32_MAX in COMMAND_INT) holds where the vehicle is
            n, e, _ = enu_to_ned(self.sim.position)
            d = self.frame.home_alt - alt if math.isfinite(alt) else math.nan
        target = ned_to_enu((n, e, d))
        ok, _ = self.sim.reposition(target)
        return R.MAV_RESULT_ACCEPTED if ok else R.MAV_RESULT_DENIED

    @staticmethod
    def _message_name(msg_id: int) -> str | None:
        cls = mavlink.mavlink_map.get(msg_id)
        return None if cls is None else cls.msgname

    def _set_interval(self, msg_id: int, interval_us: float) -> int:
        R = mavlink
        name = self._message_name(msg_id)
        if name is None or not hasattr(self, f"_msg_{name.lower()}") or name == "AUTOPILOT_VERSION":
            return R.MAV_RESULT_UNSUPPORTED
        if name == "HEARTBEAT":
            return R.MAV_RESULT_DENIED
        if interval_us == -1:
            self._periods[name] = None
        elif interval_us == 0:
            self._periods[name] = DEFAULT_STREAMS.get(name)
        elif interval_us > 0:
            self._periods[name] = max(interval_us / 1e6, 0.005)
            self._next_due[name] = time.monotonic()
        else:
            return R.MAV_RESULT_DENIED
        return R.MAV_RESULT_ACCEPTED

    def _on_set_mode(self, msg) -> None:
        if not self._for_me(msg, component=False):
            return
        main, sub = decode_custom_mode(msg.custom_mode)
        with self._lock:
            if self._ardu is not None:
                self._ardu.set_mode(msg.base_mode, int(msg.custom_mode))
            else:
                self._set_mode_px4(msg.base_mode, main, sub)

    def _on_set_position_target_local_ned(self, msg) -> None:
        if not self._for_me(msg):
            return
        m, R = msg.type_mask, mavlink
        pos = _masked((msg.x, msg.y, msg.z), _MASK_POS, m)
        vel = _masked((msg.vx, msg.vy, msg.vz), _MASK_VEL, m)
        acc = _masked((msg.afx, msg.afy, msg.afz), _MASK_ACC, m)
        yaw = math.nan if m & _MASK_YAW else msg.yaw
        yaw_rate = math.nan if m & _MASK_YAW_RATE else msg.yaw_rate
        frame = msg.coordinate_frame
        with self._lock:
            cur = enu_to_ned(self.sim.position)
            heading = attitude_enu_to_ned(*self.sim.attitude)[2]
            if frame == R.MAV_FRAME_LOCAL_NED:
                pass
            elif frame == R.MAV_FRAME_LOCAL_OFFSET_NED:
                pos = [c + o for c, o in zip(cur, pos)]
            elif frame in (R.MAV_FRAME_BODY_NED, R.MAV_FRAME_BODY_OFFSET_NED, R.MAV_FRAME_BODY_FRD):
                c, s = math.cos(heading), math.sin(heading)
                rot = lambda v: [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]  # noqa: E731
                vel, acc = rot(vel), rot(acc)
                if frame != R.MAV_FRAME_BODY_NED:
                    pos = [a + b for a, b in zip(cur, rot(pos))]
            else:
                if frame not in self._warned_frames:
                    self._warned_frames.add(frame)
                    self.sim.messages.append((int(Severity.WARNING),
                                              f"Setpoint frame {frame} unsupported"))
                return
            self._take_setpoint(self._setpoint_from_ned(pos, vel, acc, yaw, yaw_rate))

    def _on_set_position_target_global_int(self, msg) -> None:
        if not self._for_me(msg):
            return
        m, R = msg.type_mask, mavlink
        lat, lon, alt = msg.lat_int / 1e7, msg.lon_int / 1e7, msg.alt
        if msg.coordinate_frame in (R.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                    R.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                    R.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
                                    R.MAV_FRAME_GLOBAL_TERRAIN_ALT):
            alt += self.frame.home_alt
        n, e, d = self.frame.to_local(lat, lon, alt)
        pos = _masked((n, e, d), _MASK_POS, m)
        vel = _masked((msg.vx, msg.vy, msg.vz), _MASK_VEL, m)
        acc = _masked((msg.afx, msg.afy, msg.afz), _MASK_ACC, m)
        yaw = math.nan if m & _MASK_YAW else msg.yaw
        yaw_rate = math.nan if m & _MASK_YAW_RATE else msg.yaw_rate
        with self._lock:
            self._take_setpoint(self._setpoint_from_ned(pos, vel, acc, yaw, yaw_rate))

    def _take_setpoint(self, sp: Setpoint) -> None:
        """PX4: every setpoint is kept (OFFBOARD flies it); ArduCopter: only in GUIDED."""
        if self._ardu is not None:
            self._ardu.setpoint(sp)
        else:
            self.sim.set_setpoint(sp)

    def _setpoint_from_ned(self, pos, vel, acc, yaw: float, yaw_rate: float) -> Setpoint:
        pos_enu = ned_to_enu(pos)
        if not self.sim.aerial:
            pos_enu[2] = math.nan
        return Setpoint(position=pos_enu, velocity=ned_to_enu(vel),
                        acceleration=ned_to_enu(acc),
                        yaw=yaw_ned_to_enu(yaw) if math.isfinite(yaw) else math.nan,
                        yaw_rate=-yaw_rate if math.isfinite(yaw_rate) else math.nan)

    # parameters
    def _param_value(self, index: int):
        prm = self._params[index]
        return self._conn.mav.param_value_encode(
            prm.name.encode("ascii"), self._params.wire_value(index), prm.ptype, len(self._params), index)

    def _on_param_request_list(self, msg) -> None:
        if not self._for_me(msg):
            return
        for i in range(len(self._params)):
            self._send(self._param_value(i))

    def _on_param_request_read(self, msg) -> None:
        if not self._for_me(msg):
            return
        i = self._params.find(msg.param_id, msg.param_index)
        if i is not None:
            self._send(self._param_value(i))

    def _on_param_set(self, msg) -> None:
        if not self._for_me(msg):
            return
        i = self._params.find(msg.param_id, -1)
        if i is None:
            return
        with self._lock:
            taken = self._params.set(i, float(msg.param_value), self.sim)
        if taken:
            self._send(self._param_value(i))

    def _on_file_transfer_protocol(self, msg) -> None:
        """MAVLink FTP: the stub has no files (:func:`sitl_stubs.ftp.reply`)."""
        if not self._for_me(msg):
            return
        payload = ftp_reply(bytes(msg.payload))
        if payload is not None:
            self._send(self._conn.mav.file_transfer_protocol_encode(
                0, msg.get_srcSystem(), msg.get_srcComponent(), list(payload)))

    # missions: none on board; fence and rally kept (sitl_stubs.onboard_plans)
    def _on_mission_request_list(self, msg) -> None:
        if not self._for_me(msg):
            return
        t = getattr(msg, "mission_type", mavlink.MAV_MISSION_TYPE_MISSION)
        self._send(self._conn.mav.mission_count_encode(
            msg.get_srcSystem(), msg.get_srcComponent(), len(self.onboard.plans.get(t, [])), t))

    def _mission_ack(self, msg, result: int) -> None:
        self._send(self._conn.mav.mission_ack_encode(
            msg.get_srcSystem(), msg.get_srcComponent(), result,
            getattr(msg, "mission_type", mavlink.MAV_MISSION_TYPE_MISSION)))

    def _on_mission_count(self, msg) -> None:
        if not self._for_me(msg):
            return
        if getattr(msg, "mission_type", 0) in KEPT_TYPES:
            for m in self.onboard.count(msg):
                self._send(m)
        elif msg.count == 0:
            self._mission_ack(msg, mavlink.MAV_MISSION_ACCEPTED)
        else:
            self._send_statustext(int(Severity.WARNING),
                                  "No onboard missions: the mission server flies them")
            self._mission_ack(msg, mavlink.MAV_MISSION_UNSUPPORTED)

    def _on_mission_item_int(self, msg) -> None:
        if self._for_me(msg):
            if getattr(msg, "mission_type", 0) in KEPT_TYPES:
                for m in self.onboard.item(msg):
                    self._send(m)
            else:
                self._mission_ack(msg, mavlink.MAV_MISSION_ERROR)

    def _on_mission_clear_all(self, msg) -> None:
        if self._for_me(msg):
            t = getattr(msg, "mission_type", mavlink.MAV_MISSION_TYPE_MISSION)
            for k in self.onboard.plans:
                if t in (k, mavlink.MAV_MISSION_TYPE_ALL):
                    self.onboard.plans[k] = []
            self._mission_ack(msg, mavlink.MAV_MISSION_ACCEPTED)

    def _on_mission_request_int(self, msg) -> None:
        if self._for_me(msg):
            for m in self.onboard.request(msg):
                self._send(m)

    _on_mission_request = _on_mission_request_int

    def _on_timesync(self, msg) -> None:
        if msg.tc1 == 0:
            self._send(self._conn.mav.timesync_encode(time.monotonic_ns(), msg.ts1))
