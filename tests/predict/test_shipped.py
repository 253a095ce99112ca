"""The shipped checkpoints: held-out accuracy of the default GKAE and the refusals."""
import numpy as np
import pytest

from link.swarm import SwarmConfig
from predict.data import make_eval_set, split_seeds
from predict.metrics import summarise
from predict.registry import available, default_checkpoint, get_predictor


@pytest.mark.parametrize("dims", [3, 2])
def test_shipped_gkae_halves_constant_velocity(dims):
    """200 held-out test runs (seeds 2 000 000+, block 1 so they differ from Table IV's), σ = 5 m."""
    assert default_checkpoint("gkae", 4, dims).is_file()
    cfg = SwarmConfig(n_uavs=4, dims=dims)
    es = make_eval_set(cfg, split_seeds("test", 200, seed=1), sigma_m=5.0)
    g = get_predictor("gkae", 4, dims)
    e_g = summarise(g.predict_batch(es.hist_p, es.hist_v, 100), es.future_p, dims)["eps_mean_m2"]
    e_cv = summarise(get_predictor("cv").predict_batch(es.hist_p, es.hist_v, 100), es.future_p, dims)["eps_mean_m2"]
    assert e_g <= 0.5 * e_cv, (e_g, e_cv)
    assert "gkae" in available(4, dims)


def test_shipped_checkpoints_refuse_other_dims_and_L():
    p = default_checkpoint("gkae", 4, 3)
    with pytest.raises(ValueError, match="dims=3, not dims=2"):
        get_predictor("gkae", 4, 2, checkpoint=p)
    with pytest.raises(ValueError, match="L=4 UAVs, not L=10"):
        get_predictor("gkae", 10, 3, checkpoint=p)


def test_shipped_checkpoints_are_small():
    for p in default_checkpoint("gkae", 4, 3).parent.glob("*.pt"):
        assert p.stat().st_size < 2_000_000, p
