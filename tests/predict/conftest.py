"""Seeded scenes for the predict tests: small held-out sets and one tiny trained checkpoint."""
from __future__ import annotations

import pytest
import torch

from link.swarm import SwarmConfig
from predict.data import make_eval_set, split_seeds


@pytest.fixture(scope="session", autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def cfg3():
    return SwarmConfig(n_uavs=4, dims=3)


@pytest.fixture(scope="session")
def test_set3(cfg3):
    return make_eval_set(cfg3, split_seeds("test", 48), sigma_m=5.0, horizon_steps=100)


@pytest.fixture(scope="session")
def tiny_ckpt(tmp_path_factory):
    """A GKAE trained for a few seconds on 3D, L=4 (horizon 20 ticks), saved by save_checkpoint."""
    from predict.checkpoint import save_checkpoint
    from predict.train import train

    ck = train("gkae_l4", dims=3, n_uavs=4, minutes=0.25, epochs=12, train_runs=96, windows_per_run=8,
               val_runs=32, horizon_steps=20, batch_size=64, tau=3, progress=False)
    return save_checkpoint(ck, tmp_path_factory.mktemp("ckpt") / "gkae_tiny.pt"), ck
