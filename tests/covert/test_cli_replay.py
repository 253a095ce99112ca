"""`covert replay`: bad input, and a log from another writer (only /mavlink/in, no CU metadata)
replayed on a fixed 10 Hz tick from its first datagram. (Replay of a live run: test_demo.py.)"""
from __future__ import annotations

import pytest

from covert.cu.cli import main
from covert.cu.commands.replay import replay
from link.codec import encode_global_position_int_batch
from link.geodesy import Origin
from link.mcap_io import McapRecorder, read_log
from link.swarm import Swarm, SwarmConfig

T0 = 1_800_000_000_000_000_000


def test_bad_input(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "missing.mcap")]) == 2
    assert "no log at" in capsys.readouterr().err
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 50)
    assert main(["replay", str(torn), "--log", str(tmp_path / "o.mcap")]) == 2
    assert "covert recover" in capsys.readouterr().err
    with McapRecorder(tmp_path / "same.mcap") as rec:
        rec.write_raw("/mavlink/in", b"\x00", T0)
    assert main(["replay", str(tmp_path / "same.mcap"), "--log", str(tmp_path / "same.mcap")]) == 2
    assert "must differ" in capsys.readouterr().err


def test_replay_of_a_raw_mavlink_log_from_another_writer(tmp_path):
    sw = Swarm(SwarmConfig(n_uavs=3, dims=3), seed=9)
    src = tmp_path / "raw.mcap"
    with McapRecorder(src) as rec:
        for k in range(150):  # 15 s at 10 Hz, received 3 ms into each 100 ms
            for f in encode_global_position_int_batch([1, 2, 3], k * 100, sw.p_m, sw.v_m_s, Origin(), [k] * 3):
                rec.write_raw("/mavlink/in", f, T0 + k * 100_000_000 + 3_000_000, sender=("10.0.0.2", 14555))
            sw.step()
    out = tmp_path / "replayed.mcap"
    s = replay(src, out, plot=False, printer=lambda *a: None)
    assert s["frames_in"] == 450 and s["rejected"] == 0
    assert s["uav_ids"] == [1, 2, 3] and s["reference"] == "reports"
    tracks = [m.data for m in read_log(out, topics=["/tracks"])]
    assert len(tracks) == s["ticks"] >= 150
    assert [t["uav"] for t in tracks[-1]["tracks"]] == [1, 2, 3]
    assert s["predictor_ticks"]  # forecasts were made, and the summary says by which predictor
    assert s["forecast_ticks"] > 0 and s["pdet_ticks"] > 0


def _raw_log(path, n_ticks=120, uavs=(1, 2, 3, 4)):
    sw = Swarm(SwarmConfig(n_uavs=len(uavs), dims=3), seed=4)
    with McapRecorder(path) as rec:
        for k in range(n_ticks):
            for f in encode_global_position_int_batch(list(uavs), k * 100, sw.p_m, sw.v_m_s, Origin(), [k] * len(uavs)):
                rec.write_raw("/mavlink/in", f, T0 + k * 100_000_000 + 3_000_000, sender=("10.0.0.2", 14555))
            sw.step()
    return path


@pytest.mark.parametrize("predictor", ["gkae", "guard"])  # a batched model; the stateful one-tick guard
def test_pipelined_batched_replay_gives_the_tick_by_tick_replay(tmp_path, predictor):
    """--batch 50 (tracking and forecasts in a forked process, one model call per 50 ticks) and
    --batch 1 (one process, tick by tick, as live) write the same tracks, forecasts and plans."""
    import numpy as np
    src = _raw_log(tmp_path / "raw.mcap")
    a, b = tmp_path / "one.mcap", tmp_path / "many.mcap"
    sa = replay(src, a, predictor=predictor, plot=False, printer=lambda *a: None, batch=1)
    sb = replay(src, b, predictor=predictor, plot=False, printer=lambda *a: None, batch=50)
    assert sa["ticks"] == sb["ticks"] > 100 and sa["frames_in"] == sb["frames_in"] == 480
    assert sa["predictor_ticks"] == sb["predictor_ticks"] and predictor in sb["predictor_ticks"]
    ra = {t: [m.data for m in read_log(a, topics=[t])] for t in ("/tracks", "/forecast", "/power", "/cu/stats")}
    rb = {t: [m.data for m in read_log(b, topics=[t])] for t in ("/tracks", "/forecast", "/power", "/cu/stats")}
    assert ra["/tracks"] == rb["/tracks"]  # the tracker is not batched: identical
    for x, y in zip(ra["/forecast"], rb["/forecast"]):
        assert x["t_ns"] == y["t_ns"] and x["predictor"] == y["predictor"]
        assert np.allclose(x["p_enu_m"], y["p_enu_m"], rtol=0, atol=1e-3)  # float32 GKAE, batched
    for x, y in zip(ra["/power"], rb["/power"]):
        assert np.allclose(x["power_w"], y["power_w"], rtol=1e-5, atol=1e-12)
    assert [s["counters"] for s in ra["/cu/stats"]] == [s["counters"] for s in rb["/cu/stats"]]
    assert all(s.get("batched") for s in rb["/cu/stats"]) and not any(s.get("batched") for s in ra["/cu/stats"])
    assert sb["pdet"] == pytest.approx(sa["pdet"]) and sb["eps_mean_m2"] == pytest.approx(sa["eps_mean_m2"], rel=1e-5)


def test_a_failure_in_the_replays_tracking_process_is_raised_here(tmp_path, monkeypatch):
    """The forked tracking process sends its exception back; the parent raises it (and the log it
    was writing is finished, readable)."""
    from covert.cu.sources import McapReplaySource

    src = _raw_log(tmp_path / "raw.mcap", n_ticks=80)
    real = McapReplaySource.ticks

    def failing(self):
        for k, st in enumerate(real(self)):
            if k == 60:
                raise ValueError("tick 60 is bad")
            yield st

    monkeypatch.setattr(McapReplaySource, "ticks", failing)
    out = tmp_path / "out.mcap"
    with pytest.raises(ValueError, match="tick 60 is bad"):
        replay(src, out, plot=False, printer=lambda *a: None, batch=25)
    stats = [m.data for m in read_log(out, topics=["/cu/stats"])]
    assert len(stats) == 50  # the two whole batches that came back before the failure
