"""One track's filter built from filterpy objects: the reference the vectorised bank
(tracking/filters.py) is checked against, and the tracker's `backend="filterpy"`.

Start-up: filterpy `KalmanFilter` with the constant-velocity model. After `init_reports`
reports: filterpy `IMMEstimator` over the `CTModeFilter`s of tracking.filters.mode_params on
the horizontal state (a `KalmanFilter` whose predict is the coordinated-turn EKF prediction of
tracking/motion.py) and an `IMMEstimator` of `VertModeFilter`s (a `KalmanFilter`) for the
vertical [z, vz]. The position measurement is linear, so filterpy's own `KalmanFilter.update`
(Joseph form) is the EKF update; a reported velocity is linearised at the prior.
"""
from __future__ import annotations

import copy

import numpy as np
from filterpy.kalman import IMMEstimator, KalmanFilter
from filterpy.kalman import update as kf_update

from tracking import motion as mo
from tracking import steering
from tracking.config import TrackerConfig
from tracking.filters import mode_params, mode_transition, n_modes, n_vert_modes, vert_mode_transition


def _velocity_linearised(x, zv):
    """[z_x, z_y, v_x, v_y] -> (z_eff, H): filterpy's linear update with z_eff = z - h(x) + H x
    and H = dh/dx is the EKF update of h = [x, y, s cos phi, s sin phi] at x."""
    s, phi = x[mo.S], x[mo.PHI]
    cp, sp = np.cos(phi), np.sin(phi)
    H = np.zeros((4, mo.NX))
    H[0, mo.X] = H[1, mo.Y] = 1.0
    H[2, mo.S], H[2, mo.PHI] = cp, -s * sp
    H[3, mo.S], H[3, mo.PHI] = sp, s * cp
    h = np.array([x[mo.X], x[mo.Y], s * cp, s * sp])
    return (np.asarray(zv, float) - h + H @ x)[:, None], H


class CTModeFilter(KalmanFilter):
    """One IMM mode (tracking.filters.mode_params): its turn-rate stage ('relax': Gauss-Markov
    towards 0; 'hold': held at +/-omega_max; 'steer': the swarm-steered turn rate of
    tracking/steering.py when `steer` is set, else relaxing), then the exact coordinated-turn
    prediction with the mode's own process noise. Set `dt_s` (and `steer`) before `predict()`;
    `update(z)` takes [x, y] or [x, y, vx, vy] (an EKF update, linearised at the prior)."""

    def __init__(self, cfg: TrackerConfig, mode: int):
        super().__init__(dim_x=mo.NX, dim_z=2)
        self.cfg, self.mode, self.dt_s = cfg, mode, 0.0
        self.par = mode_params(cfg, mode)
        self.steer: tuple[float, float] | None = None    # (phi_des rad, var_des rad^2)
        self.H = np.zeros((2, mo.NX))
        self.H[[0, 1], [mo.X, mo.Y]] = 1.0
        self.R = cfg.sigma_m ** 2 * np.eye(2)

    def predict(self, u=None, B=None, F=None, Q=None):
        cfg, par, dt = self.cfg, self.par, np.asarray(self.dt_s, float)
        x, P = self.x[:, 0], self.P
        if par["kind"] == "steer" and self.steer is not None:
            xs, Ps = steering.steer_turn_rate(x[None].copy(), P[None].copy(), np.array([self.steer[0]]),
                                              np.array([self.steer[1]]), dt[None], cfg.omega_max_rad_s,
                                              cfg.sigma_steer_rad_s)
            x, P = xs[0], Ps[0]
        elif par["kind"] == "hold":
            x, P = mo.hold_turn_rate(x, P, par["hold"], par["sigma_omega"])
        else:
            x, P = mo.relax_turn_rate(x, P, dt, par["tau_omega"], par["sigma_omega"])
        xn, self.F = mo.ct_transition(x, dt)
        q_speed = cfg.q_speed_m2_s3 if par["kind"] == "steer" and self.steer is None else par["q_speed"]
        self.Q = np.diag([cfg.q_pos_m2_s, cfg.q_pos_m2_s, q_speed, par["q_heading"], 0.0]) * float(dt)
        self.x = xn[:, None]
        self.P = self.F @ P @ self.F.T + self.Q            # P = F P Fᵀ + Q
        self.x_prior, self.P_prior = self.x.copy(), self.P.copy()

    def update(self, z, R=None, H=None):
        z = np.asarray(z, float).reshape(-1)
        if len(z) == 4:
            z_eff, Hj = _velocity_linearised(self.x[:, 0], z)
            self.dim_z = 4
            super().update(z_eff, R=np.diag([self.cfg.sigma_m ** 2] * 2 + [self.cfg.sigma_v_m_s ** 2] * 2), H=Hj)
        else:
            self.dim_z = 2
            super().update(z[:, None], R=self.R, H=self.H)


