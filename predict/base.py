"""Shared plumbing for predictors: a batched core `predict_batch` plus the live `forecast` verb.

Every predictor works on tracked-state windows `hist_p, hist_v` of shape (B, W, L, 3) (ENU m,
m/s, latest last) and returns positions (B, L, H, 3) at t + k·dt, k = 1..H. `forecast(tracks)`
keeps the last W TrackSets itself (padding by repeating the oldest one until W have been seen)
and forgets them on `reset()` or when the set of tracked sysids changes.
"""
from __future__ import annotations

from collections import deque

import numpy as np

from predict.types import Forecast


def check_hist(hist_p, hist_v) -> tuple[np.ndarray, np.ndarray]:
    hist_p, hist_v = np.asarray(hist_p, float), np.asarray(hist_v, float)
    if hist_p.ndim != 4 or hist_p.shape[-1] != 3 or hist_p.shape != hist_v.shape:
        raise ValueError(f"hist_p and hist_v must both be (B, W, L, 3), got {hist_p.shape} and {hist_v.shape}")
    return hist_p, hist_v


class BatchPredictor:
    """Base class: subclasses implement `predict_batch(hist_p, hist_v, horizon_steps)`."""

    name = "base"
    window_steps = 8  # how many past ticks predict_batch wants (it accepts any W >= 1)
    dt_s = 0.1  # the tick the predictor was built for; None = any

    def __init__(self) -> None:
        self._hist: deque = deque(maxlen=self.window_steps)
        self._uavs: tuple[int, ...] | None = None

    def reset(self) -> None:
        self._hist.clear()
        self._uavs = None

    def predict_batch(self, hist_p, hist_v, horizon_steps: int = 100) -> np.ndarray:
        raise NotImplementedError

    def _forecast_p(self, hp, hv, horizon_steps: int) -> tuple[np.ndarray, str]:
        return self.predict_batch(hp, hv, horizon_steps)[0], self.name

    def forecast(self, tracks, horizon_steps: int = 100, dt_s: float = 0.1) -> Forecast:
        """tracks: a TrackSet. Returns a Forecast with p_enu_m (L, H, 3) in sysid order."""
        if horizon_steps < 1:
            raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps}")
        if self.dt_s is not None and abs(dt_s - self.dt_s) > 1e-9:
            raise ValueError(f"{self.name} was built for dt_s={self.dt_s}, got dt_s={dt_s}")
        uavs = tuple(tracks.uavs)
        if uavs != self._uavs:
            self._hist.clear()
            self._uavs = uavs
        L = len(uavs)
        if L == 0:
            return Forecast(int(tracks.t_ns), self.name, float(dt_s), (), np.zeros((0, horizon_steps, 3)))
        self._hist.append((tracks.positions(), tracks.velocities()))
        items = list(self._hist)
        items = [items[0]] * (self.window_steps - len(items)) + items
        hp = np.stack([a for a, _ in items])[None]  # (1, W, L, 3)
        hv = np.stack([b for _, b in items])[None]
        p, name = self._forecast_p(hp, hv, horizon_steps)
        spread = None
        if hasattr(self, "spread_batch"):
            spread = self.spread_batch(hp, hv, horizon_steps)[0]
        return Forecast(int(tracks.t_ns), name, float(dt_s), uavs, p, spread)
