"""The track filter, vectorised in numpy over many independent filters, and its one step.

Each filter starts as a constant-velocity (CV) Kalman filter and, after `init_reports`
reports, becomes an IMM of coordinated-turn EKFs (tracking/motion.py) on the horizontal state:
  mode 0: free turn (turn rate a slow Gauss-Markov process towards 0: straight legs and steady
          turns of either sign), modes 1 / 2: turns held at +/- omega_max (saturated turns),
  with TrackerConfig.swarm_aware, mode 3 (STEERED): the swarm-steered turn, the Couzin rule on
          the other tracks' estimates (tracking/steering.py),
  with TrackerConfig.maneuver_mode, the last mode (MANEUVER): speed changes and turn onsets (a
          fast-moving turn rate and a large speed noise).
Altitude is its own IMM of vertical CV filters (held altitude / climbing), exact as a factor:
nothing couples the two parts, so the vertical factor of each horizontal mode's likelihood is
the same and cancels. The measurement is the ENU position (linear: the Kalman update) and,
where a report carries the vehicle's own velocity and TrackerConfig.use_reported_velocity, the
velocity too (an EKF update, h = [x, y, s cos phi, s sin phi]). The algebra follows filterpy's
IMMEstimator / KalmanFilter step for step; tracking/reference.py builds the same filter from
filterpy objects and the tests check one against the other.

`step(cfg, s, rows, z, dt, ...)` is the one filter step, used by the live bank
(tracking/bank.py) and by the batch tracker that makes the training data (tracking/batch.py):
  predict:  x_j = f_j(x0_j), P_j = F_j P0_j F_jᵀ + Q_j per mode j after mixing
            (x0_j = sum_i w_ij x_i, w_ij = T_ij mu_i / cbar_j, cbar = mu T),
  gate:     d² = yᵀ S⁻¹ y of the report against the combined prediction (rows over the gate
            keep their state untouched),
  update:   y = z - h(x_j), S = H P Hᵀ + R, K = P Hᵀ S⁻¹, x = x + K y, P = P - K H P,
            mu_j ∝ cbar_j N(y; 0, S_j),
  output:   the moment-matched [p, v] and its covariance.
Arrays: states (n, ...) / (n, M, ...) for M modes, reports z (n, 3) ENU m, velocities v (n, 3)
m/s (NaN rows: none reported), time steps dt (n,) s. This module is over ~400 lines because the
step, its CV start-up and its vertical IMM belong together.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracking import kalman as kf
from tracking import motion as mo
from tracking import steering
from tracking.config import TrackerConfig

N_MODES = 3                                   # the single-target turn modes: free, +turn, -turn
STEERED = 3                                   # the swarm-aware mode's index
_HIDX = np.array([mo.X, mo.Y])                # measured horizontal CT entries
_HSL = slice(mo.X, mo.Y + 1)                  # ... as a slice


def n_modes(cfg: TrackerConfig) -> int:
    """Horizontal IMM modes: free, +turn, -turn, then STEERED (swarm-aware), then MANEUVER."""
    return N_MODES + int(cfg.swarm_aware) + int(cfg.maneuver_mode)


def maneuver_index(cfg: TrackerConfig) -> int | None:
    return n_modes(cfg) - 1 if cfg.maneuver_mode else None


def n_vert_modes(cfg: TrackerConfig) -> int:
    """Vertical IMM modes: held altitude, and climbing when q_vz_maneuver_m2_s3 is set."""
    return 1 if cfg.q_vz_maneuver_m2_s3 is None else 2


def mode_params(cfg: TrackerConfig, m: int) -> dict:
    """Mode m's turn-rate stage and noise: kind 'relax' (turn rate Gauss-Markov towards 0 with
    time constant tau_omega and stationary std sigma_omega), 'hold' (turn rate := hold with std
    sigma_omega) or 'steer' (the Couzin rule; relaxes like mode 0 where not steered)."""
    base = dict(q_speed=cfg.q_speed_m2_s3, q_heading=cfg.q_heading_rad2_s,
                tau_omega=cfg.tau_omega_free_s, sigma_omega=cfg.sigma_omega_free_rad_s, hold=0.0)
    if m in (1, 2):
        return base | dict(kind="hold", tau_omega=np.inf, sigma_omega=cfg.sigma_omega_sat_rad_s,
                           hold=cfg.omega_max_rad_s if m == 1 else -cfg.omega_max_rad_s)
    if m == maneuver_index(cfg):
        return base | dict(kind="relax", q_speed=cfg.q_speed_maneuver_m2_s3, tau_omega=cfg.tau_omega_maneuver_s,
                           sigma_omega=cfg.sigma_omega_maneuver_rad_s)
    if cfg.swarm_aware and m == STEERED:
        return base | dict(kind="steer", q_speed=cfg.q_speed_steer_m2_s3)
    return base | dict(kind="relax")


def _exits(cfg: TrackerConfig) -> np.ndarray:
    """E[i, j]: where mode i goes when it is left (rows sum to 1, E[i, i] = 0). A saturated turn
    left goes to the opposite one with share p_flip, else to the free turn; the free turn to the
    saturated ones alike; any of them to MANEUVER with share p_to_maneuver, MANEUVER to the free
    turn (half) or a saturated one. Swarm-aware: any other mode left goes to STEERED with share
    p_to_steer (the rest as before), and STEERED left goes to the others alike."""
    M, man = n_modes(cfg), maneuver_index(cfg)
    pm = cfg.p_to_maneuver if man is not None else 0.0
    E = np.zeros((M, M))
    E[0, 1] = E[0, 2] = 0.5 * (1.0 - pm)
    for i, o in ((1, 2), (2, 1)):
        E[i, 0] = (1.0 - cfg.p_flip) * (1.0 - pm)
        E[i, o] = cfg.p_flip * (1.0 - pm)
    if man is not None:
        E[:3, man] = pm
        E[man, 0], E[man, 1], E[man, 2] = 0.5, 0.25, 0.25
    if cfg.swarm_aware:
        others = [i for i in range(M) if i != STEERED]
        E[others] *= 1.0 - cfg.p_to_steer
        E[others, STEERED] = cfg.p_to_steer
        E[STEERED, others] = 1.0 / len(others)
    return E


class _Consts:
    """Per-config constants (a TrackerConfig is frozen): built once, read-only."""

    def __init__(self, cfg: TrackerConfig):
        M = self.M = n_modes(cfg)
        ps = [mode_params(cfg, m) for m in range(M)]
        soj = [cfg.tau_free_s, cfg.tau_sat_s, cfg.tau_sat_s]
        if cfg.swarm_aware:
            soj.append(cfg.tau_steer_s)
        if cfg.maneuver_mode:
            soj.append(cfg.tau_maneuver_s)
        self.sojourn, self.E = np.array(soj), _exits(cfg)
        self.tau_om = np.array([p["tau_omega"] for p in ps])
        self.sig_om = np.array([p["sigma_omega"] if p["kind"] != "hold" else 0.0 for p in ps])
        self.q_rate = np.zeros((M, mo.NX, mo.NX))    # motion.ct_process_noise per s, per mode
        self.q_rate[:, mo.X, mo.X] = self.q_rate[:, mo.Y, mo.Y] = cfg.q_pos_m2_s
        self.q_rate[:, mo.S, mo.S] = [p["q_speed"] for p in ps]
        self.q_rate[:, mo.PHI, mo.PHI] = [p["q_heading"] for p in ps]
        V = self.V = n_vert_modes(cfg)
        self.q_v = np.array([cfg.q_vz_m2_s3] + ([cfg.q_vz_maneuver_m2_s3] if V > 1 else []), float)
        self.sojourn_v = np.array([cfg.tau_vz_hold_s, cfg.tau_vz_maneuver_s][:V])
        self.E_v = np.ones((V, V)) - np.eye(V)
        sv2 = cfg.sigma_v_m_s ** 2
        s2 = cfg.sigma_m ** 2
        self.R2, self.R1 = s2 * np.eye(2), np.array([[s2]])
        self.R4 = np.diag([s2, s2, sv2, sv2])
        self.Rv2, self.R6 = np.diag([s2, sv2]), np.diag([s2] * 3 + [sv2] * 3)
        for a in vars(self).values():
            if isinstance(a, np.ndarray):
                a.flags.writeable = False


_CONSTS: dict = {}


def _consts(cfg: TrackerConfig) -> _Consts:
    c = _CONSTS.get(id(cfg))
    if c is None or c[0] is not cfg:
        if len(_CONSTS) > 64:
            _CONSTS.clear()
        c = _CONSTS[id(cfg)] = (cfg, _Consts(cfg))
    return c[1]


def _transition(sojourn, E, dt):
    """T[..., i, j] = P(mode j after dt | mode i now): stay exp(-dt / sojourn_i), else E[i, j]."""
    stay = np.exp(-np.asarray(dt, float)[..., None] / sojourn)      # (..., M)
    T = (1.0 - stay)[..., :, None] * E
    idx = np.arange(len(sojourn))
    T[..., idx, idx] = stay
    return T


def mode_transition(cfg: TrackerConfig, dt_s) -> np.ndarray:
    """The horizontal IMM's T[..., i, j] from mean sojourn times (tau_free_s, tau_sat_s,
    tau_steer_s, tau_maneuver_s) and where a mode left goes (_exits)."""
    c = _consts(cfg)
    return _transition(c.sojourn, c.E, dt_s)


def vert_mode_transition(cfg: TrackerConfig, dt_s) -> np.ndarray:
    c = _consts(cfg)
    return _transition(c.sojourn_v, c.E_v, dt_s)


class _DtTerms:
    """The arrays of a prediction that depend on (cfg, dt) alone: T, the relaxing turn rates'
    a = exp(-dt/tau) and added variance (n, M), Q (n, M, 5, 5); the vertical Fv, Qv (n, V, 2, 2)
    and Tv. Read-only (shared through the cache)."""

    def __init__(self, cfg: TrackerConfig, c: _Consts, dt):
        self.T = mode_transition(cfg, dt)
        self.a = np.exp(-dt[:, None] / c.tau_om)
        self.relax_var = c.sig_om ** 2 * (1.0 - self.a * self.a)
        self.Q = dt[:, None, None, None] * c.q_rate
        self.Fv = mo.vert_transition(dt, dt.shape)
        self.Qv = np.stack([mo.vert_process_noise(q, dt, dt.shape) for q in c.q_v], axis=1)
        self.Tv = vert_mode_transition(cfg, dt)
        for v in vars(self).values():
            v.flags.writeable = False


_DT_TERMS: dict = {}
_DT_CACHE_N = 64                   # cache the terms of time-step vectors up to this length ...
_DT_CACHE_SIZE = 128               # ... and this many of them


def _dt_terms(cfg: TrackerConfig, dt) -> _DtTerms:
    """_DtTerms of (cfg, dt (n,)), from a small cache for short dt vectors (a live tracker sees
    the same few time steps again and again)."""
    c = _consts(cfg)
    if dt.size > _DT_CACHE_N:
        if not (dt.size and dt.min() == dt.max()):
            return _DtTerms(cfg, c, dt)
        key = (id(cfg), dt.dtype.str, dt.size, float(dt[0]))         # a batch's regular samples
    else:
        key = (id(cfg), dt.dtype.str, dt.size, dt.tobytes())
    e = _DT_TERMS.get(key)
    if e is None or e[0] is not cfg:
        if len(_DT_TERMS) >= _DT_CACHE_SIZE:
            _DT_TERMS.clear()
        e = _DT_TERMS[key] = (cfg, _DtTerms(cfg, c, dt))
    return e[1]


def kalman_update(x, P, z, R, hidx):
    """Kalman update with H selecting the entries `hidx`. x (..., n), P (..., n, n),
    z (..., m), R (m, m). Returns x, P and the log-likelihood (...) of the innovation.
    P = P - K S Kᵀ equals filterpy's Joseph form for the optimal gain; P is symmetrised."""
    h, m = kf.as_slice(hidx)
    x, P, ll, _ = kf.kalman(x, P, z, R, h, m, True)
    return x, P, ll


