"""KalmanTracker: parity with the batch tracker and the filterpy backend, track life cycle,
irregular and out-of-order reports, bad input."""
from __future__ import annotations

import json
from dataclasses import replace

import jsonschema
import numpy as np
import pytest

from tracking.bank import FilterpyBank, NumpyBank
from tracking.batch import track_runs
from tracking.config import TrackerConfig
from tracking.radar import RadarConfig, RadarModel, truth_reports
from tracking.tracker import KalmanTracker
from tracking.types import TrackSet

DT_NS = 100_000_000


def test_tracker_equals_batch_tracker(scene_small):
    p, _ = scene_small
    r = track_runs(p[:1, :150], 0.1, 5.0, seed=4)
    tr = KalmanTracker(TrackerConfig(confirm_reports=1))      # new sysids output from their first report
    for k in range(150):
        ts = tr.step(k * DT_NS, truth_reports(k * DT_NS, r.z_enu_m[0, k]))
        assert ts.uavs == [1, 2, 3, 4]
        np.testing.assert_allclose(ts.positions(), r.p_enu_m[0, k], atol=1e-9)
        np.testing.assert_allclose(ts.velocities(), r.v_enu_m_s[0, k], atol=1e-9)
    assert [t.status for t in ts.tracks] == ["confirmed"] * 4
    assert tr.stats["updates"] == 4 * 149 and tr.stats["started"] == 4


def test_numpy_and_filterpy_backends_agree_with_gaps(scene_small):
    """Missed reports (irregular intervals) and outputs predicted past the last report."""
    p, _ = scene_small
    radar = RadarModel(RadarConfig(sigma_m=5.0, p_detect=0.7, seed=5))
    a, b = KalmanTracker(), KalmanTracker(bank=FilterpyBank)
    for k in range(70):
        reps = radar.observe(k * DT_NS, truth_reports(k * DT_NS, p[0, k, :2]))
        ta, tb = a.step(k * DT_NS, reps), b.step(k * DT_NS, reps)
        assert ta.uavs == tb.uavs
        np.testing.assert_allclose(ta.positions(), tb.positions(), atol=1e-8)
        np.testing.assert_allclose(ta.velocities(), tb.velocities(), atol=1e-8)
        for x, y in zip(ta.tracks, tb.tracks):
            np.testing.assert_allclose(x.cov, y.cov, atol=1e-7)
    assert radar.stats["missed"] > 20


def test_silence_coasts_deletes_and_restarts(scene_small):
    p, _ = scene_small
    cfg = TrackerConfig(delete_after_s=2.0, coast_after_s=0.25, confirm_reports=1)
    tr = KalmanTracker(cfg)
    statuses, present = [], []
    for k in range(200):
        reps = truth_reports(k * DT_NS, p[0, k])
        if 50 <= k < 100:                      # UAV 2 silent for 5 s
            reps = [r for r in reps if r.sysid != 2]
        ts = tr.step(k * DT_NS, reps)
        tr2 = [t for t in ts.tracks if t.uav == 2]
        present.append(bool(tr2))
        statuses.append(tr2[0].status if tr2 else None)
        if k == 60:
            assert tr2[0].status == "coasting"
            # coasting predicts ahead: the 1 s old track is not stuck at its last report
            assert np.linalg.norm(tr2[0].p_enu_m - p[0, 49, 1]) > 10
        if k == 100:
            assert tr2[0].age_s == 0.0
    assert all(present[:70]) and not any(present[71:100]) and all(present[100:])
    assert statuses[100] == "tentative" and statuses[-1] == "confirmed"
    assert tr.stats["deleted"] == 1 and tr.stats["started"] == 5


def test_restart_when_reports_return_before_a_step_notices(scene_small):
    """A track silent past the timeout is restarted by its next report even if no step
    ran in between (a replay that jumps)."""
    p, _ = scene_small
    tr = KalmanTracker(TrackerConfig(delete_after_s=1.0))
    for k in range(20):
        tr.step(k * DT_NS, truth_reports(k * DT_NS, p[0, k]))
    ts = tr.step(60 * DT_NS, truth_reports(60 * DT_NS, p[0, 60]))
    assert tr.stats["restarted"] == 4 and all(t.age_s == 0 for t in ts.tracks)


