"""The wire format of power limits sent from the CU to a ground node: a MAVLink2 TUNNEL (id 385)
frame with the private payload type `PAYLOAD_TYPE_POWER_LIMITS` (0xC0DE = 49374, in the
private range 32768..65535).

TUNNEL fields: `target_system` = the node's MAVLink sysid (`node_sysid(node_id)`, 100 + node id
by default), `target_component` = 0 (all components), `payload_type` = 49374,
`payload_length` = 32 + 2·n_levels, `payload` = the bytes below (little-endian).

| offset | type | field | unit / meaning |
|---|---|---|---|
| 0 | u8 | version | 1 |
| 1 | u8 | part_index | this frame's index within the plan, 0..part_count-1 |
| 2 | u8 | part_count | frames that make up the plan for this node |
| 3 | u8 | n_levels | power levels in this frame, 1..48 |
| 4 | u16 | node_id | the node this is for (must match target_system's node) |
| 6 | u16 | first_step | horizon index of this frame's first level |
| 8 | u32 | session | CU session: its start time, Unix s (orders plans across CU restarts) |
| 12 | u32 | seq | plan sequence number within the session (one per CU tick) |
| 16 | u64 | issue_us | time the plan was made, Unix µs (CU clock) |
| 24 | u16 | dt_ms | horizon grid step, ms |
| 26 | u16 | t0_offset_ms | start of step 0 after issue_us, ms |
| 28 | u32 | expiry_ms | after issue_us + expiry_ms nothing of this plan may be used, ms |
| 32 | u16 × n | level | power limit codes (below) |

Step k (0-based, k = first_step + j for the frame's j-th level) is the limit over
[issue + t0_offset + k·dt, issue + t0_offset + (k+1)·dt). Level code c: 0 = do not transmit
(0 W); 1..65535 = 10^((c/100 − 150 − 30)/10) W, i.e. −149.99 .. +505.35 dBm in 0.01 dB steps. The
encoder rounds *down*, so a decoded limit is never above the one computed (≤ 0.23 % below it).
The code space reaches far past any radio (65535 decodes to 3.4e47 W): a node clamps every
limit to its own maximum (`covert node --max-w`, default the paper's P_max = 20 W).
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from link.mav import mavlink

PAYLOAD_TYPE_POWER_LIMITS = 0xC0DE  # 49374
VERSION = 1
HEADER = struct.Struct("<BBBBHHIIQHHI")
HEADER_LEN = HEADER.size  # 32
MAX_PAYLOAD = 128
MAX_LEVELS = (MAX_PAYLOAD - HEADER_LEN) // 2  # 48
NODE_SYSID_BASE = 100
CODE_DB_STEP = 0.01
CODE_DBM_OFFSET = -150.0
CODE_MAX = 0xFFFF


class PowerMsgError(ValueError):
    """A power-limits payload that cannot be decoded (the message says what was wrong)."""


def node_sysid(node_id: int, base: int = NODE_SYSID_BASE) -> int:
    """MAVLink sysid of ground node `node_id` (base + node id), checked to lie in 1..254."""
    sysid = base + int(node_id)
    if not 1 <= sysid <= 254:
        raise ValueError(f"node id {node_id} with sysid base {base} gives sysid {sysid}; expected 1..254")
    return sysid


def encode_power_w(power_w) -> np.ndarray:
    """Power limits in W (any shape) -> uint16 codes, rounded down. NaN, negative or below
    −149.99 dBm -> 0 (do not transmit); +inf or above the top code -> 65535."""
    p = np.asarray(power_w, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        dbm = 10.0 * np.log10(p) + 30.0
        c = np.floor((dbm - CODE_DBM_OFFSET) / CODE_DB_STEP)
    c = np.where(np.isnan(c), 0.0, c)
    c = np.clip(c, 0.0, CODE_MAX).astype(np.int64)
    # float round-off must never lift a decoded limit above the computed one
    over = (c > 0) & (decode_power_w(c) > np.where(np.isfinite(p), p, np.inf))
    c = np.where(over, c - 1, c)
    return c.astype(np.uint16)


def decode_power_w(codes) -> np.ndarray:
    """uint16 codes -> power limits in W (float64); code 0 -> 0 W."""
    c = np.asarray(codes, dtype=np.float64)
    w = 10.0 ** ((c * CODE_DB_STEP + CODE_DBM_OFFSET - 30.0) / 10.0)
    return np.where(c <= 0, 0.0, w)


@dataclass(frozen=True, eq=False)
class PowerLimits:
    """One TUNNEL frame's worth of power limits for one node (see the module doc for the wire).

    Times: `issue_us` Unix µs on the CU clock; `dt_ms`, `t0_offset_ms`, `expiry_ms` in ms after
    issue. `codes` are the uint16 level codes; `power_w` decodes them (W, shape (n_levels,))."""

    node_id: int
    session: int
    seq: int
    issue_us: int
    dt_ms: int
    expiry_ms: int
    first_step: int
    codes: tuple[int, ...]
    part_index: int = 0
    part_count: int = 1
    t0_offset_ms: int = 0

    @property
    def power_w(self) -> np.ndarray:
        return decode_power_w(np.array(self.codes, dtype=np.uint16))

    @property
    def expiry_ns(self) -> int:
        """Unix ns after which this frame must not be used."""
        return (self.issue_us + self.expiry_ms * 1000) * 1000

    @property
    def plan_key(self) -> tuple[int, int]:
        """(session, seq): plans are ordered by this."""
        return (self.session, self.seq)

    def step_start_ns(self, k: int) -> int:
        """Unix ns at which horizon step k begins."""
        return (self.issue_us + (self.t0_offset_ms + k * self.dt_ms) * 1000) * 1000

    def level_at(self, t_ns: int) -> float | None:
        """The limit (W) this frame gives for time t_ns, or None if t_ns is outside its steps
        or past its expiry."""
        if t_ns >= self.expiry_ns:
            return None
        k = (t_ns - self.step_start_ns(0)) // (self.dt_ms * 1_000_000)
        j = k - self.first_step
        if not 0 <= j < len(self.codes):
            return None
        return float(decode_power_w(self.codes[j]))

    def pack(self) -> bytes:
        """The TUNNEL payload bytes (32 + 2·n_levels)."""
        n = len(self.codes)
        if not 1 <= n <= MAX_LEVELS:
            raise ValueError(f"a power-limits frame holds 1..{MAX_LEVELS} levels, got {n}")
        if not 1 <= self.dt_ms <= 0xFFFF:
            raise ValueError(f"dt_ms must be 1..65535 ms, got {self.dt_ms}")
        if not 0 <= self.part_index < self.part_count <= 255:
            raise ValueError(f"part {self.part_index} of {self.part_count}: expected 0 <= index < count <= 255")
        try:
            head = HEADER.pack(VERSION, self.part_index, self.part_count, n, self.node_id,
                               self.first_step, self.session, self.seq, self.issue_us, self.dt_ms,
                               self.t0_offset_ms, self.expiry_ms)
        except struct.error as e:
            raise ValueError(f"power-limits field out of range: {e}") from None
        return head + np.asarray(self.codes, dtype="<u2").tobytes()

    @classmethod
    def unpack(cls, payload: bytes) -> PowerLimits:
        """Decode a TUNNEL payload (trailing bytes past payload_length already cut off).
        Raises PowerMsgError naming what is wrong."""
        payload = bytes(payload)
        if len(payload) < HEADER_LEN + 2:
            raise PowerMsgError(f"power-limits payload of {len(payload)} bytes; expected at least {HEADER_LEN + 2}")
        (ver, part, count, n, node_id, first, session, seq, issue_us, dt_ms, t0_ms,
         expiry_ms) = HEADER.unpack_from(payload)
        if ver != VERSION:
            raise PowerMsgError(f"power-limits version {ver}; expected {VERSION}")
        if not 1 <= n <= MAX_LEVELS or len(payload) != HEADER_LEN + 2 * n:
            raise PowerMsgError(f"power-limits payload of {len(payload)} bytes with n_levels={n}; expected {HEADER_LEN} + 2·n, n in 1..{MAX_LEVELS}")
        if not part < count:
            raise PowerMsgError(f"power-limits part {part} of {count}")
        if dt_ms == 0:
            raise PowerMsgError("power-limits dt_ms is 0; expected 1..65535 ms")
        codes = tuple(int(c) for c in np.frombuffer(payload, dtype="<u2", count=n, offset=HEADER_LEN))
        return cls(node_id=node_id, session=session, seq=seq, issue_us=issue_us, dt_ms=dt_ms,
                   expiry_ms=expiry_ms, first_step=first, codes=codes, part_index=part,
                   part_count=count, t0_offset_ms=t0_ms)

    def to_tunnel(self, target_system: int, target_component: int = 0) -> mavlink.MAVLink_tunnel_message:
        """The TUNNEL message carrying this frame to `target_system`."""
        body = self.pack()
        return mavlink.MAVLink_tunnel_message(
            target_system=target_system, target_component=target_component,
            payload_type=PAYLOAD_TYPE_POWER_LIMITS, payload_length=len(body),
            payload=list(body) + [0] * (MAX_PAYLOAD - len(body)))

    @classmethod
    def from_tunnel(cls, msg) -> PowerLimits:
        """Decode a received TUNNEL message. Raises PowerMsgError for another payload type or a
        bad payload."""
        if msg.payload_type != PAYLOAD_TYPE_POWER_LIMITS:
            raise PowerMsgError(f"TUNNEL payload_type {msg.payload_type}; expected {PAYLOAD_TYPE_POWER_LIMITS}")
        if not 0 < msg.payload_length <= MAX_PAYLOAD:
            raise PowerMsgError(f"TUNNEL payload_length {msg.payload_length}; expected 1..{MAX_PAYLOAD}")
        return cls.unpack(bytes(msg.payload[: msg.payload_length]))


def split_levels(node_id: int, session: int, seq: int, issue_us: int, dt_ms: int,
                 codes, expiry_ms: int, t0_offset_ms: int = 0,
                 max_levels: int = MAX_LEVELS) -> list[PowerLimits]:
    """Cut one node's horizon of level codes (shape (H,)) into frames of at most `max_levels`."""
    codes = [int(c) for c in np.asarray(codes, dtype=np.uint16).reshape(-1)]
    if not codes:
        raise ValueError("a plan needs at least one power level")
    if not 1 <= max_levels <= MAX_LEVELS:
        raise ValueError(f"max_levels must be 1..{MAX_LEVELS}, got {max_levels}")
    count = math.ceil(len(codes) / max_levels)
    return [PowerLimits(node_id=node_id, session=session, seq=seq, issue_us=issue_us, dt_ms=dt_ms,
                        expiry_ms=expiry_ms, first_step=i * max_levels,
                        codes=tuple(codes[i * max_levels:(i + 1) * max_levels]),
                        part_index=i, part_count=count, t0_offset_ms=t0_offset_ms)
            for i in range(count)]
