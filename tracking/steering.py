"""The swarm-aware motion model: the Couzin rule (link/swarm.py) applied to the tracked swarm.

Under the paper's Algorithm 1 every UAV turns, each 0.1 s step, towards
  v_des = v_i + sum_{j in rep} (u_i - u_j) + sum_{j in ori} v_j - sum_{j in att} (u_i - u_j)
by at most theta_max (the short way round), so its next turn rate is a function of the JOINT
state of the swarm. A single-target model only sees a turn reversal after it happened (about
1 s of velocity lag); this one predicts it from the other tracks.

Two stages, both vectorised:
  `desired_heading`: from the tracks' current estimates (positions, velocities and their
    variances, per group of tracks that form one swarm) the mean desired heading phi_des and
    its variance. The estimates are uncertain, so each pair's zone is soft (the probability
    that its distance is below each radius), and the spread of v_des across the possible zones
    and position errors becomes the variance of phi_des.
  `steer_turn_rate`: the steered IMM mode's turn-rate stage. The heading error
    e = wrap(phi_des - phi) is Gaussian (phi_des's and the mode's heading variances) and the
    turn per step is y = clip(wrap(e), +/- omega_max dt); the stage sets omega to the
    statistical linearisation of y/dt in phi: its mean, its slope (Stein's lemma, including the
    jumps of the wrap at +/- pi) and the residual variance. Where the turn is saturated with
    certainty this is a held turn at +/- omega_max; where the UAV tracks phi_des it sets the
    heading after the step onto phi_des; near a reversal it is wide.

Units: m, m/s, rad, rad/s, s. Headings from east, counter-clockwise.
"""
from __future__ import annotations

import numpy as np
from scipy.special import ndtr

from tracking import motion as mo

_INV_SQRT_2PI = 1.0 / np.sqrt(2.0 * np.pi)
_MAX_HEADING_VAR = np.pi ** 2      # an uninformative desired heading


def _pdf(z):
    return _INV_SQRT_2PI * np.exp(-0.5 * z * z)


_BELOW_ALL_N = 512


def _below(r, dist, sd):
    """P(dist < r) for each radius of r (K,): K arrays like dist, exact 0/1 far from r."""
    if dist.size * len(r) <= _BELOW_ALL_N:   # few: all radii at once, ndtr everywhere
        z = (np.array(r, float).reshape((-1,) + (1,) * dist.ndim) - dist) / sd
        out = ndtr(z)                        # ndtr(z) == 1.0 exactly for z >= 9
        out[~(z > -9.0)] = 0.0
        for i, ri in enumerate(r):
            if not ri > 0:
                out[i] = 0.0
        return out
    res = []
    for ri in r:                             # many, mostly far: ndtr only where |z| < 9
        if ri <= 0:
            res.append(np.zeros_like(dist))
            continue
        z = (ri - dist) / sd
        out = (z > 0).astype(float)
        soft = np.abs(z) < 9.0
        out[soft] = ndtr(z[soft])
        res.append(out)
    return res


def desired_heading(cfg, p, v, var_p, var_v, pn, vn, var_pn, var_vn, pair):
    """Mean and variance of the Couzin desired heading of tracks i among neighbours j.

    Tracks: p, v (..., Q, 3) ENU position (m) and velocity (m/s) estimates, var_p, var_v
    (..., Q) their per-axis horizontal variances (m^2, (m/s)^2). Neighbours, as seen at each
    track's time: pn, vn (..., Q or 1, M, 3), var_pn, var_vn (..., Q or 1, M); pair (..., Q, M)
    bool: j is a neighbour of i (not i itself, and part of the swarm). Returns phi_des (..., Q)
    rad and var_des (..., Q) rad^2 (at most pi^2).
    """
    k = 3 if cfg.swarm_dims == 3 else 2
    d = p[..., :, None, :] - pn                                    # (..., Q, M, 3): u_i - u_j
    dk = d[..., :k]
    dist = np.sqrt(np.einsum("...c,...c->...", dk, dk))            # (..., Q, M)
    sd = np.sqrt(var_p[..., :, None] + var_pn) + 1e-9              # distance error std, m
    has_ori = cfg.r_ori_m > cfg.r_rep_m
    if has_ori:                                                    # P(dist < r) * pair, each zone
        b_rep, b_ori, b_att = _below((cfg.r_rep_m, cfg.r_ori_m, cfg.r_att_m), dist, sd)
        b_rep *= pair                                              # (fresh arrays: in place)
        b_ori *= pair
        b_att *= pair
        p_rep = b_rep
        p_ori = np.maximum(b_ori - p_rep, 0.0)
        p_att = np.maximum(b_att - p_rep - p_ori, 0.0)
    else:
        b_rep, b_att = _below((cfg.r_rep_m, cfg.r_att_m), dist, sd)
        b_rep *= pair                                              # (fresh arrays: in place)
        b_att *= pair
        p_rep = b_rep
        p_att = np.maximum(b_att - p_rep, 0.0)
    w = p_rep - p_att                                              # E[w_ij]: +1 rep, -1 att
    var_w = p_rep + p_att - w * w                                  # Var[w_ij]
    dh = d[..., :2]
    f = v[..., :2] + np.einsum("...ij,...ijc->...ic", w, dh)
    if has_ori:
        f = f + (p_ori[..., None] * vn[..., :2]).sum(axis=-2)
    f0, f1 = f[..., 0], f[..., 1]
    norm2 = f0 * f0 + f1 * f1
    phi_des = np.arctan2(f1, f0)
    inv = 1.0 / np.sqrt(np.maximum(norm2, 1e-12))
    # spread of v_des across the track's heading: the zones' uncertainty, then the estimates'
    lat = (dh[..., 1] * f0[..., None] - dh[..., 0] * f1[..., None]) * inv[..., None]   # across v_des
    var_perp = np.einsum("...ij,...ij->...i", var_w, lat * lat)
    sw = w.sum(axis=-1)
    var_perp += sw * sw * var_p + np.einsum("...ij,...ij->...i", w * w, var_pn)   # (einsum broadcasts)
    var_perp += var_v
    if has_ori:
        var_perp += (p_ori * p_ori * var_vn).sum(axis=-1)
    var_des = np.minimum(var_perp * inv * inv, _MAX_HEADING_VAR)
    return phi_des, var_des


