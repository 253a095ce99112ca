"""`covert run`: options and configuration, bad input as one-line errors, and a live run against
`covert sim` with truth and publishing (every published frame is on /mavlink/out)."""
from __future__ import annotations

import socket
import subprocess
import sys

import pytest

from covert.cu.cli import build_parser, main
from covert.cu.commands.run import config_from_args
from covert.cu.config import CUConfig
from link.geodesy import Origin
from link.mcap_io import read_log, read_metadata
from tests.conftest import free_udp_port


def _args(*argv):
    return build_parser().parse_args(["run", *argv])


def test_configuration_defaults_then_toml_then_flags(tmp_path):
    assert config_from_args(_args()) == CUConfig()
    toml = tmp_path / "cu.toml"
    toml.write_text('[cu]\nlambda = 0.3\npredictor = "cv"\nnodes_n = 10\n')
    cfg = config_from_args(_args("--config", str(toml), "--predictor", "ct"))
    assert (cfg.lambda_, cfg.predictor, cfg.nodes_n) == (0.3, "ct", 10)
    assert CUConfig.from_dict(cfg.to_dict()) == cfg
    assert CUConfig(key="secret").to_dict()["key"] == "<given>"  # never a key in a log


@pytest.mark.parametrize("argv,message", [
    (["--source", "bogus:1"], "udpin:HOST:PORT"),
    (["--lambda", "1.5"], "lambda must be in (0, 1]"),
    (["--nodes", "0"], "nodes must be >= 1"),
    (["--origin", "95,0,0"], "outside WGS84"),
    (["--nodes-file", "/nonexistent/nodes.csv"], "nodes.csv"),
    (["--duration", "-1"], "--duration must be > 0"),
])
def test_bad_input_is_a_one_line_error(argv, message, capsys, tmp_path):
    assert main(["run", "--log", str(tmp_path / "x.mcap"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_bad_toml_key_is_refused(tmp_path):
    toml = tmp_path / "cu.toml"
    toml.write_text("[cu]\nlamda = 0.3\n")
    with pytest.raises(ValueError, match="unknown configuration key"):
        config_from_args(_args("--config", str(toml)))


def test_live_run_with_truth_and_publishing(tmp_path):
    port, tport = free_udp_port(), free_udp_port()
    nodes_rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    nodes_rx.bind(("127.0.0.1", 0))
    nodes_rx.settimeout(0.5)
    log = tmp_path / "run.mcap"
    cu = subprocess.Popen([sys.executable, "-m", "covert.cu.cli", "run", "--source", f"udpin:127.0.0.1:{port}",
                           "--truth-in", f"127.0.0.1:{tport}", "--duration", "8", "--speedup", "4", "--nodes", "5",
                           f"--origin={Origin()}",  # the sim's site (truth is in its frame; its first home may
                           # be sent before the CU listens, and the first fix would then be the origin)
                           "--predictor", "ct", "--lambda", "0.4", "--publish",
                           f"udpout:127.0.0.1:{nodes_rx.getsockname()[1]}", "--passphrase", "demo-passphrase",
                           "--log", str(log), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    sim = subprocess.Popen([sys.executable, "-m", "covert.cu.cli", "sim", "--out", f"udpout:127.0.0.1:{port}",
                            "--truth-out", f"127.0.0.1:{tport}", "--duration", "20", "--speedup", "4", "--seed", "2"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    got = []
    try:
        while cu.poll() is None:
            try:
                got.append(nodes_rx.recv(4096))
            except TimeoutError:
                pass
        out, _ = cu.communicate(timeout=30)
        while True:
            try:
                got.append(nodes_rx.recv(4096))
            except TimeoutError:
                break
    finally:
        for p in (cu, sim):
            if p.poll() is None:
                p.kill()
            p.wait(timeout=10)
        nodes_rx.close()
    assert cu.returncode == 0, out
    assert "tracking RMSE vs truth" in out and log.with_suffix(".png").is_file()
    meta = read_metadata(log)
    assert meta["cu"]["lambda_"] == 0.4 and meta["cu"]["passphrase"] == "<given>" and meta["run"]["command"] == "run"
    sent = [m.data for m in read_log(log, topics=["/mavlink/out"])]
    plans = [m.data for m in read_log(log, topics=["/power"])]
    # the first ~0.2 s are the fail-safe start-up (a new sysid is a track after 3 reports): no lambda
    start = [p for p in plans if p["lambda"] is None]
    assert len(start) <= 5 and all(p["lambda"] is None for p in plans[:len(start)])
    assert len(plans) > 40 and all(p["lambda"] == 0.4 and len(p["node"]) == 5 for p in plans[len(start):])
    assert len(sent) >= len(plans) * 5 and sorted(sent) == sorted(got)  # what went out is what was logged
    assert all(f[0] == 0xFD and f[2] & 0x01 for f in sent)  # MAVLink2, signed
    (summary,) = [m.data for m in read_log(log, topics=["/cu/summary"])]
    # better than the raw radar (5 m per axis: 8.7 m 3D RMS); live, scheduling jitter on a loaded
    # machine adds to it (in-process the tracker reaches ~2.7 m: test_loop.py)
    assert summary["tracking_rmse_m"] < 8.0 and summary["uav_ids"] == [1, 2, 3, 4]
    # --duration counts source seconds from the first datagram (late ticks on a loaded machine
    # shorten the summary's first-to-last-tick span by up to about a second)
    assert 6.0 <= summary["duration_s"] <= 9.0


def test_run_from_a_tlog_uses_the_files_clock(tmp_path, capsys):
    import struct

    from link.codec import encode_global_position_int_batch, encode_heartbeat
    from link.geodesy import Origin
    from link.swarm import Swarm, SwarmConfig

    sw = Swarm(SwarmConfig(n_uavs=3), seed=4)
    t0_us = 1_750_000_000_000_000
    tlog = tmp_path / "flight.tlog"
    with open(tlog, "wb") as f:
        for k in range(120):  # 12 s at 10 Hz
            frames = encode_global_position_int_batch([1, 2, 3], k * 100, sw.p_m, sw.v_m_s, Origin(), [k] * 3)
            if k % 10 == 0:
                frames += [encode_heartbeat(s) for s in (1, 2, 3)]
            for fr in frames:
                f.write(struct.pack(">Q", t0_us + k * 100_000) + fr)
            sw.step()
    log = tmp_path / "tlog.mcap"
    assert main(["run", "--source", str(tlog), "--log", str(log), "--quiet", "--no-plot", "--predictor", "cv"]) == 0
    tracks = [m for m in read_log(log, topics=["/tracks"])]
    assert 118 <= len(tracks) <= 121
    assert tracks[0].t_ns == t0_us * 1000 and [t["uav"] for t in tracks[-1].data["tracks"]] == [1, 2, 3]
    assert sum(1 for _ in read_log(log, topics=["/mavlink/in"])) == 120 * 3 + 12 * 3
    assert "predictor per tick" in capsys.readouterr().out


def _write_tlog(path, n_ticks=120, uavs=(1, 2, 3), seed=4):
    import struct

    from link.codec import encode_global_position_int_batch, encode_heartbeat
    from link.geodesy import Origin
    from link.swarm import Swarm, SwarmConfig

    sw = Swarm(SwarmConfig(n_uavs=len(uavs)), seed=seed)
    with open(path, "wb") as f:
        for k in range(n_ticks):
            frames = encode_global_position_int_batch(list(uavs), k * 100, sw.p_m, sw.v_m_s, Origin(), [k] * len(uavs))
            if k % 10 == 0:
                frames += [encode_heartbeat(s) for s in uavs]
            for fr in frames:
                f.write(struct.pack(">Q", 1_750_000_000_000_000 + k * 100_000) + fr)
            sw.step()
    return path


@pytest.mark.parametrize("where", ["/dev/full", "/sys/x.mcap", "in-a-file"])
def test_unwritable_log_is_a_one_line_error_before_anything_runs(where, tmp_path, capsys):
    tlog = _write_tlog(tmp_path / "f.tlog", n_ticks=20)
    log = str(tmp_path / "afile" / "x.mcap") if where == "in-a-file" else where
    (tmp_path / "afile").write_bytes(b"")
    assert main(["run", "--source", str(tlog), "--log", log, "--quiet", "--no-plot", "--predictor", "cv"]) == 2
    cap = capsys.readouterr()
    assert cap.out == ""  # nothing started: no "waiting for MAVLink", no summary
    assert "cannot write the log" in cap.err and len(cap.err.strip().splitlines()) == 1


def _limited_file_size(limit_b):
    import resource

    def pre():  # the kernel refuses writes past limit_b with EFBIG (Python ignores SIGXFSZ)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_b, limit_b))
    return pre


@pytest.mark.parametrize("policy", ["stop", "continue"])
def test_a_log_that_fails_mid_run_stops_cleanly_or_is_dropped_loudly(policy, tmp_path):
    tlog = _write_tlog(tmp_path / "f.tlog")  # 12 s, 3 UAVs
    log = tmp_path / "x.mcap"
    p = subprocess.run([sys.executable, "-m", "covert.cu.cli", "run", "--source", str(tlog), "--log", str(log), "--quiet",
                        "--no-plot", "--predictor", "cv", "--on-log-error", policy], capture_output=True, text=True,
                       timeout=120, preexec_fn=_limited_file_size(60_000))
    assert "Traceback" not in p.stdout + p.stderr, p.stdout + p.stderr
    if policy == "stop":
        assert p.returncode == 2
        err = p.stderr.strip().splitlines()
        assert len(err) == 1 and "stopped: writing the log" in err[0] and "File too large" in err[0]
        assert "STOPPED EARLY" in p.stdout and "covert recover" in err[0]
    else:
        assert p.returncode == 0, p.stdout + p.stderr
        assert p.stderr.count("WARNING: THE LOG IS NO LONGER BEING WRITTEN") == 1
        assert "120 ticks" in p.stdout or "121 ticks" in p.stdout  # the CU ran to the end of the stream
        (row,) = [ln for ln in p.stdout.splitlines() if ln.startswith("publish errors / sink errors")]
        assert row.split()[-1].endswith("File too large") or "/ 1 " in row
    assert 0 < log.stat().st_size <= 60_000


def test_a_spoofed_uav_shows_in_the_printed_summary_as_a_sysid_collision(tmp_path):
    """Two real UDP senders, the second using UAV 1's sysid, against the live UDP source."""
    import threading
    import time

    import numpy as np

    from covert.cu.session import run_session
    from covert.cu.sources import UdpMavlinkSource
    from link.codec import encode_global_position_int
    from link.geodesy import Origin

    src = UdpMavlinkSource("udpin:127.0.0.1:0", 10.0, 1.0, duration_s=1.5, wait_first_s=10.0)
    stop = threading.Event()

    def senders():
        real, spoof = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
        k = 0
        while not stop.is_set() and k < 100:
            for sid in (1, 2):
                real.sendto(encode_global_position_int(sid, 100 * k, np.array([100.0 * sid + k, 50, 40]),
                                                       np.array([10.0, 0, 0]), Origin(), seq=k & 0xFF), src.address)
            spoof.sendto(encode_global_position_int(1, 100 * k, np.array([400.0, 400, 40]), np.zeros(3), Origin(),
                                                    seq=k & 0xFF), src.address)
            k += 1
            time.sleep(0.05)
        real.close()
        spoof.close()

    th = threading.Thread(target=senders, daemon=True)
    th.start()
    lines: list[str] = []
    try:
        s = run_session(CUConfig(predictor="cv", nodes_n=3, horizon_steps=10), src, tmp_path / "spoof.mcap",
                        plot=False, quiet=True, out=lines.append)
    finally:
        stop.set()
        th.join(5)
    table = "\n".join(lines)
    assert s["sysid_collisions"] > 0
    (row,) = [ln for ln in table.splitlines() if ln.startswith("sysid collisions / restarts / out-of-order")]
    assert row.split()[6] == str(s["sysid_collisions"]) and "SYSID COLLISION" in row
