"""PX4 ULog (.ulg) -> the MAVLink frames the CU decodes, with the log's own clock (pyulog underneath).

The CU reads positions only as MAVLink (`link.codec.Decoder`), so a ULog becomes the frames a PX4
vehicle would have sent over its telemetry link, built byte for byte by `link.codec`:

- `vehicle_global_position` (the estimator's fused position; lat/lon deg, alt m, vel_n/e/d m/s)
  -> GLOBAL_POSITION_INT. Samples whose `lat_lon_valid` is false (where the log has the field)
  are dropped and counted.
- else `vehicle_gps_position`, else `sensor_gps` (the receiver's fixes; lat/lon degE7, alt mm,
  fix_type) -> GPS_RAW_INT (so the decoder's no-3D-fix rule applies) followed by
  GLOBAL_POSITION_INT (velocity from vel_n/e/d_m_s when `vel_ned_valid`, heading from cog_rad).
- A sample whose velocity is not known (`vel_ned_valid` false, the fields missing or not finite)
  gets vx = vy = vz = `link.codec.VEL_UNKNOWN_CM_S` (INT16_MAX; GLOBAL_POSITION_INT has no
  "unknown" of its own), which the decoder reads as a NaN velocity, so the tracker updates on the
  position alone instead of reading 0 m/s as hovering; `UlogFrames.velocity_unknown` counts them.
- `home_position` with `valid_hpos` (and lat/lon not 0) -> HOME_POSITION, and `UlogFrames.home`
  for the decoder's origin pre-scan (`Decoder.propose_origin(*home, "home_position")`).

Clock: ULog samples are stamped in µs since boot. When a GPS sample carries UTC (`time_utc_usec`),
the whole log is shifted onto UTC (offset taken at the first such sample), so a ULog run's times
are wall times like a tlog's; otherwise they stay boot time. `time_boot_ms` is the boot time.
The sysid is the log's MAV_SYS_ID parameter (default 1). Only instance 0 of a topic is read.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from link.codec import (
    HDG_UNKNOWN,
    VEL_UNKNOWN_CM_S,
    encode_global_position_int_fields,
    encode_gps_raw_int,
    encode_home_position,
)

ULOG_MAGIC = b"ULog\x01\x12\x35"
POSITION_TOPICS = ("vehicle_global_position", "vehicle_gps_position", "sensor_gps")


class UlogError(ValueError):
    """The file is not a ULog this reader can use (one line: the path and what is wrong)."""


@dataclass
class UlogFrames:
    """frames: [(t_ns, frame bytes)] in time order. topic: the position topic used. home:
    (lat, lon, alt) of the first valid home_position, or None. clock: "utc" or "boot".
    dropped: position samples not turned into frames (invalid), by reason. velocity_unknown: the
    frames sent with the velocity-unknown marker (see the module docstring)."""

    frames: list[tuple[int, bytes]]
    topic: str
    home: tuple[float, float, float] | None
    clock: str
    sysid: int
    dropped: dict[str, int] = field(default_factory=dict)
    velocity_unknown: int = 0


def is_ulog(path) -> bool:
    """Whether the file starts with the ULog magic."""
    try:
        with open(os.fspath(path), "rb") as f:
            return f.read(len(ULOG_MAGIC)) == ULOG_MAGIC
    except OSError:
        return False


def _topic(ulog, name: str):
    for d in ulog.data_list:
        if d.name == name and d.multi_id == 0 and len(d.data.get("timestamp", ())):
            return d.data
    return None


def _i32(x) -> int:
    v = int(x)
    return max(-(2**31), min(2**31 - 1, v))


def _cm_s(x) -> int:
    v = float(x)
    return 0 if not math.isfinite(v) else max(-32768, min(32767, round(v * 100.0)))


def read_ulog(path) -> UlogFrames:
    """Read a ULog into MAVLink frames (see the module docstring). Raises UlogError."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no ULog at {path!r}")
    if not is_ulog(path):
        raise UlogError(f"{path!r} is not a PX4 ULog (no ULog header); expected a .ulg file written by PX4")
    from pyulog import ULog
    try:
        ulog = ULog(path, [*POSITION_TOPICS, "home_position"], parse_header_only=False)
    except Exception as e:  # pyulog fails in many ways on a damaged file
        raise UlogError(f"{path!r} is not a readable ULog ({type(e).__name__}: {e})") from None
    sysid = int(ulog.initial_parameters.get("MAV_SYS_ID", 1) or 1)
    topics = {name: d for name in (*POSITION_TOPICS, "home_position") if (d := _topic(ulog, name)) is not None}
    try:
        return ulog_frames(topics, sysid)
    except UlogError as e:
        raise UlogError(f"{path!r} {e}") from None


