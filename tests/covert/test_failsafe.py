"""The fail-safe allocator (covert.failsafe) with the real tracker, predictors and allocators.

`run_stream` is the CU's per-tick chain without the network: simulated truth -> radar model ->
KalmanTracker -> predictor -> allocator, every plan scored against the *true* positions over its
horizon (covert.detection on the 0.1 s grid). Telemetry can stop (a stall) while the UAVs fly on.
"""
from __future__ import annotations

import numpy as np
import pytest

from covert.adaptive import AdaptiveAllocator, Margin
from covert.detection import detected_run, power_fraction
from covert.failsafe import FailSafeAllocator, safe_minimum_w, tick_allocator
from covert.power import FixedLambdaAllocator, safe_power_w
from covert.types import Nodes
from link.swarm import SwarmConfig, init_state, rollout
from predict.registry import get_predictor
from tracking.radar import RadarConfig, RadarModel, slow_schedule, truth_reports
from tracking.tracker import KalmanTracker, TrackerConfig
from tracking.types import Track, TrackSet

DT, H = 0.1, 100
T0_NS = 1_000_000_000_000
NODES = Nodes.uniform(25, 500.0, 3)


def swarm_truth(seed: int, seconds: float, n_uavs: int = 4):
    cfg = SwarmConfig(n_uavs=n_uavs)
    p, v = rollout(cfg, init_state(cfg, [seed]), int(round(seconds / DT)) + H)
    return p[0], v[0]  # (T, L, 3)


def run_stream(truth_p, truth_v, allocator, heard=None, predictor="ct", nodes=NODES, sigma_m=5.0, seed=0,
               n_ticks=None, reports=False):
    """Per tick: (t_s, plan, detected against truth, used power fraction, allocator tick_stats).
    heard: (T,) or (T, L) bool, False where no report arrives (a stall, a UAV not yet heard).
    reports: pass the tick's position reports to the allocator too, as the CU's loop does."""
    T = truth_p.shape[0] - H
    n_ticks = T if n_ticks is None else n_ticks
    L = truth_p.shape[1]
    heard = np.ones((T, L), bool) if heard is None else np.broadcast_to(np.asarray(heard, bool).reshape(T, -1), (T, L))
    radar = RadarModel(RadarConfig(sigma_m=sigma_m, seed=seed))
    tracker = KalmanTracker(TrackerConfig(sigma_m=max(sigma_m, 0.5)))
    pred = get_predictor(predictor, n_uavs=truth_p.shape[1])
    out = []
    for i in range(n_ticks):
        t_ns = T0_NS + int(round(i * DT * 1e9))
        ids = np.flatnonzero(heard[i])
        reps = truth_reports(t_ns, truth_p[i, ids], truth_v[i, ids], ids + 1)
        observed = radar.observe(t_ns, reps)
        tracks = tracker.step(t_ns, observed)
        fc = pred.forecast(tracks, horizon_steps=H, dt_s=DT)  # as the loop: empty (L = 0) without tracks
        plan = tick_allocator(allocator, t_ns, tracks, fc, nodes, observed if reports else None)
        true = np.swapaxes(truth_p[i + 1:i + 1 + H], 0, 1)  # (L, H, 3) at t + k·dt
        true_w = safe_power_w(nodes.p_enu_m, true)
        det = bool(detected_run(true_w, plan.power_w, DT, 0.1))
        frac = float(power_fraction(plan.power_w, true_w).mean())
        out.append((i * DT, plan, det, frac, dict(getattr(allocator, "tick_stats", {}))))
    return out


def _track(uav, p, v=(20.0, 0.0, 0.0), t_ns=T0_NS, status="confirmed", last=None):
    return Track(uav, t_ns, np.asarray(p, float), np.asarray(v, float), np.eye(6), 10.0, status,
                 t_ns if last is None else last)


