"""Fault injection for tests and `bench/faults.py`: mutated and random datagrams, and a UDP relay
that loses, duplicates and reorders what passes through it.

Everything is seeded (`numpy.random.Generator`), so a failing case can be reproduced.
"""
from __future__ import annotations

import random
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from link.codec import encode_frame, encode_global_position_int, encode_heartbeat
from link.geodesy import Origin
from link.mav import mavlink

MUTATIONS = ("flip_bits", "set_bytes", "truncate", "extend", "length_byte", "insert", "delete",
             "splice", "repeat_header", "magic_only", "random", "empty", "concat_junk")


def frame_pool(rng: np.random.Generator, n: int = 64, origin: Origin = Origin()) -> list[bytes]:
    """Valid frames of the kinds the CU meets: GLOBAL_POSITION_INT (MAVLink2 and 1), HEARTBEAT,
    signed MAVLink2 frames and TUNNEL, from sysids 1..20."""
    out = []
    signer = mavlink.MAVLink(None, 7, 1)
    signer.signing.secret_key = bytes(32)
    signer.signing.sign_outgoing = True
    for i in range(n):
        sysid = int(rng.integers(1, 21))
        p = rng.uniform(-100, 600, 3)
        v = rng.uniform(-20, 20, 3)
        kind = i % 5
        if kind in (0, 1):
            out.append(encode_global_position_int(sysid, int(rng.integers(0, 2**31)), p, v, origin, seq=i & 0xFF))
        elif kind == 2:
            out.append(encode_global_position_int(sysid, int(rng.integers(0, 2**31)), p, v, origin,
                                                  mavlink_version=1))
        elif kind == 3:
            out.append(encode_heartbeat(sysid, seq=i & 0xFF))
        else:
            msg = mavlink.MAVLink_tunnel_message(100 + sysid, 0, 0xC0DE, 40, list(rng.integers(0, 256, 128)))
            out.append(bytes(msg.pack(signer)))
    return out


def mutate(rng: np.random.Generator, pool: list[bytes], kind: str | None = None) -> bytes:
    """One bad datagram: a frame from `pool` damaged one of the `MUTATIONS` ways, or random bytes."""
    kind = kind or MUTATIONS[int(rng.integers(len(MUTATIONS)))]
    f = bytearray(pool[int(rng.integers(len(pool)))])
    n = len(f)
    if kind == "flip_bits":
        for _ in range(int(rng.integers(1, 4))):
            j = int(rng.integers(n))
            f[j] ^= 1 << int(rng.integers(8))
    elif kind == "set_bytes":
        for _ in range(int(rng.integers(1, 6))):
            f[int(rng.integers(n))] = int(rng.integers(256))
    elif kind == "truncate":
        f = f[: int(rng.integers(0, n))]
    elif kind == "extend":
        f += rng.integers(0, 256, int(rng.integers(1, 40))).astype(np.uint8).tobytes()
    elif kind == "length_byte":
        f[1] = int(rng.integers(256))
    elif kind == "insert":
        j = int(rng.integers(n + 1))
        f[j:j] = rng.integers(0, 256, int(rng.integers(1, 8))).astype(np.uint8).tobytes()
    elif kind == "delete":
        j = int(rng.integers(n))
        del f[j:j + int(rng.integers(1, 8))]
    elif kind == "splice":
        g = pool[int(rng.integers(len(pool)))]
        f = f[: int(rng.integers(1, n + 1))] + g[int(rng.integers(0, len(g))):]
    elif kind == "repeat_header":
        f = f[:10] + f
    elif kind == "magic_only":
        f = bytearray(rng.choice([b"\xfd", b"\xfe"]) * int(rng.integers(1, 300)))
    elif kind == "random":
        f = bytearray(rng.integers(0, 256, int(rng.integers(1, 600))).astype(np.uint8).tobytes())
    elif kind == "empty":
        f = bytearray()
    elif kind == "concat_junk":  # a truncated frame followed by a whole one: only junk may be lost
        f = f[: int(rng.integers(1, n))] + f[:10]
    return bytes(f)


