"""Margin shapes for the adaptive allocator, measured on validation runs only (issue 15's headline).

    python bench/covert_margins.py [--cal-runs 3000] [--dev-runs 2000] [--predictor gkae] [--spread ct]
                                   [--cache FILE.npz] [--timing-only]

Validation seeds only (predict.data.split_seeds("val"), from covert.reproduce.VAL_SKIP on): the
first --cal-runs calibrate exactly as `covert reproduce covert` does (a third choose the shape,
here fixed: error quantile --quantile, the rest certify α with the 95% Clopper-Pearson rule at
target 1%), the next --dev-runs measure P_det (0.1 s and 1 s grids) and the used power fraction,
overall and at 1 / 5 / 10 s. L = 4, N = 25, 3D, σ = 5 m tracked inputs. Rows:
- reach: per-step cylinders plus the V_max reach ball (the third session's allocator);
- kinematic grow ψ: plus the kinematic set (speed V_max, turn <= θ_max per step), grown by
  α·(s_h,1 + v·(k − 1)·Δt·ψ) (the fourth session's, Margin.heading_mode "grow");
- kinematic rotate ε: the set turned by up to ±ε rad about its anchor, grown by α·s_h,1 only
  (heading_mode "rotate", what the Calibrator makes now);
- with --spread NAME: kinematic grow ψ=0.1 with per-UAV scales (|forecast − NAME's| / its
  per-step median)^0.25 (tried in the fourth session, not better).
Then the per-tick cost of covert.nearest.worst_case_distance_m at the CU's size (N = 25, L = 4,
H = 100, one forecast), per bound. --cache keeps the simulated runs and forecasts (about 200 s to
make) in an .npz for reruns. The test split is never touched: `covert reproduce covert --figures
headline` reports on it.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != REPO / "bench"]  # bench/covert.py shadows covert
sys.path.insert(0, str(REPO))


def load_runs(args, names) -> dict:
    """{'true', 'nodes', name...} for cal + dev validation runs, from --cache when it holds them."""
    n = args.cal_runs + args.dev_runs
    if args.cache and args.cache.exists():
        z = dict(np.load(args.cache))
        if z["true"].shape[0] >= n and all(k in z for k in names):
            return {k: v[:n] for k, v in z.items()}
    import torch

    from covert.reproduce import forecasts, make_scene
    from link.swarm import SwarmConfig

    torch.set_num_threads(1)
    cfg = SwarmConfig(n_uavs=4, dims=3)
    sc = make_scene(cfg, "val", n, 0, 5.0, n_max=25)
    preds, missing = forecasts(list(names), [sc], 4, 3, cfg)
    if missing:
        raise SystemExit(f"missing predictors: {missing}")
    out = {"true": sc.true_p, "nodes": sc.nodes_p[:, :25], **{k: v[0] for k, v in preds.items()}}
    if args.cache:
        np.savez(args.cache, **out)
    return out


def timing(reps: int = 100) -> None:
    from covert.nearest import worst_case_distance_m

    rng = np.random.default_rng(0)
    uav = np.concatenate([rng.uniform(0, 500, (4, 100, 2)), np.full((4, 100, 1), 100.0)], axis=-1)
    nodes = np.concatenate([rng.uniform(0, 500, (25, 2)), np.zeros((25, 1))], axis=-1)
    rh, rz = np.linspace(4, 360, 100), np.full(100, 4.0)
    turn = np.pi / 100 / 0.1
    print("\nper-tick cost of worst_case_distance_m (N = 25, L = 4, H = 100), median of "
          f"{reps} calls:\n\n| bound | ms per tick |\n|---|---|")
    for label, kw in (("cylinders", {}), ("+ reach ball", {"v_max_m_s": 20.0}),
                      ("+ kinematic grow", {"v_max_m_s": 20.0, "turn_rad_s": turn, "heading_rad": 0.16}),
                      ("+ kinematic rotate", {"v_max_m_s": 20.0, "turn_rad_s": turn, "heading_rad": 0.2,
                                              "heading_mode": "rotate"})):
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            worst_case_distance_m(nodes, uav, rh, rz, **kw)
            ts.append(time.perf_counter() - t0)
        print(f"| {label} | {1e3 * float(np.median(ts)):.2f} |", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cal-runs", type=int, default=3000)
    ap.add_argument("--dev-runs", type=int, default=2000)
    ap.add_argument("--predictor", default="gkae")
    ap.add_argument("--spread", default="", help="second forecast whose disagreement scales per-UAV margins")
    ap.add_argument("--quantile", type=float, default=0.99)
    ap.add_argument("--cache", type=Path, default=None, help="npz keeping the simulated validation runs")
    ap.add_argument("--timing-only", action="store_true")
    args = ap.parse_args()
    if args.timing_only:
        timing()
        return 0
    from covert.calibration import choose_alpha, error_scales, run_scores
    from covert.detection import detected_run, pdet, power_fraction
    from covert.nearest import worst_case_distance_m
    from covert.power import power_from_distance_w, safe_power_w

    t0 = time.time()
    names = [args.predictor] + ([args.spread] if args.spread else [])
    runs = load_runs(args, names)
    p, true, nodes = runs[args.predictor], runs["true"], runs["nodes"]
    nA = args.cal_runs // 3
    A, B, D = slice(0, nA), slice(nA, args.cal_runs), slice(args.cal_runs, args.cal_runs + args.dev_runs)
    v, turn, dt = 20.0, np.pi / 100 / 0.1, 0.1  # link.swarm.SwarmConfig: V_max, θ_max / Δt, Δt
    sh, sz = error_scales(p[A], true[A], args.quantile)
    tw = safe_power_w(nodes[D], true[D])
    print(f"{args.predictor}, q = {args.quantile}: {nA} runs choose nothing here (fixed q), {B.stop - B.start} "
          f"certify α, {D.stop - D.start} measure (validation seeds); {time.time() - t0:.0f} s to load\n")
    print("| margin | α | P_det 0.1 s [95% CI] | P_det 1 s | used power | at 1 / 5 / 10 s |")
    print("|---|---|---|---|---|---|")
    rows = [("reach", None, 0.0, "grow", 0.0), ("kinematic grow ψ=0.1", turn, 0.1, "grow", 0.0)]
    rows += [(f"kinematic rotate ε={x}", turn, x, "rotate", 0.0) for x in (0.1, 0.15, 0.2, 0.25, 0.3)]
    if args.spread:
        rows += [(f"kinematic grow ψ=0.1 + {args.spread} spread δ=0.25", turn, 0.1, "grow", 0.25)]
        spread = np.linalg.norm((p - runs[args.spread])[..., :2], axis=-1)  # (B, L, H)
        med = np.maximum(np.median(spread[A].reshape(-1, spread.shape[-1]), axis=0), 1e-3)
    for label, tr, psi, mode, delta in rows:
        g = np.clip((spread / med) ** delta, 0.33, 3.0) if delta else np.ones(p.shape[:-1])
        SH, SZ = sh * g, sz * g
        scores = run_scores(p[B], true[B], nodes[B], SH[B], SZ[B], v_max_m_s=v, turn_rad_s=tr, heading_scale=psi,
                            heading_mode=mode)
        a = choose_alpha(scores, 0.01, 0.95)
        heading = psi if mode == "rotate" else a * psi
        d = np.concatenate([worst_case_distance_m(nodes[D][i:i + 250], p[D][i:i + 250], a * SH[D][i:i + 250],
                                                  a * SZ[D][i:i + 250], v, 0.0, dt, tr, heading, mode)
                            for i in range(0, D.stop - D.start, 250)])
        tx = power_from_distance_w(d)
        r01, r1 = pdet(detected_run(tw, tx, 0.1, 0.1)), pdet(detected_run(tw, tx, 0.1, 1.0))
        pf = power_fraction(tx, tw)
        print(f"| {label} | {a:.3f} | {r01.p:.4f} [{r01.lo:.4f}, {r01.hi:.4f}] | {r1.p:.4f} | {pf.mean():.3f} | "
              + " / ".join(f"{pf[..., k].mean():.3f}" for k in (9, 49, 99)) + " |", flush=True)
    timing()
    print(f"\n({time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
