"""Margin shapes for the adaptive allocator, measured on validation runs only (issue 15's headline).

    python bench/covert_margins.py [--cal-runs 3000] [--dev-runs 2000] [--predictor gkae] [--spread ct]

Validation seeds only (predict.data.split_seeds("val"), from covert.reproduce.VAL_SKIP on): the
first --cal-runs calibrate exactly as `covert reproduce covert` does (a third choose the error
quantile q, the rest certify α with the 95% Clopper-Pearson rule at target 1%), the next
--dev-runs measure P_det (0.1 s and 1 s grids) and the used power fraction. L = 4, N = 25, 3D,
σ = 5 m tracked inputs. Rows:
- reach: per-step cylinders plus the V_max reach ball (the previous session's allocator);
- kinematic ψ: plus the kinematic set (speed V_max, turn <= θ_max per step), heading scale ψ;
- kinematic + spread δ: per-UAV scales (|forecast − --spread forecast| / its per-step median)^δ.
The test split is never touched: `covert reproduce covert --figures headline` reports on it.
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


def main() -> int:
    from covert.adaptive import worst_case_distance_m
    from covert.calibration import choose_alpha, error_scales, run_scores
    from covert.detection import detected_run, pdet, power_fraction
    from covert.power import power_from_distance_w, safe_power_w
    from covert.reproduce import forecasts, make_scene
    from link.swarm import SwarmConfig

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cal-runs", type=int, default=3000)
    ap.add_argument("--dev-runs", type=int, default=2000)
    ap.add_argument("--predictor", default="gkae")
    ap.add_argument("--spread", default="ct", help="second forecast whose disagreement scales per-UAV margins")
    ap.add_argument("--quantile", type=float, default=0.99)
    args = ap.parse_args()
    import torch
    torch.set_num_threads(1)
    t0 = time.time()
    cfg = SwarmConfig(n_uavs=4, dims=3)
    sc = make_scene(cfg, "val", args.cal_runs + args.dev_runs, 0, 5.0, n_max=25)
    preds, missing = forecasts([args.predictor, args.spread], [sc], 4, 3, cfg)
    if missing:
        raise SystemExit(f"missing predictors: {missing}")
    p, po = preds[args.predictor][0], preds[args.spread][0]
    true, nodes = sc.true_p, sc.nodes_p
    nA = args.cal_runs // 3
    A, B, D = slice(0, nA), slice(nA, args.cal_runs), slice(args.cal_runs, args.cal_runs + args.dev_runs)
    v, turn = cfg.v_max_m_s, cfg.theta_max_rad / cfg.dt_s
    sh, sz = error_scales(p[A], true[A], args.quantile)
    spread = np.linalg.norm((p - po)[..., :2], axis=-1)  # (B, L, H)
    med = np.maximum(np.median(spread[A].reshape(-1, spread.shape[-1]), axis=0), 1e-3)
    tw = safe_power_w(nodes[D], true[D])
    print(f"{args.predictor}, q = {args.quantile}: {nA} runs choose nothing here (fixed q), {B.stop - B.start} "
          f"certify α, {D.stop - D.start} measure (validation seeds); {time.time() - t0:.0f} s to simulate\n")
    print("| margin | α | P_det 0.1 s [95% CI] | P_det 1 s | used power |")
    print("|---|---|---|---|---|")
    rows = [("reach", None, 0.0, 0.0)] + [(f"kinematic ψ={x}", turn, x, 0.0) for x in (0.05, 0.1, 0.2)]
    rows += [(f"kinematic ψ=0.1 + {args.spread} spread δ=0.25", turn, 0.1, 0.25)]
    for label, tr, psi, delta in rows:
        g = np.clip((spread / med) ** delta, 0.33, 3.0) if delta else np.ones_like(spread)
        SH, SZ = sh * g, sz * g
        scores = run_scores(p[B], true[B], nodes[B], SH[B], SZ[B], v_max_m_s=v, turn_rad_s=tr, heading_scale=psi)
        a = choose_alpha(scores, 0.01, 0.95)
        d = worst_case_distance_m(nodes[D], p[D], a * SH[D], a * SZ[D], v, 0.0, cfg.dt_s, tr, a * psi)
        tx = power_from_distance_w(d)
        r01, r1 = pdet(detected_run(tw, tx, 0.1, 0.1)), pdet(detected_run(tw, tx, 0.1, 1.0))
        print(f"| {label} | {a:.3f} | {r01.p:.4f} [{r01.lo:.4f}, {r01.hi:.4f}] | {r1.p:.4f} | "
              f"{power_fraction(tx, tw).mean():.3f} |", flush=True)
    print(f"\n({time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
