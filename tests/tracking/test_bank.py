"""Filter banks (tracking/bank.py) and the one filter step (tracking.filters.step): the numpy
bank against the filterpy-object reference with reported velocities, gaps and the gate; slot
management; the batch tracker as the same step."""
from __future__ import annotations

import numpy as np
import pytest

from link.families import family_batch
from tracking import filters as fl
from tracking.bank import FilterpyBank, NumpyBank
from tracking.batch import track_runs
from tracking.config import TrackerConfig
from tracking.radar import truth_reports
from tracking.tracker import KalmanTracker

DT_NS = 100_000_000


@pytest.fixture(scope="module")
def circling():
    """Held-out circles (either sign) and near-hover vehicles: (p, v) (T, 4, 3), 12 s at 10 Hz."""
    _, p1, v1 = family_batch("circles", [9600], 2, 12.0, 0.1)
    _, p2, v2 = family_batch("near_hover", [9600], 2, 12.0, 0.1)
    return np.concatenate([p1[0], p2[0]], axis=1), np.concatenate([v1[0], v2[0]], axis=1)


@pytest.mark.parametrize("swarm_aware", [False, True])
def test_numpy_bank_equals_filterpy_bank_with_velocity_gaps_and_gate(circling, swarm_aware):
    """Same reports into both banks: some with velocity, some without, irregular gaps, and
    jumps the gate rejects. Estimates, covariances and the gate's verdicts agree."""
    p, v = circling
    cfg = TrackerConfig(swarm_aware=swarm_aware)
    rng = np.random.default_rng(1)
    a, b = NumpyBank(cfg, capacity=2), FilterpyBank(cfg)
    z0 = p[0] + rng.normal(0, 5, p[0].shape)
    sa = [a.alloc(z, 0.0, swarm=True, v=v[0, i]) for i, z in enumerate(z0)]
    sb = [b.alloc(z, 0.0, swarm=True, v=v[0, i]) for i, z in enumerate(z0)]
    last = np.zeros(4)
    rejected = 0
    for k in range(1, 90):
        rows = [i for i in range(4) if rng.random() < 0.8]          # 20 % missing: irregular dt
        if not rows:
            continue
        z = p[k, rows] + rng.normal(0, 5, (len(rows), 3))
        if k in (40, 41, 70):
            z[0] += 300.0                                            # a jump: outside the gate
        vel = v[k, rows] + rng.normal(0, 0.5, (len(rows), 3))
        vel[rng.random(len(rows)) < 0.3] = np.nan                   # some reports carry none
        dt = 0.1 * k - last[rows]
        ra = a.update([sa[i] for i in rows], z, dt, vel, gate_chi2=cfg.gate_ident_chi2)
        rb = b.update([sb[i] for i in rows], z, dt, vel, gate_chi2=cfg.gate_ident_chi2)
        np.testing.assert_array_equal(ra.accepted, rb.accepted)
        np.testing.assert_allclose(ra.d2, rb.d2, rtol=1e-6, atol=1e-6)
        rejected += int((~ra.accepted).sum())
        last[np.array(rows)[ra.accepted]] = 0.1 * k
        np.testing.assert_allclose(ra.pv, rb.pv, atol=1e-7)
        np.testing.assert_allclose(ra.C, rb.C, atol=1e-6)
        ea, eb = a.estimate(sa, 0.1 * k + 0.05 - last), b.estimate(sb, 0.1 * k + 0.05 - last)
        np.testing.assert_allclose(ea[0], eb[0], atol=1e-7)
        np.testing.assert_allclose(ea[1], eb[1], atol=1e-6)
    assert rejected >= 3
    for s1, s2 in zip(sa, sb):
        np.testing.assert_allclose(a.mode_prob(s1), b.mode_prob(s2), atol=1e-8)


def test_gate_leaves_a_rejected_filter_untouched(circling):
    p, _ = circling
    cfg = TrackerConfig()
    bank = NumpyBank(cfg)
    rng = np.random.default_rng(5)
    slots = [bank.alloc(z) for z in p[0]]
    for k in range(1, 30):
        bank.update(slots, p[k] + rng.normal(0, 5, (4, 3)), np.full(4, 0.1))
    before = {k: getattr(bank.fs, k)[slots].copy() for k in ("x", "P", "mu", "xv", "Pv", "muv", "n_updates")}
    post = bank.post_pv[slots].copy()
    z = p[30] + rng.normal(0, 5, (4, 3))
    z[1] += 200.0
    r = bank.update(slots, z, np.full(4, 0.1), gate_chi2=cfg.gate_ident_chi2)
    assert r.accepted.tolist() == [True, False, True, True] and r.d2[1] > 1000 > cfg.gate_ident_chi2 > r.d2[0]
    for k, old in before.items():
        new = getattr(bank.fs, k)[slots]
        np.testing.assert_array_equal(new[1], old[1])
        assert not np.array_equal(new[0], old[0])
    np.testing.assert_array_equal(bank.post_pv[slots[1]], post[1])
    np.testing.assert_array_equal(r.pv[1], post[1])


