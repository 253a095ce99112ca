"""Motion models, vectorised over any leading batch shape.

Horizontal coordinated-turn (CT) state, 5 entries: [x, y, s, phi, omega]
  x, y: ENU position (m); s: horizontal speed (m/s); phi: heading, the angle of the
  horizontal velocity from east, counter-clockwise (rad, kept continuous, never wrapped, so
  the IMM's weighted sums stay valid); omega: turn rate (rad/s).
Vertical state, 2 entries: [z, vz] (m, m/s), a separate constant-velocity filter: the two
parts never correlate (nothing couples them in the dynamics, the noise or the measurement),
so splitting the 7-state filter into these two is exact and ~3x cheaper.
Constant-velocity (CV) state, 6 entries: [x, y, z, vx, vy, vz] (the start-up filter).
Track output: [p, v], 6 entries, ENU m and m/s.

Every function takes arrays shaped (..., n) / (..., n, n) and time steps dt_s shaped (...)
or a scalar, and returns new arrays (nothing is modified in place).
"""
from __future__ import annotations

import numpy as np

X, Y, S, PHI, W = range(5)
NX = 5
NV = 2
NX_CV = 6
SMALL_A = 1e-4  # |omega * dt| below this uses the series forms (exact to ~1e-17)


def _turn_factors(a):
    """c1 = sin(a)/a, c2 = (1 - cos a)/a and their derivatives in a, safe at a = 0."""
    a = np.asarray(a, float)
    small = np.abs(a) < SMALL_A
    if not small.any():                       # the exact forms everywhere (the same values)
        sa, ca = np.sin(a), np.cos(a)
        omc = 1.0 - ca
        a2 = a * a
        return sa / a, omc / a, (a * ca - sa) / a2, (a * sa - omc) / a2
    a_safe = np.where(small, 1.0, a)
    sa, ca = np.sin(a_safe), np.cos(a_safe)
    omc = 1.0 - ca
    aa = a * a
    as2 = a_safe ** 2
    c1 = np.where(small, 1.0 - aa / 6.0, sa / a_safe)
    c2 = np.where(small, a / 2.0 - a ** 3 / 24.0, omc / a_safe)
    d1 = np.where(small, -a / 3.0, (a_safe * ca - sa) / as2)
    d2 = np.where(small, 0.5 - aa / 8.0, (a_safe * sa - omc) / as2)
    return c1, c2, d1, d2


_EYE5 = np.eye(NX)
_EYE5.flags.writeable = False


def ct_transition(x, dt_s):
    """Exact coordinated-turn propagation over dt_s. x: (..., 5). Returns (x_new, F) with
    F = d x_new / d x, shape (..., 5, 5)."""
    x = np.asarray(x, float)
    dt = np.asarray(dt_s, float)              # broadcasts against x[..., 0] in every use below
    s, phi, w = x[..., S], x[..., PHI], x[..., W]
    wdt = w * dt
    if wdt.shape != x.shape[:-1]:
        wdt = np.broadcast_to(wdt, x.shape[:-1])
    c1, c2, d1, d2 = _turn_factors(wdt)
    cp, sp = np.cos(phi), np.sin(phi)
    gx = cp * c1 - sp * c2  # displacement per unit arc length, east
    gy = sp * c1 + cp * c2  # ... north
    sdt = s * dt
    ex, ey = sdt * gx, sdt * gy
    xn = x.copy()
    xn[..., X] += ex
    xn[..., Y] += ey
    xn[..., PHI] += wdt
    F = np.empty(x.shape[:-1] + (NX, NX))
    F[...] = _EYE5
    F[..., X, S] = dt * gx
    F[..., Y, S] = dt * gy
    F[..., X, PHI] = -ey
    F[..., Y, PHI] = ex
    sdt2 = sdt * dt
    F[..., X, W] = sdt2 * (cp * d1 - sp * d2)
    F[..., Y, W] = sdt2 * (sp * d1 + cp * d2)
    F[..., PHI, W] = dt
    return xn, F


def ct_process_noise(cfg, dt_s):
    """Q (..., 5, 5) for one CT step of dt_s (the turn-rate noise comes in the mode stages)."""
    dt = np.asarray(dt_s, float)
    Q = np.zeros(dt.shape + (NX, NX))
    Q[..., X, X] = Q[..., Y, Y] = cfg.q_pos_m2_s * dt
    Q[..., S, S] = cfg.q_speed_m2_s3 * dt
    Q[..., PHI, PHI] = cfg.q_heading_rad2_s * dt
    return Q


_EYE2 = np.eye(NV)
_EYE2.flags.writeable = False


def _dt_of(dt_s, shape):
    dt = np.asarray(dt_s, float)
    return dt if dt.shape == shape else np.broadcast_to(dt, shape)


def vert_transition(dt_s, shape=()):
    """F (..., 2, 2) of the vertical constant-velocity model [z, vz] over dt_s."""
    dt = _dt_of(dt_s, shape)
    F = np.empty(dt.shape + (NV, NV))
    F[...] = _EYE2
    F[..., 0, 1] = dt
    return F


def vert_process_noise(q, dt_s, shape=()):
    """Q (..., 2, 2): vertical white-noise acceleration of intensity q ((m/s)^2/s)."""
    dt = _dt_of(dt_s, shape)
    Q = np.empty(dt.shape + (NV, NV))
    Q[..., 0, 0] = q * dt ** 3 / 3.0
    Q[..., 0, 1] = Q[..., 1, 0] = q * dt ** 2 / 2.0
    Q[..., 1, 1] = q * dt
    return Q