# ---- horizontal IMM ------------------------------------------------------------------------
def imm_predict(cfg: TrackerConfig, x, P, mu, dt, steer=None):
    """IMM mixing and per-mode prediction. x (n, M, 5), P (n, M, 5, 5), mu (n, M), dt (n,);
    steer: None or (phi_des (n,), var_des (n,), steered (n,) bool) from
    tracking.steering (rows with steered False, or steer None, run STEERED as a free mode).
    Returns the predicted x, P and cbar (n, M), the predicted mode probabilities."""
    dt = np.asarray(dt)
    d = _dt_terms(cfg, dt)
    cbar, om = kf.mixing(mu, d.T)                                  # cbar = mu T, omega[i, j]
    x0, P0 = kf.mix(om, x, P)
    x1, P1 = _turn_rates(cfg, x0, P0, dt, steer, d.a, d.relax_var)
    xn, F = mo.ct_transition(x1, dt[:, None])                      # (n, M, 5), (n, M, 5, 5)
    Pn = F @ P1 @ F.swapaxes(-1, -2)                               # P = F P Fᵀ + Q
    Pn += d.Q
    if cfg.swarm_aware:                         # STEERED on rows not steered: the free mode's speed noise
        free = np.ones(len(dt), bool) if steer is None else ~np.asarray(steer[2], bool)
        if free.any():
            Pn[free, STEERED, mo.S, mo.S] += dt[free] * (cfg.q_speed_m2_s3 - cfg.q_speed_steer_m2_s3)
    Pn += Pn.swapaxes(-1, -2)
    Pn *= 0.5
    return xn, Pn, cbar