class VertModeFilter(KalmanFilter):
    """One vertical mode: constant velocity [z, vz] with white-noise acceleration q; `update(z)`
    takes [z] or [z, vz]."""

    def __init__(self, cfg: TrackerConfig, q: float):
        super().__init__(dim_x=mo.NV, dim_z=1)
        self.cfg, self.q, self.dt_s = cfg, q, 0.0

    def predict(self, u=None, B=None, F=None, Q=None):
        super().predict(F=mo.vert_transition(self.dt_s), Q=mo.vert_process_noise(self.q, self.dt_s))

    def update(self, z, R=None, H=None):
        z = np.asarray(z, float).reshape(-1)
        self.dim_z = len(z)
        if len(z) == 2:
            super().update(z[:, None], R=np.diag([self.cfg.sigma_m ** 2, self.cfg.sigma_v_m_s ** 2]), H=np.eye(2))
        else:
            super().update(z[:, None], R=np.array([[self.cfg.sigma_m ** 2]]), H=np.array([[1.0, 0.0]]))


def _mixed(w, fs):
    x = sum(wj * f.x[:, 0] for wj, f in zip(w, fs))
    P = sum(wj * (f.P + np.outer(f.x[:, 0] - x, f.x[:, 0] - x)) for wj, f in zip(w, fs))
    return x, P


