"""The track filter, vectorised in numpy over many independent filters.

Each filter starts as a constant-velocity (CV) Kalman filter and, after `init_reports`
reports, becomes a 3-mode IMM of coordinated-turn EKFs (tracking/motion.py):
  mode 0: free turn (turn rate Gauss-Markov towards 0), mode 1: held at +omega_max, mode 2: at
  -omega_max, and with TrackerConfig.swarm_aware a fourth, mode 3 (STEERED): the swarm-steered
  turn, the Couzin rule on the other tracks' estimates (tracking/steering.py). The free mode
  stays, so vehicles that do not fly the rule are tracked as well as by the 3-mode IMM.
The IMM runs on the horizontal state; altitude is one vertical CV filter per track (exact:
the parts never correlate, and the vertical factor of each mode's likelihood is the same in
every mode, so it cancels from the mode probabilities). The measurement is the ENU position
(linear, so the EKF update is the Kalman update). The algebra follows filterpy's
IMMEstimator / KalmanFilter step for step; the tests check it against them
(tracking/reference.py).

Pure functions over n filters at once: states (n, ...) / (n, M, ...) for the IMM's M modes,
reports z (n, 3) ENU m, time steps dt (n,) s. tracking/bank.py keeps them per track.
"""
from __future__ import annotations

import numpy as np

from tracking import motion as mo
from tracking import steering
from tracking.config import TrackerConfig

N_MODES = 3                                   # the single-target modes: free, +turn, -turn
STEERED = 3                                   # the swarm-aware mode's index
_HIDX = np.array([mo.X, mo.Y])                # measured horizontal CT entries
_HSL = slice(mo.X, mo.Y + 1)                  # ... as a slice
_LOG2PI = np.log(2.0 * np.pi)


def n_modes(cfg: TrackerConfig) -> int:
    """IMM modes: 3 (free, +turn, -turn), and the steered turn (STEERED) when swarm-aware."""
    return N_MODES + 1 if cfg.swarm_aware else N_MODES


class _Consts:
    """Per-config constants (a TrackerConfig is frozen): built once, read-only."""

    def __init__(self, cfg: TrackerConfig):
        M = n_modes(cfg)
        to_st = cfg.p_to_steer if M > N_MODES else 0.0
        taus = [cfg.tau_free_s, cfg.tau_sat_s] + ([cfg.tau_steer_s] if M > N_MODES else [])
        K = len(taus)
        # T = ([stay, 1 - stay] @ C) * C2 / C3: each entry of T one of them times a constant,
        # then times or over a second one, in the order of the formulas (the same roundings)
        C = np.zeros((2 * K, M, M))
        C2, C3 = np.ones((M, M)), np.ones((M, M))
        C[0, 0, 0] = 1.0
        C[K, 0, 1] = C[K, 0, 2] = 0.5
        C2[0, 1] = C2[0, 2] = 1.0 - to_st
        for i, o in ((1, 2), (2, 1)):
            C[1, i, i] = 1.0
            C[K + 1, i, 0] = 1.0 - cfg.p_flip
            C[K + 1, i, o] = cfg.p_flip
            C2[i, 0] = C2[i, o] = 1.0 - to_st
        if M > N_MODES:
            C[K, 0, STEERED] = to_st
            C[K + 1, 1, STEERED] = C[K + 1, 2, STEERED] = to_st
            C[2, STEERED, STEERED] = 1.0
            C[K + 2, STEERED, :N_MODES] = 1.0
            C3[STEERED, :N_MODES] = float(N_MODES)
        self.M, self.taus, self.trans = M, np.array(taus), C.reshape(2 * K, M * M)
        self.trans2, self.trans3 = C2, C3
        self.q_rate = np.zeros((mo.NX, mo.NX))    # motion.ct_process_noise per s
        self.q_rate[mo.X, mo.X] = self.q_rate[mo.Y, mo.Y] = cfg.q_pos_m2_s
        self.q_rate[mo.S, mo.S] = cfg.q_speed_m2_s3
        self.q_rate[mo.PHI, mo.PHI] = cfg.q_heading_rad2_s
        self.R2 = cfg.sigma_m ** 2 * np.eye(2)
        self.R1 = np.array([[cfg.sigma_m ** 2]])
        for a in (self.taus, self.trans, self.trans2, self.trans3, self.q_rate, self.R2, self.R1):
            a.flags.writeable = False