def mode_turn_rates(cfg: TrackerConfig, x0, P0, dt, steer=None):
    """Each mode's turn-rate stage on the mixed states (n, M, ...), in place (mode_params)."""
    d = _dt_terms(cfg, np.asarray(dt, float))
    return _turn_rates(cfg, x0, P0, dt, steer, d.a, d.relax_var)


def _turn_rates(cfg, x0, P0, dt, steer, a, relax_var):
    """Relaxing modes: omega := a omega, var := a² var + sigma² (1 - a²) (motion.relax_turn_rate);
    held modes: omega := ±omega_max with variance sigma_sat² (motion.hold_turn_rate); the
    steered mode on steered rows: steering.steer_turn_rate on its mixed state."""
    W = mo.W
    st = None
    if cfg.swarm_aware and steer is not None:
        st = np.asarray(steer[2], bool)
        sx, sP = steering.steer_turn_rate(x0[:, STEERED].copy(), P0[:, STEERED].copy(), steer[0], steer[1],
                                          dt, cfg.omega_max_rad_s, cfg.sigma_steer_rad_s)
    x0[:, :, W] *= a
    ac = a[..., None]
    P0[:, :, W, :] *= ac
    P0[:, :, :, W] *= ac
    P0[:, :, W, W] += relax_var
    x0[:, 1, W], x0[:, 2, W] = cfg.omega_max_rad_s, -cfg.omega_max_rad_s
    P0[:, 1:3, W, :] = 0.0
    P0[:, 1:3, :, W] = 0.0
    P0[:, 1:3, W, W] = cfg.sigma_omega_sat_rad_s ** 2
    if st is not None:
        if st.all():
            x0[:, STEERED], P0[:, STEERED] = sx, sP
        else:
            x0[:, STEERED] = np.where(st[:, None], sx, x0[:, STEERED])
            P0[:, STEERED] = np.where(st[:, None, None], sP, P0[:, STEERED])
    return x0, P0


