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


def test_fine_tune_from_a_checkpoint_starts_from_its_weights_and_never_ends_worse(tmp_path, monkeypatch):
    monkeypatch.setattr(ga, "_GROUP_RUNS", 4)
    kw = dict(train_runs=12, windows_per_run=2, horizon_steps=20, val_runs=8, progress=False)
    ck = ga.train_any(minutes=0.3, epochs=1, **kw)
    path = save_checkpoint(ck, tmp_path / "gkae_any.pt")
    # a learning rate of ~0: the weights returned are the loaded ones (a fresh init would differ)
    still = ga.train_any(minutes=0.3, epochs=1, lr=1e-12, seed=3, init_from=path, mix="small_l",
                         val_swarm_uavs=(2, 4), select_exclude=("near_hover",), **kw)
    for k, v in ck["state_dict"].items():
        torch.testing.assert_close(still["state_dict"][k], v, rtol=0, atol=1e-6)
    for k, v in ck["normalisation"].items():
        np.testing.assert_array_equal(np.asarray(still["normalisation"][k]), np.asarray(v))
    assert still["init_from"]["path"] == str(path)
    assert sorted(still["best_val"]) == ["circles", "near_hover", "swarm_L2", "swarm_L4", "waypoints"]
    assert any(m[0] == "swarm" and m[1] == [1, 3] for m in still["data"]["mix"])
    # the start is epoch 0 of the selection: on the same validation sets the result is no worse
    tuned = ga.train_any(minutes=0.3, epochs=1, seed=4, init_from=path, **kw)
    assert tuned["best_val_score_x_cv"] <= ck["best_val_score_x_cv"] + 1e-9
    with pytest.raises(ValueError, match="mix must be one of"):
        ga.train_any(minutes=0.3, epochs=1, mix="bogus", **kw)
    with pytest.raises(ValueError, match="select_exclude name validation sets"):
        ga.train_any(minutes=0.3, epochs=1, select_exclude=("hover",), **kw)
    with pytest.raises(ValueError, match="select_weights name validation sets"):
        ga.train_any(minutes=0.3, epochs=1, select_weights={"swarm_L7": 2.0}, **kw)
    with pytest.raises(FileNotFoundError):
        ga.train_any(minutes=0.3, epochs=1, init_from=tmp_path / "missing.pt", **kw)
    with pytest.raises(ValueError, match="held-out"):
        ga.mixture_sets(8, 5.0, 20, 2, mix=(("figure_eights", (1, 4), 1.0),))


def test_fine_tune_with_small_l_families_in_the_mix_and_a_weighted_selection(tmp_path, monkeypatch):
    monkeypatch.setattr(ga, "_GROUP_RUNS", 4)
    kw = dict(train_runs=12, windows_per_run=2, horizon_steps=20, val_runs=8, progress=False)
    path = save_checkpoint(ga.train_any(minutes=0.2, epochs=1, **kw), tmp_path / "gkae_any.pt")
    ck = ga.train_any(minutes=0.2, epochs=1, lr=1e-12, seed=5, init_from=path, mix="l2f", val_swarm_uavs=(2, 4),
                      val_family_uavs=(2, 4), select_exclude=("near_hover",), select_weights={"swarm_L2": 2.0}, **kw)
    assert {"circles_L2", "waypoints_L2", "circles", "swarm_L2"} <= set(ck["best_val"])
    assert any(m[0] == "loiter" and m[1] == [2, 3] for m in ck["data"]["mix"])
    assert ck["data"]["select_weights"] == {"swarm_L2": 2.0} and ck["data"]["val_family_uavs"] == [2, 4]
    ratios = {k: v for k, v in ck["best_val"].items() if k != "near_hover"}
    assert np.isfinite(ck["best_val_score_x_cv"]) and all(v > 0 for v in ratios.values())


def test_covert_train_init_from_reaches_the_fine_tune_and_refuses_what_it_cannot_tune(tmp_path, monkeypatch, capsys):
    from covert.cu.cli import main
    monkeypatch.setattr(ga, "_GROUP_RUNS", 4)
    ck = ga.train_any(minutes=0.3, epochs=1, train_runs=8, windows_per_run=2, horizon_steps=20, val_runs=8,
                      progress=False)
    path = save_checkpoint(ck, tmp_path / "gkae_any.pt")
    base = ["train", "--init-from", str(path), "--minutes", "0.3", "--epochs", "1", "--train-runs", "8",
            "--windows-per-run", "2", "--val-runs", "8", "--out", str(tmp_path / "ft.pt")]
    assert main([*base, "--method", "rnn"]) == 2
    assert "apply to the any-L gkae only, not rnn" in capsys.readouterr().err
    # the CLI trains for horizon 100: a horizon-20 checkpoint is refused by train_any itself
    assert main([*base, "--method", "gkae"]) == 2
    assert "is not an any-L GKAE checkpoint" in capsys.readouterr().err
    assert main([*base, "--method", "gkae", "--seeds", "0,1"]) == 2
    assert not (tmp_path / "ft.pt").exists()