def test_startup_gets_the_safe_minimum_until_the_picture_is_established():
    fs = FailSafeAllocator(FixedLambdaAllocator(0.5), expect_uavs=2)
    plan = fs.allocate_tick(T0_NS, TrackSet(T0_NS, ()), None, NODES)
    assert fs.tick_stats["mode"] == "startup" and np.all(plan.power_w == 0.0)
    assert plan.power_w.shape == (25, 100)
    ts = TrackSet(T0_NS + 10**8, (_track(1, (250, 250, 100), t_ns=T0_NS + 10**8),))
    plan = fs.allocate_tick(ts.t_ns, ts, None, NODES)
    assert fs.tick_stats["mode"] == "startup" and "1 of 2" in fs.tick_stats["reason"]
    assert np.all(plan.power_w == 0.0)
    t = T0_NS + 2 * 10**8
    ts = TrackSet(t, (_track(1, (250, 250, 100), t_ns=t), _track(2, (0, 0, 100), t_ns=t)))
    plan = fs.allocate_tick(t, ts, None, NODES)
    st = fs.tick_stats  # no forecast: both fresh UAVs are allocated by their reachable sets
    assert st["mode"] == "reach" and st["reach"] == [1, 2] and st["unheard"] == []
    assert plan.power_w.max() > 0  # ...and it is no longer the safe minimum


def test_a_uav_heard_but_not_yet_tracked_is_never_ignored():
    """A second vehicle appears mid-run: its first reports come before its track is confirmed (3
    reports), and a node sits right below where it appears. The plans must keep that node quiet
    from the first report on (before the fix they ignored the vehicle until it was tracked)."""
    p, v = swarm_truth(3, 6.0, n_uavs=2)
    first = 20
    heard = np.ones((p.shape[0] - H, 2), bool)
    heard[:first, 1] = False
    below = p[first, 1] * np.array([1.0, 1.0, 0.0])
    nodes = Nodes(np.arange(26), np.vstack([NODES.p_enu_m, below]))
    out = run_stream(p, v, FailSafeAllocator(FixedLambdaAllocator(1.0)), heard=heard, nodes=nodes,
                     n_ticks=first + 6, reports=True)
    st = out[first][4]
    assert st["heard"] == [2] and st["mode"] == "reach", st  # heard, not yet a track: a ball
    assert "heard, not tracked" in st["reason"]
    def safe_against_uav2(i):  # (N, H) the truly safe power against the new vehicle's true path
        return safe_power_w(nodes.p_enu_m, p[i + 1:i + 1 + H, 1][None])

    for i in range(first, first + 6):
        over = out[i][1].power_w > safe_against_uav2(i) + 1e-12
        assert not over.any(), f"tick {i}: {over.sum()} node-steps louder than the new vehicle allows"
    # shown only the tracks (as before), the same first tick ignores the vehicle: the node below is loud
    before = run_stream(p, v, FailSafeAllocator(FixedLambdaAllocator(1.0)), heard=heard, nodes=nodes,
                        n_ticks=first + 1, reports=False)
    assert before[first][4]["heard"] == []
    assert (before[first][1].power_w > safe_against_uav2(first) + 1e-12).any()


def test_safe_minimum_respects_a_floor_altitude():
    assert np.all(safe_minimum_w(NODES) == 0.0)
    w = safe_minimum_w(NODES, min_alt_m=50.0)
    assert np.allclose(w, 1e-6 * 50.0)  # P̃_det · 50 m at η = 1


def test_unheard_uav_is_a_growing_ball_and_is_forgotten_loudly():
    fs = FailSafeAllocator(FixedLambdaAllocator(0.5), vmax_m_s=30.0, forget_s=20.0, pos_sigmas=0.0)
    node = Nodes((1, 2), np.array([[100.0, 0.0, 0.0], [1000.0, 0.0, 0.0]]))
    ts = TrackSet(T0_NS, (_track(7, (0, 0, 0), v=(10, 0, 0)),))
    fs.allocate_tick(T0_NS, ts, None, node)
    t1 = T0_NS + 2 * 10**9  # 2 s later the track is gone (deleted)
    plan = fs.allocate_tick(t1, TrackSet(t1, ()), None, node)
    st = fs.tick_stats
    assert st["mode"] == "blind"  # nothing fresh for 2 s > blind_after_s: the safe minimum
    assert np.all(plan.power_w == 0.0)
    fs2 = FailSafeAllocator(FixedLambdaAllocator(0.5), vmax_m_s=30.0, forget_s=20.0, pos_sigmas=0.0,
                            blind_after_s=60.0)
    fs2.allocate_tick(T0_NS, ts, None, node)
    plan = fs2.allocate_tick(t1, TrackSet(t1, ()), None, node)
    assert fs2.tick_stats["mode"] == "reach" and fs2.tick_stats["unheard"] == [7]
    tk = 2.0 + np.arange(1, 101) * 0.1  # seconds since last heard at each step
    expect_near = np.minimum(20.0, 1e-6 * np.maximum(100.0 - 30.0 * tk, 0.0))  # speed: max(30, 1.5·10)
    expect_far = np.minimum(20.0, 1e-6 * np.maximum(1000.0 - 30.0 * tk, 0.0))
    assert np.allclose(plan.power_w[0], expect_near) and np.allclose(plan.power_w[1], expect_far)
    assert plan.power_w[0, -1] == 0.0  # the ball has reached the near node
    t2 = T0_NS + 21 * 10**9
    fs2.allocate_tick(t2, TrackSet(t2, ()), None, node)
    assert fs2.tick_stats["forgotten"] == [7] and fs2.stats["forgotten"] == 1
    assert fs2.tick_stats["known"] == 0


