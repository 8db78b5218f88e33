"""Latitude / longitude / altitude <-> local metres around home, and ENU <-> NED.

The local frame
---------------
:class:`LocalFrame` maps WGS84 geodetic coordinates to local metres around a home point
(lat0, lon0, alt0) with PROJ's ellipsoidal *azimuthal equidistant* projection centred at
home (``+proj=aeqd +lat_0=lat0 +lon_0=lon0 +ellps=WGS84``):

    x_east, y_north = aeqd(lat, lon),      up = alt - alt0.

The horizontal projection preserves the geodesic distance and azimuth from home exactly, so
a point d metres from home along azimuth a (clockwise from north) is at
(x, y) = (d sin a, d cos a); distances between two other points are distorted by a relative
error of about (d / R)^2 / 6 (R = 6371 km): below 1e-6 within 10 km. This is the projection
PX4 uses for its local position (``MapProjection``, there on a sphere), so the local frame
agrees with the vehicle's LOCAL_POSITION_NED up to that sphere-vs-ellipsoid difference.
Altitude is kept as a difference (the local frame is not a tangent plane: "up" is the
altitude above home, not the height above the plane at home), so that horizontal positions
do not depend on altitude. The round trip ``to_global(*to_local(p))`` is exact to well below
1 mm over 10 km (tested).

ENU and NED
-----------
Scenario files and the planner use ENU (x east, y north, z up); MAVLink's
``MAV_FRAME_LOCAL_NED`` is x north, y east, z down. :func:`enu_to_ned` and
:func:`ned_to_enu` swap the horizontal axes and negate the vertical one; the same maps apply
to velocities and accelerations.
"""

from __future__ import annotations

import math
from typing import overload

import numpy as np
from pyproj import CRS, Transformer

__all__ = ["GeodesyError", "LocalFrame", "enu_to_ned", "ned_to_enu", "enu_to_ned_array", "ned_to_enu_array"]

ArrayLike = float | np.ndarray


class GeodesyError(ValueError):
    """Coordinates that cannot be used (out of range, not finite)."""


def _check_latlon(lat: float, lon: float, what: str) -> None:
    if not (isinstance(lat, (int, float)) and isinstance(lon, (int, float))):
        raise GeodesyError(f"{what}: latitude and longitude must be numbers, got {lat!r}, {lon!r}")
    if not (math.isfinite(lat) and math.isfinite(lon)):
        raise GeodesyError(f"{what}: latitude and longitude must be finite, got {lat!r}, {lon!r}")
    if not -90.0 <= lat <= 90.0:
        raise GeodesyError(f"{what}: latitude {lat!r} deg is outside [-90, 90]")
    if not -180.0 <= lon <= 180.0:
        raise GeodesyError(f"{what}: longitude {lon!r} deg is outside [-180, 180]")


