"""The reference ground node: what it accepts, what it rejects, when it falls back; in process and
as a real `covert node` subprocess on a UDP socket."""
import io
import json
import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from covert.cu.cli import main as cli_main
from covert.cu.commands.node import NodeLog
from covert.cu.node import ACTIVE, FALLBACK, GroundNode, NodeConfig
from covert.cu.publish import PowerPublisher
from covert.types import PowerPlan
from link.mav import mavlink
from link.power_msg import PowerLimits, encode_power_w, split_levels
from link.signing import key_from_passphrase, signed_mav

KEY = key_from_passphrase("node-test")
WRONG = key_from_passphrase("not-the-key")
S = 1_000_000_000


def plan(t_ns, nodes=(1, 2), level_w=1e-4, h=100):
    return PowerPlan(t_ns=t_ns, lambda_=0.5, node=nodes, power_w=np.full((len(nodes), h), level_w), dt_s=0.1)


def frames_for(pub, t_ns, node=1, **kw):
    return [f for n, f in pub.frames_for(plan(t_ns, **kw)) if n == node]


def limits_frame(mav, t_ns, node=1, target=None, seq=0, part=0, session=1, issue_ns=None, level_w=1e-4, expiry_ms=10_000):
    issue_us = (t_ns if issue_ns is None else issue_ns) // 1000
    (lim,) = split_levels(node, session, seq, issue_us, 100, encode_power_w([level_w] * 10), expiry_ms)
    lim = PowerLimits(**{**lim.__dict__, "part_index": part, "part_count": max(part + 1, 1)})
    return lim.to_tunnel(100 + node if target is None else target).pack(mav)


def fresh_node(**kw):
    return GroundNode(NodeConfig(node_id=1, key=KEY, **kw))


