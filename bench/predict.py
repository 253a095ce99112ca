"""Benchmark the predictors: training time per method (from the shipped checkpoints, as measured
by `covert train`) and forecast latency of one 10 s forecast (100 steps) from a TrackSet, for
L = 4, 16, 64 UAVs. The any-L GKAE (`gkae`) and the guard (`guard`: gkae, ct, cv, hold scored per
UAV) are the shipped ones at every L; the fixed-L learned models at L != 4 have no checkpoint:
their latency is measured on a freshly initialised model of the same recipe and size (weights do
not change the cost). The batched rows time the guard and gkae as a pipelined replay calls them
(one model call per candidate for --batch ticks). --families adds the off-swarm table
(predict.reproduce.families_table).

    python bench/predict.py [--uavs 4,16,64] [--calls 200] [--threads 1] [--batch 10] [--blas-threads 1]
                            [--families circles,figure_eights,waypoints,near_hover --family-runs 20]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path


def _fix_path() -> None:
    """bench/ holds scripts named like the packages (bench/link.py): keep it off the import path."""
    here = Path(__file__).resolve().parent
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != here]
    sys.path.insert(0, str(here.parent))


def _tracksets(L: int, n: int, seed: int = 5):
    import numpy as np

    from link.swarm import SwarmConfig, init_state, rollout
    from tracking.types import Track, TrackSet
    cfg = SwarmConfig(n_uavs=L)
    p, v = rollout(cfg, init_state(cfg, [seed]), n + 100)
    return [TrackSet(k * 100_000_000, tuple(Track(i + 1, 0, p[0, 100 + k, i], v[0, 100 + k, i], np.eye(6), 10.0)
                                            for i in range(L))) for k in range(n)]


def _predictor(name: str, L: int):
    import numpy as np

    from predict.features import Normaliser
    from predict.learned import RECIPES, LearnedPredictor, build_model
    from predict.registry import LEARNED, default_checkpoint, get_predictor
    from predict.train import _model_config
    if name not in LEARNED:
        return get_predictor(name, L, 3)
    path = default_checkpoint(name, L, 3)
    if path.is_file():
        return get_predictor(name, L, 3)
    if name not in RECIPES or RECIPES[name]["kind"] not in ("gkae", "rnn", "gru", "lstm", "bilstm", "lstm_ae"):
        return None
    r = RECIPES[name]
    in_f = (2 if r["use_velocity"] else 1) * 3 * r["feat_steps"]
    kind, mcfg = _model_config(name, L, 3, in_f, 100)
    norm = Normaliser(np.zeros(in_f, np.float32), np.ones(in_f, np.float32), np.ones(101, np.float32))
    return LearnedPredictor(name, build_model(kind, mcfg), norm, 3, L, 100, 0.1)


def _batched_ms(pr, sets, batch: int) -> float:
    """ms per tick of `window` for every tick and `forecast_windows` once per `batch` ticks."""
    for ts in sets[:batch]:
        pr.forecast(ts, 100, 0.1)
    pr.reset()
    dts = []
    for i in range(0, len(sets) - batch + 1, batch):
        t0 = time.perf_counter()
        ws = [pr.window(ts, 100, 0.1) for ts in sets[i:i + batch]]
        pr.forecast_windows(ws, 100, 0.1)
        dts.append((time.perf_counter() - t0) / batch)
    return 1e3 * statistics.median(dts)


def _guard_scoring_ms(g, sets, L: int) -> float:
    """ms per tick of the guard's `serve` alone, from its candidates' forecasts made beforehand."""
    import numpy as np
    made = []
    names = g.active(L) if hasattr(g, "active") else g.names
    for ts in sets:
        fcs = [(g.candidate(n, L) if hasattr(g, "candidate") else g.candidates[n]).forecast(ts, 100, 0.1)
               for n in names]
        made.append((ts, np.stack([f.p_enu_m for f in fcs]), [f.spread_m for f in fcs]))
    g.reset()
    dts = []
    for ts, P, spreads in made:
        t0 = time.perf_counter()
        g.serve(ts.t_ns, tuple(ts.uavs), ts.positions(), P, spreads, 0.1)
        dts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(dts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--uavs", default="4,16,64")
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch", type=int, default=10, help="ticks per forecast_windows call in the batched rows")
    ap.add_argument("--blas-threads", type=int, default=None,
                    help="numpy's BLAS threads (OPENBLAS_NUM_THREADS, set before numpy loads; default: as the "
                         "environment says). On a busy 2-core machine an idle OpenBLAS thread spinning after numpy's "
                         "small matrix products slows the models' calls by up to ~3x; 1 avoids it")
    ap.add_argument("--families", default=None, help="comma list of link.families for the off-swarm table")
    ap.add_argument("--family-runs", type=int, default=20)
    ap.add_argument("--family-uavs", type=int, default=4)
    args = ap.parse_args()
    if args.blas_threads is not None:
        import os
        if "numpy" in sys.modules:
            raise SystemExit("--blas-threads must be set before numpy is imported")
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[var] = str(args.blas_threads)
    _fix_path()
    import torch

    from predict.checkpoint import read_checkpoint
    from predict.registry import LEARNED, NAMES, default_checkpoint
    torch.set_num_threads(args.threads)
    names = list(LEARNED) + [n for n in ("guard", "cv", "ct", "oracle") if n in NAMES]
    print("Training time (shipped checkpoints, L=4, 3D, measured by `covert train`)")
    print(f"{'method':<16}{'epochs':>8}{'params':>9}{'train s':>10}{'s/epoch':>9}{'best val m2':>13}")
    for n in LEARNED:
        p = default_checkpoint(n, 4, 3)
        if not p.is_file():
            print(f"{n:<16}{'(no checkpoint)':>30}")
            continue
        ck = read_checkpoint(p)
        print(f"{n:<16}{ck['epochs']:>8}{ck.get('params', 0):>9}{ck.get('train_seconds', 0):>10.0f}"
              f"{ck.get('train_seconds', 0) / max(1, ck['epochs']):>9.2f}{ck.get('best_val_eps_m2', float('nan')):>13.0f}")
    Ls = [int(x) for x in args.uavs.split(",")]
    print(f"\nForecast latency, 10 s horizon (100 steps), median of {args.calls} calls, ms "
          f"(torch threads {args.threads}; goals: L=4 < 2 ms, L=64 < 20 ms)")
    print(f"{'method':<16}" + "".join(f"{'L=' + str(L):>10}" for L in Ls))
    sets = {L: _tracksets(L, args.calls) for L in Ls}
    for n in names:
        row = []
        for L in Ls:
            pr = _predictor(n, L)
            if pr is None:
                row.append(float("nan"))
                continue
            for ts in sets[L][:10]:
                pr.forecast(ts, 100, 0.1)
            pr.reset()  # the measured stream starts afresh (its clock restarts)
            dts = []
            for ts in sets[L]:
                t0 = time.perf_counter()
                pr.forecast(ts, 100, 0.1)
                dts.append(time.perf_counter() - t0)
            row.append(1e3 * statistics.median(dts))
        print(f"{n:<16}" + "".join(f"{x:>10.3f}" for x in row))
    print(f"\nAs a pipelined replay calls them (`window` per tick, `forecast_windows` per {args.batch} ticks): "
          "ms per tick, median over batches")
    for n in ("guard", "gkae"):
        row = []
        for L in Ls:
            pr = _predictor(n, L)
            if pr is None or not hasattr(pr, "forecast_windows"):
                row.append(float("nan"))
                continue
            row.append(_batched_ms(pr, sets[L], args.batch))
        print(f"{n + ' batched':<16}" + "".join(f"{x:>10.3f}" for x in row))
    row = [_guard_scoring_ms(_predictor("guard", L), sets[L], L) for L in Ls]
    print(f"{'guard scoring':<16}" + "".join(f"{x:>10.3f}" for x in row)
          + "   (its own part: scoring, choice, mix, spread; the candidates' forecasts made beforehand)")
    from tests.predict.guard_reference import ReferenceGuard  # the per-UAV loop it replaced, same inputs
    row = []
    for L in Ls:
        g = _predictor("guard", L)
        row.append(_guard_scoring_ms(ReferenceGuard({n: g.candidate(n, L) for n in g.active(L)}), sets[L], L))
    print(f"{'  per-UAV loop':<16}" + "".join(f"{x:>10.3f}" for x in row)
          + "   (the same, scored by the earlier per-UAV Python loop: tests/predict/guard_reference.py)")
    if args.families:
        from predict.reproduce import families_table, print_families
        fams = [f.strip() for f in args.families.split(",") if f.strip()]
        tab = families_table(fams, args.family_uavs, 3, 5.0, args.family_runs)
        print_families(tab, args.family_uavs, 3, args.family_runs)


if __name__ == "__main__":
    main()
