"""Allocation cost at scale: the CU's allocators per tick, worst-case pruning off vs on, in one run.

    python bench/allocation_scale.py                      # (L, N) = 4x25, 8x200, 16x1000, 64x1000
    python bench/allocation_scale.py --sizes 64x1000 --ticks 40
    python bench/allocation_scale.py --layout one-spot     # pruning's worst case: every UAV on one path

Per (L UAVs, N nodes): the simulated swarm (link.swarm, Algorithm 1, 3D, 50-150 m altitude over
the 500 m area), stepped 10 s before the first tick and one 10 Hz step per tick; constant-velocity
forecasts over H = 100 steps; N ground nodes uniform over the area (covert.types.uniform_nodes_p).
--layout one-spot forecasts every UAV on UAV 1's path (ties everywhere: nothing can be skipped, the
pruned path falls back to the dense one after its bounds; its overhead is what that row shows).
Each tick times `allocate` of

- fixed: FixedLambdaAllocator at the CU's λ (no worst case: the reference cost of a plan),
- adaptive: AdaptiveAllocator with the margin as the CU loads it (covert.cu.margins.load_margin:
  the shipped covert/margins/gkae_L4_3d.json, 3D reach at max(--vmax, its V_max)),
- adaptive-online: OnlineAdaptiveAllocator warm-started from that margin (the CU's default). Each
  tick it first observes the swarm's true positions as confirmed tracks, so it remembers its plans
  and scores their steps as they come due, as in the CU (a plan counts only H ticks on, so α moves
  only in runs longer than --ticks 100); that `observe` is timed apart (its own column: pruning
  does not touch it) and is not in the allocation time,

each twice, "before" with pruning off (covert.nearest.PRUNE_MIN_PAIRS raised past L·N: the dense
path, the code before pruning) and "after" with the default, alternating the order tick by tick so
that a shared machine's load falls on both alike. The table gives p50 / p90 in ms, the p50 ratio,
the p50 per UAV × node, and whether the two plans were identical (bit for bit) on every tick (for
the online allocator, a pair that learns from the same observations). Not the fail-safe wrapper
(covert.failsafe): `allocate` alone, one core.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from covert import nearest  # noqa: E402
from covert.adaptive import AdaptiveAllocator  # noqa: E402
from covert.cu.config import CUConfig  # noqa: E402
from covert.cu.margins import load_margin  # noqa: E402
from covert.online import OnlineAdaptiveAllocator  # noqa: E402
from covert.power import FixedLambdaAllocator  # noqa: E402
from covert.types import Nodes, uniform_nodes_p  # noqa: E402
from link.swarm import Swarm, SwarmConfig  # noqa: E402
from predict.types import Forecast  # noqa: E402
from tracking.types import Track, TrackSet  # noqa: E402

DENSE = 1 << 62  # PRUNE_MIN_PAIRS that no scene reaches: pruning off


def parse_sizes(text: str) -> list[tuple[int, int]]:
    out = []
    for item in text.split(","):
        try:
            L, N = (int(x) for x in item.lower().split("x"))
        except ValueError:
            raise SystemExit(f"--sizes: expected LxN items such as 64x1000, got {item!r}") from None
        if L < 1 or N < 1:
            raise SystemExit(f"--sizes: L and N must be >= 1, got {item!r}")
        out.append((L, N))
    return out


def allocators(cfg: CUConfig, margin):
    """name -> factory, built as CentralUnit.from_config builds them (less the fail-safe)."""
    pw, det, eta = cfg.p_max_w, cfg.p_det_w, cfg.eta
    return {"fixed": lambda: FixedLambdaAllocator(cfg.lambda_, pw, det, eta),
            "adaptive": lambda: AdaptiveAllocator(margin=margin, p_max_w=pw, p_det_w=det, eta=eta),
            "adaptive-online": lambda: OnlineAdaptiveAllocator(margin=margin, p_max_w=pw, p_det_w=det, eta=eta)}


def timed(alloc, forecast, nodes, min_pairs: int):
    nearest.PRUNE_MIN_PAIRS = min_pairs
    t0 = time.perf_counter()
    plan = alloc.allocate(forecast, nodes)
    return (time.perf_counter() - t0) * 1e3, plan.power_w


def true_tracks(t_ns: int, p: np.ndarray, v: np.ndarray, age_s: float) -> TrackSet:
    """The swarm's true state as confirmed, fresh tracks of sysids 1..L (what the learner scores against)."""
    return TrackSet(t_ns, tuple(Track(i + 1, t_ns, p[i].copy(), v[i].copy(), np.eye(6), age_s, "confirmed", t_ns)
                                for i in range(p.shape[0])))


