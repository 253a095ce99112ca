"""Tracking metrics: RMSE, NEES (filter consistency) and GOSPA.

Shapes: errors and estimates (..., d); covariances (..., d, d). Units follow the inputs (m, m/s).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.stats import chi2


def rmse(est, truth) -> float:
    """sqrt(mean over samples of the squared Euclidean error); est, truth (..., d)."""
    est, truth = np.asarray(est, float), np.asarray(truth, float)
    if est.shape != truth.shape:
        raise ValueError(f"rmse needs equal shapes, got {est.shape} and {truth.shape}")
    return float(np.sqrt(np.mean(np.sum((est - truth) ** 2, axis=-1))))


def nees(err, cov) -> np.ndarray:
    """Normalised estimation error squared eᵀ C⁻¹ e per sample; err (..., d), cov (..., d, d)."""
    err, cov = np.asarray(err, float), np.asarray(cov, float)
    if cov.shape != err.shape + err.shape[-1:]:
        raise ValueError(f"nees needs err (..., d) and cov (..., d, d), got {err.shape} and {cov.shape}")
    return np.einsum("...i,...i->...", err, np.linalg.solve(cov, err[..., None])[..., 0])


def nees_band(dof: int, n_samples: int = 1, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided band for the mean of n_samples NEES values of a consistent filter with
    `dof` degrees of freedom: chi2(n dof) quantiles / n."""
    if dof < 1 or n_samples < 1 or not 0 < confidence < 1:
        raise ValueError(f"nees_band needs dof >= 1, n_samples >= 1, 0 < confidence < 1; got {dof}, {n_samples}, {confidence}")
    a = (1.0 - confidence) / 2.0
    lo, hi = chi2.ppf([a, 1.0 - a], dof * n_samples) / n_samples
    return float(lo), float(hi)


def nees_in_band(nees_values, dof: int, confidence: float = 0.95, axis=None) -> float:
    """Share of NEES values inside their band. axis=None: each value against the single-run
    band; axis=k: the mean over axis k (e.g. Monte Carlo runs) against the band for that many."""
    v = np.asarray(nees_values, float)
    n = 1 if axis is None else v.shape[axis]
    m = v if axis is None else v.mean(axis=axis)
    lo, hi = nees_band(dof, n, confidence)
    return float(np.mean((m >= lo) & (m <= hi)))


@dataclass(frozen=True)
class Gospa:
    """GOSPA (alpha = 2) and its parts, all in m^p before the root: total ** (1/p) is the distance.
    localisation: sum of assigned d^p; missed: c^p/2 per truth left unassigned; false: c^p/2
    per estimate left unassigned."""

    distance: float
    localisation: float
    missed: float
    false: float
    n_missed: int
    n_false: int


def gospa(est, truth, c: float = 10.0, p: float = 2.0) -> Gospa:
    """GOSPA between estimated positions est (m, d) and true positions truth (n, d)."""
    if c <= 0 or p < 1:
        raise ValueError(f"gospa needs c > 0 and p >= 1, got c={c}, p={p}")
    X = np.asarray(est, float).reshape(-1, np.shape(truth)[-1] if np.size(truth) else np.shape(est)[-1])
    Y = np.asarray(truth, float).reshape(-1, X.shape[1])
    half = c ** p / 2.0
    if len(X) == 0 or len(Y) == 0:
        nm, nf = len(Y), len(X)
        return Gospa(((nm + nf) * half) ** (1 / p), 0.0, nm * half, nf * half, nm, nf)
    d = np.linalg.norm(X[:, None, :] - Y[None, :, :], axis=-1)
    cost = np.minimum(d, c) ** p
    ri, ci = linear_sum_assignment(cost)
    real = d[ri, ci] < c                     # pairs at >= c are a miss plus a false track
    loc = float(np.sum(d[ri, ci][real] ** p))
    n_pairs = int(real.sum())
    nm, nf = len(Y) - n_pairs, len(X) - n_pairs
    total = loc + (nm + nf) * half
    return Gospa(total ** (1 / p), loc, nm * half, nf * half, nm, nf)
