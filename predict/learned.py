"""Learned predictors behind the common interface: the recipe of each method and the wrapper
that turns a trained model plus its normalisation into `predict_batch` / `forecast`."""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from predict.base import BatchPredictor, check_hist
from predict.baselines import KINDS as RECURRENT
from predict.baselines import RecurrentConfig, RecurrentForecaster
from predict.features import Normaliser, adjacency, base_forecast, node_features
from predict.gkae import GKAE, PAPER_SIZES, GkaeConfig

# method -> how its inputs are built. feat_steps: ticks in each node's features; window: ticks read.
RECIPES: dict[str, dict[str, Any]] = {
    "gkae": dict(kind="gkae_node", feat_steps=8, use_velocity=True, sizes={}),  # any L: predict.gkae_any
    "gkae_l4": dict(kind="gkae", feat_steps=8, use_velocity=True, sizes={}),  # the fixed-L GKAE (was `gkae`)
    "gkae_paper": dict(kind="gkae", feat_steps=8, use_velocity=True, sizes=PAPER_SIZES),
    "gkae_positions": dict(kind="gkae", feat_steps=1, use_velocity=False, sizes={}),
    **{k: dict(kind=k, feat_steps=1, use_velocity=True, sizes={}) for k in RECURRENT},
}
WINDOW_STEPS = 8  # 0.8 s at 10 Hz: the baselines' input window and what every learned model reads
EDGE_RADIUS_M = 500.0  # graph edges: r_att, the range the dynamics interact over


def build_model(kind: str, model_config: dict) -> torch.nn.Module:
    if kind == "gkae":
        return GKAE(GkaeConfig(**model_config))
    if kind in RECURRENT:
        return RecurrentForecaster(RecurrentConfig(**model_config))
    raise ValueError(f"unknown model kind {kind!r}")


def n_params(model: torch.nn.Module) -> int:
    return int(sum(p.numel() for p in model.parameters()))


class LearnedPredictor(BatchPredictor):
    """A trained model. predict_batch: (B, W, L, 3) tracked windows -> (B, L, H, 3), H <= trained H.
    spread_batch: the validation RMS error per step (B, L, H), metres, as a one-sigma spread.

    Tracks of another L than the model was trained for are refused (ValueError); the CU's one
    fallback path (predict.selector.PredictorSelector, counted in /cu/stats) serves them."""

    def __init__(self, method: str, model: torch.nn.Module, norm: Normaliser, dims: int, n_uavs: int,
                 horizon_steps: int, dt_s: float, val_rmse_by_step=None, info: dict | None = None) -> None:
        self.window_steps = WINDOW_STEPS
        super().__init__()
        self.method = self.name = method
        self.recipe = RECIPES[method]
        self.model = model.eval()
        self.norm, self.dims, self.n_uavs = norm, dims, n_uavs
        self.horizon_steps, self.dt_s = horizon_steps, dt_s
        self.val_rmse_by_step = None if val_rmse_by_step is None else np.asarray(val_rmse_by_step, float)
        self.info = info or {}
        self.params = n_params(model)
        self.epochs = int(self.info.get("epochs", 0))
        self.centroid = bool((self.info.get("features") or {}).get("centroid", False))

    def inputs(self, hist_p, hist_v):
        """Model inputs as tensors: GKAE (x (B,L,F), a (B,L,L)); recurrent (x (B,W,L·2d),)."""
        r, d = self.recipe, self.dims
        if r["kind"] == "gkae":
            f = self.norm.norm(node_features(hist_p, hist_v, d, r["feat_steps"], r["use_velocity"], self.centroid))
            return torch.from_numpy(f), torch.from_numpy(adjacency(hist_p, d, EDGE_RADIUS_M))
        W = self.window_steps
        hp, hv = hist_p[:, -W:], hist_v[:, -W:]
        if hp.shape[1] < W:
            pad = W - hp.shape[1]
            hp = np.concatenate([np.repeat(hp[:, :1], pad, 1), hp], 1)
            hv = np.concatenate([np.repeat(hv[:, :1], pad, 1), hv], 1)
        pos = hp[..., :d].copy()
        if self.centroid:  # relative to the latest horizontal centroid, as node_features
            pos[..., :2] -= hp[:, -1:, :, :2].mean(axis=2, keepdims=True)
        x = np.concatenate([pos, hv[..., :d]], -1)  # (B, W, L, 2d)
        x = (x - self.norm.feat_mean[: 2 * d]) / self.norm.feat_std[: 2 * d]
        return (torch.from_numpy(x.reshape(x.shape[0], W, -1).astype(np.float32)),)

    def model_outputs(self, inputs, horizon_steps: int, steps=None):
        """y (B, S, L, d) at `steps` (1-based tick indices; default 1..H)."""
        steps = np.arange(1, horizon_steps + 1) if steps is None else np.asarray(steps)
        if self.recipe["kind"] == "gkae":
            return self.model(*inputs, int(steps.max()), steps=torch.as_tensor(steps))
        return self.model(*inputs)[:, torch.as_tensor(steps - 1)]

    def assemble(self, hist_p, hist_v, y: np.ndarray, horizon_steps: int) -> np.ndarray:
        """Base forecast + s_k·y_k -> (B, L, H, 3)."""
        d = self.dims
        assert self.dt_s is not None  # a learned model is always built for one tick
        base = base_forecast(hist_p, hist_v, horizon_steps, self.dt_s, bool(self.recipe["use_velocity"]))[:, :, 1:]
        if d == 2:
            base[..., 2] = hist_p[:, -1, :, None, 2]  # altitude is fixed in 2D
        s = self.norm.res_std[1:horizon_steps + 1][None, None, :, None]
        base[..., :d] += s * np.swapaxes(y, 1, 2)
        return base

    def predict_batch(self, hist_p, hist_v, horizon_steps: int = 100) -> np.ndarray:
        hist_p, hist_v = check_hist(hist_p, hist_v)
        if hist_p.shape[2] != self.n_uavs:
            raise ValueError(f"{self.name} was trained for L={self.n_uavs} UAVs, got {hist_p.shape[2]}")
        if not 1 <= horizon_steps <= self.horizon_steps:
            raise ValueError(f"horizon_steps must be in 1..{self.horizon_steps} for {self.name}, got {horizon_steps}")
        with torch.no_grad():
            y = self.model_outputs(self.inputs(hist_p, hist_v), horizon_steps).numpy()
        return self.assemble(hist_p, hist_v, y, horizon_steps)

    def spread_batch(self, hist_p, hist_v, horizon_steps: int = 100) -> np.ndarray:
        B, L = np.shape(hist_p)[0], np.shape(hist_p)[2]
        if self.val_rmse_by_step is None:
            s = self.norm.res_std[1:horizon_steps + 1]
        else:
            s = self.val_rmse_by_step[:horizon_steps]
        return np.broadcast_to(np.asarray(s, float), (B, L, horizon_steps)).copy()
