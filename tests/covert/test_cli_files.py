"""`covert run --source FILE` end to end on real files (issue 12's rows for inputs): synthetic tlogs
written as Mission Planner writes them, the PX4 sample ULog, a foreign MCAP, and files that are no log.
Each run is in-process (`covert.cu.cli.main`) with the constant-turn predictor, so it takes ~1 s."""
from __future__ import annotations

import numpy as np
import pytest
from mcap.writer import Writer

from covert.cu.cli import main
from link.mcap_io import read_log
from tests.covert.test_sources import ULOG_DIR, flight, write_tlog

FAST = ["--predictor", "ct", "--no-plot", "--quiet"]


def run(capsys, tmp_path, source, *extra):
    log = tmp_path / "out.mcap"
    rc = main(["run", "--source", str(source), "--log", str(log), *FAST, *extra])
    out, err = capsys.readouterr()
    return rc, out, err, log


def topic(log, name):
    return [m.data for m in read_log(log, topics=[name])]


def test_a_far_tlog_with_pre_fix_frames_on_radar_sigma_0(tmp_path, capsys):
    """Row 1 and 2: no --origin, 17 000 km from the default one, 100 frames at lat/lon 0 first."""
    src = write_tlog(tmp_path / "f.tlog", flight(300, pre_fix=100))
    rc, out, err, log = run(capsys, tmp_path, src, "--radar-sigma", "0")
    assert rc == 0, err
    (origin,) = topic(log, "/origin")
    assert origin["source"] == "first_fix"
    tracks = [t for t in topic(log, "/tracks") if t["tracks"]]
    p = np.array([tr["tracks"][0]["p_enu_m"] for tr in tracks])
    assert np.all(np.isfinite(p)) and len(tracks) >= 250
    assert np.allclose(p[-1], [250.0 + 299.0, 250.0, 30.0], atol=3.0)  # on the last fix, 1 m/step east
    stats = topic(log, "/cu/stats")[-1]
    assert stats["counters"]["decoder_no_fix_zero"] == 100


def test_a_px4_ulog_runs_on_default_flags(tmp_path, capsys):
    rc, out, err, log = run(capsys, tmp_path, ULOG_DIR / "sample_log_small.ulg")
    assert rc == 0, err
    (origin,) = topic(log, "/origin")
    assert abs(origin["lat_deg"] - 63.4148) < 0.001 and origin["source"] == "first_fix"
    p = np.array([t["tracks"][0]["p_enu_m"] for t in topic(log, "/tracks") if t["tracks"]])
    assert len(p) > 20 and np.max(np.abs(p[:, :2] - 250.0)) < 30.0


def test_a_tlog_with_a_day_late_record_and_duration(tmp_path, capsys):
    recs = flight(200)
    recs[120] = (recs[120][0] + 86_400 * 10**6, recs[120][1])
    src = write_tlog(tmp_path / "late.tlog", recs)
    rc, out, err, log = run(capsys, tmp_path, src)
    assert rc == 0, err
    (summary,) = topic(log, "/cu/summary")
    assert summary["ticks"] < 260 and summary["source_stats"]["clock_jumps"] == 2
    rc, out, err, log = run(capsys, tmp_path, src, "--duration", "5")
    assert rc == 0, err
    assert topic(log, "/cu/summary")[0]["ticks"] == 51


@pytest.mark.parametrize("name,content,says", [
    ("junk.tlog", b"this is not a telemetry log\n" * 50, "no valid MAVLink frame"),
    ("notes.txt", b"hello", "not a log this CU reads"),
    ("fake.ulg", b"ULog\x01\x12\x35\x01" + bytes(40), "no position topic"),
])
def test_a_file_that_is_no_log_is_one_line_and_exit_2(tmp_path, capsys, name, content, says):
    p = tmp_path / name
    p.write_bytes(content)
    rc, out, err, log = run(capsys, tmp_path, p)
    assert rc == 2 and says in err and len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in out + err


def test_an_mcap_from_another_tool_is_refused_by_run_and_replay(tmp_path, capsys):
    p = tmp_path / "other.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start(profile="ros1", library="rosbag2mcap")
        cid = w.register_channel("/imu", "json", w.register_schema("Imu", "jsonschema", b"{}"))
        w.add_message(cid, 1, b"{}", 1)
        w.finish()
    rc, out, err, _ = run(capsys, tmp_path, p)
    assert rc == 2 and "another tool" in err and len(err.strip().splitlines()) == 1, err
    rc = main(["replay", str(p), "--log", str(tmp_path / "r.mcap"), "--no-plot", "--quiet"])
    out, err = capsys.readouterr()
    assert rc == 2 and "another tool" in err and len(err.strip().splitlines()) == 1, err
    rc = main(["evaluate", str(p)])
    out, err = capsys.readouterr()
    assert rc == 2 and "not a covert log" in err and len(err.strip().splitlines()) == 1, err
    assert "summary" not in out
