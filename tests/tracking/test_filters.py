"""The vectorised filter core against filterpy's own procedural predict/update, and the
motion model's Jacobian against finite differences."""
from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import predict as fp_predict
from filterpy.kalman import update as fp_update

from tracking import filters as fl
from tracking import motion as mo
from tracking.config import TrackerConfig


def _random_ct(rng, n):
    x = np.zeros((n, mo.NX))
    x[:, [mo.X, mo.Y]] = rng.uniform(0, 500, (n, 2))
    x[:, mo.S] = rng.uniform(15, 25, n)
    x[:, mo.PHI] = rng.uniform(-10, 10, n)
    x[:, mo.W] = rng.choice([0.0, 1e-6, 0.3, -0.3, 0.05], n)
    A = rng.normal(size=(n, mo.NX, mo.NX))
    P = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(mo.NX)
    return x, P


def test_ct_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    x, _ = _random_ct(rng, 10)
    for dt in (0.1, 0.7):
        _, F = mo.ct_transition(x, dt)
        for j in range(mo.NX):
            h = 1e-6
            xp, xm = x.copy(), x.copy()
            xp[:, j] += h
            xm[:, j] -= h
            num = (mo.ct_transition(xp, dt)[0] - mo.ct_transition(xm, dt)[0]) / (2 * h)
            np.testing.assert_allclose(F[:, :, j], num, atol=2e-6)


def test_ct_covers_a_circle():
    """A held turn at 0.3 rad/s for 2 pi / 0.3 s comes back to its start."""
    x = np.array([100.0, 200.0, 20.0, 0.3, 0.3])
    T = 2 * np.pi / 0.3
    xn, _ = mo.ct_transition(x, T / 7)
    for _ in range(6):
        xn, _ = mo.ct_transition(xn, T / 7)
    np.testing.assert_allclose(xn[[mo.X, mo.Y]], x[[mo.X, mo.Y]], atol=1e-9)
    assert np.linalg.norm(mo.ct_transition(x, T / 2)[0][:2] - x[:2]) == pytest.approx(2 * 20 / 0.3)