_CONSTS: dict = {}


def _consts(cfg: TrackerConfig) -> _Consts:
    c = _CONSTS.get(id(cfg))
    if c is None or c[0] is not cfg:
        if len(_CONSTS) > 64:
            _CONSTS.clear()
        c = _CONSTS[id(cfg)] = (cfg, _Consts(cfg))
    return c[1]


class _DtTerms:
    """The arrays of a prediction that depend on (cfg, dt) alone. kind "imm": T
    (mode_transition), the free turn rate's a = exp(-dt/tau) and the variance it adds, the CT
    noise Q (n, 1, 5, 5); kind "vert": the vertical Fv and Qv. Read-only (shared through the
    cache)."""

    def __init__(self, cfg: TrackerConfig, c: _Consts, dt, kind: str):
        if kind == "imm":
            self.T = mode_transition(cfg, dt)
            self.a = np.exp(-dt / cfg.tau_omega_free_s)
            self.relax_var = cfg.sigma_omega_free_rad_s ** 2 * (1.0 - self.a * self.a)
            self.Q = dt[:, None, None, None] * c.q_rate
        else:
            self.Fv = mo.vert_transition(dt, dt.shape)
            self.Qv = mo.vert_process_noise(cfg.q_vz_m2_s3, dt, dt.shape)
        for v in vars(self).values():
            v.flags.writeable = False


_DT_TERMS: dict = {}
_DT_CACHE_N = 64                   # cache the terms of time-step vectors up to this length ...
_DT_CACHE_SIZE = 128               # ... and this many of them


def _dt_terms(cfg: TrackerConfig, dt, kind: str) -> _DtTerms:
    """_DtTerms of (cfg, dt (n,)), from a small cache for short dt vectors (a live tracker sees
    the same few time steps again and again)."""
    c = _consts(cfg)
    if dt.size > _DT_CACHE_N:
        return _DtTerms(cfg, c, dt, kind)
    key = (id(cfg), kind, dt.dtype.str, dt.size, dt.tobytes())
    e = _DT_TERMS.get(key)
    if e is None or e[0] is not cfg:
        if len(_DT_TERMS) >= _DT_CACHE_SIZE:
            _DT_TERMS.clear()
        e = _DT_TERMS[key] = (cfg, _DtTerms(cfg, c, dt, kind))
    return e[1]


def mode_transition(cfg: TrackerConfig, dt_s) -> np.ndarray:
    """T[..., i, j] = P(mode j after dt | mode i now), from mean sojourn times (tau_free_s,
    tau_sat_s, tau_steer_s). A saturated turn left goes to the opposite one with share p_flip,
    else to the free turn. Swarm-aware (4 modes): any other mode left goes to the steered turn
    with share p_to_steer (the rest as before, the free mode's to the saturated turns), and the
    steered turn left goes to the other three alike."""
    c = _consts(cfg)
    dt = np.asarray(dt_s, float)
    stay = np.exp(-dt[..., None] / c.taus)                        # (..., K)
    v = np.concatenate((stay, 1.0 - stay), axis=-1)               # (..., 2K)
    T = (v @ c.trans).reshape(dt.shape + (c.M, c.M))
    T *= c.trans2
    T /= c.trans3
    return T


