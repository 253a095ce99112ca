"""`covert evaluate`: bad input, and the figures on a hand-made log whose answer is known.
(Agreement with a live summary: test_demo.py and test_cli_run_mavsdk.py.)"""
from __future__ import annotations

import json

import pytest

from covert.cu.cli import main
from covert.cu.commands.evaluate import evaluate_log
from covert.cu.sinks import STATS_SCHEMA, TRUTH_SCHEMA
from covert.types import NODES_SCHEMA, POWER_SCHEMA
from link.mcap_io import McapRecorder
from predict.types import FORECAST_SCHEMA
from tracking.types import TRACKS_SCHEMA

T0 = 1_900_000_000_000_000_000
DT = 100_000_000
H = 10


def _write_log(path, offset_m: float, tx_w: float):
    """One UAV flying east at 20 m/s at 100 m; forecasts offset by `offset_m` north; one node at the
    origin transmitting tx_w at every step."""
    cfg = {"horizon_steps": H, "rate_hz": 10.0, "p_max_w": 20.0, "p_det_w": 1e-6, "eta": 1.0}
    with McapRecorder(path, metadata={"cu": cfg}) as rec:
        rec.write_json("/nodes", "covert.Nodes", NODES_SCHEMA, {"t_ns": T0 - 1, "node": [7], "p_enu_m": [[0, 0, 0]]}, T0 - 1)
        for k in range(100):
            t = T0 + k * DT

            def pos(tk):
                return [200.0 + 20.0 * (tk - T0) / 1e9, 0.0, 100.0]
            rec.write_json("/truth", "covert.Truth", TRUTH_SCHEMA, {"t_ns": t - 1000, "uav": [1], "p_enu_m": [pos(t - 1000)]}, t - 1000)
            rec.write_json("/tracks", "covert.Tracks", TRACKS_SCHEMA, {"t_ns": t, "tracks": [
                {"uav": 1, "p_enu_m": pos(t), "v_enu_m_s": [20.0, 0, 0], "cov": [], "age_s": k / 10}]}, t)
            fc = [[p[0], p[1] + offset_m, p[2]] for p in (pos(t + j * DT) for j in range(1, H + 1))]
            rec.write_json("/forecast", "covert.Forecast", FORECAST_SCHEMA,
                           {"t_ns": t, "predictor": "cv", "dt_s": 0.1, "uav": [1], "p_enu_m": [fc]}, t)
            rec.write_json("/power", "covert.PowerPlan", POWER_SCHEMA,
                           {"t_ns": t, "lambda": 0.5, "node": [7], "dt_s": 0.1, "power_w": [[tx_w] * H]}, t)
            rec.write_json("/cu/stats", "covert.CuStats", STATS_SCHEMA,
                           {"t_ns": t, "tick": k, "datagrams_tick": 0, "predictor": "cv",
                            "latency_ms": {"total_ms": float(k % 10)}, "counters": {}}, t)


def test_known_answers(tmp_path):
    path = tmp_path / "known.mcap"
    # the UAV is >= 200 m from the node: the truly safe power is >= 200 µW, so 150 µW is never detected
    _write_log(path, offset_m=3.0, tx_w=150e-6)
    res, live, _ = evaluate_log(path)
    assert live is None and res["reference"] == "truth"
    assert res["eps_mean_m2"] == pytest.approx(9.0, rel=1e-6)  # 3 m off at every step
    assert res["tracking_rmse_m"] == pytest.approx(0.0, abs=1e-6)
    assert res["pdet"] == 0.0 and res["pdet_ticks"] == 100 - H - 1
    assert res["predictor_ticks"] == {"cv": 100}
    assert res["latency_p50_ms"] == pytest.approx(4.5)
    # 5 mW is far above what is safe at any distance in the area: every plan is detected
    _write_log(path, offset_m=0.0, tx_w=5e-3)
    res, _, _ = evaluate_log(path)
    assert res["pdet"] == 1.0 and res["eps_mean_m2"] == pytest.approx(0.0, abs=1e-9)
    assert res["power_fraction"] == pytest.approx(1.0)


