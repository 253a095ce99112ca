"""Time one central-unit tick of covert allocation and detection (medians, milliseconds).

    python bench/covert.py [--repeats 7] [--quick]

For N = 25, 1 000, 10 000 nodes and L = 4, 64 UAVs over H = 100 steps (10 s at 0.1 s), float64:
- alloc fixed: FixedLambdaAllocator.allocate(forecast, nodes) (Algorithm 2 + λ, a PowerPlan),
- alloc adaptive: AdaptiveAllocator.allocate (per-UAV worst case over the margin cylinders),
- detect: the truly safe power from true positions plus the detection flags on both grids.
Goal: N = 10 000 with L = 64 allocated in under 50 ms.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1e3)
    return statistics.median(ts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--quick", action="store_true", help="skip the adaptive allocator for N = 10 000, L = 64")
    args = ap.parse_args(argv)
    # Run as `python bench/covert.py`, this file would shadow the covert package: import from the repo.
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != REPO / "bench"]
    sys.path.insert(0, str(REPO))
    from covert.adaptive import AdaptiveAllocator
    from covert.detection import detected_run
    from covert.power import FixedLambdaAllocator, safe_power_w
    from covert.types import Nodes
    from predict.types import Forecast

    rng = np.random.default_rng(0)
    H = 100
    print(f"# covert tick timings, H = {H} steps, float64, median of {args.repeats} "
          f"({platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, numpy {np.__version__})")
    print(f"{'N':>6} {'L':>3} {'alloc fixed ms':>15} {'alloc adaptive ms':>18} {'detect ms':>10}")
    fixed, adaptive = FixedLambdaAllocator(0.6), AdaptiveAllocator()
    for N in (25, 1000, 10000):
        nodes = Nodes.uniform(N, 500.0, seed=N)
        for L in (4, 64):
            true_p = np.concatenate([rng.uniform(0, 500, (L, H, 2)), rng.uniform(50, 150, (L, H, 1))], -1)
            fc = Forecast(0, "bench", 0.1, tuple(range(1, L + 1)), true_p + rng.normal(0, 10, true_p.shape))
            reps = args.repeats if N * L >= 64_000 else max(args.repeats, 30)
            plan = fixed.allocate(fc, nodes)
            t_fixed = median_ms(lambda fc=fc, nodes=nodes: fixed.allocate(fc, nodes), reps)
            if args.quick and N * L > 100_000:
                t_adapt = float("nan")
            else:
                t_adapt = median_ms(lambda fc=fc, nodes=nodes: adaptive.allocate(fc, nodes), max(3, reps // 2))

            def detect(nodes=nodes, true_p=true_p, plan=plan):
                tw = safe_power_w(nodes.p_enu_m, true_p)
                return detected_run(tw, plan.power_w, 0.1, 1.0), detected_run(tw, plan.power_w, 0.1, 0.1)

            t_det = median_ms(detect, reps)
            print(f"{N:>6} {L:>3} {t_fixed:>15.2f} {t_adapt:>18.2f} {t_det:>10.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
