"""The uncertainty-aware allocator: worst case over margin cylinders, calibration, guarantees."""
from __future__ import annotations

import json

import jsonschema
import numpy as np
import pytest

from covert import nearest
from covert.adaptive import AdaptiveAllocator, Margin, kinematic_distance_m, worst_case_distance_m
from covert.calibration import Calibrator, allowed_detections, calibrate, choose_alpha, run_scores
from covert.detection import detected, detected_run, pdet, power_fraction
from covert.power import FixedLambdaAllocator, min_distance_m, safe_power_w
from covert.types import Nodes, PowerPlan
from predict.types import Forecast


def scene(rng, B=None, n=25, L=4, H=20):
    lead = () if B is None else (B,)
    nodes = np.concatenate([rng.uniform(0, 500, lead + (n, 2)), np.zeros(lead + (n, 1))], -1)
    uav = np.concatenate([rng.uniform(0, 500, lead + (L, H, 2)), rng.uniform(50, 150, lead + (L, H, 1))], -1)
    return nodes, uav


def test_zero_margin_is_algorithm2(rng):
    nodes, uav = scene(rng, B=3)
    np.testing.assert_allclose(worst_case_distance_m(nodes, uav, 0.0, 0.0), min_distance_m(nodes, uav), rtol=1e-9)
    m = Margin(0.1, np.zeros(20), np.zeros(20))
    np.testing.assert_allclose(AdaptiveAllocator(m).transmit_w(uav, nodes), safe_power_w(nodes, uav), rtol=1e-9)


def test_never_detected_while_every_uav_stays_inside_its_cylinder(rng):
    nodes, pred = scene(rng, B=50, H=30)
    r_h, r_z = np.linspace(5, 80, 30), np.linspace(2, 10, 30)
    # true positions anywhere inside the cylinders (up to their rim)
    ang = rng.uniform(0, 2 * np.pi, pred.shape[:-1])
    rad = r_h * np.sqrt(rng.uniform(0, 1, pred.shape[:-1]))
    rad[:, 0] = r_h  # some exactly on the rim
    true = pred.copy()
    true[..., 0] += rad * np.cos(ang)
    true[..., 1] += rad * np.sin(ang)
    true[..., 2] += r_z * rng.uniform(-1, 1, pred.shape[:-1])
    tx = AdaptiveAllocator(Margin(0.1, r_h, r_z)).transmit_w(pred, nodes)
    true_w = safe_power_w(nodes, true)
    assert not detected(true_w * (1 + 1e-9), tx).any()
    # ... while the same errors detect a fixed λ = 0.6 somewhere
    assert detected_run(true_w, FixedLambdaAllocator(0.6).transmit_w(pred, nodes), grid_s=0.1).any()


def test_bigger_margin_less_power(rng):
    nodes, uav = scene(rng)
    p1 = AdaptiveAllocator(Margin(0.1, np.full(20, 10.0), np.full(20, 2.0))).transmit_w(uav, nodes)
    p2 = AdaptiveAllocator(Margin(0.1, np.full(20, 40.0), np.full(20, 2.0))).transmit_w(uav, nodes)
    assert np.all(p2 <= p1) and np.any(p2 < p1)


def test_allocate_plan_and_margin_json(rng, tmp_path):
    nodes_p, uav = scene(rng)
    nodes = Nodes(tuple(range(25)), nodes_p)
    plan = AdaptiveAllocator(Margin.linear(20)).allocate(Forecast(9, "cv", 0.1, (1, 2, 3, 4), uav), nodes)
    assert plan.power_w.shape == (25, 20) and plan.lambda_ is None and plan.allocator == "adaptive"
    jsonschema.validate(plan.to_json(), PowerPlan.json_schema)
    m = Margin(0.1, np.arange(20.0), np.ones(20), alpha=2.0, target=0.01, quantile=0.9, n_runs=5)
    m.save(tmp_path / "m.json")
    back = Margin.load(tmp_path / "m.json")
    np.testing.assert_allclose(back.radius_h_m, m.radius_h_m)
    assert back.target == 0.01 and back.alpha == 2.0 and json.loads((tmp_path / "m.json").read_text())["n_runs"] == 5
    with pytest.raises(ValueError, match="exceeds"):
        AdaptiveAllocator(Margin.linear(10)).allocate(Forecast(9, "cv", 0.1, (1, 2, 3, 4), uav), nodes)
    with pytest.raises(ValueError, match="dt_s"):
        AdaptiveAllocator(Margin.linear(20)).allocate(Forecast(9, "cv", 0.2, (1, 2, 3, 4), uav), nodes)