def bench_size(L: int, N: int, names, cfg: CUConfig, margin, ticks: int, seed: int,
               layout: str = "swarm") -> list[dict]:
    H, dt = cfg.horizon_steps, cfg.dt_s
    sw = Swarm(SwarmConfig(n_uavs=L, dims=3), seed=seed)
    for _ in range(int(round(10.0 / dt))):
        sw.step()
    nodes = Nodes(tuple(range(N)), uniform_nodes_p(N, cfg.area_m, np.random.default_rng(seed)))
    make = allocators(cfg, margin)
    pair = {n: (make[n](), make[n]()) for n in names}  # (before, after): the online ones learn apart
    default = nearest.PRUNE_MIN_PAIRS
    times: dict[str, tuple[list, list]] = {n: ([], []) for n in names}
    observe: dict[str, list] = {n: [] for n in names}
    same = dict.fromkeys(names, True)
    lead = np.arange(1, H + 1) * dt
    try:
        for k in range(ticks + 2):  # two warm-up ticks, not counted
            sw.step()
            p = sw.p_m[:, None] + sw.v_m_s[:, None] * lead[None, :, None]  # (L, H, 3) cv forecast
            if layout == "one-spot":
                p = np.repeat(p[:1], L, axis=0)
            t_ns = k * int(round(dt * 1e9))
            fc = Forecast(t_ns, "cv", dt, tuple(range(1, L + 1)), p)
            tracks = true_tracks(t_ns, sw.p_m, sw.v_m_s, 10.0 + k * dt)
            for n in names:
                if hasattr(pair[n][0], "observe"):
                    pair[n][0].observe(t_ns, tracks)
                    t0 = time.perf_counter()
                    pair[n][1].observe(t_ns, tracks)
                    if k >= 2:
                        observe[n].append((time.perf_counter() - t0) * 1e3)
                order = (0, 1) if k % 2 == 0 else (1, 0)
                res = {}
                for i in order:
                    res[i] = timed(pair[n][i], fc, nodes, DENSE if i == 0 else default)
                same[n] &= bool(np.array_equal(res[0][1], res[1][1]))
                if k >= 2:
                    for i in (0, 1):
                        times[n][i].append(res[i][0])
    finally:
        nearest.PRUNE_MIN_PAIRS = default
    rows = []
    for n in names:
        b, a = (np.asarray(times[n][i]) for i in (0, 1))
        rows.append({"L": L, "N": N, "allocator": n, "before": (np.median(b), np.percentile(b, 90)),
                     "after": (np.median(a), np.percentile(a, 90)), "identical": same[n],
                     "observe": float(np.median(observe[n])) if observe[n] else None})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="4x25,8x200,16x1000,64x1000", help="LxN items, comma-separated")
    ap.add_argument("--ticks", type=int, default=30, help="timed ticks per size (default 30)")
    ap.add_argument("--allocators", default="fixed,adaptive,adaptive-online")
    ap.add_argument("--vmax", type=float, default=CUConfig().vmax_m_s, help="the CU's --vmax (m/s)")
    ap.add_argument("--layout", default="swarm", choices=("swarm", "one-spot"),
                    help="swarm (default): the simulated swarm; one-spot: every UAV forecast on UAV 1's path")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    names = [s.strip() for s in args.allocators.split(",") if s.strip()]
    bad = [n for n in names if n not in ("fixed", "adaptive", "adaptive-online")]
    if bad or not names:
        raise SystemExit(f"--allocators: choose from fixed, adaptive, adaptive-online; got {args.allocators!r}")
    if args.ticks < 1:
        raise SystemExit(f"--ticks must be >= 1, got {args.ticks}")
    cfg = CUConfig(vmax_m_s=args.vmax)
    margin = load_margin(cfg.margin_file, dt_s=cfg.dt_s, horizon_steps=cfg.horizon_steps, vmax_m_s=cfg.vmax_m_s,
                         swarm_kinematics=cfg.swarm_kinematics, warn=lambda line: None)
    if margin is None:
        raise SystemExit(f"the CU's margin {cfg.margin_file!r} did not load")
    print(f"allocation per tick, ms (p50 / p90 over {args.ticks} ticks, layout {args.layout}; H = {cfg.horizon_steps}, "
          f"{1 / cfg.dt_s:g} Hz; margin {cfg.margin_file}, reach {margin.v_max_m_s:g} m/s); "
          f"before = pruning off, after = default (PRUNE_MIN_PAIRS {nearest.PRUNE_MIN_PAIRS})\n")
    print("| L × N | allocator | before p50 / p90 | after p50 / p90 | p50 before/after | after, µs per UAV × node "
          "| same plans | learner observe p50 |")
    print("|---|---|---|---|---|---|---|---|")
    for L, N in parse_sizes(args.sizes):
        for r in bench_size(L, N, names, cfg, margin, args.ticks, args.seed, args.layout):
            (b50, b90), (a50, a90) = r["before"], r["after"]
            print(f"| {L} × {N} | {r['allocator']} | {b50:.2f} / {b90:.2f} | {a50:.2f} / {a90:.2f} | "
                  f"{b50 / a50:.1f}× | {a50 * 1e3 / (L * N):.2f} | {'yes' if r['identical'] else 'NO'} | "
                  f"{'—' if r['observe'] is None else format(r['observe'], '.2f')} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