_ZK = np.array([1.0, -1.0, 0.0, 0.0])[:, None]     # the stage's four bounds a, -a, pi, -pi ...
_ZC = np.array([0.0, 0.0, np.pi, -np.pi])[:, None]  # ... as _ZK * a + _ZC (exact)
_ZK.flags.writeable = _ZC.flags.writeable = False


def steer_turn_rate(x0, P0, phi_des, var_des, dt, omega_max, sigma_rad_s):
    """The steered mode's turn-rate stage on the mixed states, in place.

    x0 (n, 5), P0 (n, 5, 5) horizontal CT states (tracking/motion.py); phi_des, var_des (n,)
    from `desired_heading`; dt (n,) s; omega_max rad/s; sigma_rad_s an extra turn-rate std.
    omega := ybar/dt + G (phi - phi_hat) + noise (see the module docstring)."""
    W, PHI = mo.W, mo.PHI
    dt = np.maximum(dt, 1e-9)
    a = omega_max * dt                                             # largest turn per step, rad
    var_phi = P0[:, PHI, PHI]
    m = phi_des - x0[:, PHI]
    m = np.pi - np.mod(np.pi - m, 2.0 * np.pi)                     # wrapped to (-pi, pi]
    s = np.sqrt(var_des + var_phi) + 1e-12
    Z = (_ZK * a + _ZC - m) / s                                    # rows: (+-a - m)/s, (+-pi - m)/s
    za, zma = Z[0], Z[1]
    Fa, Fma, Fpi, Fmpi = ndtr(Z)
    fz = np.exp(-0.5 * Z * Z)
    fz *= _INV_SQRT_2PI                                            # _pdf(Z)
    fa, fma, fpi, fmpi = fz
    p_c = np.maximum(Fa - Fma, 0.0)                               # |wrap(e)| < a: tracks phi_des
    p_hi = (Fpi - Fa) + Fmpi                                       # turns at +a
    p_lo = (Fma - Fmpi) + (1.0 - Fpi)                              # turns at -a
    dfm = fma - fa
    ss = s * s
    e1 = m * p_c + s * dfm                                         # E[e; centre]
    e2 = (m * m + ss) * p_c + 2.0 * m * s * dfm + ss * (zma * fma - za * fa)
    y = a * (p_hi - p_lo) + e1
    var_y = np.maximum(a * a * (p_hi + p_lo) + e2 - y * y, 0.0)
    dy = p_c - 2.0 * a * (fpi + fmpi) / s                          # E[dy/de] (Stein)
    G = -dy / dt                                                   # d omega / d phi
    resid = np.maximum(var_y - dy * dy * var_phi, 0.0) / (dt * dt)
    x0[:, W] = y / dt
    row = G[:, None] * P0[:, PHI, :]
    P0[:, W, :] = row
    P0[:, :, W] = row
    P0[:, W, W] = G * G * var_phi + resid + sigma_rad_s ** 2
    return x0, P0


def steer_inputs(cfg, pv, C):
    """`desired_heading` within groups of tracks that are each one swarm (all at one time):
    pv (G, L, 6) [p, v] estimates and C (G, L, 6, 6) their covariances (motion.ct_to_pv).
    Returns phi_des, var_des (G, L)."""
    var_p = 0.5 * (C[..., 0, 0] + C[..., 1, 1])
    var_v = 0.5 * (C[..., 3, 3] + C[..., 4, 4])
    L = pv.shape[1]
    pair = np.broadcast_to(~np.eye(L, dtype=bool), pv.shape[:1] + (L, L))
    return desired_heading(cfg, pv[..., :3], pv[..., 3:], var_p, var_v, pv[:, None, :, :3],
                           pv[:, None, :, 3:], var_p[:, None], var_v[:, None], pair)


def steer_among(cfg, pv, C, t_s, member, rows):
    """`desired_heading` for the tracks `rows` (indices, (Q,)) among every member track, each
    neighbour extrapolated at constant velocity from its own time to the row's time (its position
    variance grown by lag^2 times its velocity variance).
    pv (n, 6), C (n, 6, 6), t_s (n,) s: every track's latest estimate and its time; member (n,)
    bool. Returns phi_des, var_des (Q,)."""
    rows = np.asarray(rows, int)
    dg = C.diagonal(axis1=-2, axis2=-1)                            # (n, 6) view
    var_p = 0.5 * (dg[:, 0] + dg[:, 1])
    var_v = 0.5 * (dg[:, 3] + dg[:, 4])
    nb = np.asarray(member).nonzero()[0]
    var_vn = var_v[nb][None]
    p_n, v_n = pv[nb, :3][None], pv[nb, 3:][None]
    lag = t_s[rows][:, None] - t_s[nb][None, :]                    # (Q, M) s
    if lag.any():
        pn = p_n + lag[..., None] * v_n
        var_pn = var_p[nb][None] + lag * lag * var_vn
    else:                                                          # all at one time: (1, M)
        pn, var_pn = p_n, var_p[nb][None]
    pair = nb[None, :] != rows[:, None]
    return desired_heading(cfg, pv[rows, :3], pv[rows, 3:], var_p[rows], var_v[rows], pn,
                           v_n, var_pn, var_vn, pair)
