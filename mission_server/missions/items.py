"""Mission items (the MISSION_ITEM_INT fields) and their validation per mission type.

One :class:`MissionItem` is one MAVLink ``MISSION_ITEM_INT``: lat/lon as degE7 integers in
``x``/``y``, altitude (or param 7) in ``z``. Three plans exist side by side, one per
``MAV_MISSION_TYPE``: the flight plan (mission, 0), the geofence (fence, 1) and the rally
points (rally, 2).

Supported commands
------------------
mission (0)
    ===  ======================  ========================================================
    16   NAV_WAYPOINT            p1 hold time s >= 0, p2 acceptance radius m >= 0,
                                 p3 pass radius m, p4 yaw deg (NaN: keep the yaw mode)
    19   NAV_LOITER_TIME         p1 time s >= 0, p2 heading required 0/1, p3 radius m,
                                 p4 xtrack (NaN: system default)
    20   NAV_RETURN_TO_LAUNCH    no parameters, no position
    21   NAV_LAND                p1 abort altitude m, p2 precision land mode 0..2,
                                 p4 yaw deg (NaN allowed); lat/lon 0/0 = land where it is
    22   NAV_TAKEOFF             p1 pitch deg, p4 yaw deg (NaN allowed), z = altitude
    112  CONDITION_DELAY         p1 delay s >= 0, no position
    178  DO_CHANGE_SPEED         p1 speed type 0..3 (integer), p2 speed m/s >= -2
                                 (-1 no change, -2 default), p3 throttle %, no position
    ===  ======================  ========================================================

    Kept commands (:data:`KEPT_COMMANDS`): accepted, stored and downloaded unchanged, reported
    by the translation ("kept, not acted on"), because they do not change the path: 112 and
    178 above, and the camera, gimbal, ROI and payload items QGroundControl's Plan view writes
    for PX4: 115 CONDITION_YAW, 183 DO_SET_SERVO, 187 DO_SET_ACTUATOR, 189 DO_LAND_START,
    195 DO_SET_ROI_LOCATION (a position), 196 DO_SET_ROI_WPNEXT_OFFSET, 197 DO_SET_ROI_NONE,
    201 DO_SET_ROI, 202 DO_DIGICAM_CONFIGURE, 203 DO_DIGICAM_CONTROL, 204 DO_MOUNT_CONFIGURE,
    205 DO_MOUNT_CONTROL, 206 DO_SET_CAM_TRIGG_DIST, 211 DO_GRIPPER, 214
    DO_SET_CAM_TRIGG_INTERVAL, 530 SET_CAMERA_MODE, 531 SET_CAMERA_ZOOM, 1000 / 1001
    DO_GIMBAL_MANAGER_PITCHYAW / _CONFIGURE, 2000 / 2001 IMAGE_START / STOP_CAPTURE, 2500 /
    2501 VIDEO_START / STOP_CAPTURE. Their params are checked against the MAVLink spec's
    minValue / maxValue / increment / enum (e.g. 206 p1 distance >= 0, p3 0 or 1; 2000 p3 an
    integer >= 0; 115 p1 in [0, 360]); their empty and reserved params may be NaN. Loops
    (177 DO_JUMP) and other path commands (17, 31, 93, 4501, ...) stay UNSUPPORTED.
fence (1)
    5001 / 5002 polygon vertex inclusion / exclusion (p1 vertex count, an integer >= 3;
    5001 p2 inclusion group, an integer >= 0); 5003 / 5004 circle inclusion / exclusion
    (p1 radius m > 0; 5003 p2 inclusion group); 5000 NAV_FENCE_RETURN_POINT (the breach
    return point, a position; p1-p4 reserved, NaN allowed), kept and not a region.
rally (2)
    5100 NAV_RALLY_POINT.

Frames
------
Commands with a position (16, 19, 21, 22, 195, 5000-5004, 5100) must use a global frame with
lat/lon in degE7: ``MAV_FRAME_GLOBAL_INT`` (5) or ``MAV_FRAME_GLOBAL_RELATIVE_ALT_INT`` (6).
``MAV_FRAME_GLOBAL`` (0) and ``MAV_FRAME_GLOBAL_RELATIVE_ALT`` (3) are accepted as aliases of
5 and 6 with degE7 coordinates, as PX4 does, because QGroundControl sends them inside
MISSION_ITEM_INT. Terrain frames (10, 11) are refused: the planner has no terrain model.
Commands without a position (20, 112, 178 and the other kept ones) use ``MAV_FRAME_MISSION``
(2); a global frame is also accepted for them, since their x/y/z are not coordinates.

Parameters
----------
Every float parameter must be finite, except the ones the MAVLink spec lets be NaN to
mean "default" (listed above: the yaw / xtrack param 4; the reserved params of the kept
commands). Infinity is never accepted.
Latitude must lie in [-90, 90] deg and longitude in [-180, 180] deg.

Items that did not come from the wire (files, storage, :meth:`MissionProtocol.set_plan`)
must also fit it: integer fields of the right width (seq and command uint16, frame,
current, autocontinue and mission_type uint8, x and y int32) and float fields a float32
can hold; otherwise they could not be downloaded or hashed.

Result codes (MAV_MISSION_RESULT)
---------------------------------
a field of the wrong type or width: seq -> ``INVALID_SEQUENCE``, frame ->
``UNSUPPORTED_FRAME``, command -> ``UNSUPPORTED``, current / autocontinue / mission_type ->
``INVALID``, a float parameter -> its ``INVALID_PARAMn``;
unknown command or a command of another mission type -> ``UNSUPPORTED`` (3);
frame not allowed -> ``UNSUPPORTED_FRAME`` (2); bad param N -> ``INVALID_PARAM1`` ..
``INVALID_PARAM4`` (6..9), bad latitude -> ``INVALID_PARAM5_X`` (10), bad longitude ->
``INVALID_PARAM6_Y`` (11), bad z -> ``INVALID_PARAM7`` (12); a fence polygon whose vertex
count is < 3, not an integer, or not matched by exactly that many consecutive vertices of
the same kind and group -> ``INVALID_PARAM1`` (the vertex count is param 1); an item of
another mission type than the transfer -> ``ERROR`` (1, as PX4).
"""

