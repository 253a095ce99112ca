"""Fault and bad-input campaign: prints the figures of issue 7.

    python bench/faults.py [--datagrams 100000] [--seed 2026] [--trials 5] [--skip-cu] [--skip-node]
                           [--skip-scenarios] [--skip-hostile] [--only-hostile]
    python bench/faults.py --only-attacks [--quick | --attack-s 12] [--predictor guard]   # ~3 min

Sections (each prints a table):
1. Decoder fuzz: mutated and random datagrams (link.faults) with a valid marker frame after every
   `--every`-th; exceptions escaped, markers lost.
2. CU receive path fuzz: the same datagrams through `covert.cu.loop.CentralUnit.tick` and an MCAP
   recorder, read back: datagrams recorded on /mavlink/in, markers decoded and recorded as fixes.
3. Ground node: forged (wrong key, future timestamps, mutated genuine frames), replayed and
   out-of-order limits fed to `covert.cu.node.GroundNode`; how many it accepted (must be 0).
4. Fall-back latency of a real `covert node` subprocess after the CU goes quiet (median, max).
5. The CU under network faults (loss, duplicates, reordering, restarts, a vanished UAV, spoofing).
6. An unreachable publish destination.
7. Issue 13, the node and the publisher under attack: a `--publish tcpin:` subscriber that
   never reads (the CU's tick times and what each subscriber got), an authentic frame signed an
   hour ahead then a CU restart, a node clock behind the CU's, a restart after the clock stepped
   back 10 s, a signed level code 65 535, and bad `covert node` options; against a real
   `covert node` subprocess over UDP where the node's clock need not move, in process
   (GroundNode) where it must. `--only-hostile` runs just this section.
8. Issue 13's attack table, each row against the live CU (`run_session` over a real UDP source,
   the default predictor, 25 nodes, lambda 0.5, the MCAP log) while 4 honest UAVs fly circles at
   10 Hz from their own process and the attacker sends from another: the tick gap p99 / max
   (wall time between tick starts: receive, decode, track, forecast, allocate, publish and record
   included; /cu/stats latency_ms.gap_ms), the honest frames recorded, the honest tracks' error
   against their true circles, the log's size. `--only-attacks` runs just this section
   (`--attack-s` seconds per row; `--quick`: 6 s).

Longer than ~400 lines on purpose: a campaign read top to bottom, one function per row.
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter

# Run as `python bench/faults.py`, this folder comes first on sys.path, and bench/link.py and
# bench/predict.py would shadow the packages of the same names.
_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from covert.cu.node import GroundNode, NodeConfig
from covert.cu.publish import PowerPublisher
from covert.types import PowerPlan
from link.codec import Decoder
from link.connection import Datagram
from link.faults import MUTATIONS, frame_pool, marker_frame, mutate
from link.geodesy import Origin
from link.signing import key_from_passphrase

T0 = 1_765_000_000_000_000_000
SENDER = ("192.0.2.1", 14550)
MARKER_SYSID = 250


def table(title: str, rows: list[tuple[str, object]]) -> None:
    w = max(len(k) for k, _ in rows)
    print(f"\n{title}\n" + "-" * (w + 30))
    for k, v in rows:
        print(f"{k:<{w}}  {v}")


def bad_stream(n: int, seed: int, every: int):
    """(datagram, is_marker, marker k) items: n bad datagrams with a marker after every `every`."""
    rng = np.random.default_rng(seed)
    pool = frame_pool(rng, 128)
    markers = [marker_frame(k) for k in range(256)]
    k = 0
    for i in range(n):
        yield mutate(rng, pool, MUTATIONS[i % len(MUTATIONS)]), False, -1
        if i % every == every - 1:
            yield markers[k % 256], True, k % 256
            k += 1


def fuzz_decoder(n: int, seed: int, every: int) -> dict:
    dec = Decoder()
    escaped, lost, markers, t = 0, 0, 0, time.perf_counter()
    for j, (data, is_marker, k) in enumerate(tqdm(bad_stream(n, seed, every), total=n + n // every,
                                                   desc="decoder fuzz", leave=False)):
        try:
            reps = dec.feed(data, T0 + j, SENDER)
        except Exception as e:  # the figure is how many escape; the bench must finish to report it
            escaped += 1
            print(f"  escaped: {type(e).__name__}: {e}", file=sys.stderr)
            continue
        if is_marker:
            markers += 1
            lost += not any(r.sysid == MARKER_SYSID and r.time_boot_ms == k for r in reps)
    dt = time.perf_counter() - t
    return {"fuzzed": n, "markers": markers, "lost": lost, "escaped": escaped, "s": dt,
            "rejected": dec.stats["rejected"], "frames": dec.stats["frames"]}


def fuzz_cu(n: int, seed: int, every: int, per_tick: int = 200) -> dict:
    from covert.cu.config import CUConfig
    from covert.cu.loop import CentralUnit
    from covert.cu.sinks import McapSink
    from link.mcap_io import McapRecorder, read_log

    cu = CentralUnit.from_config(CUConfig(radar_sigma_m=0.0, origin=str(Origin())))
    path = os.path.join(tempfile.mkdtemp(prefix="faults-"), "fuzz.mcap")
    escaped, sent_markers, n_dg, ticks = 0, 0, 0, 0
    batch: list[Datagram] = []
    t = time.perf_counter()
    with McapRecorder(path, {"bench": "faults"}) as rec:
        sink = McapSink(rec)
        items = bad_stream(n, seed, every)
        for j, (data, is_marker, _k) in enumerate(tqdm(items, total=n + n // every, desc="CU fuzz", leave=False)):
            batch.append(Datagram(T0 + j * 1000, data, SENDER))
            sent_markers += is_marker
            if len(batch) == per_tick:
                try:
                    sink.write(cu.tick(batch[-1].t_ns, batch))
                except Exception as e:  # counted and shown: the figure is how many escape
                    escaped += 1
                    print(f"  escaped: {type(e).__name__}: {e}", file=sys.stderr)
                n_dg += len(batch)
                ticks += 1
                batch = []
        if batch:
            sink.write(cu.tick(batch[-1].t_ns, batch))
            n_dg += len(batch)
    dt = time.perf_counter() - t
    counts = Counter(m.topic for m in read_log(path, order="file"))
    fixes = counts.get(f"/uav/{MARKER_SYSID}/fix", 0)
    os.remove(path)
    return {"datagrams": n_dg, "recorded_in": counts.get("/mavlink/in", 0), "markers": sent_markers,
            "marker_fixes": fixes, "escaped": escaped, "s": dt}


def node_attack(seed: int, n_plans: int = 200, mutants_per_frame: int = 10) -> dict:
    key, wrong = key_from_passphrase("bench-cu"), key_from_passphrase("bench-attacker")
    rng = np.random.default_rng(seed)
    node = GroundNode(NodeConfig(node_id=1, key=key))
    pub = PowerPublisher(None, key)
    forgers = [PowerPublisher(None, wrong, clock=lambda: time.time() + 3600),
               PowerPublisher(None, wrong), PowerPublisher(None, None)]
    t = time.time_ns()
    genuine, accepted_genuine, accepted_attacks = 0, 0, 0
    attacks: Counter = Counter()
    sent: list[bytes] = []
    for i in range(n_plans):
        t_rx = t + i * 100_000_000
        plan = PowerPlan(t_ns=t_rx, lambda_=0.5, node=(1,), power_w=np.full((1, 100), 1e-4), dt_s=0.1)
        hot = PowerPlan(t_ns=t_rx, lambda_=0.5, node=(1,), power_w=np.full((1, 100), 20.0), dt_s=0.1)
        for f in (fr for n_, fr in pub.frames_for(plan) if n_ == 1):
            genuine += 1
            accepted_genuine += any(e.event == "accept" for e in node.feed(f, t_rx))
            sent.append(f)
        bad = []
        for fg, name in zip(forgers, ("forged_future", "forged_wrong_key", "unsigned")):
            bad += [(name, fr) for _, fr in fg.frames_for(hot)]
        bad += [("replayed", sent[int(rng.integers(len(sent)))]) for _ in range(3)]
        bad += [("mutated", mutate(rng, sent)) for _ in range(mutants_per_frame)]
        for name, f in bad:
            attacks[name] += 1
            accepted_attacks += sum(e.event == "accept" for e in node.feed(f, t_rx))
    # out of order: an authentic, newer-signed frame of an older plan (seq 0 again, issued 0.5 s
    # before the newest plan: one issued later would be a CU restarted with the same session number)
    old_pub = PowerPublisher(None, key, session=pub.session, clock=lambda: time.time() + 1.0)
    old = old_pub.frames_for(PowerPlan(t_ns=t + (n_plans - 5) * 100_000_000, lambda_=0.5, node=(1,),
                                       power_w=np.full((1, 100), 20.0), dt_s=0.1))
    for _, f in old:
        attacks["out_of_order"] += 1
        accepted_attacks += sum(e.event == "accept" for e in node.feed(f, t + n_plans * 100_000_000))
    return {"genuine": genuine, "accepted_genuine": accepted_genuine, "attacks": dict(attacks),
            "accepted_attacks": accepted_attacks, "stats": {k: v for k, v in node.stats.items() if v}}


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def fallback_latency(trials: int, quiet_s: float = 1.0) -> dict:
    key = key_from_passphrase("bench-cu")
    port = free_udp_port()
    d = tempfile.mkdtemp(prefix="faults-node-")
    log = os.path.join(d, "node.jsonl")
    cycle_s = 0.5 + quiet_s + 0.5
    cmd = [sys.executable, "-m", "covert.cu.cli", "node", "--listen", f"udpin:127.0.0.1:{port}", "--id", "1",
           "--passphrase", "bench-cu", "--log", log, "--quiet-s", str(quiet_s),
           "--duration", str(trials * cycle_s + 1.0)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    last_sent = []
    try:
        assert proc.stdout is not None
        proc.stdout.readline()  # "listening on ..."
        pub = PowerPublisher(f"udpout:127.0.0.1:{port}", key)
        for _ in tqdm(range(trials), desc="node fall-back", leave=False):
            t_end = time.monotonic() + 0.5
            while time.monotonic() < t_end:
                pub.publish(PowerPlan(t_ns=time.time_ns(), lambda_=0.5, node=(1,),
                                      power_w=np.full((1, 100), 1e-4), dt_s=0.1))
                t_last = time.time_ns()  # the CU's last frame left now
                time.sleep(0.1)
            last_sent.append(t_last)
            time.sleep(quiet_s + 0.5)
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    events = [json.loads(x) for x in open(log)]
    fbs = [e for e in events if e["event"] == "fallback" and e["reason"] == "cu_quiet"]
    delays = [fb["t_ns"] - s for fb, s in zip(fbs, last_sent)]
    return {"trials": len(fbs), "quiet_s": quiet_s, "median_s": float(np.median(delays)) / 1e9,
            "max_s": float(np.max(delays)) / 1e9,
            "since_last_accept_median_s": float(np.median([fb["since_last_accept_s"] for fb in fbs]))}



# --- 7. issue 13: the node and the publisher under attack ------------------------------------

def _plan(t_ns: int, nodes=(1,), level_w: float = 1e-4, h: int = 100) -> PowerPlan:
    return PowerPlan(t_ns=t_ns, lambda_=0.5, node=tuple(nodes), power_w=np.full((len(nodes), h), level_w), dt_s=0.1)


def _node_proc(port: int, *extra: str, duration_s: float):
    log = os.path.join(tempfile.mkdtemp(prefix="faults-node-"), "node.jsonl")
    cmd = [sys.executable, "-m", "covert.cu.cli", "node", "--listen", f"udpin:127.0.0.1:{port}", "--id", "1",
           "--passphrase", "bench-cu", "--log", log, "--duration", str(duration_s), *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert proc.stdout is not None
    proc.stdout.readline()  # "listening on ..."
    return proc, log


def _node_events(proc, log: str) -> list[dict]:
    try:
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    return [json.loads(x) for x in open(log)]


def stuck_subscriber(duration_s: float = 30.0, n_nodes: int = 25) -> dict:
    """The CU (cv predictor, 25 nodes, real UDP input through run_scenario) publishing to
    `tcpin:` with one subscriber that connects and never reads and one that reads."""
    import threading

    from covert.cu.config import CUConfig
    from covert.cu.loop import CentralUnit
    from covert.types import Nodes
    from link.faults import Scenario, run_scenario

    key = key_from_passphrase("bench-cu")
    port = free_udp_port()
    pub = PowerPublisher(f"tcpin:127.0.0.1:{port}", key)
    stuck = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    stuck.connect(("127.0.0.1", port))
    reader = socket.create_connection(("127.0.0.1", port))
    got = [0]

    def read():
        while chunk := reader.recv(1 << 20):
            got[0] += len(chunk)

    th = threading.Thread(target=read, daemon=True)
    th.start()
    cu = CentralUnit.from_config(CUConfig(radar_sigma_m=0.0, predictor="cv", nodes_n=n_nodes, origin=str(Origin())),
                                 Nodes.uniform(n_nodes, 500.0, 0), publisher=pub)
    took: list[float] = []

    def tick(t_ns, dgs):
        t = time.perf_counter()
        out = cu.tick(t_ns, dgs)
        took.append(time.perf_counter() - t)
        return out

    t0 = time.perf_counter()
    run_scenario(Scenario(name="stuck subscriber", duration_s=duration_s), tick)
    wall = time.perf_counter() - t0
    subs = {s["peer"][1]: s for s in pub.subscribers()}
    stuck_sub, reader_sub = subs[stuck.getsockname()[1]], subs[reader.getsockname()[1]]
    time.sleep(0.5)
    cu.close()
    th.join(5)
    stuck.close()
    reader.close()
    ms = np.array(took) * 1e3
    return {"ticks": len(took), "wall_s": wall, "plans": pub.stats["plans"], "bytes": pub.stats["bytes"],
            "tick_p99_ms": float(np.percentile(ms, 99)), "tick_max_ms": float(ms.max()),
            "stuck_dropped": stuck_sub["dropped"], "reader_dropped": reader_sub["dropped"], "reader_bytes": got[0],
            "queue_dropped": pub.stats["queue_dropped"]}


def stuck_subscriber_cli(source_s: float = 40.0, speedup: float = 2.0) -> dict:
    """The real thing: `covert run --publish tcpin:` (cv, 25 nodes) fed by `covert sim` over UDP,
    with a subscriber that connects and never reads; what the MCAP log holds afterwards."""
    from mcap.reader import make_reader

    src, pub_port = free_udp_port(), free_udp_port()
    d = tempfile.mkdtemp(prefix="faults-stuck-")
    log = os.path.join(d, "cu.mcap")
    cu = subprocess.Popen([sys.executable, "-m", "covert.cu.cli", "run", "--source", f"udpin:127.0.0.1:{src}",
                           "--publish", f"tcpin:127.0.0.1:{pub_port}", "--passphrase", "bench-cu", "--predictor", "cv",
                           "--duration", str(source_s), "--speedup", str(speedup), "--log", log, "--no-plot",
                           "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    stuck = None
    for _ in range(600):
        try:
            stuck = socket.create_connection(("127.0.0.1", pub_port))
            break
        except OSError:
            time.sleep(0.1)
    t0 = time.monotonic()
    subprocess.run([sys.executable, "-m", "covert.cu.cli", "sim", "--out", f"udpout:127.0.0.1:{src}", "--duration",
                    str(source_s + 4), "--speedup", str(speedup), "--uavs", "4"], capture_output=True, timeout=600)
    try:
        out, _ = cu.communicate(timeout=source_s / speedup + 60)
        rc: object = cu.returncode
    except subprocess.TimeoutExpired:  # it blocked: what the log holds says where
        cu.kill()
        out, _ = cu.communicate()
        rc = "killed: still running 60 s after its source ended"
    wall = time.monotonic() - t0
    if stuck is not None:
        stuck.close()
    counts: Counter = Counter()
    out_bytes = 0
    try:
        with open(log, "rb") as f:
            for _, ch, msg in make_reader(f).iter_messages():
                counts[ch.topic] += 1
                if ch.topic == "/mavlink/out":
                    out_bytes += len(msg.data)
        log_state = "read back"
    except Exception as e:  # a CU killed mid-run leaves an unfinished log: say so, keep the table
        log_state = f"unreadable ({type(e).__name__})"
    latency = next((line.split("  ")[-1].strip() for line in out.splitlines() if "tick latency" in line), "?")
    return {"rc": rc, "wall_s": wall, "ticks": counts["/cu/stats"], "frames_out": counts["/mavlink/out"],
            "out_bytes": out_bytes, "latency": latency, "connected": stuck is not None, "log": log_state}


def future_signed_then_restart(n_after: int = 50) -> dict:
    """One authentic plan from a CU whose clock jumped an hour ahead, then the CU restarts."""
    key = key_from_passphrase("bench-cu")
    port = free_udp_port()
    proc, log = _node_proc(port, "--quiet-s", "5", duration_s=1.0 + n_after * 0.02 + 1.0)
    dest = f"udpout:127.0.0.1:{port}"
    session = int(time.time()) - 100
    before = PowerPublisher(dest, key, session=session)
    for _ in range(5):
        before.publish(_plan(time.time_ns()))
        time.sleep(0.02)
    PowerPublisher(dest, key, session=session, clock=lambda: time.time() + 3600).publish(
        _plan(time.time_ns() + 3600 * 10**9, level_w=20.0))
    time.sleep(0.05)
    after = PowerPublisher(dest, key, session=session + 50)
    for _ in range(n_after):
        after.publish(_plan(time.time_ns()))
        time.sleep(0.02)
    events = _node_events(proc, log)
    st = events[-1]["stats"]
    ok = sum(e["event"] == "accept" and e["session"] == session + 50 for e in events)
    return {"after": n_after, "accepted_after": ok, "from_future": st.get("from_future", 0),
            "replayed": st.get("replayed", 0)}


def clock_behind(ahead_s: float, run_s: float = 4.0) -> dict:
    """A node whose clock is `ahead_s` behind the CU's (the CU's clock ahead of the node's)."""
    key = key_from_passphrase("bench-cu")
    port = free_udp_port()
    proc, log = _node_proc(port, "--quiet-s", "0.5", "--status-every", str(run_s - 0.3), duration_s=run_s + 1.0)
    pub = PowerPublisher(f"udpout:127.0.0.1:{port}", key, clock=lambda: time.time() + ahead_s)
    t_end = time.monotonic() + run_s
    while time.monotonic() < t_end:
        pub.publish(_plan(time.time_ns() + int(ahead_s * 1e9)))
        time.sleep(0.1)
    t_stop = time.time_ns()
    events = _node_events(proc, log)
    first = next(e["t_ns"] for e in events if e["event"] == "accept")
    t_start = first + int(ahead_s * 1e9)  # the first plan's step 0 on the node's clock
    modes = [e for e in events if e["event"] in ("active", "fallback")]
    active_ns, state, t_prev = 0, None, t_start
    for e in modes + [{"t_ns": t_stop, "event": "end"}]:
        t = min(max(e["t_ns"], t_start), t_stop)
        if state == "active":
            active_ns += t - t_prev
        t_prev, state = t, e["event"]
    before = [e["reason"] for e in modes if e["event"] == "fallback" and e["t_ns"] < t_start + 10**8]
    status = [e for e in events if e["event"] == "status"]
    return {"ahead_s": ahead_s, "active_pct": 100.0 * active_ns / max(1, t_stop - t_start),
            "reason_before": before[-1] if before else "-",
            "plans_held": status[0].get("plans_held", "-") if status else "-"}


