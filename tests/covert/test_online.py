"""Margins that learn online (covert.online) with the real tracker, predictor and allocators."""
from __future__ import annotations

import numpy as np
import pytest

from covert.adaptive import AdaptiveAllocator, Margin
from covert.calibration import run_scores
from covert.failsafe import FailSafeAllocator
from covert.online import OnlineAdaptiveAllocator, OnlineMargin
from covert.types import Nodes
from link.families import family_runs
from predict.types import Forecast
from tests.covert.test_failsafe import DT, T0_NS, H, run_stream
from tracking.types import Track, TrackSet

NODES = Nodes.uniform(25, 500.0, 5)


def _tracks(t_ns, p):
    return TrackSet(t_ns, tuple(Track(i + 1, t_ns, np.asarray(x, float), np.zeros(3), np.eye(6), 5.0, "confirmed",
                                      t_ns) for i, x in enumerate(p)))


def _reports(t_ns, p, age_ns=0):
    """Position reports received age_ns before t_ns, flying +x at 10 m/s (carried to t_ns)."""
    from tracking.radar import truth_reports
    p = np.asarray(p, float) - [10.0 * age_ns * 1e-9, 0.0, 0.0]
    return truth_reports(t_ns - age_ns, p, np.tile([10.0, 0.0, 0.0], (len(p), 1)))


@pytest.mark.parametrize("v_max,by", [(None, "tracks"), (20.0, "tracks"), (20.0, "reports")])
def test_a_plans_score_is_the_exact_calibration_score(v_max, by):
    """Fed the truth step by step, the learner's score of a plan is covert.calibration's exact
    per-run score of the same forecast and truth. With reports, they are the truth (the tracks
    may lag: here they are 30 m off)."""
    rng = np.random.default_rng(4)
    L = 3
    pred = rng.uniform(0, 500, (L, 1, 3)) + np.cumsum(rng.normal(0, 2, (L, H, 3)), axis=1)
    pred[..., 2] = 100.0
    true = pred + np.cumsum(rng.normal(0, 1.5, (L, H, 3)), axis=1)
    base = Margin.linear(H, DT)
    ol = OnlineMargin(base, lr_shape=0.0, alpha_range=(0.05, 50.0))
    ol.log_alpha = np.log(49.0)  # too wide to be exceeded: the plan stays pending to the end
    ol.observe(T0_NS, _tracks(T0_NS, pred[:, 0]))  # the UAVs are confirmed and fresh when it is made
    ol.remember(Forecast(T0_NS, "x", DT, tuple(range(1, L + 1)), pred), NODES)
    if v_max is not None:
        ol.base = Margin(DT, base.radius_h_m, base.radius_z_m, v_max_m_s=v_max)
    p = ol.pending[0]
    def feed(k):
        t = T0_NS + k * 10**8
        if by == "tracks":
            ol.observe(t, _tracks(t, true[:, k - 1]))
        else:
            ol.observe(t, _tracks(t, true[:, k - 1] + [30.0, 0.0, 0.0]), _reports(t, true[:, k - 1], 4 * 10**7))

    for k in range(1, H):
        feed(k)
    want = run_scores(pred[None], true[None], NODES.p_enu_m, ol.s_h, ol.s_z, DT, 0.1, v_max_m_s=v_max)[0]
    feed(H)
    assert want > 0 and p.score == pytest.approx(want, rel=1e-6)
    assert ol.scored == 1 and ol.missed == 0 and ol.pending == []


def test_plans_from_untrusted_tracks_are_not_learned_from():
    ol = OnlineMargin(Margin.linear(H, DT))
    fc = Forecast(T0_NS, "x", DT, (1, 2), np.full((2, H, 3), 100.0))
    ol.observe(T0_NS, _tracks(T0_NS, [[0, 0, 100]]))  # only UAV 1 confirmed and fresh
    ol.remember(fc, NODES)
    assert ol.pending == [] and ol.skipped == 1
    ol.observe(T0_NS, _tracks(T0_NS, [[0, 0, 100], [50, 0, 100]]))
    ol.remember(fc, NODES)
    assert len(ol.pending) == 1