def _sym(P):
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def _inv_det(S):
    """Inverse and determinant of symmetric positive-definite (..., m, m), m <= 3 closed form."""
    m = S.shape[-1]
    if m == 1:
        return 1.0 / S, S[..., 0, 0]
    if m == 2:
        a, b, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]
        det = a * d - b * b
        inv = np.empty(S.shape)
        inv[..., 0, 0], inv[..., 1, 1] = d, a
        inv[..., 0, 1] = inv[..., 1, 0] = -b
        inv /= det[..., None, None]
        return inv, det
    if m != 3:
        return np.linalg.inv(S), np.linalg.det(S)
    a, b, c = S[..., 0, 0], S[..., 0, 1], S[..., 0, 2]
    d, e, f = S[..., 1, 1], S[..., 1, 2], S[..., 2, 2]
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * A + b * B + c * C
    inv = np.stack([A, B, C, B, D, E, C, E, F], axis=-1).reshape(S.shape) / det[..., None, None]
    return inv, det


def _as_slice(hidx):
    """hidx as a slice where it is a run of consecutive indices (basic indexing: no copies)."""
    if isinstance(hidx, slice):
        return hidx, len(range(*hidx.indices(1 << 30)))
    h = np.asarray(hidx).tolist()
    if isinstance(h, list) and h and all(isinstance(i, int) and i >= 0 for i in h) \
            and h == list(range(h[0], h[0] + len(h))):
        return slice(h[0], h[0] + len(h)), len(h)
    return hidx, len(hidx)


def kalman_update(x, P, z, R, hidx):
    """Kalman update with H selecting the entries `hidx`. x (..., n), P (..., n, n),
    z (..., m), R (m, m). Returns x, P and the log-likelihood (...) of the innovation.

    P = P - K S Kᵀ equals filterpy's Joseph form (I - KH) P (I - KH)ᵀ + K R Kᵀ for the optimal
    gain; P is symmetrised after it."""
    h, m = _as_slice(hidx)
    return _kalman(x, P, z, R, h, m, True)


def _kalman(x, P, z, R, h, m, want_ll):
    y = z - x[..., h]                                  # y = z - H x
    PHt = P[..., :, h]                                 # P Hᵀ
    Sm = PHt[..., h, :] + R                            # S = H P Hᵀ + R
    Si, det = _inv_det(Sm)
    K = PHt @ Si                                       # K = P Hᵀ S⁻¹
    x = x + (K @ y[..., None])[..., 0]                 # x = x + K y
    P = P - K @ PHt.swapaxes(-1, -2)                   # P = P - K H P
    P += P.swapaxes(-1, -2)                            # symmetrised
    P *= 0.5
    if not want_ll:
        return x, P, None
    Siy = (Si @ y[..., None])[..., 0]
    maha = (y * Siy).sum(axis=-1)
    loglik = -0.5 * (maha + np.log(det) + m * _LOG2PI)
    return x, P, loglik


def imm_predict(cfg: TrackerConfig, x, P, mu, dt, steer=None):
    """IMM mixing and per-mode prediction. x (n, M, 5), P (n, M, 5, 5), mu (n, M), dt (n,);
    steer: None or (phi_des (n,), var_des (n,), steered (n,) bool) from
    tracking.steering.desired_heading (rows with steered False, or steer None, run the
    STEERED mode as a second free mode).
    Returns the predicted x, P and cbar (n, M), the predicted mode probabilities."""
    dt = np.asarray(dt)
    d = _dt_terms(cfg, dt, "imm")
    T = d.T                                                        # (n, M, M)
    cbar = np.einsum("ni,nij->nj", mu, T)                          # cbar = mu T
    om = T * mu[:, :, None] / np.maximum(cbar[:, None, :], 1e-300)  # omega[i, j]
    x0, P0 = _mix(om, x, P)
    x1, P1 = _turn_rates(cfg, x0, P0, dt, steer, d.a, d.relax_var)
    dtc = dt[:, None]
    xn, F = mo.ct_transition(x1, dtc)                              # (n, M, 5), (n, M, 5, 5)
    Pn = F @ P1 @ F.swapaxes(-1, -2)                               # P = F P Fᵀ + Q
    Pn += d.Q                                                      # the same Q in every mode
    Pn += Pn.swapaxes(-1, -2)
    Pn *= 0.5
    return xn, Pn, cbar


