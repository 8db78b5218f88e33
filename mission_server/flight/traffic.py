"""Live air traffic: ADSB_VEHICLE reports -> predicted protection volumes (moving obstacles).

Every aircraft heard in an ADSB_VEHICLE message becomes an :class:`Intruder`: its position
(east, north, up) in the mission's :class:`~mission_server.missions.geodesy.LocalFrame` at the time of
the fix, and its velocity. :class:`TrafficPicture` keeps one intruder per ICAO address,
refreshes it with every report, drops it when stale, says whether a report *matters* (the
planner should replan) and turns the picture into the planner's moving obstacles
(:class:`encoders.regions.Region`).

Prediction
----------
Constant velocity from the fix: ``p(t) = p_fix + v (t - t_fix)``. The fix time is the
caller's clock at reception aged by the report's ``tslc`` (whole seconds since the receiver
last heard the aircraft): ``t_fix = now - tslc``. The horizontal velocity comes from the
course over ground h (``heading``, cdeg, clockwise from north) and the ground speed s
(``hor_velocity``, cm/s): the aircraft moves along the geodesic of azimuth h, so its velocity
in the local frame is ``s * (P(g(x, h, D)) - P(x)) / D`` with g the WGS84 geodesic
(:class:`pyproj.Geod`, D = 10 m) and P the frame's projection; that is (s sin h, s cos h) at
home, and it also accounts for the convergence of meridians away from home (0.05 deg at
5 km, 2.5 m of cross-track error after 30 s at 100 m/s if ignored).

Which fields are used (``flags``, ADSB_FLAGS_*)
-----------------------------------------------
* no ``VALID_COORDS`` (or lat = lon = 0, the "no position" of some receivers, or a position
  out of range): the report is rejected.
* ``VALID_ALTITUDE``: up = altitude / 1000 - home altitude; without it the altitude is
  unknown (``up`` is NaN) and the aircraft counts at *every* altitude (conservative).
* ``VALID_HEADING`` and ``VALID_VELOCITY``: horizontal velocity as above. A valid speed of 0
  needs no heading (a parked aircraft has no course). Otherwise the horizontal velocity is
  estimated from the last two fixes of the same aircraft when they are at least
  ``_MIN_TRACK_DT`` apart (else the previous estimate is kept, else 0).
* ``ver_velocity`` is used when ``VERTICAL_VELOCITY_VALID`` or ``VALID_VELOCITY`` is set (the
  vertical flag is recent; older senders flag both velocities with VALID_VELOCITY, and a
  sender that sets neither for the vertical rate reports 0, i.e. level); otherwise level.
* ``VALID_CALLSIGN``: the callsign without its NUL / space padding and non-printable
  characters; otherwise "".
* A reported or estimated speed above ``max_speed`` is rejected as implausible.

Altitude types (an assumption, documented here): MAVLink's ``altitude`` is "Altitude (ASL)"
for both ADSB_ALTITUDE_TYPE_PRESSURE_QNH (barometric, QNH corrected) and
ADSB_ALTITUDE_TYPE_GEOMETRIC (GNSS). Both are taken as metres above mean sea level and
compared with the home altitude (AMSL, as HOME_POSITION reports it). A geometric altitude
from a receiver that reports height above the ellipsoid instead would be off by the geoid
undulation (about 48 m around Zurich); a QNH altitude carries the barometric errors
(about 8 m per hPa of QNH error, about 4 % of the height per 10 K off the standard
atmosphere). ``baro_margin`` widens the vertical band of pressure altitudes by that many
metres on each side (default 0: the band is exactly +- ``height``).

Duplicates, reordering, many aircraft
-------------------------------------
The same report often arrives twice (from the vehicle's transponder relay and from the
ground station link) or late. A report whose content (position, altitude, velocity fields)
equals one of the last ``_RECENT`` reports of that aircraft is the same fix: it is ignored
for a moving aircraft (re-anchoring it at the later time would move its prediction back);
for an aircraft standing still (velocity 0, e.g. parked on the ground) it refreshes the fix
time, which keeps it alive without changing its prediction. A report whose fix time is
older than the stored one (a larger tslc) is ignored. The picture keeps at most
``max_aircraft`` aircraft within ``max_range`` metres (horizontally) of the reference point
(home, or :meth:`TrafficPicture.set_reference`), preferring the nearest: a new aircraft
nearer than the farthest one tracked replaces it. Reports of ``ownship_icao`` (the vehicle's
own transponder, heard by its own receiver) are ignored. A clock that goes back by more than
a second (the vehicle rebooted) clears the picture. Drops (stale, out of range, replaced by a
nearer aircraft, clock reset) bump :meth:`TrafficPicture.version` but do not "matter": they
only free airspace.

When a report matters
---------------------
A new aircraft always matters. For a known one, the new prediction p_new is compared with
the prediction p_ref the picture last reported as mattering for that aircraft (what the
planner last saw, so that many small changes add up): the report matters when

    max over t in [now, now + lookahead] of |p_new(t) - p_ref(t)| > replan_shift.

p_new - p_ref is affine in t, so its norm is convex and the maximum is at an end of the
window. The norm is 3-D when both altitudes are known, horizontal when neither is; a change
between known and unknown altitude always matters.

Obstacles and clearance
-----------------------
The protection volume of an aircraft is the vertical cylinder of radius ``radius`` and
half height ``height`` (+ ``baro_margin`` for pressure altitudes) around its predicted
position. :meth:`TrafficPicture.obstacles` gives, for each aircraft whose band reaches the
vehicle's altitude at some time of ``[t0, t0 + lookahead]`` (up is affine in t, so that is
an interval test), a regular polygon with ``sides`` sides circumscribing the circle
(circumradius ``radius / cos(pi / sides)``), centred on the prediction at ``t0`` and moving
with the aircraft's horizontal velocity: at plan time tau its polygon contains the circle
around ``p(t0 + tau)``. With ``area`` (the workspace), only aircraft whose polygon sweeps
over it within the horizon become obstacles. :meth:`TrafficPicture.clearance` is the least
horizontal distance from sampled positions to the predicted centres minus the radius, over
the samples where the vehicle's altitude is inside the aircraft's band.

Staleness: an aircraft whose fix is older than ``stale_after`` is dropped by
:meth:`TrafficPicture.prune` and by every :meth:`TrafficPicture.update` (with its ``now``).
"""