def test_highest_speed_seen_sets_the_growth():
    fs = FailSafeAllocator(FixedLambdaAllocator(0.5), vmax_m_s=5.0, speed_margin=2.0, pos_sigmas=0.0,
                           blind_after_s=60.0)
    node = Nodes((1,), np.array([[1000.0, 0.0, 0.0]]))
    fs.allocate_tick(T0_NS, TrackSet(T0_NS, (_track(3, (0, 0, 0), v=(40, 0, 0)),)), None, node)
    fs.allocate_tick(T0_NS + 10**8, TrackSet(T0_NS + 10**8, (_track(3, (4, 0, 0), v=(10, 0, 0),
                                                                      t_ns=T0_NS + 10**8),)), None, node)
    t = T0_NS + 10**9
    coasting = TrackSet(t, (_track(3, (40, 0, 0), t_ns=t, status="coasting", last=T0_NS + 10**8),))
    plan = fs.allocate_tick(t, coasting, None, node)
    tk = 0.9 + np.arange(1, 101) * 0.1
    assert np.allclose(plan.power_w[0], np.minimum(20.0, 1e-6 * (996.0 - 80.0 * tk)))  # 2 × 40 m/s, from x = 4


def test_bad_parameters_are_refused_by_name():
    with pytest.raises(ValueError, match="vmax"):
        FailSafeAllocator(FixedLambdaAllocator(), vmax_m_s=0)
    with pytest.raises(ValueError, match="forget_s"):
        FailSafeAllocator(FixedLambdaAllocator(), forget_s=-1)
    with pytest.raises(ValueError, match="expect_uavs"):
        FailSafeAllocator(FixedLambdaAllocator(), expect_uavs=0)


def test_allocate_without_tracks_fails_safe():
    fs = FailSafeAllocator(FixedLambdaAllocator(0.5))
    from predict.types import Forecast
    fc = Forecast(T0_NS, "ct", DT, (1, 2, 3, 4), np.full((4, H, 3), 100.0))
    assert np.all(fs.allocate(fc, NODES).power_w == 0.0) and fs.tick_stats["mode"] == "startup"


@pytest.mark.parametrize("inner", ["fixed", "adaptive"])
def test_telemetry_stall_no_plan_issued_while_blind_is_a_detection(inner):
    """The issue's stall: telemetry stops at 15 s for 12 s while the swarm flies on. Without the
    wrapper most plans after the stall are detections; with it none issued while blind or while a
    UAV is unheard is, and power comes back once the UAVs are heard again."""
    truth_p, truth_v = swarm_truth(2_000_123, 32.0)
    T = truth_p.shape[0] - H
    heard = np.ones((T, 4), bool)
    heard[150:270] = False  # the stall: 15 s to 27 s
    heard[:20, 3] = False  # UAV 4 is first heard at 2 s
    make = (lambda: FixedLambdaAllocator(0.5)) if inner == "fixed" else (lambda: AdaptiveAllocator(Margin.linear()))
    bare = run_stream(truth_p, truth_v, make(), heard)
    safe = run_stream(truth_p, truth_v, FailSafeAllocator(make(), expect_uavs=4), heard)
    after = [r for r in bare if 18.5 <= r[0] < 27.0]
    if inner == "fixed":  # the bare allocator tells every node the sky is clear once tracks are deleted
        assert sum(r[2] for r in after) > 0.5 * len(after)
    modes = [r[4]["mode"] for r in safe]
    assert set(modes[:20]) == {"startup"}  # 4 UAVs expected, UAV 4 not heard before 2 s
    assert "startup" not in modes[30:]  # the picture is established once UAV 4 is tracked
    assert "blind" in modes and "reach" in modes
    # issued while blind, at start-up, or with every UAV allocated by its reachable set
    during = [r for r in safe if r[4]["mode"] in ("blind", "startup")
              or (r[4]["mode"] == "reach" and len(r[4]["reach"]) == r[4]["known"])]
    assert len(during) > 130
    assert not any(r[2] for r in during), [r[0] for r in during if r[2]]
    blind = [r for r in safe if r[4]["mode"] == "blind"]
    assert all(np.all(r[1].power_w == 0.0) for r in blind) and all(r[4]["blind"] for r in blind)
    assert 15.9 <= blind[0][0] <= 16.3  # blind_after_s = 1 s after the last report
    late = [r for r in safe if r[0] >= 29.0]
    assert all(r[4]["mode"] == "normal" for r in late)
    assert np.mean([r[3] for r in late]) > 0.2  # power is back after the stall


