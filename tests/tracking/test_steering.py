"""The swarm-aware motion model (tracking/steering.py): the Couzin rule on track estimates
against link.swarm's own, and the steered turn-rate stage against sampling."""
from __future__ import annotations

import numpy as np
import pytest

from link.swarm import SwarmConfig, desired_velocity, step
from tracking import motion as mo
from tracking import steering
from tracking.config import TrackerConfig

OMEGA = np.pi / 10
DT = 0.1


def _pv_cov(p, v, var):
    pv = np.concatenate([p, v], axis=-1)
    C = np.broadcast_to(var * np.eye(6), pv.shape[:-1] + (6, 6)).copy()
    return pv, C


@pytest.mark.parametrize("dims", [2, 3])
def test_certain_estimates_give_the_swarms_own_desired_heading(scene_small, dims):
    """With (near) exact estimates phi_des is link.swarm.desired_velocity's heading and its
    variance is tiny; every run of a batch is its own swarm."""
    p, v = scene_small
    scfg = SwarmConfig(dims=dims)
    cfg = TrackerConfig(swarm_dims=dims)
    for k in (0, 57, 133):
        pk, vk = p[:, k], v[:, k]
        want = desired_velocity(scfg, pk, vk)
        pv, C = _pv_cov(pk, vk, 1e-8)
        phi, var = steering.steer_inputs(cfg, pv, C)
        np.testing.assert_allclose(np.cos(phi - np.arctan2(want[..., 1], want[..., 0])), 1.0, atol=1e-12)
        assert np.all(var < 1e-6)


def test_tracks_between_zones_get_a_wide_desired_heading():
    """Two UAVs 300 m apart (the repulsion radius) with 3 m position errors: the zone is a
    coin flip, so phi_des is uncertain; 100 m farther it is sure again."""
    cfg = TrackerConfig()
    v = np.array([[[20.0, 0, 0], [-20.0, 0, 0]]])
    var = []
    for gap in (300.0, 400.0):
        p = np.array([[[0.0, 0, 100], [0.0, gap, 100]]])
        pv, C = _pv_cov(p, v, 9.0)
        var.append(steering.steer_inputs(cfg, pv, C)[1][0, 0])
    assert var[0] > 0.3 > 1e-3 > var[1]


def test_steer_among_extrapolates_neighbours_to_the_tracks_time():
    """A neighbour last updated 0.5 s earlier counts where it is now (constant velocity)."""
    cfg = TrackerConfig()
    p = np.array([[0.0, 0, 100], [0.0, 250, 100], [0.0, 240, 100]])
    v = np.array([[20.0, 0, 0], [0, 20.0, 0], [0, 20.0, 0]])
    pv, C = _pv_cov(p, v, 1e-6)
    member = np.array([True, True, False])            # slot 2 is not in the swarm
    t = np.array([1.0, 1.0, 1.0])
    phi_now, _ = steering.steer_among(cfg, pv, C, t, member, [0])
    # neighbour at (0, 250): inside repulsion, v_des = v + (u_0 - u_1) points away (south-east)
    np.testing.assert_allclose(phi_now, np.arctan2(-250.0, 20.0))
    t_late = np.array([1.5, 1.0, 1.0])
    phi_late, _ = steering.steer_among(cfg, pv, C, t_late, member, [0])
    np.testing.assert_allclose(phi_late, np.arctan2(-260.0, 20.0))
    _, var_now = steering.steer_among(cfg, pv, C, t, member, [1])
    _, var_late = steering.steer_among(cfg, pv, C, np.array([1.0, 1.5, 1.0]), member, [1])
    assert var_late > var_now      # an older neighbour is less certain


def _stage(m_rad, var_phi, var_des, phi=0.3, sigma=0.0):
    x = np.array([[100.0, 50.0, 20.0, phi, 0.05]])
    c = np.sqrt(var_phi)
    A = np.array([[4.0, 0.3, 0.0, 0.5 * c, 0.0], [0.3, 4.0, 0.0, -0.8 * c, 0.0], [0.0, 0.0, 0.04, 0.0, 0.0],
                  [0.5 * c, -0.8 * c, 0.0, var_phi, 0.02 * c], [0.0, 0.0, 0.0, 0.02 * c, 0.01]])
    assert np.all(np.linalg.eigvalsh(A) > 0)
    xs, Ps = steering.steer_turn_rate(x.copy(), A[None].copy(), np.array([phi + m_rad]),
                                      np.array([var_des]), np.array([DT]), OMEGA, sigma)
    return x[0], A, xs[0], Ps[0]


