"""MAVLink encode/decode as pure functions (no sockets here).

Encoding builds MAVLink2 (or MAVLink1) frames byte for byte as pymavlink does (the tests compare
against pymavlink's own `pack`). Decoding scans each datagram for frames itself: every candidate
frame's CRC (with the message's CRC_EXTRA, pymavlink's `mcrf4xx`) is checked before anything is
trusted, GLOBAL_POSITION_INT and HEARTBEAT payloads are unpacked with `struct` (the tests check
the result is identical to pymavlink's parser), and nothing is carried from one datagram to the
next, so a truncated or corrupt datagram can never cost the next good frame.

Unit conversions live in one place, `gpi_to_enu` / `enu_to_gpi`: degE7 <-> deg, mm <-> m,
cm/s NED <-> m/s ENU, cdeg <-> deg. Velocity axes are the origin's ENU axes; over a few km the
vehicle's local NED differs from them by < 1e-3 rad, which the vehicle cannot resolve anyway.

This module is ~630 lines, over the ~400 guide: the encoders, the frame scanner and the Decoder
share the wire-format constants and the decoder's hot-path helpers (one module keeps the fast path
free of cross-module look-ups, and every importer's `from link.codec import ...` as it was).
"""
from __future__ import annotations

import math
import struct
import sys
from collections import Counter
from functools import lru_cache

import numpy as np

from link.geodesy import EnuFrame, Origin
from link.mav import mavlink
from link.signing import VERDICTS, SigningVerifier
from link.types import PositionReport

MSG_HEARTBEAT = 0
MSG_GLOBAL_POSITION_INT = 33
MSG_GPS_RAW_INT = 24
MSG_GPS_GLOBAL_ORIGIN = 49
MSG_HOME_POSITION = 242
MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
_SIGNED = 0x01  # MAVLink2 incompat flag: 13-byte signature follows the CRC
_HDR_V1 = struct.Struct("<BBBBBB")  # magic, len, seq, sysid, compid, msgid
_HDR_V2 = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sysid, compid, msgid lo16, hi8
_CRC = struct.Struct("<H")
_GPI = struct.Struct("<IiiiihhhH")  # time_boot_ms, lat, lon, alt, relative_alt, vx, vy, vz, hdg
_LLA = struct.Struct("<iii")  # HOME_POSITION / GPS_GLOBAL_ORIGIN: latitude, longitude degE7, altitude mm
_HB = struct.Struct("<IBBBBB")  # custom_mode, type, autopilot, base_mode, system_status, mavlink_version
_GPI_LEN = _GPI.size  # 28
_MAP = mavlink.mavlink_map
_crc16 = mavlink.mcrf4xx
HDG_UNKNOWN = 65535
VEL_UNKNOWN_CM_S = 32767  # vx = vy = vz = INT16_MAX: velocity unknown, decoded as NaN (link.ulog writes it)

STAT_KEYS = ("datagrams", "bytes", "frames", "positions", "heartbeats", "other", "rejected",
             "rejected_bytes", "unknown", "signed", "sysid_collisions", "quarantined", "rebinds", "restarts",
             "out_of_order", "no_fix_zero", "no_fix_gps", "bad_latlon", "bad_alt", "non_finite", "gps_raw",
             "home_positions")
QUALITY_KEYS = ("no_fix_zero", "no_fix_gps", "bad_latlon", "bad_alt", "non_finite")
"""Decoder stats keys of position frames dropped as no position (see `Decoder`)."""


# ----------------------------------------------------------------------------------- encoding

def encode_frame(msgid: int, payload: bytes, sysid: int, compid: int = 1, seq: int = 0,
                 mavlink_version: int = 2) -> bytes:
    """Wrap a packed payload in a MAVLink frame (unsigned). MAVLink2 trims trailing zero bytes of
    the payload (keeping at least one), as the spec and pymavlink do."""
    if not (0 <= sysid <= 255 and 0 <= compid <= 255):
        raise ValueError(f"sysid and compid must be in 0..255, got {sysid}, {compid}")
    cls = _MAP.get(msgid)
    if cls is None:
        raise ValueError(f"message id {msgid} is not in the MAVLink dialect (pymavlink 'all')")
    extra = cls.crc_extra
    if mavlink_version == 2:
        n = len(payload)
        while n > 1 and payload[n - 1] == 0:
            n -= 1
        payload = payload[:n]
        hdr = _HDR_V2.pack(MAGIC_V2, n, 0, 0, seq & 0xFF, sysid, compid, msgid & 0xFFFF, msgid >> 16)
    elif mavlink_version == 1:
        if msgid > 255:
            raise ValueError(f"message id {msgid} cannot be sent as MAVLink1 (ids 0..255 only)")
        hdr = _HDR_V1.pack(MAGIC_V1, len(payload), seq & 0xFF, sysid, compid, msgid)
    else:
        raise ValueError(f"mavlink_version must be 1 or 2, got {mavlink_version}")
    body = hdr[1:] + payload
    return hdr + payload + _CRC.pack(_crc16(body + bytes((extra,)), 0xFFFF))


