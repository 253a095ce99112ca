"""Damaged logs (issue 13): readers say so in one line, `recover` skips bad chunks and keeps the rest,
and the recorder reports a log that disappears during the run. Real MCAP files, read back by mcap."""
from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

from link.mcap_io import LogReadError, LogWriteError, McapRecorder, read_log, read_metadata, recover

N = 3000


def make_log(path, n=N, chunk_size=4096):
    rng = np.random.default_rng(7)
    with McapRecorder(path, metadata={"origin": "1,2,3"}, chunk_size=chunk_size) as rec:
        for k in range(n):
            t = 10**9 + k * 10**7
            rec.write_raw("/mavlink/in", rng.integers(0, 256, 40).astype(np.uint8).tobytes(), t, ("10.0.0.1", 14550))
            if k % 10 == 0:
                rec.write_json("/cu/stats", "covert.CuStats", {"type": "object"}, {"t_ns": t, "k": k}, t)
    return path


def damage(src, dst, at_frac, size=16, byte=0):
    b = bytearray(open(src, "rb").read())
    at = int(len(b) * at_frac)
    b[at:at + size] = bytes([byte]) * size
    open(dst, "wb").write(b)
    return dst


@pytest.fixture(scope="module")
def good_log(tmp_path_factory):
    return make_log(tmp_path_factory.mktemp("logs") / "good.mcap")


def test_damage_in_the_middle_is_one_line_for_readers_and_costs_recover_one_chunk(good_log, tmp_path):
    total = N + N // 10
    hits = 0
    for frac in np.linspace(0.05, 0.95, 12):
        bad = damage(good_log, tmp_path / "bad.mcap", frac)
        try:
            n_read = sum(1 for _ in read_log(bad, order="file"))
            assert n_read == total  # damage that missed every chunk's data (a message index): nothing lost
        except LogReadError as e:
            hits += 1
            assert "\n" not in str(e) and "damaged" in str(e) and "covert recover" in str(e)
            c = recover(bad, tmp_path / "rec.mcap")
            msgs = list(read_log(tmp_path / "rec.mcap", order="file"))
            assert len(msgs) == c["messages"] >= total - 120  # one 4 KiB chunk holds ~90 messages
            assert c["truncated"] and c["damaged"] >= 1 and not c["torn_tail"]
            assert max(m.t_ns for m in msgs) == 10**9 + (N - 1) * 10**7  # the rest after the damage is kept
            assert read_metadata(tmp_path / "rec.mcap") == {"origin": "1,2,3"}
    assert hits >= 6


def test_recover_keeps_the_good_chunks_around_several_damaged_ones(good_log, tmp_path):
    bad = tmp_path / "bad.mcap"
    shutil.copy(good_log, bad)
    for frac in (0.05, 0.3, 0.31, 0.6):
        damage(bad, bad, frac, size=64, byte=0xFF)
    c = recover(bad, tmp_path / "rec.mcap")
    assert c["messages"] >= N + N // 10 - 4 * 120 and c["damaged"] >= 2
    seqs = [m.sequence for m in read_log(tmp_path / "rec.mcap", order="file")]
    assert seqs == sorted(seqs) and seqs[-1] == N + N // 10