from __future__ import annotations

import logging
import math
import threading
from collections import Counter, deque
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from numbers import Real
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as _mav
from pyproj import Geod
from shapely.geometry import LineString, Point, Polygon, box
from shapely.geometry.base import BaseGeometry

from encoders.regions import Region
from mission_server.missions.geodesy import LocalFrame

log = logging.getLogger(__name__)

__all__ = [
    "ADSB_ALTITUDE_TYPE_GEOMETRIC",
    "ADSB_ALTITUDE_TYPE_PRESSURE_QNH",
    "Intruder",
    "TrafficError",
    "TrafficPicture",
    "TrafficSettings",
]

# ADSB_FLAGS and ADSB_ALTITUDE_TYPE (MAVLink common.xml), from pymavlink's dialect
ADSB_FLAGS_VALID_COORDS = _mav.ADSB_FLAGS_VALID_COORDS
ADSB_FLAGS_VALID_ALTITUDE = _mav.ADSB_FLAGS_VALID_ALTITUDE
ADSB_FLAGS_VALID_HEADING = _mav.ADSB_FLAGS_VALID_HEADING
ADSB_FLAGS_VALID_VELOCITY = _mav.ADSB_FLAGS_VALID_VELOCITY
ADSB_FLAGS_VALID_CALLSIGN = _mav.ADSB_FLAGS_VALID_CALLSIGN
ADSB_FLAGS_VALID_SQUAWK = _mav.ADSB_FLAGS_VALID_SQUAWK
ADSB_FLAGS_SIMULATED = _mav.ADSB_FLAGS_SIMULATED
ADSB_FLAGS_VERTICAL_VELOCITY_VALID = _mav.ADSB_FLAGS_VERTICAL_VELOCITY_VALID
ADSB_ALTITUDE_TYPE_PRESSURE_QNH = _mav.ADSB_ALTITUDE_TYPE_PRESSURE_QNH
ADSB_ALTITUDE_TYPE_GEOMETRIC = _mav.ADSB_ALTITUDE_TYPE_GEOMETRIC

