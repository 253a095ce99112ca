"""Trusted tracks (issue 13, the tracker side): a jump is a rejected report with a reason, not a
teleport; a real jump is re-acquired; a new sysid is output only after consistent reports; at
most the newest report per sysid per tick reaches the filter."""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from tracking.config import TrackerConfig
from tracking.radar import RadarConfig, RadarModel, truth_reports
from tracking.tracker import KalmanTracker

DT_NS = 100_000_000


def _err(ts, p, uav):
    t = [x for x in ts.tracks if x.uav == uav]
    return float(np.linalg.norm(t[0].p_enu_m - p[uav - 1])) if t else np.inf


def test_a_spoofer_3km_away_is_rejected_not_fused(scene_small):
    """A second sender claims sysid 2 from 3 km away, 5 frames per tick (50 Hz), each newer
    than the genuine report: every one is rejected for speed, the track stays on the UAV."""
    p, _ = scene_small
    radar = RadarModel(RadarConfig(sigma_m=5.0, seed=11))
    tr = KalmanTracker()
    worst = 0.0
    for k in range(150):
        t = k * DT_NS
        reps = radar.observe(t, truth_reports(t, p[0, k]))
        if 50 <= k < 150:
            spoof = truth_reports(t, p[0, k, 1:2] + [3000.0, 0.0, 0.0], sysids=[2])[0]
            reps += [replace(spoof, t_ns=t + j * 20_000_000) for j in range(5)]
        ts = tr.step(t + 90_000_000, reps)
        if k >= 50:
            worst = max(worst, _err(ts, p[0, k] + 0.09 * (p[0, k + 1] - p[0, k]) / 0.1, 2))
    assert worst < 20.0                                   # no teleport (3 km)
    assert tr.stats["rejected_speed"] == 500 and tr.stats["rejected"] == 500
    assert tr.stats["reacquired"] == 0


def test_a_close_spoofer_cannot_starve_the_track(scene_small):
    """A spoofer 40 m off (flyable, outside the chi^2 gate) sends 5 frames per tick, all newer than
    the genuine one: each is rejected, the genuine report behind them still updates the track, and
    the spoofer never re-acquires it."""
    p, _ = scene_small
    tr = KalmanTracker()
    worst = 0.0
    for k in range(120):
        t = k * DT_NS
        reps = truth_reports(t, p[0, k])
        if k >= 40:
            spoof = truth_reports(t, p[0, k, 1:2] + [40.0, 0.0, 0.0], sysids=[2])[0]
            reps += [replace(spoof, t_ns=t + j * 2_000_000) for j in range(1, 6)]
        ts = tr.step(t + 20_000_000, reps)
        if k >= 40:
            worst = max(worst, _err(ts, p[0, k] + 0.02 * (p[0, k + 1] - p[0, k]) / 0.1, 2))
            assert [x.last_update_ns for x in ts.tracks if x.uav == 2] == [t]
    assert worst < 5.0
    assert tr.stats["reacquired"] == 0 and tr.stats["rejected_chi2"] >= 80 * 3


def test_a_close_jump_is_gated_by_chi2(scene_small):
    """A report 40 m off (a UAV could get there, not from where its track says it is): the chi^2
    gate rejects it, counted under its reason."""
    p, _ = scene_small
    tr = KalmanTracker()
    for k in range(60):
        z = p[0, k].copy()
        if k == 40:
            z[2] += [0.0, 40.0, 0.0]
        tr.step(k * DT_NS, truth_reports(k * DT_NS, z))
    assert tr.stats["rejected_chi2"] == 1
    assert tr.stats["rejected"] == 1


def test_a_real_jump_is_reacquired(scene_small):
    """UAV 3's reports move 400 m for good (a position source reset): after reacquire_min_s of
    consistent rejected reports the track restarts there and follows it."""
    p, _ = scene_small
    tr = KalmanTracker()
    shift = np.array([400.0, 0.0, 0.0])
    for k in range(120):
        z = p[0, k].copy()
        if k >= 60:
            z[2] += shift
        ts = tr.step(k * DT_NS, truth_reports(k * DT_NS, z))
    assert tr.stats["reacquired"] == 1
    assert 5 <= tr.stats["rejected"] <= 15                # about 1 s of rejected reports, then restarted
    assert _err(ts, p[0, 119] + np.stack([0 * shift, 0 * shift, shift, 0 * shift]), 3) < 5.0


def test_a_new_sysid_needs_consistent_reports(scene_small):
    """A ghost sysid reporting at 0.5 Hz never becomes a track; a real newcomer at 10 Hz is
    output from its third report, and a known sysid restarting is output at once."""
    p, _ = scene_small
    tr = KalmanTracker(TrackerConfig(delete_after_s=1.0))
    seen_ghost, first_new = False, None
    for k in range(100):
        t = k * DT_NS
        reps = truth_reports(t, p[0, k, :3])
        if k % 20 == 0:
            reps += truth_reports(t, p[1, k, :1], sysids=[9])
        if k >= 30:
            reps += truth_reports(t, p[1, k, 1:2], sysids=[7])
        ts = tr.step(t, reps)
        seen_ghost |= 9 in ts.uavs
        if first_new is None and 7 in ts.uavs:
            first_new = k
    assert not seen_ghost and first_new == 32
    assert tr.stats["ident_confirmed"] == 4 and tr.stats["ident_confirmed"] + tr.stats["ident_dropped"] >= 4
    # sysid 7 falls silent past delete_after_s and comes back: trusted again at once
    for k in range(100, 130):
        reps = truth_reports(k * DT_NS, p[0, k, :3])
        if k >= 120:
            reps += truth_reports(k * DT_NS, p[1, k, 1:2], sysids=[7])
        ts = tr.step(k * DT_NS, reps)
        if k == 120:
            assert 7 in ts.uavs


def test_only_the_newest_report_per_sysid_per_tick_is_filtered(scene_small):
    """One tick with ~1 600 valid position frames (400 per UAV): 4 filter updates, the rest
    counted, and the tick stays short."""
    p, _ = scene_small
    tr = KalmanTracker()
    for k in range(30):
        tr.step(k * DT_NS, truth_reports(k * DT_NS, p[0, k]))
    burst = []
    for j in range(400):
        t = 29 * DT_NS + (j + 1) * 250_000
        burst += truth_reports(t, p[0, 29] + (p[0, 30] - p[0, 29]) * (j + 1) / 400)
    updates = tr.stats["updates"]
    t0 = time.perf_counter()
    ts = tr.step(30 * DT_NS, burst)
    took = time.perf_counter() - t0
    assert tr.stats["updates"] - updates == 4 and tr.stats["superseded"] == 4 * 399
    assert all(x.last_update_ns == 30 * DT_NS for x in ts.tracks)
    assert took < 0.2


def test_reported_velocity_reaches_the_tracks(scene_small):
    """Reports carrying velocity (noisy by the radar stand-in): the tracks' velocities follow
    them; without them the tracker differentiates positions."""
    p, v = scene_small
    errs = {}
    for use in (True, False):
        radar = RadarModel(RadarConfig(sigma_m=5.0, seed=12))
        tr = KalmanTracker(TrackerConfig(use_reported_velocity=use))
        e = []
        for k in range(150):
            ts = tr.step(k * DT_NS, radar.observe(k * DT_NS, truth_reports(k * DT_NS, p[0, k], v[0, k])))
            if k >= 50:
                e.append(ts.velocities() - v[0, k])
        errs[use] = float(np.sqrt(np.mean(np.sum(np.square(e), axis=-1))))
    assert errs[True] < 0.5 * errs[False] and errs[True] < 0.4
