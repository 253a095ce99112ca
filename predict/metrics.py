"""The paper's prediction error (Section V-B) and its summary over runs.

ε_pred(t+Δt) = (1/L) Σ_i ‖u_i(t+Δt) − û_i(t+Δt)‖² in m², over the swarm's `dims` coordinates
(x, y in 2D; x, y, z in 3D); ε_mean = the mean of ε_pred over the whole seconds of the horizon,
Δt = 1, 2, ..., H·dt s (the paper's Δt = 1..10 s at H = 100, dt = 0.1 s), `eps_mean_m2`. This is
the one definition: the offline tables (`summarise`), training's validation loss and the CU's
run summary (`covert.cu.scoring`) all use it. The paper's units divide positions by the 500 m
area: ε_norm = ε_m² / 500².
"""
from __future__ import annotations

import numpy as np

AREA_M = 500.0


def eps_by_step_m2(pred_p, future_p, dims: int = 3) -> np.ndarray:
    """pred_p, future_p: (B, L, H, 3) ENU m. Returns (B, H) ε_pred per sample and step, m²."""
    pred_p, future_p = np.asarray(pred_p), np.asarray(future_p)
    if pred_p.shape != future_p.shape:
        raise ValueError(f"prediction shape {pred_p.shape} != truth shape {future_p.shape}")
    d = pred_p[..., :dims] - future_p[..., :dims]
    return np.mean(np.sum(d * d, axis=-1), axis=1)


def whole_second_steps(horizon_steps: int, dt_s: float) -> np.ndarray:
    """Indices into the H axis of Δt = 1, 2, ... s (e.g. 9, 19, ..., 99 for dt 0.1, H 100): the
    steps k·dt (k = 1..H) that fall on a whole second. Empty when the horizon is under 1 s."""
    if not dt_s > 0:
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    t = np.arange(1, int(horizon_steps) + 1) * float(dt_s)
    whole = (np.abs(t - np.round(t)) < 1e-6 * np.maximum(1.0, t)) & (np.round(t) >= 1)
    return np.flatnonzero(whole)


def eps_mean_m2(eps_by_step, dt_s: float) -> np.ndarray | float:
    """ε_mean from ε_pred per step (..., H): the mean over the whole-second steps Δt = 1..H·dt s;
    a horizon under 1 s (no whole second in it) averages every step. Returns (...) m²."""
    e = np.asarray(eps_by_step, float)
    idx = whole_second_steps(e.shape[-1], dt_s)
    if len(idx) == 0:
        idx = np.arange(e.shape[-1])
    out = e[..., idx].mean(axis=-1)
    return float(out) if out.ndim == 0 else out


def summarise(pred_p, future_p, dims: int = 3, dt_s: float = 0.1) -> dict:
    """Table IV figures: per-run ε_mean, its mean and 95% CI half-width (1.96·sd/√N), ε by Δt."""
    e = eps_by_step_m2(pred_p, future_p, dims)
    idx = whole_second_steps(e.shape[1], dt_s)
    if len(idx) == 0:
        idx = np.arange(e.shape[1])
    per_run = np.asarray(eps_mean_m2(e, dt_s))
    n = len(per_run)

    def ci(x) -> float:
        return float(1.96 * np.std(x, ddof=1) / np.sqrt(len(x))) if len(x) > 1 else 0.0

    return {
        "eps_mean_m2": float(per_run.mean()),
        "ci95_m2": ci(per_run),
        "eps_mean_norm": float(per_run.mean() / AREA_M**2),
        "ci95_norm": ci(per_run) / AREA_M**2,
        "eps_median_m2": float(np.median(per_run)),
        "dt_s": [float((i + 1) * dt_s) for i in idx],
        "eps_by_dt_m2": [float(x) for x in e[:, idx].mean(axis=0)],
        "ci95_by_dt_m2": [ci(e[:, i]) for i in idx],
        "n_runs": n,
    }