def test_a_per_uav_staleness_limit_overrides_stale_after_s():
    """stale_s: a UAV whose telemetry comes at 2.7 Hz is fresh 0.6 s after its last update under its
    own limit (1.0 s), while the other UAV, not in stale_s, keeps stale_after_s (0.5 s); the
    allocator passes the limits through. A bad limit is refused."""
    last = T0_NS - 6 * 10**8  # both tracks last updated 0.6 s ago
    ts = TrackSet(T0_NS, tuple(Track(i + 1, T0_NS, np.array([50.0 * i, 0, 100]), np.zeros(3), np.eye(6), 5.0,
                                     "confirmed", last) for i in range(2)))
    ol = OnlineMargin(Margin.linear(H, DT))
    ol.observe(T0_NS, ts)
    assert ol._trusted == set()  # 0.6 s > 0.5 s: both stale
    ol.observe(T0_NS, ts, stale_s={1: 1.0})
    assert ol._trusted == {1}
    ol.observe(T0_NS, ts, stale_s={1: 1.0, 2: 0.3})
    assert ol._trusted == {1}
    al = OnlineAdaptiveAllocator(Margin.linear(H, DT))
    assert al.observes_staleness
    al.observe(T0_NS, ts, None, stale_s={1: 1.0, 2: 1.0})
    assert al.online._trusted == {1, 2}
    with pytest.raises(ValueError, match="stale_s"):
        ol.observe(T0_NS, ts, stale_s={1: 0.0})


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="target"):
        OnlineMargin(Margin.linear(), target=1.5)
    with pytest.raises(ValueError, match="lr"):
        OnlineMargin(Margin.linear(), lr=0.0)


def test_warm_start_from_the_calibration_file(tmp_path):
    m = Margin(DT, np.linspace(5, 80, H), np.full(H, 10.0), alpha=2.0, target=0.02, quantile=0.97, v_max_m_s=20.0)
    m.save(tmp_path / "margin.json")
    al = OnlineAdaptiveAllocator.from_file(tmp_path / "margin.json")
    assert al.online.alpha == pytest.approx(2.0) and al.online.target == 0.02 and al.online.q == 0.97
    assert np.allclose(al.online.margin().radius_h_m, m.radius_h_m)
    rec = al.margin_record(T0_NS)
    assert rec["alpha"] == pytest.approx(2.0) and rec["scored"] == 0 and rec["miss_rate"] is None
    assert len(rec["radius_h_m"]) == H


def test_off_swarm_the_margin_grows_until_the_detection_rate_is_held():
    """Circling vehicles, the constant-velocity forecast and a warm start far too narrow: the
    plain adaptive allocator is detected on most plans; the online one learns a wider margin and
    its detection rate against the *true* paths falls well below (and its own count nears target)."""
    _, p, v = family_runs("circles", n_uavs=3, duration_s=70 + H * DT, dt_s=DT, seed=20002, dims=3)
    narrow = Margin.linear(H, DT, r0_m=2.0, growth_m_s=1.0, r_z_m=3.0)
    bare = run_stream(p, v, FailSafeAllocator(AdaptiveAllocator(narrow)), predictor="cv", nodes=NODES)
    online = OnlineAdaptiveAllocator(narrow, target=0.02)
    rows = run_stream(p, v, FailSafeAllocator(online), predictor="cv", nodes=NODES)
    late = slice(400, None)  # after 40 s
    pd_bare = np.mean([r[2] for r in bare[late]])
    pd_online = np.mean([r[2] for r in rows[late]])
    assert pd_bare > 0.5
    assert pd_online < 0.2 * pd_bare, (pd_bare, pd_online)
    assert online.online.alpha > 3.0  # it had to widen
    assert online.online.miss_rate < 0.5 * pd_bare  # the learner's own running count, start included
    assert np.mean([r[3] for r in rows[late]]) > 0.05  # and it still transmits (paying for the bad start)


@pytest.mark.parametrize("shape", ["track", "window"])
def test_a_margin_too_wide_shrinks_and_gives_power_back(shape):
    """The old learner (shape="track", ACI α) narrows α; the window shape narrows the radii themselves."""
    _, p, v = family_runs("swarm", n_uavs=4, duration_s=50 + H * DT, dt_s=DT, seed=20003, dims=3)
    wide = Margin.linear(H, DT, r0_m=150.0, growth_m_s=30.0, r_z_m=100.0)
    kw = dict(shape="track", cold_alpha=1.0) if shape == "track" else {}
    online = OnlineAdaptiveAllocator(wide, online=OnlineMargin(wide, target=0.02, **kw))
    rows = run_stream(p, v, FailSafeAllocator(online), predictor="ct", nodes=NODES)
    if shape == "track":
        assert online.online.alpha < 0.8  # narrowed from 1
    else:
        r = online.online.margin().radius_h_m
        assert r.mean() < 0.5 * wide.radius_h_m.mean() and r[0] < 0.5 * wide.radius_h_m[0], r[[0, 49, 99]]
    early = np.mean([r[3] for r in rows[20:100]])
    late = np.mean([r[3] for r in rows[-100:]])
    assert late > early + 0.05, (early, late)


