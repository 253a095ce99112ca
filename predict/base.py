"""Shared plumbing for predictors: a batched core `predict_batch` plus the live `forecast` verb.

Every predictor works on tracked-state windows `hist_p, hist_v` of shape (B, W, L, 3) (ENU m,
m/s, latest last) and returns positions (B, L, H, 3) at t + k·dt, k = 1..H. `forecast(tracks)`
keeps the last W TrackSets itself (padding by repeating the oldest one until W have been seen)
and forgets them on `reset()` or when the set of tracked sysids changes.

The CU loop talks to predictors through `Predictor` (below): `window` takes one tick's tracks
into the history and returns that tick's `Window` (None when no UAV is tracked); `forecast_windows`
forecasts many windows of one L with one model call (a replay batches ticks that way). A predictor
with only the one-tick `forecast` verb is wrapped by `OneTick`.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from predict.types import Forecast
from predict.types import Predictor as OneTickPredictor


def check_hist(hist_p, hist_v) -> tuple[np.ndarray, np.ndarray]:
    hist_p, hist_v = np.asarray(hist_p, float), np.asarray(hist_v, float)
    if hist_p.ndim != 4 or hist_p.shape[-1] != 3 or hist_p.shape != hist_v.shape:
        raise ValueError(f"hist_p and hist_v must both be (B, W, L, 3), got {hist_p.shape} and {hist_v.shape}")
    return hist_p, hist_v


@dataclass(frozen=True, eq=False)
class Window:
    """One tick's predictor input: the tracked UAVs (sysids, in order) and their last W states.

    hist_p, hist_v: (W, L, 3) ENU m and m/s, latest last. tracks: the TrackSet of this tick (what
    a one-tick predictor, see `OneTick`, forecasts from)."""

    t_ns: int
    uavs: tuple[int, ...]
    hist_p: np.ndarray
    hist_v: np.ndarray
    tracks: Any = None


def empty_forecast(t_ns: int, name: str, dt_s: float, horizon_steps: int) -> Forecast:
    """The forecast of a tick with no UAV tracked (no model call)."""
    return Forecast(int(t_ns), name, float(dt_s), (), np.zeros((0, horizon_steps, 3)))


@runtime_checkable
class Predictor(OneTickPredictor, Protocol):
    """The loop's predictor: `predict.types.Predictor` (forecast, reset) plus the two halves of
    `forecast`, so that a replay can call the model once for many ticks."""

    def window(self, tracks, horizon_steps: int = 100, dt_s: float = 0.1) -> Window | None: ...

    def forecast_windows(self, windows, horizon_steps: int = 100, dt_s: float = 0.1) -> list[Forecast]: ...


class BatchPredictor:
    """Base class: subclasses implement `predict_batch(hist_p, hist_v, horizon_steps)`."""

    name = "base"
    window_steps = 8  # how many past ticks predict_batch wants (it accepts any W >= 1)
    dt_s: float | None = 0.1  # the tick the predictor was built for; None = any

    def __init__(self) -> None:
        self._hist: deque = deque(maxlen=self.window_steps)
        self._uavs: tuple[int, ...] | None = None

    def reset(self) -> None:
        self._hist.clear()
        self._uavs = None

    def predict_batch(self, hist_p, hist_v, horizon_steps: int = 100) -> np.ndarray:
        raise NotImplementedError

    def window(self, tracks, horizon_steps: int = 100, dt_s: float = 0.1) -> Window | None:
        """Take `tracks` (a TrackSet) into the history; return this tick's Window, or None when
        no UAV is tracked. `forecast` is `window` then `forecast_windows`; a replay calls `window`
        tick by tick and `forecast_windows` once for many ticks (one model call for all of them)."""
        if horizon_steps < 1:
            raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps}")
        if self.dt_s is not None and abs(dt_s - self.dt_s) > 1e-9:
            raise ValueError(f"{self.name} was built for dt_s={self.dt_s}, got dt_s={dt_s}")
        uavs = tuple(tracks.uavs)
        if uavs != self._uavs:
            self._hist.clear()
            self._uavs = uavs
        if not uavs:
            return None
        self._hist.append((tracks.positions(), tracks.velocities()))
        items = list(self._hist)
        items = [items[0]] * (self.window_steps - len(items)) + items
        return Window(int(tracks.t_ns), uavs, np.stack([a for a, _ in items]), np.stack([b for _, b in items]),
                      tracks)

    def forecast_windows(self, windows, horizon_steps: int = 100, dt_s: float = 0.1) -> list[Forecast]:
        """Forecasts for windows made by `window`: one batched model call per L among them (a
        predictor for any L may be handed ticks from both sides of a change of L)."""
        by_l: dict[int, list[int]] = {}
        for i, w in enumerate(windows):
            by_l.setdefault(len(w.uavs), []).append(i)
        out: list[Forecast | None] = [None] * len(windows)
        for idx in by_l.values():
            hp = np.stack([windows[i].hist_p for i in idx])  # (B, W, L, 3)
            hv = np.stack([windows[i].hist_v for i in idx])
            p = self.predict_batch(hp, hv, horizon_steps)
            spread = self.spread_batch(hp, hv, horizon_steps) if hasattr(self, "spread_batch") else None
            for b, i in enumerate(idx):
                w = windows[i]
                out[i] = Forecast(w.t_ns, self.name, float(dt_s), w.uavs, p[b], None if spread is None else spread[b])
        return [f for f in out if f is not None]

    def forecast(self, tracks, horizon_steps: int = 100, dt_s: float = 0.1) -> Forecast:
        """tracks: a TrackSet. Returns a Forecast with p_enu_m (L, H, 3) in sysid order."""
        w = self.window(tracks, horizon_steps, dt_s)
        if w is None:
            return empty_forecast(tracks.t_ns, self.name, dt_s, horizon_steps)
        return self.forecast_windows([w], horizon_steps, dt_s)[0]


class OneTick:
    """A predictor with only `forecast` (and `reset`) seen as a `Predictor`: `window` keeps the
    tracks, `forecast_windows` calls `forecast` on each, in order."""

    def __init__(self, inner: OneTickPredictor):
        self.inner = inner
        self.name = inner.name

    def reset(self) -> None:
        self.inner.reset()

    def window(self, tracks, horizon_steps: int = 100, dt_s: float = 0.1) -> Window | None:
        if not tracks.uavs:
            return None
        z = np.zeros((0, len(tracks.uavs), 3))
        return Window(int(tracks.t_ns), tuple(tracks.uavs), z, z, tracks)

    def forecast_windows(self, windows, horizon_steps: int = 100, dt_s: float = 0.1) -> list[Forecast]:
        return [self.inner.forecast(w.tracks, horizon_steps=horizon_steps, dt_s=dt_s) for w in windows]

    def forecast(self, tracks, horizon_steps: int = 100, dt_s: float = 0.1) -> Forecast:
        return self.inner.forecast(tracks, horizon_steps=horizon_steps, dt_s=dt_s)


def as_predictor(pred) -> Predictor:
    """`pred` itself when it has the batched verbs, else wrapped in `OneTick`."""
    return pred if isinstance(pred, Predictor) else OneTick(pred)
