"""The evidence floor's evidence (covert.online, seventh session): vertical factors, start-up plans
and the few outliers it may leave out, and that a detection still lifts α at once."""
from __future__ import annotations

import numpy as np
import pytest

from covert.calibration import run_scores
from covert.online import VERTICAL_FACTORS, OnlineMargin, _Pending
from tests.covert.test_failsafe import DT, T0_NS, H
from tests.covert.test_online import NODES, _calibrated, _one_plan


@pytest.fixture(autouse=True)
def vertical_factors(monkeypatch):
    """The vertical factors on (the default, covert.online.FLOOR_FACTORS_Z); the test without them
    sets them off again."""
    from covert import online
    monkeypatch.setattr(online, "FLOOR_FACTORS_Z", VERTICAL_FACTORS)


def _learner(**kw) -> OnlineMargin:
    """A calibrated warm start whose stream errors are as wide as its shape (no narrowing), so that
    only α moves: the α floor alone is under test."""
    ol = OnlineMargin(_calibrated(np.linspace(3, 60, H), np.full(H, 8.0)), floor="evidence", floor_plans=10,
                      floor_rate=0.9, **kw)
    ol._n[:] = ol.min_samples
    ol._eh[:, -ol.min_samples:] = ol._prior[0][:, None]
    ol._ez[:, -ol.min_samples:] = ol._prior[1][:, None]
    return ol


def _ring(ol: OnlineMargin, n: int, score: float) -> None:
    """n plans come due, scored against reports, each needing `score` × α at its own shape at every
    step (and score / factor at each narrower factor: the most a narrowing can cost)."""
    ol._rn = n
    ol._rseen[:n] = True
    ol._ra[:n] = score / ol._g[None, None, :]
    ol._raz[:n] = score / ol._gz[None, None, :]
    ol._rsh[:n], ol._rsz[:n] = ol._prior
    ol._rseq[:n] = np.arange(n)


def _settle(ol: OnlineMargin, n: int = 60) -> float:
    for _ in range(n):
        ol._refresh_shape()
    return ol.alpha


def _low_plan(ol: OnlineMargin, rng, alt: float = 30.0, L: int = 3):
    """One plan of L UAVs at alt m over the nodes, fed its truth step by step (scored in full)."""
    return _one_plan(ol, rng, L, alt=alt)


@pytest.mark.parametrize("v_max", [None, 20.0])
def test_the_vertical_factors_are_exact_and_bound_a_narrower_vertical_shape_tighter(v_max):
    """Each step is also scored at FLOOR_FACTORS_Z times the plan's vertical shape (exactly
    covert.calibration's score there); with them the bound for a shape whose vertical radius fell
    since is still never below the exact score (fail safe) and no looser than the ratio alone, and
    for a vertical shape that fell 8-fold (a radar-only start-up's) much tighter (UAVs at 30 m over
    the nodes, a 30 m vertical shape: the score is not all vertical there)."""
    rng = np.random.default_rng(7)
    base = _calibrated(np.linspace(3, 60, H), np.full(H, 30.0), v_max)
    ol = OnlineMargin(base, lr_shape=0.0, floor="evidence")
    ol.log_alpha = np.log(49.0)  # never a detection: the plan stays to the end
    p, pred, true = _low_plan(ol, rng)
    vz = 0.0 if v_max is None else v_max
    assert p.steps_z.shape == (H, len(VERTICAL_FACTORS))
    for j, g in enumerate(VERTICAL_FACTORS):
        want = run_scores(pred[None], true[None], NODES.p_enu_m, p.s_h, g * p.s_z, DT, 0.1, v_max_m_s=v_max,
                          vz_max_m_s=vz)[0]
        assert want > 0 and p.steps_z[:, j].max() == pytest.approx(want, rel=1e-6)
    gain = []
    for fh, fz in ((1.0, 0.12), (0.7, 0.15), (0.5, 0.3), (0.8, 0.8), (0.3, 0.05)):
        ol.s_z[:] = fz * p.s_z
        new = ol._rescaled(p.steps[None], p.s_h[None], p.s_z[None], fh * p.s_h[None], az=p.steps_z[None])[0].max()
        old = ol._rescaled(p.steps[None], p.s_h[None], p.s_z[None], fh * p.s_h[None])[0].max()
        ol.s_z[:] = p.s_z
        want = run_scores(pred[None], true[None], NODES.p_enu_m, fh * p.s_h, fz * p.s_z, DT, 0.1,
                          v_max_m_s=v_max, vz_max_m_s=vz)[0]
        assert want * (1 - 1e-9) <= new <= old * (1 + 1e-12), (fh, fz, want, new, old)
        gain.append(old / new)
    assert gain[0] > 2.0, gain  # the ratio alone multiplied the score by 1 / 0.12


