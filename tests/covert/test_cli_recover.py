"""kill -9 during a live `covert run`: `covert recover` keeps everything but at most the last 1.5 s."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from link.mcap_io import read_log
from tests.conftest import free_udp_port


def _start(tmp_path):
    port = free_udp_port()
    log = tmp_path / "live.mcap"
    cu = subprocess.Popen([sys.executable, "-m", "covert.cu.cli", "run", "--source", f"udpin:127.0.0.1:{port}",
                           "--duration", "60", "--log", str(log), "--predictor", "ct", "--quiet", "--no-plot"],
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    sim = subprocess.Popen([sys.executable, "-m", "covert.cu.cli", "sim", "--out", f"udpout:127.0.0.1:{port}",
                            "--duration", "60", "--seed", "5"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t_end = time.monotonic() + 40
    while time.monotonic() < t_end and (not log.exists() or log.stat().st_size < 20_000):
        if cu.poll() is not None:
            sim.kill()
            raise AssertionError(cu.stdout.read().decode())
        time.sleep(0.1)
    return cu, sim, log


def test_kill_9_during_a_live_run_then_recover(tmp_path):
    out = tmp_path / "recovered.mcap"
    cu, sim, log = _start(tmp_path)
    try:
        assert log.stat().st_size >= 20_000, "the CU wrote nothing in 40 s"
        time.sleep(2.3)
        t_kill_ns = time.time_ns()
        os.kill(cu.pid, signal.SIGKILL)
        cu.wait(timeout=10)
    finally:
        for p in (cu, sim):
            if p.poll() is None:
                p.kill()
            p.wait(timeout=10)
    with pytest.raises(ValueError, match="covert recover"):
        list(read_log(log))
    p = subprocess.run([sys.executable, "-m", "covert.cu.cli", "recover", str(log), "--out", str(out)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "torn tail dropped" in p.stdout
    msgs = list(read_log(out, order="file"))
    assert {"/mavlink/in", "/tracks", "/forecast", "/power", "/cu/stats", "/nodes"} <= {m.topic for m in msgs}
    last_ns = max(m.t_ns for m in msgs)
    print(f"kill -9: the recovered log ends {(t_kill_ns - last_ns) / 1e9:.2f} s before the kill")
    assert (t_kill_ns - last_ns) / 1e9 <= 1.5
    assert [m.sequence for m in msgs] == list(range(1, len(msgs) + 1))  # no hole before the torn tail


def test_sigterm_ends_a_live_run_cleanly(tmp_path):
    cu, sim, log = _start(tmp_path)
    try:
        time.sleep(1.0)
        cu.send_signal(signal.SIGTERM)
        out, _ = cu.communicate(timeout=30)
    finally:
        for p in (cu, sim):
            if p.poll() is None:
                p.kill()
            p.wait(timeout=10)
    assert cu.returncode == 0, out
    assert b"covert run: summary" in out
    (summary,) = [m.data for m in read_log(log, topics=["/cu/summary"])]  # a finished file: no recover needed
    assert summary["interrupted"] is True and summary["ticks"] > 10


# ---------------------------------------------------------------- damaged logs, bad outputs (issue 13)

def _damaged_log(tmp_path):
    from tests.link.test_mcap_damage import damage, make_log
    good = make_log(tmp_path / "good.mcap")
    return good, damage(good, tmp_path / "damaged.mcap", 0.5)


def _cli(capsys, *argv):
    from covert.cu.cli import main
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.parametrize("command", ["replay", "evaluate"])
def test_replay_and_evaluate_of_a_damaged_log_are_one_line(tmp_path, capsys, command):
    _, bad = _damaged_log(tmp_path)
    extra = ["--log", str(tmp_path / "replayed.mcap")] if command == "replay" else []
    rc, out, err = _cli(capsys, command, str(bad), *extra)
    assert rc == 2, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "damaged" in lines[0] and "covert recover" in lines[0], err
    assert "Traceback" not in err + out


def test_recover_skips_the_damaged_chunk_and_goes_on(tmp_path, capsys):
    good, bad = _damaged_log(tmp_path)
    rc, out, err = _cli(capsys, "recover", str(bad), "--out", str(tmp_path / "rec.mcap"))
    assert rc == 0, err
    assert "skipped 1 damaged stretch" in out
    n_good = sum(1 for _ in read_log(good))
    assert n_good - 120 <= sum(1 for _ in read_log(tmp_path / "rec.mcap")) < n_good


def test_recover_refusals_are_one_line_and_exit_2(tmp_path, capsys):
    txt = tmp_path / "notes.txt"
    txt.write_text("not a log\n")
    good, _ = _damaged_log(tmp_path)
    size = os.path.getsize(good)
    link = tmp_path / "link.mcap"
    link.symlink_to(good)
    for argv, says in ((["recover", str(txt)], "not an MCAP log"),
                       (["recover", str(good), "--out", "/"], "is a folder"),
                       (["recover", str(good), "--out", str(link)], "different file from the input"),
                       (["recover", str(link), "--out", str(good)], "different file from the input"),
                       (["recover", str(tmp_path / "missing.mcap")], "no log at")):
        rc, out, err = _cli(capsys, *argv)
        assert rc == 2 and len(err.strip().splitlines()) == 1 and says in err, (argv, out, err)
    assert os.path.getsize(good) == size and sum(1 for _ in read_log(good)) > 0
