"""The stub's parameters: what a PX4 and an ArduCopter report, and how each puts them on the wire.

**Which parameters.** QGroundControl reads many parameters without checking that they exist: its
Vehicle Setup pages ask for them when the vehicle connects (each page's "setup complete" check),
when the Setup summary is shown and when a page is opened, and every name it asks for that the
vehicle lacks ends in one popup, "Parameters are missing from firmware ... Missing params: 1:NAME".
Each table below holds every parameter that QGC 4.4 (v4.4.3) reads that way for a multicopter
(``src/AutoPilotPlugins/PX4`` and ``APM``: the components' ``setupComplete``, the summaries and
pages, ``FactPanelController.getParameterFact(-1, NAME)`` without ``false``), at the autopilot's
own type and default, with the values that make each page count as set up (an airframe, calibrated
sensors, MAVLink-only manual control on PX4, a battery), so that QGC neither complains of missing
parameters nor sends the user to Setup. ArduCopter reports no ``MNT1_TYPE``: QGC then shows no
Camera page (the stub has no gimbal), as for a real copter without a mount.

Most are reported and kept, not acted on; the stub acts on take-off altitude, offboard / guided
timeout and landing speed (``apply``).

**Encoding** (MAVLink parameter protocol). ``PARAM_VALUE.param_value`` is a float on the wire. PX4
copies an integer's bytes into it (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE), ArduPilot sends
the number converted to a float (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST); QGC and MAVSDK
decode each autopilot's way, so an INT32 4001 is the float with bits 0x00000FA1 from PX4 and 4001.0
from ArduPilot. A PARAM_SET arrives in the same encoding and is echoed by a PARAM_VALUE.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from pymavlink import mavutil

from sitl_stubs.sim import VehicleSim

mavlink = mavutil.mavlink

INT8, INT16, INT32 = mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_INT32
UINT8, UINT16, UINT32 = mavlink.MAV_PARAM_TYPE_UINT8, mavlink.MAV_PARAM_TYPE_UINT16, mavlink.MAV_PARAM_TYPE_UINT32
REAL32 = mavlink.MAV_PARAM_TYPE_REAL32

#: struct format of each integer type's bytes at the start of the 4-byte field (bytewise encoding)
_INT_FORMATS = {INT8: "<b", UINT8: "<B", INT16: "<h", UINT16: "<H", INT32: "<i", UINT32: "<I"}


def _keep(sim: VehicleSim, value: float) -> None:
    """A parameter the stub reports and stores but does not act on."""


@dataclass
class Parameter:
    """One parameter: its name, value (a float holding the number), MAV_PARAM_TYPE and effect."""

    name: str
    value: float
    ptype: int = REAL32
    apply: Callable[[VehicleSim, float], None] = _keep


def encode_value(value: float, ptype: int, bytewise: bool) -> float:
    """``param_value`` of a parameter: the integer's bytes (``bytewise``) or the number as a float."""
    fmt = _INT_FORMATS.get(ptype)
    if fmt is None or not bytewise:
        return float(value)
    raw = struct.pack(fmt, int(round(value))).ljust(4, b"\x00")
    return struct.unpack("<f", raw)[0]


def decode_value(wire: float, ptype: int, bytewise: bool) -> float:
    """The number a ``param_value`` of type ``ptype`` carries (the inverse of :func:`encode_value`)."""
    fmt = _INT_FORMATS.get(ptype)
    if fmt is None or not bytewise:
        return float(wire)
    raw = struct.pack("<f", wire)
    return float(struct.unpack(fmt, raw[: struct.calcsize(fmt)])[0])


