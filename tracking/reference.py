"""One track's filter built from filterpy objects: the reference the vectorised bank
(tracking/filters.py) is checked against, and the tracker's `backend="filterpy"`.

Start-up: filterpy `KalmanFilter` with the constant-velocity model. After `init_reports`
reports: filterpy `IMMEstimator` over three `CTModeFilter`s on the horizontal state (a
`KalmanFilter` whose predict is the coordinated-turn EKF prediction of tracking/motion.py)
and a filterpy `KalmanFilter` for the vertical [z, vz]. The measurement is linear, so
filterpy's own `KalmanFilter.update` (Joseph form) is the EKF update.
"""
from __future__ import annotations

import numpy as np
from filterpy.kalman import IMMEstimator, KalmanFilter
from filterpy.kalman import update as kf_update

from tracking import motion as mo
from tracking import steering
from tracking.config import TrackerConfig
from tracking.filters import STEERED, mode_transition, n_modes


class CTModeFilter(KalmanFilter):
    """One IMM mode: turn-rate stage (mode 0 relaxes towards 0; modes 1/2 hold +/-omega_max;
    mode STEERED takes the swarm-steered turn rate of tracking/steering.py when `steer` is set,
    else relaxes like mode 0), then the exact coordinated-turn prediction. Set `dt_s` (and
    `steer`) before `predict()`."""

    def __init__(self, cfg: TrackerConfig, mode: int):
        super().__init__(dim_x=mo.NX, dim_z=2)
        self.cfg, self.mode, self.dt_s = cfg, mode, 0.0
        self.steer: tuple[float, float] | None = None    # (phi_des rad, var_des rad^2)
        self.H = np.zeros((2, mo.NX))
        self.H[[0, 1], [mo.X, mo.Y]] = 1.0
        self.R = cfg.sigma_m ** 2 * np.eye(2)

    def predict(self, u=None, B=None, F=None, Q=None):
        cfg, dt = self.cfg, np.asarray(self.dt_s, float)
        x, P = self.x[:, 0], self.P
        if self.mode == STEERED and self.steer is not None:
            xs, Ps = steering.steer_turn_rate(x[None].copy(), P[None].copy(), np.array([self.steer[0]]),
                                              np.array([self.steer[1]]), dt[None], cfg.omega_max_rad_s,
                                              cfg.sigma_steer_rad_s)
            x, P = xs[0], Ps[0]
        elif self.mode in (0, STEERED):
            x, P = mo.relax_turn_rate(x, P, dt, cfg.tau_omega_free_s, cfg.sigma_omega_free_rad_s)
        else:
            w = cfg.omega_max_rad_s if self.mode == 1 else -cfg.omega_max_rad_s
            x, P = mo.hold_turn_rate(x, P, w, cfg.sigma_omega_sat_rad_s)
        xn, self.F = mo.ct_transition(x, dt)
        self.Q = mo.ct_process_noise(cfg, dt)
        self.x = xn[:, None]
        self.P = self.F @ P @ self.F.T + self.Q            # P = F P Fᵀ + Q
        self.x_prior, self.P_prior = self.x.copy(), self.P.copy()