def _h_update(cfg, x, P, z, v, hv):
    """Horizontal per-mode update: position z (n, 3) and, on rows hv, velocity v (n, 3).
    Returns x, P, ll (n, M)."""
    c = _consts(cfg)
    if hv is None or not hv.any():
        x, P, ll, _ = kf.kalman(x, P, z[:, None, :2], c.R2, _HSL, 2, True)
        return x, P, ll
    if not hv.all():
        x, P = x.copy(), P.copy()
        ll = np.empty(x.shape[:2])
        no = ~hv
        x[no], P[no], ll[no] = _h_update(cfg, x[no], P[no], z[no], None, None)
        x[hv], P[hv], ll[hv] = _h_update(cfg, x[hv], P[hv], z[hv], v[hv], hv[hv])
        return x, P, ll
    s, phi = x[..., mo.S], x[..., mo.PHI]                          # h = [x, y, s cos phi, s sin phi]
    cp, sp = np.cos(phi), np.sin(phi)
    y = np.empty(x.shape[:2] + (4,))
    y[..., :2] = z[:, None, :2] - x[..., _HSL]
    y[..., 2] = v[:, None, 0] - s * cp
    y[..., 3] = v[:, None, 1] - s * sp
    H = np.zeros(x.shape[:2] + (4, mo.NX))                         # H = dh/dx
    H[..., 0, mo.X] = H[..., 1, mo.Y] = 1.0
    H[..., 2, mo.S], H[..., 2, mo.PHI] = cp, -s * sp
    H[..., 3, mo.S], H[..., 3, mo.PHI] = sp, s * cp
    x, P, ll, _ = kf.ekf(x, P, y, H, c.R4)
    return x, P, ll