def test_steered_stage_saturates_tracks_and_stays_positive_definite():
    a = OMEGA * DT
    _, _, xs, Ps = _stage(1.0, 1e-4, 1e-4)           # far to the left: full left turn, sure
    assert xs[mo.W] == pytest.approx(OMEGA, rel=1e-9) and Ps[mo.W, mo.W] < 1e-9
    _, _, xs, Ps = _stage(-1.0 + 2 * np.pi, 1e-4, 1e-4)   # heading difference is wrapped
    assert xs[mo.W] == pytest.approx(-OMEGA, rel=1e-9)
    x0, P0, xs, Ps = _stage(0.4 * a, 1e-6, 1e-8)     # inside the limit: the heading goes onto phi_des
    xn, F = mo.ct_transition(xs, DT)
    Pn = F @ Ps @ F.T
    assert xn[mo.PHI] == pytest.approx(x0[mo.PHI] + 0.4 * a, abs=1e-9)
    assert Pn[mo.PHI, mo.PHI] < 0.05 * P0[mo.PHI, mo.PHI]
    for m in (0.0, 0.9 * a, 3 * a, np.pi - 0.01):
        for var in (1e-6, 1e-3, 0.3):
            _, _, _, Ps = _stage(m, var, var, sigma=TrackerConfig().sigma_steer_rad_s)
            assert np.all(np.linalg.eigvalsh(Ps) > 0)


@pytest.mark.parametrize("m, var_phi, var_des", [(0.02, 1e-3, 4e-4), (np.pi - 0.01, 1e-4, 1e-3),
                                                  (-0.05, 4e-4, 1e-2), (0.5, 0.3, 0.3)])
def test_steered_stage_matches_sampling(m, var_phi, var_des):
    """Mean, variance and covariance with the heading of the turn rate equal those of
    clip(wrap(phi_des - phi), +/- omega dt) / dt over samples of phi and phi_des."""
    x0, P0, xs, Ps = _stage(m, var_phi, var_des)
    rng = np.random.default_rng(0)
    n = 400_000
    phi = x0[mo.PHI] + np.sqrt(var_phi) * rng.standard_normal(n)
    des = x0[mo.PHI] + m + np.sqrt(var_des) * rng.standard_normal(n)
    e = np.pi - np.mod(np.pi - (des - phi), 2 * np.pi)
    w = np.clip(e, -OMEGA * DT, OMEGA * DT) / DT
    tol = 4 * np.std(w) / np.sqrt(n) + 1e-6
    assert xs[mo.W] == pytest.approx(w.mean(), abs=tol)
    assert Ps[mo.W, mo.W] == pytest.approx(w.var(), rel=0.02, abs=1e-6)
    assert Ps[mo.W, mo.PHI] == pytest.approx(np.cov(w, phi)[0, 1], rel=0.05, abs=2e-5)


def test_steered_prediction_follows_the_swarm_step():
    """The stage plus the CT prediction lands the heading where link.swarm.step turns it."""
    scfg = SwarmConfig(n_uavs=4)
    rng = np.random.default_rng(5)
    from link.swarm import init_state
    st = init_state(scfg, [7])
    for _ in range(40):
        st = step(scfg, st)
    nxt = step(scfg, st)
    cfg = TrackerConfig()
    pv, C = _pv_cov(st.p_m, st.v_m_s, 1e-8)
    phi_des, var_des = steering.steer_inputs(cfg, pv, C)
    x = np.zeros((4, mo.NX))
    x[:, mo.X], x[:, mo.Y] = st.p_m[0, :, 0], st.p_m[0, :, 1]
    x[:, mo.S] = 20.0
    x[:, mo.PHI] = np.arctan2(st.v_m_s[0, :, 1], st.v_m_s[0, :, 0]) + 2 * np.pi * rng.integers(-2, 3, 4)
    P = np.broadcast_to(1e-8 * np.eye(mo.NX), (4, mo.NX, mo.NX)).copy()
    xs, _ = steering.steer_turn_rate(x, P, phi_des[0], var_des[0], np.full(4, scfg.dt_s), OMEGA, 0.0)
    xn, _ = mo.ct_transition(xs, scfg.dt_s)
    want = np.arctan2(nxt.v_m_s[0, :, 1], nxt.v_m_s[0, :, 0])
    np.testing.assert_allclose(np.cos(xn[:, mo.PHI] - want), 1.0, atol=1e-9)


def test_swarm_config_validation():
    with pytest.raises(ValueError, match="swarm_dims"):
        TrackerConfig(swarm_dims=4)
    with pytest.raises(ValueError, match="r_rep_m"):
        TrackerConfig(r_rep_m=-1.0)
    with pytest.raises(ValueError, match="p_to_steer"):
        TrackerConfig(p_to_steer=1.5)
    with pytest.raises(ValueError, match="tau_steer_s"):
        TrackerConfig(tau_steer_s=0.0)
