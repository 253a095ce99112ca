"""The MCAP recorder, reader and recovery, against real files read back by the mcap library."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from mcap.reader import make_reader

from link.mcap_io import RAW_ENCODING, McapRecorder, read_log, read_metadata, recover
from link.records import JsonRecord, RawRecord

SCHEMA = {"type": "object", "properties": {"i": {"type": "integer"}}}


def _rec(i: int, t_ns: int) -> JsonRecord:
    return JsonRecord("/test", "test.Counter", SCHEMA, t_ns, {"i": i, "pad": "x" * 200})


def test_round_trip_json_raw_and_metadata(tmp_path):
    path = tmp_path / "a.mcap"
    cfg = {"lambda": 0.5, "predictor": "gkae", "nodes": {"n": 25}}
    with McapRecorder(path, metadata=cfg) as rec:
        rec.write(_rec(0, 1_000))
        rec.write(RawRecord("/mavlink/in", 2_000, b"\xfd\x01\x02"), sender=("127.0.0.1", 5000))
        rec.write(RawRecord("/mavlink/in", 3_000, b"\x00garbage"), sender=("127.0.0.1", 5001))
        rec.write(_rec(1, 4_000))
    msgs = list(read_log(path))
    assert [(m.topic, m.t_ns) for m in msgs] == [("/test", 1_000), ("/mavlink/in", 2_000), ("/mavlink/in", 3_000), ("/test", 4_000)]
    assert msgs[0].data["i"] == 0 and msgs[3].data["i"] == 1
    assert msgs[1].data == b"\xfd\x01\x02" and msgs[1].sender == ("127.0.0.1", 5000)
    assert msgs[2].sender == ("127.0.0.1", 5001)
    assert [m.topic for m in read_log(path, topics=["/mavlink/in"])] == ["/mavlink/in"] * 2
    assert read_metadata(path) == cfg
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    enc = {ch.topic: ch.message_encoding for ch in summary.channels.values()}
    assert enc == {"/test": "json", "/mavlink/in": RAW_ENCODING}
    raw = [ch for ch in summary.channels.values() if ch.topic == "/mavlink/in"]
    assert all(ch.schema_id == 0 for ch in raw)
    schema = [s for s in summary.schemas.values()][0]
    assert schema.name == "test.Counter" and schema.encoding == "jsonschema"


def test_chunks_never_exceed_the_limit(tmp_path):
    path = tmp_path / "big.mcap"
    with McapRecorder(path, chunk_size=16 * 1024, flush_interval_s=100.0) as rec:
        for i in range(2000):
            rec.write(_rec(i, 1_000 + i))
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    sizes = [ci.uncompressed_size for ci in summary.chunk_indexes]
    assert len(sizes) > 10
    assert max(sizes) <= 16 * 1024
    assert sum(1 for _ in read_log(path)) == 2000


def test_flushes_about_once_a_second(tmp_path):
    path = tmp_path / "flush.mcap"
    with McapRecorder(path, flush_interval_s=0.05) as rec:
        for i in range(12):
            rec.write(_rec(i, i))
            time.sleep(0.02)
        assert rec.flushes >= 3
        on_disk = recover(path, tmp_path / "copy.mcap")  # read while the writer is still open
    assert on_disk["messages"] >= 10  # they reached the file before finish()


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(ValueError, match="chunk_size"):
        McapRecorder(tmp_path / "x.mcap", chunk_size=10)
    with pytest.raises(ValueError, match="flush_interval_s"):
        McapRecorder(tmp_path / "x.mcap", flush_interval_s=0)
    with pytest.raises(ValueError, match="compression"):
        McapRecorder(tmp_path / "x.mcap", compression="gzip")
    (tmp_path / "dir").mkdir()
    with pytest.raises(ValueError, match="cannot write the log"):
        McapRecorder(tmp_path / "dir")
    with pytest.raises(FileNotFoundError):
        list(read_log(tmp_path / "missing.mcap"))
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(b"\x89MCAP0\r\n" + b"\x01" * 20)
    with pytest.raises(ValueError, match="covert recover"):
        list(read_log(torn))
    with pytest.raises(ValueError, match="different file"):
        recover(torn, torn)


_WRITER = textwrap.dedent("""
    import sys, time
    from link.mcap_io import McapRecorder
    from link.records import JsonRecord
    rec = McapRecorder(sys.argv[1], metadata={"who": "writer"})
    i = 0
    t_end = time.monotonic() + 30
    while time.monotonic() < t_end:
        rec.write(JsonRecord("/test", "test.Counter", {"type": "object"}, time.time_ns(), {"i": i}))
        if i == 0:
            print("started", flush=True)
        i += 1
        time.sleep(0.002)