def stepped_back_restart() -> dict:
    """CU and node share a clock that steps back 10 s; the CU restarts (in process: GroundNode)."""
    key = key_from_passphrase("bench-cu")
    now = [time.time()]

    def clock():
        return now[0]

    node = GroundNode(NodeConfig(node_id=1, key=key), clock=clock)
    cu1 = PowerPublisher(None, key, clock=clock)
    recorded = []
    for _ in range(50):
        for _n, f in cu1.frames_for(_plan(int(now[0] * 1e9))):
            recorded.append(f)
            node.feed(f, int(now[0] * 1e9))
        now[0] += 0.1
    now[0] -= 10.0
    cu2 = PowerPublisher(None, key, clock=clock)
    first_ok: list[bool] = []
    plans_to_active = None
    mine = []
    for i in range(20):
        t = int(now[0] * 1e9)
        frames = [f for _n, f in cu2.frames_for(_plan(t, level_w=3e-4))]
        mine += frames
        acc = [any(e.event == "accept" for e in node.feed(f, t)) for f in frames]
        first_ok = first_ok or acc
        st = node.state(t + 50_000_000)
        if plans_to_active is None and st.mode == "active" and st.session == cu2.session:
            plans_to_active = i + 1
        now[0] += 0.1
    t = int(now[0] * 1e9)
    replays = recorded[-30:] + mine[:30]
    rej = Counter(e.detail["reason"] for f in replays for e in node.feed(f, t) if e.event == "reject")
    return {"session_step": cu2.session - cu1.session, "first_plan": f"{sum(first_ok)}/{len(first_ok)}",
            "plans_to_active": plans_to_active, "replays": len(replays), "replays_rejected": sum(rej.values()),
            "reasons": dict(rej)}