def mode_turn_rates(cfg: TrackerConfig, x0, P0, dt, steer=None):
    """Each mode's turn-rate stage on the mixed states (n, M, ...), in place: mode 0 relaxes
    towards 0 (motion.relax_turn_rate), modes 1 and 2 hold +/- omega_max
    (motion.hold_turn_rate); the steered mode (swarm-aware) takes the Couzin turn rate
    (steering.steer_turn_rate) on the rows steered by `steer` (see imm_predict) and relaxes like
    mode 0 on the others."""
    a = np.exp(-dt / cfg.tau_omega_free_s)                         # (n,)
    return _turn_rates(cfg, x0, P0, dt, steer, a, cfg.sigma_omega_free_rad_s ** 2 * (1.0 - a * a))


def _turn_rates(cfg, x0, P0, dt, steer, a, relax_var):
    """mode_turn_rates with a = exp(-dt / tau_omega_free_s) and the variance it adds given."""
    W = mo.W
    has_st = x0.shape[1] > N_MODES
    mixed = False                                                  # some rows steered, some not
    if has_st and steer is not None:
        st = np.asarray(steer[2], bool)
        if st.all():                                               # the stage on the mode itself
            steering.steer_turn_rate(x0[:, STEERED], P0[:, STEERED], steer[0], steer[1],
                                     dt, cfg.omega_max_rad_s, cfg.sigma_steer_rad_s)
            has_st = False                                         # nothing left to relax
        else:
            mixed = True
            sx, sP = steering.steer_turn_rate(x0[:, STEERED].copy(), P0[:, STEERED].copy(), steer[0],
                                              steer[1], dt, cfg.omega_max_rad_s, cfg.sigma_steer_rad_s)
    free = slice(0, None, STEERED) if has_st else slice(0, 1)      # modes 0 (and STEERED)
    ac = a[:, None]
    x0[:, free, W] *= ac
    ac = ac[..., None]
    P0[:, free, W, :] *= ac
    P0[:, free, :, W] *= ac
    P0[:, free, W, W] += relax_var[:, None]
    if mixed:
        x0[:, STEERED] = np.where(st[:, None], sx, x0[:, STEERED])
        P0[:, STEERED] = np.where(st[:, None, None], sP, P0[:, STEERED])
    x0[:, 1, W], x0[:, 2, W] = cfg.omega_max_rad_s, -cfg.omega_max_rad_s
    P0[:, 1:3, W, :] = 0.0
    P0[:, 1:3, :, W] = 0.0
    P0[:, 1:3, W, W] = cfg.sigma_omega_sat_rad_s ** 2
    return x0, P0


def imm_update(cfg: TrackerConfig, x, P, cbar, z):
    """Per-mode update with the horizontal part of z (n, 3) and mode probabilities.
    Returns x, P, mu."""
    x, P, ll = _kalman(x, P, z[:, None, :2], _consts(cfg).R2, _HSL, 2, True)   # ll (n, M)
    lw = np.log(np.maximum(cbar, 1e-300)) + ll                     # mu ∝ cbar * likelihood
    lw -= lw.max(axis=1, keepdims=True)
    mu = np.exp(lw)
    mu /= mu.sum(axis=1, keepdims=True)
    return x, P, mu


def _mix(w, x, P):
    """Moment matching: x0_j = sum_i w_ij x_i, P0_j = sum_i w_ij (P_i + (x_i - x0_j)(x_i - x0_j)ᵀ).
    w (n, M, J), x (n, M, d), P (n, M, d, d) -> (n, J, d), (n, J, d, d)."""
    n, M, d = x.shape
    wT = w.swapaxes(1, 2)                                          # (n, J, M)
    r = x[:, :1, :]                                                # reference, for precision
    xr = x - r
    x0r = wT @ xr                                                  # (n, J, d)
    second = P + xr[..., :, None] * xr[..., None, :]               # P_i + xr xrᵀ
    P0 = (wT @ second.reshape(n, M, d * d)).reshape(n, -1, d, d)
    P0 -= x0r[..., :, None] * x0r[..., None, :]
    return x0r + r, P0        # symmetric exactly: every term is computed the same way for (i, j) and (j, i)


