"""Input bounds and damaged logs (issues 12, 13): what a flood costs the live source, and what
`covert recover` keeps of a damaged log.

    python bench/inputs.py            # about 30 s on 2 cores
    python bench/inputs.py --quick

1. Floods on loopback UDP into `covert.cu.sources.UdpMavlinkSource` (default `InputLimiter`:
   2 048 B datagrams, 2 000 datagrams/s and 256 KiB/s per sender) while a good sender sends 4 UAVs
   at 10 Hz: bytes that got through (what /mavlink/in records), the good frames kept, the tick gap,
   datagrams the kernel dropped (SO_RXQ_OVFL) and the senders given a kernel queue of their own.
2. A recorded log (`link.mcap_io.McapRecorder`, 256 KiB chunks) with 16 zero bytes written at 5 % /
   50 % of it: messages `covert recover` keeps, against a stream read that stops at the first bad
   chunk (what recover did before).
"""
from __future__ import annotations

import argparse
import os
import socket
import sys
import tempfile
import threading
import time

_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]

import numpy as np  # noqa: E402
from mcap.records import Message  # noqa: E402
from mcap.stream_reader import StreamReader  # noqa: E402

from covert.cu.sources import UdpMavlinkSource  # noqa: E402
from link.codec import encode_global_position_int  # noqa: E402
from link.connection import RCVBUF_BYTES  # noqa: E402
from link.geodesy import Origin  # noqa: E402
from link.mcap_io import McapRecorder, recover  # noqa: E402


def _attacker(kind: str, addr, seconds: float, rate: float, out) -> None:
    """Its own process (no GIL shared with the CU): `rate` datagrams/s (0: as fast as it can).
    "valid" kinds send CRC-valid GLOBAL_POSITION_INT frames claiming sysid 1 (a spoofer); "ports"
    kinds rotate over 256 source ports (256 senders)."""
    rng = np.random.default_rng(1)
    if kind.startswith("valid"):
        data = encode_global_position_int(1, 0, [3000.0, 0.0, 40.0], [0, 0, 0], Origin())
    else:
        data = rng.integers(0, 256, 65000 if kind.startswith("64 KB") else 64).astype(np.uint8).tobytes()
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(256 if "ports" in kind else 1)]
    n, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < seconds:
        if rate and n >= rate * (time.monotonic() - t0):
            time.sleep(0.0002)
            continue
        for s in socks:
            try:
                s.sendto(data, addr)
                n += 1
            except OSError:
                time.sleep(0.0005)
    out.value = n * len(data)
    for s in socks:
        s.close()


def flood(kind: str, rate: float, seconds: float) -> dict:
    import multiprocessing as mp
    src = UdpMavlinkSource("udpin:127.0.0.1:0", 10.0, 1.0, duration_s=seconds)
    addr = src.address
    stop = threading.Event()
    sent = {"good": 0}
    good_addr: dict = {}
    out = mp.Value("d", 0.0)
    attacker = mp.get_context("fork").Process(target=_attacker, args=(kind, addr, seconds + 1.0, rate, out))

    def good():
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        good_addr["a"] = s.getsockname()
        k = 0
        while not stop.is_set():
            for sysid in range(1, 5):
                s.sendto(encode_global_position_int(sysid, k * 100, [100.0 * sysid, 50.0, 40.0], [5.0, 0, 0],
                                                    Origin(), seq=k & 0xFF), addr)
                sent["good"] += 1
            k += 1
            time.sleep(0.1)
        s.close()

    threads = [threading.Thread(target=good, daemon=True)]
    attacker.start()
    for t in threads:
        t.start()
    passed_b = good_in = 0
    gaps, last = [], None
    try:
        for tk in src.ticks():
            now = time.monotonic()
            if last is not None:
                gaps.append((now - last) * 1e3)
            last = now
            for d in tk.datagrams:
                passed_b += len(d.data)
                good_in += d.sender == good_addr.get("a")
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=2)
        attacker.join(timeout=5)
        src.close()
    st = src.stats
    return {"flood": kind + (f" {rate / 1000:g}k/s" if rate else " max"), "sent_MB": out.value / 1e6,
            "passed_MB": passed_b / 1e6, "good_kept": f"{good_in}/{sent['good']}", "oversize": st["input_oversize"],
            "rate_limited": st["input_rate_limited"], "kernel_dropped": st["rx_kernel_dropped"],
            "own_queues": st["rx_peer_sockets"], "gap_p99_ms": float(np.percentile(gaps, 99)) if gaps else 0.0}


def damaged(frac: float, n: int, folder: str) -> dict:
    path = os.path.join(folder, "log.mcap")
    rng = np.random.default_rng(2)
    with McapRecorder(path) as rec:
        for k in range(n):
            t = 10**9 + k * 10**6
            rec.write_raw("/mavlink/in", rng.integers(0, 256, 40).astype(np.uint8).tobytes(), t, ("10.0.0.1", 14550))
            rec.write_json("/cu/stats", "covert.CuStats", {"type": "object"},
                           {"t_ns": t, "x": rng.random(8).tolist()}, t)
    data = bytearray(open(path, "rb").read())
    at = int(len(data) * frac)
    data[at:at + 16] = bytes(16)
    bad = os.path.join(folder, "bad.mcap")
    open(bad, "wb").write(data)
    before = 0
    try:
        with open(bad, "rb") as f:
            for r in StreamReader(f, validate_crcs=True).records:
                before += isinstance(r, Message)
    except Exception:  # the old recover stopped here
        pass
    c = recover(bad, os.path.join(folder, "rec.mcap"))
    return {"damage_at": f"{frac:.0%}", "size_MB": len(data) / 1e6, "messages": 2 * n,
            "stream_read_keeps": before, "recover_keeps": c["messages"], "skipped_bytes": c["skipped_bytes"]}


def _rmem_max() -> str:
    try:
        with open("/proc/sys/net/core/rmem_max") as f:
            return f.read().strip()
    except OSError:
        return "?"


def table(title, rows):
    print(f"\n{title}")
    keys = list(rows[0])
    print("  ".join(f"{k:>16}" for k in keys))
    for r in rows:
        print("  ".join(f"{v:>16.2f}" if isinstance(v, float) else f"{v!s:>16}" for v in r.values()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    secs = 2.0 if a.quick else 5.0
    table("1. floods into the live source (loopback, one attacker + 4 good UAVs at 10 Hz)",
          [flood(k, r, secs) for k, r in (("no flood (64 B 1/s)", 1), ("64 KB random", 0), ("64 B junk", 10_000),
                                          ("64 B junk", 30_000), ("64 B junk", 0), ("valid spoofed sysid 1", 0),
                                          ("valid, 256 ports", 0))])
    rcv = UdpMavlinkSource("udpin:127.0.0.1:0").receiver
    print(f"  shared receive buffer granted: {rcv.rcvbuf_bytes} B (asked {RCVBUF_BYTES}; "
          f"net.core.rmem_max {_rmem_max()})")
    rcv.close()
    with tempfile.TemporaryDirectory() as d:
        n = 20_000 if a.quick else 60_000
        table("2. 16 zero bytes in a recorded log", [damaged(f, n, d) for f in (0.05, 0.5)])


if __name__ == "__main__":
    main()