_GEOD = Geod(ellps="WGS84")
_DIRECTION_STEP = 10.0  # m along the geodesic to get the local direction of a course
_MIN_TRACK_DT = 0.5     # s between two fixes to estimate a velocity from them
_RECENT = 8             # reports remembered per aircraft to recognise duplicates
_CLOCK_BACK = 1.0       # s: a clock going back more than this resets the picture
_CIRCUMRADIUS_PAD = 1e-6  # m, so that the polygon contains the circle despite rounding


class TrafficError(ValueError):
    """Traffic settings or arguments that cannot be used; ``key`` names the setting, if any."""

    def __init__(self, message: str, key: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.key = key


def _number(value: Any) -> bool:
    return isinstance(value, Real) and not isinstance(value, bool)


# ----------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class TrafficSettings:
    """How air traffic becomes obstacles (config section ``traffic:``).

    radius (m): horizontal radius of the protection volume around each aircraft.
    height (m): half height, the volume spans the aircraft's altitude +- height.
    stale_after (s): an aircraft whose fix is older than this is dropped by ``prune``.
    replan_shift (m): a report whose prediction differs by more than this (anywhere within
    ``lookahead`` s) from the last one that mattered matters.
    lookahead (s): the window of that comparison and of the vertical test of ``obstacles``.
    max_speed (m/s): faster reports (reported or estimated speed) are rejected.
    sides: number of sides of the obstacle polygon (8 to 16).
    max_aircraft: most aircraft kept (the nearest to the reference point).
    max_range (m): aircraft farther than this from the reference point are ignored.
    baro_margin (m): extra half height for aircraft reporting a pressure (QNH) altitude.
    ownship_icao: the vehicle's own transponder address (an int, or hex digits as a string):
    its reports are ignored, or an on-board receiver hearing the vehicle's own ADS-B out
    would make the vehicle an obstacle to itself. None: no own transponder.
    """

    radius: float = 15.0
    height: float = 15.0
    stale_after: float = 5.0
    replan_shift: float = 1.0
    lookahead: float = 30.0
    max_speed: float = 100.0
    sides: int = 12
    max_aircraft: int = 25
    max_range: float = 5000.0
    baro_margin: float = 0.0
    ownship_icao: int | None = None

    def __post_init__(self) -> None:
        own = self.ownship_icao
        if isinstance(own, str):
            try:
                own = int(own, 16)
            except ValueError:
                raise TrafficError(f"ownship_icao must be an address (int or hex digits), got {own!r}",
                                   "ownship_icao") from None
        if own is not None and (isinstance(own, bool) or not isinstance(own, (int, np.integer))
                                or not 0 <= own <= 0xFFFFFFFF):
            raise TrafficError(f"ownship_icao must be an address from 0 to 0xFFFFFF, got {own!r}", "ownship_icao")
        object.__setattr__(self, "ownship_icao", None if own is None else int(own))
        positive = {"radius": "m", "height": "m", "stale_after": "s", "max_speed": "m/s", "max_range": "m"}
        non_negative = {"replan_shift": "m", "lookahead": "s", "baro_margin": "m"}
        for name, unit in {**positive, **non_negative}.items():
            v = getattr(self, name)
            if not _number(v) or math.isnan(v):
                raise TrafficError(f"{name} must be a number ({unit}), got {v!r}", name)
            if name != "max_range" and not math.isfinite(v):
                raise TrafficError(f"{name} must be finite, got {v!r}", name)
            if name in positive and not v > 0:
                raise TrafficError(f"{name} must be > 0 {unit}, got {v!r}", name)
            if name in non_negative and v < 0:
                raise TrafficError(f"{name} must be >= 0 {unit}, got {v!r}", name)
            object.__setattr__(self, name, float(v))
        for name, lo, hi in (("sides", 8, 16), ("max_aircraft", 1, None)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo or (hi is not None and v > hi):
                bound = f"from {lo} to {hi}" if hi is not None else f">= {lo}"
                raise TrafficError(f"{name} must be an integer {bound}, got {v!r}", name)
            object.__setattr__(self, name, int(v))

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any] | None, where: str = "traffic") -> TrafficSettings:
        """Settings from a config section; None (an empty section) gives the defaults.

        Raises TrafficError naming ``where.key`` for an unknown key or a bad value.
        """
        if data is None:
            return cls()
        if not isinstance(data, Mapping):
            raise TrafficError(f"{where}: expected a mapping of settings, got {type(data).__name__}")
        known = [f.name for f in fields(cls)]
        for key in data:
            if key not in known:
                raise TrafficError(f"{where}.{key}: unknown setting; known: {', '.join(known)}", str(key))
        try:
            return cls(**{str(k): v for k, v in data.items()})
        except TrafficError as exc:
            raise TrafficError(f"{where}.{exc.key}: {exc.message}", exc.key) from None