def imm_combine(x, P, mu):
    """Moment-matched IMM estimate: x (n, 5), P (n, 5, 5)."""
    xc, Pc = _mix(mu[:, :, None], x, P)
    return xc[:, 0], Pc[:, 0]


def cv_start(cfg: TrackerConfig, z):
    """CV state and covariance from first reports z (n, 3): velocity unknown."""
    n = z.shape[0]
    x = np.zeros((n, mo.NX_CV))
    x[:, :3] = z
    P = np.zeros((n, mo.NX_CV, mo.NX_CV))
    P[:, [0, 1, 2], [0, 1, 2]] = cfg.sigma_m ** 2
    P[:, [3, 4, 5], [3, 4, 5]] = cfg.init_speed_std_m_s ** 2
    return x, P


def cv_predict(cfg: TrackerConfig, x, P, dt):
    F = mo.cv_transition(dt, dt.shape)
    Q = mo.cv_process_noise(cfg.q_cv_m2_s3, dt, dt.shape)
    return np.einsum("nij,nj->ni", F, x), _sym(F @ P @ F.swapaxes(-1, -2) + Q)


def cv_update(cfg: TrackerConfig, x, P, z):
    R = cfg.sigma_m ** 2 * np.eye(3)
    x, P, _ = _kalman(x, P, z, R, slice(0, 3), 3, False)
    return x, P


def imm_start(cfg: TrackerConfig, xcv, Pcv):
    """Switch CV filters to the IMM: every mode starts from the converted CV state (speed
    prior fused as a pseudo-measurement when configured); mode probabilities 1/3 each.
    Returns x (n, M, 5), P (n, M, 5, 5), mu (n, M), xv (n, 2), Pv (n, 2, 2)."""
    x, P, xv, Pv = mo.cv_to_ct(xcv, Pcv, cfg.omega_max_rad_s ** 2)
    if cfg.speed_prior_m_s is not None:
        n = x.shape[0]
        z = np.full((n, 1), cfg.speed_prior_m_s)
        R = np.array([[cfg.speed_prior_std_m_s ** 2]])
        x, P, _ = kalman_update(x, P, z, R, np.array([mo.S]))
    M = n_modes(cfg)
    xm = np.repeat(x[:, None, :], M, axis=1)
    Pm = np.repeat(P[:, None, :, :], M, axis=1)
    mu = np.full((x.shape[0], M), 1.0 / M)
    return xm, Pm, mu, xv, Pv


def vert_predict(cfg: TrackerConfig, xv, Pv, dt):
    """Vertical CV prediction: xv (n, 2), Pv (n, 2, 2), dt (n,)."""
    dt = np.asarray(dt)
    if dt.ndim == 1:
        d = _dt_terms(cfg, dt, "vert")
        F, Q = d.Fv, d.Qv
    else:
        F = mo.vert_transition(dt, dt.shape)
        Q = mo.vert_process_noise(cfg.q_vz_m2_s3, dt, dt.shape)
    Pn = F @ Pv @ F.swapaxes(-1, -2) + Q
    Pn += Pn.swapaxes(-1, -2)
    Pn *= 0.5
    return (F @ xv[..., None])[..., 0], Pn


def vert_update(cfg: TrackerConfig, xv, Pv, z):
    """Vertical update with the altitude z[:, 2] of z (n, 3)."""
    xv, Pv, _ = _kalman(xv, Pv, z[:, 2:3], _consts(cfg).R1, slice(0, 1), 1, False)
    return xv, Pv
