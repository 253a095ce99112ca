"""Wall time of a seed-block sweep serially and on a local Ray (issue 16), and what a task costs.

    python bench/sweep.py [--runs 1024] [--workers 2] [--block-runs 256] [--headline]

Sweep: the held-out scene making of `covert reproduce covert` (predict.data.make_eval_set over
test seeds, L = 4, 3D, σ = 5 m, H = 100), one task per block of seeds, merged in seed order.
Each engine's result is checked equal to the serial one. Printed per engine: wall time (with and
without starting Ray), speedup over serial, task count, mean per-task time (serial wall / tasks),
and the data a task moves (pickled inputs and result), plus the load average of the machine and
the speedup it gives plain processes right now (a loaded machine shares its cores with other
work: that ceiling bounds any engine, so say it beside any speedup).
--headline also times `covert reproduce covert --figures headline` end to end (the per-predictor
tasks too) at --runs test and --runs validation runs, serially and with --workers.
Goal: >= 1.6x with 2 workers on 2 idle cores.
"""
from __future__ import annotations

import argparse
import json
import os
import pickle
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _repo_path() -> None:
    """Run as `python bench/sweep.py`, bench/covert.py would shadow the covert package: import from the repo."""
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != REPO / "bench"]
    sys.path.insert(0, str(REPO))


def _noop():
    return 0


def time_scenes(runs: int, workers: int, block_runs: int) -> dict:
    from covert.sweep import Engine, eval_set, seed_blocks
    from link.swarm import SwarmConfig
    from predict.data import make_eval_set, split_seeds

    cfg = SwarmConfig(n_uavs=4, dims=3)
    seeds = split_seeds("test", runs, 0)
    blocks = seed_blocks(seeds, block_runs)
    one = make_eval_set(cfg, blocks[0], sigma_m=5.0)
    moved_in = len(pickle.dumps((cfg, {"sigma_m": 5.0}, blocks[0])))
    moved_out = len(pickle.dumps(one))
    rows: list[dict[str, Any]] = []
    ref = None
    for w in (1, workers):
        t0 = time.perf_counter()
        with Engine(workers=w, block_runs=block_runs) as eng:
            if w > 1:
                eng.map(_noop, [()] * w)  # start Ray and its workers
            t1 = time.perf_counter()
            es = eval_set(eng, cfg, seeds, sigma_m=5.0)
            t2 = time.perf_counter()
        if ref is None:
            ref = es
        same = all(np.array_equal(getattr(es, k), getattr(ref, k)) for k in ("hist_p", "hist_v", "future_p", "seeds"))
        rows.append({"engine": eng.kind, "workers": w, "wall_s": t2 - t0, "sweep_s": t2 - t1, "tasks": len(blocks),
                     "same_as_serial": same})
    serial = rows[0]["sweep_s"]
    for r in rows:
        r["speedup"] = serial / r["sweep_s"]
        r["speedup_incl_start"] = rows[0]["wall_s"] / r["wall_s"]
    return {"rows": rows, "per_task_s": serial / len(blocks), "bytes_in_per_task": moved_in,
            "bytes_out_per_task": moved_out}


_BLOCK_CODE = ("import sys; sys.path.insert(0, sys.argv[1]); from link.swarm import SwarmConfig; "
               "from predict.data import make_eval_set, split_seeds; "
               "make_eval_set(SwarmConfig(n_uavs=4, dims=3), split_seeds('test', int(sys.argv[2]), int(sys.argv[3])))")


def machine_ceiling(block_runs: int, workers: int) -> float:
    """The speedup the machine gives right now to `workers` plain processes (no Ray), each making one
    block, over one process making them one after the other: the ceiling of any engine here today."""
    import subprocess

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = lambda s: [sys.executable, "-c", _BLOCK_CODE, str(REPO), str(block_runs), str(s)]
    t0 = time.perf_counter()
    for s in range(workers):
        subprocess.run(cmd(s), env=env, check=True)
    t1 = time.perf_counter()
    procs = [subprocess.Popen(cmd(s), env=env) for s in range(workers)]
    if any(p.wait() for p in procs):
        raise RuntimeError("a block process failed")
    return (t1 - t0) / (time.perf_counter() - t1)