""")


def test_kill_9_then_recover_keeps_all_but_the_last_1_5_s(tmp_path):
    path, out = tmp_path / "killed.mcap", tmp_path / "recovered.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "started"
        time.sleep(3.2)
        t_kill_ns = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    with pytest.raises(ValueError):
        list(read_log(path))  # a killed writer's file has no summary
    counts = recover(path, out)
    assert counts["messages"] > 100
    assert counts["metadata"] == 1
    assert (t_kill_ns - counts["last_t_ns"]) / 1e9 <= 1.5
    msgs = list(read_log(out))
    assert [m.data["i"] for m in msgs] == list(range(len(msgs)))  # nothing missing before the tail
    assert read_metadata(out) == {"who": "writer"}


@pytest.mark.parametrize("fast", [True, False])
def test_numpy_payloads_round_trip_with_and_without_orjson(tmp_path, monkeypatch, fast):
    import numpy as np

    import link.mcap_io as mio
    if not fast:
        monkeypatch.setattr(mio, "_orjson", None)
    a = np.array([[1.5e-5, 20.0], [0.1 + 0.2, -3.0]])
    path = tmp_path / "np.mcap"
    with McapRecorder(path) as rec:
        rec.write_json("/power", "covert.PowerPlan", SCHEMA, {"power_w": a, "node": [1, 2], "n": np.int64(3)}, 5)
    (m,) = list(read_log(path))
    assert m.data == {"power_w": a.tolist(), "node": [1, 2], "n": 3}


def test_a_full_disk_breaks_the_recorder_once_and_close_never_raises_twice():
    from link.mcap_io import LogWriteError
    rec = McapRecorder("/dev/full")  # a real device that refuses every write with ENOSPC
    rec.write(_rec(0, 1))
    with pytest.raises(LogWriteError, match="/dev/full.*No space left"):
        rec.flush()
    assert rec.broken
    with pytest.raises(LogWriteError):  # later writes fail at once, without touching the file
        rec.write(_rec(1, 2))
    rec.close()  # the failure was reported: closing only releases the file
    rec.close()
    rec2 = McapRecorder("/dev/full")
    rec2.write(_rec(0, 1))
    with pytest.raises(LogWriteError, match="No space left"):  # finishing is the first write that fails
        rec2.close()
    rec2.close()  # ... and is reported once


def test_check_log_path_refuses_unwritable_places_and_leaves_good_ones_alone(tmp_path):
    from link.mcap_io import check_log_path
    afile = tmp_path / "afile"
    afile.write_bytes(b"keep")
    for bad, why in (("/dev/full", "No space left"), ("/sys/x.mcap", "ermission denied"),
                     (afile / "x.mcap", "Not a directory"), (tmp_path, "is a folder")):
        with pytest.raises(ValueError, match=f"cannot write the log .*{why}"):
            check_log_path(bad)
    check_log_path(afile)
    assert afile.read_bytes() == b"keep"  # probing an existing file does not change it
    new = tmp_path / "sub" / "new.mcap"
    assert check_log_path(new) == new and new.parent.is_dir() and not new.exists()