def test_the_cu_wires_the_fail_safe_and_the_online_margin():
    """covert run's pipeline (CentralUnit.from_config) over real MAVLink frames with a 8 s stall:
    the fail-safe wraps the online allocator by default, plans while blind are the safe minimum
    and no detection against the true paths, /cu/stats says why, /margin carries the margin."""
    from covert.cu.config import CUConfig
    from covert.cu.loop import CentralUnit
    from covert.online import OnlineAdaptiveAllocator
    from link.codec import encode_global_position_int
    from link.connection import Datagram
    from link.geodesy import Origin

    cfg = CUConfig(predictor="cv", allocator="adaptive-online", expect_uavs=3, origin=str(Origin()), nodes_n=25)
    cu = CentralUnit.from_config(cfg, NODES)
    assert isinstance(cu.allocator, FailSafeAllocator) and isinstance(cu.allocator.inner, OnlineAdaptiveAllocator)
    assert cu.allocator.vmax_m_s == 30.0 and cu.allocator.forget_s == 300.0
    p, v = swarm_truth(2_000_321, 25.0, n_uavs=3)
    ticks = []
    for k in range(250):
        t = T0_NS + k * 10**8
        heard = not 100 <= k < 180
        dgs = tuple(Datagram(t - 10**6, encode_global_position_int(s + 1, k * 100, p[k, s], v[k, s], Origin()),
                             ("127.0.0.1", 7001 + s)) for s in range(3)) if heard else ()
        ticks.append(cu.tick(t, dgs))
    modes = [tk.stats.get("failsafe", {}).get("mode") for tk in ticks]
    blind = [k for k, m in enumerate(modes) if m == "blind"]
    assert blind and 109 <= blind[0] <= 112 and max(blind) < 182
    for k in blind:
        tk = ticks[k]
        assert np.all(tk.plan.power_w == 0.0) and tk.stats["failsafe"]["blind"]
        true_w = safe_power_w(NODES.p_enu_m, np.swapaxes(p[k + 1:k + 1 + H], 0, 1))
        assert not detected_run(true_w, tk.plan.power_w, DT, 0.1)
    assert ticks[-1].stats["counters"]["failsafe_blind"] == len(blind)
    fs_stats = ticks[99].stats["failsafe"]  # 10 Hz: each UAV's measured gap and its limits, per sysid
    assert fs_stats["interval_s"] == {"1": 0.1, "2": 0.1, "3": 0.1} and fs_stats["stale_limit_s"] == {
        "1": 0.5, "2": 0.5, "3": 0.5}
    rec = {r.topic: r for r in ticks[-1].records}
    assert "/margin" in rec and rec["/margin"].payload["alpha"] > 0 and "margin" not in rec["/cu/stats"].payload
    import json
    recorded = json.loads(json.dumps(rec["/cu/stats"].payload))["failsafe"]  # as /cu/stats is written
    assert set(recorded["stale_limit_s"]) == {"1", "2", "3"} and recorded["interval_s"]["1"] == 0.1
    assert rec["/margin"].payload["scored"] > 0  # it has learned from the plans before the stall
    # the summary counts the ticks per mode from /cu/stats alone, and prints them
    from covert.cu.sinks import nodes_record
    from covert.cu.summary import SummaryAccumulator, format_table
    acc = SummaryAccumulator(cfg.to_dict())
    nr = nodes_record(cu.nodes, T0_NS - 1)  # as covert.cu.driver.run_loop puts it before the first tick
    acc.add(nr.topic, nr.t_ns, nr.payload)
    for tk in ticks:
        for r in tk.records:
            acc.add(r.topic, r.t_ns, r.payload)
    s = acc.result()
    assert s["failsafe_ticks"] == {m: modes.count(m) for m in ("normal", "reach", "startup", "blind")}
    assert s["failsafe_ticks"]["blind"] == len(blind) and s["failsafe_ticks"]["startup"] >= 1
    assert sum(s["failsafe_ticks"].values()) == len(ticks)
    row = next(line for line in format_table(s).splitlines() if line.startswith("fail-safe ticks"))
    assert f"blind {len(blind)}" in row and f"of {len(ticks)} ticks" in row


