"""The one place pymavlink is imported. MAVLink2 is switched on here, at the edge: pymavlink's
`MAVLINK20` switch is process-wide and read at import, so every module in the project imports
pymavlink through this one (`from link.mav import mavutil, mavlink`)."""
from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

# The CU is a ground station (DESIGN.md conventions).
GCS_SYSID = 255
GCS_COMPID = 190

__all__ = ["mavutil", "mavlink", "GCS_SYSID", "GCS_COMPID"]