class ParameterTable:
    """The parameters of one autopilot, indexed 0..n-1 in a fixed order."""

    def __init__(self, params: Iterable[Parameter], bytewise: bool) -> None:
        self.params = list(params)
        self.bytewise = bool(bytewise)
        self._index = {p.name: i for i, p in enumerate(self.params)}
        if len(self._index) != len(self.params):
            raise ValueError("duplicate parameter names")

    def __len__(self) -> int:
        return len(self.params)

    @property
    def capability(self) -> int:
        """The MAV_PROTOCOL_CAPABILITY bit that announces this table's encoding (AUTOPILOT_VERSION)."""
        return (mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE if self.bytewise
                else mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)

    def __getitem__(self, index: int) -> Parameter:
        return self.params[index]

    def index_of(self, name: str) -> int | None:
        return self._index.get(name)

    def find(self, param_id: bytes | str, index: int) -> int | None:
        """The index a PARAM_REQUEST_READ / PARAM_SET names: ``index`` when >= 0, else ``param_id``."""
        if index >= 0:
            return index if index < len(self.params) else None
        name = param_id.decode("ascii", "replace") if isinstance(param_id, bytes) else param_id
        return self._index.get(name.rstrip("\x00"))

    def wire_value(self, index: int) -> float:
        p = self.params[index]
        return encode_value(p.value, p.ptype, self.bytewise)

    def set(self, index: int, wire: float, sim: VehicleSim) -> bool:
        """Take a PARAM_SET's ``param_value`` for parameter ``index``; False when it is no number."""
        p = self.params[index]
        value = decode_value(wire, p.ptype, self.bytewise)
        if not math.isfinite(value):
            return False
        p.apply(sim, value)
        p.value = value
        return True


# ------------------------------------------------------------------------------------------ PX4
def px4_parameters(sim: VehicleSim, system_id: int = 1) -> ParameterTable:
    """PX4 v1.15's names, types and defaults (bytewise encoding)."""
    f, i = REAL32, INT32
    rc = [Parameter(f"RC{n}_{k}", v, f) for n in range(1, 9)
          for k, v in (("MIN", 1000.0), ("MAX", 2000.0), ("TRIM", 1500.0), ("REV", 1.0), ("DZ", 10.0))]
    switches = ("ARM_SW", "GEAR_SW", "KILL_SW", "LOITER_SW", "OFFB_SW", "RETURN_SW")
    thresholds = ("ARMSWITCH_TH", "GEAR_TH", "KILLSWITCH_TH", "LOITER_TH", "OFFB_TH", "RETURN_TH")
    gains = (("MC_ROLLRATE_K", 1.0), ("MC_PITCHRATE_K", 1.0), ("MC_YAWRATE_K", 1.0),
             ("MC_ROLLRATE_P", 0.15), ("MC_PITCHRATE_P", 0.15), ("MC_YAWRATE_P", 0.2),
             ("MC_ROLLRATE_I", 0.2), ("MC_PITCHRATE_I", 0.2), ("MC_YAWRATE_I", 0.1),
             ("MC_ROLLRATE_D", 0.003), ("MC_PITCHRATE_D", 0.003),
             ("MC_ROLL_P", 6.5), ("MC_PITCH_P", 6.5), ("MC_YAW_P", 2.8),
             ("MPC_XY_VEL_P_ACC", 1.8), ("MPC_XY_VEL_I_ACC", 0.4), ("MPC_XY_VEL_D_ACC", 0.2),
             ("MPC_Z_VEL_P_ACC", 4.0), ("MPC_Z_VEL_I_ACC", 2.0), ("MPC_Z_VEL_D_ACC", 0.0),
             ("MPC_XY_P", 0.95), ("MPC_Z_P", 1.0))
    return ParameterTable([
        # acted on
        Parameter("MIS_TAKEOFF_ALT", sim.takeoff_altitude, f, lambda s, v: setattr(s, "takeoff_altitude", v)),
        Parameter("COM_OF_LOSS_T", sim.offboard_timeout, f,
                  lambda s, v: setattr(s, "offboard_timeout", max(v, 0.01))),
        Parameter("MPC_LAND_SPEED", sim.land_speed, f, lambda s, v: setattr(s, "land_speed", max(v, 0.05))),
        # the failsafes the README discusses (PX4's defaults)
        Parameter("NAV_DLL_ACT", 0, i),     # data link loss action: disabled
        Parameter("COM_DLL_EXCEPT", 0, i),  # modes exempt from the data link loss action
        Parameter("COM_RCL_EXCEPT", 0, i),  # modes exempt from the RC loss action (bit 2: offboard)
        Parameter("COM_OBL_RC_ACT", 0, i),  # offboard loss action: position mode
        Parameter("NAV_RCL_ACT", 2, i),     # RC loss action: return
        Parameter("COM_RC_LOSS_T", 0.5, f),
        Parameter("COM_DL_LOSS_T", 10, i),
        Parameter("COM_LOW_BAT_ACT", 0, i),
        Parameter("COM_DISARM_LAND", 2.0, f),
        Parameter("COM_OBS_AVOID", 0, i),
        Parameter("CP_DIST", -1.0, f),
        # airframe (4001: generic quadcopter), identity, logging
        Parameter("SYS_AUTOSTART", 4001, i),
        Parameter("SYS_AUTOCONFIG", 0, i),
        Parameter("MAV_SYS_ID", system_id, i),
        Parameter("SDLOG_MODE", 0, i),
        # sensors: calibrated (non-zero device ids), one magnetometer
        Parameter("CAL_GYRO0_ID", 1310988, i),
        Parameter("CAL_ACC0_ID", 1310988, i),
        Parameter("CAL_MAG0_ID", 197388, i),
        Parameter("CAL_MAG1_ID", 0, i),
        Parameter("CAL_MAG2_ID", 0, i),
        *(Parameter(f"CAL_MAG{n}_ROT", -1, i) for n in range(3)),
        Parameter("SYS_HAS_MAG", 1, i),
        Parameter("SENS_BOARD_ROT", 0, i),
        Parameter("SENS_DPRES_OFF", 0.0, f),
        # manual control from MAVLink only (no RC receiver): Radio and Flight Modes need no setup
        Parameter("COM_RC_IN_MODE", 1, i),
        Parameter("RC_MAP_ROLL", 1, i),
        Parameter("RC_MAP_PITCH", 2, i),
        Parameter("RC_MAP_THROTTLE", 3, i),
        Parameter("RC_MAP_YAW", 4, i),
        *(Parameter(f"RC_MAP_{name}", 0, i) for name in ("FLAPS", "AUX1", "AUX2", "PARAM1", "PARAM2", "PARAM3",
                                                        "FLTMODE")),
        *(Parameter(f"RC_MAP_{name}", 0, i) for name in switches),
        *(Parameter(f"RC_{name}", 0.75, f) for name in thresholds),
        *(Parameter(f"COM_FLTMODE{n}", -1, i) for n in range(1, 7)),
        *rc,
        # battery: a 4-cell pack from the power module
        Parameter("BAT1_SOURCE", 0, i),
        Parameter("BAT1_N_CELLS", 4, i),
        Parameter("BAT1_V_CHARGED", 4.05, f),
        Parameter("BAT1_V_EMPTY", 3.6, f),
        Parameter("BAT1_V_LOAD_DROP", 0.3, f),
        Parameter("BAT_LOW_THR", 0.15, f),
        Parameter("BAT_CRIT_THR", 0.07, f),
        Parameter("BAT_EMERGEN_THR", 0.05, f),
        # return and geofence
        Parameter("RTL_RETURN_ALT", 60.0, f),
        Parameter("RTL_DESCEND_ALT", 30.0, f),
        Parameter("RTL_LAND_DELAY", 0.0, f),
        Parameter("GF_ACTION", 2, i),
        Parameter("GF_MAX_HOR_DIST", 0.0, f),
        Parameter("GF_MAX_VER_DIST", 0.0, f),
        # tuning (multicopter rate, attitude, velocity and position controllers)
        *(Parameter(name, v, f) for name, v in gains),
        # camera trigger: none
        Parameter("TRIG_MODE", 0, i),
    ], bytewise=True)