def test_choose_alpha_counts():
    scores = np.arange(1.0, 1001.0)  # run b is safe from alpha >= b
    # conformal 1%: ceil(1001 * 0.99) = 991 -> 9 runs may stay detected
    assert allowed_detections(1000, 0.01, None) == 9
    a = choose_alpha(scores, 0.01, None)
    assert np.sum(scores > a) == 9
    c = allowed_detections(1000, 0.01, 0.95)
    assert 0 <= c < 9
    assert np.sum(scores > choose_alpha(scores, 0.01, 0.95)) == c
    assert allowed_detections(50, 0.01, 0.95) == -1  # 50 runs cannot certify 1%
    assert np.sum(scores[:50] > choose_alpha(scores[:50], 0.01, 0.95)) == 0


def test_kinematic_set_holds_the_swarms_true_paths(rng):
    """Algorithm 1's swarm (20 m/s, at most θ_max per step, altitude held), forecast = truth: every
    UAV's true horizontal distance to every node is at least its distance to the kinematic set, the
    set is tighter than the reach ball, and a margin with it never detects a node on the true paths."""
    from link.swarm import SwarmConfig, init_state, rollout

    cfg = SwarmConfig(n_uavs=4, dims=3)
    p, _ = rollout(cfg, init_state(cfg, np.arange(30) + 77), 300, include_start=False)
    true = np.swapaxes(p[:, 200:300], 1, 2)  # (30, 4, 100, 3), 20 s into each run: turns and avoidance
    nodes = np.concatenate([rng.uniform(0, 500, (30, 25, 2)), np.zeros((30, 25, 1))], -1)
    dk, dz = kinematic_distance_m(nodes, true, 20.0, cfg.theta_max_rad / cfg.dt_s, cfg.dt_s)
    d_h = np.hypot(*(true[:, None, :, :, :2] - nodes[:, :, None, None, :2]).transpose(4, 0, 1, 2, 3))
    assert np.all(dk <= d_h + 1e-6)
    ball = np.maximum(d_h[..., :1] - 20.0 * np.arange(100) * 0.1, 0.0)
    assert np.all(dk >= ball - 1e-6) and dk[..., 50:].mean() > 1.3 * ball[..., 50:].mean()
    m = Margin(0.1, np.full(100, 0.01), np.full(100, 0.01), v_max_m_s=20.0, turn_rad_s=cfg.theta_max_rad / cfg.dt_s)
    kin = AdaptiveAllocator(m).transmit_w(true, nodes)
    assert not detected(safe_power_w(nodes, true) * (1 + 1e-9), kin).any()
    assert Margin.from_json(json.loads(json.dumps(m.to_json()))).turn_rad_s == m.turn_rad_s
    with pytest.raises(ValueError, match="turn_rad_s"):
        Margin(0.1, np.ones(3), np.ones(3), turn_rad_s=0.3)  # no speed to go with the turn rate


