"""Fault injection for tests and `bench/faults.py`: mutated and random datagrams, and a UDP relay
that loses, duplicates and reorders what passes through it.

Everything is seeded (`numpy.random.Generator`), so a failing case can be reproduced.
"""
from __future__ import annotations

import random
import socket
import threading
from collections import Counter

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
    twice with `duplicate`, or held back and sent after the next one with `reorder`.
    `stats` counts received, forwarded, dropped, duplicated, reordered. Runs in a daemon thread
    until `close()`; a context manager."""

    def __init__(self, dest: tuple[str, int], loss: float = 0.0, duplicate: float = 0.0,
                 reorder: float = 0.0, seed: int = 0, port: int = 0):
        for name, p in (("loss", loss), ("duplicate", duplicate), ("reorder", reorder)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} probability must be in [0, 1], got {p}")
        self.dest = dest
        self.loss, self.duplicate, self.reorder = loss, duplicate, reorder
        self._rng = random.Random(seed)
        self.stats: Counter = Counter(received=0, forwarded=0, dropped=0, duplicated=0, reordered=0)
        self._in = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._in.bind(("127.0.0.1", port))
        self._in.settimeout(0.05)
        self._out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.address = self._in.getsockname()
        self._held: bytes | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="faulty-relay", daemon=True)
        self._thread.start()

    def _send(self, data: bytes) -> None:
        self._out.sendto(data, self.dest)
        self.stats["forwarded"] += 1

    def _run(self) -> None:
        r = self._rng
        while not self._stop.is_set():
            try:
                data = self._in.recv(65535)
            except socket.timeout:
                if self._held is not None:  # nothing came to overtake it: let it go
                    self._send(self._held)
                    self._held = None
                continue
            except OSError:
                break
            self.stats["received"] += 1
            if r.random() < self.loss:
                self.stats["dropped"] += 1
                continue
            if self._held is None and r.random() < self.reorder:
                self._held = data
                self.stats["reordered"] += 1
                continue
            self._send(data)
            if r.random() < self.duplicate:
                self._send(data)
                self.stats["duplicated"] += 1
            if self._held is not None:
                self._send(self._held)
                self._held = None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._in.close()
        self._out.close()

    def __enter__(self) -> "FaultyRelay":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
