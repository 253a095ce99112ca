"""Detection by the UAVs and the probability of detection (Section V-C).

Node n is detected at step k when its truly safe power is below what it transmits:
    Y_det,n(t + k·dt) = {P_n(t + k·dt) < P_tx,n(t + k·dt)},
with P_tx = λ·P̂_n for the paper's fixed-λ allocator (any allocator's plan works the same way).
A run is detected when any node is detected at any evaluated step; P_det is the fraction of
detected runs. The paper evaluates Δt = 1..H seconds (the 1 s grid: steps k = 10, 20, ... at
dt = 0.1 s); the central unit plans every 0.1 s, so the 0.1 s grid (every step) is stricter.

Shapes: powers are (B..., N, H) watts, H steps at t + k·dt, k = 1..H.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

PAPER_GRID_S = 1.0
PLAN_GRID_S = 0.1


def grid_steps(horizon_steps: int, dt_s: float, grid_s: float) -> np.ndarray:
    """0-based indices of the steps k·dt (k = 1..H) that fall on a grid of spacing grid_s.

    grid_s must be a positive whole multiple of dt_s (e.g. 1.0 or 0.1 at dt = 0.1 s).
    """
    if not dt_s > 0:
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    if not grid_s > 0:
        raise ValueError(f"grid_s must be > 0, got {grid_s}")
    m = grid_s / dt_s
    stride = int(round(m))
    if stride < 1 or abs(m - stride) > 1e-6:
        raise ValueError(f"grid_s ({grid_s}) must be a whole multiple of dt_s ({dt_s})")
    return np.arange(stride - 1, int(horizon_steps), stride)


def _check_pair(true_w, tx_w):
    t = np.asarray(true_w, dtype=np.float64)
    x = np.asarray(tx_w, dtype=np.float64)
    if t.shape != x.shape or t.ndim < 2:
        raise ValueError(f"true and transmitted power must share a shape (..., N, H); got {t.shape} and {x.shape}")
    if t.shape[-2] == 0:
        raise ValueError("the node list is empty: at least one ground node is needed")
    if np.isnan(t).any() or np.isnan(x).any():
        raise ValueError("powers hold NaN; they must be finite watts")
    return t, x


def detected(true_w, tx_w) -> np.ndarray:
    """Per node and step: P_true < P_tx. (B..., N, H) bool."""
    t, x = _check_pair(true_w, tx_w)
    return t < x


def detected_steps(true_w, tx_w, dt_s: float = 0.1, grid_s: float = PAPER_GRID_S) -> np.ndarray:
    """Per evaluated step: any node detected. Returns (B..., K) bool for the K grid steps."""
    d = detected(true_w, tx_w)
    idx = grid_steps(d.shape[-1], dt_s, grid_s)
    return np.asarray(d[..., idx].any(axis=-2))


def detected_run(true_w, tx_w, dt_s: float = 0.1, grid_s: float = PAPER_GRID_S,
                 horizon_s: float | None = None) -> np.ndarray:
    """Per run: any node at any evaluated step up to horizon_s (default: the whole plan). (B...,) bool."""
    d = detected(true_w, tx_w)
    H = d.shape[-1]
    if horizon_s is not None:
        H = int(round(horizon_s / dt_s))
        if not 1 <= H <= d.shape[-1]:
            raise ValueError(f"horizon_s must be in [dt_s, {d.shape[-1] * dt_s:g}] s, got {horizon_s}")
    idx = grid_steps(H, dt_s, grid_s)
    return np.asarray(d[..., idx].any(axis=(-2, -1)))


def first_detection_s(true_w, tx_w, dt_s: float = 0.1, grid_s: float = PAPER_GRID_S) -> np.ndarray:
    """Per run: the earliest evaluated time (s after t) at which a node is detected; inf if never."""
    steps = detected_steps(true_w, tx_w, dt_s, grid_s)  # (B..., K)
    t_k = (grid_steps(np.shape(true_w)[-1], dt_s, grid_s) + 1) * dt_s
    first = np.where(steps.any(-1), t_k[np.argmax(steps, axis=-1)], np.inf)
    return first


@dataclass(frozen=True)
class Rate:
    """A Monte-Carlo probability with its Wilson 95% interval."""

    p: float
    lo: float
    hi: float
    n: int
    k: int

    def to_json(self) -> dict:
        return {"p": self.p, "ci95": [self.lo, self.hi], "n": self.n, "k": self.k}


def wilson(k: int, n: int, conf: float = 0.95) -> Rate:
    """The Wilson score interval for k successes in n trials (good near 0 and 1)."""
    if n <= 0:
        raise ValueError(f"need at least one run to estimate a probability, got n = {n}")
    z = float(stats.norm.ppf(0.5 + conf / 2))
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    lo = 0.0 if k == 0 else max(0.0, c - h)  # exact ends: rounding leaves ~1e-18 otherwise
    hi = 1.0 if k == n else min(1.0, c + h)
    return Rate(float(p), float(lo), float(hi), int(n), int(k))


def pdet(run_detected) -> Rate:
    """P_det over runs from per-run detection flags (any shape, flattened)."""
    r = np.asarray(run_detected, dtype=bool).ravel()
    return wilson(int(r.sum()), int(r.size))


def clopper_pearson_upper(k: int, n: int, conf: float = 0.95) -> float:
    """One-sided upper confidence bound on a probability from k of n (exact, conservative)."""
    if k >= n:
        return 1.0
    return float(stats.beta.ppf(conf, k + 1, n - k))


def power_fraction(tx_w, true_w) -> np.ndarray:
    """Used fraction of the truly safe power per node and step: min(P_tx, P_true) / P_true.

    Power above the safe limit is not counted as used (it is a detection, not a gain), so a plan
    that is exactly safe scores 1 and fixed λ with a perfect forecast scores λ. Where P_true = 0
    (a UAV on top of the node) the fraction is defined as 1 if the node is silent, else 0.
    """
    t, x = _check_pair(true_w, tx_w)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.minimum(x, t) / t
    return np.where(t > 0, f, np.where(x > 0, 0.0, 1.0))