def test_accepts_authentic_limits_and_uses_them():
    t = time.time_ns()
    node = fresh_node()
    pub = PowerPublisher(None, KEY)
    evs = [e for f in frames_for(pub, t) for e in node.feed(f, t + 1000)]
    assert [e.event for e in evs] == ["accept"] * 3 and node.stats["accepted"] == 3
    st = node.state(t + S // 2)
    assert st.mode == ACTIVE and st.power_w == pytest.approx(1e-4, rel=3e-3) and st.power_w <= 1e-4
    for f in frames_for(pub, t + S // 10, level_w=2e-4):  # the next tick's plan replaces it
        node.feed(f, t + S // 10)
    assert node.power_w(t + S // 2) == pytest.approx(2e-4, rel=3e-3)


@pytest.mark.parametrize("case,reason", [
    ("unsigned", "unsigned"), ("wrong_key", "bad_signature"), ("other_node", "not_for_me"),
    ("payload_names_other_node", "not_for_me"), ("stale", "stale"), ("future", "from_future"),
    ("expired", "expired"), ("garbage", "bad_data"),
])
def test_rejects(case, reason):
    t = time.time_ns()
    node = fresh_node()
    good = signed_mav(KEY, 255, 190)
    frame = {
        "unsigned": lambda: limits_frame(mavlink.MAVLink(None, 255, 190), t),
        "wrong_key": lambda: limits_frame(signed_mav(WRONG, 255, 190), t, level_w=20.0),
        "other_node": lambda: limits_frame(good, t, target=102),
        "payload_names_other_node": lambda: limits_frame(good, t, node=2, target=101),
        "stale": lambda: limits_frame(good, t, issue_ns=t - 5 * S),
        "future": lambda: limits_frame(good, t, issue_ns=t + 5 * S),
        "expired": lambda: limits_frame(good, t, issue_ns=t - S, expiry_ms=500),
        "garbage": lambda: b"\xfd\x09\x00\x00garbage-that-is-not-a-frame",
    }[case]()
    evs = node.feed(frame, t)
    logged = [] if case == "other_node" else [reason]  # other nodes' traffic is only counted
    assert [e.detail["reason"] for e in evs if e.event == "reject"] == logged
    assert node.stats[reason] == 1 and node.stats["accepted"] == 0 and node.state(t).mode == FALLBACK


def test_replay_out_of_order_and_duplicate_are_rejected():
    t = time.time_ns()
    node = fresh_node()
    mav = signed_mav(KEY, 255, 190)
    f_new = limits_frame(mav, t, seq=5)
    assert node.feed(f_new, t)[0].event == "accept"
    assert node.feed(f_new, t)[0].detail["reason"] == "replayed"  # the same bytes again
    old = limits_frame(mav, t, seq=4, level_w=20.0)  # authentic, newer signature, older plan
    assert node.feed(old, t)[0].detail["reason"] == "out_of_order"
    dup = limits_frame(mav, t, seq=5, level_w=20.0)  # same plan and part, re-sent
    assert node.feed(dup, t)[0].detail["reason"] == "duplicate"
    assert node.power_w(t) <= 1e-4


def test_a_torn_datagram_does_not_cost_the_next_frame():
    t = time.time_ns()
    node = fresh_node()
    frames = frames_for(PowerPublisher(None, KEY), t)
    node.feed(frames[0][:40], t)  # torn in transit
    assert [e.event for e in node.feed(frames[1], t)] == ["accept"]
    assert node.stats["accepted"] == 1


def test_forged_future_frame_does_not_lock_out_the_cu():
    t = time.time_ns()
    node = fresh_node()
    forger = signed_mav(WRONG, 255, 190, clock=lambda: time.time() + 3600)
    assert node.feed(limits_frame(forger, t, level_w=20.0), t)[0].detail["reason"] == "bad_signature"
    evs = node.feed(limits_frame(signed_mav(KEY, 255, 190), t), t)
    assert evs[0].event == "accept" and node.power_w(t) <= 1e-4


def test_falls_back_when_the_cu_goes_quiet():
    t = time.time_ns()
    node = fresh_node(quiet_s=0.5, safe_min_w=1e-7)
    pub = PowerPublisher(None, KEY)
    assert node.poll(t)[0].detail["reason"] == "no_limits"
    for f in frames_for(pub, t):
        node.feed(f, t)
    assert node.poll(t + S // 10)[0].event == ACTIVE
    assert node.poll(t + 4 * S // 10) == []
    (ev,) = node.poll(t + 51 * S // 100)
    assert (ev.event, ev.detail["reason"], ev.detail["power_w"]) == (FALLBACK, "cu_quiet", 1e-7)
    assert node.stats["fallbacks"] == 2


def test_never_uses_a_limit_past_its_horizon():
    t = time.time_ns()
    node = fresh_node(quiet_s=60.0)  # quiet timeout out of the way: only the expiry protects
    for f in frames_for(PowerPublisher(None, KEY), t, h=20):  # a 2 s horizon
        node.feed(f, t)
    assert node.state(t + 19 * S // 10).mode == ACTIVE
    st = node.state(t + 2 * S)
    assert (st.mode, st.reason, st.power_w) == (FALLBACK, "expired", 0.0)


def test_node_log_to_a_full_disk_warns_and_carries_on():
    out, err = io.StringIO(), io.StringIO()
    log = NodeLog(1, "/dev/full", out=out, err=err)
    log.write({"event": "x"})
    log.write({"event": "y"})
    assert log.file is None and err.getvalue().count("WARNING: node log '/dev/full' failed") == 1
    log.line("still running")
    assert "still running" in out.getvalue()


def test_config_checks_and_never_shows_the_key():
    assert KEY.hex() not in repr(NodeConfig(node_id=1, key=KEY)) and str(KEY) not in repr(NodeConfig(node_id=1, key=KEY))
    with pytest.raises(ValueError, match="quiet_s must be > 0"):
        NodeConfig(node_id=1, key=KEY, quiet_s=0)
    with pytest.raises(ValueError, match="safe_min_w must be >= 0"):
        NodeConfig(node_id=1, key=KEY, safe_min_w=-1)
    with pytest.raises(ValueError, match="32 bytes"):
        GroundNode(NodeConfig(node_id=1, key=b"short"))


def test_unwritable_log_and_bad_key_are_clear_errors(tmp_path, capsys):
    argv = ["node", "--listen", "udpin:127.0.0.1:0", "--id", "1", "--passphrase", "p", "--duration", "0.1"]
    assert cli_main(argv + ["--log", str(tmp_path / "no" / "dir" / "n.jsonl")]) == 2
    assert "cannot open node log" in capsys.readouterr().err
    assert cli_main(["node", "--listen", "udpin:127.0.0.1:0", "--id", "1", "--key", str(tmp_path / "k")]) == 2
    assert "signing key file" in capsys.readouterr().err
    assert cli_main(["node", "--listen", "bogus", "--id", "1", "--passphrase", "p"]) == 2
    assert "bad connection string" in capsys.readouterr().err


def free_udp_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_covert_node_subprocess(tmp_path):
    port = free_udp_port()
    key = tmp_path / "cu.key"
    key.write_bytes(KEY)
    log = tmp_path / "node.jsonl"
    cmd = [sys.executable, "-m", "covert.cu.cli", "node", "--listen", f"udpin:127.0.0.1:{port}", "--id", "1",
           "--key", str(key), "--log", str(log), "--duration", "2.5", "--quiet-s", "0.5", "--safe-min-w", "1e-7"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        assert "listening on" in proc.stdout.readline()
        pub = PowerPublisher(f"udpout:127.0.0.1:{port}", KEY)
        forger = PowerPublisher(f"udpout:127.0.0.1:{port}", WRONG, clock=lambda: time.time() + 3600)
        replay = None
        for i in range(10):
            frames = pub.publish(plan(time.time_ns()))
            replay = replay or frames[0]
            forger.publish(plan(time.time_ns(), level_w=20.0))
            time.sleep(0.1)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.sendto(replay, ("127.0.0.1", port))
        sock.close()
        t_quiet = time.time_ns()
        out, err = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    events = [json.loads(line) for line in log.read_text().splitlines()]
    accepts = [e for e in events if e["event"] == "accept"]
    assert len(accepts) == 30  # 10 plans x 3 frames for node 1; node 2's frames are not_for_me
    summary = events[-1]["stats"]
    assert summary["bad_signature"] == 30 and summary["replayed"] == 1 and summary["not_for_me"] == 60
    assert summary.get("accepted") == 30
    (fb,) = [e for e in events if e["event"] == "fallback" and e["reason"] == "cu_quiet"]
    assert fb["power_w"] == 1e-7 and 0.5 <= fb["since_last_accept_s"] < 0.7
    assert fb["t_ns"] - t_quiet < 0.7 * S
    assert "fallback reason=cu_quiet" in out and "summary" in out


def test_sigterm_stops_the_node_cleanly(tmp_path):
    log = tmp_path / "n.jsonl"
    proc = subprocess.Popen([sys.executable, "-m", "covert.cu.cli", "node", "--listen", f"udpin:127.0.0.1:{free_udp_port()}",
                             "--id", "2", "--passphrase", "p", "--log", str(log)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        assert "listening on" in proc.stdout.readline()
        proc.terminate()
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "summary" in out and json.loads(log.read_text().splitlines()[-1])["event"] == "summary"
