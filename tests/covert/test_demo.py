"""`covert demo` end to end, as the README runs it: the swarm in its own process over UDP loopback,
the CU against it. One accelerated run; then the log is checked, replayed and evaluated."""
from __future__ import annotations

import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from covert.cu.commands.evaluate import differences, evaluate_log
from covert.cu.commands.replay import replay
from link.mcap_io import read_log, read_metadata

SCHEMA = json.loads((Path(__file__).resolve().parents[1] / "data" / "foxglove_LocationFix.json").read_text())


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    d = tmp_path_factory.mktemp("demo")
    log = d / "demo.mcap"
    p = subprocess.run([sys.executable, "-m", "covert.cu.cli", "demo", "--duration", "15", "--speedup", "5",
                        "--seed", "7", "--log", str(log), "--quiet"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
    live = [m.data for m in read_log(log, topics=["/cu/summary"])]
    assert len(live) == 1
    return log, p.stdout, live[0]


def test_demo_prints_the_summary_and_writes_the_log_and_the_png(demo):
    log, out, live = demo
    for row in ("frames in / decoded / rejected", "UAVs tracked", "tracking RMSE vs truth", "forecast error",
                "P_det", "mean used power fraction", "tick latency p50 / p99", "predictor per tick"):
        assert row in out
    png = log.with_suffix(".png")
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    meta = read_metadata(log)
    assert meta["cu"]["predictor"] == "guard" and meta["run"]["command"] == "demo"
    assert live["uav_ids"] == [1, 2, 3, 4] and live["uavs_tracked"] == 4
    assert live["tracking_rmse_m"] < 8.0  # better than the raw radar (8.7 m 3D RMS at sigma 5 m); see test_loop
    assert live["forecast_ticks"] > 20 and live["pdet_ticks"] > 20


def test_every_frame_received_is_recorded_and_counts_agree(demo):
    log, _, live = demo
    n_in = sum(1 for _ in read_log(log, topics=["/mavlink/in"]))
    stats = [m.data for m in read_log(log, topics=["/cu/stats"])]
    c = stats[-1]["counters"]
    assert n_in == live["frames_in"] == c["decoder_datagrams"] == c["datagrams"]
    assert n_in == live["sim_sent"]  # the sender's own count: nothing lost, nothing unrecorded
    assert c["decoder_frames"] == n_in and c["decoder_rejected"] == 0
    assert sum(s["datagrams_tick"] for s in stats) == n_in


def test_every_tick_has_tracks_forecast_power_and_stats(demo):
    log, _, live = demo
    by_t = defaultdict(set)
    for m in read_log(log, topics=["/tracks", "/forecast", "/power", "/cu/stats"]):
        by_t[m.t_ns].add(m.topic)
    assert len(by_t) == live["ticks"] > 50
    assert all(v == {"/tracks", "/forecast", "/power", "/cu/stats"} for v in by_t.values())


def test_fixes_validate_against_the_location_fix_schema(demo):
    log, _, _ = demo
    n = 0
    for m in read_log(log):
        if m.topic.startswith("/uav/"):
            jsonschema.validate(m.data, SCHEMA)
            n += 1
    assert n > 200


def test_replay_reproduces_tracks_forecasts_and_plans(demo, tmp_path):
    log, _, live = demo
    out = tmp_path / "replay.mcap"
    s = replay(log, out, plot=False, printer=lambda *a: None)
    assert s["ticks"] == live["ticks"]
    # the tracker is float64 and not batched; the float32 GKAE is batched in a replay (one call for
    # many ticks), which rounds differently from one window at a time: ~1e-7 relative
    for topic, key, tol in (("/tracks", None, 1e-9), ("/forecast", "p_enu_m", 1e-3), ("/power", "power_w", 1e-5)):
        a = [m.data for m in read_log(log, topics=[topic])]
        b = [m.data for m in read_log(out, topics=[topic])]
        assert len(a) == len(b) == live["ticks"]
        for x, y in zip(a, b):
            assert x["t_ns"] == y["t_ns"]
            if key is None:
                assert [t["uav"] for t in x["tracks"]] == [t["uav"] for t in y["tracks"]]
                xa = np.array([t["p_enu_m"] + t["v_enu_m_s"] for t in x["tracks"]])
                ya = np.array([t["p_enu_m"] + t["v_enu_m_s"] for t in y["tracks"]])
                assert np.allclose(xa, ya, rtol=0, atol=tol)
            elif key == "p_enu_m":  # metres
                assert np.allclose(x[key], y[key], rtol=0, atol=tol)
            else:
                assert np.allclose(x[key], y[key], rtol=tol, atol=1e-12)
    assert s["eps_mean_m2"] == pytest.approx(live["eps_mean_m2"], rel=1e-6)
    assert s["pdet"] == pytest.approx(live["pdet"])


def test_evaluate_agrees_with_the_live_summary(demo, tmp_path):
    log, _, live = demo
    res, recorded, _ = evaluate_log(log)
    assert recorded == live
    assert differences(res, live) == []
    assert res["reference"] == "truth"
    p = subprocess.run([sys.executable, "-m", "covert.cu.cli", "evaluate", str(log), "--json", str(tmp_path / "e.json"),
                        "--plots", str(tmp_path / "plots")], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "agrees with the live summary" in p.stdout
    j = json.loads((tmp_path / "e.json").read_text())
    assert j["agrees_with_live"] is True and j["summary"]["pdet"] == live["pdet"]
    assert sorted(x.name for x in (tmp_path / "plots").iterdir()) == ["demo_error_by_horizon.png",
                                                                     "demo_trajectories.png"]
