"""Track many simulated runs at once (training and evaluation data for the predictors).

The same filter step as the live `KalmanTracker` (tracking.filters.step; the bank and this
driver only gather the rows), vectorised over every (run, UAV) filter: B runs x L UAVs filters step
together through T regular samples. With `TrackerConfig.swarm_aware` the L UAVs of a run are
one swarm: each prediction steers by the Couzin rule on the run's estimates at the previous
sample (tracking/steering.py), as the live tracker does with its identified tracks.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracking import filters as fl
from tracking import steering
from tracking.config import TrackerConfig


@dataclass(frozen=True, eq=False)
class TrackedRuns:
    """Tracked states at every sample, as the tracker reports them after each update.

    p_enu_m, v_enu_m_s: (B, T, L, 3), ENU m and m/s. cov: (B, T, L, 6, 6) over [p, v], or None
    when not asked for. z_enu_m: (B, T, L, 3) the noisy measurements fed to the filters.
    mode_prob: (B, T, L, M) IMM mode probabilities [free, +turn, -turn], then steered
    (swarm-aware) and agile (maneuver_mode) (1/M each during start-up). zv_enu_m_s:
    (B, T, L, 3) the noisy reported velocities fed to the filters (None: positions only).
    """

    p_enu_m: np.ndarray
    v_enu_m_s: np.ndarray
    cov: np.ndarray | None
    z_enu_m: np.ndarray
    mode_prob: np.ndarray
    zv_enu_m_s: np.ndarray | None = None


def _check(p_true, dt_s, sigma_m):
    p = np.asarray(p_true, float)
    if p.ndim != 4 or p.shape[-1] != 3:
        raise ValueError(f"p_true must have shape (B, T, L, 3), got {p.shape}")
    if p.shape[1] < 1:
        raise ValueError("p_true needs at least one time step")
    if not np.all(np.isfinite(p)):
        raise ValueError("p_true must be finite")
    if not (np.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
    if not (np.isfinite(sigma_m) and sigma_m >= 0):
        raise ValueError(f"sigma_m must be >= 0, got {sigma_m!r}")
    return p


def track_runs(p_true, dt_s: float, sigma_m: float, seed: int, cfg: TrackerConfig | None = None,
               return_cov: bool = False, progress: bool = False, v_true=None,
               sigma_v_m_s: float | None = None) -> TrackedRuns:
    """Add Gaussian noise of std sigma_m (m, per axis; seeded by `seed`) to the true
    positions p_true (B, T, L, 3) sampled every dt_s seconds, and track each (run, UAV) with
    the tracker's filter step (tracking.filters.step; its R uses sigma_m; sigma_m = 0 is
    tracked with a 1 cm R). With v_true (B, T, L, 3) the reports also carry the vehicles'
    velocities, noisy by sigma_v_m_s (default cfg.sigma_v_m_s), used as the live tracker uses
    them (TrackerConfig.use_reported_velocity).

    Returns TrackedRuns; `cov` is filled only with return_cov=True (it needs B*T*L*288 bytes).
    """
    p = _check(p_true, dt_s, sigma_m)
    cfg = (cfg or TrackerConfig()).with_(sigma_m=max(float(sigma_m), 0.01))
    B, T, L, _ = p.shape
    N = B * L
    rng = np.random.default_rng(seed)
    z_all = p + sigma_m * rng.standard_normal(p.shape)
    vz_all = None
    if v_true is not None:
        v = np.asarray(v_true, float)
        if v.shape != p.shape or not np.all(np.isfinite(v)):
            raise ValueError(f"v_true must be finite with the shape of p_true {p.shape}, got {v.shape}")
        sv = cfg.sigma_v_m_s if sigma_v_m_s is None else float(sigma_v_m_s)
        if not (np.isfinite(sv) and sv >= 0):
            raise ValueError(f"sigma_v_m_s must be >= 0, got {sigma_v_m_s!r}")
        cfg = cfg.with_(sigma_v_m_s=max(sv, 0.01))
        vz_all = v + sv * np.random.default_rng([seed, 1]).standard_normal(v.shape)
    out_pv = np.empty((B, T, L, 6))
    M = fl.n_modes(cfg)
    out_mu = np.empty((B, T, L, M))
    out_cov = np.empty((B, T, L, 6, 6)) if return_cov else None
    dt = np.full(N, float(dt_s))
    rows = np.arange(N)
    state = fl.FilterState(cfg, N)

    steps = range(T)
    if progress:
        from tqdm import tqdm
        steps = tqdm(steps, desc="track_runs", unit="step")
    pv, C = np.zeros((N, 6)), np.zeros((N, 6, 6))
    for k in steps:
        z = z_all[:, k].reshape(N, 3)
        vk = None if vz_all is None else vz_all[:, k].reshape(N, 3)
        if k == 0:
            pv, C = state.start(rows, z, vk)
        else:
            steer = None
            if cfg.swarm_aware and k >= cfg.init_reports:   # each run is one swarm: the rule on the estimates at the last sample
                phi_des, var_des = steering.steer_inputs(cfg, pv.reshape(B, L, 6), C.reshape(B, L, 6, 6))
                steer = (phi_des.reshape(N), var_des.reshape(N), np.hypot(pv[:, 3], pv[:, 4]) >= cfg.steer_min_speed_m_s)
            r = fl.step(cfg, state, rows, z, dt, steer, vk)
            pv, C = r.pv, r.C
        m = state.mu if k >= cfg.init_reports else np.full((N, M), 1.0 / M)
        out_pv[:, k] = pv.reshape(B, L, 6)
        out_mu[:, k] = m.reshape(B, L, M)
        if out_cov is not None:
            out_cov[:, k] = C.reshape(B, L, 6, 6)
    return TrackedRuns(out_pv[..., :3], out_pv[..., 3:], out_cov, z_all, out_mu, vz_all)