def test_a_known_detection_lifts_alpha_to_what_the_plan_needed():
    """jump: at a detection α goes at once to (1 + jump) × the missed plan's score, at most doubling it;
    without it, one ACI step."""
    base = Margin.linear(H, DT)
    jumpy, plain = OnlineMargin(base, jump=0.25, cold_alpha=1.0), OnlineMargin(base, jump=0.0, cold_alpha=1.0)
    for ol in (jumpy, plain):
        ol._update(True, 1.5)
    assert jumpy.alpha == pytest.approx(1.875)
    assert plain.alpha == pytest.approx(np.exp(plain.lr * (1 - plain.target)))
    jumpy._update(True, 0.5)  # a plan that needed less than the α in force: only the ACI step up
    a = 1.875 * np.exp(jumpy.lr * (1 - jumpy.target))
    assert jumpy.alpha == pytest.approx(a)
    jumpy._update(True, 100.0)  # one outlier score: α doubles, no more
    assert jumpy.alpha == pytest.approx(2 * a)
    with pytest.raises(ValueError, match="jump"):
        OnlineMargin(base, jump=-1.0)


OLD = dict(shape="track", cold_alpha=1.0, noise_sigmas=0.0)  # the learner before the window shape


def test_the_window_shape_is_the_quantile_seen_and_widens_the_steps_not_yet_seen():
    """A hovering UAV forecast 100 m from where it is: every seen step's shape becomes 100 m (the
    q-quantile of what was seen, its floor), the steps not yet seen enough are widened to 100 m times
    the prior's growth, and the shape never falls with the step."""
    base = Margin.linear(H, DT)
    ol = OnlineMargin(base, window=200, min_samples=20, cold_alpha=1.0, noise_sigmas=0.0)
    p0 = np.array([[250.0, 250.0, 100.0]])
    for i in range(61):
        t = T0_NS + i * 10**8
        ol.observe(t, _tracks(t, p0 + [100.0, 0.0, 0.0]))
        ol.remember(Forecast(t, "x", DT, (1,), np.repeat(p0[:, None], H, axis=1)), NODES)
    ol._refresh_shape()
    n = np.minimum(ol._n, ol.window)
    learned = np.flatnonzero(n >= 20)
    assert learned.max() == 40 and np.allclose(ol.s_h[learned], 100.0), ol.s_h[learned]
    prior = base.radius_h_m
    assert np.allclose(ol.s_h[41:], 100.0 * prior[41:] / prior[40])  # widened from the last learned step
    assert np.all(np.diff(ol.s_h) >= 0) and np.allclose(ol.s_z[learned], 0.01)  # no vertical error: the floor


def test_report_noise_is_estimated_and_not_learned_as_forecast_error():
    """Reports with radar noise (σ = 5 m) around a perfectly forecast UAV: the learner estimates its
    truth's own noise from the (report − track) spread and, with noise_sigmas, keeps it out of the
    shape; without, the shape grows to the noise."""
    from tracking.radar import RadarConfig, RadarModel, truth_reports
    base = Margin.linear(H, DT, r0_m=1.0, growth_m_s=0.1, r_z_m=1.0)
    shapes = {}
    for ns in (0.0, 2.0):
        radar = RadarModel(RadarConfig(sigma_m=5.0, seed=7))
        ol = OnlineMargin(base, window=400, min_samples=50, noise_sigmas=ns, lr=1e-3)
        p0 = np.array([[250.0, 250.0, 100.0]])
        for i in range(200):
            t = T0_NS + i * 10**8
            ol.observe(t, _tracks(t, p0), radar.observe(t, truth_reports(t, p0, np.zeros((1, 3)))))
            ol.remember(Forecast(t, "x", DT, (1,), np.repeat(p0[:, None], H, axis=1)), NODES)
        ol._refresh_shape()
        g = ol.bias_ewma
        want = 5.0 * np.sqrt(g / (2 - g))
        assert ol._noise[1][1] == pytest.approx(want, rel=0.35) and ol._noise[1][0] == pytest.approx(want * 2**0.5, rel=0.35)
        shapes[ns] = (ol.s_h[:50].mean(), ol.s_z[:50].mean())
    assert shapes[0.0][0] > 2 * want and shapes[0.0][1] > 1.5 * want  # the noise, learned as error
    assert shapes[2.0][0] < 0.6 * shapes[0.0][0] and shapes[2.0][1] < 0.9 * shapes[0.0][1], shapes


