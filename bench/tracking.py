"""Tracking benchmark: tracker step time, accuracy per vehicle family beside Stone Soup's tuned
filters, the gain from reported velocity, the gate on genuine reports, the swarm before/after.

    python bench/tracking.py                  # full tables (~6-10 min on 2 shared cores)
    python bench/tracking.py --runs 4 --quick # smaller, no Stone Soup peers

Everything at sigma = 5 m, 10 Hz, L = 4, errors after the first 5 s, on held-out seeds (20000+;
the tracker's defaults were tuned on seeds 1000+, link/families.py). Tables:
  1. KalmanTracker.step wall time (median ms) for L = 4, 16, 64, 256 (numpy bank) and the
     filterpy-object reference bank for small L.
  2. Per family (swarm, circles, figure-eights, waypoints, loiter, near-hover): position / velocity
     RMSE of the default tracker, the single-target one (swarm_aware=False), the swarm-tuned
     defaults from before issue 12, and Stone Soup filters tuned per family on tuning seeds
     (constant velocity KF, constant acceleration KF, constant-turn UKF): bench-only peers.
  3. Reported velocity (noise 0.5 m/s) as a measurement: the same table with it, and the gain.
  4. The live tracker through the radar stand-in on each family: reports rejected by the gate
     (genuine reports: should be ~0) and the RMSE.
  5. The swarm: how much the tracked inputs the predictors train on (tracking.batch.track_runs)
     moved from the swarm-tuned defaults to today's.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from datetime import datetime, timedelta

# Run as `python bench/tracking.py`, this folder would come first on sys.path and shadow the
# `tracking` (and `link`) packages with the bench scripts: drop it.
_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]

import numpy as np  # noqa: E402

from link.families import FAMILIES, family_batch  # noqa: E402
from link.swarm import SwarmConfig, init_state, rollout  # noqa: E402
from tracking.bank import FilterpyBank  # noqa: E402
from tracking.batch import track_runs  # noqa: E402
from tracking.config import TrackerConfig  # noqa: E402
from tracking.metrics import nees, nees_in_band, rmse  # noqa: E402
from tracking.radar import RadarConfig, RadarModel, truth_reports  # noqa: E402
from tracking.tracker import KalmanTracker  # noqa: E402

DT_NS = 100_000_000
K0 = 50
SIGMA = 5.0
# The defaults before issue 12: tuned on the swarm alone (20 m/s prior, near-constant speed).
SWARM_TUNED = TrackerConfig(
    q_speed_m2_s3=1e-3, q_heading_rad2_s=1e-5, tau_omega_free_s=0.3, sigma_omega_free_rad_s=0.1, tau_sat_s=7.0,
    tau_free_s=1.7, p_flip=0.7, speed_prior_m_s=20.0, tau_steer_s=60.0, maneuver_mode=False,
    q_vz_maneuver_m2_s3=None, steer_min_speed_m_s=0.0)


def time_steps(L: int, n_steps: int, bank=None) -> tuple[float, float]:
    """Median ms per KalmanTracker.step with L UAVs reporting every step: (wall, CPU) (the CPU
    time of this thread, robust on a shared machine)."""
    cfg = SwarmConfig(n_uavs=L)
    p, _ = rollout(cfg, init_state(cfg, [L]), n_steps + 30)
    rng = np.random.default_rng(L)
    reps = [truth_reports(k * DT_NS, p[0, k] + SIGMA * rng.standard_normal((L, 3))) for k in range(n_steps + 30)]
    tr = KalmanTracker(bank=bank)
    wall, cpu = [], []
    for k, r in enumerate(reps):
        t0, c0 = time.perf_counter(), time.thread_time()
        tr.step(k * DT_NS, r)
        if k >= 30:                          # past the start-up phase: the IMM path
            wall.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
    return 1e3 * float(np.median(wall)), 1e3 * float(np.median(cpu))


def figures(p, v, cfg=None, seed=0, v_report=False) -> dict:
    r = track_runs(p, 0.1, SIGMA, seed=seed, cfg=cfg, return_cov=True, v_true=v if v_report else None)
    e = np.concatenate([r.p_enu_m - p, r.v_enu_m_s - v], axis=-1)[:, K0:]
    assert r.cov is not None
    return {"pos": rmse(r.p_enu_m[:, K0:], p[:, K0:]), "vel": rmse(r.v_enu_m_s[:, K0:], v[:, K0:]),
            "nees_pv": nees_in_band(nees(e, r.cov[:, K0:]), 6)}


# ---- Stone Soup peers (bench-only) -----------------------------------------------------------
def _stonesoup_models(kind: str, q: float, q2: float):
    from stonesoup.models.measurement.linear import LinearGaussian
    from stonesoup.models.transition.linear import (
        CombinedLinearGaussianTransitionModel,
        ConstantAcceleration,
        ConstantVelocity,
    )
    from stonesoup.models.transition.nonlinear import ConstantTurnSandwich
    qz = 0.1
    if kind == "CV KF":
        tm = CombinedLinearGaussianTransitionModel([ConstantVelocity(q), ConstantVelocity(q), ConstantVelocity(qz)])
        mapping, ndim = (0, 2, 4), 6
    elif kind == "CA KF":
        tm = CombinedLinearGaussianTransitionModel([ConstantAcceleration(q), ConstantAcceleration(q),
                                                    ConstantVelocity(qz)])
        mapping, ndim = (0, 3, 6), 8
    else:                                     # CT UKF: [x, vx, z, vz, y, vy, omega]
        tm = ConstantTurnSandwich(linear_noise_coeffs=np.array([q, q]), turn_noise_coeff=q2,
                                  model_list=[ConstantVelocity(qz)])
        mapping, ndim = (0, 4, 2), 7
    mm = LinearGaussian(ndim_state=ndim, mapping=mapping, noise_covar=np.eye(3) * SIGMA ** 2)
    return tm, mm, mapping, ndim


def stonesoup_track(kind: str, q: float, q2: float, z, dt_s: float = 0.1):
    """One Stone Soup filter over reports z (T, 3): estimated positions (T, 3)."""
    from stonesoup.predictor.kalman import KalmanPredictor, UnscentedKalmanPredictor
    from stonesoup.types.detection import Detection
    from stonesoup.types.hypothesis import SingleHypothesis
    from stonesoup.types.state import GaussianState
    from stonesoup.updater.kalman import KalmanUpdater, UnscentedKalmanUpdater

    tm, mm, mapping, ndim = _stonesoup_models(kind, q, q2)
    if kind == "CT UKF":
        pred, upd = UnscentedKalmanPredictor(tm), UnscentedKalmanUpdater(mm)
    else:
        pred, upd = KalmanPredictor(tm), KalmanUpdater(mm)
    t0 = datetime(2026, 1, 1)
    x0 = np.zeros((ndim, 1))
    x0[list(mapping), 0] = z[0]
    P0 = np.eye(ndim) * 400.0
    P0[list(mapping), list(mapping)] = SIGMA ** 2
    if kind == "CT UKF":
        P0[6, 6] = 0.1
    state = GaussianState(x0, P0, timestamp=t0)
    out = np.empty((len(z), 3))
    out[0] = z[0]
    for k in range(1, len(z)):
        ts = t0 + timedelta(seconds=k * dt_s)
        prediction = pred.predict(state, timestamp=ts)
        state = upd.update(SingleHypothesis(prediction, Detection(z[k][:, None], timestamp=ts, measurement_model=mm)))
        out[k] = np.asarray(state.state_vector, float)[list(mapping), 0]
    return out


PEER_GRID = {"CV KF": [(q, 0.0) for q in (1.0, 3.0, 10.0, 30.0)],
             "CA KF": [(q, 0.0) for q in (0.3, 1.0, 3.0, 10.0)],
             "CT UKF": [(q, q2) for q in (0.3, 1.0, 3.0) for q2 in (1e-3, 1e-2)]}


def peer_rmse(kind, q, q2, p, seed):
    """Position RMSE of a Stone Soup filter on p (B, T, L, 3) with the noise track_runs draws
    for the same seed (the same reports as ours)."""
    rng = np.random.default_rng(seed)
    z = p + SIGMA * rng.standard_normal(p.shape)
    est = np.empty_like(p)
    for b in range(p.shape[0]):
        for u in range(p.shape[2]):
            est[b, :, u] = stonesoup_track(kind, q, q2, z[b, :, u])
    return rmse(est[:, K0:], p[:, K0:])


def peers(family: str, p_eval, seconds: float) -> dict:
    """Each Stone Soup filter tuned on one tuning run of the family, then run on p_eval."""
    _, p_tune, _ = family_batch(family, [1000], 4, min(seconds, 25.0), 0.1)
    out = {}
    for kind, grid in PEER_GRID.items():
        best = min(grid, key=lambda g: peer_rmse(kind, g[0], g[1], p_tune, 1))
        out[kind] = (peer_rmse(kind, best[0], best[1], p_eval, 2), best)
    return out


# ---- the live tracker on the families --------------------------------------------------------
def live(p, v, cfg=None, with_v=False) -> dict:
    ep, stats = [], None
    for b in range(p.shape[0]):
        radar = RadarModel(RadarConfig(sigma_m=SIGMA, seed=b))
        tr = KalmanTracker(cfg)
        for k in range(p.shape[1]):
            reps = radar.observe(k * DT_NS, truth_reports(k * DT_NS, p[b, k], v[b, k] if with_v else None))
            ts = tr.step(k * DT_NS, reps)
            if k >= K0 and len(ts.tracks) == p.shape[2]:
                ep.append(ts.positions() - p[b, k])
        stats = tr.stats if stats is None else stats + tr.stats
    return {"pos": float(np.sqrt(np.mean(np.sum(np.square(ep), axis=-1)))), "stats": stats}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=12, help="held-out runs per family (L = 4)")
    ap.add_argument("--seconds", type=float, default=40.0, help="length of each run, s")
    ap.add_argument("--steps", type=int, default=100, help="timed tracker steps per L")
    ap.add_argument("--peer-runs", type=int, default=3, help="held-out runs per family for the Stone Soup peers")
    ap.add_argument("--quick", action="store_true", help="skip the filterpy timings and the Stone Soup peers")
    a = ap.parse_args(argv)

    print("\n== 1. KalmanTracker.step, sigma = 5 m, every UAV reporting (median ms per step, wall / CPU) ==")
    print(f"{'L':>5} {'numpy':>17} {'filterpy':>17}")
    for L in (4, 16, 64, 256):
        fp = time_steps(L, min(a.steps, 30), FilterpyBank) if (not a.quick and L <= 16) else (np.nan, np.nan)
        nw = time_steps(L, a.steps)
        print(f"{L:5d} {nw[0]:8.3f} / {nw[1]:6.3f} {fp[0]:8.3f} / {fp[1]:6.3f}")

    seeds = range(20000, 20000 + a.runs)
    data = {f: family_batch(f, seeds, 4, a.seconds, 0.1)[1:] for f in FAMILIES}
    print(f"\n== 2. per family: {a.runs} held-out runs x {a.seconds:.0f} s, position / velocity RMSE (m, m/s) ==")
    cols = ["default", "single-target", "swarm-tuned (old)"]
    peer_cols = [] if a.quick else list(PEER_GRID)
    print(f"{'family':>14} " + " ".join(f"{c:>19}" for c in cols) + f" {'NEES pv':>8}"
          + ("" if a.quick else f"  | {a.peer_runs} runs: {'default':>8}" + "".join(f" {c:>9}" for c in peer_cols)))
    for f, (p, v) in data.items():
        d = figures(p, v, seed=1)
        row = [d, figures(p, v, TrackerConfig(swarm_aware=False), seed=1), figures(p, v, SWARM_TUNED, seed=1)]
        line = f"{f:>14} " + " ".join(f"{r['pos']:9.2f} / {r['vel']:6.2f}  " for r in row) + f" {d['nees_pv']:8.2f}"
        if peer_cols:
            ps = peers(f, p[:a.peer_runs], a.seconds)
            ours = figures(p[:a.peer_runs], v[:a.peer_runs], seed=2)["pos"]
            line += f"  | {'':>6} {ours:8.2f}" + "".join(f" {ps[c][0]:9.2f}" for c in peer_cols)
        print(line)
    if peer_cols:
        print(f"(right: position RMSE on the first {a.peer_runs} runs, the same noisy reports for every filter; the "
              "Stone Soup filters are tuned per family on a tuning seed over a noise grid, ours once for all families)")

    print("\n== 3. reported velocity (noise 0.5 m/s) as a measurement: default tracker ==")
    print(f"{'family':>14} {'pos only':>16} {'pos + vel':>16} {'pos gain':>9} {'vel gain':>9}")
    for f, (p, v) in data.items():
        a0, a1 = figures(p, v, seed=2), figures(p, v, seed=2, v_report=True)
        print(f"{f:>14} {a0['pos']:7.2f} / {a0['vel']:5.2f} {a1['pos']:7.2f} / {a1['vel']:5.2f} "
              f"{100 * (1 - a1['pos'] / a0['pos']):8.0f}% {100 * (1 - a1['vel'] / a0['vel']):8.0f}%")

    print("\n== 4. live tracker through the radar stand-in: genuine reports rejected by the gate ==")
    print(f"{'family':>14} {'pos RMSE':>9} {'reports':>8} {'rejected':>9}  by reason")
    n_live = max(1, a.runs // 4)
    for f, (p, v) in data.items():
        r = live(p[:n_live], v[:n_live])
        st = r["stats"]
        why = ", ".join(f"{k[9:]} {st[k]}" for k in ("rejected_speed", "rejected_accel", "rejected_velocity",
                                                      "rejected_chi2") if st[k])
        print(f"{f:>14} {r['pos']:9.2f} {st['reports']:8d} {st['rejected']:9d}  {why or '-'}")

    print("\n== 5. the swarm: training inputs (track_runs, sigma 5 m) before and after issue 12 ==")
    p, v = data["swarm"]
    old = track_runs(p, 0.1, SIGMA, seed=3, cfg=SWARM_TUNED)
    new = track_runs(p, 0.1, SIGMA, seed=3)
    dp = np.linalg.norm(new.p_enu_m - old.p_enu_m, axis=-1)[:, K0:]
    dv = np.linalg.norm(new.v_enu_m_s - old.v_enu_m_s, axis=-1)[:, K0:]
    print(f"pos RMSE old {rmse(old.p_enu_m[:, K0:], p[:, K0:]):.2f} m, new {rmse(new.p_enu_m[:, K0:], p[:, K0:]):.2f} m; "
          f"vel RMSE old {rmse(old.v_enu_m_s[:, K0:], v[:, K0:]):.2f}, new {rmse(new.v_enu_m_s[:, K0:], v[:, K0:]):.2f} m/s")
    print(f"new - old tracks: position mean {dp.mean():.2f} m (p95 {np.percentile(dp, 95):.2f}), "
          f"velocity mean {dv.mean():.2f} m/s (p95 {np.percentile(dv, 95):.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
