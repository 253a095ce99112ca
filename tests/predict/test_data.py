import numpy as np
import pytest

from link.swarm import SwarmConfig, init_state, rollout
from predict.data import VAL_SEED0, make_eval_set, split_seeds


def test_shapes_and_alignment(cfg3):
    es = make_eval_set(cfg3, [3, 4, 5], sigma_m=5.0, horizon_steps=30, window_steps=8, windows_per_run=2,
                       track_future_steps=4)
    assert es.hist_p.shape == es.hist_v.shape == (6, 8, 4, 3)
    assert es.true_p0.shape == es.true_v0.shape == (6, 4, 3)
    assert es.future_p.shape == (6, 4, 30, 3)
    assert es.track_future_p.shape == (6, 4, 4, 3)
    # the truth matches an independent rollout of the same seed at the window's start time
    k0 = int(round(es.t0_s[0] / cfg3.dt_s))
    p, _ = rollout(cfg3, init_state(cfg3, [3]), k0 + 30)
    np.testing.assert_allclose(es.true_p0[0], p[0, k0])
    np.testing.assert_allclose(es.future_p[0, :, 29], p[0, k0 + 30])
    # tracked inputs are noisy but close (sigma = 5 m)
    err = np.linalg.norm(es.hist_p[:, -1] - es.true_p0, axis=-1)
    assert 0.1 < err.mean() < 15.0


def test_truth_inputs_are_exact(cfg3):
    es = make_eval_set(cfg3, [7], horizon_steps=5, truth_inputs=True)
    np.testing.assert_allclose(es.hist_p[:, -1], es.true_p0)
    np.testing.assert_allclose(es.hist_v[:, -1], es.true_v0)


def test_deterministic_and_disjoint_splits(cfg3):
    a = make_eval_set(cfg3, split_seeds("val", 3), horizon_steps=5)
    b = make_eval_set(cfg3, split_seeds("val", 3), horizon_steps=5)
    np.testing.assert_array_equal(a.hist_p, b.hist_p)
    tr, va, te = (set(split_seeds(s, 100_000, 9)) | set(split_seeds(s, 100_000, 0)) for s in ("train", "val", "test"))
    assert not (tr & va) and not (tr & te) and not (va & te)
    assert split_seeds("val", 2)[0] == VAL_SEED0


@pytest.mark.parametrize("kw", [dict(sigma_m=-1), dict(horizon_steps=0), dict(t0_range_s=(0.1, 2)), dict(seeds=[])])
def test_bad_arguments(kw, cfg3):
    seeds = kw.pop("seeds", [1])
    with pytest.raises(ValueError):
        make_eval_set(cfg3, seeds, **kw)


def test_bad_split():
    with pytest.raises(ValueError, match="split"):
        split_seeds("holdout", 3)
    with pytest.raises(ValueError, match="n_runs"):
        split_seeds("train", 0)


def test_2d_altitude_fixed():
    cfg = SwarmConfig(n_uavs=3, dims=2)
    es = make_eval_set(cfg, [1, 2], horizon_steps=10)
    assert np.allclose(es.future_p[..., 2], cfg.alt_2d_m)
