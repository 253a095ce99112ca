"""Detection events (Section V-C), the 1 s and 0.1 s grids, P_det estimates and its trends."""
from __future__ import annotations

import numpy as np
import pytest

from covert.detection import (
    detected,
    detected_run,
    detected_steps,
    first_detection_s,
    grid_steps,
    pdet,
    power_fraction,
    wilson,
)
from covert.power import FixedLambdaAllocator, safe_power_w


def one_node(true_d_m, pred_d_m):
    """One node at the origin, one UAV straight above it at the given heights per step."""
    node = np.zeros((1, 3))
    true = np.zeros((1, len(true_d_m), 3))
    pred = np.zeros((1, len(pred_d_m), 3))
    true[0, :, 2], pred[0, :, 2] = true_d_m, pred_d_m
    return safe_power_w(node, true), safe_power_w(node, pred)


def test_detected_when_truly_closer_than_lambda_times_predicted():
    true_w, hat_w = one_node([100.0], [200.0])
    assert detected(true_w, 0.6 * hat_w)[0, 0]  # 100 µW < 0.6 · 200 µW
    assert not detected(true_w, 0.5 * hat_w)[0, 0]  # equality is not a detection
    assert not detected(true_w, 0.4 * hat_w)[0, 0]


def test_perfect_forecast_never_detected(rng):
    nodes = rng.uniform(0, 500, (25, 3))
    uav = rng.uniform(0, 500, (4, 100, 3))
    p = safe_power_w(nodes, uav)
    for lam in (0.3, 0.6, 1.0):
        assert not detected_run(p, FixedLambdaAllocator(lam).transmit_w(uav, nodes), grid_s=0.1)


def test_grids_one_second_and_tenth():
    np.testing.assert_array_equal(grid_steps(100, 0.1, 1.0), np.arange(9, 100, 10))
    np.testing.assert_array_equal(grid_steps(100, 0.1, 0.1), np.arange(100))
    true_d = np.full(100, 150.0)
    true_d[4] = 50.0  # the UAV dips close at 0.5 s only: between two 1 s grid points
    true_w, hat_w = one_node(true_d, np.full(100, 150.0))
    assert detected_run(true_w, 0.6 * hat_w, grid_s=0.1)
    assert not detected_run(true_w, 0.6 * hat_w, grid_s=1.0)
    assert detected_steps(true_w, 0.6 * hat_w, grid_s=1.0).shape == (10,)
    assert first_detection_s(true_w, 0.6 * hat_w, grid_s=0.1) == pytest.approx(0.5)
    assert np.isinf(first_detection_s(true_w, 0.6 * hat_w, grid_s=1.0))
    # horizon cut: a dip at 3 s counts for a 5 s operation but not a 2 s one
    true_d[:] = 150.0
    true_d[29] = 50.0
    true_w, hat_w = one_node(true_d, np.full(100, 150.0))
    assert detected_run(true_w, 0.6 * hat_w, horizon_s=5.0) and not detected_run(true_w, 0.6 * hat_w, horizon_s=2.0)
    with pytest.raises(ValueError, match="whole multiple"):
        grid_steps(100, 0.1, 0.25)


def test_any_node_any_step_union(rng):
    true_w = np.ones((3, 4, 6))
    tx = np.full((3, 4, 6), 0.5)
    tx[1, 2, 5] = 1.5  # run 1: one node at one step
    np.testing.assert_array_equal(detected_run(true_w, tx, grid_s=0.1), [False, True, False])


def test_wilson_interval():
    r = wilson(0, 400)
    assert r.p == 0 and r.lo == 0 and 0 < r.hi < 0.01
    r = wilson(40, 400)
    assert r.lo < 0.1 < r.hi and r.hi - r.lo == pytest.approx(2 * 1.96 * np.sqrt(0.1 * 0.9 / 400), rel=0.05)
    assert pdet([True, False, False, False]).p == 0.25


def test_power_fraction():
    true_w = np.array([[[1.0, 2.0, 0.0, 0.0]]])
    tx = np.array([[[0.5, 3.0, 0.0, 1.0]]])
    np.testing.assert_allclose(power_fraction(tx, true_w), [[[0.5, 1.0, 1.0, 0.0]]])


def test_bad_inputs_refused():
    with pytest.raises(ValueError, match="share a shape"):
        detected(np.ones((2, 3)), np.ones((3, 2)))
    with pytest.raises(ValueError, match="NaN"):
        detected(np.full((2, 3), np.nan), np.ones((2, 3)))
    with pytest.raises(ValueError, match="empty"):
        detected(np.ones((0, 3)), np.ones((0, 3)))


@pytest.fixture(scope="module")
def held_out():
    """120 held-out test runs (L = 4, 3D wrapped, σ = 5 m tracks), forecasts by cv, the oracle and
    the shipped GKAE checkpoint."""
    from link.swarm import SwarmConfig
    from predict.data import make_eval_set, split_seeds
    from predict.registry import get_predictor

    es = make_eval_set(SwarmConfig(), split_seeds("test", 120, 0), sigma_m=5.0, horizon_steps=100)
    rng = np.random.default_rng(7)
    nodes = np.concatenate([rng.uniform(0, 500, (len(es), 50, 2)), np.zeros((len(es), 50, 1))], -1)
    pred = {n: get_predictor(n, 4, 3).predict_batch(es.hist_p, es.hist_v, 100) for n in ("cv", "oracle", "gkae")}
    return es, nodes, pred


def test_pdet_trends_on_held_out_runs(held_out):
    es, nodes, pred = held_out
    n25 = nodes[:, :25]
    true_w = safe_power_w(n25, es.future_p)
    p = {n: pdet(detected_run(true_w, 0.6 * safe_power_w(n25, pred[n]))).p for n in pred}
    assert p["oracle"] < 0.5 * p["cv"]  # the better forecast is detected far less often
    assert p["oracle"] < p["gkae"] < 0.75 * p["cv"]  # GKAE sits between the bar and the floor
    lam_curve = [pdet(detected_run(true_w, lam * safe_power_w(n25, pred["cv"]))).p for lam in (0.3, 0.6, 0.9)]
    assert lam_curve[0] <= lam_curve[1] <= lam_curve[2] and lam_curve[0] < lam_curve[2]
    # more nodes (nested sets) and a longer operation can only add detections
    by_n = []
    for n in (5, 25, 50):
        tw = safe_power_w(nodes[:, :n], es.future_p)
        by_n.append(pdet(detected_run(tw, 0.6 * safe_power_w(nodes[:, :n], pred["cv"]))).p)
    assert by_n[0] <= by_n[1] <= by_n[2] and by_n[0] < by_n[2]
    tx = 0.6 * safe_power_w(n25, pred["cv"])
    by_h = [pdet(detected_run(true_w, tx, horizon_s=h)).p for h in (1.0, 5.0, 10.0)]
    assert by_h[0] <= by_h[1] <= by_h[2] and by_h[0] < by_h[2]
    # the 0.1 s grid sees every detection the 1 s grid sees
    assert np.all(detected_run(true_w, tx, grid_s=0.1) >= detected_run(true_w, tx, grid_s=1.0))
