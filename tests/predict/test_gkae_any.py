"""The graph Koopman model for any L: shared per-node blocks, and its checkpoint round trip."""
import numpy as np
import pytest
import torch

import predict.gkae_any as ga
from predict.checkpoint import load_predictor, save_checkpoint
from predict.gkae import NodeGKAE, NodeGkaeConfig


def _graph(B, L, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, L, 45, generator=g)
    a = (torch.rand(B, L, L, generator=g) > 0.5).float() * (1 - torch.eye(L))
    a = torch.maximum(a, a.transpose(1, 2))
    r = torch.randn(B, L, L, 3, generator=g)
    return x, a, r - r.transpose(1, 2)


def test_one_set_of_weights_serves_any_l_and_is_permutation_equivariant():
    torch.manual_seed(0)
    m = NodeGKAE(NodeGkaeConfig())
    for L in (1, 3, 9):
        x, a, r = _graph(2, L, L)
        y = m(x, a, r, 20)
        assert y.shape == (2, 21, L, 3) and torch.isfinite(y).all()
        perm = torch.randperm(L)
        yp = m(x[:, perm], a[:, perm][:, :, perm], r[:, perm][:, :, perm], 20)
        torch.testing.assert_close(yp, y[:, :, perm], rtol=1e-4, atol=1e-5)


def test_inference_operator_equals_the_training_recursion():
    """The dense (L·M)² operator used for small graphs without grad is the per-node recursion."""
    torch.manual_seed(1)
    m = NodeGKAE(NodeGkaeConfig())
    with torch.no_grad():
        m.K_nbr.add_(0.3 * torch.randn_like(m.K_nbr))
        m.K_pool.add_(0.3 * torch.randn_like(m.K_pool))
    x, a, r = _graph(3, 5, 2)
    steps = [0, 1, 7, 30]
    with torch.no_grad():
        fast = m(x, a, r, 30, steps=steps)
    slow = m(x, a, r, 30, steps=steps)  # grad enabled: the recursion
    torch.testing.assert_close(fast, slow.detach(), rtol=1e-4, atol=1e-5)
    for k in m.koopman_blocks():
        assert torch.linalg.matrix_norm(k, 2) <= 1.0 + 1e-5


def test_an_isolated_uav_is_not_pulled_by_its_missing_neighbours():
    """Alone (no edges) a UAV's latent moves by K_self only, whatever K_nbr is."""
    torch.manual_seed(2)
    m = NodeGKAE(NodeGkaeConfig(pool=False))
    x, _, r = _graph(1, 1, 3)
    a = torch.zeros(1, 1, 1)
    y0 = m(x, a, r, 10)
    with torch.no_grad():
        m.K_nbr.add_(torch.randn_like(m.K_nbr))
    torch.testing.assert_close(m(x, a, r, 10), y0)


def test_tiny_training_round_trips_and_serves_any_l_and_dims(tmp_path, monkeypatch):
    monkeypatch.setattr(ga, "_GROUP_RUNS", 4)
    ck = ga.train_any(minutes=0.3, epochs=2, train_runs=20, windows_per_run=2, horizon_steps=20, val_runs=8,
                      progress=False)
    assert ck["epochs"] >= 1 and np.isfinite(ck["best_val_score_x_cv"]) and ck["data"]["n_uavs"] == "any"
    path = save_checkpoint(ck, tmp_path / "gkae_any.pt")
    rng = np.random.default_rng(0)
    for L, dims in ((1, 3), (6, 2), (20, 3)):
        pred = load_predictor(path, n_uavs=L, dims=dims)
        hp = rng.uniform(0, 500, (2, 8, L, 3))
        hv = rng.normal(0, 15, (2, 8, L, 3))
        out = pred.predict_batch(hp, hv, 20)
        assert out.shape == (2, L, 20, 3) and np.isfinite(out).all()
        if dims == 2:
            np.testing.assert_allclose(out[..., 2], np.repeat(hp[:, -1, :, None, 2], 20, 2))
    with pytest.raises(ValueError, match="dims must be 2 or 3"):
        load_predictor(path, dims=4)
    with pytest.raises(ValueError, match="horizon_steps must be in 1..20"):
        pred.predict_batch(hp, hv, 50)