# ----------------------------------------------------------------------------- intruder
@dataclass(frozen=True, eq=False)
class Intruder:
    """One aircraft: position (east, north, up) m at ``t_fix`` (caller's clock), velocity m/s.

    ``up`` is NaN when the altitude is unknown (the aircraft then counts at every altitude).
    ``velocity_source``: "reported", "estimated" (from two fixes) or "none" (assumed still).
    Arrays are read-only; equality is identity (arrays do not compare to one truth value).
    """

    icao: int
    callsign: str
    position: np.ndarray
    velocity: np.ndarray
    t_fix: float
    altitude_type: int = ADSB_ALTITUDE_TYPE_GEOMETRIC
    emitter_type: int = 0
    squawk: int | None = None
    simulated: bool = False
    velocity_source: str = "reported"

    def __post_init__(self) -> None:
        p = np.array(self.position, dtype=float).reshape(-1)
        v = np.array(self.velocity, dtype=float).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p[:2])):
            raise TrafficError(f"intruder {self.icao:06X}: position must be finite (east, north, up), "
                               f"got {self.position!r}")
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise TrafficError(f"intruder {self.icao:06X}: velocity must be finite (v_east, v_north, v_up), "
                               f"got {self.velocity!r}")
        if not (_number(self.t_fix) and math.isfinite(self.t_fix)):
            raise TrafficError(f"intruder {self.icao:06X}: t_fix must be a finite time, got {self.t_fix!r}")
        p.setflags(write=False)
        v.setflags(write=False)
        object.__setattr__(self, "position", p)
        object.__setattr__(self, "velocity", v)
        object.__setattr__(self, "t_fix", float(self.t_fix))

    @property
    def name(self) -> str:
        """The ICAO address as six hex digits (``ABC123``)."""
        return f"{self.icao:06X}"

    @property
    def altitude_known(self) -> bool:
        return bool(np.isfinite(self.position[2]))

    @property
    def speed(self) -> float:
        """Horizontal speed, m/s."""
        return float(np.hypot(self.velocity[0], self.velocity[1]))

    def predict(self, t: float | np.ndarray) -> np.ndarray:
        """Constant-velocity position at time(s) t: (3,) for a scalar, (n, 3) for an array."""
        ta = np.asarray(t, dtype=float)
        if ta.ndim == 0:
            return self.position + self.velocity * (float(ta) - self.t_fix)
        return self.position[None, :] + (ta.reshape(-1) - self.t_fix)[:, None] * self.velocity[None, :]


@dataclass
class _Track:
    intruder: Intruder
    reference: Intruder                       # the prediction the planner last saw
    recent: deque = field(default_factory=lambda: deque(maxlen=_RECENT))


def _clean_callsign(raw: Any) -> str:
    if isinstance(raw, (bytes, bytearray)):
        raw = bytes(raw).split(b"\x00", 1)[0].decode("ascii", errors="replace")
    text = str(raw).split("\x00", 1)[0]
    return "".join(c for c in text if c.isprintable() and c.isascii()).strip()


