"""Publishing power plans to the ground nodes: signed MAVLink2 TUNNEL frames, one or more per node
per plan (wire format in `link.power_msg`), each addressed to its node's sysid.

How a plan's columns become wire levels: `PowerPlan.power_w[:, k]` is the limit at time
t + (k+1)·dt (forecast step k+1). Wire step j covers [t + j·dt, t + (j+1)·dt), whose ends are
columns j−1 and j, so its level is min(column j−1, column j) (column 0 for j = 0): the node holds
a level that is safe at both ends of its interval. With `stride` s > 1 the steps are s·dt long
and each level is the minimum over the s fine steps it covers. A plan expires at the end of its
horizon (H·dt after t), or earlier with `max_age_s`.
"""
from __future__ import annotations

import socket
import sys
import time
from collections import Counter
from collections.abc import Callable

import numpy as np

from link.connection import MavlinkSender, parse_connection_string
from link.mav import GCS_COMPID, GCS_SYSID
from link.power_msg import MAX_LEVELS, NODE_SYSID_BASE, encode_power_w, node_sysid, split_levels
from link.signing import bump_timestamp, check_key, signed_mav

ON_ERROR = ("continue", "raise")
#: Per subscriber (TCP peer) queue of frames not yet taken, bytes: about 1.5 s of plans for 25
#: nodes at 10 Hz; older plans are dropped first (they are stale for a node by then anyway).
QUEUE_BYTES = 192 * 1024


class PublishError(ValueError):
    """A publish destination that cannot be used (bad address, unreachable, refused)."""


def check_node_ids(ids, sysid_base: int = NODE_SYSID_BASE) -> None:
    """Raise ValueError (one line) unless every node id fits the wire: 0..65535 and a sysid
    (sysid_base + id) in 1..254. Call it at start-up, before any work, with the nodes a CU will
    publish to; a plan naming an id that does not fit cannot be sent."""
    bad = [int(i) for i in ids if not 0 <= int(i) <= 0xFFFF or not 1 <= sysid_base + int(i) <= 254]
    if bad:
        raise ValueError(f"node ids {bad[:5]}{' ...' if len(bad) > 5 else ''} cannot be published to: with sysid "
                         f"base {sysid_base} a node id must be in {max(0, 1 - sysid_base)}..{254 - sysid_base}")


class UdpDestination:
    """A connected UDP socket to `udpout:HOST:PORT` (or `udp:HOST:PORT`, MAVProxy's --out
    meaning). Connected, so that an ICMP port-unreachable surfaces as an error on a later send
    instead of vanishing as it does for an unconnected socket."""

    def __init__(self, conn: str):
        self.conn = conn
        self.would_block = 0
        ep = parse_connection_string(conn)
        try:
            infos = socket.getaddrinfo(ep.host, ep.port, type=socket.SOCK_DGRAM)
        except socket.gaierror as e:
            raise PublishError(f"publish destination {conn!r}: cannot resolve {ep.host!r} ({e})") from None
        family, _, _, _, addr = infos[0]
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self._sock.connect(addr)
        except OSError as e:
            self._sock.close()
            raise PublishError(f"publish destination {conn!r} is unreachable: {e}") from None
        self._sock.setblocking(False)  # never wait: a datagram the socket cannot take now is dropped

    def send(self, data: bytes) -> None:
        try:
            self._sock.send(data)
        except (BlockingIOError, InterruptedError):
            self.would_block += 1

    def drops(self) -> dict:
        return {"would_block": self.would_block}

    def subscribers(self) -> list[dict]:
        return []

    def close(self) -> None:
        self._sock.close()


class _LinkDestination:
    """Any other connection string (tcp:, tcpin:, udpin:, PATH.tlog) through link.connection,
    non-blocking: each TCP subscriber has its own bounded queue (`QUEUE_BYTES`, oldest dropped)."""

    def __init__(self, conn: str, queue_bytes: int = QUEUE_BYTES):
        self.conn = conn
        try:
            self._sender = MavlinkSender(conn, queue_bytes=queue_bytes)
        except OSError as e:
            raise PublishError(f"publish destination {conn!r} cannot be opened: {e}") from None

    def send(self, data: bytes) -> None:
        self._sender.send(data)

    def drops(self) -> dict:
        st = self._sender.stats
        return {k: st[k] for k in ("queue_dropped", "would_block", "disconnected")} | {"no_subscriber": st["dropped"]}

    def subscribers(self) -> list[dict]:
        return [{"conn": self.conn, **d} for d in self._sender.subscribers()]

    def close(self) -> None:
        self._sender.close()