def test_cli_flags_reach_the_config():
    import argparse

    from covert.cu.commands.run import add_cu_arguments, config_from_args

    ap = argparse.ArgumentParser()
    add_cu_arguments(ap)
    cfg = config_from_args(ap.parse_args(["--allocator", "adaptive-online", "--vmax", "25", "--forget-s", "60",
                                          "--expect-uavs", "3"]))
    assert (cfg.allocator, cfg.vmax_m_s, cfg.forget_s, cfg.expect_uavs, cfg.failsafe) == (
        "adaptive-online", 25.0, 60.0, 3, True)
    assert config_from_args(ap.parse_args(["--no-failsafe"])).failsafe is False
    with pytest.raises(ValueError, match="expect_uavs"):
        config_from_args(ap.parse_args(["--expect-uavs", "0"]))


def test_the_cu_drops_a_margin_files_swarm_kinematics_unless_told(tmp_path, capsys):
    """A margin calibrated with the swarm's kinematic bound (exactly V_max, turns <= θ_max) is wrong
    for a hovering vehicle: the node right below it would be told more than is safe. covert run
    drops that bound by default, saying so; --swarm-kinematics keeps it."""
    from covert.cu.config import CUConfig
    from covert.cu.loop import CentralUnit
    from predict.types import Forecast

    m = Margin(DT, np.linspace(5, 40, H), np.full(H, 10.0), alpha=1.0, target=0.01, quantile=0.99,
               v_max_m_s=20.0, turn_rad_s=0.6, heading_rad=0.1)
    path = tmp_path / "margin.json"
    m.save(path)
    hover = np.array([250.0, 250.0, 80.0])
    nodes = Nodes(np.arange(2), np.array([[250.0, 250.0, 0.0], [0.0, 0.0, 0.0]]))
    # the vehicle hovers: its forecast (and its truth) stays where it is
    fc = Forecast(T0_NS, "hold", DT, (1,), np.repeat(hover[None, None], H, axis=1))
    true_w = safe_power_w(nodes.p_enu_m, np.repeat(hover[None, None], H, axis=1))
    plans = {}
    for told in (False, True):
        cfg = CUConfig(predictor="cv", allocator="adaptive", margin_file=str(path), swarm_kinematics=told)
        cu = CentralUnit.from_config(cfg, nodes)
        inner = cu.allocator.inner
        assert (inner.margin.turn_rad_s is not None) == told
        plans[told] = inner.allocate(fc, nodes).power_w
    assert "kinematic bound" in capsys.readouterr().err
    assert np.all(plans[False] <= true_w + 1e-12)  # dropped: never louder than the hovering UAV allows
    assert np.any(plans[True][0] > true_w[0])  # kept: the node below the hovering UAV is told too much


# --- rate-aware freshness: a slow stream is not a lost stream -------------------------------------

def slow_heard(T: int, L: int, seed: int):
    """(T, L) bool: each UAV on its own jittered schedule, about 2.7 Hz at 10 Hz ticks."""
    return slow_schedule(T, L, np.random.default_rng(seed))