def test_delayed_detection_bursts_are_held_from_the_default_margin():
    """A swarm stream, the ct forecast, the CU's default (uncalibrated) margin and the reports as the CU
    passes them: the old learner (slow per-step quantile tracking, ACI α from 1) meets its late-step
    errors only as bursts of plans already issued and ends above 2 % against the true paths; the
    window shape and the cold start hold it under 2 % with power to spare."""
    _, p, v = family_runs("swarm", n_uavs=4, duration_s=60 + H * DT, dt_s=DT, seed=20006, dims=3)
    out = {}
    for name, kw in (("old", OLD), ("new", {})):
        al = OnlineAdaptiveAllocator(Margin.linear(), online=OnlineMargin(Margin.linear(), **kw))
        rows = run_stream(p, v, FailSafeAllocator(al, expect_uavs=4), predictor="ct", nodes=NODES, reports=True)
        out[name] = (np.mean([r[2] for r in rows]), np.mean([r[3] for r in rows]), al.online.miss_rate)
    assert out["old"][0] > 0.02, out  # the stream has the bursts
    assert out["new"][0] <= 0.02 and out["new"][2] <= 0.02 and out["new"][1] > 0.45, out


def test_report_noise_does_not_starve_an_easy_stream():
    """Circles, cv, a margin far too narrow, the reports (σ = 5 m) passed as the CU does: the old learner
    counted the noise as forecast error and ended near 1 % used power (the window shape alone: 12 %);
    with noise_sigmas = 2 the plans keep over 40 % of what the tracks alone would give, and stay
    undetected."""
    _, p, v = family_runs("circles", n_uavs=3, duration_s=70 + H * DT, dt_s=DT, seed=20002, dims=3)
    narrow = Margin.linear(H, DT, r0_m=2.0, growth_m_s=1.0, r_z_m=3.0)
    late = slice(400, None)
    used = {}
    for reports in (False, True):
        online = OnlineAdaptiveAllocator(narrow, online=OnlineMargin(narrow, target=0.02, noise_sigmas=2.0))
        rows = run_stream(p, v, FailSafeAllocator(online), predictor="cv", nodes=NODES, reports=reports)
        used[reports] = np.mean([r[3] for r in rows[late]])
        assert np.mean([r[2] for r in rows[late]]) < 0.02
    assert used[True] > 0.2 and used[True] > 0.4 * used[False], used


@pytest.mark.parametrize("reach", [False, True])
def test_many_nodes_score_by_a_conservative_bound_that_is_nearly_exact(reach):
    """Above exact_limit nodes x UAVs a plan's score is the O(L) bound max(e_h/s_h, e_z/s_z) (and the
    reach ball's): never below the exact score (so never fewer misses: fail safe), and within a
    small factor of it (here the exact score is a median 0.23-0.37 of the bound: ground nodes under
    UAVs at 60-120 m do not line up with every error, so at that scale the learner widens more)."""
    from covert.online import _Pending
    rng = np.random.default_rng(8)
    base = Margin.linear()
    if reach:
        from dataclasses import replace
        base = replace(base, v_max_m_s=30.0, vz_max_m_s=30.0)
    om = OnlineMargin(base)
    B, L, H, N = 40, 4, 100, 2000
    nodes = np.c_[rng.uniform(0, 500, (N, 2)), np.zeros(N)]
    pred = np.c_[rng.uniform(100, 400, (B * L, 2)), rng.uniform(60, 120, B * L)].reshape(B, L, 1, 3) \
        + np.cumsum(rng.normal(0, 1.5, (B, L, H, 3)), axis=2)
    ps = [_Pending(0, (1, 2, 3, 4), pred[i], nodes, om.s_h.copy(), om.s_z.copy()) for i in range(B)]
    ks = rng.integers(5, H, B)
    y = pred[0, :, 0] + rng.normal(0, 25, (L, 3))  # where the UAVs really are (one truth for the group)
    seen = [0, 1, 2, 3]
    b = np.arange(B)
    pk = pred[b, :, ks]
    sh = np.maximum(np.stack([p.s_h for p in ps])[b, ks], 1e-9)[:, None, None]
    sz = np.maximum(np.stack([p.s_z for p in ps])[b, ks], 1e-9)[:, None, None]
    d_true = np.linalg.norm(nodes[:, None] - y[None], axis=-1).min(axis=1)
    capped = np.zeros(N, bool)
    exact = om._score_exact(ps, ks, pred, pk, nodes, d_true, capped, sh, sz)
    bound = om._score_bound(ps, ks, pred, pk, seen, y, sh, sz)
    assert np.all(bound >= exact - 1e-9)
    assert np.median(exact / bound) > 0.15 and np.mean(exact > 0) > 0.5
    assert OnlineMargin(base).exact_limit == 1000  # the CU's 25 nodes x 4 UAVs stay exact