from __future__ import annotations

import math
import numbers
import struct
import zlib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from enum import IntEnum
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

__all__ = [
    "MissionType",
    "MissionResult",
    "MissionItem",
    "ItemError",
    "CommandSpec",
    "COMMANDS",
    "SUPPORTED_COMMANDS",
    "KEPT_COMMANDS",
    "validate_item",
    "validate_plan",
    "plan_crc32",
]


class MissionType(IntEnum):
    """MAV_MISSION_TYPE: the three independent plans."""

    MISSION = mavlink.MAV_MISSION_TYPE_MISSION
    FENCE = mavlink.MAV_MISSION_TYPE_FENCE
    RALLY = mavlink.MAV_MISSION_TYPE_RALLY


class MissionResult(IntEnum):
    """MAV_MISSION_RESULT, carried in MISSION_ACK.type."""

    ACCEPTED = mavlink.MAV_MISSION_ACCEPTED
    ERROR = mavlink.MAV_MISSION_ERROR
    UNSUPPORTED_FRAME = mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    UNSUPPORTED = mavlink.MAV_MISSION_UNSUPPORTED
    NO_SPACE = mavlink.MAV_MISSION_NO_SPACE
    INVALID = mavlink.MAV_MISSION_INVALID
    INVALID_PARAM1 = mavlink.MAV_MISSION_INVALID_PARAM1
    INVALID_PARAM2 = mavlink.MAV_MISSION_INVALID_PARAM2
    INVALID_PARAM3 = mavlink.MAV_MISSION_INVALID_PARAM3
    INVALID_PARAM4 = mavlink.MAV_MISSION_INVALID_PARAM4
    INVALID_PARAM5_X = mavlink.MAV_MISSION_INVALID_PARAM5_X
    INVALID_PARAM6_Y = mavlink.MAV_MISSION_INVALID_PARAM6_Y
    INVALID_PARAM7 = mavlink.MAV_MISSION_INVALID_PARAM7
    INVALID_SEQUENCE = mavlink.MAV_MISSION_INVALID_SEQUENCE
    DENIED = mavlink.MAV_MISSION_DENIED
    OPERATION_CANCELLED = mavlink.MAV_MISSION_OPERATION_CANCELLED