def _feed(fs, uav_times, t_end_ns, status="confirmed", node=None):
    """Tick fs at 10 Hz up to t_end_ns; uav_times: {uav: report times (ns)}; each UAV's track says
    its last report (as the tracker does), coasting 0.25 s after it. Returns the last tick's stats."""
    node = Nodes((1,), np.array([[5000.0, 0.0, 0.0]])) if node is None else node
    for t in range(T0_NS, t_end_ns + 1, 10**8):
        trs = []
        for u, times in sorted(uav_times.items()):
            past = [x for x in times if x <= t]
            if past:
                st = "coasting" if (t - past[-1]) * 1e-9 > 0.25 else status
                trs.append(_track(u, (0, 0, 100), v=(5, 0, 0), t_ns=t, status=st, last=past[-1]))
        fs.allocate_tick(t, TrackSet(t, tuple(trs)), None, node)
    return fs.tick_stats


def test_a_slow_stream_is_fresh_between_reports_and_its_stall_is_still_caught():
    """Four UAVs at about 2.7 Hz with jitter (slow_heard), telemetry stopping at 20 s for 10 s.
    With fixed limits (gap_factor None, as before) most ticks are in reach mode although nothing is
    lost; with each UAV's own rate almost none are, none is blind before the stall, and the stall
    is still caught: every UAV a ball within its rate limit of its last report, blind within its
    blind limit, no plan issued then detected against the true paths."""
    truth_p, truth_v = swarm_truth(2_000_456, 32.0)
    T = truth_p.shape[0] - H
    heard = slow_heard(T, 4, seed=11)
    heard[200:300] = False  # the stall: 20 s to 30 s
    last_report = max(np.flatnonzero(heard[:200, k]).max() for k in range(4)) * DT
    runs = {gf: run_stream(truth_p, truth_v, FailSafeAllocator(FixedLambdaAllocator(0.5), expect_uavs=4,
                                                               gap_factor=gf), heard)
            for gf in (None, 1.5)}
    before = {gf: [r[4]["mode"] for r in out if 5.0 <= r[0] < 20.0] for gf, out in runs.items()}
    assert before[None].count("reach") > 0.4 * len(before[None])  # fixed limits: a third+ of ticks
    assert before[1.5].count("reach") < 0.05 * len(before[1.5])
    assert "blind" not in before[1.5]
    out = runs[1.5]
    st = next(r[4] for r in out if r[0] >= 19.95)
    assert all(0.3 <= v <= 0.8 for v in st["interval_s"].values()), st["interval_s"]
    limits = st["stale_limit_s"]
    assert all(0.5 <= v <= 1.2 for v in limits.values()), limits
    all_reach = [r[0] for r in out if r[0] >= 20.0 and r[4]["mode"] == "reach" and not r[4]["unheard"] == []
                 and len(r[4]["unheard"]) == r[4]["known"]]
    blind = [r for r in out if r[4]["mode"] == "blind"]
    assert all_reach and min(all_reach) <= last_report + max(limits.values()) + 0.15
    assert blind and blind[0][0] <= last_report + max(limits.values()) + 0.5 + 0.15
    assert all(b[0] < 30.5 for b in blind)  # heard again: not blind
    during = [r for r in out if 20.0 <= r[0] < 30.0 and (r[4]["mode"] == "blind" or r[0] in all_reach)]
    assert len(during) > 80 and not any(r[2] for r in during), [r[0] for r in during if r[2]]
    assert all(np.all(r[1].power_w == 0.0) for r in blind)


