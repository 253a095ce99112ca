"""The oracle (evaluation only): the true Couzin dynamics (link.swarm.step) re-simulated from the
latest tracked state. It knows the model and its parameters, so it is the floor a learned
predictor can approach; from the true state its error is exactly zero.
"""
from __future__ import annotations

import numpy as np

from link.swarm import SwarmConfig, SwarmState, rollout
from predict.base import BatchPredictor, check_hist


class OraclePredictor(BatchPredictor):
    name = "oracle"
    window_steps = 1

    def __init__(self, swarm_cfg: SwarmConfig) -> None:
        super().__init__()
        self.swarm_cfg = swarm_cfg
        self.dt_s = swarm_cfg.dt_s

    def predict_batch(self, hist_p, hist_v, horizon_steps: int = 100) -> np.ndarray:
        hist_p, hist_v = check_hist(hist_p, hist_v)
        if hist_p.shape[2] != self.swarm_cfg.n_uavs:
            cfg = self.swarm_cfg.with_(n_uavs=hist_p.shape[2])
        else:
            cfg = self.swarm_cfg
        state = SwarmState(hist_p[:, -1].copy(), hist_v[:, -1].copy(), 0.0)
        p, _ = rollout(cfg, state, horizon_steps, include_start=False)  # (B, H, L, 3)
        return np.swapaxes(p, 1, 2)