def level_65535() -> dict:
    from link.power_msg import decode_power_w, split_levels
    from link.signing import signed_mav

    port = free_udp_port()
    proc, log = _node_proc(port, "--quiet-s", "5", duration_s=1.5)
    mav = signed_mav(key_from_passphrase("bench-cu"), 255, 190)
    (lim,) = split_levels(1, int(time.time()), 0, time.time_ns() // 1000, 100, [0xFFFF] * 48, 10_000)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(lim.to_tunnel(101).pack(mav), ("127.0.0.1", port))
    events = _node_events(proc, log)
    act = [e for e in events if e["event"] == "active"]
    return {"decoded_w": float(decode_power_w(0xFFFF)), "applied_w": act[0]["power_w"] if act else None,
            "clamped": events[-1]["stats"].get("clamped", 0)}


BAD_NODE_OPTIONS = [["--id", "-5"], ["--safe-min-w", "inf"], ["--status-every", "0"], ["--duration", "-1"],
                    ["--quiet-s", "nan"], ["--max-age-s", "-2"], ["--max-w", "0"], ["--sysid", "255"],
                    ["--id", "155"], ["--safe-min-w", "25"], ["--id", "one"]]


def bad_node_options() -> list[tuple[str, int, str]]:
    rows = []
    for bad in BAD_NODE_OPTIONS:
        argv = ["--id", "1", *bad] if bad[0] != "--id" else bad
        cmd = [sys.executable, "-m", "covert.cu.cli", "node", "--listen", "udpin:127.0.0.1:0",
               "--passphrase", "p", "--duration", "0.2", *argv]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
        err = r.stderr.strip().splitlines()
        rows.append((" ".join(bad), r.returncode, err[0] if len(err) == 1 else f"{len(err)} lines"))
    return rows


# ---------------------------------------------------------------------------------- 8. attacks

ATTACKS = [  # (row, attacker kind, datagrams/s; 0 = as fast as it goes)
    ("no attack", None, 0),
    ("sysid collision: 2nd sender claims sysid 1, 3 km away, 50 Hz", "collide", 50),
    ("spoofed sysid 2 from a 2nd sender, 10 Hz", "spoof", 10),
    ("ghost sysid 9, 0.5 Hz", "ghost", 0.5),
    ("64 KB datagrams packed with 1 600 valid frames, 200/s", "packed", 200),
    ("64 KB random datagrams, full rate", "random64k", 0),
    ("64 B junk, 10 k/s", "junk", 10_000),
    ("64 B junk, 30 k/s", "junk", 30_000),
    ("64 B junk, 60 k/s", "junk", 60_000),
    ("64 B junk, maximum rate", "junk", 0),
    ("`--publish tcpin:`, a subscriber that never reads", "stuck", 0),
    ("--vehicle-key, signed UAVs; an unsigned 2nd sender claims sysid 1, 50 Hz", "collide+signed", 50),
]
HONEST_UAVS = 4
VEHICLE_PASSPHRASE = "bench-vehicles"


def _honest_truth(i: int, t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """UAV i (1..4): a circle about (250, 250) m of radius 60 + 30 i at 15 m/s, 50 m up."""
    r = 60.0 + 30.0 * i
    w, ph = 15.0 / r, i * np.pi / 2
    a = w * t_s + ph
    return (np.array([250 + r * np.cos(a), 250 + r * np.sin(a), 50.0]),
            np.array([-r * w * np.sin(a), r * w * np.cos(a), 0.0]))


def _honest(addr, seconds: float, t0, port, sent, signed: bool = False) -> None:
    """Its own process: 4 UAVs at 10 Hz (GLOBAL_POSITION_INT, HEARTBEAT at 1 Hz) from one socket;
    `signed`: every frame MAVLink2-signed with the bench's vehicle key."""
    from link.codec import encode_global_position_int, encode_heartbeat
    from link.signing import FrameSigner
    signer = FrameSigner(key_from_passphrase(VEHICLE_PASSPHRASE)) if signed else None

    def sign(f: bytes) -> bytes:
        return signer.sign(f) if signer is not None else f

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port.value = s.getsockname()[1]
    t0.value = time.time()
    k = 0
    while k / 10.0 < seconds:
        wait = t0.value + k / 10.0 - time.time()
        if wait > 0:
            time.sleep(wait)
        t = time.time() - t0.value
        for i in range(1, HONEST_UAVS + 1):
            p, v = _honest_truth(i, t)
            s.sendto(sign(encode_global_position_int(i, int(t * 1000), p, v, Origin(), seq=k & 0xFF)), addr)
            if k % 10 == 0:
                s.sendto(sign(encode_heartbeat(i, seq=k & 0xFF)), addr)
            sent.value += 1 + (k % 10 == 0)
        k += 1
    s.close()


def _attacker(kind: str, rate: float, addr, seconds: float, out) -> None:
    """Its own process (no GIL shared with the CU): `rate` datagrams/s (0: as fast as it goes)."""
    from link.codec import encode_global_position_int
    rng = np.random.default_rng(7)
    if kind.startswith("collide"):
        data = [encode_global_position_int(1, 0, [3000.0, 0.0, 50.0], [0.0, 0, 0], Origin())]
    elif kind == "spoof":
        data = [encode_global_position_int(2, 0, [900.0, 900.0, 50.0], [0.0, 0, 0], Origin())]
    elif kind == "ghost":
        data = [encode_global_position_int(9, 0, [400.0, 100.0, 50.0], [0.0, 0, 0], Origin())]
    elif kind == "packed":
        data = [b"".join(encode_global_position_int(77, j, [100.0 + j % 50, 100.0, 50.0], [0.0, 0, 0], Origin(),
                                                    seq=j & 0xFF) for j in range(1600))]
    else:
        data = [rng.integers(0, 256, 65000 if kind == "random64k" else 64).astype(np.uint8).tobytes()]
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    n, t0 = 0, time.monotonic()
    while (el := time.monotonic() - t0) < seconds:
        if rate and n >= rate * el:
            time.sleep(min(0.002, 1.0 / rate))
            continue
        try:
            s.sendto(data[0], addr)
            n += 1
        except OSError:
            time.sleep(0.0005)
    out.value = n
    s.close()


def attack_row(name: str, kind: str | None, rate: float, seconds: float, predictor: str, folder: str) -> dict:
    import multiprocessing as mp

    from covert.cu.config import CUConfig
    from covert.cu.session import run_session
    from covert.cu.sources import UdpMavlinkSource
    from link.mcap_io import read_log

    ctx = mp.get_context("fork")
    t0, port, sent, att_n = ctx.Value("d", 0.0), ctx.Value("i", 0), ctx.Value("i", 0), ctx.Value("d", 0.0)
    publish, stuck = None, None
    if kind == "stuck":
        publish = f"tcpin:127.0.0.1:{free_udp_port()}"
    signed = kind is not None and kind.endswith("+signed")
    cfg = CUConfig(predictor=predictor, nodes_n=25, allocator="fixed", lambda_=0.5, origin=str(Origin()), publish=publish,
                   passphrase="bench-cu" if publish else None, vehicle_passphrase=VEHICLE_PASSPHRASE if signed else None)
    log = os.path.join(folder, f"attack-{len(os.listdir(folder))}.mcap")
    procs = []

    def source():
        nonlocal stuck
        src = UdpMavlinkSource("udpin:127.0.0.1:0", 10.0, 1.0, duration_s=seconds, wait_first_s=20.0)
        procs.append(ctx.Process(target=_honest, args=(src.address, seconds + 2.0, t0, port, sent, signed)))
        if kind not in (None, "stuck"):
            procs.append(ctx.Process(target=_attacker, args=(kind, rate, src.address, seconds + 1.0, att_n)))
        procs[0].start()
        time.sleep(1.0)  # the honest UAVs are established before the attack begins
        for p in procs[1:]:
            p.start()
        if publish:
            stuck = socket.create_connection(("127.0.0.1", int(publish.rsplit(":", 1)[1])))
        return src

    lines: list[str] = []
    try:
        s = run_session(cfg, source, log, plot=False, quiet=True, out=lines.append, warn=lambda _line: None)
    finally:
        for p in procs:
            p.join(seconds + 10)
            if p.is_alive():
                p.kill()
        if stuck is not None:
            stuck.close()
    honest = ("127.0.0.1", port.value)
    t_last = max(m.data["t_ns"] for m in read_log(log, topics=["/cu/stats"])) / 1e9
    steps = int((t_last - 0.05 - t0.value) * 10.0) + 1  # the honest steps sent 50 ms or more before the last tick
    due = sum(2 * HONEST_UAVS if k % 10 == 0 else HONEST_UAVS for k in range(max(0, steps)))
    kept = sum(1 for m in read_log(log, topics=["/mavlink/in"])
               if tuple(m.sender or ()) == honest and m.t_ns / 1e9 <= t0.value + (steps - 1) / 10.0 + 0.05)
    errs = []
    for m in read_log(log, topics=["/tracks"]):
        t = m.data["t_ns"] / 1e9 - t0.value
        for tr in m.data["tracks"]:
            if 1 <= tr["uav"] <= HONEST_UAVS and t > 2.0:
                p, _ = _honest_truth(tr["uav"], t)
                errs.append(float(np.linalg.norm(np.array(tr["p_enu_m"]) - p)))
    st = s.get("source_stats", {})
    return {"row": name, "gap_p99_ms": s.get("tick_gap_p99_ms"), "gap_max_ms": s.get("tick_gap_max_ms"),
            "ticks": s.get("ticks"), "honest_kept": f"{kept}/{due}",
            "kernel_dropped": st.get("rx_kernel_dropped", 0), "junk_dropped": st.get("rx_junk_dropped", 0),
            "err_p95_m": float(np.percentile(errs, 95)) if errs else float("nan"),
            "uavs": s.get("uav_ids"), "log_MB": os.path.getsize(log) / 1e6, "attack_sent": int(att_n.value),
            "dropped_at_input": st.get("input_oversize", 0) + st.get("input_rate_limited", 0),
            "collisions": s.get("sysid_collisions"), "frames_out": s.get("frames_out"),
            "unauthentic": (s.get("vehicle_signing") or {}).get("unsigned")}


def attacks(args) -> None:
    secs = 6.0 if args.quick else args.attack_s
    with tempfile.TemporaryDirectory(prefix="faults-attacks-") as d:
        rows = [attack_row(n, k, r, secs, args.predictor, d)
                for n, k, r in tqdm(ATTACKS, desc="attack rows", leave=False)]
    print(f"\n8. issue 13's attacks against the live CU ({args.predictor}, 25 nodes, lambda 0.5, MCAP log; "
          f"{HONEST_UAVS} honest UAVs at 10 Hz from their own process; {secs:g} s per row, the attack from "
          "1 s in; goal: tick gap p99 < 150 ms)")
    head = ("attack", "gap p99 ms", "gap max ms", "honest kept", "honest err p95 m", "UAVs tracked",
            "attack datagrams", "limited", "junk dropped", "kernel dropped", "collisions", "log MB")
    cells = [list(head)] + [[r["row"], f"{r['gap_p99_ms']:.0f}", f"{r['gap_max_ms']:.0f}", r["honest_kept"],
                             f"{r['err_p95_m']:.1f}", str(r["uavs"]), str(r["attack_sent"]), str(r["dropped_at_input"]),
                             str(r["junk_dropped"]), str(r["kernel_dropped"]),
                             str(r["collisions"]) + (f" ({r['unauthentic']} unsigned)" if r["unauthentic"] else ""),
                             f"{r['log_MB']:.2f}"] for r in rows]
    widths = [max(len(c[i]) for c in cells) for i in range(len(head))]
    for j, line in enumerate(cells):
        print("  ".join(x.rjust(w) if i else x.ljust(w) for i, (x, w) in enumerate(zip(line, widths))))
        if j == 0:
            print("-" * (sum(widths) + 2 * len(widths)))
    print("(honest kept: the honest sender's datagrams on /mavlink/in of those it sent up to the last tick; err: "
          "the honest tracks' distance from their true circles after 2 s; limited: oversize or over a sender's "
          "rate; junk dropped: beyond the junk budget; kernel dropped: the shared socket's overflow)")


def hostile(args) -> None:
    h = stuck_subscriber(args.stuck_s)
    table(f"7a. `--publish tcpin:` with a subscriber that never reads (CU: cv, 25 nodes, {args.stuck_s:g} s "
          "of UDP input through run_scenario)", [
        ("ticks / plans", f"{h['ticks']} / {h['plans']}"),
        ("tick time p99 / max", f"{h['tick_p99_ms']:.1f} ms / {h['tick_max_ms']:.1f} ms"),
        ("stuck subscriber: frames dropped (oldest first)", h["stuck_dropped"]),
        ("reading subscriber: frames dropped / bytes got of sent", f"{h['reader_dropped']} / {h['reader_bytes']} of {h['bytes']}"),
        ("publisher stats queue_dropped", h["queue_dropped"]),
    ])
    c = stuck_subscriber_cli(args.cli_stuck_s, 3.0)
    table(f"7a'. the same through the CLI: `covert run --publish tcpin:` (cv, 25 nodes) fed by `covert sim`, "
          f"{args.cli_stuck_s:g} s of source at 3x, one subscriber that never reads", [
        ("exit status / wall time", f"{c['rc']} / {c['wall_s']:.1f} s (subscriber connected: {c['connected']})"),
        ("MCAP log", c["log"]),
        ("ticks recorded (/cu/stats)", c["ticks"]),
        ("plan frames recorded (/mavlink/out)", f"{c['frames_out']} ({c['out_bytes'] / 1e6:.1f} MB)"),
        ("tick latency p50 / p99 (summary)", c["latency"]),
    ])
    f = future_signed_then_restart()
    table("7b. an authentic plan signed 1 h ahead (CU clock jumped), then the CU restarts (`covert node`, UDP)", [
        ("the future plan's frames rejected from_future", f["from_future"]),
        ("genuine frames after the restart / accepted", f"{f['after'] * 3} / {f['accepted_after']}"),
        ("rejected as replayed", f["replayed"]),
    ])
    rows = [clock_behind(a) for a in (0.45, 1.0, 1.9)]
    table("7c. node clock behind the CU's (`covert node --max-age-s 2`, 10 Hz plans, 4 s)", [
        (f"{r['ahead_s']:.2f} s behind", f"active {r['active_pct']:.1f}% of the time after the first plan starts; "
         f"before it: {r['reason_before']}; plans held {r['plans_held']}") for r in rows])
    b = stepped_back_restart()
    table("7d. CU restart after a clock step back of 10 s (CU and node on one stepped clock; GroundNode)", [
        ("session number step", b["session_step"]),
        ("first plan's frames accepted", b["first_plan"]),
        ("plans until the new session's plan is in use", b["plans_to_active"]),
        ("replays of both sessions' frames / rejected", f"{b['replays']} / {b['replays_rejected']} {b['reasons']}"),
    ])
    lv = level_65535()
    table("7e. a signed level code 65 535 (`covert node`, default --max-w = P_max)", [
        ("decoded limit", f"{lv['decoded_w']:.3g} W"), ("applied", f"{lv['applied_w']} W"),
        ("frames clamped", lv["clamped"])])
    table("7f. bad `covert node` options (subprocess): exit status, stderr", [
        (opt, f"exit {rc}: {line}") for opt, rc, line in bad_node_options()])

SCENARIOS = [
    dict(name="30% loss", loss=0.3, seed=1),
    dict(name="30% duplicates", duplicate=0.3, seed=2),
    dict(name="30% reordered", reorder=0.3, seed=3),
    dict(name="sender restart at 5 s", restart_at_s=5.0),
    dict(name="UAV 2 gone 4-9 s", vanish=(2, 4.0, 9.0)),
    dict(name="spoofed sysid 2", spoof_sysid=2),
    dict(name="all of the above but spoof", loss=0.3, duplicate=0.2, reorder=0.2, restart_at_s=4.0,
         vanish=(3, 5.0, 9.0), seed=5),
]


def cu_scenarios(duration_s: float, publish: str | None = None, scenarios=None) -> list[dict]:
    from covert.cu.config import CUConfig
    from covert.cu.loop import CentralUnit
    from covert.types import Nodes
    from link.faults import Scenario, run_scenario

    cfg = CUConfig(radar_sigma_m=0.0, predictor="cv", nodes_n=5, publish=publish, passphrase="bench" if publish else None,
                   origin=str(Origin()))  # the scenarios' site (link.faults encodes about it)
    rows = []
    for d in tqdm(SCENARIOS if scenarios is None else scenarios, desc="CU fault scenarios", leave=False):
        sc = Scenario(duration_s=duration_s, **d)
        cu = CentralUnit.from_config(cfg, Nodes.uniform(5, 500.0, 0))
        run = run_scenario(sc, cu.tick)
        cu.close()
        last = run.ticks[-1]
        err = {tr.uav: float(np.linalg.norm(tr.p_enu_m - run.truth_p_m[-1][tr.uav - 1])) for tr in last.tracks.tracks}
        honest = {u: e for u, e in err.items() if u != sc.spoof_sysid}
        st = cu.decoder.stats
        rows.append({"name": sc.name, "ticks": len(run.ticks), "sent": run.sent["positions"] + run.sent["heartbeats"],
                     "dropped": run.relay["dropped"], "dup": run.relay["duplicated"], "reord": run.relay["reordered"],
                     "spoofed": run.sent["spoofed"], "received": sum(len(t.datagrams) for t in run.ticks),
                     "decoded": st["frames"], "restarts": st["restarts"], "ooo": st["out_of_order"],
                     "collisions": st["sysid_collisions"], "deleted": cu.tracker.stats["deleted"],
                     "tracks": sorted(err), "err_m": max(honest.values()) if honest else float("nan"),
                     "plans": cu.counters["plans"], "publish_errors": cu.counters["publish_errors"]})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--datagrams", type=int, default=100_000)
    ap.add_argument("--every", type=int, default=10, help="a valid marker after every N bad datagrams")
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--skip-cu", action="store_true")
    ap.add_argument("--skip-node", action="store_true")
    ap.add_argument("--skip-scenarios", action="store_true")
    ap.add_argument("--scenario-s", type=float, default=15.0, help="simulated seconds per CU fault scenario")
    ap.add_argument("--skip-hostile", action="store_true", help="leave out section 7 (issue 13)")
    ap.add_argument("--only-hostile", action="store_true", help="run only section 7 (issue 13)")
    ap.add_argument("--skip-attacks", action="store_true", help="leave out section 8 (issue 13's attack table)")
    ap.add_argument("--only-attacks", action="store_true", help="run only section 8 (issue 13's attack table)")
    ap.add_argument("--attack-s", type=float, default=12.0, help="seconds of live CU per attack row")
    ap.add_argument("--quick", action="store_true", help="section 8 with 6 s per row")
    ap.add_argument("--predictor", default="guard", help="the CU's predictor in section 8 (default: the CU's default)")
    ap.add_argument("--stuck-s", type=float, default=30.0, help="seconds of CU input with a stuck subscriber")
    ap.add_argument("--cli-stuck-s", type=float, default=80.0,
                    help="source seconds of `covert run` with a stuck subscriber (80: ~8 MB of plans, twice "
                         "what a blocking send wedged at on the machine measured)")
    args = ap.parse_args(argv)
    if args.only_attacks:
        attacks(args)
        return 0
    if args.only_hostile:
        hostile(args)
        return 0

    r = fuzz_decoder(args.datagrams, args.seed, args.every)
    table("1. link.codec.Decoder fuzz", [
        ("bad datagrams fuzzed (mutated + random)", r["fuzzed"]),
        ("mutation kinds", len(MUTATIONS)),
        ("valid marker frames interleaved", r["markers"]),
        ("valid frames lost", r["lost"]),
        ("exceptions escaped", r["escaped"]),
        ("rejected regions counted", r["rejected"]),
        ("throughput", f"{(r['fuzzed'] + r['markers']) / r['s']:.0f} datagrams/s"),
    ])
    if not args.skip_cu:
        c = fuzz_cu(args.datagrams, args.seed, args.every)
        table("2. CU receive path fuzz (CentralUnit.tick + MCAP, read back)", [
            ("datagrams through the CU", c["datagrams"]),
            ("datagrams recorded on /mavlink/in", c["recorded_in"]),
            ("valid marker frames interleaved", c["markers"]),
            ("markers decoded and recorded as fixes", c["marker_fixes"]),
            ("valid frames lost", c["markers"] - c["marker_fixes"]),
            ("exceptions escaped", c["escaped"]),
            ("throughput", f"{c['datagrams'] / c['s']:.0f} datagrams/s"),
        ])
    if not args.skip_node:
        a = node_attack(args.seed)
        table("3. ground node: forged and replayed limits", [
            ("genuine frames / accepted", f"{a['genuine']} / {a['accepted_genuine']}"),
            ("attack frames", sum(a["attacks"].values())),
            ("  by kind", ", ".join(f"{k} {v}" for k, v in a["attacks"].items())),
            ("forged or replayed limits accepted", a["accepted_attacks"]),
            ("node counters", json.dumps(a["stats"])),
        ])
        f = fallback_latency(args.trials)
        table("4. `covert node` fall-back after the CU goes quiet (subprocess, UDP)", [
            ("trials", f["trials"]),
            ("--quiet-s", f["quiet_s"]),
            ("last CU frame -> fallback event, median", f"{f['median_s']:.3f} s"),
            ("last CU frame -> fallback event, max", f"{f['max_s']:.3f} s"),
            ("last accepted frame -> fallback (node clock), median", f"{f['since_last_accept_median_s']:.3f} s"),
        ])
    if not args.skip_scenarios:
        rows = cu_scenarios(args.scenario_s)
        print("\n5. CU under faults (real UDP through a fault-injecting relay; 3 UAVs, 10 Hz, "
              f"{args.scenario_s:g} s each; radar pass-through, cv predictor, 5 nodes)")
        head = ("scenario", "ticks", "sent", "drop", "dup", "reord", "spoof", "rx", "decoded", "restarts",
                "out-of-order", "collisions", "tracks deleted", "tracks at end", "max err m", "plans")
        keys = ("name", "ticks", "sent", "dropped", "dup", "reord", "spoofed", "received", "decoded", "restarts",
                "ooo", "collisions", "deleted", "tracks", "err_m", "plans")
        cells = [[str(h) for h in head]] + [[f"{r[k]:.2f}" if k == "err_m" else str(r[k]) for k in keys] for r in rows]
        widths = [max(len(cell[i]) for cell in cells) for i in range(len(head))]
        for j, line in enumerate(cells):
            print("  ".join(x.rjust(w) if i else x.ljust(w) for i, (x, w) in enumerate(zip(line, widths))))
            if j == 0:
                print("-" * (sum(widths) + 2 * len(widths)))
        print("(max err: the largest distance from a true position of any UAV not spoofed, at the last tick)")
        port = free_udp_port()
        (u,) = cu_scenarios(4.0, publish=f"udpout:127.0.0.1:{port}", scenarios=SCENARIOS[:1])
        table("6. unreachable publish destination (nothing listens on the port)", [
            ("CU ticks run", u["ticks"]),
            ("plans made", u["plans"]),
            ("failed sends counted (CU carries on, one loud warning per 10 s)", u["publish_errors"]),
        ])
    if not args.skip_hostile:
        hostile(args)
    if not args.skip_attacks:
        attacks(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