def marker_frame(k: int, origin: Origin = Origin(), sysid: int = 250) -> bytes:
    """The k-th valid GLOBAL_POSITION_INT marker (sysid 250, time_boot_ms = k): the fuzz checks
    that every one of them comes out of the decoder, and in order."""
    return encode_global_position_int(sysid, k, np.array([float(k % 500), 0.0, 50.0]), np.zeros(3), origin,
                                      seq=k & 0xFF)


def unknown_frame(sysid: int = 9) -> bytes:
    """A well-formed MAVLink2 frame of a message this dialect has (SYSTEM_TIME), not a position."""
    return encode_frame(mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, bytes(12), sysid)


class FaultyRelay:
    """A UDP relay on 127.0.0.1 (port 0 picks one; `.address`) forwarding every datagram to
    `dest` (host, port) after faults: each datagram is dropped with probability `loss`, sent
    twice with `duplicate`, or held back with `reorder` until `reorder_depth` later datagrams
    have overtaken it (or 50 ms pass). `stats` counts received, forwarded, dropped, duplicated,
    reordered. Runs in a daemon thread until `close()` (which lets a held datagram go first);
    a context manager."""

    def __init__(self, dest: tuple[str, int], loss: float = 0.0, duplicate: float = 0.0,
                 reorder: float = 0.0, seed: int = 0, port: int = 0, reorder_depth: int = 1):
        for name, p in (("loss", loss), ("duplicate", duplicate), ("reorder", reorder)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} probability must be in [0, 1], got {p}")
        if reorder_depth < 1:
            raise ValueError(f"reorder_depth must be >= 1, got {reorder_depth}")
        self.dest = dest
        self.loss, self.duplicate, self.reorder, self.reorder_depth = loss, duplicate, reorder, reorder_depth
        self._rng = random.Random(seed)
        self.stats: Counter = Counter(received=0, forwarded=0, dropped=0, duplicated=0, reordered=0)
        self._in = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._in.bind(("127.0.0.1", port))
        self._in.settimeout(0.05)
        self._out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.address = self._in.getsockname()
        self._held: bytes | None = None
        self._overtaken = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="faulty-relay", daemon=True)
        self._thread.start()

    def _send(self, data: bytes) -> None:
        self._out.sendto(data, self.dest)
        self.stats["forwarded"] += 1

    def _release(self) -> None:
        if self._held is not None:
            self._send(self._held)
            self._held = None

    def _run(self) -> None:
        r = self._rng
        while not self._stop.is_set():
            try:
                data = self._in.recv(65535)
            except TimeoutError:
                self._release()  # nothing came to overtake it: let it go
                continue
            except OSError:
                break
            self.stats["received"] += 1
            if r.random() < self.loss:
                self.stats["dropped"] += 1
                continue
            if self._held is None and r.random() < self.reorder:
                self._held, self._overtaken = data, 0
                self.stats["reordered"] += 1
                continue
            self._send(data)
            if r.random() < self.duplicate:
                self._send(data)
                self.stats["duplicated"] += 1
            if self._held is not None:
                self._overtaken += 1
                if self._overtaken >= self.reorder_depth:
                    self._release()
        self._release()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._in.close()
        self._out.close()

    def __enter__(self) -> FaultyRelay:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ------------------------------------------------------------------------- scenario driver

@dataclass(frozen=True)
class Scenario:
    """A fault scenario for a CU fed over real UDP through a `FaultyRelay`.

    The simulated swarm (link.swarm, `n_uavs`, `seed`) sends HEARTBEAT at 1 Hz and
    GLOBAL_POSITION_INT every step (1/rate_hz s, sysids 1..n_uavs, compid 1).
    restart_at_s: UAV 1 reboots then (its time_boot_ms starts again from 0).
    vanish: (sysid, from_s, to_s): that UAV sends nothing in between.
    spoof_sysid: a second sender (its own socket, straight to the CU) claims this sysid every
    step with a position 150 m east of the real one."""

    name: str
    duration_s: float = 15.0
    rate_hz: float = 10.0
    n_uavs: int = 3
    loss: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    restart_at_s: float | None = None
    vanish: tuple[int, float, float] | None = None
    spoof_sysid: int | None = None
    seed: int = 0