class LocalFrame:
    """Local metres (x east, y north, up) around ``home`` (degrees, degrees, metres).

    ``to_local(lat, lon)`` -> (x, y); ``to_local(lat, lon, alt)`` -> (x, y, up);
    ``to_global(x, y, up=0)`` -> (lat, lon, alt). Scalars give floats, arrays give arrays.
    See the module docstring for the projection.
    """

    def __init__(self, home_lat: float, home_lon: float, home_alt: float = 0.0) -> None:
        home_lat, home_lon = float(home_lat), float(home_lon)
        _check_latlon(home_lat, home_lon, "home")
        if abs(home_lat) > 89.9:
            raise GeodesyError(f"home: latitude {home_lat!r} deg is too close to a pole for a local frame")
        home_alt = float(home_alt)
        if not math.isfinite(home_alt):
            raise GeodesyError(f"home: altitude must be finite, got {home_alt!r}")
        self.home_lat = home_lat
        self.home_lon = home_lon
        self.home_alt = home_alt
        crs = CRS.from_proj4(f"+proj=aeqd +lat_0={home_lat!r} +lon_0={home_lon!r} +x_0=0 +y_0=0 "
                             "+ellps=WGS84 +units=m +no_defs")
        # always_xy: (lon, lat) in, (x, y) out, whatever the CRS axis order
        self._fwd = Transformer.from_crs("EPSG:4326", crs, always_xy=True)

    @property
    def home(self) -> tuple[float, float, float]:
        return (self.home_lat, self.home_lon, self.home_alt)

    def __repr__(self) -> str:
        return f"LocalFrame(home_lat={self.home_lat!r}, home_lon={self.home_lon!r}, home_alt={self.home_alt!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, LocalFrame) and self.home == other.home

    def __hash__(self) -> int:
        return hash(self.home)

    @overload
    def to_local(self, lat: ArrayLike, lon: ArrayLike) -> tuple[ArrayLike, ArrayLike]: ...

    @overload
    def to_local(self, lat: ArrayLike, lon: ArrayLike, alt: ArrayLike) -> tuple[ArrayLike, ArrayLike, ArrayLike]: ...

    def to_local(self, lat, lon, alt=None):
        """(x_east, y_north) metres of (lat, lon) degrees; with ``alt`` also up = alt - home_alt."""
        la = np.asarray(lat, dtype=float)
        lo = np.asarray(lon, dtype=float)
        if not (np.all(np.isfinite(la)) and np.all(np.isfinite(lo))):
            raise GeodesyError("latitude and longitude must be finite")
        if np.any(np.abs(la) > 90.0) or np.any(np.abs(lo) > 180.0):
            raise GeodesyError("latitude must lie in [-90, 90] and longitude in [-180, 180] degrees")
        x, y = self._fwd.transform(lo, la)
        x, y = _like(x, lat, lon), _like(y, lat, lon)
        if alt is None:
            return x, y
        up = np.asarray(alt, dtype=float) - self.home_alt
        return x, y, (float(up) if up.ndim == 0 else up)

    def to_global(self, x: ArrayLike, y: ArrayLike, up: ArrayLike = 0.0) -> tuple[ArrayLike, ArrayLike, ArrayLike]:
        """(lat, lon, alt) of local (x_east, y_north, up) metres; alt = home_alt + up."""
        xa = np.asarray(x, dtype=float)
        ya = np.asarray(y, dtype=float)
        if not (np.all(np.isfinite(xa)) and np.all(np.isfinite(ya))):
            raise GeodesyError("local coordinates must be finite")
        lon, lat = self._fwd.transform(xa, ya, direction="INVERSE")
        alt = np.asarray(up, dtype=float) + self.home_alt
        return _like(lat, x, y), _like(lon, x, y), (float(alt) if alt.ndim == 0 else alt)

    def to_local_points(self, latlon: np.ndarray) -> np.ndarray:
        """Rows [lat, lon] (degrees) -> rows [x_east, y_north] (metres), shape (n, 2)."""
        a = np.asarray(latlon, dtype=float).reshape(-1, 2)
        x, y = self.to_local(a[:, 0], a[:, 1])
        return np.column_stack([x, y])

    def to_global_points(self, xy: np.ndarray) -> np.ndarray:
        """Rows [x_east, y_north] (metres) -> rows [lat, lon] (degrees), shape (n, 2)."""
        a = np.asarray(xy, dtype=float).reshape(-1, 2)
        lat, lon, _ = self.to_global(a[:, 0], a[:, 1])
        return np.column_stack([lat, lon])


def _like(value, *inputs):
    """A float when every input was a scalar, else an array."""
    if all(np.ndim(i) == 0 for i in inputs):
        return float(np.asarray(value).reshape(-1)[0]) if np.ndim(value) else float(value)
    return np.asarray(value, dtype=float)


def enu_to_ned(east: ArrayLike, north: ArrayLike, up: ArrayLike = 0.0) -> tuple[ArrayLike, ArrayLike, ArrayLike]:
    """(north, east, down) = (north, east, -up): ENU -> NED (positions, velocities, accelerations)."""
    return north, east, -np.asarray(up) if np.ndim(up) else -float(up)


def ned_to_enu(north: ArrayLike, east: ArrayLike, down: ArrayLike = 0.0) -> tuple[ArrayLike, ArrayLike, ArrayLike]:
    """(east, north, up) = (east, north, -down): NED -> ENU."""
    return east, north, -np.asarray(down) if np.ndim(down) else -float(down)


def enu_to_ned_array(a: np.ndarray) -> np.ndarray:
    """Rows [e, n] or [e, n, u] -> rows [n, e] or [n, e, d] (last axis of length 2 or 3)."""
    v = np.asarray(a, dtype=float)
    if v.shape[-1] == 2:
        return v[..., ::-1].copy()
    if v.shape[-1] == 3:
        return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)
    raise ValueError(f"expected a last axis of length 2 or 3, got shape {v.shape}")


def ned_to_enu_array(a: np.ndarray) -> np.ndarray:
    """Rows [n, e] or [n, e, d] -> rows [e, n] or [e, n, u]; the inverse of :func:`enu_to_ned_array`."""
    return enu_to_ned_array(a)  # the map is an involution