def imm_update(cfg: TrackerConfig, x, P, cbar, z, v=None, hv=None):
    """Per-mode update with z (n, 3) (and v where hv) and mode probabilities. Returns x, P, mu."""
    x, P, ll = _h_update(cfg, x, P, z, v, hv)
    return x, P, kf.mode_probs(cbar, ll)


def imm_combine(x, P, mu):
    """Moment-matched IMM estimate: x (n, d), P (n, d, d)."""
    xc, Pc = kf.mix(mu[:, :, None], x, P)
    return xc[:, 0], Pc[:, 0]


# ---- vertical IMM --------------------------------------------------------------------------
def vert_predict(cfg: TrackerConfig, xv, Pv, dt, q=None):
    """One vertical CV prediction: xv (n, 2), Pv (n, 2, 2), dt (n,), q (default q_vz_m2_s3)."""
    dt = np.asarray(dt, float)
    F = mo.vert_transition(dt, dt.shape)
    Q = mo.vert_process_noise(cfg.q_vz_m2_s3 if q is None else q, dt, dt.shape)
    Pn = F @ Pv @ F.swapaxes(-1, -2) + Q
    Pn += Pn.swapaxes(-1, -2)
    Pn *= 0.5
    return (F @ xv[..., None])[..., 0], Pn


def vert_update(cfg: TrackerConfig, xv, Pv, z):
    """One vertical update with the altitude z[:, 2] of z (n, 3)."""
    xv, Pv, _, _ = kf.kalman(xv, Pv, z[:, 2:3], _consts(cfg).R1, slice(0, 1), 1, False)
    return xv, Pv


def vimm_predict(cfg: TrackerConfig, xv, Pv, muv, dt):
    """Vertical IMM mixing and prediction: xv (n, V, 2), Pv (n, V, 2, 2), muv (n, V)."""
    d = _dt_terms(cfg, np.asarray(dt))
    if xv.shape[1] > 1:
        cbar, om = kf.mixing(muv, d.Tv)
        xv, Pv = kf.mix(om, xv, Pv)
    else:
        cbar = muv
    F = d.Fv[:, None]
    Pn = F @ Pv @ F.swapaxes(-1, -2) + d.Qv
    Pn += Pn.swapaxes(-1, -2)
    Pn *= 0.5
    return (F @ xv[..., None])[..., 0], Pn, cbar


def vimm_update(cfg: TrackerConfig, xv, Pv, cbar, z, v=None, hv=None):
    """Vertical update with z[:, 2] and, on rows hv, the climb rate v[:, 2]."""
    c = _consts(cfg)
    if hv is None or not hv.any():
        xv, Pv, ll, _ = kf.kalman(xv, Pv, z[:, None, 2:3], c.R1, slice(0, 1), 1, xv.shape[1] > 1)
    elif hv.all():
        zz = np.stack([z[:, 2], v[:, 2]], axis=-1)[:, None]
        xv, Pv, ll, _ = kf.kalman(xv, Pv, zz, c.Rv2, slice(0, 2), 2, xv.shape[1] > 1)
    else:
        xv, Pv, mu = xv.copy(), Pv.copy(), cbar.copy()
        no = ~hv
        xv[no], Pv[no], mu[no] = vimm_update(cfg, xv[no], Pv[no], cbar[no], z[no])
        xv[hv], Pv[hv], mu[hv] = vimm_update(cfg, xv[hv], Pv[hv], cbar[hv], z[hv], v[hv], hv[hv])
        return xv, Pv, mu
    return xv, Pv, (kf.mode_probs(cbar, ll) if xv.shape[1] > 1 else cbar)


# ---- start-up CV ---------------------------------------------------------------------------
def cv_start(cfg: TrackerConfig, z, v=None):
    """CV state and covariance from first reports z (n, 3): velocity unknown (or the reported
    v (n, 3) with sigma_v_m_s where given and used)."""
    n = z.shape[0]
    x = np.zeros((n, mo.NX_CV))
    x[:, :3] = z
    P = np.zeros((n, mo.NX_CV, mo.NX_CV))
    P[:, [0, 1, 2], [0, 1, 2]] = cfg.sigma_m ** 2
    P[:, [3, 4, 5], [3, 4, 5]] = cfg.init_speed_std_m_s ** 2
    hv = _has_v(cfg, v)
    if hv is not None:
        x[hv, 3:] = v[hv]
        P[hv, 3, 3] = P[hv, 4, 4] = P[hv, 5, 5] = cfg.sigma_v_m_s ** 2
    return x, P


