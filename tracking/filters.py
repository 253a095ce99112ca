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
_LOG2PI = np.log(2.0 * np.pi)


def n_modes(cfg: TrackerConfig) -> int:
    """IMM modes: 3 (free, +turn, -turn), and the steered turn (STEERED) when swarm-aware."""
    return N_MODES + 1 if cfg.swarm_aware else N_MODES


def mode_transition(cfg: TrackerConfig, dt_s) -> np.ndarray:
    """T[..., i, j] = P(mode j after dt | mode i now), from mean sojourn times (tau_free_s,
    tau_sat_s, tau_steer_s). A saturated turn left goes to the opposite one with share p_flip,
    else to the free turn. Swarm-aware (4 modes): any other mode left goes to the steered turn
    with share p_to_steer (the rest as before, the free mode's to the saturated turns), and the
    steered turn left goes to the other three alike."""
    dt = np.asarray(dt_s, float)
    M = n_modes(cfg)
    stay_free, stay_sat = np.exp(-dt / cfg.tau_free_s), np.exp(-dt / cfg.tau_sat_s)
    to_st = cfg.p_to_steer if M > N_MODES else 0.0
    T = np.zeros(dt.shape + (M, M))
    T[..., 0, 0] = stay_free
    T[..., 0, 1] = T[..., 0, 2] = 0.5 * (1.0 - stay_free) * (1.0 - to_st)
    for i, o in ((1, 2), (2, 1)):
        T[..., i, i] = stay_sat
        T[..., i, 0] = (1.0 - stay_sat) * (1.0 - cfg.p_flip) * (1.0 - to_st)
        T[..., i, o] = (1.0 - stay_sat) * cfg.p_flip * (1.0 - to_st)
    if M > N_MODES:
        stay_st = np.exp(-dt / cfg.tau_steer_s)
        T[..., 0, STEERED] = (1.0 - stay_free) * to_st
        T[..., 1, STEERED] = T[..., 2, STEERED] = (1.0 - stay_sat) * to_st
        T[..., STEERED, STEERED] = stay_st
        T[..., STEERED, :N_MODES] = ((1.0 - stay_st) / N_MODES)[..., None]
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
        inv = np.stack([d, -b, -b, a], axis=-1).reshape(S.shape) / det[..., None, None]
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


def kalman_update(x, P, z, R, hidx):
    """Kalman update with H selecting the entries `hidx`. x (..., n), P (..., n, n),
    z (..., m), R (m, m). Returns x, P and the log-likelihood (...) of the innovation.

    P = P - K S Kᵀ equals filterpy's Joseph form (I - KH) P (I - KH)ᵀ + K R Kᵀ for the optimal
    gain; P is symmetrised after it."""
    y = z - x[..., hidx]                               # y = z - H x
    PHt = P[..., :, hidx]                              # P Hᵀ
    Sm = PHt[..., hidx, :] + R                         # S = H P Hᵀ + R
    Si, det = _inv_det(Sm)
    K = PHt @ Si                                       # K = P Hᵀ S⁻¹
    x = x + (K @ y[..., None])[..., 0]                 # x = x + K y
    P = P - K @ np.swapaxes(PHt, -1, -2)               # P = P - K H P
    Siy = (Si @ y[..., None])[..., 0]
    maha = np.sum(y * Siy, axis=-1)
    loglik = -0.5 * (maha + np.log(det) + len(hidx) * _LOG2PI)
    return x, _sym(P), loglik


def imm_predict(cfg: TrackerConfig, x, P, mu, dt, steer=None):
    """IMM mixing and per-mode prediction. x (n, M, 5), P (n, M, 5, 5), mu (n, M), dt (n,);
    steer: None or (phi_des (n,), var_des (n,), steered (n,) bool) from
    tracking.steering.desired_heading (rows with steered False, or steer None, run the
    STEERED mode as a second free mode).
    Returns the predicted x, P and cbar (n, M), the predicted mode probabilities."""
    T = mode_transition(cfg, dt)                                   # (n, M, M)
    cbar = np.einsum("ni,nij->nj", mu, T)                          # cbar = mu T
    om = T * mu[:, :, None] / np.maximum(cbar[:, None, :], 1e-300)  # omega[i, j]
    x0, P0 = _mix(om, x, P)
    x1, P1 = mode_turn_rates(cfg, x0, P0, dt, steer)
    xn, F = mo.ct_transition(x1, dt[:, None])                       # (n, M, 5), (n, M, 5, 5)
    Q = ct_mode_noise(cfg, dt)
    Pn = F @ P1 @ np.swapaxes(F, -1, -2) + Q                       # P = F P Fᵀ + Q
    return xn, _sym(Pn), cbar


