"""Geo-referencing: a city's local metres (x east, y north, z up) and WGS84 longitude / latitude.

A city's field corner (0, 0) sits at `origin_lonlat`. Local metres are a transverse Mercator projection
centred on that origin (pyproj, WGS84 ellipsoid, scale 1 at the centre), optionally turned: with
`rotation_deg` the field's x axis points that many degrees counter-clockwise from east. Over a few
kilometres the scale error of the projection is under 1e-7 (well under a centimetre).
"""

from __future__ import annotations

import math

import numpy as np
from pyproj import Transformer


class GeoError(ValueError):
    """An origin or coordinate that cannot be geo-referenced."""


def check_lonlat(lon: float, lat: float, what: str = "origin") -> tuple[float, float]:
    """`(lon, lat)` as floats, or `GeoError` naming `what` when it is not a WGS84 position."""
    try:
        lon, lat = float(lon), float(lat)
    except (TypeError, ValueError):
        raise GeoError(f"{what} must be two numbers (longitude, latitude), got {lon!r}, {lat!r}") from None
    if not (math.isfinite(lon) and math.isfinite(lat) and -180.0 <= lon <= 180.0 and -90.0 <= lat <= 90.0):
        raise GeoError(f"{what} ({lon}, {lat}) is outside WGS84: longitude must be in [-180, 180] and "
                       f"latitude in [-90, 90] degrees")
    if abs(lat) > 85.0:
        raise GeoError(f"{what} latitude {lat} is too close to a pole for a local frame (|lat| <= 85)")
    return lon, lat


class LocalFrame:
    """Local metres about `origin_lonlat` and back; arrays in, arrays out (float64)."""

    def __init__(self, origin_lonlat: tuple[float, float], rotation_deg: float = 0.0):
        self.lon0, self.lat0 = check_lonlat(*origin_lonlat)
        if not math.isfinite(float(rotation_deg)):
            raise GeoError(f"rotation must be a finite number of degrees, got {rotation_deg!r}")
        self.rotation_deg = float(rotation_deg)
        proj = (f"+proj=tmerc +lat_0={self.lat0!r} +lon_0={self.lon0!r} +k=1 +x_0=0 +y_0=0 "
                f"+ellps=WGS84 +units=m +no_defs")
        self._to_local = Transformer.from_crs("EPSG:4326", proj, always_xy=True)
        self._to_lonlat = Transformer.from_crs(proj, "EPSG:4326", always_xy=True)
        a = math.radians(self.rotation_deg)
        self._cos, self._sin = math.cos(a), math.sin(a)

    def to_local(self, lon, lat) -> tuple[np.ndarray, np.ndarray]:
        """Local `(x, y)` metres of WGS84 degrees."""
        e, n = self._to_local.transform(np.asarray(lon, dtype=np.float64), np.asarray(lat, dtype=np.float64))
        e, n = np.asarray(e), np.asarray(n)
        return self._cos * e + self._sin * n, -self._sin * e + self._cos * n

    def to_lonlat(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """WGS84 `(lon, lat)` degrees of local metres."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        e, n = self._cos * x - self._sin * y, self._sin * x + self._cos * y
        lon, lat = self._to_lonlat.transform(e, n)
        return np.asarray(lon), np.asarray(lat)

    def compass_heading_deg(self, yaw_deg) -> np.ndarray:
        """Compass heading (0 = north, clockwise, [0, 360)) of a local yaw (0 = +x, counter-clockwise).
        The grid's convergence from true north grows with the distance east or west of the origin: about
        0.03 degrees 2 km away at mid latitudes (0.018 at 45, 0.031 at 60 degrees); it is ignored."""
        east_ccw = np.asarray(yaw_deg, dtype=np.float64) + self.rotation_deg
        return np.mod(90.0 - east_ccw, 360.0)