def _calibrated(r_h, r_z, v_max=20.0):
    """A margin as a calibration writes it (n_runs > 0: a calibrated warm start)."""
    return Margin(DT, np.asarray(r_h, float), np.asarray(r_z, float), alpha=1.0, target=0.01, quantile=0.99,
                  n_runs=500, v_max_m_s=v_max, vz_max_m_s=v_max)


def _one_plan(ol, rng, L=3, step_sd=1.5, alt=100.0):
    """Feed one plan (L UAVs at alt m) and its truth step by step; returns the plan (scored in full)
    and (pred, true)."""
    pred = rng.uniform(0, 500, (L, 1, 3)) + np.cumsum(rng.normal(0, 2, (L, H, 3)), axis=1)
    pred[..., 2] = alt
    true = pred + np.cumsum(rng.normal(0, step_sd, (L, H, 3)), axis=1)
    ol.observe(T0_NS, _tracks(T0_NS, pred[:, 0]))
    ol.remember(Forecast(T0_NS, "x", DT, tuple(range(1, L + 1)), pred), NODES)
    p = ol.pending[-1]
    for k in range(1, H + 1):
        t = T0_NS + k * 10**8
        ol.observe(t, _tracks(t, true[:, k - 1]))
    return p, pred, true


@pytest.mark.parametrize("v_max", [None, 20.0])
def test_the_evidence_floor_scores_each_step_at_its_factors_exactly_and_bounds_the_rest(v_max):
    """floor="evidence": a plan's steps are scored at FLOOR_FACTORS times its horizontal shape, each
    exactly covert.calibration's score of that shape; the bound it uses for a shape in between (and
    a narrower vertical one) is never below the exact score of that shape (fail safe)."""
    from covert.online import FLOOR_FACTORS
    rng = np.random.default_rng(5)
    base = _calibrated(np.linspace(3, 60, H), np.full(H, 8.0), v_max)
    ol = OnlineMargin(base, lr_shape=0.0, floor="evidence")
    ol.log_alpha = np.log(49.0)  # never a detection: the plan stays to the end
    p, pred, true = _one_plan(ol, rng)
    assert p.steps.shape == (H, len(FLOOR_FACTORS))
    for j, g in enumerate(FLOOR_FACTORS):
        want = run_scores(pred[None], true[None], NODES.p_enu_m, g * p.s_h, p.s_z, DT, 0.1, v_max_m_s=v_max,
                          vz_max_m_s=0.0 if v_max is None else v_max)[0]
        assert want > 0 and p.steps[:, j].max() == pytest.approx(want, rel=1e-6)
    for fh, fz in ((0.7, 1.0), (0.33, 1.0), (0.02, 1.0), (0.5, 0.8)):
        ol.s_z[:] = fz * p.s_z
        bound = ol._rescaled(p.steps[None], p.s_h[None], p.s_z[None], fh * p.s_h[None])[0]
        ol.s_z[:] = p.s_z
        want = run_scores(pred[None], true[None], NODES.p_enu_m, fh * p.s_h, fz * p.s_z, DT, 0.1,
                          v_max_m_s=v_max, vz_max_m_s=0.0 if v_max is None else v_max)[0]
        assert bound.max() >= want * (1 - 1e-9) and bound.max() <= 2.0 * want, (fh, fz, bound.max(), want)


