"""Algorithm 2 (safe power), the fixed-λ allocator, the node and plan types, bad parameters."""
from __future__ import annotations

import json

import jsonschema
import numpy as np
import pytest

from covert.power import FixedLambdaAllocator, min_distance_m, safe_power_w
from covert.types import Nodes, PowerPlan
from predict.types import Forecast


def algorithm2(nodes_p, uav_p, p_max_w=20.0, p_det_w=1e-6, eta=1.0):
    """The paper's Algorithm 2 written literally, loop by loop: (N, H) for uav_p (L, H, 3)."""
    N, (L, H, _) = len(nodes_p), uav_p.shape
    out = np.empty((N, H))
    for k in range(H):
        for n in range(N):
            max_dist_inv = 0.0
            for u in range(L):
                d = np.linalg.norm(uav_p[u, k] - nodes_p[n])
                max_dist_inv = max(max_dist_inv, d ** (-eta))
            out[n, k] = min(p_max_w, p_det_w / max_dist_inv)
    return out


def scene(rng, n=25, L=4, H=12):
    nodes = np.c_[rng.uniform(0, 500, (n, 2)), np.zeros(n)]
    uav = np.concatenate([rng.uniform(0, 500, (L, H, 2)), rng.uniform(50, 150, (L, H, 1))], -1)
    return nodes, uav


def test_matches_algorithm2_literally(rng):
    nodes, uav = scene(rng)
    for eta in (1.0, 2.0):
        np.testing.assert_allclose(safe_power_w(nodes, uav, eta=eta), algorithm2(nodes, uav, eta=eta), rtol=1e-9)


def test_pmax_binds_when_the_threshold_allows_it(rng):
    nodes, uav = scene(rng)
    # P̃_det = 1 mW with η = 2: P̃_det·d² passes 20 W beyond ~141 m, so both branches occur.
    p = safe_power_w(nodes, uav, p_det_w=1e-3, eta=2.0)
    assert (p == 20.0).any() and (p < 20.0).any()
    np.testing.assert_allclose(p, algorithm2(nodes, uav, p_det_w=1e-3, eta=2.0), rtol=1e-9)


def test_batched_and_large_paths_agree_with_brute_force(rng):
    nodes, _ = scene(rng, n=700)
    uav = rng.uniform(0, 500, (3, 64, 5, 3))  # (B, L, H, 3): 700·64·5 per run takes the node-block path
    brute = np.sqrt(((nodes[None, :, None, None] - uav[:, None]) ** 2).sum(-1)).min(2)  # (B, N, H)
    np.testing.assert_allclose(min_distance_m(nodes, uav), brute, rtol=1e-9, atol=1e-6)
    per_run_nodes = rng.uniform(0, 500, (3, 20, 3))
    brute = np.sqrt(((per_run_nodes[:, :, None, None] - uav[:, None]) ** 2).sum(-1)).min(2)
    np.testing.assert_allclose(min_distance_m(per_run_nodes, uav), brute, rtol=1e-9, atol=1e-6)


def test_permutations_permute_outputs(rng):
    nodes, uav = scene(rng)
    p = safe_power_w(nodes, uav)
    perm_n, perm_l = rng.permutation(len(nodes)), rng.permutation(uav.shape[0])
    np.testing.assert_allclose(safe_power_w(nodes[perm_n], uav), p[perm_n], rtol=1e-12)
    np.testing.assert_allclose(safe_power_w(nodes, uav[perm_l]), p, rtol=1e-12)


def test_no_uav_means_full_power(rng):
    nodes, _ = scene(rng)
    assert np.all(safe_power_w(nodes, np.zeros((0, 7, 3))) == 20.0)


def test_fixed_allocator_plan_and_json(rng):
    nodes_p, uav = scene(rng)
    nodes = Nodes(tuple(range(10, 35)), nodes_p)
    fc = Forecast(123, "cv", 0.1, (1, 2, 3, 4), uav)
    plan = FixedLambdaAllocator(lambda_=0.6).allocate(fc, nodes)
    assert plan.power_w.shape == (25, 12) and plan.node == nodes.ids and plan.t_ns == 123
    np.testing.assert_allclose(plan.power_w, 0.6 * algorithm2(nodes_p, uav), rtol=1e-9)
    d = plan.to_json()
    jsonschema.validate(d, PowerPlan.json_schema)
    back = PowerPlan.from_json(json.loads(json.dumps(d)))
    np.testing.assert_allclose(back.power_w, plan.power_w, rtol=1e-5)
    assert back.lambda_ == 0.6 and back.node == plan.node
    jsonschema.validate(nodes.to_json(5), Nodes.json_schema)


def test_nodes_uniform_and_csv(tmp_path):
    a, b = Nodes.uniform(25, 500.0, seed=3), Nodes.uniform(25, 500.0, seed=3)
    np.testing.assert_array_equal(a.p_enu_m, b.p_enu_m)
    assert a.p_enu_m[:, :2].min() >= 0 and a.p_enu_m[:, :2].max() <= 500 and np.all(a.p_enu_m[:, 2] == 0)
    a.to_csv(tmp_path / "n.csv")
    c = Nodes.from_csv(tmp_path / "n.csv")
    assert c.ids == a.ids
    np.testing.assert_allclose(c.p_enu_m, a.p_enu_m, atol=1e-4)
    (tmp_path / "bad.csv").write_text("id,e_m,n_m\n1,x,2\n")
    with pytest.raises(ValueError, match="bad value"):
        Nodes.from_csv(tmp_path / "bad.csv")


@pytest.mark.parametrize("lam", [0.0, -0.2, 1.01, float("nan"), 3])
def test_lambda_outside_unit_interval_refused(lam):
    with pytest.raises(ValueError, match=r"lambda must be in \(0, 1\]"):
        FixedLambdaAllocator(lambda_=lam)


def test_bad_parameters_refused(rng):
    nodes, uav = scene(rng)
    with pytest.raises(ValueError, match="detection threshold"):
        safe_power_w(nodes, uav, p_det_w=-1e-6)
    with pytest.raises(ValueError, match="detection threshold"):
        FixedLambdaAllocator(p_det_w=-1.0)
    with pytest.raises(ValueError, match="p_max_w"):
        safe_power_w(nodes, uav, p_max_w=0.0)
    bad = uav.copy()
    bad[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        safe_power_w(nodes, bad)
    nodes_nan = nodes.copy()
    nodes_nan[0, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        Nodes(tuple(range(25)), nodes_nan)
    with pytest.raises(ValueError, match="empty"):
        safe_power_w(np.zeros((0, 3)), uav)
    with pytest.raises(ValueError, match="empty"):
        Nodes((), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="empty"):
        Nodes.uniform(0)
    with pytest.raises(ValueError, match="unique"):
        Nodes((1, 1), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="shape"):
        safe_power_w(nodes, uav[..., :2])