def test_ekf_step_matches_filterpy_procedural():
    """P = F P Fᵀ + Q as filterpy.kalman.predict; the update as filterpy.kalman.update
    (Joseph form) with z shaped (2, 1)."""
    cfg = TrackerConfig()
    rng = np.random.default_rng(1)
    x, P = _random_ct(rng, 6)
    dt = 0.13
    xn, F = mo.ct_transition(x, dt)
    Q = mo.ct_process_noise(cfg, dt)
    H = np.zeros((2, mo.NX))
    H[[0, 1], [mo.X, mo.Y]] = 1.0
    R = cfg.sigma_m ** 2 * np.eye(2)
    z = xn[:, [mo.X, mo.Y]] + rng.normal(0, 5, (6, 2))
    Pn = F @ P @ np.swapaxes(F, 1, 2) + Q
    xu, Pu, _ = fl.kalman_update(xn, Pn, z, R, fl._HIDX)
    for i in range(6):
        _, P_ref = fp_predict(x[i][:, None], P[i], F[i], Q)
        np.testing.assert_allclose(Pn[i], P_ref, rtol=1e-12, atol=1e-12)
        x_ref, P_ref2 = fp_update(xn[i][:, None], P_ref, z[i][:, None], R, H)
        assert x_ref.shape == (mo.NX, 1)
        np.testing.assert_allclose(xu[i], x_ref[:, 0], rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(Pu[i], P_ref2, rtol=1e-9, atol=1e-10)


def test_vertical_step_matches_filterpy_procedural():
    cfg = TrackerConfig()
    rng = np.random.default_rng(4)
    xv = np.column_stack([rng.uniform(50, 150, 5), rng.normal(0, 1, 5)])
    Pv = np.broadcast_to(np.array([[4.0, 0.5], [0.5, 1.0]]), (5, 2, 2)).copy()
    dt = rng.uniform(0.05, 0.5, 5)
    z = np.column_stack([np.zeros((5, 2)), xv[:, 0] + rng.normal(0, 5, 5)])
    xp, Pp = fl.vert_predict(cfg, xv, Pv, dt)
    xu, Pu = fl.vert_update(cfg, xp, Pp, z)
    for i in range(5):
        F, Q = mo.vert_transition(dt[i]), mo.vert_process_noise(cfg.q_vz_m2_s3, dt[i])
        xr, Pr = fp_predict(xv[i][:, None], Pv[i], F, Q)
        xr, Pr = fp_update(xr, Pr, z[i, 2:][:, None], np.array([[cfg.sigma_m ** 2]]), np.array([[1.0, 0.0]]))
        np.testing.assert_allclose(xu[i], xr[:, 0], atol=1e-10)
        np.testing.assert_allclose(Pu[i], Pr, atol=1e-10)


def test_cv_step_matches_filterpy_procedural():
    cfg = TrackerConfig()
    rng = np.random.default_rng(2)
    x, P = fl.cv_start(cfg, rng.uniform(0, 500, (4, 3)))
    dt = np.full(4, 0.1)
    z = rng.uniform(0, 500, (4, 3))
    xp, Pp = fl.cv_predict(cfg, x, P, dt)
    xu, Pu = fl.cv_update(cfg, xp, Pp, z)
    F = mo.cv_transition(0.1)
    Q = mo.cv_process_noise(cfg.q_cv_m2_s3, 0.1)
    H = np.hstack([np.eye(3), np.zeros((3, 3))])
    for i in range(4):
        xr, Pr = fp_predict(x[i][:, None], P[i], F, Q)
        xr, Pr = fp_update(xr, Pr, z[i][:, None], cfg.sigma_m ** 2 * np.eye(3), H)
        np.testing.assert_allclose(xu[i], xr[:, 0], atol=1e-9)
        np.testing.assert_allclose(Pu[i], Pr, atol=1e-9)


@pytest.mark.parametrize("swarm_aware, maneuver, M", [(False, False, 3), (True, False, 4), (False, True, 4),
                                                     (True, True, 5)])
def test_mode_transition_rows_sum_to_one_and_identity_at_zero(swarm_aware, maneuver, M):
    cfg = TrackerConfig(swarm_aware=swarm_aware, maneuver_mode=maneuver)
    assert fl.n_modes(cfg) == M
    T = fl.mode_transition(cfg, np.array([0.0, 0.1, 5.0]))
    assert T.shape == (3, M, M)
    np.testing.assert_allclose(T.sum(axis=-1), 1.0)
    np.testing.assert_allclose(T[0], np.eye(M))
    assert T[2, 1, 2] > T[1, 1, 2] > 0
    if swarm_aware:   # leaving any mode mostly goes to the steered one, which is left slowly
        leave = 1.0 - np.diag(T[1])[:3]
        np.testing.assert_allclose(T[1, :3, fl.STEERED], cfg.p_to_steer * leave)
        assert T[1, fl.STEERED, fl.STEERED] > T[1, 1, 1]


def test_covariance_conversions_are_symmetric_positive_definite():
    rng = np.random.default_rng(3)
    x, P = _random_ct(rng, 20)
    xv = np.column_stack([rng.uniform(50, 150, 20), rng.normal(0, 0.1, 20)])
    Pv = np.broadcast_to(np.array([[2.0, 0.1], [0.1, 0.5]]), (20, 2, 2))
    pv, C = mo.ct_to_pv(x, P, xv, Pv)
    np.testing.assert_allclose(pv[:, 3], x[:, mo.S] * np.cos(x[:, mo.PHI]))
    np.testing.assert_allclose(pv[:, [2, 5]], xv)
    np.testing.assert_array_equal(C, np.swapaxes(C, 1, 2))
    assert np.all(np.linalg.eigvalsh(C) > 0)
    xc, Pc, xv2, Pv2 = mo.cv_to_ct(pv, C, 0.1)
    np.testing.assert_allclose(xc[:, [mo.X, mo.Y, mo.S]], x[:, [mo.X, mo.Y, mo.S]])
    np.testing.assert_allclose(np.cos(xc[:, mo.PHI] - x[:, mo.PHI]), 1.0)
    np.testing.assert_allclose(xv2, xv)
    assert np.all(np.linalg.eigvalsh(Pc) > 0)