@pytest.mark.parametrize("v_max,turn", [(None, None), (20.0, None), (20.0, np.pi / 10)])
def test_run_scores_are_the_detection_boundary(rng, v_max, turn):
    nodes, true = scene(rng, B=40)
    pred = true + rng.normal(0, 15, true.shape) * np.array([1, 1, 0.2])
    s_h, s_z = np.full(20, 10.0), np.full(20, 2.0)
    sc = run_scores(pred, true, nodes, s_h, s_z, v_max_m_s=v_max, turn_rad_s=turn, heading_scale=0.1)
    true_w = safe_power_w(nodes, true)
    for f, expect in ((1.001, False), (0.99, True)):
        a = sc * f
        tx = np.stack([AdaptiveAllocator(Margin(0.1, a[b] * s_h, a[b] * s_z, v_max_m_s=v_max, turn_rad_s=turn,
                                                heading_rad=0.0 if turn is None else 0.1 * a[b]))
                       .transmit_w(pred[b], nodes[b]) for b in range(40)])
        got = detected_run(true_w, tx, grid_s=0.1)
        np.testing.assert_array_equal(got[sc > 0], expect)
    m = calibrate(pred, true, nodes, target=0.1, confidence=None, quantile=0.9, v_max_m_s=v_max)
    tx = AdaptiveAllocator(m).transmit_w(pred, nodes)
    assert pdet(detected_run(true_w, tx, grid_s=0.1)).p <= 0.1 and m.quantile == 0.9 and m.n_runs == 40
    assert m.v_max_m_s == v_max and Margin.from_json(m.to_json()).v_max_m_s == v_max


def test_reach_bound_holds_for_uavs_no_faster_than_v_max(rng):
    """Paths at 20 m/s, forecasts inside growing cylinders: the reach bound adds power, never a detection."""
    B, L, H, dt = 60, 4, 50, 0.1
    nodes = np.concatenate([rng.uniform(0, 500, (B, 25, 2)), np.zeros((B, 25, 1))], -1)
    heading = rng.uniform(-np.pi, np.pi, (B, L, 1)) + np.cumsum(rng.uniform(-0.03, 0.03, (B, L, H)), -1)
    step = 20.0 * dt * np.stack([np.cos(heading), np.sin(heading), np.zeros_like(heading)], -1)
    start = np.concatenate([rng.uniform(0, 500, (B, L, 1, 2)), rng.uniform(50, 150, (B, L, 1, 1))], -1)
    true = start + np.cumsum(step, 2)
    r_h, r_z = np.linspace(5, 150, H), np.full(H, 3.0)
    ang = rng.uniform(0, 2 * np.pi, (B, L, H))
    rad = r_h * np.sqrt(rng.uniform(0, 1, (B, L, H)))
    pred = true + np.stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(-3, 3, (B, L, H))], -1)
    plain = AdaptiveAllocator(Margin(dt, r_h, r_z)).transmit_w(pred, nodes)
    reach = AdaptiveAllocator(Margin(dt, r_h, r_z, v_max_m_s=20.0)).transmit_w(pred, nodes)
    assert np.all(reach >= plain) and reach.mean() > 1.05 * plain.mean()
    assert not detected(safe_power_w(nodes, true) * (1 + 1e-9), reach).any()


def test_bad_target_refused():
    with pytest.raises(ValueError, match="target"):
        choose_alpha([1.0, 2.0], target=1.5)
    with pytest.raises(ValueError, match="target"):
        choose_alpha([1.0, 2.0], target=-0.01)
    with pytest.raises(ValueError, match="radii"):
        Margin(0.1, -np.ones(3), np.ones(3))
    with pytest.raises(ValueError, match="detection threshold"):
        AdaptiveAllocator(p_det_w=-1e-6)


@pytest.fixture(scope="module")
def runs():
    """Validation and held-out test runs (L = 4, 3D wrapped, σ = 5 m tracks) with cv forecasts."""
    from link.swarm import SwarmConfig
    from predict.data import make_eval_set, split_seeds
    from predict.registry import get_predictor

    cfg, cv = SwarmConfig(), get_predictor("cv", 4, 3)
    out = {}
    for split, n in (("val", 300), ("test", 150)):
        es = make_eval_set(cfg, split_seeds(split, n, 0), sigma_m=5.0, horizon_steps=100)
        rng = np.random.default_rng(11 if split == "val" else 12)
        nodes = np.concatenate([rng.uniform(0, 500, (n, 25, 2)), np.zeros((n, 25, 1))], -1)
        out[split] = (cv.predict_batch(es.hist_p, es.hist_v, 100), es.future_p, nodes)
    return out


