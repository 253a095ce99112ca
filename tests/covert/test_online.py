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


def test_a_margin_too_wide_shrinks_and_gives_power_back():
    _, p, v = family_runs("swarm", n_uavs=4, duration_s=50 + H * DT, dt_s=DT, seed=20003, dims=3)
    wide = Margin.linear(H, DT, r0_m=150.0, growth_m_s=30.0, r_z_m=100.0)
    online = OnlineAdaptiveAllocator(wide, target=0.02)
    rows = run_stream(p, v, FailSafeAllocator(online), predictor="ct", nodes=NODES)
    assert online.online.alpha < 0.8  # narrowed from 1
    early = np.mean([r[3] for r in rows[20:100]])
    late = np.mean([r[3] for r in rows[-100:]])
    assert late > early + 0.05, (early, late)


def test_a_known_detection_lifts_alpha_to_what_the_plan_needed():
    """jump: at a detection α goes at once to (1 + jump) × the missed plan's score; without it, one ACI step."""
    base = Margin.linear(H, DT)
    jumpy, plain = OnlineMargin(base, jump=0.25), OnlineMargin(base, jump=0.0)
    for ol in (jumpy, plain):
        ol._update(True, 3.0)
    assert jumpy.alpha == pytest.approx(3.75)
    assert plain.alpha == pytest.approx(np.exp(plain.lr * (1 - plain.target)))
    jumpy._update(True, 0.5)  # a plan that needed less than the α in force: only the ACI step up
    assert jumpy.alpha == pytest.approx(3.75 * np.exp(jumpy.lr * (1 - jumpy.target)))
    with pytest.raises(ValueError, match="jump"):
        OnlineMargin(base, jump=-1.0)