def test_the_evidence_floor_narrows_a_calibrated_margin_only_on_evidence_and_gives_power_back():
    """From a calibrated warm start far wider than the stream needs (the swarm with ct), floor="calibrated"
    (the old rule) never narrows the shape below the calibrated one; floor="evidence" keeps it there
    until floor_plans plans have been scored in full, then narrows it (and α) where the plans' own
    scores allow: more power, and the true paths still undetected. Scored on the tracks alone (no
    reports: a tracker's lag unseen), it never narrows."""
    _, p, v = family_runs("swarm", n_uavs=4, duration_s=60 + H * DT, dt_s=DT, seed=20004, dims=3)
    wide = _calibrated(np.linspace(40.0, 800.0, H), np.full(H, 60.0))
    runs = {}
    for floor in ("calibrated", "evidence"):
        ol = OnlineMargin(wide, floor=floor, floor_plans=100)
        seen = []  # (scored in full so far, the smallest floor factor) per tick
        al = OnlineAdaptiveAllocator(wide, online=ol)
        fs = FailSafeAllocator(al)
        orig = al.allocate
        object.__setattr__(al, "allocate", lambda fc, nodes: (seen.append((ol._rn, float(ol.c.min()))), orig(fc, nodes))[1])
        runs[floor] = (ol, run_stream(p, v, fs, predictor="ct", nodes=NODES, reports=True), seen)
    ol_c, rows_c, _ = runs["calibrated"]
    ol_e, rows_e, seen = runs["evidence"]
    assert np.all(ol_c.s_h >= ol_c._prior[0] - 1e-9)
    assert all(c == 1.0 for n, c in seen if n < 100)  # no narrowing before the evidence is in
    r_c, r_e = ol_c.margin().radius_h_m, ol_e.margin().radius_h_m
    assert np.all(r_e[1:] < 0.8 * r_c[1:]) and r_e.mean() < 0.7 * r_c.mean(), (r_c[[1, 49, 99]], r_e[[1, 49, 99]])
    late = slice(450, None)
    used_c, used_e = (np.mean([r[3] for r in rows[late]]) for rows in (rows_c, rows_e))
    assert used_e > used_c + 0.05, (used_c, used_e)
    assert np.mean([r[2] for r in rows_e]) <= 0.01
    rec = ol_e.record(T0_NS)
    assert rec["floor"] == pytest.approx(ol_e.c[-1]) and ol_c.record(T0_NS)["floor"] is None
    blind = OnlineMargin(wide, floor="evidence", floor_plans=100)  # scored on the tracks alone: no evidence
    run_stream(p, v, FailSafeAllocator(OnlineAdaptiveAllocator(wide, online=blind)), predictor="ct", nodes=NODES)
    assert blind.scored > 400 and blind._rn > 400 and not blind._rseen.any() and np.all(blind.c == 1.0)
    assert np.all(blind.s_h >= blind._prior[0] - 1e-9)


def test_a_detection_in_the_evidence_widens_the_floor_at_once():
    """The evidence floor goes back up as soon as a detection is known: a pending plan whose step k
    scored above α pulls c_k (and the steps after it) up at the next refresh, whatever the rate."""
    base = _calibrated(np.linspace(3, 60, H), np.full(H, 8.0))
    ol = OnlineMargin(base, floor="evidence", floor_plans=10, alpha_floor=False)  # c alone
    G = len(ol._g)
    ol._rn = 20  # 20 plans scored in full, all far inside their margins
    ol._ra[:20] = 0.01 * ol._g[None, None, :] ** -1.0
    ol._rsh[:20], ol._rsz[:20] = ol._prior
    ol._rseen[:20] = True  # scored against reports
    ol._n[:] = ol.min_samples
    ol._eh[:, -ol.min_samples:] = 0.05 * ol._prior[0][:, None]  # the stream's errors: 5 % of the shape
    ol._ez[:, -ol.min_samples:] = 0.05 * ol._prior[1][:, None]
    for _ in range(200):
        ol._refresh_shape()
    assert ol.c[1:].max() < 0.1 and ol.c[0] == 1.0
    k = 40
    steps = np.zeros((H, G))
    steps[k] = ol.alpha * 0.9 / ol._g  # a step that needed 0.9 α at the plan's own shape
    ol.pending.append(type("P", (), {})())  # a minimal pending plan: what _floor_evidence reads
    ol.pending[-1].__dict__.update(done={k + 1}, steps=steps, s_h=ol._prior[0].copy(), s_z=ol._prior[1].copy())
    ol._refresh_shape()
    assert ol.c[k] > 0.5 and np.all(ol.s_h[k:] >= 0.7 * ol._prior[0][k])
    assert ol.c[k - 10] < 0.1  # the steps it did not touch stay narrow