def ulog_frames(topics: dict, sysid: int = 1) -> UlogFrames:
    """The conversion itself: `topics` maps a ULog topic name to its fields (name -> array, as
    pyulog gives them; `timestamp` in µs since boot). Raises UlogError when no position topic
    has samples."""
    if not 1 <= sysid <= 255:
        sysid = 1
    topic = next((t for t in POSITION_TOPICS if t in topics and len(topics[t].get("timestamp", ()))), None)
    if topic is None:
        raise UlogError(f"has no position topic: expected one of {', '.join(POSITION_TOPICS)}")
    data = topics[topic]
    offset_us, clock = 0, "boot"
    for gname in ("vehicle_gps_position", "sensor_gps"):
        g = topics.get(gname)
        if g is not None and "time_utc_usec" in g:
            ok = np.nonzero(np.asarray(g["time_utc_usec"]) > 0)[0]
            if len(ok):
                k = int(ok[0])
                offset_us, clock = int(g["time_utc_usec"][k]) - int(g["timestamp"][k]), "utc"
                break
    out: list[tuple[int, bytes]] = []
    dropped: dict[str, int] = {}
    home = None
    hp = topics.get("home_position")
    if hp is not None:
        for k in range(len(hp["timestamp"])):
            valid = bool(hp["valid_hpos"][k]) if "valid_hpos" in hp else True
            lat, lon, alt = float(hp["lat"][k]), float(hp["lon"][k]), float(hp["alt"][k])
            if valid and (lat, lon) != (0.0, 0.0) and all(map(math.isfinite, (lat, lon, alt))):
                t_us = int(hp["timestamp"][k])
                if home is None:
                    home = (lat, lon, alt)
                out.append(((t_us + offset_us) * 1000, encode_home_position(
                    sysid, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3), t_us, seq=len(out) & 0xFF)))
    home_alt = home[2] if home is not None else None
    ts = data["timestamp"]
    seq = n_unknown = 0
    for k in range(len(ts)):
        t_us = int(ts[k])
        t_ns = (t_us + offset_us) * 1000
        tb = (t_us // 1000) & 0xFFFFFFFF
        if topic == "vehicle_global_position":
            if "lat_lon_valid" in data and not data["lat_lon_valid"][k]:
                dropped["lat_lon_invalid"] = dropped.get("lat_lon_invalid", 0) + 1
                continue
            lat_d, lon_d, alt_m = float(data["lat"][k]), float(data["lon"][k]), float(data["alt"][k])
            if not all(map(math.isfinite, (lat_d, lon_d, alt_m))):
                dropped["non_finite"] = dropped.get("non_finite", 0) + 1
                continue
            lat, lon, alt = round(lat_d * 1e7), round(lon_d * 1e7), round(alt_m * 1e3)
            vel = tuple(float(data[n][k]) if n in data else math.nan for n in ("vel_n", "vel_e", "vel_d"))
            yaw = float(data["yaw"][k]) if "yaw" in data else float("nan")
            hdg = round(math.degrees(yaw) * 100.0) % 36000 if math.isfinite(yaw) else HDG_UNKNOWN
        else:
            lat, lon, alt = int(data["lat"][k]), int(data["lon"][k]), int(data["alt"][k])
            fix = int(data["fix_type"][k]) if "fix_type" in data else 3
            out.append((t_ns, encode_gps_raw_int(sysid, t_us, lat, lon, alt, fix,
                                                 int(data.get("satellites_used", [0] * len(ts))[k]), seq=seq)))
            seq = (seq + 1) & 0xFF
            vel_ok = bool(data["vel_ned_valid"][k]) if "vel_ned_valid" in data else True
            vel = tuple(float(data[n][k]) if vel_ok and n in data else math.nan
                        for n in ("vel_n_m_s", "vel_e_m_s", "vel_d_m_s"))
            cog = float(data["cog_rad"][k]) if "cog_rad" in data else float("nan")
            hdg = round(math.degrees(cog) * 100.0) % 36000 if math.isfinite(cog) and vel_ok else HDG_UNKNOWN
        rel = 0 if home_alt is None else _i32(alt - round(home_alt * 1e3))
        if all(map(math.isfinite, vel)):
            vx, vy, vz = (_cm_s(x) for x in vel)
            if vx == vy == vz == VEL_UNKNOWN_CM_S:  # a real 327 m/s on every axis reads as unknown: say so
                vz = VEL_UNKNOWN_CM_S - 1
        else:
            vx = vy = vz = VEL_UNKNOWN_CM_S
            n_unknown += 1
        out.append((t_ns, encode_global_position_int_fields(
            sysid, tb, _i32(lat), _i32(lon), _i32(alt), rel, vx, vy, vz, int(hdg), seq=seq)))
        seq = (seq + 1) & 0xFF
    out.sort(key=lambda x: x[0])
    return UlogFrames(out, topic, home, clock, sysid, dropped, n_unknown)