def test_rate_limits_are_per_uav_robust_and_capped():
    """UAV 1 reports at 1 Hz, UAV 2 at 10 Hz, UAV 3 at 0.2 Hz, UAV 4 at 1 Hz with one 15 s gap in its
    history. Each UAV's limit is its own: 1's slow rate never makes 2 fresh; a stall is not normal
    (one long gap of 20 does not stretch the limit); and no rate stretches it past max_stale_s."""
    s = 10**9
    times = {1: [T0_NS + k * s for k in range(31)],
             2: [T0_NS + k * s // 10 for k in range(301)],
             3: [T0_NS + k * 5 * s for k in range(7)],
             4: [T0_NS + k * s for k in range(10)] + [T0_NS + (24 + k) * s for k in range(7)]}
    fs = FailSafeAllocator(FixedLambdaAllocator(0.5), blind_after_s=60.0)
    st = _feed(fs, times, T0_NS + 30 * s)
    assert fs.interval_s(1) == pytest.approx(1.0) and fs.rate_limit_s(1) == pytest.approx(1.5)
    assert fs.interval_s(2) == pytest.approx(0.1) and fs.stale_limit_s(2) == 0.5  # stale_after_s floor
    assert fs.rate_limit_s(3) == fs.max_stale_s == 2.0  # 0.2 Hz: capped, not "normal"
    assert fs.interval_s(4) == pytest.approx(1.0)  # the 15 s gap is among the ignored longest
    assert st["stale_limit_s"]["2"] == 0.5 and st["interval_s"]["3"] == pytest.approx(5.0)
    # 0.6 s after their last reports (UAV 2 coasting): 1 and 4 are fresh (rate limit 1.5 s), 2 is not
    t = T0_NS + 30 * s + 6 * 10**8
    trs = tuple(_track(u, (0, 0, 100), t_ns=t, status="coasting", last=T0_NS + 30 * s) for u in (1, 2, 4))
    fs.allocate_tick(t, TrackSet(t, trs), None, Nodes((1,), np.array([[5000.0, 0.0, 0.0]])))
    assert 2 in fs.tick_stats["unheard"] and 1 not in fs.tick_stats["unheard"] and 4 not in fs.tick_stats["unheard"]
    assert fs.tick_stats["stale_limit_s"]["2"] == pytest.approx(0.15)  # coasting: its rate limit R
    # UAV 3 at 2.5 s after its last report (its next would be at 5 s): stale, capped at 2 s
    t3 = T0_NS + 32 * s + 5 * 10**8
    fs.allocate_tick(t3, TrackSet(t3, (_track(3, (0, 0, 100), t_ns=t3, status="coasting", last=T0_NS + 30 * s),)),
                     None, Nodes((1,), np.array([[5000.0, 0.0, 0.0]])))
    assert 3 in fs.tick_stats["unheard"]


def test_without_a_rate_history_the_fixed_limits_hold():
    """A UAV with fewer than rate_min_intervals intervals: coasting is stale, and so is a track older
    than stale_after_s (fail safe: a new UAV is not given a slow stream's patience). With the same
    1 Hz schedule and enough history the same track is fresh."""
    s = 10**9
    node = Nodes((1,), np.array([[5000.0, 0.0, 0.0]]))
    for n_reports, fresh in ((4, False), (7, True)):  # 3 intervals < 5; 6 intervals >= 5
        fs = FailSafeAllocator(FixedLambdaAllocator(0.5), blind_after_s=60.0)
        _feed(fs, {5: [T0_NS + k * s for k in range(n_reports)]}, T0_NS + (n_reports - 1) * s)
        last = T0_NS + (n_reports - 1) * s
        # age 0.3 s: coasting is stale without a history; 0.7 s > stale_after_s: stale either way
        for age, status, want in ((0.3, "coasting", fresh), (0.3, "confirmed", True),
                                  (0.7, "coasting", fresh), (0.7, "confirmed", fresh)):
            t = last + int(age * 1e9)
            fs.allocate_tick(t, TrackSet(t, (_track(5, (0, 0, 100), t_ns=t, status=status, last=last),)), None, node)
            assert (fs.tick_stats["unheard"] == []) == want, (n_reports, age, status, fs.tick_stats)
    fs = FailSafeAllocator(FixedLambdaAllocator(0.5), gap_factor=None, blind_after_s=60.0)
    _feed(fs, {5: [T0_NS + k * s for k in range(30)]}, T0_NS + 29 * s)
    assert fs.rate_limit_s(5) is None and fs.stale_limit_s(5) == 0.5  # off: the fixed limits


def test_a_coasting_track_is_trusted_only_if_confirmed_at_its_last_report():
    """Fresh at its own rate is not trusted at start-up: a UAV whose last report left its track
    tentative (velocity not known yet) is a ball between reports too, not its forecast."""
    s = 10**9
    node = Nodes((1,), np.array([[5000.0, 0.0, 0.0]]))
    for status, reach in (("tentative", [6]), ("confirmed", [])):
        fs = FailSafeAllocator(FixedLambdaAllocator(0.5), blind_after_s=60.0)
        _feed(fs, {6: [T0_NS + k * s for k in range(8)]}, T0_NS + 7 * s + 2 * 10**8, status=status)
        from predict.types import Forecast
        t = T0_NS + 7 * s + 6 * 10**8
        fc = Forecast(t, "ct", DT, (6,), np.full((1, H, 3), 100.0))
        fs.allocate_tick(t, TrackSet(t, (_track(6, (0, 0, 100), t_ns=t, status="coasting", last=T0_NS + 7 * s),)),
                         fc, node)
        assert fs.tick_stats["unheard"] == [] and fs.tick_stats["reach"] == reach, fs.tick_stats


def test_blind_is_measured_from_each_uavs_last_report_against_its_own_limit():
    """A 1 Hz UAV that stops: blind once B = L + 0.5 s = 2.0 s pass after its last report (not 1 s);
    a 10 Hz UAV that stops: 1 s after its last report, as blind_after_s says."""
    s = 10**9
    for period_ns, blind_after in ((s, 2.0), (s // 10, 1.0)):
        fs = FailSafeAllocator(FixedLambdaAllocator(0.5))
        times = [T0_NS + k * period_ns for k in range(int(20 * s // period_ns) + 1)]
        last = times[-1]
        node = Nodes((1,), np.array([[5000.0, 0.0, 0.0]]))
        _feed(fs, {1: times}, last)
        assert fs.blind_limit_s(1) == pytest.approx(blind_after)
        modes = {}
        for k in range(1, 31):
            t = last + k * 10**8
            st = "coasting" if k > 2 else "confirmed"
            fs.allocate_tick(t, TrackSet(t, (_track(1, (0, 0, 100), t_ns=t, status=st, last=last),)), None, node)
            modes[round(k * 0.1, 1)] = fs.tick_stats["mode"]
        first_blind = min(k for k, m in modes.items() if m == "blind")
        assert first_blind == pytest.approx(blind_after + 0.1), modes


def test_the_per_uav_limits_reach_an_inner_learner_that_judges_freshness():
    """covert.online's learner is given the same per-UAV limits (stale_s) and so learns from a 1 Hz
    UAV's plans between its reports; an inner allocator without `observes_staleness` is called as
    before (no stale_s)."""
    from covert.online import OnlineAdaptiveAllocator

    s = 10**9
    node = Nodes((1,), np.array([[5000.0, 0.0, 0.0]]))

    class Plain(FixedLambdaAllocator):
        def __init__(self):
            super().__init__(0.5)
            self.seen = []

        def observe(self, t_ns, tracks):  # would raise TypeError if given stale_s
            self.seen.append(t_ns)

    trusted = {}
    for gf in (None, 1.5):
        inner = OnlineAdaptiveAllocator(Margin.linear())
        assert inner.observes_staleness
        fs = FailSafeAllocator(inner, blind_after_s=60.0, gap_factor=gf)
        times = [T0_NS + k * s for k in range(11)]
        for t in range(T0_NS, T0_NS + 10 * s + 1, 10**8):
            last = max(x for x in times if x <= t)
            tr = TrackSet(t, (_track(1, (0, 0, 100), t_ns=t, status="confirmed", last=last),))
            tick_allocator(fs, t, tr, None, node)
        t = T0_NS + 10 * s + 8 * 10**8  # 0.8 s after the last report: fresh at 1 Hz (R = 1.5 s)
        tick_allocator(fs, t, TrackSet(t, (_track(1, (0, 0, 100), t_ns=t, last=T0_NS + 10 * s),)), None, node)
        trusted[gf] = set(inner._learner()._trusted)
    assert trusted == {None: set(), 1.5: {1}}
    plain = Plain()
    fs = FailSafeAllocator(plain)
    tick_allocator(fs, T0_NS, TrackSet(T0_NS, (_track(1, (0, 0, 100)),)), None, node)
    assert plain.seen == [T0_NS]


def test_the_rate_parameters_are_checked_by_name():
    for kw, word in (({"gap_factor": 0.5}, "gap_factor"), ({"gap_quantile": 0.0}, "gap_quantile"),
                     ({"rate_min_intervals": 1}, "rate_min_intervals"),
                     ({"rate_min_intervals": 30}, "rate_min_intervals"), ({"max_stale_s": 0.1}, "max_stale_s")):
        with pytest.raises(ValueError, match=word):
            FailSafeAllocator(FixedLambdaAllocator(), **kw)