def cv_predict(cfg: TrackerConfig, x, P, dt):
    F = mo.cv_transition(dt, dt.shape)
    Q = mo.cv_process_noise(cfg.q_cv_m2_s3, dt, dt.shape)
    P = F @ P @ F.swapaxes(-1, -2) + Q
    return np.einsum("nij,nj->ni", F, x), 0.5 * (P + P.swapaxes(-1, -2))


def cv_update(cfg: TrackerConfig, x, P, z, v=None, hv=None):
    c = _consts(cfg)
    if hv is None or not hv.any():
        return kf.kalman(x, P, z, c.R2[0, 0] * np.eye(3), slice(0, 3), 3, False)[:2]
    x, P = x.copy(), P.copy()
    no = ~hv
    if no.any():
        x[no], P[no] = cv_update(cfg, x[no], P[no], z[no])
    x[hv], P[hv] = kf.kalman(x[hv], P[hv], np.concatenate([z[hv], v[hv]], axis=1), c.R6, slice(0, 6), 6, False)[:2]
    return x, P


def imm_start(cfg: TrackerConfig, xcv, Pcv):
    """Switch CV filters to the IMMs: every mode starts from the converted CV state (speed
    prior fused as a pseudo-measurement when configured); mode probabilities alike.
    Returns x (n, M, 5), P (n, M, 5, 5), mu (n, M), xv (n, V, 2), Pv (n, V, 2, 2), muv (n, V)."""
    x, P, xv, Pv = mo.cv_to_ct(xcv, Pcv, cfg.omega_max_rad_s ** 2)
    if cfg.speed_prior_m_s is not None:
        n = x.shape[0]
        z = np.full((n, 1), cfg.speed_prior_m_s)
        R = np.array([[cfg.speed_prior_std_m_s ** 2]])
        x, P, _ = kalman_update(x, P, z, R, np.array([mo.S]))
    M, V = n_modes(cfg), n_vert_modes(cfg)
    n = x.shape[0]
    return (np.repeat(x[:, None], M, axis=1), np.repeat(P[:, None], M, axis=1), np.full((n, M), 1.0 / M),
            np.repeat(xv[:, None], V, axis=1), np.repeat(Pv[:, None], V, axis=1), np.full((n, V), 1.0 / V))


# ---- the step ------------------------------------------------------------------------------
class FilterState:
    """Every filter's state in row arrays (capacity `cap`); rows in the CV start-up phase use
    xcv / Pcv, the others x, P, mu (horizontal IMM) and xv, Pv, muv (vertical IMM).
    n_updates: reports taken (0: a free row)."""

    def __init__(self, cfg: TrackerConfig, cap: int):
        M, V = n_modes(cfg), n_vert_modes(cfg)
        self.cfg = cfg
        self.xcv, self.Pcv = np.zeros((cap, mo.NX_CV)), np.zeros((cap, mo.NX_CV, mo.NX_CV))
        self.x, self.P, self.mu = np.zeros((cap, M, mo.NX)), np.zeros((cap, M, mo.NX, mo.NX)), np.zeros((cap, M))
        self.xv, self.Pv, self.muv = np.zeros((cap, V, mo.NV)), np.zeros((cap, V, mo.NV, mo.NV)), np.zeros((cap, V))
        self.n_updates = np.zeros(cap, int)

    def grow(self, cap: int) -> None:
        old = FilterState(self.cfg, cap)
        for k, a in vars(self).items():
            if isinstance(a, np.ndarray):
                getattr(old, k)[:len(a)] = a
                setattr(self, k, getattr(old, k))

    def start(self, rows, z, v=None):
        """Start rows (n,) from first reports z (n, 3) (and v (n, 3)); returns [p, v], C."""
        xcv, Pcv = cv_start(self.cfg, np.asarray(z, float), v)
        self.xcv[rows], self.Pcv[rows], self.n_updates[rows] = xcv, Pcv, 1
        return xcv, Pcv


