"""Fault and bad-input campaign: prints the figures of issue 7.

    python bench/faults.py [--datagrams 100000] [--seed 2026] [--trials 5] [--skip-cu] [--skip-node]

Sections (each prints a table):
1. Decoder fuzz: mutated and random datagrams (link.faults) with a valid marker frame after every
   `--every`-th; exceptions escaped, markers lost.
2. CU receive path fuzz: the same datagrams through `covert.cu.loop.CentralUnit.tick` and an MCAP
   recorder, read back: datagrams recorded on /mavlink/in, markers decoded and recorded as fixes.
3. Ground node: forged (wrong key, future timestamps, mutated genuine frames), replayed and
   out-of-order limits fed to `covert.cu.node.GroundNode`; how many it accepted (must be 0).
4. Fall-back latency of a real `covert node` subprocess after the CU goes quiet (median, max).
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

    cu = CentralUnit.from_config(CUConfig(radar_sigma_m=0.0))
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
    genuine, accepted_genuine, attacks, accepted_attacks = 0, 0, Counter(), 0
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
    # out of order: an authentic, newer-signed frame of an older plan
    old_pub = PowerPublisher(None, key, session=pub.session, clock=lambda: time.time() + 1.0)  # seq 0 again
    old = old_pub.frames_for(PowerPlan(t_ns=t + n_plans * 100_000_000, lambda_=0.5, node=(1,),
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

    cfg = CUConfig(radar_sigma_m=0.0, predictor="cv", nodes_n=5, publish=publish, key="bench" if publish else None)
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
    args = ap.parse_args(argv)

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
        widths = [max(len(c[i]) for c in cells) for i in range(len(head))]
        for j, c in enumerate(cells):
            print("  ".join(x.rjust(w) if i else x.ljust(w) for i, (x, w) in enumerate(zip(c, widths))))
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