def test_slots_grow_free_and_reuse():
    cfg = TrackerConfig()
    bank = NumpyBank(cfg, capacity=1)
    rng = np.random.default_rng(2)
    slots = [bank.alloc(rng.uniform(0, 500, 3)) for _ in range(9)]
    assert sorted(slots) == list(range(9)) and bank.fs.x.shape[0] >= 9
    bank.free(slots[3])
    assert bank.n_updates[slots[3]] == 0 and not bank.member[slots[3]]
    assert bank.alloc(np.zeros(3)) == slots[3]
    pv, C = bank.estimate(slots, np.zeros(9))                   # dt = 0: the posteriors themselves
    np.testing.assert_array_equal(pv, bank.post_pv[slots])
    np.testing.assert_array_equal(C, bank.post_C[slots])


def test_batch_tracker_is_the_live_step_with_reported_velocity(circling):
    """track_runs and the live tracker (NumpyBank) take the same step: with velocities too."""
    p, v = circling
    cfg = TrackerConfig(confirm_reports=1)
    r = track_runs(p[None, :80], 0.1, 5.0, seed=3, cfg=cfg, v_true=v[None, :80], sigma_v_m_s=0.5)
    assert r.zv_enu_m_s is not None and abs(np.std(r.zv_enu_m_s - v[None, :80]) - 0.5) < 0.05
    tr = KalmanTracker(cfg)
    for k in range(80):
        ts = tr.step(k * DT_NS, truth_reports(k * DT_NS, r.z_enu_m[0, k], r.zv_enu_m_s[0, k]))
        np.testing.assert_allclose(ts.positions(), r.p_enu_m[0, k], atol=1e-9)
        np.testing.assert_allclose(ts.velocities(), r.v_enu_m_s[0, k], atol=1e-9)


def test_step_validates_nothing_it_need_not_and_keeps_shapes():
    """The step over rows in both phases at once (CV start-up and IMM) returns one row each."""
    cfg = TrackerConfig()
    s = fl.FilterState(cfg, 4)
    s.start(np.arange(4), np.zeros((4, 3)))
    s.n_updates[2:] = cfg.init_reports                 # two rows switch to the IMM on this step
    r = fl.step(cfg, s, np.arange(4), np.ones((4, 3)), np.full(4, 0.1))
    assert r.pv.shape == (4, 6) and r.C.shape == (4, 6, 6) and r.accepted.all()
    assert s.n_updates.tolist() == [2, 2, cfg.init_reports + 1, cfg.init_reports + 1]
    assert np.all(np.linalg.eigvalsh(r.C) > 0)


def test_remembered_steering_is_the_fresh_one_in_any_slot_order(circling):
    """The bank remembers the last steering input (tracking.bank._SwarmSlots._steer_among): asked
    again for the same tracks, in another order, it gives steering.steer_among's values row for
    row; any change of an estimate is a fresh computation."""
    from tracking import steering
    p, v = circling
    cfg = TrackerConfig()
    bank = NumpyBank(cfg)
    slots = np.array([bank.alloc(z, 0.0, swarm=True, v=v[0, i]) for i, z in enumerate(p[0])])
    for k in range(1, 12):
        bank.update(slots, p[k], np.full(4, 0.1), v[k])
    fresh = steering.steer_among(cfg, bank.post_pv, bank.post_C, bank.t_s, bank.member, slots)
    for order in (slots, slots[::-1], slots[[2, 0, 3, 1]]):
        got = bank._steer_among(order)
        idx = [list(slots).index(s) for s in order]
        assert got[0].tobytes() == fresh[0][idx].tobytes() and got[1].tobytes() == fresh[1][idx].tobytes()
    bank.update(slots[:1], p[12, :1], np.full(1, 0.1), v[12, :1])  # one estimate moves: not the old value
    moved = steering.steer_among(cfg, bank.post_pv, bank.post_C, bank.t_s, bank.member, slots)
    got = bank._steer_among(slots)
    assert got[0].tobytes() == moved[0].tobytes() and not np.array_equal(moved[0], fresh[0])