@dataclass(frozen=True, eq=False)
class StepResult:
    """pv (n, 6), C (n, 6, 6): posteriors of the rows (accepted rows updated, the others as
    predicted); accepted (n,) bool: inside the gate (all True without one); d2 (n,): the
    report's squared Mahalanobis distance to the prediction (position, 3 dof; IMM rows: NaN
    when no gate was asked)."""

    pv: np.ndarray
    C: np.ndarray
    accepted: np.ndarray
    d2: np.ndarray


def _has_v(cfg, v):
    if v is None or not cfg.use_reported_velocity:
        return None
    hv = np.isfinite(np.asarray(v, float)).all(axis=1)
    return hv if hv.any() else None


def _rows(rows):
    """Index for the row arrays: a slice where `rows` (n,) are consecutive and ascending."""
    lst = rows.tolist()
    k = lst[0]
    return slice(k, k + len(lst)) if lst == list(range(k, k + len(lst))) else rows


def _gate_d2(c, x, P, cbar, xv, Pv, cbv, z):
    """d² = yᵀ S⁻¹ y of z against the moment-matched prior position: horizontal (2 dof, S = Pc +
    R) plus vertical (1 dof)."""
    xh = x[..., _HSL]                                              # (n, M, 2)
    xc = np.einsum("nm,nmd->nd", cbar, xh)
    dx = xh - xc[:, None]
    Pc = np.einsum("nm,nmij->nij", cbar, P[..., _HSL, _HSL] + dx[..., :, None] * dx[..., None, :])
    Si, _ = kf.inv_det(Pc + c.R2)
    yh = z[:, :2] - xc
    zc = np.einsum("nm,nm->n", cbv, xv[..., 0])
    dz = xv[..., 0] - zc[:, None]
    sz = np.einsum("nm,nm->n", cbv, Pv[..., 0, 0] + dz * dz) + c.R1[0, 0]
    yz = z[:, 2] - zc
    return np.einsum("ni,nij,nj->n", yh, Si, yh) + yz * yz / sz


def step(cfg: TrackerConfig, s: FilterState, rows, z, dt, steer=None, v=None, gate_chi2=None) -> StepResult:
    """One report per row: predict rows (n,) of `s` dt (n,) s ahead and update them with z (n, 3)
    (and the reported velocity v (n, 3), NaN rows none). A row with d2 > gate_chi2 is left as it
    was (not accepted). steer: see imm_predict (for all n rows). Returns StepResult."""
    rows, z, dt = np.asarray(rows, int), np.asarray(z, float), np.asarray(dt, float)
    v = None if v is None else np.asarray(v, float)
    n = len(rows)
    nup = s.n_updates[rows]
    imm = nup >= cfg.init_reports
    hv = _has_v(cfg, v)
    if n and imm.all():
        return _step_imm(cfg, s, rows, _rows(rows), nup, z, dt, steer, v, hv, gate_chi2)
    pv, C = np.empty((n, 6)), np.empty((n, 6, 6))
    acc, d2 = np.ones(n, bool), np.zeros(n)
    cv = ~imm
    if cv.any():
        r = rows[cv]
        x, P = cv_predict(cfg, s.xcv[r], s.Pcv[r], dt[cv])
        R3 = cfg.sigma_m ** 2 * np.eye(3)
        yk = z[cv] - x[:, :3]
        d2[cv] = np.einsum("ni,nij,ni->n", yk, np.linalg.inv(P[:, :3, :3] + R3), yk)
        ok = d2[cv] <= gate_chi2 if gate_chi2 is not None else np.ones(len(r), bool)
        hvc = None if hv is None else hv[cv]
        xu, Pu = cv_update(cfg, x, P, z[cv], None if v is None else v[cv], hvc)
        xu, Pu = np.where(ok[:, None], xu, s.xcv[r]), np.where(ok[:, None, None], Pu, s.Pcv[r])
        s.xcv[r], s.Pcv[r] = xu, Pu
        s.n_updates[r[ok]] += 1
        pv[cv], C[cv], acc[cv] = xu, Pu, ok
    if imm.any():
        sub = None if steer is None else tuple(np.asarray(a)[imm] for a in steer)
        res = _step_imm(cfg, s, rows[imm], rows[imm], nup[imm], z[imm], dt[imm], sub,
                        None if v is None else v[imm], None if hv is None else hv[imm], gate_chi2)
        pv[imm], C[imm], acc[imm], d2[imm] = res.pv, res.C, res.accepted, res.d2
    return StepResult(pv, C, acc, d2)