_PARAM_RESULT = {
    1: MissionResult.INVALID_PARAM1,
    2: MissionResult.INVALID_PARAM2,
    3: MissionResult.INVALID_PARAM3,
    4: MissionResult.INVALID_PARAM4,
    5: MissionResult.INVALID_PARAM5_X,
    6: MissionResult.INVALID_PARAM6_Y,
    7: MissionResult.INVALID_PARAM7,
}

#: frames with lat/lon in x/y: the *_INT global frames and their float twins (degE7 inside
#: MISSION_ITEM_INT, as PX4 reads them)
GLOBAL_FRAMES = frozenset({mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                           mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT})
NON_POSITION_FRAMES = GLOBAL_FRAMES | {mavlink.MAV_FRAME_MISSION}
#: frames whose float x/y are degrees (the global frames and the terrain frames)
_ALL_LEGACY_GLOBAL = GLOBAL_FRAMES | {mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT}

_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1


class ItemError(ValueError):
    """An item or plan refused: ``result`` is the MAV_MISSION_RESULT for the MISSION_ACK."""

    def __init__(self, result: MissionResult, message: str, seq: int | None = None) -> None:
        where = f"item {seq}: " if seq is not None else ""
        super().__init__(f"{where}{message} ({result.name})")
        self.result = MissionResult(result)
        self.seq = seq
        self.reason = message


