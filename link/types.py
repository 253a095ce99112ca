"""Domain types emitted by `link`."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, eq=False)
class PositionReport:
    """One decoded GLOBAL_POSITION_INT from one vehicle.

    t_ns: CU receive time (integer ns). time_boot_ms: the vehicle's own clock, kept as is.
    p_enu_m / v_enu_m_s: shape (3,), ENU about the site origin (velocity converted from NED).
    hdg_deg: None when the vehicle sent 65535 (unknown).
    raw: the frame's bytes as received.
    """

    sysid: int
    compid: int
    t_ns: int
    time_boot_ms: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    relative_alt_m: float
    p_enu_m: np.ndarray
    v_enu_m_s: np.ndarray
    hdg_deg: float | None
    raw: bytes = field(default=b"", repr=False)
    mavlink_version: int = 2