def time_headline(runs: int, workers: int, block_runs: int) -> list:
    from covert.cu.cli import main

    out: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as d:
        ref: Any = None
        for w in (1, workers):
            path = Path(d) / f"w{w}.json"
            t0 = time.perf_counter()
            rc = main(["reproduce", "covert", "--figures", "headline", "--runs", str(runs), "--val-runs", str(runs),
                       "--block-runs", str(block_runs), "--workers", str(w), "--no-progress", "--json", str(path)])
            wall = time.perf_counter() - t0
            j = json.loads(path.read_text())
            cfg = j.pop("config")
            for k in ("seconds", "engine", "workers", "ray_address"):
                cfg.pop(k)
            ref = ref or (j, cfg)
            out.append({"engine": "serial" if w == 1 else "ray-local", "workers": w, "rc": rc, "wall_s": wall,
                        "same_as_serial": (j, cfg) == ref})
    for r in out:
        r["speedup"] = out[0]["wall_s"] / r["wall_s"]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1024)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--block-runs", type=int, default=256)
    ap.add_argument("--headline", action="store_true", help="also time covert reproduce covert --figures headline")
    a = ap.parse_args()
    _repo_path()
    from covert.sweep import seed_blocks
    if a.workers < 2 or a.runs < 1 or a.block_runs < 1:
        print("bench/sweep.py: --workers must be >= 2, --runs and --block-runs >= 1", file=sys.stderr)
        return 2
    load0 = os.getloadavg()
    s = time_scenes(a.runs, a.workers, a.block_runs)
    print(f"scenes: {a.runs} test runs (L=4, 3D, σ=5 m, H=100) in {len(seed_blocks(np.arange(a.runs), a.block_runs))} "
          f"blocks of {a.block_runs}; {os.cpu_count()} CPUs; load average before {load0[0]:.1f}, "
          f"after {os.getloadavg()[0]:.1f}")
    print(f"{'engine':<10}{'workers':>8}{'sweep s':>9}{'x serial':>9}{'wall s':>8}{'x incl. start':>14}{'same':>6}")
    for r in s["rows"]:
        print(f"{r['engine']:<10}{r['workers']:>8}{r['sweep_s']:>9.1f}{r['speedup']:>9.2f}{r['wall_s']:>8.1f}"
              f"{r['speedup_incl_start']:>14.2f}{'yes' if r['same_as_serial'] else 'NO':>6}")
    print(f"per task: {s['per_task_s']:.2f} s serial; moves {s['bytes_in_per_task'] / 1e3:.1f} kB in, "
          f"{s['bytes_out_per_task'] / 1e6:.2f} MB out")
    print(f"machine ceiling now: {machine_ceiling(a.block_runs, a.workers):.2f}x for {a.workers} plain processes "
          f"(one block each, no Ray) over one process making them in turn")
    ok = all(r["same_as_serial"] for r in s["rows"])
    if a.headline:
        load1 = os.getloadavg()[0]
        h = time_headline(a.runs, a.workers, a.block_runs)
        print(f"\ncovert reproduce covert --figures headline --runs {a.runs} --val-runs {a.runs} "
              f"(5 predictors; load average before {load1:.1f}, after {os.getloadavg()[0]:.1f})")
        for r in h:
            print(f"{r['engine']:<10}{r['workers']:>8}{r['wall_s']:>9.1f} s{r['speedup']:>7.2f}x  "
                  f"same JSON: {'yes' if r['same_as_serial'] else 'NO'}")
        ok = ok and all(r["same_as_serial"] and r["rc"] == 0 for r in h)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