def _step_imm(cfg, s, rows, r, nup, z, dt, steer, v, hv, gate_chi2) -> StepResult:
    switch = nup == cfg.init_reports
    if switch.any():
        w = rows[switch]
        s.x[w], s.P[w], s.mu[w], s.xv[w], s.Pv[w], s.muv[w] = imm_start(cfg, s.xcv[w], s.Pcv[w])
    x, P, cbar = imm_predict(cfg, s.x[r], s.P[r], s.mu[r], dt, steer)
    xv, Pv, cbv = vimm_predict(cfg, s.xv[r], s.Pv[r], s.muv[r], dt)
    c = _consts(cfg)
    d2 = _gate_d2(c, x, P, cbar, xv, Pv, cbv, z) if gate_chi2 is not None else np.full(len(dt), np.nan)
    x, P, mu = imm_update(cfg, x, P, cbar, z, v, hv)
    xv, Pv, muv = vimm_update(cfg, xv, Pv, cbv, z, v, hv)
    xc, Pc = imm_combine(x, P, mu)
    xvc, Pvc = imm_combine(xv, Pv, muv)
    pv, C = mo.ct_to_pv(xc, Pc, xvc, Pvc)
    if gate_chi2 is None or (ok := d2 <= gate_chi2).all():
        s.x[r], s.P[r], s.mu[r], s.xv[r], s.Pv[r], s.muv[r] = x, P, mu, xv, Pv, muv
        s.n_updates[r] += 1
        return StepResult(pv, C, np.ones(len(dt), bool), d2)
    w = np.asarray(rows)[ok]
    s.x[w], s.P[w], s.mu[w], s.xv[w], s.Pv[w], s.muv[w] = x[ok], P[ok], mu[ok], xv[ok], Pv[ok], muv[ok]
    s.n_updates[w] += 1
    pv0, C0 = posterior(cfg, s, np.asarray(rows)[~ok])
    pv[~ok], C[~ok] = pv0, C0
    return StepResult(pv, C, ok, d2)


def posterior(cfg: TrackerConfig, s: FilterState, rows):
    """The rows' current estimates [p, v] (n, 6) and covariances (n, 6, 6)."""
    rows = np.asarray(rows, int)
    imm = s.n_updates[rows] > cfg.init_reports
    pv, C = s.xcv[rows].copy(), s.Pcv[rows].copy()
    if imm.any():
        r = rows[imm]
        xc, Pc = imm_combine(s.x[r], s.P[r], s.mu[r])
        xvc, Pvc = imm_combine(s.xv[r], s.Pv[r], s.muv[r])
        pv[imm], C[imm] = mo.ct_to_pv(xc, Pc, xvc, Pvc)
    return pv, C


def predict(cfg: TrackerConfig, s: FilterState, rows, dt, steer=None):
    """The rows' estimates predicted dt (n,) s ahead, the filters unchanged: [p, v] (n, 6), C."""
    rows, dt = np.asarray(rows, int), np.asarray(dt, float)
    moved = dt > 0
    imm = moved & (s.n_updates[rows] > cfg.init_reports)
    if not moved.all():                                    # dt = 0: the posterior itself
        pv, C = posterior(cfg, s, rows)
    else:
        pv, C = np.empty((len(rows), 6)), np.empty((len(rows), 6, 6))
    cv = moved & ~imm
    if cv.any():
        r = rows[cv]
        pv[cv], C[cv] = cv_predict(cfg, s.xcv[r], s.Pcv[r], dt[cv])
    if imm.any():
        r = rows[imm] if not imm.all() else _rows(rows)
        sub = None if steer is None else tuple(np.asarray(a)[imm] for a in steer)
        xp, Pp, cbar = imm_predict(cfg, s.x[r], s.P[r], s.mu[r], dt[imm], sub)
        xv, Pv, cbv = vimm_predict(cfg, s.xv[r], s.Pv[r], s.muv[r], dt[imm])
        xc, Pc = imm_combine(xp, Pp, cbar)
        xvc, Pvc = imm_combine(xv, Pv, cbv)
        pv[imm], C[imm] = mo.ct_to_pv(xc, Pc, xvc, Pvc)
    return pv, C
