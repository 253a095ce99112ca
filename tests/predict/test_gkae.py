import numpy as np
import torch

from predict.gkae import GKAE, PAPER_SIZES, DenseSAGE, GkaeConfig, GraphEncoder
from predict.metrics import summarise
from predict.registry import get_predictor


def _graph(B=5, L=4, F=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, L, F, generator=g)
    a = (torch.rand(B, L, L, generator=g) > 0.4).float()
    a = torch.maximum(a, a.transpose(1, 2)) * (1 - torch.eye(L))
    return x, a


def test_sage_encoder_is_permutation_equivariant():
    torch.manual_seed(0)
    enc = GraphEncoder(6, 8)
    x, a = _graph()
    perm = torch.tensor([2, 0, 3, 1])
    h = enc(x, a)
    hp = enc(x[:, perm], a[:, perm][:, :, perm])
    torch.testing.assert_close(hp, h[:, perm])


def test_dense_sage_mean_matches_loop():
    torch.manual_seed(1)
    layer = DenseSAGE(6, 3)
    x, a = _graph(B=1)
    out = layer(x, a)[0]
    for i in range(4):
        nb = a[0, i].nonzero().flatten()
        mean = x[0, nb].mean(0) if len(nb) else torch.zeros(6)
        ref = layer.lin_self(x[0, i]) + layer.lin_neigh(mean)
        torch.testing.assert_close(out[i], ref)


def test_shapes_and_paper_size():
    m = GKAE(GkaeConfig(n_uavs=4, in_features=6, out_dims=3, **PAPER_SIZES))
    x, a = _graph()
    y = m(x, a, 30, steps=torch.tensor([1, 10, 30]))
    assert y.shape == (5, 3, 4, 3)
    n = sum(p.numel() for p in m.parameters())
    assert 1000 < n < 3000  # the paper's "about 2K"
    zs = m.advance(torch.ones(2, 8), 3)
    torch.testing.assert_close(zs[:, 2], zs[:, 1] @ m.koopman_matrix().t())
    with torch.no_grad():
        m.K.mul_(5.0)
    assert torch.linalg.matrix_norm(m.koopman_matrix(), 2) <= 1.0 + 1e-5
    assert torch.isfinite(m.advance(torch.ones(2, 8), 100)).all()


def test_tiny_gkae_trains_and_beats_cv(tiny_ckpt, test_set3):
    path, ck = tiny_ckpt
    assert ck["epochs_by_phase"][0] >= 1 and ck["epochs_by_phase"][1] >= 1 and ck["epochs_by_phase"][2] >= 1
    g = get_predictor("gkae_l4", 4, 3, checkpoint=path)
    es = test_set3
    H = 20
    fut = es.future_p[:, :, :H]
    e_g = summarise(g.predict_batch(es.hist_p, es.hist_v, H), fut)["eps_mean_m2"]
    e_cv = summarise(get_predictor("cv").predict_batch(es.hist_p, es.hist_v, H), fut)["eps_mean_m2"]
    assert e_g < e_cv
    assert np.isfinite(ck["best_val_eps_m2"])
