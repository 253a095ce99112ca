"""Central-unit benchmark: tick latency p50/p99 and replay speed. Prints a table (medians of repeats).

    python bench/cu.py                 # L=4,N=25 and L=64,N=1000 with the GKAE; replay speed for L=4
    python bench/cu.py --ticks 200 --replay-s 60

Tick latency is the CU pipeline of one tick at 10 Hz (decode, radar, tracker, GKAE forecast over
10 s, allocation, publish; `/cu/stats` total_ms), and separately the same plus recording the tick
to MCAP and the live summary ("tick+log"). Inputs are real MAVLink2 frames encoded from the
simulated swarm (no sockets: the UDP path is measured by bench/link.py). The GKAE is the shipped
checkpoint where predict/checkpoints has one for that L; otherwise the same architecture at the
default width, untrained (latency does not depend on the weights), and the table says so.
Replay speed is `covert replay` of a recorded 10 Hz L=4 run: seconds of log per wall second, with
the default --batch 10 (forecasts batched, tracking and forecasting in a forked second process)
and with --batch 1 (one process, tick by tick, as live). On a shared machine the wall-clock speed
follows the load, so the table also gives the CPU seconds the replay used (this process and the
forked one: getrusage) and the speed per CPU second ("x/cpu"): what one free core gives, whatever
the load (with two free cores the pipelined replay can go up to about twice that).
"""
from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from covert.cu.config import CUConfig
from covert.cu.loop import CentralUnit
from covert.cu.sinks import McapSink, SummarySink, nodes_record
from covert.cu.summary import SummaryAccumulator
from covert.types import Nodes
from link.codec import encode_global_position_int_batch, encode_heartbeat
from link.connection import Datagram
from link.geodesy import Origin
from link.mcap_io import McapRecorder
from link.swarm import Swarm, SwarmConfig
from predict import registry

T0 = 1_700_000_000_000_000_000
DT_NS = 100_000_000


class FixedPredictor:
    """A selector that always serves one predictor (the bench pins the GKAE for its L)."""

    def __init__(self, pred, label):
        self.pred, self.label, self.fallback, self.registry = pred, label, "ct", registry

    def get(self, n_uavs):
        return self.pred, self.label


def gkae_for(L: int, dims: int = 3):
    """(predictor, label): the shipped GKAE for L, else the same architecture untrained."""
    if "gkae" in registry.available(L, dims):
        return registry.get_predictor("gkae", n_uavs=L, dims=dims), "gkae (shipped checkpoint)"
    from predict.features import Normaliser, node_features
    from predict.gkae import GkaeConfig
    from predict.learned import LearnedPredictor, build_model
    z = np.zeros((1, 8, L, 3))
    F = node_features(z, z, dims, 8, True).shape[-1]
    model = build_model("gkae", GkaeConfig(n_uavs=L, in_features=F, out_dims=dims).to_dict())
    norm = Normaliser(np.zeros(F, np.float32), np.ones(F, np.float32), np.ones(101, np.float32))
    return LearnedPredictor("gkae", model, norm, dims, L, 100, 0.1), "gkae (untrained, default width)"


def scene(L: int, n_ticks: int, seed: int = 1):
    """Datagram lists per tick: one GLOBAL_POSITION_INT per UAV per tick, HEARTBEAT each second."""
    sw = Swarm(SwarmConfig(n_uavs=L, dims=3), seed=seed)
    origin, sysids = Origin(), list(range(1, L + 1))
    out = []
    for k in range(n_ticks):
        t = T0 + k * DT_NS
        frames = encode_global_position_int_batch(sysids, k * 100, sw.p_m, sw.v_m_s, origin, [k & 0xFF] * L)
        if k % 10 == 0:
            frames += [encode_heartbeat(s) for s in sysids]
        out.append((t, [Datagram(t - 1_000_000, f, ("127.0.0.1", 6000 + i % L)) for i, f in enumerate(frames)]))
        sw.step()
    return out


def bench_ticks(L: int, N: int, n_ticks: int, warmup: int = 30, record: bool = False, allocator: str = "fixed"):
    cfg = CUConfig(predictor="gkae", origin=str(Origin()), allocator=allocator)  # the site the scene is encoded about
    nodes = Nodes.uniform(N, 500.0, seed=2)
    cu = CentralUnit.from_config(cfg, nodes)
    pred, label = gkae_for(L)
    cu.predictors = FixedPredictor(pred, label)
    ticks = scene(L, warmup + n_ticks)
    lat, lat_all = [], []
    with tempfile.TemporaryDirectory() as d:
        rec = McapRecorder(Path(d) / "b.mcap", metadata={"cu": cfg.to_dict()}) if record else None
        acc = SummaryAccumulator(cfg.to_dict())
        sinks = [McapSink(rec), SummarySink(acc)] if record else []
        if record:
            for s in sinks:
                s.put(nodes_record(nodes, T0 - 1))
        try:
            for k, (t, dgs) in enumerate(ticks):
                a = time.perf_counter()
                tick = cu.tick(t, dgs)
                for s in sinks:
                    s.write(tick)
                b = time.perf_counter()
                if k >= warmup:
                    lat.append(tick.stats["latency_ms"]["total_ms"])
                    lat_all.append((b - a) * 1e3)
                    assert tick.stats["tracks"] == L and tick.plan is not None
        finally:
            if rec is not None:
                rec.close()
    return np.array(lat), np.array(lat_all), label