# ------------------------------------------------------------------------------------ ArduCopter
def ardupilot_parameters(sim: VehicleSim, system_id: int = 1) -> ParameterTable:
    """ArduCopter 4.5's names, types and defaults (C-cast encoding)."""
    i8, i16, i32, f = INT8, INT16, INT32, REAL32
    modes = (0, 2, 5, 6, 9, 4)  # FLTMODE1..6: STABILIZE ALT_HOLD LOITER RTL LAND GUIDED
    rc = [Parameter(f"RC{n}_{k}", v, t) for n in range(1, 17)
          for k, v, t in (("MIN", 1000, i16), ("MAX", 2000, i16), ("TRIM", 1000 if n == 3 else 1500, i16),
                          ("REVERSED", 0, i8), ("DZ", 30 if n == 3 else 20, i16), ("OPTION", 0, i16))]
    compass = [Parameter(f"COMPASS_OFS{s}_{axis}", v if s == "" else 0.0, f)
               for s in ("", "2", "3") for axis, v in (("X", 5.0), ("Y", -12.0), ("Z", 30.0))]
    gains = (("ATC_RAT_RLL_P", 0.135), ("ATC_RAT_RLL_I", 0.135), ("ATC_RAT_RLL_D", 0.0036),
             ("ATC_RAT_PIT_P", 0.135), ("ATC_RAT_PIT_I", 0.135), ("ATC_RAT_PIT_D", 0.0036),
             ("ATC_RAT_YAW_P", 0.18), ("ATC_RAT_YAW_I", 0.018),
             ("ATC_ANG_RLL_P", 4.5), ("ATC_ANG_PIT_P", 4.5), ("ATC_ANG_YAW_P", 4.5),
             ("PSC_ACCZ_P", 0.5), ("PSC_ACCZ_I", 1.0), ("MOT_SPIN_ARM", 0.10), ("MOT_SPIN_MIN", 0.15),
             ("TUNE_MIN", 0.0), ("TUNE_MAX", 0.0))
    return ParameterTable([
        Parameter("SYSID_THISMAV", system_id, i16),
        Parameter("SYSID_MYGCS", 255, i16),
        Parameter("FRAME_CLASS", 1, i8),  # quad
        Parameter("FRAME_TYPE", 1, i8),   # X
        Parameter("FLTMODE_CH", 5, i8),
        *(Parameter(f"FLTMODE{k + 1}", m, i8) for k, m in enumerate(modes)),
        # failsafes (the README's FS_GCS_ENABLE and GUID_TIMEOUT among them)
        Parameter("FS_GCS_ENABLE", 0, i8),
        Parameter("FS_GCS_TIMEOUT", 5.0, f),
        Parameter("FS_THR_ENABLE", 1, i8),
        Parameter("FS_THR_VALUE", 975, i16),
        Parameter("FS_OPTIONS", 0, i32),
        Parameter("GUID_TIMEOUT", sim.offboard_timeout, f,
                  lambda s, v: setattr(s, "offboard_timeout", max(v, 0.1))),
        Parameter("GUID_OPTIONS", 0, i32),
        Parameter("PILOT_TKOFF_ALT", 0.0, f),
        Parameter("WPNAV_SPEED", 1000.0, f),
        Parameter("LAND_SPEED", sim.land_speed * 100.0, i16,
                  lambda s, v: setattr(s, "land_speed", max(v / 100.0, 0.05))),
        Parameter("RTL_ALT", 1500, i32),
        Parameter("RTL_ALT_FINAL", 0, i16),
        Parameter("RTL_LOIT_TIME", 5000, i32),
        Parameter("ARMING_CHECK", 1, i32),
        Parameter("DISARM_DELAY", 10, i8),
        Parameter("BATT_MONITOR", 4, i8),
        Parameter("FENCE_ENABLE", 0, i8),
        Parameter("FENCE_ACTION", 1, i8),
        Parameter("FENCE_TYPE", 7, i8),
        Parameter("FENCE_ALT_MAX", 100.0, f),
        Parameter("FENCE_MARGIN", 2.0, f),
        Parameter("FENCE_RADIUS", 300.0, f),
        # radio: the four sticks mapped and every channel calibrated (not at 1100 / 1900)
        Parameter("RCMAP_ROLL", 1, i8),
        Parameter("RCMAP_PITCH", 2, i8),
        Parameter("RCMAP_THROTTLE", 3, i8),
        Parameter("RCMAP_YAW", 4, i8),
        *rc,
        # sensors: accelerometers calibrated, one compass in use with its offsets
        Parameter("INS_ACCOFFS_X", 0.001, f),
        Parameter("INS_ACCOFFS_Y", -0.002, f),
        Parameter("INS_ACCOFFS_Z", 0.003, f),
        Parameter("AHRS_ORIENTATION", 0, i8),
        Parameter("COMPASS_DEV_ID", 97539, i32),
        Parameter("COMPASS_DEV_ID2", 0, i32),
        Parameter("COMPASS_DEV_ID3", 0, i32),
        Parameter("COMPASS_USE", 1, i8),
        Parameter("COMPASS_USE2", 1, i8),
        Parameter("COMPASS_USE3", 1, i8),
        *compass,
        Parameter("COMPASS_DEC", 0.0, f),
        # tuning
        *(Parameter(name, v, f) for name, v in gains),
        Parameter("AUTOTUNE_AXES", 7, i8),
        Parameter("TUNE", 0, i8),
    ], bytewise=False)