def test_calibrated_margins_hold_target_on_held_out_runs_with_more_power(runs):
    """Calibrated on validation runs only; on held-out runs P_det stays near the 5% target while
    the nodes keep far more of their safe power than a fixed λ that is as safe."""
    pv, tv, nv = runs["val"]
    pt, tt, nt = runs["test"]
    cal = Calibrator(pv, tv, nv, quantiles=(0.9, 0.97))
    m = cal.margin(0.05, None)  # shape chosen on the first 100 runs, alpha on the other 200
    assert m.quantile in (0.9, 0.97) and m.n_runs == 200 and cal.n_select == 100
    tx_b = AdaptiveAllocator(m).transmit_w(pv[100:], nv[100:])
    assert pdet(detected_run(safe_power_w(nv[100:], tv[100:]), tx_b, grid_s=0.1)).p <= 0.05
    true_w = safe_power_w(nt, tt)
    tx = AdaptiveAllocator(m).transmit_w(pt, nt)
    r = pdet(detected_run(true_w, tx, grid_s=0.1))
    assert r.lo <= 0.05 and r.p <= 0.10  # consistent with the target on 150 held-out runs
    frac = power_fraction(tx, true_w).mean()
    hat = safe_power_w(nt, pt)
    lam_safe = [lam for lam in np.arange(0.05, 1.0, 0.05) if pdet(detected_run(true_w, lam * hat, grid_s=0.1)).p <= r.p]
    assert frac > 0.5 and frac > 1.5 * max(lam_safe)  # fixed λ as safe as it keeps far less power


# --- pruning: the same nearest worst case from fewer (node, UAV) pairs --------------------------

PRUNE_OPTIONS = {
    "cylinders": {},
    "reach": {"v_max_m_s": 20.0},
    "reach 3D": {"v_max_m_s": 30.0, "vz_max_m_s": 30.0},
    "kinematic grow": {"v_max_m_s": 20.0, "vz_max_m_s": 2.0, "turn_rad_s": 0.6, "heading_rad": 0.1},
    "kinematic rotate": {"v_max_m_s": 20.0, "turn_rad_s": 0.6, "heading_rad": 0.2, "heading_mode": "rotate"},
}


def swarm_scene(rng, B, N, L, H, area=500.0, spread=None, offset=0.0):
    """Uniform ground nodes over the area; UAVs at 50-120 m flying near-straight at up to 20 m/s,
    starting uniform over the area (or within `spread` m of its centre); everything shifted by offset."""
    nodes = np.concatenate([rng.uniform(0, area, (B, N, 2)), rng.uniform(0, 3, (B, N, 1))], -1)
    xy0 = (rng.uniform(0, area, (B, L, 1, 2)) if spread is None
           else area / 2 + rng.uniform(-spread, spread, (B, L, 1, 2)))
    start = np.concatenate([xy0, rng.uniform(50, 120, (B, L, 1, 1))], -1)
    heading = rng.uniform(-np.pi, np.pi, (B, L, 1)) + np.cumsum(rng.uniform(-0.05, 0.05, (B, L, H)), -1)
    speed = rng.uniform(0, 20, (B, L, 1)) * 0.1
    step = np.stack([speed * np.cos(heading), speed * np.sin(heading), rng.normal(0, 0.1, (B, L, H))], -1)
    return nodes + offset, start + np.cumsum(step, 2) + offset


def radii(rng, kind, B, L, H):
    shape = {"shared": (H,), "per UAV": (L, H), "per run": (B, L, H)}[kind]
    grow = np.linspace(1, 30, H)
    return (rng.uniform(0.5, 1.5, shape) * grow, rng.uniform(0.5, 1.5, shape) * np.linspace(2, 8, H))


class Counting:
    """Wraps a covert.nearest function (the real one runs) and counts its calls and rows."""

    def __init__(self, fn):
        self.fn, self.calls, self.rows = fn, 0, 0

    def __call__(self, *a, **kw):
        self.calls += 1
        self.rows += len(a[0])
        return self.fn(*a, **kw)


