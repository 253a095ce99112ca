"""WGS84 <-> local ENU about a site origin (pymap3d underneath).

The default origin is ArduPilot SITL's default home; the simulated area of operation
[0, 500 m]^2 has its south-west corner at the origin.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymap3d


@dataclass(frozen=True)
class Origin:
    """Site origin: geodetic latitude/longitude in degrees, altitude in metres above MSL."""

    lat_deg: float = -35.363261
    lon_deg: float = 149.165230
    alt_m: float = 584.0

    def __post_init__(self) -> None:
        if not (-90.0 <= self.lat_deg <= 90.0) or not (-180.0 <= self.lon_deg <= 180.0):
            raise ValueError(
                f"origin {self.lat_deg},{self.lon_deg} is outside WGS84: expected lat in [-90, 90] and lon in [-180, 180] degrees"
            )

    @classmethod
    def parse(cls, text: str) -> Origin:
        """Parse 'LAT,LON,ALT' (degrees, degrees, metres MSL)."""
        parts = text.split(",")
        try:
            if len(parts) != 3:
                raise ValueError
            lat, lon, alt = (float(p) for p in parts)
        except ValueError:
            raise ValueError(f"bad origin {text!r}: expected LAT,LON,ALT such as -35.363261,149.165230,584") from None
        return cls(lat, lon, alt)

    def __str__(self) -> str:
        return f"{self.lat_deg},{self.lon_deg},{self.alt_m}"


def enu_to_geodetic(p_enu_m: np.ndarray, origin: Origin) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ENU metres (..., 3) -> (lat_deg, lon_deg, alt_m MSL), each of shape (...)."""
    p = np.asarray(p_enu_m, dtype=float)
    return pymap3d.enu2geodetic(p[..., 0], p[..., 1], p[..., 2], origin.lat_deg, origin.lon_deg, origin.alt_m)


def geodetic_to_enu(lat_deg, lon_deg, alt_m, origin: Origin) -> np.ndarray:
    """(lat_deg, lon_deg, alt_m MSL) -> ENU metres of shape (..., 3)."""
    e, n, u = pymap3d.geodetic2enu(lat_deg, lon_deg, alt_m, origin.lat_deg, origin.lon_deg, origin.alt_m)
    return np.stack([np.asarray(e, float), np.asarray(n, float), np.asarray(u, float)], axis=-1)


class EnuFrame:
    """Scalar WGS84 -> ENU about one origin, in plain `math` (~1 µs a call against ~18 µs for a
    scalar pymap3d call): the decoder's hot path. Same ellipsoid and result as `geodetic_to_enu`
    (agreement to well under a millimetre over the area is tested)."""

    _A = 6378137.0
    _F = 1.0 / 298.257223563
    _E2 = _F * (2.0 - _F)

    def __init__(self, origin: Origin):
        self.origin = origin
        lat0, lon0 = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
        self._sl0, self._cl0 = math.sin(lat0), math.cos(lat0)
        self._so0, self._co0 = math.sin(lon0), math.cos(lon0)
        self._x0, self._y0, self._z0 = self._ecef(origin.lat_deg, origin.lon_deg, origin.alt_m)

    def _ecef(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        lat, lon = math.radians(lat_deg), math.radians(lon_deg)
        sl, cl = math.sin(lat), math.cos(lat)
        n = self._A / math.sqrt(1.0 - self._E2 * sl * sl)
        return (n + alt_m) * cl * math.cos(lon), (n + alt_m) * cl * math.sin(lon), (n * (1.0 - self._E2) + alt_m) * sl

    def to_enu(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m) -> (east_m, north_m, up_m) about the origin."""
        x, y, z = self._ecef(lat_deg, lon_deg, alt_m)
        dx, dy, dz = x - self._x0, y - self._y0, z - self._z0
        e = -self._so0 * dx + self._co0 * dy
        t = self._co0 * dx + self._so0 * dy
        n = -self._sl0 * t + self._cl0 * dz
        u = self._cl0 * t + self._sl0 * dz
        return e, n, u

    def to_geodetic(self, e_m: float, n_m: float, u_m: float) -> tuple[float, float, float]:
        """(east_m, north_m, up_m) about the origin -> (lat_deg, lon_deg, alt_m); the inverse of
        `to_enu` (fixed-point latitude iteration, converged far below a millimetre)."""
        t = -self._sl0 * n_m + self._cl0 * u_m
        x = self._x0 + self._co0 * t - self._so0 * e_m
        y = self._y0 + self._so0 * t + self._co0 * e_m
        z = self._z0 + self._cl0 * n_m + self._sl0 * u_m
        lon = math.atan2(y, x)
        p = math.hypot(x, y)
        lat = math.atan2(z, p * (1.0 - self._E2))
        h = 0.0
        for _ in range(5):
            sl = math.sin(lat)
            nn = self._A / math.sqrt(1.0 - self._E2 * sl * sl)
            h = p / math.cos(lat) - nn
            lat = math.atan2(z, p * (1.0 - self._E2 * nn / (nn + h)))
        return math.degrees(lat), math.degrees(lon), h
