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
        for _ in range(10):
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


# --- issue 13: a node nobody can lock out ------------------------------------------------------

def run_node(tmp_path, port, *extra, duration=3.0):
    log = tmp_path / "node.jsonl"
    cmd = [sys.executable, "-m", "covert.cu.cli", "node", "--listen", f"udpin:127.0.0.1:{port}", "--id", "1",
           "--passphrase", "node-test", "--log", str(log), "--duration", str(duration), *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert "listening on" in proc.stdout.readline()
    return proc, log


def finish(proc, log):
    try:
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    return [json.loads(line) for line in log.read_text().splitlines()]


def test_an_authentic_frame_signed_an_hour_ahead_then_a_restart_does_not_lock_out_the_cu(tmp_path):
    """A CU whose clock jumped an hour ahead signs one plan; it is rejected as from_future and
    moves nothing, so the restarted CU's 150 frames are all accepted (before: 150 `replayed`)."""
    port = free_udp_port()
    proc, log = run_node(tmp_path, port, "--quiet-s", "5", duration=2.5)
    try:
        dest = f"udpout:127.0.0.1:{port}"
        first = PowerPublisher(dest, KEY, session=1_000)
        for _ in range(5):
            first.publish(plan(time.time_ns()))
            time.sleep(0.02)
        jumped = PowerPublisher(dest, KEY, session=1_000, clock=lambda: time.time() + 3600)
        jumped.publish(plan(time.time_ns() + 3600 * S, level_w=20.0))
        time.sleep(0.05)
        restarted = PowerPublisher(dest, KEY, session=1_001)  # the CU restarts, its clock right again
        for _ in range(50):
            restarted.publish(plan(time.time_ns()))
            time.sleep(0.02)
    finally:
        events = finish(proc, log)
    accepted = [e for e in events if e["event"] == "accept"]
    stats = events[-1]["stats"]
    assert len([e for e in accepted if e["session"] == 1_001]) == 150
    assert stats["from_future"] == 3 and stats.get("replayed", 0) == 0 and stats["accepted"] == 165


def test_a_node_clock_behind_the_cu_stays_active_and_clamps_to_max_w(tmp_path):
    """The node's clock 0.45 s behind the CU's (the CU's ahead, as the node sees it): every plan
    starts in the node's future, so it needs the plans of the last 0.45 s (before: it kept 4,
    0% active, said `expired`). The levels are 1e30 W (code 65535): applied as --max-w."""
    port = free_udp_port()
    proc, log = run_node(tmp_path, port, "--max-w", "0.5", "--quiet-s", "1.0", duration=3.6)
    ahead = 0.45
    try:
        pub = PowerPublisher(f"udpout:127.0.0.1:{port}", KEY, clock=lambda: time.time() + ahead)
        t_stop = time.monotonic() + 2.0
        while time.monotonic() < t_stop:
            pub.publish(plan(time.time_ns() + int(ahead * S), level_w=1e30))
            time.sleep(0.1)
        t_quiet = time.time_ns()
    finally:
        events = finish(proc, log)
    first_accept = next(e["t_ns"] for e in events if e["event"] == "accept")
    modes = [e for e in events if e["event"] in ("active", "fallback") and e["t_ns"] >= first_accept]
    assert [m["event"] for m in modes] == ["fallback", "active", "fallback"]
    assert modes[0]["reason"] == "not_started"  # truthful: the plans begin in its future
    # active once the first plan starts: `ahead` after it was sent, less the delivery time the accept waited for
    assert ahead - 0.05 <= (modes[1]["t_ns"] - first_accept) / S < ahead + 0.25
    assert modes[1]["power_w"] == 0.5  # clamped: never 3.4e47 W
    assert modes[2]["reason"] == "cu_quiet" and modes[2]["t_ns"] > t_quiet
    assert events[-1]["stats"]["clamped"] == events[-1]["stats"]["accepted"] > 50


@pytest.mark.parametrize("behind_s", [1.0, 1.9])
def test_plans_held_cover_max_age(behind_s):
    """In process, node clock up to max_age_s behind: active from the moment the first plan starts."""
    t0 = time.time_ns()
    node = fresh_node(max_age_s=2.0)
    pub = PowerPublisher(None, KEY, clock=lambda: t0 / 1e9)
    active, n = 0, 0
    for i in range(60):  # 6 s at 10 Hz
        t_rx = t0 + i * S // 10
        for f in frames_for(pub, t_rx + int(behind_s * S)):
            assert node.feed(f, t_rx)[0].event == "accept"
        if t_rx >= t0 + int(behind_s * S):
            n += 1
            active += node.state(t_rx + S // 20).mode == ACTIVE
    assert active == n > 0
    assert node.plans_held <= 2.0 * 10 + 2


def test_a_restart_after_the_clock_stepped_back_is_accepted_within_one_plan_and_replays_stay_rejected():
    now = [time.time()]

    def clock():  # both the CU's and the node's clock: one time source, stepped back below
        return now[0]

    node = GroundNode(NodeConfig(node_id=1, key=KEY, max_age_s=2.0), clock=clock)
    cu1 = PowerPublisher(None, KEY, clock=clock)
    recorded = []
    for _ in range(20):
        for f in frames_for(cu1, int(now[0] * S)):
            recorded.append(f)
            assert node.feed(f, int(now[0] * S))[0].event == "accept"
        now[0] += 0.1
    now[0] -= 10.0  # the clock steps back; the CU restarts
    cu2 = PowerPublisher(None, KEY, clock=clock)
    assert cu2.session < cu1.session  # its session number stepped back too
    first = frames_for(cu2, int(now[0] * S), level_w=3e-4)
    assert [node.feed(f, int(now[0] * S))[0].event for f in first] == ["accept"] * 3  # the first plan
    assert node.power_w(int(now[0] * S) + S // 2) == pytest.approx(3e-4, rel=3e-3)
    t = int(now[0] * S)
    assert node.feed(first[0], t)[0].detail["reason"] == "replayed"  # the new session's own frame again
    assert node.feed(recorded[-1], t)[0].detail["reason"] == "replayed"  # the old session's, still held
    # a node tolerating 15 s of skew: the old session's frames pass freshness, and stay replays
    wide = GroundNode(NodeConfig(node_id=1, key=KEY, max_age_s=15.0), clock=clock)
    now[0] += 10.0
    for f in recorded[-30:]:
        wide.feed(f, int(now[0] * S))
    now[0] -= 10.0
    for f in first:
        assert wide.feed(f, int(now[0] * S))[0].event == "accept"
    assert {wide.feed(f, int(now[0] * S))[0].detail["reason"] for f in recorded[-30:]} == {"replayed"}
    assert wide.power_w(int(now[0] * S) + S // 2) == pytest.approx(3e-4, rel=3e-3)


def test_a_signed_level_code_65535_is_clamped_to_max_w():
    t = time.time_ns()
    mav = signed_mav(KEY, 255, 190)
    (lim,) = split_levels(1, 1, 0, t // 1000, 100, [0xFFFF] * 10, 10_000)
    frame = lim.to_tunnel(101).pack(mav)
    for max_w, want in ((None, 20.0), (0.5, 0.5)):
        node = fresh_node() if max_w is None else fresh_node(max_w=max_w)
        (ev,) = node.feed(frame, t)
        assert ev.event == "accept" and ev.detail["clamped_levels"] == 10 and node.stats["clamped"] == 1
        assert node.power_w(t + S // 2) == want  # never 3.4e47 W
        mav = signed_mav(KEY, 255, 190)
        frame = lim.to_tunnel(101).pack(mav)


def test_a_lost_part_and_an_unstarted_plan_are_named_as_such():
    t = time.time_ns()
    node = fresh_node(quiet_s=30.0)
    frames = frames_for(PowerPublisher(None, KEY), t)  # 3 parts: steps 0-47, 48-95, 96-99
    for f in (frames[0], frames[2]):
        node.feed(f, t)
    assert node.state(t + 2 * S).mode == ACTIVE
    assert node.state(t + 6 * S).reason == "missing_part"  # step 60 was in the frame that never came
    assert node.state(t + 11 * S).reason == "expired"
    early = fresh_node(quiet_s=30.0)
    for f in frames_for(PowerPublisher(None, KEY), t + S):
        early.feed(f, t)
    assert early.state(t).reason == "not_started" and early.state(t + S + 1).mode == ACTIVE


@pytest.mark.parametrize("bad,what", [
    (["--id", "-5"], "--id"), (["--id", "155"], "sysid 255"), (["--id", "1", "--safe-min-w", "inf"], "--safe-min-w"),
    (["--id", "1", "--status-every", "0"], "--status-every"), (["--id", "1", "--duration", "-1"], "--duration"),
    (["--id", "1", "--quiet-s", "nan"], "--quiet-s"), (["--id", "1", "--max-age-s", "-2"], "--max-age-s"),
    (["--id", "1", "--max-w", "0"], "--max-w"), (["--id", "1", "--sysid", "255"], "--sysid"),
    (["--id", "1", "--safe-min-w", "25"], "above max_w"), (["--id", "one"], "--id"),
])
def test_bad_node_options_are_one_line_and_exit_2(bad, what, capsys):
    try:
        rc = cli_main(["node", "--listen", "udpin:127.0.0.1:0", "--passphrase", "p", "--duration", "0.1", *bad])
    except SystemExit as e:  # argparse's own refusals exit from inside the parser
        rc = e.code
    assert rc == 2
    cap = capsys.readouterr()
    assert what in cap.err and cap.err.count("\n") == 1 and "listening" not in cap.out


def test_node_key_from_the_environment_and_a_world_readable_key_file_warns(tmp_path, monkeypatch, capsys):
    argv = ["node", "--listen", "udpin:127.0.0.1:0", "--id", "1", "--duration", "0.05"]
    assert cli_main(argv) == 2 and "a signing key is needed" in capsys.readouterr().err
    monkeypatch.setenv("COVERT_PASSPHRASE", "node-test")
    assert cli_main(argv) == 0 and "listening" in capsys.readouterr().out
    monkeypatch.delenv("COVERT_PASSPHRASE")
    key = tmp_path / "cu.key"
    key.write_bytes(KEY)
    key.chmod(0o644)
    assert cli_main(argv + ["--key", str(key)]) == 0
    assert "accessible by others (mode 644)" in capsys.readouterr().err
    key.chmod(0o600)
    assert cli_main(argv + ["--key", str(key)]) == 0 and "WARNING" not in capsys.readouterr().err


def test_a_restart_with_the_same_session_number_is_accepted_and_sessions_held_are_bounded():
    t = time.time_ns()
    node = fresh_node(max_sessions=2)
    first = PowerPublisher(None, KEY, session=7)
    for i in range(10):
        for f in frames_for(first, t + i * S // 10):
            node.feed(f, t + i * S // 10)
    time.sleep(0.01)  # a restart takes a while: its signing timestamps are newer
    again = PowerPublisher(None, KEY, session=7)  # restarted within the same second: seq 0 again
    later = t + 11 * S // 10
    assert [e.event for f in frames_for(again, later) for e in node.feed(f, later)] == ["accept"] * 3
    older = PowerPublisher(None, KEY, session=7)  # seq 0, but issued before the newest plan: an older plan
    assert {e.detail["reason"] for f in frames_for(older, t + 5 * S // 10) for e in node.feed(f, later)} == {"out_of_order"}
    for session in (8, 9, 10):
        for f in frames_for(PowerPublisher(None, KEY, session=session), later):
            node.feed(f, later)
    assert node.stats["sessions"] == 4 and len({s[3] for s in node.verifier.stream_timestamps}) == 2
