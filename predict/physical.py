"""Physical baselines from the tracked state: constant velocity and constant turn rate.

Constant velocity: p(t + k·dt) = p + k·dt·v from the latest tracked state.
Constant turn rate: the horizontal velocity turns at ω, the mean heading rate over the window
(heading of the latest tracked velocity minus that of the oldest, wrapped, over the elapsed
time); the vertical velocity is held. With a window of one tick, ω = 0 (constant velocity).
"""
from __future__ import annotations

import numpy as np

from predict.base import BatchPredictor, check_hist


class ConstantVelocityPredictor(BatchPredictor):
    name = "cv"
    window_steps = 1
    dt_s = None

    def __init__(self, dt_s: float = 0.1) -> None:
        super().__init__()
        self.step_s = dt_s

    def predict_batch(self, hist_p, hist_v, horizon_steps: int = 100) -> np.ndarray:
        hist_p, hist_v = check_hist(hist_p, hist_v)
        k = np.arange(1, horizon_steps + 1)[None, None, :, None] * self.step_s
        return hist_p[:, -1, :, None, :] + k * hist_v[:, -1, :, None, :]  # (B, L, H, 3)


class ConstantTurnPredictor(BatchPredictor):
    name = "ct"
    window_steps = 8
    dt_s = None

    def __init__(self, dt_s: float = 0.1, max_turn_rad_s: float = np.pi) -> None:
        super().__init__()
        self.step_s = dt_s
        self.max_turn_rad_s = max_turn_rad_s

    def turn_rate(self, hist_v) -> np.ndarray:
        """(B, W, L, 3) -> (B, L) heading rate in rad/s."""
        W = hist_v.shape[1]
        if W < 2:
            return np.zeros(hist_v.shape[::2][:1] + hist_v.shape[2:3])
        h0 = np.arctan2(hist_v[:, 0, :, 1], hist_v[:, 0, :, 0])
        h1 = np.arctan2(hist_v[:, -1, :, 1], hist_v[:, -1, :, 0])
        d = np.pi - np.mod(np.pi - (h1 - h0), 2 * np.pi)
        return np.clip(d / ((W - 1) * self.step_s), -self.max_turn_rad_s, self.max_turn_rad_s)

    def predict_batch(self, hist_p, hist_v, horizon_steps: int = 100) -> np.ndarray:
        hist_p, hist_v = check_hist(hist_p, hist_v)
        w = self.turn_rate(hist_v)[..., None]  # (B, L, 1)
        p0, v0 = hist_p[:, -1], hist_v[:, -1]  # (B, L, 3)
        t = np.arange(1, horizon_steps + 1)[None, None, :] * self.step_s  # (1, 1, H)
        small = np.abs(w) < 1e-9
        ws = np.where(small, 1.0, w)
        # displacement of a velocity rotating at ω: ∫ R(ωs) v ds
        s_ = np.where(small, t, np.sin(ws * t) / ws)
        c_ = np.where(small, 0.0, (1 - np.cos(ws * t)) / ws)
        vx, vy = v0[..., 0:1], v0[..., 1:2]
        out = np.empty(p0.shape[:2] + (horizon_steps, 3))
        out[..., 0] = p0[..., 0:1] + vx * s_ - vy * c_
        out[..., 1] = p0[..., 1:2] + vy * s_ + vx * c_
        out[..., 2] = p0[..., 2:3] + v0[..., 2:3] * t
        return out