def test_alpha_inflated_beyond_the_evidence_falls_at_the_floor_rate_not_below_it():
    """floor="evidence": α above (1 + floor_margin) × the evidence's largest score falls at most
    floor_rate per refresh, and stops there; without the evidence (too few plans) it stays."""
    base = _calibrated(np.linspace(3, 60, H), np.full(H, 8.0))
    ol = OnlineMargin(base, floor="evidence", floor_plans=10, floor_rate=0.9)
    ol._n[:] = ol.min_samples
    ol._eh[:, -ol.min_samples:] = ol._prior[0][:, None]  # errors as wide as the shape: no narrowing
    ol._ez[:, -ol.min_samples:] = ol._prior[1][:, None]
    ol.log_alpha = np.log(4.0)  # a start-up burst's jump
    ol._rn = 9
    ol._rseen[:9] = True
    ol._refresh_shape()
    assert ol.alpha == pytest.approx(4.0)  # 9 plans: not yet evidence
    ol._rn = 20
    ol._rseen[:20] = True
    ol._ra[:20] = 0.8 / ol._g[None, None, :]  # every step needed 0.8 at its shape
    ol._rsh[:20], ol._rsz[:20] = ol._prior
    ol._refresh_shape()
    assert ol.alpha == pytest.approx(3.6)  # one step of floor_rate
    for _ in range(50):
        ol._refresh_shape()
    assert ol.alpha == pytest.approx(0.8 * 1.25, rel=1e-6)
    assert np.allclose(ol.s_h, ol._prior[0])  # the errors' quantile is the calibrated shape: no narrowing


def test_the_newest_plans_early_steps_lift_the_floor_of_their_later_steps():
    """_lead: a pending plan whose latest scored step j (from 1 s on) is near the limit lifts the
    floor of the steps after j at once (its later steps come due only later); the steps up to j
    keep theirs; a plan scored only below 1 s (report noise dominates there) lifts nothing."""
    base = _calibrated(np.linspace(3, 60, H), np.full(H, 8.0))
    ol = OnlineMargin(base, floor="evidence", floor_plans=10, alpha_floor=False)
    G = len(ol._g)
    ol._rn = 20
    ol._ra[:20] = 0.01 / ol._g[None, None, :]
    ol._rsh[:20], ol._rsz[:20] = ol._prior
    ol._rseen[:20] = True
    ol._n[:] = ol.min_samples
    ol._eh[:, -ol.min_samples:] = 0.05 * ol._prior[0][:, None]
    ol._ez[:, -ol.min_samples:] = 0.05 * ol._prior[1][:, None]
    for _ in range(200):
        ol._refresh_shape()
    narrow = ol.c.copy()
    assert narrow[1:].max() < 0.1
    ol._rsh[:20], ol._rsz[:20] = ol.s_h, ol.s_z  # the ring's plans were made with the narrowed shape

    def pending(j, x):
        steps = np.zeros((H, G))
        steps[:j] = 0.01 / ol._g
        steps[j - 1] = x * ol.alpha / ol._g  # the latest scored step (1-based j) needed x α at its shape
        P = type("P", (), {})()
        P.__dict__.update(done=set(range(1, j + 1)), steps=steps, s_h=ol.s_h.copy(), s_z=ol.s_z.copy())
        return P

    ol.pending = [pending(5, 0.7)]  # 0.5 s: not a lead
    ol._refresh_shape()
    assert ol.c[1:].max() < 0.1
    ol.pending = [pending(30, 0.7)]  # 3 s, at 0.7 α: the steps after it need c ≥ (s_30 / prior_30) · 0.7 · 1.25
    ol._refresh_shape()
    assert np.all(ol.c[30:] >= 0.7 * 1.25 * ol.s_h[29] / ol._prior[0][29] - 1e-9) and ol.c[30:].min() > ol.c[28]
    assert ol.c[1:29].max() < 0.1
