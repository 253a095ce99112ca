"""tracking.batch.track_runs: shapes, validation, and parity with the filterpy reference."""
from __future__ import annotations

import numpy as np
import pytest

from tracking import steering
from tracking.batch import track_runs
from tracking.config import TrackerConfig
from tracking.reference import FilterpyTrackFilter


def test_shapes_and_reproducible(scene_small):
    p, _ = scene_small
    a = track_runs(p, 0.1, 5.0, seed=1, return_cov=True)
    b = track_runs(p, 0.1, 5.0, seed=1)
    c = track_runs(p, 0.1, 5.0, seed=2)
    assert a.p_enu_m.shape == a.v_enu_m_s.shape == p.shape
    assert a.cov.shape == p.shape[:3] + (6, 6)
    assert b.cov is None
    np.testing.assert_array_equal(a.p_enu_m, b.p_enu_m)
    assert not np.allclose(a.p_enu_m, c.p_enu_m)
    # noise really has the asked std, and covariances stay symmetric positive definite
    assert abs(np.std(a.z_enu_m - p) - 5.0) < 0.1
    np.testing.assert_allclose(a.cov, np.swapaxes(a.cov, -1, -2), atol=1e-9)
    assert np.all(np.linalg.eigvalsh(a.cov) > 0)


@pytest.mark.parametrize("swarm_aware", [False, True])
def test_parity_with_filterpy_reference(scene_small, swarm_aware):
    """Every (run, UAV) of the batch equals the filterpy-object filter fed the same reports
    (and, swarm-aware, the same steering input: the Couzin rule on the batch's estimates of
    the run at the previous sample)."""
    p, _ = scene_small
    cfg = TrackerConfig(swarm_aware=swarm_aware)
    r = track_runs(p[:, :120], 0.1, 5.0, seed=3, cfg=cfg, return_cov=True)
    worst = 0.0
    for b in range(p.shape[0]):
        for u in range(p.shape[2]):
            f = None
            for k in range(120):
                z = r.z_enu_m[b, k, u]
                if f is None:
                    f = FilterpyTrackFilter(cfg, z)
                else:
                    pv = np.concatenate([r.p_enu_m[b, k - 1], r.v_enu_m_s[b, k - 1]], axis=-1)
                    phi, var = steering.steer_inputs(cfg, pv[None], r.cov[b, k - 1][None])
                    f.update(z, 0.1, (phi[0, u], var[0, u]) if swarm_aware else None)
                pv, C = f.estimate()
                worst = max(worst, np.abs(pv[:3] - r.p_enu_m[b, k, u]).max(),
                            np.abs(pv[3:] - r.v_enu_m_s[b, k, u]).max(),
                            np.abs(C - r.cov[b, k, u]).max(),
                            np.abs(f.mode_prob - r.mode_prob[b, k, u]).max())
    assert worst < 1e-8


def test_swarm_aware_steering_changes_the_estimates(scene_small):
    """The steered mode is really used: the two settings give different tracks (same noise)."""
    p, _ = scene_small
    a = track_runs(p[:, :120], 0.1, 5.0, seed=3, cfg=TrackerConfig(swarm_aware=True))
    b = track_runs(p[:, :120], 0.1, 5.0, seed=3, cfg=TrackerConfig(swarm_aware=False))
    np.testing.assert_array_equal(a.z_enu_m, b.z_enu_m)
    assert np.abs(a.v_enu_m_s[:, 20:] - b.v_enu_m_s[:, 20:]).max() > 0.1


@pytest.mark.parametrize("bad, match", [
    (np.zeros((2, 3, 3)), "shape"),
    (np.zeros((1, 0, 2, 3)), "at least one"),
    (np.full((1, 2, 2, 3), np.nan), "finite"),
])
def test_rejects_bad_positions(bad, match):
    with pytest.raises(ValueError, match=match):
        track_runs(bad, 0.1, 5.0, seed=0)


def test_rejects_bad_dt_and_sigma(scene_small):
    p, _ = scene_small
    with pytest.raises(ValueError, match="dt_s"):
        track_runs(p, 0.0, 5.0, seed=0)
    with pytest.raises(ValueError, match="sigma_m"):
        track_runs(p, 0.1, -1.0, seed=0)