def test_one_outlier_plan_no_longer_holds_alpha_up_but_a_detection_still_does():
    """600 plans come due needing 0.5 α, one of them 2.0: the old rule (floor_share 0) holds α at
    (1 + floor_margin) × 2.0; the default leaves floor(target / 4 × 600) = 1 plan out and α falls to
    1.25 × 0.5. Were that plan a detection, it would stay in and hold α."""
    out = {}
    for name, share, det in (("old", 0.0, False), ("new", None, False), ("detection", None, True)):
        ol = _learner(floor_share=share)
        _ring(ol, 600, 0.5)
        ol._ra[100] *= 4.0
        ol._raz[100] *= 4.0
        ol._rdet[100] = det
        ol.log_alpha = np.log(4.0)  # a start-up burst's jumps
        out[name] = _settle(ol)
    assert out["old"] == pytest.approx(2.5, rel=1e-6)
    assert out["new"] == pytest.approx(0.625, rel=1e-6)
    assert out["detection"] == pytest.approx(2.5, rel=1e-6)


def test_start_up_plans_leave_the_evidence_once_floor_plans_later_plans_came_due():
    """The first 30 plans, made while the tracks were younger than STARTUP_S, needed 2.0 α (a
    detection among them), the rest 0.5. While fewer than floor_plans (10) plans came due after the
    last of them α is held at 1.25 × 2.0; then they leave the evidence and α falls to 1.25 × 0.5.
    Not marked young (the old rule), they hold α for the whole ring."""
    for young in (True, False):
        ol = _learner(floor_share=0.0)
        _ring(ol, 35, 0.5)
        ol._ra[:30] *= 4.0
        ol._raz[:30] *= 4.0
        ol._ryoung[:30] = young
        ol._rdet[3] = True
        ol.log_alpha = np.log(4.0)
        assert _settle(ol) == pytest.approx(2.5, rel=1e-6)  # 5 plans after the start-up: still held
        _ring(ol, 41, 0.5)  # 11 after it now (the ring's first 35 unchanged)
        ol._ra[:30] = 2.0 / ol._g[None, None, :]
        ol._raz[:30] = 2.0 / ol._gz[None, None, :]
        assert _settle(ol) == pytest.approx(0.625 if young else 2.5, rel=1e-6)


def test_a_burst_of_detections_lifts_alpha_at_once_and_the_evidence_holds_it():
    """After α has fallen on the evidence, five pending plans are known detected at once (each
    needed 3 × the α it was made with): α jumps at that tick, the α floor pulls it back no lower than
    1.25 × what they needed while they are pending, and when they come due in full they enter the ring as detections
    (never left out) and still hold it."""
    ol = _learner()
    _ring(ol, 600, 0.5)
    ol.log_alpha = np.log(4.0)
    a0 = _settle(ol)
    assert a0 == pytest.approx(0.625, rel=1e-6)
    t0 = T0_NS + 10**10
    burst = []
    for i in range(5):
        steps = np.zeros((H, len(ol._g)))
        steps[20] = 3.0 * a0 / ol._g
        steps_z = np.zeros((H, len(ol._gz)))
        steps_z[20] = 3.0 * a0 / ol._gz
        burst.append(_Pending(t0 + i * 10**8, (1,), np.zeros((1, H, 3)), NODES.p_enu_m, ol._prior[0].copy(),
                              ol._prior[1].copy(), score=3.0 * a0, alpha=a0, done={21}, steps=steps,
                              seen=np.ones(H, bool), steps_z=steps_z))
    ol.pending = burst
    ol.observe(t0 + 25 * 10**8, None)  # nothing seen this tick: only the detections are counted
    need = 3.0 * a0 * 1.25  # what they needed, with the jump's 25 %
    assert ol.missed == 5 and ol.alpha >= need * (1 - 1e-9)  # at once, this tick (the ACI steps on top)
    lifted = _settle(ol)
    assert lifted == pytest.approx(need, rel=1e-6)  # pending: in the evidence, which holds α there
    ol.observe(t0 + 4 * 10**8 + H * 10**8, None)  # all five come due in full
    assert not ol.pending and ol._rdet[[600 % ol._fw + i for i in range(5)]].all()
    assert _settle(ol) == pytest.approx(lifted, rel=1e-6)  # in the ring as detections: never left out


def test_without_vertical_factors_the_floor_runs_on_the_ratio_bound(monkeypatch):
    """FLOOR_FACTORS_Z empty (the sixth session's scoring): plans carry no vertical columns, the
    evidence's blocks still form and α still falls to (1 + floor_margin) × the evidence's score."""
    import covert.online as online
    monkeypatch.setattr(online, "FLOOR_FACTORS_Z", online.FLOOR_FACTORS[1:1])
    ol = _learner()
    assert ol._raz.shape[-1] == 0
    _ring(ol, 600, 0.5)
    ol.log_alpha = np.log(4.0)
    assert _settle(ol) == pytest.approx(0.625, rel=1e-6)
