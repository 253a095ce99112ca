"""WGS84 <-> local ENU about a site origin (pymap3d underneath).

The default origin is ArduPilot SITL's default home; the simulated area of operation
[0, 500 m]^2 has its south-west corner at the origin.
"""
from __future__ import annotations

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
    def parse(cls, text: str) -> "Origin":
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
