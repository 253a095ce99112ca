"""Track many simulated runs at once (training and evaluation data for the predictors).

Same motion model, tuning and start-up as the live `KalmanTracker` (both use
tracking/filters.py), vectorised over every (run, UAV) filter: B runs x L UAVs filters step
together through T regular samples. With `TrackerConfig.swarm_aware` the L UAVs of a run are
one swarm: each prediction steers by the Couzin rule on the run's estimates at the previous
sample (tracking/steering.py), as the live tracker does with its identified tracks.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracking import filters as fl
from tracking import motion as mo
from tracking import steering
from tracking.config import TrackerConfig


@dataclass(frozen=True, eq=False)
class TrackedRuns:
    """Tracked states at every sample, as the tracker reports them after each update.

    p_enu_m, v_enu_m_s: (B, T, L, 3), ENU m and m/s. cov: (B, T, L, 6, 6) over [p, v], or None
    when not asked for. z_enu_m: (B, T, L, 3) the noisy measurements fed to the filters.
    mode_prob: (B, T, L, M) IMM mode probabilities [free, +turn, -turn] and, swarm-aware (M = 4),
    steered (1/M each during start-up).
    """

    p_enu_m: np.ndarray
    v_enu_m_s: np.ndarray
    cov: np.ndarray | None
    z_enu_m: np.ndarray
    mode_prob: np.ndarray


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
               return_cov: bool = False, progress: bool = False) -> TrackedRuns:
    """Add Gaussian noise of std sigma_m (m, per axis; seeded by `seed`) to the true
    positions p_true (B, T, L, 3) sampled every dt_s seconds, and track each (run, UAV) with
    the tracker's filter (its R uses sigma_m; sigma_m = 0 is tracked with a 1 cm R).

    Returns TrackedRuns; `cov` is filled only with return_cov=True (it needs B*T*L*288 bytes).
    """
    p = _check(p_true, dt_s, sigma_m)
    cfg = (cfg or TrackerConfig()).with_(sigma_m=max(float(sigma_m), 0.01))
    B, T, L, _ = p.shape
    N = B * L
    rng = np.random.default_rng(seed)
    z_all = p + sigma_m * rng.standard_normal(p.shape)
    out_pv = np.empty((B, T, L, 6))
    M = fl.n_modes(cfg)
    out_mu = np.empty((B, T, L, M))
    out_cov = np.empty((B, T, L, 6, 6)) if return_cov else None
    dt = np.full(N, float(dt_s))

    steps = range(T)
    if progress:
        from tqdm import tqdm
        steps = tqdm(steps, desc="track_runs", unit="step")
    x = P = mu = xv = Pv = pv = C = None
    xcv, Pcv = None, None
    for k in steps:
        z = z_all[:, k].reshape(N, 3)
        if k == 0:
            xcv, Pcv = fl.cv_start(cfg, z)
        elif k < cfg.init_reports:
            xcv, Pcv = fl.cv_predict(cfg, xcv, Pcv, dt)
            xcv, Pcv = fl.cv_update(cfg, xcv, Pcv, z)
        else:
            if k == cfg.init_reports:
                x, P, mu, xv, Pv = fl.imm_start(cfg, xcv, Pcv)
            steer = None
            if cfg.swarm_aware:   # each run is one swarm: the rule on the estimates at the last sample
                phi_des, var_des = steering.steer_inputs(cfg, pv.reshape(B, L, 6), C.reshape(B, L, 6, 6))
                steer = (phi_des.reshape(N), var_des.reshape(N), np.ones(N, bool))
            x, P, cbar = fl.imm_predict(cfg, x, P, mu, dt, steer)
            x, P, mu = fl.imm_update(cfg, x, P, cbar, z)
            xv, Pv = fl.vert_predict(cfg, xv, Pv, dt)
            xv, Pv = fl.vert_update(cfg, xv, Pv, z)
        if k < cfg.init_reports:
            pv, C = xcv, Pcv
            m = np.full((N, M), 1.0 / M)
        else:
            xc, Pc = fl.imm_combine(x, P, mu)
            pv, C = mo.ct_to_pv(xc, Pc, xv, Pv)
            m = mu
        out_pv[:, k] = pv.reshape(B, L, 6)
        out_mu[:, k] = m.reshape(B, L, M)
        if return_cov:
            out_cov[:, k] = C.reshape(B, L, 6, 6)
    return TrackedRuns(out_pv[..., :3], out_pv[..., 3:], out_cov, z_all, out_mu)
