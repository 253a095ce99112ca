"""link.swarm: Algorithm 1 behaves as the paper's model says, batched == single, seeded."""
from __future__ import annotations

import numpy as np
import pytest

from link.swarm import Swarm, SwarmConfig, desired_velocity, init_state, rollout, step

AREA_CENTRE = np.array([250.0, 250.0])


def _heading_change(v):
    """|Δφ| per step, wrapped to [0, pi]; v: (B, T, L, 3)."""
    phi = np.arctan2(v[..., 1], v[..., 0])
    return np.abs(np.angle(np.exp(1j * np.diff(phi, axis=1))))


@pytest.mark.parametrize("dims", [2, 3])
@pytest.mark.parametrize("wrap", [True, False])
def test_speed_altitude_and_turn_limit(dims, wrap):
    cfg = SwarmConfig(dims=dims, wrap_heading=wrap)
    s0 = init_state(cfg, range(20))
    p, v = rollout(cfg, s0, 600)  # 60 s
    assert np.allclose(np.linalg.norm(v, axis=-1), cfg.v_max_m_s, rtol=0, atol=1e-9)
    assert np.all(v[..., 2] == 0)
    assert np.all(p[..., 2] == p[:, :1, :, 2])  # altitude never changes after the start
    if dims == 2:
        assert np.all(p[..., 2] == cfg.alt_2d_m)
    else:
        assert np.all((p[:, 0, :, 2] >= cfg.z_min_m) & (p[:, 0, :, 2] <= cfg.z_max_m))
        assert np.ptp(p[:, 0, :, 2]) > 10  # altitudes really are spread in 3D
    dphi = _heading_change(v)
    assert np.max(dphi) <= cfg.theta_max_rad + 1e-9
    # The turn limit binds on most steps (REFERENCE.md: about 93%).
    assert 0.85 < np.mean(dphi > 0.999 * cfg.theta_max_rad) < 0.98
    assert np.allclose(np.diff(p, axis=1), v[:, 1:] * cfg.dt_s, atol=1e-9)


def test_repulsion_pushes_close_pairs_apart(rng):
    cfg = SwarmConfig(n_uavs=2, dims=2)
    for _ in range(200):
        p = np.zeros((1, 2, 3))
        p[0, 0, :2] = rng.uniform(0, 500, 2)
        p[0, 1, :2] = p[0, 0, :2] + rng.uniform(-200, 200, 2)
        v = np.zeros((1, 2, 3))
        v[0, :, :2] = rng.normal(size=(2, 2))
        d = p[0, 0] - p[0, 1]
        f = desired_velocity(cfg, p, v) - v  # the zone forces
        if np.linalg.norm(d) < cfg.r_rep_m:
            assert np.allclose(f[0, 0], d) and np.allclose(f[0, 1], -d)  # along u_i - u_j: apart
    # Dynamically: two UAVs 20 m apart flying the same way separate.
    s = init_state(cfg, [0])
    s.p_m[0, :, :2] = [[200.0, 250.0], [220.0, 250.0]]
    s.v_m_s[0, :, :2] = [[0.0, 20.0], [0.0, 20.0]]
    d0 = np.linalg.norm(s.p_m[0, 0] - s.p_m[0, 1])
    for _ in range(30):
        s = step(cfg, s)
    assert np.linalg.norm(s.p_m[0, 0] - s.p_m[0, 1]) > d0 + 20


def test_attraction_pulls_far_pairs_together():
    cfg = SwarmConfig(n_uavs=2, dims=2)
    p = np.zeros((1, 2, 3))
    p[0, 1, 0] = 400.0  # between r_rep (300) and r_att (500)
    v = np.zeros((1, 2, 3))
    f = desired_velocity(cfg, p, v)
    assert f[0, 0, 0] > 0 and f[0, 1, 0] < 0


def test_wrapped_swarm_stays_over_the_area_over_100_seeds():
    cfg = SwarmConfig()
    p, _ = rollout(cfg, init_state(cfg, range(1000, 1100)), 1200, include_start=False)  # 120 s
    dist = np.linalg.norm(p[:, -1, :, :2] - AREA_CENTRE, axis=-1)
    assert np.median(dist) < 500.0


def test_literal_heading_drifts_east():
    cfg = SwarmConfig(wrap_heading=False)
    p, _ = rollout(cfg, init_state(cfg, range(1000, 1100)), 1200)
    east_m_s = (p[:, -1, :, 0].mean(1) - p[:, 200, :, 0].mean(1)) / 100.0  # 20 s .. 120 s
    north_m_s = (p[:, -1, :, 1].mean(1) - p[:, 200, :, 1].mean(1)) / 100.0
    assert np.mean(east_m_s > 5.0) > 0.9
    assert np.median(east_m_s) > 12.0 and abs(np.median(north_m_s)) < 3.0
    assert np.median(np.linalg.norm(p[:, -1, :, :2] - AREA_CENTRE, axis=-1)) > 1500.0


@pytest.mark.parametrize("dims", [2, 3])
def test_batched_equals_single(dims):
    cfg = SwarmConfig(n_uavs=5, dims=dims)
    seeds = [3, 17, 99, 123456]
    pb, vb = rollout(cfg, init_state(cfg, seeds), 300)
    for b, s in enumerate(seeds):
        ps, vs = rollout(cfg, init_state(cfg, [s]), 300)
        np.testing.assert_allclose(pb[b], ps[0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(vb[b], vs[0], rtol=0, atol=1e-9)
    live = Swarm(cfg, seeds[1])
    for _ in range(300):
        live.step()
    np.testing.assert_allclose(live.p_m, pb[1, -1], rtol=0, atol=1e-9)
    assert live.t_s == pytest.approx(30.0)


def test_seeded_and_reproducible():
    cfg = SwarmConfig()
    a, _ = rollout(cfg, init_state(cfg, [7]), 50)
    b, _ = rollout(cfg, init_state(cfg, [7]), 50)
    c, _ = rollout(cfg, init_state(cfg, [8]), 50)
    assert np.array_equal(a, b) and not np.allclose(a, c)


def test_every_parameter_is_used():
    base = SwarmConfig(n_uavs=6)
    s0 = init_state(base, [1])
    p0, _ = rollout(base, s0, 100)
    for kw in [dict(v_max_m_s=10.0), dict(theta_max_rad=0.1), dict(r_rep_m=50.0), dict(r_ori_m=400.0),
               dict(r_att_m=2000.0), dict(dt_s=0.05), dict(wrap_heading=False)]:
        cfg = base.with_(**kw)
        p, _ = rollout(cfg, init_state(cfg, [1]), 100)
        assert not np.allclose(p, p0), kw
    big = base.with_(area_m=5000.0, z_min_m=500.0, z_max_m=600.0)
    s = init_state(big, [1])
    assert s.p_m[0, :, :2].max() > 500 and s.p_m[0, :, 2].min() >= 500


@pytest.mark.parametrize("kw, word", [
    (dict(n_uavs=0), "n_uavs"), (dict(dims=4), "dims"), (dict(v_max_m_s=0), "v_max"), (dict(dt_s=-1), "dt_s"),
    (dict(theta_max_rad=4.0), "theta_max"), (dict(r_rep_m=-1), "radii"), (dict(z_min_m=200.0), "z_min"),
    (dict(area_m=0), "area"),
])
def test_bad_config_is_a_value_error(kw, word):
    with pytest.raises(ValueError, match=word):
        SwarmConfig(**kw)
