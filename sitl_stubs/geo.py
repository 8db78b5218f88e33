"""Frames of the stub vehicle: the planner's ENU frame, MAVLink's NED frame, and WGS84.

The simulation runs in the planner's local frame (x east, y north, z up; body frame
forward-left-up, Euler angles Z-Y-X as in :mod:`vehicles.plants`). MAVLink speaks local NED
(x north, y east, z down; body frame forward-right-down). With T the ENU <-> NED swap,

    (n, e, d) = (y, x, -z),

and for attitudes R_ned = T R_enu diag(1, -1, -1), whose Z-Y-X Euler angles are

    roll_ned = roll_enu,   pitch_ned = -pitch_enu,   yaw_ned = pi/2 - yaw_enu,

and body rates (p, q, r)_frd = (p, -q, -r)_flu.

Global coordinates: :class:`LocalFrame` maps local NED offsets from home to latitude,
longitude and altitude with pyproj's azimuthal equidistant projection centred on home
(WGS84): east and north are the projection's easting and northing, altitude is home
altitude minus down. Over the few hundred metres a mission covers this agrees with the
local tangent plane to well under a millimetre.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from pyproj import Transformer


def wrap_pi(angle: float) -> float:
    """``angle`` wrapped into [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def enu_to_ned(v: Sequence[float]) -> np.ndarray:
    """(x east, y north, z up) -> (north, east, down); NaN entries move with their axis."""
    return np.array([v[1], v[0], -v[2]], dtype=float)


ned_to_enu = enu_to_ned  # the swap is its own inverse


def yaw_enu_to_ned(yaw: float) -> float:
    """Heading from north, clockwise (NED yaw) of a yaw from east, counter-clockwise."""
    return wrap_pi(math.pi / 2.0 - yaw)


yaw_ned_to_enu = yaw_enu_to_ned  # also its own inverse


def attitude_enu_to_ned(roll: float, pitch: float, yaw: float) -> tuple[float, float, float]:
    """Z-Y-X Euler angles of a forward-left-up body in ENU -> forward-right-down in NED."""
    return roll, -pitch, yaw_enu_to_ned(yaw)


def rates_flu_to_frd(p: float, q: float, r: float) -> tuple[float, float, float]:
    """Body rates about forward-left-up axes -> forward-right-down axes."""
    return p, -q, -r


class LocalFrame:
    """Local NED offsets from a home point <-> WGS84 latitude, longitude, altitude.

    ``home_alt`` is metres above mean sea level, as MAVLink's ``alt`` fields.
    """

    def __init__(self, home_lat: float, home_lon: float, home_alt: float) -> None:
        if not (-90.0 <= home_lat <= 90.0 and -180.0 <= home_lon <= 180.0):
            raise ValueError(f"home latitude must be in [-90, 90] and longitude in "
                             f"[-180, 180] degrees, got {home_lat}, {home_lon}")
        if not math.isfinite(home_alt):
            raise ValueError(f"home altitude must be a finite number of metres, got {home_alt}")
        self.home_lat = float(home_lat)
        self.home_lon = float(home_lon)
        self.home_alt = float(home_alt)
        proj = (f"+proj=aeqd +lat_0={self.home_lat!r} +lon_0={self.home_lon!r} "
                "+datum=WGS84 +units=m +no_defs")
        self._fwd = Transformer.from_crs("EPSG:4326", proj, always_xy=True)
        self._inv = Transformer.from_crs(proj, "EPSG:4326", always_xy=True)

    def to_global(self, north: float, east: float, down: float) -> tuple[float, float, float]:
        """(lat deg, lon deg, alt m AMSL) of a local NED point."""
        lon, lat = self._inv.transform(east, north)
        return float(lat), float(lon), self.home_alt - down

    def to_local(self, lat: float, lon: float, alt: float) -> tuple[float, float, float]:
        """(north, east, down) in metres of a WGS84 point with altitude in m AMSL."""
        east, north = self._fwd.transform(lon, lat)
        return float(north), float(east), self.home_alt - alt
