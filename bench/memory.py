"""Max RSS of `covert run` on a synthetic 4-vehicle telemetry log: a short one against a long one.

    python bench/memory.py [--short-s 20] [--long-min 30] [--uavs 4] [--report-hz 10] [--predictor gkae]

Each log is a Mission Planner style .tlog (8-byte big-endian µs time stamp + MAVLink frame) of a
swarm (link.swarm) reporting GLOBAL_POSITION_INT at --report-hz with a HEARTBEAT a second, with
no simulated truth: what a real flight gives. Each run is a child process, on default flags
(`python -m covert.cu.cli run --source F.tlog --log L.mcap --quiet --no-plot`), and its max RSS
is the kernel's for that child alone (os.wait4's rusage, ru_maxrss). Prints a table; the goal
(issue 12) is the long run's max RSS within 1.25× the short run's.
"""
from __future__ import annotations

import argparse
import os
import platform
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
T0_US = 1_750_000_000_000_000


def write_tlog(path: Path, seconds: float, n_uavs: int, report_hz: float, seed: int = 4) -> int:
    """A tlog of `seconds` of a swarm of n_uavs; returns the frames written."""
    from link.codec import encode_global_position_int_batch, encode_heartbeat
    from link.geodesy import Origin
    from link.swarm import Swarm, SwarmConfig

    cfg = SwarmConfig(n_uavs=n_uavs)
    sw = Swarm(cfg, seed=seed)
    uavs = list(range(1, n_uavs + 1))
    steps_per_report = max(1, int(round(1.0 / (report_hz * cfg.dt_s))))
    n = 0
    with open(path, "wb") as f:
        k = 0
        t_s = 0.0
        dt = 1.0 / report_hz
        while t_s < seconds:
            frames = encode_global_position_int_batch(uavs, int(t_s * 1000), sw.p_m, sw.v_m_s, Origin(),
                                                      [k % 256] * n_uavs)
            if k % max(1, int(round(report_hz))) == 0:
                frames += [encode_heartbeat(s) for s in uavs]
            stamp = struct.pack(">Q", T0_US + int(round(t_s * 1e6)))
            f.write(b"".join(stamp + fr for fr in frames))
            n += len(frames)
            for _ in range(steps_per_report):
                sw.step()
            k += 1
            t_s = k * dt
    return n


def run_child(tlog: Path, log: Path, predictor: str | None) -> dict:
    """`covert run` on the tlog as a child process: wall seconds, max RSS (MiB), exit status."""
    cmd = [sys.executable, "-m", "covert.cu.cli", "run", "--source", str(tlog), "--log", str(log), "--quiet",
           "--no-plot"] + (["--predictor", predictor] if predictor else [])
    with tempfile.TemporaryFile() as errf:  # a file, not a pipe: a chatty child cannot block on it
        t = time.perf_counter()
        p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=errf)
        _, status, ru = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t
        p.returncode = os.waitstatus_to_exitcode(status)
        errf.seek(0)
        err = errf.read().decode(errors="replace")
    return {"rc": p.returncode, "wall_s": wall, "max_rss_mib": ru.ru_maxrss / 1024.0, "stderr": err.strip()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--short-s", type=float, default=20.0, help="the short log, seconds (default 20)")
    ap.add_argument("--long-min", type=float, default=30.0, help="the long log, minutes (default 30)")
    ap.add_argument("--uavs", type=int, default=4)
    ap.add_argument("--report-hz", type=float, default=10.0, help="GLOBAL_POSITION_INT rate per vehicle (default 10)")
    ap.add_argument("--predictor", default=None, help="the CU's predictor (default: its default, gkae)")
    args = ap.parse_args(argv)
    # Run as `python bench/memory.py`, bench/link.py would shadow the link package: import from the repo.
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != REPO / "bench"]
    sys.path.insert(0, str(REPO))
    from link.mcap_io import read_log

    print(f"# covert run max RSS on {args.uavs}-vehicle tlogs at {args.report_hz:g} Hz, no truth, predictor "
          f"{args.predictor or 'default'} ({platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"python {platform.python_version()})")
    print(f"{'log':>10} {'frames':>8} {'ticks':>7} {'wall s':>8} {'max RSS MiB':>12} {'x short':>8} {'log MiB':>8}")
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="covert-bench-memory-") as d:
        for label, seconds in (("short", args.short_s), ("long", args.long_min * 60.0)):
            tlog, log = Path(d) / f"{label}.tlog", Path(d) / f"{label}.mcap"
            frames = write_tlog(tlog, seconds, args.uavs, args.report_hz)
            r = run_child(tlog, log, args.predictor)
            if r["rc"] != 0:
                print(f"{label}: covert run exited {r['rc']}: {r['stderr'].splitlines()[-1:]}", file=sys.stderr)
                return 1
            summary: dict = next((m.data for m in read_log(log, topics=["/cu/summary"])), {})
            base = rows[0]["max_rss_mib"] if rows else r["max_rss_mib"]
            rows.append(r)
            name = f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.0f} min"
            print(f"{name:>10} {frames:>8} {summary.get('ticks', 0):>7} {r['wall_s']:>8.1f} {r['max_rss_mib']:>12.0f} "
                  f"{r['max_rss_mib'] / base:>8.2f} {log.stat().st_size / 2**20:>8.1f}", flush=True)
            tlog.unlink()
            log.unlink()
    ratio = rows[1]["max_rss_mib"] / rows[0]["max_rss_mib"]
    print(f"# long / short max RSS: {ratio:.2f} (goal <= 1.25)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