class FilterpyTrackFilter:
    """The per-track filter from filterpy objects. `update(z, dt_s, steer, v)` takes one report
    (3,) and, optionally, its velocity (3,) (used when finite and cfg.use_reported_velocity)."""

    def __init__(self, cfg: TrackerConfig, z, v=None):
        self.cfg = cfg
        self.n_updates = 1
        self.cv = KalmanFilter(dim_x=mo.NX_CV, dim_z=3)
        self.cv.x = np.zeros((mo.NX_CV, 1))
        self.cv.x[:3, 0] = np.asarray(z, float)
        self.cv.P = np.diag([cfg.sigma_m ** 2] * 3 + [cfg.init_speed_std_m_s ** 2] * 3)
        self.cv.H = np.hstack([np.eye(3), np.zeros((3, 3))])
        self.cv.R = cfg.sigma_m ** 2 * np.eye(3)
        if self._v(v) is not None:
            self.cv.x[3:, 0] = np.asarray(v, float)
            self.cv.P[3:, 3:] = cfg.sigma_v_m_s ** 2 * np.eye(3)
        self.imm: IMMEstimator | None = None
        self.vert: IMMEstimator | None = None

    def _v(self, v):
        if v is None or not self.cfg.use_reported_velocity:
            return None
        v = np.asarray(v, float).reshape(3)
        return v if np.all(np.isfinite(v)) else None

    def _start_imm(self):
        cfg = self.cfg
        x, P, xv, Pv = mo.cv_to_ct(self.cv.x[:, 0], self.cv.P, cfg.omega_max_rad_s ** 2)
        V = n_vert_modes(cfg)
        qs = [cfg.q_vz_m2_s3] + ([cfg.q_vz_maneuver_m2_s3] if V > 1 else [])
        vf = []
        for q in qs:
            f = VertModeFilter(cfg, float(q))
            f.x, f.P = xv[:, None].copy(), Pv.copy()
            vf.append(f)
        self.vert = IMMEstimator(vf, np.full(V, 1.0 / V), vert_mode_transition(cfg, 0.1)) if V > 1 else None
        self._vf = vf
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
        imm = self.imm
        if imm is None:
            raise RuntimeError("the IMM has not started")
        for f in imm.filters:
            f.dt_s, f.steer = dt_s, steer
        imm.M = mode_transition(self.cfg, dt_s)
        imm._compute_mixing_probabilities()               # mixing weights for this dt
        for f in self._vf:
            f.dt_s = dt_s
        if self.vert is not None:
            self.vert.M = vert_mode_transition(self.cfg, dt_s)
            self.vert._compute_mixing_probabilities()

    def update(self, z, dt_s: float, steer=None, v=None) -> None:
        """One report z (3,) dt_s after the last; steer: (phi_des, var_des) of the swarm-aware
        mode (tracking.steering.desired_heading) or None; v: the reported velocity (3,) or None."""
        z = np.asarray(z, float).reshape(3)
        v = self._v(v)
        if self.imm is None and self.n_updates >= self.cfg.init_reports:
            self._start_imm()
        if self.imm is None:
            self.cv.predict(F=mo.cv_transition(dt_s), Q=mo.cv_process_noise(self.cfg.q_cv_m2_s3, dt_s))
            if v is None:
                self.cv.update(z[:, None])
            else:
                self.cv.dim_z = 6
                R6 = np.diag([self.cfg.sigma_m ** 2] * 3 + [self.cfg.sigma_v_m_s ** 2] * 3)
                self.cv.update(np.concatenate([z, v])[:, None], R=R6, H=np.eye(6))
                self.cv.dim_z = 3
        else:
            self._set_dt(dt_s, steer)
            self.imm.predict()
            self.imm.update(z[:2] if v is None else np.concatenate([z[:2], v[:2]]))
            zv = z[2:] if v is None else np.array([z[2], v[2]])
            self._vert_predict()
            if self.vert is not None:
                self.vert.update(zv)
            else:
                self._vf[0].update(zv)
        self.n_updates += 1

    def _vert_predict(self) -> None:
        if self.vert is not None:
            self.vert.predict()
        else:
            self._vf[0].predict()

    def _vert_state(self, prior: bool = False):
        if self.vert is None:
            return self._vf[0].x[:, 0], self._vf[0].P
        if prior:
            return _mixed(self.vert.cbar, self._vf)
        return self.vert.x[:, 0], self.vert.P

    @property
    def mode_prob(self) -> np.ndarray:
        M = n_modes(self.cfg)
        return np.full(M, 1.0 / M) if self.imm is None else np.asarray(self.imm.mu)

    def estimate(self):
        """Posterior [p, v] (6,) and its covariance (6, 6)."""
        if self.imm is None:
            return self.cv.x[:, 0].copy(), 0.5 * (self.cv.P + self.cv.P.T)
        xv, Pv = self._vert_state()
        return mo.ct_to_pv(self.imm.x[:, 0], self.imm.P, xv, Pv)

    def predict_only(self, dt_s: float, steer=None):
        """Predict this filter dt_s ahead (call on a copy) and return [p, v] (6,) and its
        covariance; the IMM's prior is weighted by the predicted mode probabilities cbar."""
        if self.imm is None:
            self.cv.predict(F=mo.cv_transition(dt_s), Q=mo.cv_process_noise(self.cfg.q_cv_m2_s3, dt_s))
            return self.cv.x[:, 0].copy(), 0.5 * (self.cv.P + self.cv.P.T)
        self._set_dt(dt_s, steer)
        self.imm.predict()
        x, P = _mixed(self.imm.cbar, self.imm.filters)
        self._vert_predict()
        xv, Pv = self._vert_state(prior=True)
        return mo.ct_to_pv(x, P, xv, Pv)

    def gate_d2(self, z, dt_s: float, steer=None) -> float:
        """Squared Mahalanobis distance of report z (3,) to the prediction dt_s ahead (the
        filter unchanged): horizontal and vertical parts, as tracking.filters.step gates."""
        cfg = self.cfg
        g = copy.deepcopy(self)
        if g.imm is None and g.n_updates >= cfg.init_reports:
            g._start_imm()
        if g.imm is None:
            g.cv.predict(F=mo.cv_transition(dt_s), Q=mo.cv_process_noise(cfg.q_cv_m2_s3, dt_s))
            y = np.asarray(z, float) - g.cv.x[:3, 0]
            return float(y @ np.linalg.solve(g.cv.P[:3, :3] + cfg.sigma_m ** 2 * np.eye(3), y))
        pv, C = g.predict_only(dt_s, steer)
        y = np.asarray(z, float) - pv[:3]
        Sh = C[:2, :2] + cfg.sigma_m ** 2 * np.eye(2)
        return float(y[:2] @ np.linalg.solve(Sh, y[:2]) + y[2] ** 2 / (C[2, 2] + cfg.sigma_m ** 2))