@pytest.mark.parametrize("option", list(PRUNE_OPTIONS))
@pytest.mark.parametrize("kind", ["shared", "per UAV", "per run"])
def test_pruned_nearest_is_the_dense_one_bit_for_bit(rng, option, kind):
    """Random swarms over the area, every bound and radius shape, batched and single: the pruned path
    gives exactly the dense path's distances (and the default, which prunes at this size, too)."""
    opts = PRUNE_OPTIONS[option]
    for B, N, L, H in ((3, 120, 12, 37), (1, 300, 24, 100), (2, 1, 9, 25), (2, 40, 2, 1)):
        nodes, uav = swarm_scene(rng, B, N, L, H)
        rh, rz = radii(rng, kind, B, L, H)
        dense = worst_case_distance_m(nodes, uav, rh, rz, prune=False, **opts)
        np.testing.assert_array_equal(worst_case_distance_m(nodes, uav, rh, rz, prune=True, **opts), dense)
        np.testing.assert_array_equal(worst_case_distance_m(nodes, uav, rh, rz, **opts), dense)
        if kind != "per run":  # one run, (N, 3) and (L, H, 3)
            one = worst_case_distance_m(nodes[0], uav[0], rh, rz, prune=True, **opts)
            np.testing.assert_array_equal(one, dense[0])


