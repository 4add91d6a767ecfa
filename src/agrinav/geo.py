"""Geodetic <-> local ENU (east, north, up) conversion about a datum, WGS84.

The localization works in a local tangent plane ("map" frame, x east, y north, REP-105) whose
origin is a datum (latitude, longitude, altitude). Conversions go through ECEF, so they are exact
to well below a millimetre over a field-sized area.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

_A = 6378137.0  # WGS84 semi-major axis (m)
_F = 1.0 / 298.257223563
_E2 = _F * (2.0 - _F)  # first eccentricity squared


def geodetic_to_ecef(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    s, c = math.sin(lat), math.cos(lat)
    n = _A / math.sqrt(1.0 - _E2 * s * s)
    return ((n + alt_m) * c * math.cos(lon), (n + alt_m) * c * math.sin(lon), (n * (1.0 - _E2) + alt_m) * s)


def ecef_to_geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
    """Bowring's iteration (converges to < 1e-9 deg in a few steps)."""
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    lat = math.atan2(z, p * (1.0 - _E2))
    alt = 0.0
    for _ in range(6):
        s = math.sin(lat)
        n = _A / math.sqrt(1.0 - _E2 * s * s)
        alt = p / math.cos(lat) - n
        lat = math.atan2(z, p * (1.0 - _E2 * n / (n + alt)))
    return math.degrees(lat), math.degrees(lon), alt


@dataclass(frozen=True)
class LocalFrame:
    """An ENU tangent plane at a datum."""

    lat0_deg: float
    lon0_deg: float
    alt0_m: float = 0.0

    def _rot(self):
        lat, lon = math.radians(self.lat0_deg), math.radians(self.lon0_deg)
        sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
        # rows: east, north, up expressed in ECEF
        return ((-so, co, 0.0), (-sl * co, -sl * so, cl), (cl * co, cl * so, sl))

    def to_enu(self, lat_deg: float, lon_deg: float, alt_m: float = 0.0) -> tuple[float, float, float]:
        x0, y0, z0 = geodetic_to_ecef(self.lat0_deg, self.lon0_deg, self.alt0_m)
        x, y, z = geodetic_to_ecef(lat_deg, lon_deg, alt_m)
        d = (x - x0, y - y0, z - z0)
        r = self._rot()
        return tuple(sum(r[i][j] * d[j] for j in range(3)) for i in range(3))  # type: ignore[return-value]

    def to_geodetic(self, e: float, n: float, u: float = 0.0) -> tuple[float, float, float]:
        x0, y0, z0 = geodetic_to_ecef(self.lat0_deg, self.lon0_deg, self.alt0_m)
        r = self._rot()
        d = [r[0][j] * e + r[1][j] * n + r[2][j] * u for j in range(3)]  # transpose
        return ecef_to_geodetic(x0 + d[0], y0 + d[1], z0 + d[2])