def encode_heartbeat(sysid: int, compid: int = 1, mav_type: int = mavlink.MAV_TYPE_FIXED_WING,
                     autopilot: int = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, seq: int = 0,
                     base_mode: int = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
                     custom_mode: int = 0, system_status: int = mavlink.MAV_STATE_ACTIVE,
                     mavlink_version: int = 2) -> bytes:
    """HEARTBEAT frame. Defaults: a fixed-wing ArduPilot vehicle, armed and active."""
    payload = _HB.pack(custom_mode, mav_type, autopilot, base_mode, system_status, 3)
    return encode_frame(MSG_HEARTBEAT, payload, sysid, compid, seq, mavlink_version)


@lru_cache(maxsize=16)
def enu_frame(origin: Origin) -> EnuFrame:
    """The (cached) fast ENU <-> WGS84 converter for an origin."""
    return EnuFrame(origin)


def enu_to_gpi(p_enu_m, v_enu_m_s, origin: Origin) -> np.ndarray:
    """ENU state -> GLOBAL_POSITION_INT integer fields.

    p_enu_m, v_enu_m_s: (..., 3) metres / m/s, ENU about `origin`.
    Returns int64 (..., 8): lat degE7, lon degE7, alt mm MSL, relative_alt mm (above the origin),
    vx, vy, vz cm/s NED, hdg cdeg in [0, 36000) (65535 when the horizontal speed is < 1 cm/s).
    """
    p = np.asarray(p_enu_m, dtype=float)
    v = np.asarray(v_enu_m_s, dtype=float)
    if p.ndim == 0 or p.shape[-1] != 3 or v.shape != p.shape:
        raise ValueError(f"p_enu_m and v_enu_m_s must both have shape (..., 3), got {p.shape} and {v.shape}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
        raise ValueError("p_enu_m and v_enu_m_s must be finite")
    fr = enu_frame(origin)
    flat = p.reshape(-1, 3)
    geo = np.array([fr.to_geodetic(*row) for row in flat.tolist()]).reshape(p.shape)
    out = np.empty(p.shape[:-1] + (8,), dtype=np.int64)
    out[..., 0] = np.rint(geo[..., 0] * 1e7)
    out[..., 1] = np.rint(geo[..., 1] * 1e7)
    out[..., 2] = np.rint(geo[..., 2] * 1e3)
    out[..., 3] = np.rint(p[..., 2] * 1e3)
    out[..., 4] = np.rint(v[..., 1] * 100.0)  # north
    out[..., 5] = np.rint(v[..., 0] * 100.0)  # east
    out[..., 6] = np.rint(-v[..., 2] * 100.0)  # down
    hdg = np.rint(np.degrees(np.arctan2(v[..., 0], v[..., 1])) * 100.0) % 36000
    out[..., 7] = np.where(np.hypot(v[..., 0], v[..., 1]) < 0.01, HDG_UNKNOWN, hdg)
    return out


def _enu_to_gpi_scalar(e, n, u, ve, vn, vu, origin: Origin) -> tuple[int, ...]:
    """`enu_to_gpi` for one state in plain floats (the same roundings; tested equal)."""
    if not all(map(math.isfinite, (e, n, u, ve, vn, vu))):
        raise ValueError("p_enu_m and v_enu_m_s must be finite")
    lat, lon, alt = enu_frame(origin).to_geodetic(e, n, u)
    hdg = HDG_UNKNOWN if math.hypot(ve, vn) < 0.01 else round(math.degrees(math.atan2(ve, vn)) * 100.0) % 36000
    return (round(lat * 1e7), round(lon * 1e7), round(alt * 1e3), round(u * 1e3),
            round(vn * 100.0), round(ve * 100.0), round(-vu * 100.0), hdg)


def gpi_to_enu(frame: EnuFrame, lat_e7: int, lon_e7: int, alt_mm: int, vx_cm_s: int, vy_cm_s: int,
               vz_cm_s: int) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """GLOBAL_POSITION_INT integers -> ((e, n, u) m, (ve, vn, vu) m/s) ENU about `frame.origin`."""
    p = frame.to_enu(lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3)
    return p, (vy_cm_s * 0.01, vx_cm_s * 0.01, -vz_cm_s * 0.01)


def _gpi_payload(time_boot_ms: int, f) -> bytes:
    try:
        return _GPI.pack(int(time_boot_ms) & 0xFFFFFFFF, *(int(x) for x in f))
    except struct.error as e:
        raise ValueError(f"state does not fit GLOBAL_POSITION_INT (|v| <= 327 m/s, lat/lon/alt in int32): {e}") from None


def encode_global_position_int(sysid: int, time_boot_ms: int, p_enu_m, v_enu_m_s, origin: Origin,
                               compid: int = 1, seq: int = 0, mavlink_version: int = 2) -> bytes:
    """GLOBAL_POSITION_INT frame for one vehicle's ENU state (p_enu_m, v_enu_m_s: shape (3,))."""
    try:
        (e, n, u), (ve, vn, vu) = ((float(x) for x in p_enu_m), (float(x) for x in v_enu_m_s))
    except (TypeError, ValueError):
        raise ValueError(f"p_enu_m and v_enu_m_s must both have shape (3,), got {np.shape(p_enu_m)} and "
                         f"{np.shape(v_enu_m_s)}") from None
    f = _enu_to_gpi_scalar(e, n, u, ve, vn, vu, origin)
    return encode_frame(MSG_GLOBAL_POSITION_INT, _gpi_payload(time_boot_ms, f), sysid, compid, seq, mavlink_version)


def encode_global_position_int_batch(sysids, time_boot_ms: int, p_enu_m, v_enu_m_s, origin: Origin,
                                     seqs, compid: int = 1) -> list[bytes]:
    """One MAVLink2 GLOBAL_POSITION_INT frame per vehicle; p_enu_m, v_enu_m_s: (L, 3); sysids, seqs: (L,)."""
    p = np.asarray(p_enu_m, dtype=float)
    v = np.asarray(v_enu_m_s, dtype=float)
    sysids, seqs = list(sysids), list(seqs)
    if p.ndim != 2 or p.shape[1] != 3 or v.shape != p.shape or not (len(sysids) == len(seqs) == p.shape[0]):
        raise ValueError(f"need p_enu_m, v_enu_m_s of shape (L, 3) and L sysids and seqs, got shapes "
                         f"{p.shape}, {v.shape}, {len(sysids)} sysids, {len(seqs)} seqs")
    tb = int(time_boot_ms)
    return [encode_frame(MSG_GLOBAL_POSITION_INT, _gpi_payload(tb, _enu_to_gpi_scalar(
                             pi[0], pi[1], pi[2], vi[0], vi[1], vi[2], origin)),
                         int(s), compid, int(q))
            for pi, vi, s, q in zip(p.tolist(), v.tolist(), sysids, seqs)]


def encode_global_position_int_fields(sysid: int, time_boot_ms: int, lat_e7: int, lon_e7: int, alt_mm: int,
                                      relative_alt_mm: int = 0, vx_cm_s: int = 0, vy_cm_s: int = 0, vz_cm_s: int = 0,
                                      hdg_cdeg: int = HDG_UNKNOWN, compid: int = 1, seq: int = 0,
                                      mavlink_version: int = 2) -> bytes:
    """GLOBAL_POSITION_INT frame from its integer fields as they go on the wire (a log's fixes)."""
    f = (lat_e7, lon_e7, alt_mm, relative_alt_mm, vx_cm_s, vy_cm_s, vz_cm_s, hdg_cdeg)
    return encode_frame(MSG_GLOBAL_POSITION_INT, _gpi_payload(time_boot_ms, f), sysid, compid, seq, mavlink_version)


_GPS_RAW = struct.Struct("<QiiiHHHHBB")  # time_usec, lat, lon, alt, eph, epv, vel, cog, fix_type, satellites
_HOME = struct.Struct("<iiifff4ffffQ")  # lat, lon, alt, x, y, z, q[4], approach x, y, z, time_usec


def encode_gps_raw_int(sysid: int, time_usec: int, lat_e7: int, lon_e7: int, alt_mm: int, fix_type: int,
                       satellites: int = 10, compid: int = 1, seq: int = 0) -> bytes:
    """GPS_RAW_INT frame (MAVLink2; eph/epv/vel/cog unknown, 65535)."""
    payload = _GPS_RAW.pack(int(time_usec), int(lat_e7), int(lon_e7), int(alt_mm), 65535, 65535, 65535, 65535,
                            int(fix_type), int(satellites))
    return encode_frame(MSG_GPS_RAW_INT, payload, sysid, compid, seq)


def encode_home_position(sysid: int, lat_e7: int, lon_e7: int, alt_mm: int, time_usec: int = 0, compid: int = 1,
                         seq: int = 0, msgid: int = MSG_HOME_POSITION) -> bytes:
    """HOME_POSITION frame (or, with msgid=MSG_GPS_GLOBAL_ORIGIN, GPS_GLOBAL_ORIGIN) at lat/lon/alt."""
    if msgid == MSG_GPS_GLOBAL_ORIGIN:
        payload = struct.pack("<iiiQ", int(lat_e7), int(lon_e7), int(alt_mm), int(time_usec))
    elif msgid == MSG_HOME_POSITION:
        payload = _HOME.pack(int(lat_e7), int(lon_e7), int(alt_mm), 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0,
                             0.0, 0.0, 0.0, int(time_usec))
    else:
        raise ValueError(f"msgid must be HOME_POSITION ({MSG_HOME_POSITION}) or GPS_GLOBAL_ORIGIN "
                         f"({MSG_GPS_GLOBAL_ORIGIN}), got {msgid}")
    return encode_frame(msgid, payload, sysid, compid, seq)


# ----------------------------------------------------------------------------------- decoding

def _candidate(data: bytes, i: int, n: int):
    """The frame starting at data[i] (a magic byte), if it is complete and checks out:
    (frame length, msgid, header length, payload length, version, incompat flags, known).
    known is False for a complete frame whose msgid this dialect does not know (its CRC cannot
    be checked). None when there is no complete frame here or its CRC is wrong."""
    magic = data[i]
    if magic == MAGIC_V2:
        if i + 12 > n:
            return None
        plen, incompat = data[i + 1], data[i + 2]
        if incompat & ~_SIGNED:
            return None  # unknown incompatibility flag: the spec says drop the frame
        flen = 12 + plen + (13 if incompat & _SIGNED else 0)
        if i + flen > n:
            return None
        msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
        hlen, version = 10, 2
    else:
        if i + 8 > n:
            return None
        plen = data[i + 1]
        flen = 8 + plen
        if i + flen > n:
            return None
        msgid = data[i + 5]
        hlen, version, incompat = 6, 1, 0
    cls = _MAP.get(msgid)
    if cls is None:
        return (flen, msgid, hlen, plen, version, incompat, False)
    crc_at = i + hlen + plen
    crc = _crc16(data[i + 1:crc_at] + bytes((cls.crc_extra,)), 0xFFFF)
    if crc != (data[crc_at] | (data[crc_at + 1] << 8)):
        return None
    return (flen, msgid, hlen, plen, version, incompat, True)


def starts_with_frame(data: bytes) -> bool:
    """Whether `data` begins with a complete, CRC-valid frame of a known message (what every
    datagram from a real MAVLink sender does); looks at that one frame only."""
    n = len(data)
    if n < 8 or (data[0] != MAGIC_V2 and data[0] != MAGIC_V1):
        return False
    c = _candidate(data, 0, n)
    return c is not None and c[6]


def count_frames(data: bytes) -> int:
    """How many CRC-valid frames of known messages `data` holds (e.g. to tell a tlog from junk)."""
    return sum(1 for _, c in _scan(data, len(data)) if c is not None and c[6])


def _needed(data: bytes, i: int, n: int) -> int:
    """Bytes the frame starting at data[i] claims (12 when its header is not complete yet)."""
    if data[i] == MAGIC_V2:
        if i + 3 > n:
            return 12
        return 12 + data[i + 1] + (13 if data[i + 2] & _SIGNED else 0)
    return 8 if i + 2 > n else 8 + data[i + 1]


def _next_magic(data: bytes, start: int, n: int) -> int:
    a, b = data.find(b"\xfd", start, n), data.find(b"\xfe", start, n)
    if a < 0:
        return n if b < 0 else b
    return a if b < 0 or a < b else b


def _known_inside(data: bytes, i: int, end: int, n: int) -> bool:
    """Whether a valid frame of a known message starts inside data[i+1:end]."""
    j = _next_magic(data, i + 1, end)
    while j < end:
        c = _candidate(data, j, n)
        if c is not None and c[6]:
            return True
        j = _next_magic(data, j + 1, end)
    return False


def _scan(data: bytes, n: int):
    """Yield (start, candidate) for each frame in data[:n] and (start, None) for the start of
    each run of bytes that is no frame, in order."""
    i, in_junk = 0, False
    while i < n:
        b = data[i]
        c = _candidate(data, i, n) if (b == MAGIC_V2 or b == MAGIC_V1) else None
        if c is not None and not c[6] and _known_inside(data, i, i + c[0], n):
            c = None  # looks like an unknown frame but hides a valid one: garbage
        if c is None:
            if not in_junk:
                yield i, None
                in_junk = True
            i = _next_magic(data, i + 1, n)
            continue
        in_junk = False
        yield i, c
        i += c[0]


def complete_prefix(buf: bytes) -> int:
    """For a byte stream (TCP, serial): the length of the prefix of `buf` that can be decoded now.
    The rest starts at a magic byte whose frame has not fully arrived yet and is kept for the next
    read; a false magic byte only delays what follows it until its claimed length has arrived."""
    n = len(buf)
    events = list(_scan(buf, n)) + [(n, ())]
    for (i, c), (end, _) in zip(events, events[1:]):
        if c is None:  # a run of junk bytes [i, end): does a frame start in it that is still arriving?
            j = i
            while j < end:
                if buf[j] in (MAGIC_V1, MAGIC_V2) and j + _needed(buf, j, n) > n:
                    return j
                j = _next_magic(buf, j + 1, end)
    return n


class Decoder:
    """Datagram bytes -> PositionReports, robust to any input.

    `feed(data, t_ns, sender)` scans one datagram (or one stream read holding whole frames): valid
    frames are counted and decoded, every other run of bytes is counted as one `rejected` region,
    frames with an unknown message id are skipped and counted as `unknown` (only when no valid
    frame starts inside them, so garbage that looks like one costs no good frame). Nothing is
    carried across calls: each datagram is parsed afresh.

    Fix quality (`quality=True`): a GLOBAL_POSITION_INT is emitted only when it is a position.
    Counted and dropped instead: lat = lon = 0 (`no_fix_zero`: what autopilots send before the GPS
    fix), the sysid's latest GPS_RAW_INT says fix_type < 3 (`no_fix_gps`; only once the stream has
    sent a GPS_RAW_INT for it; `require_gps_fix=False` drops this rule for vehicles that fly on
    non-GPS navigation, whose GPS_RAW_INT says "no GPS" while their estimator's positions hold), |lat| > 90 or |lon| > 180 deg (`bad_latlon`), altitude MSL outside
    `alt_band_m` (`bad_alt`, default -1 000 .. 15 000 m), a non-finite ENU result (`non_finite`).
    `quality=False` emits every CRC-valid position as it is (the parser alone).

    Origin: `origin` is an `Origin` (configured; `origin_source` "configured") or None: found from
    the stream. The first HOME_POSITION or GPS_GLOBAL_ORIGIN seen before the first valid fix gives
    it ("home_position", "gps_global_origin"), else the first valid fix ("first_fix", at the fix's
    home altitude alt - relative_alt). Convention: the ENU area of operation is [0, 500 m]^2 with
    its south-west corner at the origin, so the discovered point is placed at ENU
    (`center_m`, `center_m`, 0), i.e. the origin lies 250 m west and 250 m south of it (the default
    ground nodes then lie around the vehicle). Until the origin is known nothing is emitted (the
    first fix itself is emitted: it sets the origin). `propose_origin` takes a file source's
    pre-scan; `first_fix` is (lat, lon, alt) of the first valid fix, None before it; `discovered`
    maps each origin source seen to its first point (lat, lon, alt), whether or not it was used.

    Sender binding: a sysid is bound to the sender that first sent a frame for it. Frames for that
    sysid from any other sender are ignored (counted in `sysid_collisions`); their positions are
    `quarantined`, never emitted, with one warning per (sysid, sender) through `warn` (default:
    a line on stderr; all warnings are also kept in `warnings`). When the bound sender has sent
    nothing for that sysid for `rebind_after_s` of feed time (default 10 s; None: never), the next
    sender takes the sysid over (`rebinds`, warned): a vehicle whose link came back on another port.

    Signed telemetry (`require_signed(key)`, the CU's --vehicle-key): every frame the decoder
    would use (any known message) must be MAVLink2-signed with that key, checked first, before
    the sender binding (so an unsigned spoofer cannot bind a sysid either), with
    `link.signing.SigningVerifier` (the ground node's verifier) timed by the frame's receive time:
    a frame that is unsigned, wrongly signed, malformed, replayed (its signing timestamp not newer
    than the last frame accepted on its stream), stale (a new stream's first frame older than
    `new_stream_window_s`) or from the future (stamped more than `future_window_s` ahead) is
    dropped and counted in `unauthentic` and `vehicle_<reason>`; the stream's timestamp moves
    only for a frame the decoder goes on to accept (`vehicle_verified`), never for one the
    sender binding quarantines.

    stats (a Counter): datagrams, bytes, frames (valid frames, any message), positions (position
    frames from the bound sender), heartbeats, other, rejected, rejected_bytes, unknown, signed
    (signed MAVLink2 frames; the signature is not verified here), sysid_collisions, quarantined,
    rebinds, restarts (time_boot_ms went back more than `restart_tolerance_ms`), out_of_order (went
    back by less), the quality reasons above, gps_raw, home_positions.
    """

    def __init__(self, origin: Origin | None = Origin(), restart_tolerance_ms: int = 1000, *, quality: bool = True,
                 alt_band_m: tuple[float, float] = (-1000.0, 15000.0), rebind_after_s: float | None = 10.0,
                 center_m: float = 250.0, require_gps_fix: bool = True, warn=None):
        self.origin: Origin | None = origin
        self.origin_source: str | None = "configured" if origin is not None else None
        self.frame: EnuFrame | None = enu_frame(origin) if origin is not None else None
        self.first_fix: tuple[float, float, float] | None = None
        self.restart_tolerance_ms = int(restart_tolerance_ms)
        self.quality = bool(quality)
        self.require_gps_fix = bool(require_gps_fix)
        self.alt_band_m = (float(alt_band_m[0]), float(alt_band_m[1]))
        self._alt_lo_mm, self._alt_hi_mm = self.alt_band_m[0] * 1e3, self.alt_band_m[1] * 1e3
        self.rebind_after_ns = None if rebind_after_s is None else int(rebind_after_s * 1e9)
        self.center_m = float(center_m)
        self.warn = warn if warn is not None else _warn_stderr
        self.warnings: list[str] = []
        self.stats: Counter = Counter({k: 0 for k in STAT_KEYS})
        self.owner: dict[int, object] = {}  # sysid -> the sender it is bound to
        self.owner_seen_ns: dict[int, int] = {}  # sysid -> feed time of the bound sender's last frame
        self._warned: set = set()
        self.last_boot_ms: dict[int, int] = {}  # sysid -> last time_boot_ms
        self.vehicles: dict[int, tuple[int, int]] = {}  # sysid -> (mav_type, autopilot) from HEARTBEAT
        self.gps_fix: dict[int, int] = {}  # sysid -> fix_type of its latest GPS_RAW_INT
        self.home: dict[int, tuple[float, float, float]] = {}  # sysid -> its latest HOME_POSITION
        self.discovered: dict[str, tuple[float, float, float]] = {}  # the first point of each origin source
        self.verifier: SigningVerifier | None = None  # set by require_signed()

    def require_signed(self, key: bytes, new_stream_window_s: float = 60.0, future_window_s: float = 10.0) -> None:
        """Accept only frames MAVLink2-signed with `key` from now on (see the class docstring)."""
        self.verifier = SigningVerifier(key, new_stream_window_s, future_window_s=future_window_s)
        for k in ("unauthentic", "vehicle_verified", *(f"vehicle_{v}" for v in VERDICTS if v != "ok"),
                  "vehicle_from_future"):
            self.stats[k] += 0

    # -- origin ----------------------------------------------------------------------------
    def propose_origin(self, lat_deg: float, lon_deg: float, alt_m: float, source: str) -> bool:
        """Take a discovered point (home, EKF origin, first fix) as the origin if none is known yet
        (placed per the convention in the class docstring). Returns True if it was taken."""
        if self.origin is not None or not _plausible(lat_deg, lon_deg, alt_m, self.alt_band_m):
            return False
        point = Origin(float(lat_deg), float(lon_deg), float(alt_m))
        lat, lon, _ = enu_frame(point).to_geodetic(-self.center_m, -self.center_m, 0.0)
        self.origin = Origin(round(lat, 7), round(lon, 7), round(float(alt_m), 3))
        self.origin_source = source
        self.frame = enu_frame(self.origin)
        return True

    def first_fix_distance_m(self) -> float | None:
        """Great-circle distance (m) from the origin to the first valid fix; None until both are known.
        For a configured origin this is what says the origin is not where the vehicles fly
        (warn past ~50 km); for a discovered one it is ~354 m (the 250 m, 250 m convention) or,
        for a home found before the first fix, the fix's distance from home plus that."""
        if self.origin is None or self.first_fix is None:
            return None
        la0, lo0 = math.radians(self.origin.lat_deg), math.radians(self.origin.lon_deg)
        la1, lo1 = math.radians(self.first_fix[0]), math.radians(self.first_fix[1])
        h = math.sin((la1 - la0) / 2) ** 2 + math.cos(la0) * math.cos(la1) * math.sin((lo1 - lo0) / 2) ** 2
        return 2.0 * 6_371_008.8 * math.asin(min(1.0, math.sqrt(h)))

    def _say(self, text: str) -> None:
        self.warnings.append(text)
        self.warn(text)

    # -- decoding --------------------------------------------------------------------------
    def feed(self, data: bytes, t_ns: int, sender=None) -> list[PositionReport]:
        """Decode one datagram received at CU time t_ns (int ns) from `sender`."""
        data = bytes(data)
        st = self.stats
        st["datagrams"] += 1
        n = len(data)
        st["bytes"] += n
        out: list[PositionReport] = []
        junk = -1
        for i, c in _scan(data, n):
            if junk >= 0:
                st["rejected"] += 1
                st["rejected_bytes"] += i - junk
                junk = -1
            if c is None:
                junk = i
                continue
            flen, msgid, hlen, plen, version, incompat, known = c
            if not known:
                st["unknown"] += 1
                continue
            st["frames"] += 1
            if incompat:
                st["signed"] += 1
            rep = self._message(data, i, flen, msgid, hlen, plen, version, int(t_ns), sender)
            if rep is not None:
                out.append(rep)
        if junk >= 0:
            st["rejected"] += 1
            st["rejected_bytes"] += n - junk
        return out

    def _other_sender(self, sysid: int, prev, sender, t_ns: int, msgid: int) -> bool:
        """A frame for a bound sysid from another sender: True when it takes the sysid over (its
        owner silent for rebind_after_s), else quarantined / counted (False)."""
        seen = self.owner_seen_ns.get(sysid, t_ns)
        if self.rebind_after_ns is not None and t_ns - seen >= self.rebind_after_ns:
            self.stats["rebinds"] += 1
            self._say(f"sysid {sysid}: its sender {_who(prev)} has been silent {(t_ns - seen) / 1e9:.1f} s; "
                      f"now bound to {_who(sender)}")
            self.owner[sysid] = sender
            self.owner_seen_ns[sysid] = t_ns
            self.last_boot_ms.pop(sysid, None)
            self.gps_fix.pop(sysid, None)
            return True
        self.stats["sysid_collisions"] += 1
        if msgid == MSG_GLOBAL_POSITION_INT:
            self.stats["quarantined"] += 1
            if (sysid, sender) not in self._warned and len(self._warned) <= _MAX_WARNED:
                self._warned.add((sysid, sender))
                if len(self._warned) > _MAX_WARNED:  # a spoofer with many addresses: memory stays bounded
                    self._say(f"more than {_MAX_WARNED} (sysid, sender) pairs quarantined: further ones are only "
                              "counted")
                else:
                    self._say(f"sysid {sysid} is bound to {_who(prev)}; positions for it from {_who(sender)} "
                              "are quarantined (never tracked)")
        return False

    def _message(self, data, i, flen, msgid, hlen, plen, version, t_ns, sender):
        sysid = data[i + 5] if version == 2 else data[i + 3]
        st = self.stats
        token = None
        if self.verifier is not None:  # authenticity before anything else, binding included
            verdict, token = self.verifier.check(data[i:i + flen], now_s=t_ns * 1e-9)
            if token is None:
                st["unauthentic"] += 1
                st[f"vehicle_{verdict}"] += 1
                return None
        prev = self.owner.get(sysid, _NOBODY)
        if prev is _NOBODY:
            self.owner[sysid] = sender
        elif prev != sender and not self._other_sender(sysid, prev, sender, t_ns, msgid):
            return None
        if token is not None:
            self.verifier.commit(token)
            st["vehicle_verified"] += 1
        self.owner_seen_ns[sysid] = t_ns
        p0 = i + hlen
        if msgid == MSG_GLOBAL_POSITION_INT:
            return self._position(data, i, flen, p0, plen, version, sysid, t_ns)
        if msgid == MSG_HEARTBEAT:
            st["heartbeats"] += 1
            hb = _HB.unpack(_payload(data, p0, plen, _HB.size))
            self.vehicles[sysid] = (hb[1], hb[2])
        elif msgid == MSG_GPS_RAW_INT:
            st["gps_raw"] += 1
            if self.require_gps_fix:
                self.gps_fix[sysid] = data[p0 + 28] if plen > 28 else 0
        elif msgid == MSG_HOME_POSITION or msgid == MSG_GPS_GLOBAL_ORIGIN:
            lat, lon, alt = _LLA.unpack(_payload(data, p0, plen, _LLA.size))
            kind = "home_position" if msgid == MSG_HOME_POSITION else "gps_global_origin"
            if msgid == MSG_HOME_POSITION:
                st["home_positions"] += 1
                self.home[sysid] = (lat * 1e-7, lon * 1e-7, alt * 1e-3)
            if (lat, lon) != (0, 0):
                self.discovered.setdefault(kind, (lat * 1e-7, lon * 1e-7, alt * 1e-3))
                self.propose_origin(lat * 1e-7, lon * 1e-7, alt * 1e-3, kind)
        else:
            st["other"] += 1
        return None

    def _position(self, data, i, flen, p0, plen, version, sysid, t_ns):
        st = self.stats
        st["positions"] += 1
        pl = data[p0:p0 + plen] + bytes(_GPI_LEN - plen) if plen < _GPI_LEN else data[p0:p0 + _GPI_LEN]
        tb, lat, lon, alt, rel, vx, vy, vz, hdg = _GPI.unpack(pl)
        last = self.last_boot_ms.get(sysid)
        if last is not None and tb < last:
            st["restarts" if last - tb > self.restart_tolerance_ms else "out_of_order"] += 1
        self.last_boot_ms[sysid] = tb
        if self.quality and ((lat == 0 and lon == 0) or self.gps_fix.get(sysid, _FIX_3D) < _FIX_3D
                             or not (-900_000_000 <= lat <= 900_000_000 and -1_800_000_000 <= lon <= 1_800_000_000)
                             or not self._alt_lo_mm <= alt <= self._alt_hi_mm):
            if lat == 0 and lon == 0:
                st["no_fix_zero"] += 1
            elif self.gps_fix.get(sysid, _FIX_3D) < _FIX_3D:
                st["no_fix_gps"] += 1
            elif not (-900_000_000 <= lat <= 900_000_000 and -1_800_000_000 <= lon <= 1_800_000_000):
                st["bad_latlon"] += 1
            else:
                st["bad_alt"] += 1
            return None
        lat_deg, lon_deg, alt_m = lat * 1e-7, lon * 1e-7, alt * 1e-3
        if self.first_fix is None:
            self.first_fix = (lat_deg, lon_deg, alt_m)
            self.discovered["first_fix"] = (lat_deg, lon_deg, alt_m - rel * 1e-3)
        if self.frame is None:
            self.propose_origin(lat_deg, lon_deg, alt_m - rel * 1e-3, "first_fix")
            if self.frame is None:  # an implausible home altitude: the fix's own
                self.propose_origin(lat_deg, lon_deg, alt_m, "first_fix")
            if self.frame is None:
                return None
        p = self.frame.to_enu(lat_deg, lon_deg, alt_m)
        if not math.isfinite(p[0] + p[1] + p[2]):  # a sum of finite numbers this size is finite
            st["non_finite"] += 1
            return None
        return PositionReport(
            sysid=sysid, compid=data[i + 6] if version == 2 else data[i + 4], t_ns=t_ns, time_boot_ms=tb,
            lat_deg=lat_deg, lon_deg=lon_deg, alt_m=alt_m, relative_alt_m=rel * 1e-3,
            p_enu_m=np.array(p), v_enu_m_s=np.full(3, np.nan) if vx == vy == vz == VEL_UNKNOWN_CM_S
            else np.array((vy * 0.01, vx * 0.01, -vz * 0.01)),
            hdg_deg=None if hdg == HDG_UNKNOWN else hdg * 0.01,
            raw=data[i:i + flen], mavlink_version=version,
        )


_NOBODY = object()
_MAX_WARNED = 1000
_FIX_3D = 3  # GPS_FIX_TYPE_3D_FIX


def _payload(data: bytes, p0: int, plen: int, size: int) -> bytes:
    """The first `size` bytes of a payload, zero-padded (MAVLink2 trims trailing zeros)."""
    return data[p0:p0 + plen] + bytes(size - plen) if plen < size else data[p0:p0 + size]


def _plausible(lat: float, lon: float, alt: float, band: tuple[float, float]) -> bool:
    return (all(map(math.isfinite, (lat, lon, alt))) and abs(lat) <= 90.0 and abs(lon) <= 180.0
            and (lat, lon) != (0.0, 0.0) and band[0] <= alt <= band[1])


def _who(sender) -> str:
    if isinstance(sender, (tuple, list)):
        return ":".join(str(x) for x in sender)
    return "an unknown sender" if sender is None else str(sender)


def _warn_stderr(text: str) -> None:
    print(f"covert: warning: {text}", file=sys.stderr, flush=True)


def decode(data: bytes, t_ns: int, origin: Origin = Origin()) -> list[PositionReport]:
    """One-shot pure decode of a buffer (a fresh Decoder, quality checks on)."""
    return Decoder(origin).feed(data, t_ns)
