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


def node_features(hist_p, hist_v, dims: int, feat_steps: int, use_velocity: bool) -> np.ndarray:
    """hist_p, hist_v: (B, W, L, 3) -> (B, L, F) raw features (W >= feat_steps is cut, smaller padded)."""
    W = hist_p.shape[1]
    if W < feat_steps:  # pad by repeating the oldest tick
        pad = feat_steps - W
        hist_p = np.concatenate([np.repeat(hist_p[:, :1], pad, 1), hist_p], 1)
        hist_v = np.concatenate([np.repeat(hist_v[:, :1], pad, 1), hist_v], 1)
    hp = hist_p[:, -feat_steps:, :, :dims]
    hv = hist_v[:, -feat_steps:, :, :dims]
    p0, v0 = hp[:, -1], hv[:, -1]  # (B, L, d)
    parts = [p0, v0] if use_velocity else [p0]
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
    def fit(cls, feats: np.ndarray, residual: np.ndarray) -> "Normaliser":
        """feats (B, L, F) training features; residual (B, L, H+1, d) true − base on training data."""
        f = feats.reshape(-1, feats.shape[-1])
        std = f.std(axis=0)
        res = np.sqrt(np.mean(residual**2, axis=(0, 1, 3)))
        return cls(f.mean(axis=0), np.where(std < 1e-6, 1.0, std), np.maximum(res, 1e-3))

    def to_state(self) -> dict:
        return {k: torch.as_tensor(np.asarray(getattr(self, k), np.float32)) for k in ("feat_mean", "feat_std", "res_std")}

    @classmethod
    def from_state(cls, d: dict) -> "Normaliser":
        return cls(*(np.asarray(d[k], np.float32) for k in ("feat_mean", "feat_std", "res_std")))

    def norm(self, feats: np.ndarray) -> np.ndarray:
        return ((feats - self.feat_mean) / self.feat_std).astype(np.float32)


def adjacency(hist_p, dims: int, radius_m: float) -> np.ndarray:
    """(B, W, L, 3) -> (B, L, L) float32: 1 where the latest tracked distance ≤ radius (no self loops)."""
    p = hist_p[:, -1, :, :dims]
    d = np.sqrt(np.sum((p[:, :, None] - p[:, None, :]) ** 2, -1))
    a = (d <= radius_m) & ~np.eye(p.shape[1], dtype=bool)[None]
    return a.astype(np.float32)