def test_torn_tail_and_zero_fill(good_log, tmp_path):
    data = open(good_log, "rb").read()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: len(data) // 2])
    c = recover(torn, tmp_path / "rec.mcap")
    assert c["torn_tail"] and c["truncated"] and 0.4 * N < c["messages"] < 0.6 * (N + N // 10)
    zeros = tmp_path / "zeros.mcap"  # a file system that lost its tail after a crash: zeros
    zeros.write_bytes(data[: len(data) // 2] + bytes(len(data) // 2))
    assert recover(zeros, tmp_path / "rec2.mcap")["messages"] == c["messages"]


def test_not_an_mcap(tmp_path):
    txt = tmp_path / "notes.mcap"
    txt.write_text("hello\n" * 100)
    with pytest.raises(LogReadError, match="not an MCAP log"):
        recover(txt, tmp_path / "out.mcap")
    with pytest.raises(LogReadError, match="not an MCAP log"):
        list(read_log(txt))
    assert not (tmp_path / "out.mcap").exists()


def test_recover_refuses_its_input_by_any_path(good_log, tmp_path):
    log = tmp_path / "log.mcap"
    shutil.copy(good_log, log)
    size = log.stat().st_size
    link = tmp_path / "link.mcap"
    link.symlink_to(log)
    hard = tmp_path / "hard.mcap"
    os.link(log, hard)
    os.mkdir(tmp_path / "sub")
    for out in (log, link, hard, tmp_path / "sub" / ".." / "log.mcap"):
        with pytest.raises(ValueError, match="different file from the input"):
            recover(log, out)
    with pytest.raises(ValueError, match="different file from the input"):
        recover(link, log)
    assert log.stat().st_size == size and list(read_log(log))  # untouched
    with pytest.raises(ValueError, match="is a folder"):
        recover(log, "/")
    with pytest.raises(ValueError, match="does not exist"):
        recover(log, tmp_path / "nope" / "x.mcap")


def test_recorder_raises_when_its_file_is_removed_mid_run(tmp_path):
    for what in ("file", "folder"):
        folder = tmp_path / what
        rec = McapRecorder(folder / "run.mcap", flush_interval_s=1000)
        rec.write_raw("/mavlink/in", b"x" * 10, 1, None)
        rec.flush()
        if what == "file":
            os.unlink(folder / "run.mcap")
        else:
            shutil.rmtree(folder)
        rec.write_raw("/mavlink/in", b"x" * 10, 2, None)
        with pytest.raises(LogWriteError, match="removed or replaced"):
            rec.flush()
        assert rec.broken
        with pytest.raises(LogWriteError):
            rec.write_raw("/mavlink/in", b"x", 3, None)
        rec.close()  # releases the file; the failure was already raised


def test_recorder_close_raises_when_the_file_was_replaced(tmp_path):
    p = tmp_path / "run.mcap"
    rec = McapRecorder(p, flush_interval_s=1000)
    rec.write_raw("/mavlink/in", b"x" * 10, 1, None)
    os.unlink(p)
    p.write_bytes(b"someone else's file")
    with pytest.raises(LogWriteError, match="removed or replaced"):
        rec.close()
    assert p.read_bytes() == b"someone else's file"


def test_a_file_cut_on_a_record_boundary_is_torn_not_complete(tmp_path):
    """What SIGKILL leaves: the flushed chunks and nothing after them, no summary, no footer."""
    rec = McapRecorder(tmp_path / "live.mcap", chunk_size=4096, flush_interval_s=1000)
    for k in range(500):
        rec.write_raw("/mavlink/in", bytes([k % 256]) * 40, 10**9 + k, None)
    rec.flush()
    shutil.copy(tmp_path / "live.mcap", tmp_path / "killed.mcap")  # the file as a kill -9 would leave it
    rec.close()
    with pytest.raises(LogReadError, match="damaged or incomplete"):
        list(read_log(tmp_path / "killed.mcap"))
    c = recover(tmp_path / "killed.mcap", tmp_path / "rec.mcap")
    assert c["messages"] == 500 and c["torn_tail"] and c["truncated"] and "no footer" in c["error"]
    c2 = recover(tmp_path / "live.mcap", tmp_path / "rec2.mcap")  # the finished one
    assert c2["messages"] == 500 and not c2["truncated"] and not c2["torn_tail"]


def test_require_cu_log_tells_a_foreign_mcap_from_ours(good_log, tmp_path):
    from mcap.writer import Writer

    from link.mcap_io import require_cu_log
    assert {"/mavlink/in", "/cu/stats"} <= require_cu_log(good_log)
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="ros2bag")
        w.add_message(w.register_channel("/imu", "json", w.register_schema("Imu", "jsonschema", b"{}")), 1, b"{}", 1)
        w.finish()
    with pytest.raises(LogReadError, match="another tool .ros2bag.*not a covert log"):
        require_cu_log(other)
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(open(good_log, "rb").read()[:5000])
    with pytest.raises(LogReadError, match="damaged or incomplete"):
        require_cu_log(torn)
