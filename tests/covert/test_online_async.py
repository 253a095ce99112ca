"""The online learner on asynchronous telemetry: each UAV reporting at about 2.7 Hz at its own
phase (the 2015 APM:Copter tlog's rate), so between its reports its track coasts and at most ticks
only some of a plan's UAVs are reported (covert.online: `_truth`, `_score_alone`, LEARN_COASTING)."""
from __future__ import annotations

import numpy as np
import pytest

from covert.failsafe import FailSafeAllocator
from covert.online import OnlineAdaptiveAllocator, OnlineMargin
from predict.types import Forecast
from tests.covert.test_failsafe import DT, NODES, T0_NS, H, run_stream, slow_heard, swarm_truth
from tests.covert.test_online import _calibrated, _tracks


class _Recording(OnlineMargin):
    """The real learner, keeping what `_truth` said at each tick (t_ns, {uav: position}, reported)."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.seen_truth: list = []
        self._t = 0

    def observe(self, t_ns, tracks, reports=None, stale_s=None):
        self._t = int(t_ns)
        return super().observe(t_ns, tracks, reports, stale_s=stale_s)

    def _truth(self, fresh, reported, ages=None):
        out = super()._truth(fresh, reported, ages)
        self.seen_truth.append((self._t, {u: p.copy() for u, p in out.items()}, set(reported)))
        return out


def _margin(v_max=20.0):
    """A calibrated warm start (as a calibration file gives), growing with the lead."""
    return _calibrated(np.linspace(6.0, 250.0, H), np.linspace(3.0, 60.0, H), v_max=v_max)


def _slow_run(seconds: float, n_uavs: int, seed: int, learn_coasting: bool = False, sigma_m: float = 5.0):
    truth_p, truth_v = swarm_truth(seed, seconds, n_uavs)
    T = truth_p.shape[0] - H
    margin = _margin()
    ol = _Recording(margin, target=0.01)
    ol.learn_coasting = learn_coasting
    fs = FailSafeAllocator(OnlineAdaptiveAllocator(margin, online=ol), expect_uavs=n_uavs)
    rows = run_stream(truth_p, truth_v, fs, heard=slow_heard(T, n_uavs, seed), reports=True, seed=seed,
                      sigma_m=sigma_m)
    return truth_p, ol, rows


def _truth_errors(truth_p, ol, from_tick=100):
    """The learner's truth against the true positions (horizontal, m) at the ticks a UAV reported."""
    out = []
    for t_ns, pos, reported in ol.seen_truth:
        i = int(round((t_ns - T0_NS) * 1e-9 / DT))
        out += [np.linalg.norm(pos[u][:2] - truth_p[i, u - 1, :2]) for u in reported & set(pos) if i >= from_tick]
    return np.array(out)


@pytest.fixture(scope="module")
def slow3():
    return _slow_run(45.0, 3, 2_000_731)


def test_between_slow_reports_the_truth_keeps_its_running_mean(slow3):
    """At 2.7 Hz the track coasts between reports; the running mean of (report - track) must live on
    through that (while the track does), or the learner's truth at each report is that report, with
    its 5 m noise (the plans then read report noise as forecast error). Against the true positions,
    the learner's truth at the reported ticks is well inside the reports' own error."""
    truth_p, ol, _ = slow3
    err = _truth_errors(truth_p, ol)
    rayleigh = 5.0 * np.sqrt(np.pi / 2)  # the reports' own horizontal error at σ = 5 m per axis
    assert len(err) > 200
    assert np.mean(err) < 0.6 * rayleigh


def test_exact_reports_are_the_truth():
    """σ = 0 (an autopilot's positions passed straight): (report - track) carries no noise, so the
    running mean would only lag the report; once GAIN_MIN_N differences are in, the learner's truth
    at a report is that report, the true position."""
    truth_p, ol, _ = _slow_run(20.0, 2, 2_000_733, sigma_m=0.0)
    err = _truth_errors(truth_p, ol, from_tick=120)
    assert len(err) > 40
    assert np.mean(err < 1e-6) > 0.9 and np.max(err) < 0.5  # (a mean restarted with a track lags a little)


def test_plans_made_from_coasting_tracks_are_learned_from_only_when_asked(slow3):
    """Most ticks have some UAV coasting between its reports. By default (LEARN_COASTING off) the
    plans made then are not learned from: most plans are skipped. With it on, those the fail-safe
    still judges fresh (its rate-aware limits, passed as stale_s) are: only the start-up's are."""
    _, ol, rows = slow3
    assert ol.skipped > 0.5 * len(rows)
    _, on, rows_on = _slow_run(20.0, 3, 2_000_731, learn_coasting=True)
    assert on.skipped < 0.25 * len(rows_on)  # the start-up (a fifth of a 20 s run)


def test_asynchronous_reports_are_evidence_for_the_floor_and_no_plan_is_detected(slow3):
    """A step where only some of a plan's UAVs are reported is evidence for those UAVs (each one's
    own score, `_score_alone`): with three UAVs on their own schedules, every step gets the
    evidence floor's most of its plans' steps; before, a step counted only where every UAV was
    reported at once (a few % of the ticks), and the floor never moved. No plan is detected
    against the truth."""
    _, ol, rows = slow3
    n = min(ol._rn, ol._fw)
    seen = ol._rseen[:n].sum(axis=0)
    assert n >= 50 and seen.min() >= 0.3 * n and seen.mean() >= 0.5 * n
    assert sum(r[2] for r in rows) == 0


@pytest.mark.parametrize("v_max", [None, 20.0])
def test_each_uavs_own_score_bounds_the_plans_score(v_max):
    """At a node whose truly nearest UAV is l*, l*'s cylinder alone keeps the node safe at l*'s own
    score, so the largest own score over the UAVs is at least the plan's exact score, at every
    horizontal factor, and equal for one UAV."""
    rng = np.random.default_rng(11)
    for L in (1, 2, 4):
        pred = rng.uniform(0, 500, (L, H, 3))
        pred[..., 2] = rng.uniform(60, 140, (L, 1))
        true = pred + rng.normal(0, 25, (L, H, 3))
        ol = OnlineMargin(_margin(v_max), target=0.01)
        ol.observe(T0_NS, _tracks(T0_NS, pred[:, 0]))
        ol.remember(Forecast(T0_NS, "x", DT, tuple(range(1, L + 1)), pred[:, :, :]), NODES)
        ps, ks = ol.pending, np.array([9])
        w = NODES.p_enu_m
        truth = {u + 1: true[u, 9] for u in range(L)}
        y = true[:, 9]
        d_true = np.linalg.norm(w[:, None] - y[None], axis=-1).min(axis=1)
        pk = pred[None, :, 9]
        sh = np.array([[[ol.s_h[9]]]])
        sz = np.array([[[ol.s_z[9]]]])
        exact = ol._score_exact(ps, ks, pred[None], pk, w, d_true, np.zeros(len(w), bool), sh, sz)
        alone = ol._score_alone(ps, ks, pred[None], pk, w, list(range(L)), truth, sh, sz)
        assert np.all(alone >= exact - 1e-9)
        if L == 1:
            np.testing.assert_allclose(alone, exact, rtol=1e-12)
        else:
            assert np.any(alone > exact + 1e-6)  # a bound, not the same number