class FilterpyTrackFilter:
    """The per-track filter from filterpy objects. `update(z, dt_s)` takes one report (3,)."""

    def __init__(self, cfg: TrackerConfig, z):
        self.cfg = cfg
        self.n_updates = 1
        self.cv = KalmanFilter(dim_x=mo.NX_CV, dim_z=3)
        self.cv.x = np.zeros((mo.NX_CV, 1))
        self.cv.x[:3, 0] = np.asarray(z, float)
        self.cv.P = np.diag([cfg.sigma_m ** 2] * 3 + [cfg.init_speed_std_m_s ** 2] * 3)
        self.cv.H = np.hstack([np.eye(3), np.zeros((3, 3))])
        self.cv.R = cfg.sigma_m ** 2 * np.eye(3)
        self.imm: IMMEstimator | None = None
        self.vert: KalmanFilter | None = None

    def _start_imm(self):
        cfg = self.cfg
        x, P, xv, Pv = mo.cv_to_ct(self.cv.x[:, 0], self.cv.P, cfg.omega_max_rad_s ** 2)
        self.vert = KalmanFilter(dim_x=mo.NV, dim_z=1)
        self.vert.x, self.vert.P = xv[:, None], Pv
        self.vert.H = np.array([[1.0, 0.0]])
        self.vert.R = np.array([[cfg.sigma_m ** 2]])
        x = x[:, None]
        if cfg.speed_prior_m_s is not None:
            H = np.zeros((1, mo.NX))
            H[0, mo.S] = 1.0
            x, P = kf_update(x, P, np.array([[cfg.speed_prior_m_s]]),
                             np.array([[cfg.speed_prior_std_m_s ** 2]]), H)
        modes = []
        M = n_modes(cfg)
        for m in range(M):
            f = CTModeFilter(cfg, m)
            f.x, f.P = x.copy(), P.copy()
            modes.append(f)
        self.imm = IMMEstimator(modes, np.full(M, 1.0 / M), mode_transition(cfg, 0.1))

    def _set_dt(self, dt_s: float, steer) -> None:
        """dt and the steering input (None: not steered) of the next IMM prediction."""
        steer = steer if self.cfg.swarm_aware else None
        for f in self.imm.filters:
            f.dt_s, f.steer = dt_s, steer
        self.imm.M = mode_transition(self.cfg, dt_s)
        self.imm._compute_mixing_probabilities()          # mixing weights for this dt

    def update(self, z, dt_s: float, steer=None) -> None:
        """One report z (3,) dt_s after the last; steer: (phi_des, var_des) of the swarm-aware
        mode (tracking.steering.desired_heading) or None."""
        z = np.asarray(z, float).reshape(3, 1)            # filterpy wants (dim_z, 1)
        if self.imm is None and self.n_updates >= self.cfg.init_reports:
            self._start_imm()
        if self.imm is None:
            self.cv.predict(F=mo.cv_transition(dt_s), Q=mo.cv_process_noise(self.cfg.q_cv_m2_s3, dt_s))
            self.cv.update(z)
        else:
            self._set_dt(dt_s, steer)
            self.imm.predict()
            self.imm.update(z[:2])
            self._vert_predict(dt_s)
            self.vert.update(z[2:])
        self.n_updates += 1

    def _vert_predict(self, dt_s: float) -> None:
        self.vert.predict(F=mo.vert_transition(dt_s), Q=mo.vert_process_noise(self.cfg.q_vz_m2_s3, dt_s))

    @property
    def mode_prob(self) -> np.ndarray:
        M = n_modes(self.cfg)
        return np.full(M, 1.0 / M) if self.imm is None else np.asarray(self.imm.mu)

    def estimate(self):
        """Posterior [p, v] (6,) and its covariance (6, 6)."""
        if self.imm is None:
            return self.cv.x[:, 0].copy(), 0.5 * (self.cv.P + self.cv.P.T)
        return mo.ct_to_pv(self.imm.x[:, 0], self.imm.P, self.vert.x[:, 0], self.vert.P)

    def predict_only(self, dt_s: float, steer=None):
        """Predict this filter dt_s ahead (call on a copy) and return [p, v] (6,) and its
        covariance; the IMM's prior is weighted by the predicted mode probabilities cbar."""
        if self.imm is None:
            self.cv.predict(F=mo.cv_transition(dt_s), Q=mo.cv_process_noise(self.cfg.q_cv_m2_s3, dt_s))
            return self.cv.x[:, 0].copy(), 0.5 * (self.cv.P + self.cv.P.T)
        self._set_dt(dt_s, steer)
        self.imm.predict()
        w = self.imm.cbar
        x = sum(wj * f.x[:, 0] for wj, f in zip(w, self.imm.filters))
        P = sum(wj * (f.P + np.outer(f.x[:, 0] - x, f.x[:, 0] - x)) for wj, f in zip(w, self.imm.filters))
        self._vert_predict(dt_s)
        return mo.ct_to_pv(x, P, self.vert.x[:, 0], self.vert.P)