def open_destination(conn: str, queue_bytes: int = QUEUE_BYTES):
    """A non-blocking sender for `conn` (see link.connection for the forms). ValueError for a
    malformed string, PublishError for one that cannot be resolved or opened."""
    ep = parse_connection_string(conn)
    if ep.kind in ("udpout", "udp"):
        return UdpDestination(conn)
    return _LinkDestination(conn, queue_bytes)


class PowerPublisher:
    """Sends each node its power limits for the horizon, signed with `key` (None: unsigned,
    which any correct node rejects; only for tests of that rejection).

    conn: where all frames go (`udpout:HOST:PORT` to a router or a segment where each node keeps
    only frames addressed to it; any link.connection form works), or None to build frames
    without sending them. routes: optional {node id: conn} for nodes reached elsewhere.
    on_error: "continue" (count the failure, warn loudly on stderr via `warn`, carry on) or
    "raise" (raise PublishError). `publish` returns the frames sent, for `/mavlink/out`.

    Sends never block: a TCP subscriber that reads slowly or not at all (`--publish tcpin:`)
    has its own queue of at most `queue_bytes`, oldest frames dropped first, and costs only
    itself. `stats` counts them: `queue_dropped` (frames dropped from a slow subscriber's queue,
    or left in it when it hung up), `would_block` (UDP datagrams the socket could not take
    now), `no_subscriber` (frames for a tcpin:/udpin: destination nobody had connected to),
    `disconnected` (subscribers that hung up); `subscribers()` lists each TCP subscriber's queue.
    """

    def __init__(self, conn: str | None, key: bytes | None, *, routes: dict[int, str] | None = None,
                 sysid: int = GCS_SYSID, compid: int = GCS_COMPID, link_id: int = 0,
                 sysid_base: int = NODE_SYSID_BASE, stride: int = 1, max_age_s: float | None = None,
                 session: int | None = None, on_error: str = "continue",
                 warn: Callable[[str], None] | None = None, warn_interval_s: float = 10.0,
                 clock: Callable[[], float] = time.time, queue_bytes: int = QUEUE_BYTES):
        if on_error not in ON_ERROR:
            raise ValueError(f"on_error {on_error!r}: expected one of {ON_ERROR}")
        if not isinstance(stride, int) or stride < 1:
            raise ValueError(f"stride must be an integer >= 1, got {stride!r}")
        if max_age_s is not None and not max_age_s > 0:
            raise ValueError(f"max_age_s must be > 0 s, got {max_age_s}")
        self._key = None if key is None else check_key(key)
        self._mav = signed_mav(self._key, sysid, compid, link_id, clock)
        self._clock = clock
        self.sysid_base = sysid_base
        self.stride = stride
        self.max_age_s = max_age_s
        self.on_error = on_error
        self._warn = warn or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self._warn_interval_s = warn_interval_s
        self._last_warn = -float("inf")
        self.session = int(clock()) & 0xFFFFFFFF if session is None else int(session)
        self.seq = 0
        self.stats: Counter = Counter(plans=0, frames=0, bytes=0, sent=0, send_errors=0, queue_dropped=0,
                                      would_block=0, no_subscriber=0, disconnected=0)
        self.last_error: str | None = None
        self._dest = open_destination(conn, queue_bytes) if conn is not None else None
        self._routes = {int(n): open_destination(c, queue_bytes) for n, c in (routes or {}).items()}
        if self._key is None and (self._dest is not None or self._routes):
            self._warn("WARNING: publishing power limits UNSIGNED (no key given); ground nodes that "
                       "verify signatures, as `covert node` does, will reject every one")

    # --- frames -----------------------------------------------------------------------------
    def frames_for(self, plan) -> list[tuple[int, bytes]]:
        """(node id, signed frame) for every frame of `plan`, without sending. Advances seq."""
        power = np.asarray(plan.power_w, dtype=np.float64)
        nodes = tuple(int(n) for n in plan.node)
        if power.ndim != 2 or power.shape[0] != len(nodes) or power.shape[1] < 1:
            raise ValueError(f"plan.power_w has shape {power.shape}; expected (N={len(nodes)}, H>=1)")
        dt_s = float(plan.dt_s)
        dt_ms = int(round(dt_s * 1000 * self.stride))
        if not 1 <= dt_ms <= 0xFFFF:
            raise ValueError(f"plan.dt_s {dt_s} s x stride {self.stride} is {dt_ms} ms; expected 1..65535 ms")
        levels = interval_levels(power, self.stride)  # (N, H') W
        horizon_ms = levels.shape[1] * dt_ms
        expiry_ms = horizon_ms if self.max_age_s is None else min(horizon_ms, int(self.max_age_s * 1000))
        codes = encode_power_w(levels)
        issue_us = int(plan.t_ns) // 1000
        seq = self.seq & 0xFFFFFFFF
        self.seq += 1
        bump_timestamp(self._mav, self._clock)
        out = []
        for i, node in enumerate(nodes):
            target = node_sysid(node, self.sysid_base)
            for fr in split_levels(node, self.session, seq, issue_us, dt_ms, codes[i], expiry_ms,
                                   max_levels=MAX_LEVELS):
                out.append((node, fr.to_tunnel(target).pack(self._mav)))
        return out

    # --- sending ----------------------------------------------------------------------------
    def publish(self, plan) -> list[bytes]:
        """Build, sign and send the frames of `plan`; returns every frame built (sent or not)."""
        frames = self.frames_for(plan)
        self.stats["plans"] += 1
        for node, data in frames:
            self.stats["frames"] += 1
            self.stats["bytes"] += len(data)
            dest = self._routes.get(node, self._dest)
            if dest is None:
                continue
            try:
                dest.send(data)
                self.stats["sent"] += 1
            except OSError as e:
                self._failed(dest.conn, e)
        self._count_drops()
        return [d for _, d in frames]

    def _destinations(self) -> list:
        return [d for d in [self._dest, *self._routes.values()] if d is not None]

    def _count_drops(self) -> None:
        total: Counter = Counter()
        for d in self._destinations():
            total.update(d.drops())
        for k in ("queue_dropped", "would_block", "no_subscriber", "disconnected"):
            self.stats[k] = total[k]

    def subscribers(self) -> list[dict]:
        """Each TCP subscriber now: conn, peer, queued_frames, queued_bytes, sent_bytes, dropped."""
        return [s for d in self._destinations() for s in d.subscribers()]

    def _failed(self, conn: str, e: OSError) -> None:
        self.stats["send_errors"] += 1
        self.last_error = f"publish to {conn} failed: {e.__class__.__name__}: {e}"
        if self.on_error == "raise":
            raise PublishError(self.last_error) from e
        now = time.monotonic()
        if now - self._last_warn >= self._warn_interval_s:
            self._last_warn = now
            self._warn(f"WARNING: {self.last_error} ({self.stats['send_errors']} failed sends so far); "
                       "the CU carries on, ground nodes will fall back to their safe minimum")

    def close(self) -> None:
        for d in [self._dest, *self._routes.values()]:
            if d is not None:
                d.close()

    def __enter__(self) -> PowerPublisher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def interval_levels(power_w: np.ndarray, stride: int = 1) -> np.ndarray:
    """Per-interval limits (N, ceil(H/stride)) from column samples (N, H) at t+(k+1)·dt (W):
    level j = min(column j−1, column j), column −1 := column 0, NaN := 0; then the minimum over each
    block of `stride` steps."""
    p = np.asarray(power_w, dtype=np.float64)
    p = np.where(np.isnan(p), 0.0, p)  # an unknown limit is no limit to use: do not transmit
    prev = np.concatenate([p[:, :1], p[:, :-1]], axis=1)
    fine = np.minimum(prev, p)
    h = fine.shape[1]
    n_blocks = -(-h // stride)
    pad = n_blocks * stride - h
    if pad:
        fine = np.concatenate([fine, np.repeat(fine[:, -1:], pad, axis=1)], axis=1)
    return fine.reshape(p.shape[0], n_blocks, stride).min(axis=2)