def test_out_of_order_reports_are_sorted_or_dropped(scene_small):
    p, _ = scene_small
    a, b = KalmanTracker(), KalmanTracker()
    for k in range(0, 40, 2):
        r0 = truth_reports(k * DT_NS, p[0, k])
        r1 = truth_reports((k + 1) * DT_NS, p[0, k + 1])
        ta = a.step((k + 1) * DT_NS, r0 + r1)
        tb = b.step((k + 1) * DT_NS, r1 + r0)        # same reports, reversed
        np.testing.assert_allclose(ta.positions(), tb.positions(), atol=1e-12)
    assert b.stats["reordered"] == 20 and b.stats["out_of_order"] == 0
    late = truth_reports(30 * DT_NS, p[0, 30])         # older than every track's last update
    before = b.step(40 * DT_NS, [])
    after = b.step(40 * DT_NS, late)
    assert b.stats["out_of_order"] == 4
    np.testing.assert_allclose(before.positions(), after.positions())


def test_irregular_intervals_use_timestamps(scene_small):
    """Reports at jittered times: the tracker stays on the UAVs."""
    p, _ = scene_small
    rng = np.random.default_rng(6)
    tr = KalmanTracker()
    errs = []
    for k in range(150):
        t = k * DT_NS + int(rng.integers(-30, 30)) * 1_000_000   # the report is late or early
        ts = tr.step(k * DT_NS, truth_reports(t, p[0, k] + rng.normal(0, 5, (4, 3))))
        if k >= 50:
            errs.append(np.linalg.norm(ts.positions() - p[0, k], axis=1))
    assert np.sqrt(np.mean(np.square(errs))) < 4.0


def test_bad_reports_are_counted_not_fatal(scene_small):
    p, _ = scene_small
    tr = KalmanTracker(TrackerConfig(confirm_reports=1))
    reps = truth_reports(0, p[0, 0])
    bad = [replace(reps[0], p_enu_m=np.array([np.nan, 0, 0])), replace(reps[1], sysid=-3), object()]
    ts = tr.step(0, reps[2:] + bad)
    assert tr.stats["invalid"] == 3 and ts.uavs == [3, 4]


def test_trackset_json_round_trip(scene_small):
    p, _ = scene_small
    tr = KalmanTracker()
    for k in range(15):
        ts = tr.step(k * DT_NS, truth_reports(k * DT_NS, p[0, k]))
    d = json.loads(json.dumps(ts.to_json()))
    jsonschema.validate(d, TrackSet.json_schema)
    assert [t["status"] for t in d["tracks"]] == ["confirmed"] * 4
    back = TrackSet.from_json(d)
    np.testing.assert_allclose(back.positions(), ts.positions())
    assert np.asarray(d["tracks"][0]["cov"]).shape == (6, 6)


def test_config_and_backend_validation():
    with pytest.raises(ValueError, match="bank"):
        KalmanTracker(bank="torch")
    with pytest.raises(ValueError, match="another TrackerConfig"):
        KalmanTracker(TrackerConfig(sigma_m=2.0), bank=NumpyBank(TrackerConfig()))
    with pytest.raises(ValueError, match="sigma_m"):
        TrackerConfig(sigma_m=0.0)
    with pytest.raises(ValueError, match="init_reports"):
        TrackerConfig(init_reports=1)
    with pytest.raises(ValueError, match="delete_after_s"):
        TrackerConfig(delete_after_s=0.1, coast_after_s=0.5)


def test_unidentified_target_becomes_an_anonymous_track_despite_clutter(scene_small):
    """Reports with sysid 0 that keep coming from one flyable target confirm an anonymous
    track (id < 0) that follows it; the clutter around it confirms none."""
    from tracking.radar import clutter_report

    p, _ = scene_small
    radar = RadarModel(RadarConfig(sigma_m=5.0, clutter_per_s=20.0, seed=8))
    tr = KalmanTracker()
    errs = []
    for k in range(150):
        t = k * DT_NS
        reps = truth_reports(t, p[0, k, :3]) + [clutter_report(t, p[0, k, 3])]   # UAV 4 unidentified
        ts = tr.step(t, radar.observe(t, reps))
        anon = [x for x in ts.tracks if x.uav < 0]
        if k >= 50:
            assert ts.uavs[:3] == [1, 2, 3] and len(anon) == 1
            errs.append(np.linalg.norm(anon[0].p_enu_m - p[0, k, 3]))
    assert np.sqrt(np.mean(np.square(errs))) < 5.0
    # the target's first track can be lost once in its start-up (overconfident just after the
    # CV -> IMM switch) and is then started again; clutter confirms none of its own
    assert 1 <= tr.stats["anon_confirmed"] <= 2 and tr.stats["anon_started"] > 100


