"""Benchmark the link: encode, decode, UDP loopback end to end, and the swarm step.

    python bench/link.py            # full table (about a minute on 2 cores)
    python bench/link.py --quick    # fewer repeats

Every figure is the median of several repeats on one core (the loopback run uses a second
process for the sender). Goals (issue 2): decode >= 50 000 GLOBAL_POSITION_INT/s; one step of
1 000 batched 4-UAV swarms < 5 ms.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

# Run as `python bench/link.py`, this file's folder would come first on sys.path and shadow the
# `link` package with this very script: drop it.
_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]

import numpy as np  # noqa: E402

from link.codec import Decoder, encode_global_position_int, encode_global_position_int_batch, encode_heartbeat  # noqa: E402
from link.connection import MavlinkReceiver  # noqa: E402
from link.geodesy import Origin  # noqa: E402
from link.mav import mavlink  # noqa: E402
from link.swarm import SwarmConfig, init_state, step  # noqa: E402


def _median_rate(fn, n_items: int, repeats: int) -> float:
    rates = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        rates.append(n_items / (time.perf_counter() - t))
    return statistics.median(rates)


def bench_codec(repeats: int, n: int = 20000) -> list[tuple[str, str, float]]:
    origin = Origin()
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 500, (n, 3))
    v = rng.uniform(-20, 20, (n, 3))
    frames = encode_global_position_int_batch(np.arange(n) % 64 + 1, 1000, p, v, origin, np.arange(n) % 256)
    rows = []
    rows.append(("encode GLOBAL_POSITION_INT, one call per frame", "frames/s", _median_rate(
        lambda: [encode_global_position_int(1, 1000, p[i], v[i], origin) for i in range(n // 4)], n // 4, repeats)))
    rows.append(("encode GLOBAL_POSITION_INT, batch of 64", "frames/s", _median_rate(
        lambda: [encode_global_position_int_batch(range(1, 65), 1000, p[i:i + 64], v[i:i + 64], origin, range(64))
                 for i in range(0, n - 63, 64)], (n // 64) * 64, repeats)))
    rows.append(("encode HEARTBEAT", "frames/s", _median_rate(
        lambda: [encode_heartbeat(i % 255 + 1, seq=i & 255) for i in range(n)], n, repeats)))

    def dec_datagrams():
        d = Decoder(origin)
        for f in frames:
            d.feed(f, 0, ("127.0.0.1", 14550))

    rows.append(("decode GLOBAL_POSITION_INT, one datagram each", "frames/s", _median_rate(dec_datagrams, n, repeats)))
    blob = b"".join(frames)
    rows.append(("decode GLOBAL_POSITION_INT, one buffer", "frames/s",
                 _median_rate(lambda: Decoder(origin).feed(blob, 0), n, repeats)))

    def pymavlink_parse():  # reference: pymavlink's own parser, one fresh robust parser per datagram
        for f in frames:
            m = mavlink.MAVLink(None)
            m.robust_parsing = True
            m.parse_buffer(f)

    rows.append(("pymavlink parse_buffer, one datagram each (reference)", "frames/s",
                 _median_rate(pymavlink_parse, n, repeats)))
    return rows


def bench_loopback(speedup: str, uavs: int = 64, duration_s: float = 60.0) -> tuple[str, str, float, str]:
    """`covert sim` in its own process to a MavlinkReceiver + Decoder here."""
    origin = Origin()
    with MavlinkReceiver("udpin:127.0.0.1:0") as rx:
        port = rx.address[1]
        sim = subprocess.Popen([sys.executable, "-m", "covert.cu.cli", "sim", "--out", f"udpout:127.0.0.1:{port}",
                                "--uavs", str(uavs), "--duration", str(duration_s), "--speedup", speedup],
                               stdout=subprocess.DEVNULL)
        dec = Decoder(origin)
        first = last = None
        quiet = 0
        while quiet < 10:
            got = rx.recv(0.1)
            if not got:
                quiet += 1 if first is not None or sim.poll() is not None else 0
                continue
            quiet = 0
            first = first or got[0].t_ns
            last = got[-1].t_ns
            for d in got:
                dec.feed(d.data, d.t_ns, d.sender)
        sim.wait()
    sent = int(round(duration_s * 10)) * uavs + int(duration_s) * uavs
    got = dec.stats["frames"]
    rate = got / max(1e-9, (last - first) * 1e-9)
    return (f"loopback end to end, {uavs} UAVs, speedup {speedup}", "frames/s", rate,
            f"{sent - got} of {sent} lost ({100.0 * (sent - got) / sent:.2f}%)")


def bench_swarm(repeats: int) -> list[tuple[str, str, float, str]]:
    rows = []
    for L, B in [(4, 1), (16, 1), (64, 1), (256, 1), (4, 1000), (16, 1000), (64, 100), (256, 10)]:
        cfg = SwarmConfig(n_uavs=L)
        s = init_state(cfg, range(B))
        for _ in range(3):
            s = step(cfg, s)
        t = time.perf_counter()
        s = step(cfg, s)
        n = max(3, min(200, int(0.2 / max(1e-6, time.perf_counter() - t))))  # about 0.2 s a repeat
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            for _ in range(n):
                s = step(cfg, s)
            times.append((time.perf_counter() - t) / n)
        ms = statistics.median(times) * 1e3
        goal = "goal < 5 ms" if (L, B) == (4, 1000) else ""
        rows.append((f"swarm step, L={L}, {'single' if B == 1 else f'batch of {B}'}", "ms/step", ms,
                     (f"{ms * 1e3 / B:.2f} us per swarm; " if B > 1 else "") + goal))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats")
    args = ap.parse_args(argv)
    repeats = 3 if args.quick else 7
    rows = [(*r, "goal >= 50 000" if r[0].startswith("decode GLOBAL_POSITION_INT, one datagram") else "")
            for r in bench_codec(repeats)]
    rows.append(bench_loopback("20", duration_s=30.0 if args.quick else 60.0))
    rows.append(bench_loopback("max", duration_s=30.0 if args.quick else 60.0))
    rows += bench_swarm(repeats)
    w = max(len(r[0]) for r in rows)
    print(f"{'what':<{w}}  {'median':>12}  {'unit':<9} note")
    print("-" * (w + 40))
    for name, unit, value, note in rows:
        print(f"{name:<{w}}  {value:>12,.3f}  {unit:<9} {note}" if value < 100 else
              f"{name:<{w}}  {value:>12,.0f}  {unit:<9} {note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
