"""Kalman algebra, vectorised over any leading batch shape: the update (linear and EKF), its
log-likelihood, and IMM moment matching. The equations follow filterpy's KalmanFilter and
IMMEstimator step for step (tests/tracking/test_filters.py checks them against filterpy).
"""
from __future__ import annotations

import numpy as np

LOG2PI = np.log(2.0 * np.pi)


def inv_det(S):
    """Inverse and determinant of symmetric positive-definite (..., m, m), m <= 3 closed form."""
    m = S.shape[-1]
    if m == 1:
        return 1.0 / S, S[..., 0, 0]
    if m == 2:
        a, b, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]
        det = a * d - b * b
        inv = np.empty(S.shape)
        inv[..., 0, 0], inv[..., 1, 1] = d, a
        inv[..., 0, 1] = inv[..., 1, 0] = -b
        inv /= det[..., None, None]
        return inv, det
    if m != 3:
        return np.linalg.inv(S), np.linalg.det(S)
    a, b, c = S[..., 0, 0], S[..., 0, 1], S[..., 0, 2]
    d, e, f = S[..., 1, 1], S[..., 1, 2], S[..., 2, 2]
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * A + b * B + c * C
    inv = np.stack([A, B, C, B, D, E, C, E, F], axis=-1).reshape(S.shape) / det[..., None, None]
    return inv, det


def as_slice(hidx):
    """hidx as a slice where it is a run of consecutive indices (basic indexing: no copies)."""
    if isinstance(hidx, slice):
        return hidx, len(range(*hidx.indices(1 << 30)))
    h = np.asarray(hidx).tolist()
    if isinstance(h, list) and h and all(isinstance(i, int) and i >= 0 for i in h) \
            and h == list(range(h[0], h[0] + len(h))):
        return slice(h[0], h[0] + len(h)), len(h)
    return hidx, len(hidx)


def _loglik(y, Si, det, m):
    Siy = (Si @ y[..., None])[..., 0]
    maha = (y * Siy).sum(axis=-1)
    return -0.5 * (maha + np.log(det) + m * LOG2PI), maha


def kalman(x, P, z, R, h, m, want_ll):
    """Update with H selecting the entries h (a slice or index array) of x (..., n).
    Returns x, P, log-likelihood (or None), and the Mahalanobis distance² (or None)."""
    y = z - x[..., h]                                  # y = z - H x
    PHt = P[..., :, h]                                 # P Hᵀ
    Sm = PHt[..., h, :] + R                            # S = H P Hᵀ + R
    Si, det = inv_det(Sm)
    K = PHt @ Si                                       # K = P Hᵀ S⁻¹
    x = x + (K @ y[..., None])[..., 0]                 # x = x + K y
    P = P - K @ PHt.swapaxes(-1, -2)                   # P = P - K H P (= Joseph form at the optimal K)
    P += P.swapaxes(-1, -2)                            # symmetrised
    P *= 0.5
    if not want_ll:
        return x, P, None, None
    ll, maha = _loglik(y, Si, det, m)
    return x, P, ll, maha


def ekf(x, P, y, H, R):
    """EKF update with the innovation y = z - h(x) (..., m) and Jacobian H (..., m, n) given.
    Returns x, P, log-likelihood and Mahalanobis distance²."""
    PHt = P @ H.swapaxes(-1, -2)                       # P Hᵀ
    Sm = H @ PHt + R                                   # S = H P Hᵀ + R
    Si, det = inv_det(Sm)
    K = PHt @ Si                                       # K = P Hᵀ S⁻¹
    x = x + (K @ y[..., None])[..., 0]                 # x = x + K y
    P = P - K @ PHt.swapaxes(-1, -2)                   # P = P - K H P
    P += P.swapaxes(-1, -2)
    P *= 0.5
    ll, maha = _loglik(y, Si, det, y.shape[-1])
    return x, P, ll, maha


def mix(w, x, P):
    """Moment matching: x0_j = sum_i w_ij x_i, P0_j = sum_i w_ij (P_i + (x_i - x0_j)(x_i - x0_j)ᵀ).
    w (n, M, J), x (n, M, d), P (n, M, d, d) -> (n, J, d), (n, J, d, d)."""
    n, M, d = x.shape
    wT = w.swapaxes(1, 2)                                          # (n, J, M)
    r = x[:, :1, :]                                                # reference, for precision
    xr = x - r
    x0r = wT @ xr                                                  # (n, J, d)
    second = P + xr[..., :, None] * xr[..., None, :]               # P_i + xr xrᵀ
    P0 = (wT @ second.reshape(n, M, d * d)).reshape(n, -1, d, d)
    P0 -= x0r[..., :, None] * x0r[..., None, :]
    return x0r + r, P0        # symmetric exactly: every term is computed the same way for (i, j) and (j, i)


def mode_probs(cbar, ll):
    """mu ∝ cbar * likelihood, per row (n, M)."""
    lw = np.log(np.maximum(cbar, 1e-300)) + ll
    lw -= lw.max(axis=1, keepdims=True)
    mu = np.exp(lw)
    mu /= mu.sum(axis=1, keepdims=True)
    return mu


def mixing(mu, T):
    """IMM mixing: cbar = mu T (n, M) and the weights omega[i, j] = T_ij mu_i / cbar_j."""
    cbar = np.einsum("ni,nij->nj", mu, T)
    om = T * mu[:, :, None] / np.maximum(cbar[:, None, :], 1e-300)
    return cbar, om