@dataclass
class ScenarioRun:
    """What a scenario did: per step its time t_ns (int ns), the true positions truth_p_m
    (T, L, 3) ENU m, whatever `tick` returned, and counters of frames sent (`sent`) and of the
    relay (`relay`)."""

    scenario: Scenario
    t_ns: list
    truth_p_m: np.ndarray
    ticks: list
    sent: Counter
    relay: Counter


def run_scenario(sc: Scenario, tick: Callable, origin: Origin = Origin(), t0_ns: int | None = None,
                 window_s: float = 0.008) -> ScenarioRun:
    """Drive `tick(t_ns, datagrams)` (e.g. `CentralUnit.tick`) through the scenario, one step at a
    time: send the step's frames, collect what reaches the CU's socket within `window_s`, stamp it
    with the step time (simulated clock, starting at t0_ns, default now) and tick. A last tick
    (duration_s·rate_hz + 1 in all) collects what was still in flight."""
    from link.connection import Datagram, MavlinkReceiver
    from link.swarm import Swarm, SwarmConfig

    swarm = Swarm(SwarmConfig(n_uavs=sc.n_uavs, dt_s=1.0 / sc.rate_hz), seed=sc.seed)
    t0_ns = time.time_ns() if t0_ns is None else t0_ns
    dt_ns = int(round(1e9 / sc.rate_hz))
    steps = int(round(sc.duration_s * sc.rate_hz))
    rx = MavlinkReceiver("udpin:127.0.0.1:0")
    assert rx.address is not None  # udpin binds at once
    cu_addr = ("127.0.0.1", rx.address[1])
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    spoofer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent: Counter = Counter()
    times, truth, ticks = [], [], []
    boot_offset_ms = 0
    try:
        with FaultyRelay(cu_addr, sc.loss, sc.duplicate, sc.reorder, seed=sc.seed,
                         reorder_depth=sc.n_uavs + 1) as relay:
            for k in range(steps):
                t_s = k / sc.rate_hz
                t_ns = t0_ns + k * dt_ns
                if sc.restart_at_s is not None and k == int(round(sc.restart_at_s * sc.rate_hz)):
                    boot_offset_ms = int(t_s * 1000)
                p, v = swarm.p_m.copy(), swarm.v_m_s.copy()
                for i in range(sc.n_uavs):
                    sysid = i + 1
                    if sc.vanish is not None and sysid == sc.vanish[0] and sc.vanish[1] <= t_s < sc.vanish[2]:
                        continue
                    boot_ms = int(t_s * 1000) + 5000 - (boot_offset_ms if sysid == 1 else 0)
                    if k % int(sc.rate_hz) == 0:
                        tx.sendto(encode_heartbeat(sysid, seq=k & 0xFF), relay.address)
                        sent["heartbeats"] += 1
                    tx.sendto(encode_global_position_int(sysid, boot_ms, p[i], v[i], origin, seq=k & 0xFF),
                              relay.address)
                    sent["positions"] += 1
                if sc.spoof_sysid is not None:
                    j = sc.spoof_sysid - 1
                    fake = p[j] + np.array([150.0, 0.0, 0.0])
                    spoofer.sendto(encode_global_position_int(sc.spoof_sysid, int(t_s * 1000), fake, v[j], origin),
                                   cu_addr)
                    sent["spoofed"] += 1
                got = []
                deadline = time.monotonic() + window_s
                while True:
                    got.extend(rx.recv(max(0.0, deadline - time.monotonic())))
                    if time.monotonic() >= deadline:
                        break
                dgs = [Datagram(t_ns, d.data, d.sender) for d in got]
                ticks.append(tick(t_ns, dgs))
                times.append(t_ns)
                truth.append(p)
                swarm.step()
        # The relay has let go of what it held: one last tick collects the stragglers, so every
        # datagram the relay forwarded reaches `tick`.
        t_ns = t0_ns + steps * dt_ns
        got = rx.recv(0.05)
        while True:
            more = rx.recv(0.01)
            if not more:
                break
            got.extend(more)
        ticks.append(tick(t_ns, [Datagram(t_ns, d.data, d.sender) for d in got]))
        times.append(t_ns)
        truth.append(swarm.p_m.copy())
        relay_stats = Counter(relay.stats)
    finally:
        rx.close()
        tx.close()
        spoofer.close()
    return ScenarioRun(sc, times, np.array(truth), ticks, sent, relay_stats)
