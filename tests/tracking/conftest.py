"""Seeded swarm scenes for the tracking tests (held-out seeds: 9000+ are never used for tuning)."""
from __future__ import annotations

import numpy as np
import pytest

from link.swarm import SwarmConfig, init_state, rollout

TEST_SEED0 = 9000


def swarm_truth(seeds, n_steps, cfg: SwarmConfig | None = None):
    """(p, v), each (B, T, L, 3) with T = n_steps + 1, for the given swarm seeds."""
    cfg = cfg or SwarmConfig()
    return rollout(cfg, init_state(cfg, seeds), n_steps)


@pytest.fixture(scope="session")
def scene_small():
    """Two held-out 3D wrapped swarms, L = 4, 20 s at 10 Hz."""
    return swarm_truth([TEST_SEED0, TEST_SEED0 + 1], 200)


@pytest.fixture(scope="session")
def scene_eval():
    """Held-out evaluation swarms: 24 runs of 40 s (L = 4, 3D, wrapped)."""
    return swarm_truth(np.arange(TEST_SEED0 + 100, TEST_SEED0 + 124), 400)