def test_radar_latency_is_compensated_by_prediction(scene_small):
    """Reports delivered 0.3 s late keep their measurement time: the tracker applies them
    there and predicts to the tick, so the tracks sit on the UAVs' current positions."""
    p, _ = scene_small
    radar = RadarModel(RadarConfig(sigma_m=5.0, latency_s=0.3, seed=9))
    tr = KalmanTracker()
    err, lag = [], []
    for k in range(200):
        ts = tr.step(k * DT_NS, radar.observe(k * DT_NS, truth_reports(k * DT_NS, p[1, k])))
        if k >= 60:
            err.append(np.linalg.norm(ts.positions() - p[1, k], axis=1))
            lag.append(np.linalg.norm(p[1, k - 3] - p[1, k], axis=1))
            assert all(t.last_update_ns == (k - 3) * DT_NS for t in ts.tracks)
    assert np.sqrt(np.mean(np.square(err))) < 4.0 < np.mean(lag)


def test_only_identified_tracks_form_the_swarm(scene_small):
    """Swarm-aware steering uses the identified tracks only: anonymous tracks (sysid 0, e.g.
    clutter) are no swarm members, and a deleted track's slot leaves the swarm."""
    from tracking.radar import clutter_report

    p, _ = scene_small
    tr = KalmanTracker(TrackerConfig(delete_after_s=1.0))
    for k in range(40):
        t = k * DT_NS
        reps = truth_reports(t, p[0, k, :3]) + [clutter_report(t, p[0, k, 3])]
        if k >= 20:
            reps = [r for r in reps if r.sysid != 3]          # UAV 3 falls silent
        tr.step(t, reps)
    assert 3 not in tr.tracks and any(u < 0 for u in tr.tracks)
    members = {u: bool(tr.bank.member[r.slot]) for u, r in tr.tracks.items()}
    assert all(m == (u > 0) for u, m in members.items())
    assert int(tr.bank.member.sum()) == 2                     # UAVs 1 and 2


def test_tracksets_pickle_to_the_same_tracks():
    """A pipelined replay sends every tick's TrackSet between processes (TrackSet.__reduce__ packs
    the tracks' arrays): the tracker's output comes back value for value, other tracks as they are."""
    import pickle

    from tracking.types import Track, TrackSet
    tr = KalmanTracker(TrackerConfig(sigma_m=2.0))
    sets = []
    for k in range(30):
        t = 10**9 + k * 10**8
        z = np.array([[10.0 * u + 0.5 * k, 2.0 * u + 0.01 * k * k, 50.0] for u in (1, 2, 3)])
        sets.append(tr.step(t + 10**6, truth_reports(t, z)))  # reports 1 ms before the tick: predicted
    odd = TrackSet(5, (Track(7, 5, [1.0, 2.0, 3.0], (0.0, 0.0, 0.0), np.eye(6), 0.0),))  # lists stay lists
    back = pickle.loads(pickle.dumps(sets + [odd]))
    assert len(back) == len(sets) + 1 and len(back[-1].tracks) == 1 and back[-1].tracks[0].p_enu_m == [1.0, 2.0, 3.0]
    assert sum(len(s.tracks) for s in sets) >= 60
    for a, b in zip(sets, back):
        assert a.t_ns == b.t_ns and [t.uav for t in a.tracks] == [t.uav for t in b.tracks]
        for x, y in zip(a.tracks, b.tracks):
            assert (x.t_ns, x.age_s, x.status, x.last_update_ns) == (y.t_ns, y.age_s, y.status, y.last_update_ns)
            for f in ("p_enu_m", "v_enu_m_s", "cov"):
                u, w = getattr(x, f), getattr(y, f)
                assert u.dtype == w.dtype and u.shape == w.shape and u.tobytes() == w.tobytes()