def ct_mode_noise(cfg: TrackerConfig, dt):
    """Q (n, M, 5, 5): the same process noise in every mode (turn rates differ in their stages)."""
    Q = mo.ct_process_noise(cfg, dt)
    return np.repeat(Q[:, None], n_modes(cfg), axis=1)


def mode_turn_rates(cfg: TrackerConfig, x0, P0, dt, steer=None):
    """Each mode's turn-rate stage on the mixed states (n, M, ...), in place: mode 0 relaxes
    towards 0 (motion.relax_turn_rate), modes 1 and 2 hold +/- omega_max
    (motion.hold_turn_rate); the steered mode (swarm-aware) takes the Couzin turn rate
    (steering.steer_turn_rate) on the rows steered by `steer` (see imm_predict) and relaxes like
    mode 0 on the others."""
    W = mo.W
    a = np.exp(-dt / cfg.tau_omega_free_s)                         # (n,)
    free = [0] + ([STEERED] if x0.shape[1] > N_MODES else [])
    if len(free) > 1 and steer is not None:
        sx, sP = steering.steer_turn_rate(x0[:, STEERED].copy(), P0[:, STEERED].copy(), steer[0], steer[1],
                                          dt, cfg.omega_max_rad_s, cfg.sigma_steer_rad_s)
    for j in free:
        x0[:, j, W] *= a
        P0[:, j, W, :] *= a[:, None]
        P0[:, j, :, W] *= a[:, None]
        P0[:, j, W, W] += cfg.sigma_omega_free_rad_s ** 2 * (1.0 - a * a)
    if len(free) > 1 and steer is not None:
        st = np.asarray(steer[2], bool)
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
    R = cfg.sigma_m ** 2 * np.eye(2)
    x, P, ll = kalman_update(x, P, z[:, None, :2], R, _HIDX)       # ll (n, M)
    lw = np.log(np.maximum(cbar, 1e-300)) + ll                     # mu ∝ cbar * likelihood
    lw -= lw.max(axis=1, keepdims=True)
    mu = np.exp(lw)
    return x, P, mu / mu.sum(axis=1, keepdims=True)


def _mix(w, x, P):
    """Moment matching: x0_j = sum_i w_ij x_i, P0_j = sum_i w_ij (P_i + (x_i - x0_j)(x_i - x0_j)ᵀ).
    w (n, M, J), x (n, M, d), P (n, M, d, d) -> (n, J, d), (n, J, d, d)."""
    n, M, d = x.shape
    wT = np.swapaxes(w, 1, 2)                                      # (n, J, M)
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
    return np.einsum("nij,nj->ni", F, x), _sym(F @ P @ np.swapaxes(F, -1, -2) + Q)


def cv_update(cfg: TrackerConfig, x, P, z):
    R = cfg.sigma_m ** 2 * np.eye(3)
    x, P, _ = kalman_update(x, P, z, R, np.arange(3))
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
    F = mo.vert_transition(dt, dt.shape)
    Q = mo.vert_process_noise(cfg.q_vz_m2_s3, dt, dt.shape)
    return (F @ xv[..., None])[..., 0], _sym(F @ Pv @ np.swapaxes(F, -1, -2) + Q)


def vert_update(cfg: TrackerConfig, xv, Pv, z):
    """Vertical update with the altitude z[:, 2] of z (n, 3)."""
    R = np.array([[cfg.sigma_m ** 2]])
    xv, Pv, _ = kalman_update(xv, Pv, z[:, 2:3], R, np.array([0]))
    return xv, Pv
