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

    def _forecast_p_batch(self, hp, hv, horizon_steps: int) -> tuple[np.ndarray, str]:
        """(B, W, L, 3) windows -> (positions (B, L, H, 3), the name that served them)."""
        return self.predict_batch(hp, hv, horizon_steps), self.name

    def window(self, tracks, horizon_steps: int = 100, dt_s: float = 0.1):
        """Take `tracks` (a TrackSet) into the history; return this tick's window
        (t_ns, uavs, hist_p (W, L, 3), hist_v (W, L, 3)), or an empty Forecast when L = 0.
        `forecast` is `window` then `forecast_windows`; a replay calls `window` tick by tick
        and `forecast_windows` once for many ticks (one model call for all of them)."""
        if horizon_steps < 1:
            raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps}")
        if self.dt_s is not None and abs(dt_s - self.dt_s) > 1e-9:
            raise ValueError(f"{self.name} was built for dt_s={self.dt_s}, got dt_s={dt_s}")
        uavs = tuple(tracks.uavs)
        if uavs != self._uavs:
            self._hist.clear()
            self._uavs = uavs
        if not uavs:
            return Forecast(int(tracks.t_ns), self.name, float(dt_s), (), np.zeros((0, horizon_steps, 3)))
        self._hist.append((tracks.positions(), tracks.velocities()))
        items = list(self._hist)
        items = [items[0]] * (self.window_steps - len(items)) + items
        return int(tracks.t_ns), uavs, np.stack([a for a, _ in items]), np.stack([b for _, b in items])

    def forecast_windows(self, windows, horizon_steps: int = 100, dt_s: float = 0.1) -> list[Forecast]:
        """Forecasts for windows made by `window` that share one L: one batched model call."""
        if not windows:
            return []
        hp = np.stack([w[2] for w in windows])  # (B, W, L, 3)
        hv = np.stack([w[3] for w in windows])
        p, name = self._forecast_p_batch(hp, hv, horizon_steps)
        spread = self.spread_batch(hp, hv, horizon_steps) if hasattr(self, "spread_batch") else None
        return [Forecast(t, name, float(dt_s), uavs, p[i], None if spread is None else spread[i])
                for i, (t, uavs, _, _) in enumerate(windows)]

    def forecast(self, tracks, horizon_steps: int = 100, dt_s: float = 0.1) -> Forecast:
        """tracks: a TrackSet. Returns a Forecast with p_enu_m (L, H, 3) in sysid order."""
        w = self.window(tracks, horizon_steps, dt_s)
        if isinstance(w, Forecast):
            return w
        return self.forecast_windows([w], horizon_steps, dt_s)[0]
