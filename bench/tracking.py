"""Tracking benchmark: time per tracker step for L = 4, 16, 64, 256 and the accuracy table.

    python bench/tracking.py                 # full table (~4-6 min on 2 shared cores)
    python bench/tracking.py --runs 40 --quick

Prints medians of the per-step wall time (the live path: KalmanTracker.step with L reports,
sigma = 5 m at 10 Hz) and, on held-out seeds (20000+), position/velocity RMSE after the first
5 s and NEES consistency (share of samples inside the 95% chi^2 band) for sigma = 1, 5, 10 m,
for the default swarm-aware tracker and for the single-target IMM (swarm_aware=False), plus
sigma = 5 m with 30% of the reports missing (through the radar model and the tracker).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

# Run as `python bench/tracking.py`, this folder would come first on sys.path and shadow the
# `tracking` (and `link`) packages with the bench scripts: drop it.
_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from link.swarm import SwarmConfig, init_state, rollout  # noqa: E402
from tracking.batch import track_runs  # noqa: E402
from tracking.config import TrackerConfig  # noqa: E402
from tracking.metrics import nees, nees_in_band, rmse  # noqa: E402
from tracking.radar import RadarConfig, RadarModel, truth_reports  # noqa: E402
from tracking.tracker import KalmanTracker  # noqa: E402

DT_NS = 100_000_000
K0 = 50


def time_steps(L: int, n_steps: int, backend: str = "numpy") -> float:
    """Median ms per KalmanTracker.step with L UAVs reporting every step."""
    cfg = SwarmConfig(n_uavs=L)
    p, _ = rollout(cfg, init_state(cfg, [L]), n_steps + 30)
    rng = np.random.default_rng(L)
    reps = [truth_reports(k * DT_NS, p[0, k] + 5.0 * rng.standard_normal((L, 3))) for k in range(n_steps + 30)]
    tr = KalmanTracker(backend=backend)
    times = []
    for k, r in enumerate(reps):
        t0 = time.perf_counter()
        tr.step(k * DT_NS, r)
        if k >= 30:                          # past the start-up phase: the IMM path
            times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def accuracy(p, v, sigma: float, seed: int, cfg: TrackerConfig | None = None) -> dict:
    r = track_runs(p, 0.1, sigma, seed=seed, cfg=cfg, return_cov=True)
    e = np.concatenate([r.p_enu_m - p, r.v_enu_m_s - v], axis=-1)[:, K0:]
    C = r.cov[:, K0:]
    return {"pos": rmse(r.p_enu_m[:, K0:], p[:, K0:]), "vel": rmse(r.v_enu_m_s[:, K0:], v[:, K0:]),
            "nees_p": nees_in_band(nees(e[..., :3], C[..., :3, :3]), 3), "nees_pv": nees_in_band(nees(e, C), 6)}


def accuracy_missing(p, v, p_detect: float, cfg: TrackerConfig | None = None) -> dict:
    ep, ev, lost = [], [], 0
    for b in tqdm(range(p.shape[0]), desc=f"tracker p_detect={p_detect}", leave=False):
        radar = RadarModel(RadarConfig(sigma_m=5.0, p_detect=p_detect, seed=b))
        tr = KalmanTracker(cfg)
        for k in range(p.shape[1]):
            ts = tr.step(k * DT_NS, radar.observe(k * DT_NS, truth_reports(k * DT_NS, p[b, k])))
            if k >= K0:
                uav = [t for t in ts.tracks if t.uav > 0]
                if len(uav) != p.shape[2]:
                    lost += 1
                    continue
                ep.append(np.array([t.p_enu_m for t in uav]) - p[b, k])
                ev.append(np.array([t.v_enu_m_s for t in uav]) - v[b, k])
    rm = lambda e: float(np.sqrt(np.mean(np.sum(np.square(e), axis=-1))))  # noqa: E731
    return {"pos": rm(ep), "vel": rm(ev), "lost_steps": lost}


def plot_run(path: str, seed: int = 20000, seconds: float = 40.0) -> None:
    """PNG: one held-out run (sigma = 5 m, 30% of reports missing): truth, reports and tracks
    from above, and each UAV's position and velocity error over time."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = SwarmConfig()
    n = int(round(seconds / cfg.dt_s))
    p, v = rollout(cfg, init_state(cfg, [seed]), n)
    radar = RadarModel(RadarConfig(sigma_m=5.0, p_detect=0.7, seed=seed))
    tr = KalmanTracker()
    z, est, vel = [], np.full((n + 1, 4, 3), np.nan), np.full((n + 1, 4, 3), np.nan)
    for k in range(n + 1):
        reps = radar.observe(k * DT_NS, truth_reports(k * DT_NS, p[0, k]))
        z += [(r.sysid, *r.p_enu_m) for r in reps]
        for t in tr.step(k * DT_NS, reps).tracks:
            if 1 <= t.uav <= 4:
                est[k, t.uav - 1], vel[k, t.uav - 1] = t.p_enu_m, t.v_enu_m_s
    z = np.array(z)
    fig, ax = plt.subplots(1, 3, figsize=(16, 5))
    t_s = np.arange(n + 1) * cfg.dt_s
    for i in range(4):
        c = f"C{i}"
        ax[0].plot(p[0, :, i, 0], p[0, :, i, 1], color=c, lw=1, label=f"UAV {i + 1} truth")
        zi = z[z[:, 0] == i + 1]
        ax[0].plot(zi[:, 1], zi[:, 2], ".", color=c, ms=2, alpha=0.4)
        ax[0].plot(est[:, i, 0], est[:, i, 1], "--", color=c, lw=1)
        ax[1].plot(t_s, np.linalg.norm(est[:, i] - p[0, :, i], axis=1), color=c, lw=0.8)
        ax[2].plot(t_s, np.linalg.norm(vel[:, i] - v[0, :, i], axis=1), color=c, lw=0.8)
    ax[0].set(xlabel="east m", ylabel="north m", title="truth (lines), reports (dots), tracks (dashed)", aspect="equal")
    ax[0].legend(fontsize=7)
    ax[1].set(xlabel="t s", ylabel="m", title="position error", ylim=(0, 15))
    ax[2].set(xlabel="t s", ylabel="m/s", title="velocity error", ylim=(0, 20))
    fig.suptitle(f"KalmanTracker, sigma = 5 m, 30% of reports missing, seed {seed}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"\nplot: {path}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100, help="held-out runs for the accuracy table")
    ap.add_argument("--seconds", type=float, default=60.0, help="length of each run, s")
    ap.add_argument("--steps", type=int, default=100, help="timed tracker steps per L")
    ap.add_argument("--batch-runs", type=int, default=2000, help="runs for the track_runs throughput row (600 steps, L=4)")
    ap.add_argument("--quick", action="store_true", help="skip the filterpy-backend timings and the big batch")
    ap.add_argument("--plot", default=None, metavar="PNG", help="also draw one tracked run to this PNG")
    a = ap.parse_args(argv)

    print("\n== KalmanTracker.step, sigma = 5 m, every UAV reporting (median ms per step) ==")
    print(f"{'L':>5} {'numpy':>10} {'filterpy':>10}")
    for L in (4, 16, 64, 256):
        fp = time_steps(L, min(a.steps, 30), "filterpy") if (not a.quick and L <= 16) else float("nan")
        print(f"{L:5d} {time_steps(L, a.steps):10.3f} {fp:10.3f}")

    if not a.quick:
        print(f"\n== track_runs throughput: {a.batch_runs} runs x 600 steps x 4 UAVs ==")
        p = np.random.default_rng(0).uniform(0, 500, (a.batch_runs, 600, 4, 3))
        t0 = time.perf_counter()
        track_runs(p, 0.1, 5.0, seed=0)
        print(f"{time.perf_counter() - t0:.1f} s")

    cfg = SwarmConfig()
    n = int(round(a.seconds / cfg.dt_s))
    p, v = rollout(cfg, init_state(cfg, np.arange(20000, 20000 + a.runs)), n)
    print(f"\n== accuracy: {a.runs} held-out runs x {a.seconds:.0f} s, L = 4, 3D wrapped, 10 Hz, after 5 s ==")
    print("swarm-aware tracker (the default), then the single-target IMM (swarm_aware=False)")
    print(f"{'case':>32} {'pos RMSE m':>11} {'vel RMSE m/s':>13} {'NEES p in 95%':>14} {'NEES pv in 95%':>15}")
    for label, tcfg in (("", None), (" (single-target)", TrackerConfig(swarm_aware=False))):
        for sigma in (1.0, 5.0, 10.0):
            r = accuracy(p, v, sigma, seed=int(sigma * 1000), cfg=tcfg)
            case = f"sigma = {sigma:g} m{label}"
            print(f"{case:>32} {r['pos']:11.3f} {r['vel']:13.3f} {r['nees_p']:14.3f} {r['nees_pv']:15.3f}")
    m_runs = max(1, a.runs // 5)
    single = TrackerConfig(swarm_aware=False)
    for pd, label, tcfg in ((1.0, "", None), (0.7, "", None), (1.0, " (single-target)", single),
                            (0.7, " (single-target)", single)):
        r = accuracy_missing(p[:m_runs], v[:m_runs], pd, tcfg)
        label = f"5 m, {100 * (1 - pd):.0f}% missing{label}"
        print(f"{label:>32} {r['pos']:11.3f} {r['vel']:13.3f} {'':>14} {'':>15}  (tracker, {m_runs} runs, "
              f"steps without all tracks: {r['lost_steps']})")
    if a.plot:
        plot_run(a.plot)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
