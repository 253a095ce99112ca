"""link.families: every family is deterministic, in range, and its velocities are its positions' derivative."""
from __future__ import annotations

import numpy as np
import pytest

from link.families import FAMILIES, family_batch, family_runs
from link.swarm import SwarmConfig, init_state, rollout


def _cross2(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


@pytest.mark.parametrize("family", FAMILIES)
def test_shapes_determinism_and_range(family):
    t, p, v = family_runs(family, 3, 20.0, 0.1, seed=1000)
    assert t.shape == (201,) and p.shape == (201, 3, 3) and v.shape == (201, 3, 3)
    assert np.allclose(np.diff(t), 0.1)
    t2, p2, v2 = family_runs(family, 3, 20.0, 0.1, seed=1000)
    assert np.array_equal(p, p2) and np.array_equal(v, v2)
    _, p3, _ = family_runs(family, 3, 20.0, 0.1, seed=1001)
    assert not np.allclose(p, p3)
    assert np.isfinite(p).all() and np.isfinite(v).all()
    assert (p[..., :2] > -100).all() and (p[..., :2] < 600).all()
    assert (p[..., 2] >= 49.0).all() and (p[..., 2] <= 151.0).all()


@pytest.mark.parametrize("family", [f for f in FAMILIES if f != "swarm"])
def test_velocity_is_the_derivative_of_position(family):
    _, p, v = family_runs(family, 4, 30.0, 0.1, seed=1002)
    fd = np.diff(p, axis=0) / 0.1
    mid = 0.5 * (v[1:] + v[:-1])
    assert np.abs(fd - mid).max() < 0.5


@pytest.mark.parametrize("family", FAMILIES)
def test_two_dimensional_runs_stay_level(family):
    _, p, v = family_runs(family, 2, 10.0, 0.1, seed=1003, dims=2)
    assert np.allclose(p[..., 2], p[0, 0, 2]) and np.allclose(v[..., 2], 0.0)


def test_family_traits():
    seeds = range(1000, 1012)
    _, _, v = family_batch("near_hover", seeds, 4, 30.0, 0.1)
    s = np.linalg.norm(v, axis=-1)
    assert s.max() <= 5.0 + 1e-9 and np.median(s) < 4.0
    _, p, v = family_batch("circles", seeds, 4, 30.0, 0.1)
    turn = np.sign(_cross2(v[:, :-1], v[:, 1:]).mean(axis=1))  # either sign occurs
    assert (turn > 0).any() and (turn < 0).any()
    s = np.linalg.norm(v, axis=-1)
    assert np.allclose(s, s[:, :1])                                # constant speed on each circle
    _, _, v = family_batch("waypoints", seeds, 4, 60.0, 0.1)
    s = np.linalg.norm(v[..., :2], axis=-1)
    assert (s.max(axis=1) - s.min(axis=1)).max() > 5.0             # speed changes between legs
    acc = np.linalg.norm(np.diff(v, axis=1), axis=-1) / 0.1
    assert acc.max() < 10.0                                        # a vehicle, not a teleport
    _, _, v = family_batch("figure_eights", seeds, 4, 60.0, 0.1)
    w = _cross2(v[:, :-1], v[:, 1:])
    assert ((w > 0).any(axis=1) & (w < 0).any(axis=1)).all()      # the turn changes sign on a lap


def test_swarm_is_the_link_swarm():
    _, p, v = family_runs("swarm", 4, 5.0, 0.1, seed=7)
    cfg = SwarmConfig(n_uavs=4)
    pr, vr = rollout(cfg, init_state(cfg, [7]), 50)
    assert np.array_equal(p, pr[0]) and np.array_equal(v, vr[0])


@pytest.mark.parametrize("kw, msg", [
    (dict(family="spiral"), "unknown family"), (dict(n_uavs=0), "n_uavs"), (dict(dt_s=0.0), "dt_s"),
    (dict(duration_s=float("nan")), "duration_s"), (dict(dims=4), "dims")])
def test_bad_input_is_one_clear_error(kw, msg):
    args = dict(family="circles", n_uavs=2, duration_s=1.0, dt_s=0.1, seed=0) | kw
    with pytest.raises(ValueError, match=msg):
        family_runs(**args)