def test_cli_writes_json_and_plots(tmp_path, capsys):
    path = tmp_path / "known.mcap"
    _write_log(path, offset_m=3.0, tx_w=150e-6)
    assert main(["evaluate", str(path), "--json", str(tmp_path / "e.json"), "--plots", str(tmp_path / "p")]) == 0
    j = json.loads((tmp_path / "e.json").read_text())
    assert j["summary"]["eps_mean_m2"] == pytest.approx(9.0) and j["agrees_with_live"] is None
    assert len(list((tmp_path / "p").glob("*.png"))) == 2
    assert "forecast error" in capsys.readouterr().out


def test_bad_input(tmp_path, capsys):
    assert main(["evaluate", str(tmp_path / "none.mcap")]) == 2
    assert "no log at" in capsys.readouterr().err


def _write_stream_log(path, **kw):
    """A CU-like log of the stream in test_summary (real MAVLink frames, fixes from the real
    decoder): tracks 7 m off the vehicles, plans safe only at the tracks."""
    from tests.covert.test_summary import CFG, NODES, stream
    with McapRecorder(path, metadata={"cu": CFG}) as rec:
        rec.write_json(NODES[0], "covert.Nodes", NODES_SCHEMA, NODES[2], NODES[1])
        for recs in stream(80, **kw):
            for topic, t, payload in recs:
                if topic == "/mavlink/in":
                    rec.write_raw(topic, payload, t)
                else:
                    rec.write_json(topic, "x", {"type": "object"}, payload, t)
    return path


@pytest.mark.parametrize("fixes", [True, False], ids=["fix-records", "raw-only"])
def test_without_truth_it_scores_against_the_raw_fixes_and_says_so(tmp_path, capsys, fixes):
    path = _write_stream_log(tmp_path / "notruth.mcap", truth=False, fixes=fixes)
    assert main(["evaluate", str(path), "--json", str(tmp_path / "e.json")]) == 0
    out = capsys.readouterr().out
    assert "scored against the vehicles' own reports (raw fixes)" in out
    assert ("/uav/<sysid>/fix" if fixes else "/mavlink/in, re-decoded") in out
    s = json.loads((tmp_path / "e.json").read_text())["summary"]
    assert s["reference"] == "reports" and s["pdet"] == 1.0  # the tracks would have said 0.0
    assert s["tracking_rmse_m"] == pytest.approx(7.0, abs=0.05)
    path = _write_stream_log(tmp_path / "truth.mcap", truth=True)
    assert main(["evaluate", str(path)]) == 0
    assert "scored against simulated truth" in capsys.readouterr().out


@pytest.mark.parametrize("args,what", [
    (["--plots", "/dev/null"], "--plots '/dev/null'"),
    (["--plots", "FILE"], "--plots"),
    (["--json", "DIR"], "--json"),
    (["--json", "/dev/full"], "--json '/dev/full'"),
    (["--json", "FILE/x.json"], "--json"),
    (["--warmup", "-1"], "--warmup"),
])
def test_bad_outputs_are_one_line_before_any_work(tmp_path, capsys, args, what):
    path = tmp_path / "known.mcap"
    _write_log(path, offset_m=3.0, tx_w=150e-6)
    (tmp_path / "FILE").write_text("keep")
    (tmp_path / "DIR").mkdir()
    args = [a.replace("FILE", str(tmp_path / "FILE")).replace("DIR", str(tmp_path / "DIR")) for a in args]
    assert main(["evaluate", str(path), *args]) == 2
    cap = capsys.readouterr()
    assert what in cap.err and len(cap.err.strip().splitlines()) == 1, cap.err
    assert "covert evaluate:" not in cap.out  # nothing was evaluated
    assert (tmp_path / "FILE").read_text() == "keep"