# ----------------------------------------------------------------------------- picture
class TrafficPicture:
    """The aircraft heard, their predictions and the obstacles they make. Thread-safe.

    Times (``now``, ``t0``, ``times``) are the caller's clock; the mission manager passes the
    vehicle's time. See the module docstring for the rules.
    """

    def __init__(self, settings: TrafficSettings, frame: LocalFrame) -> None:
        if not isinstance(settings, TrafficSettings):
            raise TrafficError(f"settings must be TrafficSettings, got {type(settings).__name__}")
        if not isinstance(frame, LocalFrame):
            raise TrafficError("frame must be a mission_server.missions.geodesy.LocalFrame, "
                               f"got {type(frame).__name__}")
        self.settings = settings
        self.frame = frame
        self._lock = threading.RLock()
        self._tracks: dict[int, _Track] = {}
        self._version = 0
        self._last_now: float | None = None
        self._reference = np.zeros(2)
        self._counts: Counter[str] = Counter()
        self.last_rejection: str | None = None

    # ------------------------------------------------------------------ reading
    def __len__(self) -> int:
        with self._lock:
            return len(self._tracks)

    def intruders(self) -> list[Intruder]:
        """The aircraft tracked, by ICAO address."""
        with self._lock:
            return [self._tracks[k].intruder for k in sorted(self._tracks)]

    def intruder(self, icao: int) -> Intruder | None:
        with self._lock:
            tr = self._tracks.get(int(icao))
            return None if tr is None else tr.intruder

    def version(self) -> int:
        """Bumps on every change that matters and on every drop."""
        with self._lock:
            return self._version

    def counts(self) -> dict[str, int]:
        """Reports by outcome: accepted, matters, duplicate, refreshed, and rejected:<reason>."""
        with self._lock:
            return dict(self._counts)

    def set_reference(self, position: np.ndarray | tuple[float, float]) -> None:
        """The point (east, north) m from which ``max_range`` and "nearest" are measured (default home)."""
        p = np.asarray(position, dtype=float).reshape(-1)[:2]
        if p.shape != (2,) or not np.all(np.isfinite(p)):
            raise TrafficError(f"reference must be a finite (east, north), got {position!r}")
        with self._lock:
            self._reference = p

    def half_height(self, intruder: Intruder) -> float:
        """Half height of the vertical band of ``intruder`` (height, + baro_margin for QNH altitudes)."""
        extra = self.settings.baro_margin if intruder.altitude_type == ADSB_ALTITUDE_TYPE_PRESSURE_QNH else 0.0
        return self.settings.height + extra

    # ------------------------------------------------------------------ updating
    def update(self, msg: Any, now: float) -> bool:
        """Take one ADSB_VEHICLE report received at ``now``; True when it matters (replan).

        A report that cannot be used (see the module docstring) returns False; the reason is
        counted (``counts()``) and kept in ``last_rejection``. Every update also drops the
        aircraft that are stale at ``now`` (as ``prune``), so that a caller that forgets to
        prune still loses aircraft that went silent while others are heard. Raises
        TrafficError when ``msg`` is not an ADSB_VEHICLE message or ``now`` is not finite.
        """
        now = self._check_time(now, "now")
        kind = msg.get_type() if hasattr(msg, "get_type") else "ADSB_VEHICLE"
        if kind != "ADSB_VEHICLE":
            raise TrafficError(f"update expects an ADSB_VEHICLE message, got {kind}")
        try:
            decoded = self._decode(msg, now)
        except (AttributeError, TypeError, ValueError) as exc:
            raise TrafficError(f"update: not a usable ADSB_VEHICLE message ({exc})") from exc
        with self._lock:
            self._check_clock(now)
            self._prune(now)
            if isinstance(decoded, str):
                return self._reject(decoded, msg)
            return self._merge(decoded, now)

    def prune(self, now: float) -> list[int]:
        """Drop the aircraft whose fix is older than ``stale_after`` at ``now``; their ICAOs.

        Call it before planning (and periodically): aircraft that stop reporting are dropped
        only here and in ``update``.
        """
        now = self._check_time(now, "now")
        with self._lock:
            self._check_clock(now)
            return self._prune(now)

    def _prune(self, now: float) -> list[int]:
        gone = [k for k, tr in self._tracks.items() if now - tr.intruder.t_fix > self.settings.stale_after]
        for k in gone:
            del self._tracks[k]
        if gone:
            self._version += 1
            self._counts["dropped:stale"] += len(gone)
            log.info("traffic: dropped %s (stale)", ", ".join(f"{k:06X}" for k in gone))
        return sorted(gone)

    def clear(self) -> None:
        """Forget every aircraft."""
        with self._lock:
            if self._tracks:
                self._tracks.clear()
                self._version += 1

    # ------------------------------------------------------------------ obstacles
    def obstacles(self, t0: float, altitude: float, prefix: str = "ADSB", *, horizon: float | None = None,
                  area: Any = None) -> dict[str, Region]:
        """Moving obstacle regions at plan time 0 = ``t0`` for the vehicle at ``altitude`` m up.

        One ``Region`` per aircraft whose vertical band reaches ``altitude`` at some time of
        [t0, t0 + horizon] (``horizon`` defaults to ``lookahead``; always, when its altitude
        is unknown): the regular polygon with ``sides`` sides circumscribing the protection
        circle around the prediction at t0, moving with the aircraft's horizontal velocity.
        Named ``f"{prefix}{icao:06X}"``.

        ``area`` (optional: a shapely geometry, a Region, or (xmin, ymin, xmax, ymax)) keeps
        only the aircraft whose polygon sweeps over it during [t0, t0 + horizon], so that
        aircraft that cannot come near the workspace add no obstacle (and no binaries) to
        the plan.
        """
        t0 = self._check_time(t0, "t0")
        altitude = self._check_time(altitude, "altitude")
        s = self.settings
        H = s.lookahead if horizon is None else self._check_time(horizon, "horizon")
        if H < 0:
            raise TrafficError(f"horizon must be >= 0 s, got {horizon!r}")
        where = None if area is None else _as_area(area)
        n = s.sides
        R = s.radius / math.cos(math.pi / n) + _CIRCUMRADIUS_PAD
        angles = math.pi / n + 2.0 * math.pi * np.arange(n) / n   # flat edge facing east
        ring = np.column_stack([np.cos(angles), np.sin(angles)]) * R
        out: dict[str, Region] = {}
        for it in self.intruders():
            if not self._in_band_over(it, altitude, t0, t0 + H):
                continue
            c = it.predict(t0)[:2]
            if where is not None:
                c1 = it.predict(t0 + H)[:2]
                swept = (LineString([c, c1]) if np.any(c1 != c) else Point(*c)).buffer(R)
                if not swept.intersects(where):
                    continue
            name = f"{prefix}{it.icao:06X}"
            out[name] = Region(name, Polygon(ring + c), velocity=it.velocity[:2])
        return out

    def clearance(self, positions: np.ndarray, times: np.ndarray, altitude: float | np.ndarray) -> float:
        """min over samples and aircraft of (horizontal distance to the predicted centre - radius).

        ``positions`` (n, 2) east/north m, ``times`` (n,) (or a scalar) in the caller's clock,
        ``altitude`` m up, a scalar or one per sample. Only pairs where the altitude lies in the
        aircraft's band at that time count; inf when there are none.
        """
        P = np.asarray(positions, dtype=float)
        if P.ndim == 1:
            P = P.reshape(1, -1)
        if P.ndim != 2 or P.shape[1] != 2:
            raise TrafficError(f"clearance: positions must have shape (n, 2), got {np.shape(positions)}")
        n = P.shape[0]
        try:
            T = np.broadcast_to(np.asarray(times, dtype=float).reshape(-1) if np.ndim(times) else
                                np.asarray(times, dtype=float), (n,))
            A = np.broadcast_to(np.asarray(altitude, dtype=float).reshape(-1) if np.ndim(altitude) else
                                np.asarray(altitude, dtype=float), (n,))
        except ValueError:
            raise TrafficError(f"clearance: times and altitude must be scalars or have {n} values, got shapes "
                               f"{np.shape(times)} and {np.shape(altitude)}") from None
        if not (np.all(np.isfinite(P)) and np.all(np.isfinite(T)) and np.all(np.isfinite(A))):
            raise TrafficError("clearance: positions, times and altitude must be finite")
        best = math.inf
        for it in self.intruders():
            C = it.predict(T)
            d = np.hypot(P[:, 0] - C[:, 0], P[:, 1] - C[:, 1]) - self.settings.radius
            if it.altitude_known:
                d = d[np.abs(C[:, 2] - A) <= self.half_height(it)]
            if d.size:
                best = min(best, float(np.min(d)))
        return best

    # ------------------------------------------------------------------ internals
    @staticmethod
    def _check_time(value: Any, what: str) -> float:
        if not _number(value) or not math.isfinite(value):
            raise TrafficError(f"{what} must be a finite number, got {value!r}")
        return float(value)

    def _check_clock(self, now: float) -> None:
        if self._last_now is not None and now < self._last_now - _CLOCK_BACK:
            log.warning("traffic: clock went back from %.3f to %.3f; forgetting %d aircraft",
                        self._last_now, now, len(self._tracks))
            self.clear()
            self._counts["clock_reset"] += 1
            self._last_now = now
        else:
            self._last_now = now if self._last_now is None else max(now, self._last_now)

    def _reject(self, reason: str, msg: Any) -> bool:
        self._counts[f"rejected:{reason.split(':')[0]}"] += 1
        self.last_rejection = f"{int(getattr(msg, 'ICAO_address', 0)):06X}: {reason}"
        log.debug("traffic: report ignored, %s", self.last_rejection)
        return False

    def _decode(self, msg: Any, now: float) -> dict[str, Any] | str:
        """The report's fields in the local frame, or the reason it cannot be used."""
        flags = int(msg.flags)
        icao = int(msg.ICAO_address)
        if icao == self.settings.ownship_icao:
            return "ownship (our own transponder)"
        if not flags & ADSB_FLAGS_VALID_COORDS:
            return "no valid coordinates"
        lat_e7, lon_e7 = int(msg.lat), int(msg.lon)
        if lat_e7 == 0 and lon_e7 == 0:
            return "no valid coordinates: lat = lon = 0"
        lat, lon = lat_e7 * 1e-7, lon_e7 * 1e-7
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            return f"no valid coordinates: {lat}, {lon} out of range"
        tslc = int(msg.tslc)
        if tslc > self.settings.stale_after:
            return f"stale: tslc {tslc} s > stale_after"
        east, north = self.frame.to_local(lat, lon)
        up = float(msg.altitude) / 1000.0 - self.frame.home_alt if flags & ADSB_FLAGS_VALID_ALTITUDE else math.nan
        horizontal: np.ndarray | None = None
        if flags & ADSB_FLAGS_VALID_VELOCITY:
            speed = int(msg.hor_velocity) / 100.0
            if speed > self.settings.max_speed:
                return f"implausible: speed {speed:g} m/s > max_speed"
            if speed == 0.0:
                horizontal = np.zeros(2)
            elif flags & ADSB_FLAGS_VALID_HEADING:
                horizontal = speed * self._direction(lat, lon, (east, north), int(msg.heading) / 100.0)
        vz = 0.0
        if flags & (ADSB_FLAGS_VERTICAL_VELOCITY_VALID | ADSB_FLAGS_VALID_VELOCITY) and math.isfinite(up):
            vz = int(msg.ver_velocity) / 100.0
            if abs(vz) > self.settings.max_speed:
                return f"implausible: vertical speed {vz:g} m/s > max_speed"
        callsign = _clean_callsign(msg.callsign) if flags & ADSB_FLAGS_VALID_CALLSIGN else ""
        content = (lat_e7, lon_e7, int(msg.altitude) if flags & ADSB_FLAGS_VALID_ALTITUDE else None,
                   int(msg.heading) if flags & ADSB_FLAGS_VALID_HEADING else None,
                   int(msg.hor_velocity) if flags & ADSB_FLAGS_VALID_VELOCITY else None, vz)
        return {"icao": icao, "callsign": callsign, "position": np.array([east, north, up]),
                "horizontal": horizontal, "vz": vz, "t_fix": now - tslc, "content": content,
                "altitude_type": int(msg.altitude_type), "emitter_type": int(msg.emitter_type),
                "squawk": int(msg.squawk) if flags & ADSB_FLAGS_VALID_SQUAWK else None,
                "simulated": bool(flags & ADSB_FLAGS_SIMULATED)}

    def _direction(self, lat: float, lon: float, here: tuple[float, float], course_deg: float) -> np.ndarray:
        """Unit-speed local velocity (east, north) of a course over ground at (lat, lon)."""
        lon2, lat2, _ = _GEOD.fwd(lon, lat, course_deg, _DIRECTION_STEP)
        x2, y2 = self.frame.to_local(lat2, lon2)
        return np.array([x2 - here[0], y2 - here[1]]) / _DIRECTION_STEP

    def _merge(self, d: dict[str, Any], now: float) -> bool:
        icao = d["icao"]
        track = self._tracks.get(icao)
        if track is not None:
            old = track.intruder
            if d["content"] in track.recent:
                if not np.any(old.velocity) and d["t_fix"] > old.t_fix:
                    # the same report of an aircraft standing still: it is still there
                    track.intruder = _replace(old, t_fix=d["t_fix"])
                    self._counts["refreshed"] += 1
                else:
                    self._counts["duplicate"] += 1
                return False
            if d["t_fix"] < old.t_fix:
                return self._reject(f"out of order: fix {old.t_fix - d['t_fix']:.1f} s older than the last",
                                    _Icao(icao))
        horizontal, source = d["horizontal"], "reported"
        if horizontal is None:
            horizontal, source = np.zeros(2), "none"
            if track is not None:
                old = track.intruder
                dt = d["t_fix"] - old.t_fix
                if dt >= _MIN_TRACK_DT:
                    horizontal, source = (d["position"][:2] - old.position[:2]) / dt, "estimated"
                    if float(np.hypot(*horizontal)) > self.settings.max_speed:
                        return self._reject(f"implausible: moved at {float(np.hypot(*horizontal)):.0f} m/s "
                                            "since the last fix", _Icao(icao))
                else:  # too close in time to difference: keep what was known
                    horizontal = old.velocity[:2].copy()
                    source = "none" if old.velocity_source == "none" else "estimated"
        new = Intruder(icao, d["callsign"] or (track.intruder.callsign if track else ""), d["position"],
                       np.array([horizontal[0], horizontal[1], d["vz"]]), d["t_fix"],
                       altitude_type=d["altitude_type"], emitter_type=d["emitter_type"], squawk=d["squawk"],
                       simulated=d["simulated"], velocity_source=source)
        here = new.predict(now)[:2]
        if float(np.hypot(*(here - self._reference))) > self.settings.max_range:
            if track is not None:
                del self._tracks[icao]
                self._version += 1
                self._counts["dropped:range"] += 1
            return self._reject("out of range", _Icao(icao))
        if track is None:
            if len(self._tracks) >= self.settings.max_aircraft:
                far_icao, far_d = max(((k, float(np.hypot(*(t.intruder.predict(now)[:2] - self._reference))))
                                       for k, t in self._tracks.items()), key=lambda kv: kv[1])
                if far_d <= float(np.hypot(*(here - self._reference))):
                    return self._reject("table full of nearer aircraft", _Icao(icao))
                del self._tracks[far_icao]
                self._counts["dropped:farther"] += 1
                log.info("traffic: %06X replaces %06X (farther) in a full table", icao, far_icao)
            track = _Track(new, new)
            track.recent.append(d["content"])
            self._tracks[icao] = track
            self._counts["accepted"] += 1
            self._version += 1
            self._counts["matters"] += 1
            log.info("traffic: new aircraft %06X %s at (%.0f, %.0f, %.0f) m", icao, new.callsign,
                     *new.position)
            return True
        track.intruder = new
        track.recent.append(d["content"])
        self._counts["accepted"] += 1
        if self._shift(new, track.reference, now) > self.settings.replan_shift:
            track.reference = new
            self._version += 1
            self._counts["matters"] += 1
            return True
        return False

    def _shift(self, new: Intruder, ref: Intruder, now: float) -> float:
        """max over [now, now + lookahead] of |p_new - p_ref| (affine difference: ends suffice)."""
        if new.altitude_known != ref.altitude_known:
            return math.inf
        ends = np.array([now, now + self.settings.lookahead])
        diff = new.predict(ends) - ref.predict(ends)
        if not new.altitude_known:
            diff = diff[:, :2]
        return float(np.max(np.linalg.norm(diff, axis=1)))

    def _in_band_over(self, it: Intruder, altitude: float, t_a: float, t_b: float) -> bool:
        """Whether |up(t) - altitude| <= half height for some t in [t_a, t_b]."""
        if not it.altitude_known:
            return True
        u_a, u_b = it.predict(t_a)[2], it.predict(t_b)[2]
        lo, hi = min(u_a, u_b), max(u_a, u_b)
        gap = max(lo - altitude, altitude - hi, 0.0)
        return gap <= self.half_height(it)


def _as_area(area: Any) -> BaseGeometry:
    if isinstance(area, BaseGeometry):
        return area
    if isinstance(area, Region):
        return area.polygon
    try:
        xmin, ymin, xmax, ymax = (float(v) for v in area)
    except (TypeError, ValueError):
        raise TrafficError(f"area must be a shapely geometry, a Region or (xmin, ymin, xmax, ymax), "
                           f"got {area!r}") from None
    if not (xmin <= xmax and ymin <= ymax):
        raise TrafficError(f"area (xmin, ymin, xmax, ymax) has min > max: {area!r}")
    return box(xmin, ymin, xmax, ymax)


@dataclass(frozen=True)
class _Icao:
    ICAO_address: int


def _replace(it: Intruder, **changes: Any) -> Intruder:
    values = {f.name: getattr(it, f.name) for f in fields(it)}
    values.update(changes)
    return Intruder(**values)
