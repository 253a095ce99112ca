"""`covert replay`: bad input, and a log from another writer (only /mavlink/in, no CU metadata)
replayed on a fixed 10 Hz tick from its first datagram. (Replay of a live run: test_demo.py.)"""
from __future__ import annotations

import pytest

from covert.cli import main
from covert.commands.replay import replay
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
    assert s["uav_ids"] == [1, 2, 3] and s["reference"] == "tracks"
    tracks = [m.data for m in read_log(out, topics=["/tracks"])]
    assert len(tracks) == s["ticks"] >= 150
    assert [t["uav"] for t in tracks[-1]["tracks"]] == [1, 2, 3]
    assert s["predictor_ticks"]  # forecasts were made, and the summary says by which predictor
    assert s["forecast_ticks"] > 0 and s["pdet_ticks"] > 0