@dataclass(frozen=True)
class MissionItem:
    """The fields of one MISSION_ITEM_INT (addressing excluded).

    ``x``/``y`` are latitude/longitude in degE7 for global frames (param 5/6 otherwise),
    ``z`` is the altitude in metres (param 7 otherwise).
    """

    seq: int
    frame: int
    command: int
    current: int = 0
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    mission_type: int = 0

    @classmethod
    def from_mavlink(cls, msg: Any) -> MissionItem:
        """Build from a pymavlink MISSION_ITEM_INT, or a (deprecated) float MISSION_ITEM.

        A float MISSION_ITEM in a global frame carries degrees; they are converted to degE7.
        Raises :class:`ItemError` (INVALID_PARAM5_X / INVALID_PARAM6_Y) when x or y cannot
        be represented as int32.
        """
        seq = int(msg.seq)
        x, y = msg.x, msg.y
        if msg.get_type() == "MISSION_ITEM":
            scale = 1e7 if int(msg.frame) in _ALL_LEGACY_GLOBAL else 1.0
            x = _float_to_int32(x, scale, 5, seq)
            y = _float_to_int32(y, scale, 6, seq)
        return cls(
            seq=seq,
            frame=int(msg.frame),
            command=int(msg.command),
            current=int(msg.current),
            autocontinue=int(msg.autocontinue),
            param1=float(msg.param1),
            param2=float(msg.param2),
            param3=float(msg.param3),
            param4=float(msg.param4),
            x=int(x),
            y=int(y),
            z=float(msg.z),
            mission_type=int(getattr(msg, "mission_type", 0) or 0),
        )

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MissionItem:
        """Inverse of :meth:`to_dict` (for storage); unknown keys are an error."""
        names = {f for f in cls.__dataclass_fields__}
        extra = set(data) - names
        if extra:
            raise ValueError(f"unknown mission item field(s): {sorted(extra)}")
        return cls(**dict(data))

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of the fields (JSON friendly except for NaN)."""
        return {name: getattr(self, name) for name in self.__dataclass_fields__}

    def with_seq(self, seq: int) -> MissionItem:
        return replace(self, seq=seq)

    def params(self) -> tuple[float, float, float, float]:
        return (self.param1, self.param2, self.param3, self.param4)

    @property
    def latitude_deg(self) -> float:
        return self.x * 1e-7

    @property
    def longitude_deg(self) -> float:
        return self.y * 1e-7


def _float_to_int32(value: float, scale: float, param: int, seq: int) -> int:
    v = float(value) * scale
    if not math.isfinite(v) or not (_INT32_MIN <= round(v) <= _INT32_MAX):
        raise ItemError(_PARAM_RESULT[param], f"param {param} = {value!r} is not a valid coordinate", seq)
    return int(round(v))


# ---------------------------------------------------------------------------
# command table

Check = Callable[[float], bool]


def _nonneg(v: float) -> bool:
    return v >= 0.0


def _positive(v: float) -> bool:
    return v > 0.0


def _zero_or_one(v: float) -> bool:
    return v in (0.0, 1.0)


def _int_range(lo: int, hi: int | None = None) -> Check:
    def check(v: float) -> bool:
        return float(v).is_integer() and v >= lo and (hi is None or v <= hi)

    return check


def _range(lo: float, hi: float) -> Check:
    def check(v: float) -> bool:
        return lo <= v <= hi

    return check


def _enum(name: str) -> tuple[Check, str]:
    """A check that a param is one of the values of the MAVLink enum ``name`` (pymavlink's table)."""
    values = frozenset(k for k, e in mavlink.enums[name].items() if not e.name.endswith("ENUM_END"))

    def check(v: float) -> bool:
        return float(v).is_integer() and int(v) in values

    return check, f"must be a {name} value ({', '.join(str(k) for k in sorted(values))})"


#: MAVLink target camera / gimbal ids are 0..255 (0: all)
_DEVICE_ID = (_int_range(0, 255), "must be an integer id 0..255 (0: all)")
_BOOL_PARAM = (_zero_or_one, "must be 0 or 1")


@dataclass(frozen=True)
class CommandSpec:
    """What one supported MAV_CMD may carry.

    ``positional``: x/y are lat/lon (degE7) and the frame must be global.
    ``nan_ok``: indices (1..4, 7) of params that may be NaN ("use the default", or a reserved
    param QGroundControl fills with NaN).
    ``checks``: param index -> predicate a finite value must satisfy, with a description.
    ``kept``: the command does not change the path (camera, gimbal, payload, speed, delay):
    it is stored and downloaded unchanged and reported by the translation, not acted on.
    """

    name: str
    mission_type: MissionType
    positional: bool
    nan_ok: frozenset[int] = frozenset()
    checks: Mapping[int, tuple[Check, str]] = field(default_factory=dict)
    kept: bool = False


COMMANDS: dict[int, CommandSpec] = {
    mavlink.MAV_CMD_NAV_WAYPOINT: CommandSpec(
        "NAV_WAYPOINT", MissionType.MISSION, True, frozenset({4}),
        {1: (_nonneg, "hold time must be >= 0 s"), 2: (_nonneg, "acceptance radius must be >= 0 m")},
    ),
    mavlink.MAV_CMD_NAV_LOITER_TIME: CommandSpec(
        "NAV_LOITER_TIME", MissionType.MISSION, True, frozenset({4}),
        {1: (_nonneg, "loiter time must be >= 0 s"), 2: (_zero_or_one, "heading required must be 0 or 1")},
    ),
    mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: CommandSpec("NAV_RETURN_TO_LAUNCH", MissionType.MISSION, False),
    mavlink.MAV_CMD_NAV_LAND: CommandSpec(
        "NAV_LAND", MissionType.MISSION, True, frozenset({4}),
        {2: (_int_range(0, 2), "precision land mode must be 0, 1 or 2")},
    ),
    mavlink.MAV_CMD_NAV_TAKEOFF: CommandSpec("NAV_TAKEOFF", MissionType.MISSION, True, frozenset({4})),
    mavlink.MAV_CMD_CONDITION_DELAY: CommandSpec(
        "CONDITION_DELAY", MissionType.MISSION, False, frozenset(),
        {1: (_nonneg, "delay must be >= 0 s")}, kept=True,
    ),
    mavlink.MAV_CMD_DO_CHANGE_SPEED: CommandSpec(
        "DO_CHANGE_SPEED", MissionType.MISSION, False, frozenset(),
        {1: (_int_range(0, 3), "speed type must be an integer 0..3"),
         2: (lambda v: v >= -2.0, "speed must be >= 0 m/s (-1 no change, -2 default)")}, kept=True,
    ),
    mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION: CommandSpec(
        "NAV_FENCE_POLYGON_VERTEX_INCLUSION", MissionType.FENCE, True, frozenset(),
        {1: (_int_range(3), "polygon vertex count must be an integer >= 3"),
         2: (_int_range(0), "inclusion group must be an integer >= 0")},
    ),
    mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION: CommandSpec(
        "NAV_FENCE_POLYGON_VERTEX_EXCLUSION", MissionType.FENCE, True, frozenset(),
        {1: (_int_range(3), "polygon vertex count must be an integer >= 3")},
    ),
    mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION: CommandSpec(
        "NAV_FENCE_CIRCLE_INCLUSION", MissionType.FENCE, True, frozenset(),
        {1: (_positive, "circle radius must be > 0 m"),
         2: (_int_range(0), "inclusion group must be an integer >= 0")},
    ),
    mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION: CommandSpec(
        "NAV_FENCE_CIRCLE_EXCLUSION", MissionType.FENCE, True, frozenset(),
        {1: (_positive, "circle radius must be > 0 m")},
    ),
    mavlink.MAV_CMD_NAV_FENCE_RETURN_POINT: CommandSpec(
        "NAV_FENCE_RETURN_POINT", MissionType.FENCE, True, frozenset({1, 2, 3, 4}), kept=True,
    ),
    mavlink.MAV_CMD_NAV_RALLY_POINT: CommandSpec("NAV_RALLY_POINT", MissionType.RALLY, True),
}


def _kept(name: str, nan_ok: Iterable[int] = (), checks: Mapping[int, tuple[Check, str]] | None = None, *,
          positional: bool = False) -> CommandSpec:
    return CommandSpec(name, MissionType.MISSION, positional, frozenset(nan_ok), dict(checks or {}), kept=True)


#: Mission commands that do not change the path, as QGroundControl's Plan view writes them for
#: PX4 (camera section, survey triggers, ROI, gimbal, payload). Their checks are the MAVLink
#: spec's minValue / maxValue / increment / enum of each param; "empty" and "reserved" params
#: may be NaN (QGroundControl sends NaN for reserved ones).
COMMANDS.update({
    mavlink.MAV_CMD_CONDITION_YAW: _kept(
        "CONDITION_YAW", (7,),
        {1: (_range(0.0, 360.0), "target angle must be in [0, 360] deg"),
         2: (_nonneg, "angular speed must be >= 0 deg/s"),
         3: (_int_range(-1, 1), "direction must be -1, 0 or 1"),
         4: (_zero_or_one, "relative must be 0 or 1")}),
    mavlink.MAV_CMD_DO_LAND_START: _kept("DO_LAND_START", (1, 2, 3, 4)),
    mavlink.MAV_CMD_DO_SET_ROI_LOCATION: _kept(
        "DO_SET_ROI_LOCATION", (1, 2, 3, 4), {1: _DEVICE_ID}, positional=True),
    mavlink.MAV_CMD_DO_SET_ROI_WPNEXT_OFFSET: _kept("DO_SET_ROI_WPNEXT_OFFSET", (1, 2, 3, 4), {1: _DEVICE_ID}),
    mavlink.MAV_CMD_DO_SET_ROI_NONE: _kept("DO_SET_ROI_NONE", (1, 2, 3, 4, 7), {1: _DEVICE_ID}),
    mavlink.MAV_CMD_DO_SET_ROI: _kept(
        "DO_SET_ROI", (4,),
        {1: _enum("MAV_ROI"), 2: (_int_range(0), "waypoint index must be an integer >= 0"),
         3: (_int_range(0), "ROI index must be an integer >= 0")}),
    mavlink.MAV_CMD_DO_DIGICAM_CONFIGURE: _kept(
        "DO_DIGICAM_CONFIGURE", (),
        {1: (_int_range(0), "mode must be an integer >= 0"),
         2: (_int_range(0), "shutter speed must be an integer >= 0"),
         3: (_nonneg, "aperture must be >= 0"), 4: (_int_range(0), "ISO must be an integer >= 0"),
         7: (_int_range(0), "engine cut-off must be an integer >= 0 ds")}),
    mavlink.MAV_CMD_DO_DIGICAM_CONTROL: _kept("DO_DIGICAM_CONTROL"),
    mavlink.MAV_CMD_DO_MOUNT_CONFIGURE: _kept(
        "DO_MOUNT_CONFIGURE", (7,), {1: _enum("MAV_MOUNT_MODE"), 2: _BOOL_PARAM, 3: _BOOL_PARAM, 4: _BOOL_PARAM}),
    mavlink.MAV_CMD_DO_MOUNT_CONTROL: _kept("DO_MOUNT_CONTROL", (1, 2, 3, 4), {7: _enum("MAV_MOUNT_MODE")}),
    mavlink.MAV_CMD_DO_SET_CAM_TRIGG_DIST: _kept(
        "DO_SET_CAM_TRIGG_DIST", (7,),
        {1: (_nonneg, "trigger distance must be >= 0 m (0 stops)"),
         2: (_int_range(-1), "shutter integration must be an integer >= -1 ms (-1 or 0: ignore)"),
         3: (_zero_or_one, "trigger once must be 0 or 1"), 4: _DEVICE_ID}),
    mavlink.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL: _kept(
        "DO_SET_CAM_TRIGG_INTERVAL", (4, 7),
        {1: (_int_range(-1), "trigger cycle must be an integer >= -1 ms"),
         2: (_int_range(-1), "shutter integration must be an integer >= -1 ms"), 3: _DEVICE_ID}),
    mavlink.MAV_CMD_DO_SET_SERVO: _kept(
        "DO_SET_SERVO", (3, 4, 7),
        {1: (_int_range(0), "servo instance must be an integer >= 0"),
         2: (_int_range(0), "PWM must be an integer >= 0 us")}),
    mavlink.MAV_CMD_DO_SET_ACTUATOR: _kept(
        "DO_SET_ACTUATOR", (1, 2, 3, 4),
        {i: (_range(-1.0, 1.0), "actuator value must be in [-1, 1] (NaN: ignore)") for i in (1, 2, 3, 4)}
        | {7: (_int_range(0), "actuator set index must be an integer >= 0")}),
    mavlink.MAV_CMD_DO_GRIPPER: _kept(
        "DO_GRIPPER", (3, 4, 7),
        {1: (_int_range(0), "gripper id must be an integer >= 0"), 2: _enum("GRIPPER_ACTIONS")}),
    mavlink.MAV_CMD_SET_CAMERA_MODE: _kept(
        "SET_CAMERA_MODE", (1, 3, 4, 7), {1: _DEVICE_ID, 2: _enum("CAMERA_MODE")}),
    mavlink.MAV_CMD_SET_CAMERA_ZOOM: _kept(
        "SET_CAMERA_ZOOM", (3, 4, 7), {1: _enum("CAMERA_ZOOM_TYPE"), 3: _DEVICE_ID}),
    mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW: _kept(
        "DO_GIMBAL_MANAGER_PITCHYAW", (1, 2, 3, 4, 7),
        {1: (_range(-180.0, 180.0), "pitch must be in [-180, 180] deg"),
         2: (_range(-180.0, 180.0), "yaw must be in [-180, 180] deg")}),
    mavlink.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE: _kept("DO_GIMBAL_MANAGER_CONFIGURE", (1, 2, 3, 4, 7)),
    mavlink.MAV_CMD_IMAGE_START_CAPTURE: _kept(
        "IMAGE_START_CAPTURE", (1, 4, 7),
        {1: _DEVICE_ID, 2: (_nonneg, "interval must be >= 0 s"),
         3: (_int_range(0), "total images must be an integer >= 0 (0: until stopped)"),
         4: (_int_range(0), "sequence number must be an integer >= 1 (0: not a single capture)")}),
    mavlink.MAV_CMD_IMAGE_STOP_CAPTURE: _kept("IMAGE_STOP_CAPTURE", (1, 2, 3, 4, 7), {1: _DEVICE_ID}),
    mavlink.MAV_CMD_VIDEO_START_CAPTURE: _kept(
        "VIDEO_START_CAPTURE", (3, 4, 7),
        {1: (_int_range(0), "stream id must be an integer >= 0 (0: all)"),
         2: (_nonneg, "status frequency must be >= 0 Hz"), 3: _DEVICE_ID}),
    mavlink.MAV_CMD_VIDEO_STOP_CAPTURE: _kept(
        "VIDEO_STOP_CAPTURE", (2, 3, 4, 7),
        {1: (_int_range(0), "stream id must be an integer >= 0 (0: all)"), 2: _DEVICE_ID}),
})

#: the commands kept but not acted on (module docstring)
KEPT_COMMANDS: frozenset[int] = frozenset(c for c, s in COMMANDS.items() if s.kept)

SUPPORTED_COMMANDS: dict[MissionType, frozenset[int]] = {
    t: frozenset(c for c, s in COMMANDS.items() if s.mission_type == t) for t in MissionType
}


_WIRE_INTS = (
    # field, low, high, result when out of range or not an integer
    ("seq", 0, 65535, MissionResult.INVALID_SEQUENCE),
    ("frame", 0, 255, MissionResult.UNSUPPORTED_FRAME),
    ("command", 0, 65535, MissionResult.UNSUPPORTED),
    ("current", 0, 255, MissionResult.INVALID),
    ("autocontinue", 0, 255, MissionResult.INVALID),
    ("x", _INT32_MIN, _INT32_MAX, MissionResult.INVALID_PARAM5_X),
    ("y", _INT32_MIN, _INT32_MAX, MissionResult.INVALID_PARAM6_Y),
    ("mission_type", 0, 255, MissionResult.INVALID),
)
_WIRE_FLOATS = (("param1", 1), ("param2", 2), ("param3", 3), ("param4", 4), ("z", 7))
_F32 = struct.Struct("<f")


def _check_wire_fields(item: MissionItem) -> None:
    """Every field must fit its MISSION_ITEM_INT type (always true for received items)."""
    seq = item.seq if isinstance(item.seq, numbers.Integral) else None
    for name, lo, hi, result in _WIRE_INTS:
        v = getattr(item, name)
        if not isinstance(v, numbers.Integral):
            raise ItemError(result, f"{name} must be an integer, got {v!r}", seq)
        if not lo <= int(v) <= hi:
            raise ItemError(result, f"{name} = {int(v)} does not fit in {lo}..{hi}", seq)
    for name, index in _WIRE_FLOATS:
        v = getattr(item, name)
        if not isinstance(v, numbers.Real):
            raise ItemError(_PARAM_RESULT[index], f"{name} must be a number, got {v!r}", seq)
        try:
            _F32.pack(float(v))
        except (OverflowError, struct.error):
            raise ItemError(_PARAM_RESULT[index],
                            f"{name} = {float(v)!r} is outside the float32 range", seq) from None


def validate_item(item: MissionItem, mission_type: int) -> None:
    """Check one item for a plan of ``mission_type``; raise :class:`ItemError` if refused.

    Order of the checks: field types and widths, mission type of the item, command, frame,
    params 1-4, x, y, z.
    """
    _check_wire_fields(item)
    seq = item.seq
    if item.mission_type != int(mission_type):
        raise ItemError(
            MissionResult.ERROR,
            f"mission_type {item.mission_type} in a transfer of mission_type {int(mission_type)}",
            seq,
        )
    spec = COMMANDS.get(item.command)
    if spec is None:
        raise ItemError(MissionResult.UNSUPPORTED, f"command {item.command} is not supported", seq)
    if spec.mission_type != mission_type:
        raise ItemError(
            MissionResult.UNSUPPORTED,
            f"command {item.command} ({spec.name}) does not belong in a "
            f"{_type_name(mission_type)} plan",
            seq,
        )
    frames = GLOBAL_FRAMES if spec.positional else NON_POSITION_FRAMES
    if item.frame not in frames:
        raise ItemError(
            MissionResult.UNSUPPORTED_FRAME,
            f"frame {item.frame} is not supported for {spec.name} (use {sorted(frames)})",
            seq,
        )
    for index, value in enumerate(item.params(), start=1):
        _check_param(spec, index, value, seq)
    if spec.positional:
        if not -900_000_000 <= item.x <= 900_000_000:
            raise ItemError(MissionResult.INVALID_PARAM5_X, f"latitude {item.x * 1e-7} deg out of range", seq)
        if not -1_800_000_000 <= item.y <= 1_800_000_000:
            raise ItemError(MissionResult.INVALID_PARAM6_Y, f"longitude {item.y * 1e-7} deg out of range", seq)
    _check_param(spec, 7, item.z, seq)


def _check_param(spec: CommandSpec, index: int, value: float, seq: int) -> None:
    if math.isnan(value):
        if index in spec.nan_ok:
            return
        raise ItemError(_PARAM_RESULT[index], f"param {index} of {spec.name} is NaN", seq)
    if math.isinf(value):
        raise ItemError(_PARAM_RESULT[index], f"param {index} of {spec.name} is infinite", seq)
    rule = spec.checks.get(index)
    if rule is not None and not rule[0](value):
        raise ItemError(_PARAM_RESULT[index], f"param {index} = {value!r} of {spec.name}: {rule[1]}", seq)


def _type_name(mission_type: int) -> str:
    try:
        return MissionType(mission_type).name.lower()
    except ValueError:
        return f"type {mission_type}"


def validate_plan(items: Sequence[MissionItem], mission_type: int) -> None:
    """Check a whole plan: every item, seq = index, and the fence polygon structure.

    A fence polygon of n vertices is n consecutive items of the same command (5001 or 5002),
    each with param1 = n (and, for inclusion polygons, the same inclusion group in param2).
    """
    for index, item in enumerate(items):
        if item.seq != index:
            raise ItemError(MissionResult.INVALID_SEQUENCE, f"seq {item.seq} at position {index}", index)
        validate_item(item, mission_type)
    if mission_type == MissionType.FENCE:
        _check_polygons(items)


def _check_polygons(items: Sequence[MissionItem]) -> None:
    polygon_cmds = (mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                    mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION)
    i = 0
    while i < len(items):
        first = items[i]
        if first.command not in polygon_cmds:
            i += 1
            continue
        n = int(first.param1)  # integer >= 3 by validate_item
        for k in range(1, n):
            if i + k >= len(items):
                raise ItemError(
                    MissionResult.INVALID_PARAM1,
                    f"fence polygon starting at item {i} declares {n} vertices but the plan ends "
                    f"after {k}",
                    first.seq,
                )
            v = items[i + k]
            same = v.command == first.command and v.param1 == first.param1
            if same and first.command == mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION:
                same = v.param2 == first.param2
            if not same:
                raise ItemError(
                    MissionResult.INVALID_PARAM1,
                    f"fence polygon starting at item {i} declares {n} vertices but vertex {k} "
                    f"(item {v.seq}) does not continue it",
                    v.seq,
                )
        i += n


_CRC_STRUCT = struct.Struct("<BHBffffiif")


def plan_crc32(items: Iterable[MissionItem]) -> int:
    """opaque_id of a plan: zlib's CRC-32 over (frame, command, autocontinue, p1..p4, x, y, z)
    of every item. MAVLink asks only that the id change when the plan changes (MISSION_ACK
    opaque_id); it is not PX4's own checksum, which ground stations do not compare with it.
    0 means "no plan", so a non-empty plan whose CRC is 0 gets 1 instead."""
    crc = 0
    count = 0
    for item in items:
        count += 1
        crc = zlib.crc32(
            _CRC_STRUCT.pack(
                item.frame & 0xFF, item.command & 0xFFFF, item.autocontinue & 0xFF,
                item.param1, item.param2, item.param3, item.param4,
                item.x, item.y, item.z,
            ),
            crc,
        )
    if count and crc == 0:
        return 1
    return crc & 0xFFFFFFFF
