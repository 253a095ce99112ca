"""Inputs and outputs of the learned predictors, normalised with training-data statistics only.

Node features of UAV i at tick t (a window of `feat_steps` ticks, latest last), over the swarm's
`dims` coordinates: latest tracked position p_t and velocity v_t, then for each older tick w the
offset p_w − p_t and the velocity v_w (positions-only variants drop the velocities).
Each feature column is standardised with the training set's mean and std.

Outputs are a correction to a base forecast, scaled per step: p̂_k = base_k + s_k · y_k, where the
base is constant velocity from the latest tracked state (constant position for positions-only
models), and s_k is the training set's RMS of (true − base) at step k (k = 0 is the tracked
position's own error, used by the graph autoencoder's reconstruction step).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


def node_features(hist_p, hist_v, dims: int, feat_steps: int, use_velocity: bool, centroid: bool = False) -> np.ndarray:
    """hist_p, hist_v: (B, W, L, 3) -> (B, L, F) raw features (W >= feat_steps is cut, smaller padded).
    centroid=True gives the latest position relative to the swarm's horizontal centroid (x, y;
    z stays absolute), so the features do not change under a horizontal shift of the swarm."""
    W = hist_p.shape[1]
    if W < feat_steps:  # pad by repeating the oldest tick
        pad = feat_steps - W
        hist_p = np.concatenate([np.repeat(hist_p[:, :1], pad, 1), hist_p], 1)
        hist_v = np.concatenate([np.repeat(hist_v[:, :1], pad, 1), hist_v], 1)
    hp = hist_p[:, -feat_steps:, :, :dims]
    hv = hist_v[:, -feat_steps:, :, :dims]
    p0, v0 = hp[:, -1], hv[:, -1]  # (B, L, d)
    p_in = p0
    if centroid:
        p_in = p0.copy()
        p_in[..., :2] -= p0[..., :2].mean(axis=1, keepdims=True)
    parts = [p_in, v0] if use_velocity else [p_in]
    for w in range(feat_steps - 2, -1, -1):  # newest older tick first
        parts.append(hp[:, w] - p0)
        if use_velocity:
            parts.append(hv[:, w])
    return np.concatenate(parts, axis=-1).astype(np.float32)


def base_forecast(hist_p, hist_v, horizon_steps: int, dt_s: float, use_velocity: bool) -> np.ndarray:
    """(B, W, L, 3) -> (B, L, H+1, 3): k = 0..H from the latest tracked state (z velocity ignored
    in 2D, where the altitude is fixed)."""
    p0, v0 = hist_p[:, -1], hist_v[:, -1]
    k = np.arange(0, horizon_steps + 1)[None, None, :, None] * dt_s
    if not use_velocity:
        return np.repeat(p0[:, :, None, :], horizon_steps + 1, axis=2)
    return p0[:, :, None, :] + k * v0[:, :, None, :]


@dataclass
class Normaliser:
    """feat_mean, feat_std: (F,); res_std: (H+1,) metres; see the module docstring."""

    feat_mean: np.ndarray
    feat_std: np.ndarray
    res_std: np.ndarray

    @classmethod
    def fit(cls, feats: np.ndarray, residual: np.ndarray, isotropic_dims: int = 0) -> Normaliser:
        """feats (B, L, F) training features; residual (B, L, H+1, d) true − base on training data.
        isotropic_dims=d: features are groups of d-vectors whose (x, y) get mean 0 and one pooled
        std, so a rotation about z commutes with the normalisation (for rotation augmentation)."""
        f = feats.reshape(-1, feats.shape[-1])
        mean, std = f.mean(axis=0), f.std(axis=0)
        if isotropic_dims:
            for g in range(0, f.shape[1], isotropic_dims):
                mean[g:g + 2] = 0.0
                std[g:g + 2] = np.sqrt(np.mean(f[:, g:g + 2] ** 2))
        res = np.sqrt(np.mean(residual**2, axis=(0, 1, 3)))
        return cls(mean, np.where(std < 1e-6, 1.0, std), np.maximum(res, 1e-3))

    def to_state(self) -> dict:
        return {k: torch.as_tensor(np.asarray(getattr(self, k), np.float32)) for k in ("feat_mean", "feat_std", "res_std")}

    @classmethod
    def from_state(cls, d: dict) -> Normaliser:
        return cls(*(np.asarray(d[k], np.float32) for k in ("feat_mean", "feat_std", "res_std")))

    def norm(self, feats: np.ndarray) -> np.ndarray:
        return ((feats - self.feat_mean) / self.feat_std).astype(np.float32)


def adjacency(hist_p, dims: int, radius_m: float) -> np.ndarray:
    """(B, W, L, 3) -> (B, L, L) float32: 1 where the latest tracked distance ≤ radius (no self loops)."""
    p = hist_p[:, -1, :, :dims]
    d = np.sqrt(np.sum((p[:, :, None] - p[:, None, :]) ** 2, -1))
    a = (d <= radius_m) & ~np.eye(p.shape[1], dtype=bool)[None]
    return a.astype(np.float32)


def rotate_xy(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, d: int) -> torch.Tensor:
    """Rotate every d-vector group of the last axis about z: x (..., n·d); cos, sin broadcast to
    x[..., 0] (e.g. (B, 1, 1) for a per-sample angle). Returns a new tensor."""
    g = x.unflatten(-1, (-1, d))  # (..., n, d)
    c, s = cos[..., None], sin[..., None]
    x0, x1 = g[..., 0], g[..., 1]
    out = torch.cat([torch.stack([c * x0 - s * x1, s * x0 + c * x1], -1), g[..., 2:]], -1)
    return out.flatten(-2)
