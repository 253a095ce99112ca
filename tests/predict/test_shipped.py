"""The shipped checkpoints: held-out accuracy of the default (any-L) GKAE and the refusals."""
import pytest

from link.swarm import SwarmConfig
from predict.data import make_eval_set, split_seeds
from predict.metrics import summarise
from predict.registry import available, default_checkpoint, get_predictor

RATIO = 0.3  # issue 14's done-when; measured 0.23-0.25 at these L on these seeds (0.25 at L = 2)


@pytest.mark.parametrize("L,dims", [(2, 3), (4, 3), (7, 3), (4, 2)])
def test_shipped_gkae_serves_any_l_and_beats_constant_velocity(L, dims):
    """One checkpoint for every L: 100 held-out test runs (seeds 2 000 000+, block 1 so they
    differ from Table IV's), sigma = 5 m."""
    assert default_checkpoint("gkae", L, dims).name == "gkae_any.pt"
    cfg = SwarmConfig(n_uavs=L, dims=dims)
    es = make_eval_set(cfg, split_seeds("test", 100, seed=1), sigma_m=5.0)
    g = get_predictor("gkae", L, dims)
    e_g = summarise(g.predict_batch(es.hist_p, es.hist_v, 100), es.future_p, dims)["eps_mean_m2"]
    e_cv = summarise(get_predictor("cv").predict_batch(es.hist_p, es.hist_v, 100), es.future_p, dims)["eps_mean_m2"]
    assert e_g <= RATIO * e_cv, (e_g, e_cv)
    assert "gkae" in available(L, dims) and "guard" in available(L, dims)


def test_the_fixed_l_gkae_stays_loadable_and_refuses_other_dims_and_L():
    p = default_checkpoint("gkae_l4", 4, 3)
    assert p.name == "gkae_l4_L4_3d.pt" and "gkae_l4" in available(4, 3) and "gkae_l4" not in available(5, 3)
    assert get_predictor("gkae_l4", 4, 3).n_uavs == 4
    with pytest.raises(ValueError, match="dims=3, not dims=2"):
        get_predictor("gkae_l4", 4, 2, checkpoint=p)
    with pytest.raises(ValueError, match="L=4 UAVs, not L=10"):
        get_predictor("gkae_l4", 10, 3, checkpoint=p)


def test_shipped_checkpoints_are_small():
    for p in default_checkpoint("gkae", 4, 3).parent.glob("*.pt"):
        assert p.stat().st_size < 2_000_000, p
