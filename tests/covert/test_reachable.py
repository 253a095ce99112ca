"""The kinematic bound's heading error as a turned set (heading_mode "rotate", covert.adaptive).

Checked against paths that obey the swarm's dynamics (speed exactly V_max, heading change at most
θ_max per step): the rotated-set distance is a lower bound on the true distance whenever the
anchor's heading is off by at most the margin's heading error, it is never below the older
"grow" bound, and the calibration's scores are still exactly the allocator's detection boundary.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from covert.adaptive import AdaptiveAllocator, Margin, kinematic_distance_m, worst_case_distance_m
from covert.calibration import Calibrator, run_scores
from covert.detection import detected
from covert.power import min_distance_m, safe_power_w

V, DT, TH = 20.0, 0.1, np.pi / 100  # Table III: V_max, Δt, θ_max per step
TURN = TH / DT


def dubins_paths(rng, B: int, L: int, H: int, mode: str) -> np.ndarray:
    """(B, L, H, 3) positions at steps 1..H of vehicles flying at V with |Δheading| <= θ per step."""
    if mode == "bang":  # full turns that switch side at random (the swarm's usual flight)
        sign = np.where(rng.random((B, L, 1)) < 0.5, -1.0, 1.0)
        flips = np.cumprod(np.where(rng.random((B, L, H)) < 0.05, -1.0, 1.0), axis=-1)
        dphi = TH * sign * flips
    elif mode == "straight_then_turn":
        k0 = rng.integers(0, H, size=(B, L, 1))
        dphi = np.where(np.arange(H) >= k0, TH, 0.0) * np.where(rng.random((B, L, 1)) < 0.5, -1.0, 1.0)
    else:
        dphi = rng.uniform(-TH, TH, size=(B, L, H))
    phi = rng.uniform(-np.pi, np.pi, size=(B, L, 1)) + np.cumsum(dphi, axis=-1)
    start = rng.uniform(0.0, 500.0, size=(B, L, 1, 2))
    xy = start + np.cumsum(V * DT * np.stack([np.cos(phi), np.sin(phi)], axis=-1), axis=-2)
    z = np.broadcast_to(rng.uniform(50.0, 150.0, size=(B, L, 1, 1)), (B, L, H, 1))
    return np.concatenate([xy, z], axis=-1)


def turned_anchor(paths: np.ndarray, rng, eps: float) -> np.ndarray:
    """The paths with the step-1 -> step-2 direction (the bound's anchor heading) turned by up to ±eps."""
    out = paths.copy()
    d = paths[:, :, 1, :2] - paths[:, :, 0, :2]
    a = rng.uniform(-eps, eps, size=d.shape[:-1])
    c, s = np.cos(a), np.sin(a)
    out[:, :, 1, :2] = paths[:, :, 0, :2] + np.stack([c * d[..., 0] - s * d[..., 1], s * d[..., 0] + c * d[..., 1]], -1)
    return out


@pytest.mark.parametrize("mode", ["bang", "straight_then_turn", "uniform"])
def test_rotated_set_is_a_lower_bound_for_true_paths(mode):
    rng = np.random.default_rng(7)
    true = dubins_paths(rng, 40, 4, 100, mode)
    nodes = np.concatenate([rng.uniform(-100, 600, size=(40, 25, 2)), np.zeros((40, 25, 1))], axis=-1)
    d_true = np.sqrt(((nodes[:, :, None, None, :2] - true[:, None, :, :, :2]) ** 2).sum(-1))  # (B, N, L, H)
    for eps in (0.0, 0.1, 0.3):
        fc = turned_anchor(true, rng, eps)  # the forecast: true positions, anchor heading off by <= eps
        dk, _ = kinematic_distance_m(nodes, fc, V, TURN, DT, rotate_rad=eps)
        assert (dk <= d_true + 1e-6).all(), f"{mode}, ε={eps}: the turned set missed a true position"
        # and it is a real bound, not zero everywhere: the late steps keep most of the distance
        assert np.median(dk[..., -1] / np.maximum(d_true[..., -1], 1.0)) > 0.35
    # an anchor heading off by more than the set's heading error is not covered: the check can fail
    fc = turned_anchor(true, np.random.default_rng(1), 0.0)
    fc[:, :, 1, :2] = 2 * fc[:, :, 0, :2] - fc[:, :, 1, :2]  # heading reversed
    dk, _ = kinematic_distance_m(nodes, fc, V, TURN, DT, rotate_rad=0.1)
    assert (dk > d_true + 1.0).any()


def test_rotate_is_never_below_grow_and_monotone_in_heading():
    rng = np.random.default_rng(3)
    pred = dubins_paths(rng, 30, 4, 100, "uniform") + rng.normal(0, 3, size=(30, 4, 100, 3))
    nodes = np.concatenate([rng.uniform(-300, 800, size=(30, 25, 2)), np.zeros((30, 25, 1))], axis=-1)
    rh, rz = np.linspace(3, 300, 100), np.full(100, 2.0)
    plain = worst_case_distance_m(nodes, pred, rh, rz, V, 0.0, DT, TURN, 0.0, "grow")
    np.testing.assert_allclose(worst_case_distance_m(nodes, pred, rh, rz, V, 0.0, DT, TURN, 0.0, "rotate"), plain)
    prev = plain
    gains = []
    for eps in (0.05, 0.1, 0.2, 0.4):
        grow = worst_case_distance_m(nodes, pred, rh, rz, V, 0.0, DT, TURN, eps, "grow")
        rot = worst_case_distance_m(nodes, pred, rh, rz, V, 0.0, DT, TURN, eps, "rotate")
        assert (rot >= grow - 1e-9).all()
        assert (rot <= prev + 1e-9).all()  # a larger heading error never gives a larger distance
        gains.append(float((rot - grow).mean()))
        prev = rot
    assert min(gains) > 0.0  # turning the set is tighter than growing it


def test_run_scores_rotate_are_the_detection_boundary():
    rng = np.random.default_rng(11)
    true = dubins_paths(rng, 12, 4, 100, "bang")
    pred = true + np.cumsum(rng.normal(0, 1.5, size=true.shape), axis=2)  # errors growing with lead time
    pred[..., 2] = true[..., 2] + rng.normal(0, 1.0, size=true.shape[:2] + (1,))
    nodes = np.concatenate([rng.uniform(0, 500, size=(12, 25, 2)), np.zeros((12, 25, 1))], axis=-1)
    s_h, s_z = np.linspace(1.0, 60.0, 100), np.full(100, 1.0)
    sc = run_scores(pred, true, nodes, s_h, s_z, v_max_m_s=V, turn_rad_s=TURN, heading_scale=0.15,
                    heading_mode="rotate")
    tw = safe_power_w(nodes, true)
    assert (sc > 0).any()
    for b in range(12):
        for f, want in ((1.001, False), (0.999, True)):
            if sc[b] <= 0 and want:
                continue
            m = Margin(DT, f * sc[b] * s_h, f * sc[b] * s_z, v_max_m_s=V, turn_rad_s=TURN, heading_rad=0.15,
                       heading_mode="rotate")
            tx = AdaptiveAllocator(m).transmit_w(pred[b:b + 1], nodes[b:b + 1])
            assert bool(detected(tw[b:b + 1], tx).any()) == want, (b, f, sc[b])


def test_calibrator_rotate_margin_and_json_compat(tmp_path):
    rng = np.random.default_rng(5)
    true = dubins_paths(rng, 60, 4, 100, "bang")
    pred = true + np.cumsum(rng.normal(0, 1.0, size=true.shape), axis=2)
    pred[..., 2] = true[..., 2]
    nodes = np.concatenate([rng.uniform(0, 500, size=(60, 25, 2)), np.zeros((60, 25, 1))], axis=-1)
    cal = Calibrator(pred, true, nodes, quantiles=(0.99,), v_max_m_s=V, turn_rad_s=TURN, heading_scales=(0.1, 0.2))
    m = cal.margin(0.2, None)
    assert m.heading_mode == "rotate" and m.heading_rad in (0.1, 0.2)  # a fixed heading error, not α-scaled
    # the certifying runs (set B) at that α: no more detected than conformal allows
    tx = AdaptiveAllocator(m).transmit_w(pred[cal.B], nodes[cal.B])
    n_det = int(detected(safe_power_w(nodes[cal.B], true[cal.B]), tx).any(axis=(1, 2)).sum())
    n = cal.n_certify
    assert n_det <= n - int(np.ceil((n + 1) * 0.8))
    m.save(tmp_path / "m.json")
    back = Margin.load(tmp_path / "m.json")
    assert back.heading_mode == "rotate" and back.heading_rad == m.heading_rad
    old = json.loads((tmp_path / "m.json").read_text())
    del old["heading_mode"]  # a file written before the field existed
    assert Margin.from_json(old).heading_mode == "grow"
    with pytest.raises(ValueError, match="heading_mode"):
        Margin(DT, np.ones(3), np.ones(3), heading_mode="spin")
    assert (min_distance_m(nodes[:1], true[:1]) >= 0).all()