def hold_turn_rate(x, P, omega_rad_s, sigma_rad_s):
    """Set the turn rate to omega (a saturated-turn mode): omega := omega with variance
    sigma^2 and no correlation with the rest. x: (..., 7), P: (..., 7, 7)."""
    x = np.array(x, float)
    P = np.array(P, float)
    x[..., W] = omega_rad_s
    P[..., W, :] = 0.0
    P[..., :, W] = 0.0
    P[..., W, W] = sigma_rad_s ** 2
    return x, P


def relax_turn_rate(x, P, dt_s, tau_s, sigma_rad_s):
    """The free mode's turn rate: first-order Gauss-Markov towards 0 over dt_s,
    omega := a omega with a = exp(-dt/tau), variance a^2 var + sigma^2 (1 - a^2)."""
    x = np.array(x, float)
    P = np.array(P, float)
    a = np.exp(-np.asarray(dt_s, float) / tau_s)
    x[..., W] *= a
    P[..., W, :] *= a[..., None]
    P[..., :, W] *= a[..., None]
    P[..., W, W] += sigma_rad_s ** 2 * (1.0 - a * a)
    return x, P


def cv_transition(dt_s, shape=()):
    """F (..., 6, 6) of the constant-velocity model over dt_s."""
    dt = np.broadcast_to(np.asarray(dt_s, float), shape)
    F = np.broadcast_to(np.eye(NX_CV), dt.shape + (NX_CV, NX_CV)).copy()
    for k in range(3):
        F[..., k, 3 + k] = dt
    return F


def cv_process_noise(q, dt_s, shape=()):
    """Q (..., 6, 6) of the CV model: white-noise acceleration of intensity q per axis."""
    dt = np.broadcast_to(np.asarray(dt_s, float), shape)
    Q = np.zeros(dt.shape + (NX_CV, NX_CV))
    for k in range(3):
        Q[..., k, k] = q * dt ** 3 / 3.0
        Q[..., k, 3 + k] = Q[..., 3 + k, k] = q * dt ** 2 / 2.0
        Q[..., 3 + k, 3 + k] = q * dt
    return Q


_J6 = np.zeros((6, NX))                      # d [p, v] / d CT state: the constant entries
_J6[0, X] = _J6[1, Y] = 1.0
_J6.flags.writeable = False


def ct_to_pv(x, P, xv, Pv):
    """Horizontal CT (x (..., 5), P) and vertical (xv (..., 2), Pv) states -> [p, v] (..., 6)
    and its covariance (..., 6, 6): J P Jᵀ for the horizontal part, Pv for the vertical."""
    x, xv = np.asarray(x, float), np.asarray(xv, float)
    s, phi = x[..., S], x[..., PHI]
    cp, sp = np.cos(phi), np.sin(phi)
    scp, ssp = s * cp, s * sp
    pv = np.empty(x.shape[:-1] + (6,))
    pv[..., 0:2] = x[..., X:Y + 1]
    pv[..., 2::3] = xv
    pv[..., 3] = scp
    pv[..., 4] = ssp
    J = np.empty(x.shape[:-1] + (6, NX))      # rows: x, y, z (0), vx, vy, vz (0)
    J[...] = _J6
    J[..., 3, S], J[..., 3, PHI] = cp, -ssp
    J[..., 4, S], J[..., 4, PHI] = sp, scp
    C = J @ P @ J.swapaxes(-1, -2)
    C += C.swapaxes(-1, -2)
    C *= 0.5
    C[..., 2::3, 2::3] = Pv
    return pv, C


def cv_to_ct(xcv, Pcv, omega_var):
    """CV state [p, v] (..., 6) -> horizontal CT state (omega = 0 with variance omega_var,
    covariance by the Jacobian of (speed, heading) in (vx, vy)) and vertical state.
    Returns x (..., 5), P (..., 5, 5), xv (..., 2), Pv (..., 2, 2)."""
    xcv, Pcv = np.asarray(xcv, float), np.asarray(Pcv, float)
    vx, vy = xcv[..., 3], xcv[..., 4]
    s = np.maximum(np.hypot(vx, vy), 1e-6)
    x = np.zeros(xcv.shape[:-1] + (NX,))
    x[..., X], x[..., Y] = xcv[..., 0], xcv[..., 1]
    x[..., S], x[..., PHI] = s, np.arctan2(vy, vx)
    J = np.zeros(xcv.shape[:-1] + (NX, NX_CV))
    J[..., X, 0] = J[..., Y, 1] = 1.0
    J[..., S, 3], J[..., S, 4] = vx / s, vy / s
    J[..., PHI, 3], J[..., PHI, 4] = -vy / s ** 2, vx / s ** 2
    P = J @ Pcv @ np.swapaxes(J, -1, -2)
    P[..., W, W] = omega_var
    vi = np.array([2, 5])
    xv = xcv[..., vi].copy()
    Pv = Pcv[..., vi[:, None], vi].copy()
    return x, 0.5 * (P + np.swapaxes(P, -1, -2)), xv, 0.5 * (Pv + np.swapaxes(Pv, -1, -2))