def gkae_checkpoint_l4(folder) -> tuple[tuple, str]:
    """(checkpoints for CUConfig, label): none if a GKAE for L=4 is shipped; else a quick `covert
    train` of the default GKAE (same architecture and size, few epochs) so replay runs the GKAE."""
    if "gkae" in registry.available(4, 3):
        return (), "gkae (shipped checkpoint)"
    from covert.cu.cli import main as cli
    path = Path(folder) / "gkae_L4_3d.pt"
    cli(["train", "--method", "gkae", "--uavs", "4", "--dims", "3", "--minutes", "1", "--epochs", "2",
         "--train-runs", "16", "--val-runs", "4", "--windows-per-run", "2", "--out", str(path)])
    return (str(path),), "gkae (default width, briefly trained here)"


def bench_replay(duration_s: float, repeats: int, predictor: str = "gkae", batches=(10, 1), allocator: str = "fixed"):
    """Record a 10 Hz L=4 run (the live code path) with `predictor`, then time `replay` of it for
    each --batch in `batches`. Returns {batch: (median speed of the whole replay() call, median
    speed of its tick loop alone, median CPU seconds of the call, parent and child)} (speeds in
    seconds of log per wall second) and the label."""
    from covert.cu.commands.replay import replay
    from covert.cu.session import run_session

    class _Src:
        sim_sent = None

        def __init__(self, ticks):
            self._t = ticks

        def ticks(self):
            from covert.cu.sources import SourceTick
            for t, dgs in self._t:
                yield SourceTick(t, tuple(dgs))

        def close(self):
            pass

    out = {}
    with tempfile.TemporaryDirectory() as d:
        log = Path(d) / "live.mcap"
        ckpts, label = gkae_checkpoint_l4(d) if predictor == "gkae" else ((), predictor)
        cfg = CUConfig(predictor=predictor, checkpoints=ckpts, origin=str(Origin()), allocator=allocator)
        run_session(cfg, _Src(scene(4, int(duration_s * 10))), log, plot=False, quiet=True, out=lambda *a: None)
        runs = {b: [] for b in batches}
        for r in range(repeats):
            for b in batches:  # interleaved, so that a noisy spell hits every variant alike
                t0, c0 = time.perf_counter(), _cpu_s()
                s = replay(log, Path(d) / f"replay{r}_{b}.mcap", plot=False, quiet=True, printer=lambda *a: None,
                           batch=b)
                whole = time.perf_counter() - t0
                runs[b].append((s["duration_s"] / whole, s["duration_s"] / s["wall_s"], _cpu_s() - c0,
                                s["duration_s"]))
        label = f"{label}, ticks served {s['predictor_ticks']}"
        for b, v in runs.items():
            a_ = np.array(v)
            out[b] = (float(np.median(a_[:, 0])), float(np.median(a_[:, 1])), float(np.median(a_[:, 2])),
                      float(np.median(a_[:, 3])))
    return out, label


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process and its waited-for children so far."""
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=300, help="measured ticks per case (default 300)")
    ap.add_argument("--replay-s", type=float, default=60.0, help="seconds of L=4 log to replay (default 60)")
    ap.add_argument("--repeats", type=int, default=5, help="replay repeats, median reported (default 5)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--replay-only", action="store_true", help="only the replay speed")
    ap.add_argument("--allocator", default="fixed", choices=("fixed", "adaptive", "adaptive-online"),
                    help="the tick-latency runs' allocator (default fixed, as the README's rows were measured; "
                         "the CU's default is adaptive-online; its allocation alone: bench/allocation_scale.py)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if not args.replay_only:
        rows = []
        for L, N, goal in ((4, 25, 20.0), (64, 1000, 100.0)):
            lat, lat_all, label = bench_ticks(L, N, args.ticks, allocator=args.allocator)
            _, lat_rec, _ = bench_ticks(L, N, args.ticks, record=True, allocator=args.allocator)
            rows.append((f"L={L:<3} N={N:<5}", label, np.percentile(lat, 50), np.percentile(lat, 99),
                         np.percentile(lat_rec, 50), np.percentile(lat_rec, 99), goal))
        print(f"CU tick latency at 10 Hz, {args.ticks} ticks after 30 warm-up, torch threads {args.threads}, "
              f"allocator {args.allocator}")
        print(f"{'case':<14} {'predictor':<34} {'p50 ms':>8} {'p99 ms':>8} {'+log p50':>9} {'+log p99':>9} {'goal p99':>9}")
        for name, label, p50, p99, r50, r99, goal in rows:
            print(f"{name:<14} {label:<34} {p50:8.2f} {p99:8.2f} {r50:9.2f} {r99:9.2f} {goal:9.0f}  "
                  f"{'ok' if p99 < goal else 'MISSED'}")
    print(f"\nreplay of a {args.replay_s:g} s L=4 N=25 log at 10 Hz (`covert replay`: the pipeline, MCAP log and "
          f"summary), x real time, median of {args.repeats}; 'whole' includes reading the log and building the CU")
    load = " ".join(Path("/proc/loadavg").read_text().split()[:3]) if Path("/proc/loadavg").exists() else "?"
    print(f"(load average at the start: {load})")
    print(f"{'predictor':<52} {'--batch':>14} {'whole':>7} {'ticks':>7} {'cpu s':>7} {'x/cpu':>7} {'goal':>6}")
    for pred in ("guard", "gkae", "ct"):  # guard: the CU default (one tick at a time, stateful)
        res, served = bench_replay(args.replay_s, args.repeats, pred, allocator=args.allocator)
        for b, (whole, loop, cpu, dur) in res.items():
            mode = f"{b} (pipelined)" if b > 1 else "1 (as live)"
            goal = ("ok" if whole >= 50 else "MISSED") if pred in ("gkae", "guard") and b > 1 else ""
            print(f"{served:<52} {mode:>14} {whole:7.1f} {loop:7.1f} {cpu:7.2f} {dur / cpu:7.1f} "
                  f"{'>= 50' if goal else '':>6} {goal}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
