"""link.sim and `covert sim`: the swarm as MAVLink vehicles over real UDP loopback."""
from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from covert.cu.cli import main
from link.codec import Decoder
from link.connection import MavlinkReceiver
from link.geodesy import Origin
from link.mav import mavlink, mavutil
from link.sim import config_for_rate, run_swarm
from link.swarm import Swarm, SwarmConfig


def _receive_run(rx, truth_sock, decoder, deadline_s):
    """Decode everything from `rx` until the sim's final truth datagram, then drain the rest."""
    reports, truth, done = [], [], None
    t_end = time.monotonic() + deadline_s
    while time.monotonic() < t_end:
        for d in rx.recv(0.01):
            reports += decoder.feed(d.data, d.t_ns, d.sender)
        while done is None:
            try:
                msg = json.loads(truth_sock.recv(65535))
            except (BlockingIOError, socket.timeout):
                break
            if msg.get("done"):
                done = msg
            else:
                truth.append(msg)
        if done is not None and decoder.stats["frames"] >= done["sent"]:
            break
    for d in rx.recv(0.2):
        reports += decoder.feed(d.data, d.t_ns, d.sender)
    return reports, truth, done


@pytest.fixture
def truth_sock():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    yield s
    s.close()


def test_64_uavs_10hz_30s_over_udp_loopback_lose_nothing(truth_sock):
    """`covert sim` in its own process, 64 vehicles at 10 Hz for 30 simulated s (x6 accelerated)."""
    with MavlinkReceiver("udpin:127.0.0.1:0") as rx:
        port = rx.address[1]
        sim = subprocess.Popen(
            [sys.executable, "-m", "covert.cu.cli", "sim", "--out", f"udpout:127.0.0.1:{port}", "--uavs", "64",
             "--duration", "30", "--rate", "10", "--speedup", "6", "--seed", "3",
             "--truth-out", f"127.0.0.1:{truth_sock.getsockname()[1]}"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        try:
            dec = Decoder(Origin())
            reports, truth, done = _receive_run(rx, truth_sock, dec, deadline_s=40)
            assert sim.wait(timeout=10) == 0, sim.stdout.read().decode()
        finally:
            if sim.poll() is None:
                sim.kill()
    # positions at 10 Hz, HEARTBEAT and HOME_POSITION (the area centre) at 1 Hz, per vehicle
    assert done is not None and done["sent"] == 300 * 64 + 30 * 64 + 30 * 64
    assert dec.stats["frames"] == done["sent"]
    assert dec.stats["positions"] == 300 * 64 and dec.stats["heartbeats"] == 30 * 64
    assert dec.stats["home_positions"] == 30 * 64
    assert dec.stats["rejected"] == dec.stats["unknown"] == 0
    assert sorted({r.sysid for r in reports}) == list(range(1, 65))
    per = {s: [r.time_boot_ms for r in reports if r.sysid == s] for s in range(1, 65)}
    assert all(v == list(range(0, 30000, 100)) for v in per.values())
    assert set(dec.vehicles.values()) == {(mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)}
    # Positions match the truth side channel step for step.
    assert len(truth) == 300
    t_by_boot = {m["time_boot_ms"]: np.array(m["p_enu_m"]) for m in truth}
    err = [np.linalg.norm(r.p_enu_m - t_by_boot[r.time_boot_ms][r.sysid - 1]) for r in reports[::37]]
    assert max(err) < 0.02


def test_run_swarm_frames_match_the_swarm_and_heartbeat_at_1hz(truth_sock):
    cfg = SwarmConfig(n_uavs=3, dims=2)
    with MavlinkReceiver("udpin:127.0.0.1:0") as rx:
        c = run_swarm(f"udpout:127.0.0.1:{rx.address[1]}", cfg, seed=5, rate_hz=10, duration_s=2.5, speedup=0,
                      truth_out=f"127.0.0.1:{truth_sock.getsockname()[1]}")
        dec = Decoder(Origin())
        reports, truth, done = _receive_run(rx, truth_sock, dec, deadline_s=5)
    assert c["steps"] == 25 and c["positions"] == 75 and c["heartbeats"] == 9 and c["homes"] == 9
    assert c["frames"] == 93
    assert done == {"done": True, "sent": 93}
    assert set(truth[0]) == {"t_s", "time_boot_ms", "uav", "p_enu_m", "v_enu_m_s", "sent"}
    assert truth[0]["uav"] == [1, 2, 3] and truth[-1]["sent"] == 93
    ref = Swarm(cfg, 5)
    for k in range(25):
        got = sorted((r for r in reports if r.time_boot_ms == 100 * k), key=lambda r: r.sysid)
        assert [r.sysid for r in got] == [1, 2, 3]
        assert np.allclose([r.p_enu_m for r in got], ref.p_m, atol=0.02)
        assert np.allclose([r.v_enu_m_s for r in got], ref.v_m_s, atol=0.01)
        assert np.allclose([r.relative_alt_m for r in got], cfg.alt_2d_m, atol=0.001)
        for r, v in zip(got, ref.v_m_s):
            assert r.hdg_deg == pytest.approx(math.degrees(math.atan2(v[0], v[1])) % 360, abs=0.01)
        ref.step()


def test_real_time_pacing():
    cfg = SwarmConfig(n_uavs=2)
    c = run_swarm("udpout:127.0.0.1:9", cfg, rate_hz=20, duration_s=0.6, speedup=1.0)
    assert 0.5 <= c["wall_s"] < 1.5 and c["steps"] == 12
    c = run_swarm("udpout:127.0.0.1:9", cfg, rate_hz=20, duration_s=0.6, speedup=4.0)
    assert 0.1 <= c["wall_s"] < 0.5


def test_rate_keeps_the_turn_rate():
    base = SwarmConfig()
    assert config_for_rate(base, 10) == base
    c = config_for_rate(base, 50)
    assert c.dt_s == pytest.approx(0.02) and c.theta_max_rad / c.dt_s == pytest.approx(math.radians(18.0))
    # The flown turn radius is the same at 5 Hz and 50 Hz: V / (theta/dt) ~ 64 m.
    for rate in (5, 50):
        cfg = config_for_rate(SwarmConfig(n_uavs=1, r_att_m=0.0, r_rep_m=0.0), rate)
        assert cfg.v_max_m_s / (cfg.theta_max_rad / cfg.dt_s) == pytest.approx(63.66, abs=0.01)
    with pytest.raises(ValueError, match="rate_hz"):
        config_for_rate(base, 0)


def test_sim_to_tlog_reads_in_pymavlink(tmp_path):
    path = str(tmp_path / "sim.tlog")
    assert main(["sim", "--out", path, "--uavs", "2", "--duration", "1", "--speedup", "max"]) == 0
    m = mavutil.mavlink_connection(path)
    kinds = []
    while (msg := m.recv_match()) is not None:
        kinds.append((msg.get_type(), msg.get_srcSystem()))
    assert kinds.count(("GLOBAL_POSITION_INT", 1)) == kinds.count(("GLOBAL_POSITION_INT", 2)) == 10
    assert kinds.count(("HEARTBEAT", 1)) == 1


@pytest.mark.parametrize("argv, words", [
    (["--out", "serial:/dev/ttyS0"], "udpin:HOST:PORT"),
    (["--uavs", "0"], "positive int"),
    (["--uavs", "256"], "1..255"),
    (["--dims", "4"], "choose from"),
    (["--rate", "-3"], "positive float"),
    (["--speedup", "fast"], "'max'"),
    (["--truth-out", "nowhere"], "HOST:PORT"),
    (["--origin", "1,2"], "LAT,LON,ALT"),
    (["--duration", "nan"], "positive float"),
])
def test_bad_option_is_one_line(capsys, argv, words):
    with pytest.raises(SystemExit) as e:
        main(["sim", *argv])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and words in err and err.startswith("covert sim: error:")


def test_bad_value_reaching_run_is_one_line(capsys):
    assert main(["sim", "--rate", "0.01", "--duration", "100", "--out", "udpout:127.0.0.1:9"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "rate_hz" in err