@pytest.mark.parametrize("layout,most,none", [
    ("spread", True, False),  # the CU's geometry: most pairs skipped
    ("wide area", True, False),  # UAVs over 5 km, nodes in 500 m
    ("far away", True, False),  # every UAV 5 km off
    ("one spot", False, True),  # every UAV in one place: nothing to skip
])
@pytest.mark.parametrize("option", ["cylinders", "reach 3D", "kinematic rotate"])
def test_pruning_skips_most_pairs_or_none_and_stays_exact(rng, monkeypatch, layout, most, none, option):
    B, N, L, H = 1, 400, 48, 100
    nodes, uav = swarm_scene(rng, B, N, L, H)
    if layout == "wide area":
        uav[..., :2] = uav[..., :2] * 10 - 2250
    elif layout == "far away":
        uav[..., 0] += 5000
    elif layout == "one spot":
        uav[:] = uav[:, :1]  # every UAV on the first one's path
    rh, rz = radii(rng, "shared", B, L, H)
    opts = PRUNE_OPTIONS[option]
    pairs, dense = Counting(nearest._pair_d2), Counting(nearest._nearest_dense)
    monkeypatch.setattr(nearest, "_pair_d2", pairs)
    monkeypatch.setattr(nearest, "_nearest_dense", dense)
    got = worst_case_distance_m(nodes, uav, rh, rz, prune=True, **opts)
    C = -(-H // nearest.PRUNE_CHUNK_STEPS)
    share = pairs.rows / (N * L * C)  # (node, UAV, chunk) triplets computed exactly, candidates included
    if most:
        assert share < 0.15 and dense.calls == 0
    if none:  # every pair ties: the nodes go to the dense path
        assert dense.calls >= 1
    monkeypatch.undo()
    np.testing.assert_array_equal(got, worst_case_distance_m(nodes, uav, rh, rz, prune=False, **opts))


def test_chunk_bound_is_below_every_exact_distance_of_its_chunk(rng):
    """The float32 lower bound never exceeds the exact squared distance at any step of its chunk,
    also far from the origin (ENU 100 km off) and with UAVs passing right over nodes."""
    for offset in (0.0, 1e5):
        nodes, uav = swarm_scene(rng, 1, 200, 16, 40, offset=offset)
        uav[0, :4, :, :2] = nodes[0, :4, None, :2]  # hovering-over cases: zero horizontal distance
        rh, rz = radii(rng, "per UAV", 1, 16, 40)
        gh, gz = nearest.reach_m(40, 0.1, 20.0, 5.0)
        rh2, rz2 = rh[:, :1] + gh, rz[:, :1] + gz
        d2 = nearest._nearest_dense(nodes, uav, rh[None], rz[None], rh2[None], rz2[None], None)  # min over UAVs
        one = [slice(j, j + 1) for j in range(16)]
        per_uav = np.stack([nearest._nearest_dense(nodes, uav[:, j], rh[None, j], rz[None, j], rh2[None, j],
                                                    rz2[None, j], None)[0] for j in one], -1)  # (N, H, L)
        S = nearest.PRUNE_CHUNK_STEPS
        C = -(-40 // S)
        idx = np.minimum(np.arange(C * S), 39).reshape(C, S)
        f = np.stack([a[:, idx] for a in (uav[0, ..., 0], uav[0, ..., 1], uav[0, ..., 2], rh, rz, rh2, rz2)], 2)
        lb = nearest._ChunkBounds(f, uav[0, :, 0], nodes[0])(nodes[0])  # (N, C, L)
        exact_min = per_uav[:, idx].min(axis=2)  # (N, C, L): each UAV's least exact distance over the chunk
        assert np.all(lb <= exact_min) and np.all(per_uav.min(-1) == d2[0])
        assert np.mean(lb > 0) > 0.5  # and it is a bound that bites


def test_default_prunes_from_the_threshold_and_the_allocator_plan_is_unchanged(rng, monkeypatch):
    """The CU's allocators go through the default: at L = 64, N = 1 000 the plan is the dense one's."""
    nodes, uav = swarm_scene(rng, 1, 1000, 64, 100)
    default = nearest.PRUNE_MIN_PAIRS
    calls = Counting(nearest._nearest_pruned)
    monkeypatch.setattr(nearest, "_nearest_pruned", calls)
    m = Margin(0.1, np.linspace(5, 260, 100), np.linspace(3, 11, 100), v_max_m_s=30.0, vz_max_m_s=30.0)
    fast = AdaptiveAllocator(m).transmit_w(uav, nodes)
    assert calls.calls == 1
    monkeypatch.setattr(nearest, "PRUNE_MIN_PAIRS", 10 ** 9)  # the dense path
    np.testing.assert_array_equal(AdaptiveAllocator(m).transmit_w(uav, nodes), fast)
    assert calls.calls == 1
    small_nodes, small_uav = swarm_scene(rng, 1, 10, 4, 100)  # 40 pairs: below the default threshold
    monkeypatch.setattr(nearest, "PRUNE_MIN_PAIRS", default)
    assert 40 < default <= 1000
    worst_case_distance_m(small_nodes[0], small_uav[0], 5.0, 3.0)
    assert calls.calls == 1


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize("offset,r_h", [(3e11, 5.0), (1e13, 5.0), (0.0, 1e300), (0.0, np.inf)])
def test_pruning_at_the_float32_edges_is_still_exact(rng, offset, r_h):
    """Far-off ENU coordinates (past FLOAT32_SAFE_M: the dense path) and radii past float32's range
    (nothing skipped on them): the same distances, no overflow warnings."""
    nodes, uav = swarm_scene(rng, 1, 100, 8, 30, offset=offset)
    got = worst_case_distance_m(nodes, uav, r_h, 3.0, 20.0, prune=True)
    np.testing.assert_array_equal(got, worst_case_distance_m(nodes, uav, r_h, 3.0, 20.0, prune=False))


def test_pruned_path_refuses_what_the_dense_one_refuses(rng):
    nodes, uav = swarm_scene(rng, 1, 50, 8, 10)
    with pytest.raises(ValueError, match="rotate_rad"):
        worst_case_distance_m(nodes, uav, 5.0, 3.0, 20.0, 0.0, 0.1, 0.6, 4.0, "rotate", prune=True)
    with pytest.raises(ValueError, match="radii"):
        worst_case_distance_m(nodes, uav, -1.0, 3.0, prune=True)
    assert np.isinf(worst_case_distance_m(nodes, uav[:, :0], 5.0, 3.0, prune=True)).all()


def test_allocation_bench_runs_and_finds_the_same_plans(capsys):
    """bench/allocation_scale.py at a small size: both paths, every allocator, identical plans."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "bench" / "allocation_scale.py"
    spec = importlib.util.spec_from_file_location("allocation_scale", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    before = nearest.PRUNE_MIN_PAIRS
    assert bench.main(["--sizes", "8x50", "--ticks", "2"]) == 0
    rows = [r for r in capsys.readouterr().out.splitlines() if r.startswith("| 8 × 50 |")]
    assert len(rows) == 3 and all("| yes |" in r for r in rows)
    assert nearest.PRUNE_MIN_PAIRS == before  # put back
    with pytest.raises(SystemExit, match="LxN"):
        bench.main(["--sizes", "64"])
