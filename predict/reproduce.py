"""`covert reproduce predictors`: this project's Table IV and Fig. 4 on held-out test runs.

Every method with a checkpoint for (L, dims) (or retrained with --retrain) plus cv, ct and the
oracle is evaluated on the same N test runs (seeds from predict.data.split_seeds('test', N, S)),
fed tracked states at σ. Prints the table, writes the JSON and the PNGs:
  fig4b_error_vs_dt.png   ε_pred against Δt with 95% CI bands, every method
  fig4c_error_vs_L.png    GKAE (and cv, oracle) ε_mean against L, for the L in --uavs
  trajectories_3d.png     predicted against true trajectories of one test run
  fig6b_error_vs_L_speed.png, speed_sweep.csv (--speeds): gkae, cv, oracle ε_mean across
                          L (--sweep-uavs) and V_max (--speeds), --sweep-runs runs per cell
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from covert.sweep import Engine, eval_set
from covert.sweep import add_arguments as add_sweep_arguments
from link.swarm import SwarmConfig
from predict.data import split_seeds
from predict.metrics import summarise
from predict.registry import LEARNED, PHYSICAL, available, default_checkpoint, get_predictor


def add_arguments(parser) -> None:
    parser.add_argument("--dims", type=int, default=3, choices=(2, 3))
    parser.add_argument("--uavs", default="4", help="L, or a comma list such as 2,4,7,10 (Table IV uses 4 if listed, else the first)")
    parser.add_argument("--sigma", type=float, default=5.0, help="radar noise of the tracked inputs, m")
    parser.add_argument("--runs", type=int, default=400, help="held-out test runs (default 400)")
    parser.add_argument("--seed", type=int, default=0, help="test seed block 0..9")
    parser.add_argument("--json", default=None, help="write the results here")
    parser.add_argument("--plots", default=None, help="write PNG figures into this folder")
    parser.add_argument("--methods", default=None, help="comma list to restrict the methods")
    parser.add_argument("--retrain", action="store_true", help="train missing (or all) learned methods afresh")
    parser.add_argument("--retrain-minutes", type=float, default=3.0, help="budget per retrained method")
    parser.add_argument("--checkpoint-dir", default=None, help="where --retrain writes (default: PLOTS/checkpoints or ./checkpoints)")
    parser.add_argument("--families", default=None,
                        help="also the off-swarm table: comma list of link.families (e.g. circles,figure_eights,"
                             "waypoints,near_hover,loiter,swarm), streamed through the guard")
    parser.add_argument("--family-uavs", type=int, default=4, help="vehicles per family run (default 4)")
    parser.add_argument("--family-runs", type=int, default=20, help="held-out runs per family (seeds 20000+)")
    parser.add_argument("--family-seconds", type=float, default=80.0, help="length of each family run, s")
    parser.add_argument("--speeds", default=None,
                        help="also Fig. 4c / 6b across L and speed: comma list of V_max m/s (e.g. 10,20,30)")
    parser.add_argument("--sweep-uavs", default="2,3,4,5,6,7,8,9,10", help="the L of the --speeds sweep")
    parser.add_argument("--sweep-runs", type=int, default=20, help="held-out runs per (L, V_max) cell")
    add_sweep_arguments(parser)  # --workers, --ray-address, --block-runs: the test runs made in seed blocks


def _parse_uavs(s: str) -> list[int]:
    try:
        out = [int(x) for x in str(s).split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--uavs must be an int or a comma list of ints, got {s!r}") from None
    if not out or min(out) < 1:
        raise ValueError(f"--uavs needs UAV counts >= 1, got {s!r}")
    return out


def _predictors(L, dims, methods, args, ckpt_dir):
    preds = {}
    for name in LEARNED:
        if methods and name not in methods:
            continue
        path = default_checkpoint(name, L, dims)
        if args.retrain:
            from predict.checkpoint import save_checkpoint
            from predict.train import train
            path = Path(ckpt_dir) / f"{name}_L{L}_{dims}d.pt"
            print(f"retraining {name} for L={L}, {dims}D ({args.retrain_minutes} min) -> {path}")
            save_checkpoint(train(name, dims, L, args.sigma, args.retrain_minutes, 400, progress=True), path)
        elif not path.is_file():
            print(f"skipping {name} for L={L}, {dims}D: no checkpoint at {path} (use --retrain)")
            continue
        preds[name] = get_predictor(name, L, dims, checkpoint=path)
    for name in PHYSICAL:
        if not methods or name in methods:
            preds[name] = get_predictor(name, L, dims)
    return preds


def evaluate(L, dims, sigma, runs, seed, methods, args, ckpt_dir, keep_predictions=False, engine=None):
    cfg = SwarmConfig(n_uavs=L, dims=dims)
    test = eval_set(engine, cfg, split_seeds("test", runs, seed), sigma_m=sigma, progress=True)
    res, preds_out = {}, {}
    for name, pred in _predictors(L, dims, methods, args, ckpt_dir).items():
        p = pred.predict_batch(test.hist_p, test.hist_v, 100)
        s = summarise(p, test.future_p, dims, cfg.dt_s)
        s["params"] = int(getattr(pred, "params", 0))
        s["epochs"] = int(getattr(pred, "epochs", 0))
        res[name] = s
        if keep_predictions:
            preds_out[name] = p
    return res, test, preds_out


def _print_table(res, L, dims, sigma, runs):
    cv = res.get("cv", {}).get("eps_mean_m2")
    orc = res.get("oracle", {}).get("eps_mean_m2")
    print(f"\nTable IV (this project): L={L}, {dims}D, tracked inputs sigma={sigma} m, {runs} held-out runs")
    print(f"{'method':<15}{'epochs':>7}{'params':>8}{'eps_mean m2':>20}{'eps_norm (/500^2)':>24}{'x CV':>7}{'x oracle':>9}")
    for name, s in sorted(res.items(), key=lambda kv: kv[1]["eps_mean_m2"]):
        r_cv = f"{s['eps_mean_m2'] / cv:.2f}" if cv else "-"
        r_or = f"{s['eps_mean_m2'] / orc:.2f}" if orc else "-"
        print(f"{name:<15}{s['epochs']:>7}{s['params']:>8}{s['eps_mean_m2']:>12.0f} ± {s['ci95_m2']:<5.0f}"
              f"{s['eps_mean_norm']:>15.4f} ± {s['ci95_norm']:<6.4f}{r_cv:>7}{r_or:>9}")


def _plots(res, by_L, test, preds, dims, outdir):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    colours = plt.cm.tab20(np.linspace(0, 1, 20))
    for i, (name, s) in enumerate(sorted(res.items(), key=lambda kv: -kv[1]["eps_mean_m2"])):
        t, e, c = np.array(s["dt_s"]), np.array(s["eps_by_dt_m2"]), np.array(s["ci95_by_dt_m2"])
        col = colours[(2 * i) % 20 + (i // 10)]
        ax.plot(t, e, marker="o", ms=3, label=name, color=col, ls="--" if name in ("cv", "ct", "oracle") else "-")
        ax.fill_between(t, np.maximum(e - c, 1e-3), e + c, alpha=0.2, color=col)
    ax.set(xlabel="Δt (s)", ylabel="ε_pred (m²)", yscale="log", title="Prediction error against Δt (95% CI)")
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout(); fig.savefig(outdir / "fig4b_error_vs_dt.png", dpi=120); plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 4))
    for name in ("gkae", "cv", "oracle"):
        Ls = [L for L in sorted(by_L) if name in by_L[L]]
        if Ls:
            ax.errorbar(Ls, [by_L[L][name]["eps_mean_m2"] for L in Ls], [by_L[L][name]["ci95_m2"] for L in Ls],
                        marker="o", capsize=3, label=name)
    ax.set(xlabel="number of UAVs L", ylabel="ε_mean (m²)", title="Prediction error against L")
    ax.legend()
    fig.tight_layout(); fig.savefig(outdir / "fig4c_error_vs_L.png", dpi=120); plt.close(fig)
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    b = 0
    for i in range(test.future_p.shape[1]):
        tr = np.concatenate([test.true_p0[b, i][None], test.future_p[b, i]])
        ax.plot(tr[:, 0], tr[:, 1], tr[:, 2], "k-", lw=2, label="truth" if i == 0 else None)
        for name, style in (("gkae", "r--"), ("cv", "b:"), ("oracle", "g-.")):
            if name in preds:
                pp = preds[name][b, i]
                ax.plot(pp[:, 0], pp[:, 1], pp[:, 2], style, lw=1.2, label=name if i == 0 else None)
    ax.set(xlabel="E (m)", ylabel="N (m)", zlabel="U (m)", title=f"10 s forecasts vs truth (test seed {int(test.seeds[b])})")
    ax.legend()
    fig.tight_layout(); fig.savefig(outdir / "trajectories_3d.png", dpi=120); plt.close(fig)


def _parse_speeds(s: str) -> list[float]:
    try:
        out = [float(x) for x in str(s).split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--speeds must be a comma list of V_max in m/s, got {s!r}") from None
    if not out or not min(out) > 0:
        raise ValueError(f"--speeds needs V_max > 0 m/s, got {s!r}")
    return out


SWEEP_METHODS = ("gkae", "cv", "oracle")


def speed_sweep(Ls, speeds, dims: int, sigma: float, runs: int, seed: int, methods=SWEEP_METHODS,
                engine=None) -> dict:
    """ε_mean of `methods` on `runs` held-out test runs per (V_max, L) cell (the same test seeds
    in every cell; the oracle re-simulates that cell's V_max). Returns {V_max: {L: {method:
    {eps_mean_m2, ci95_m2}}}} with string keys."""
    out: dict = {}
    for v in speeds:
        out[f"{v:g}"] = {}
        for L in Ls:
            cfg = SwarmConfig(n_uavs=L, dims=dims, v_max_m_s=v)
            test = eval_set(engine, cfg, split_seeds("test", runs, seed), sigma_m=sigma)
            row = {}
            for name in methods:
                pred = get_predictor(name, L, dims, swarm_cfg=cfg if name == "oracle" else None)
                s = summarise(pred.predict_batch(test.hist_p, test.hist_v, 100), test.future_p, dims, cfg.dt_s)
                row[name] = {"eps_mean_m2": s["eps_mean_m2"], "ci95_m2": s["ci95_m2"]}
            out[f"{v:g}"][str(L)] = row
            print(f"V_max {v:g} m/s, L={L}: " + ", ".join(f"{k} {r['eps_mean_m2']:.0f} m2" for k, r in row.items()))
    return out


def write_speed_sweep(sweep: dict, outdir) -> None:
    """speed_sweep.csv and fig6b_error_vs_L_speed.png into outdir."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    lines = ["v_max_m_s,n_uavs,method,eps_mean_m2,ci95_m2,x_cv"]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    styles = {"gkae": "-", "cv": ":", "oracle": "-."}
    for i, (v, by_L) in enumerate(sweep.items()):
        Ls = sorted(by_L, key=int)
        for name in sorted({m for r in by_L.values() for m in r}):
            e = np.array([by_L[L][name]["eps_mean_m2"] for L in Ls])
            c = np.array([by_L[L][name]["ci95_m2"] for L in Ls])
            ax.errorbar([int(L) for L in Ls], e, [np.minimum(c, 0.9 * e), c], marker="o", ms=3,  # log axis
                        capsize=2, ls=styles.get(name, "--"), color=f"C{i}", label=f"{name}, V_max {v} m/s")
            for L in Ls:
                r, cv = by_L[L][name], by_L[L].get("cv", {}).get("eps_mean_m2")
                lines.append(f"{v},{L},{name},{r['eps_mean_m2']:.1f},{r['ci95_m2']:.1f},"
                             + (f"{r['eps_mean_m2'] / cv:.3f}" if cv else ""))
    ax.set(xlabel="number of UAVs L", ylabel="ε_mean (m²)", yscale="log", title="Prediction error against L and speed")
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout(); fig.savefig(outdir / "fig6b_error_vs_L_speed.png", dpi=120); plt.close(fig)
    (outdir / "speed_sweep.csv").write_text("\n".join(lines) + "\n")


def families_table(families, n_uavs: int, dims: int, sigma: float, runs: int, seconds: float = 80.0,
                   eval_from_s: float = 20.0) -> dict:
    """The off-swarm table: each family's held-out runs (link.families seeds 20000+), tracked as
    the CU tracks, streamed tick by tick through the guard (predict.guard: gkae where it exists,
    ct, cv, hold); every candidate and the served forecast scored at t0 = 20, 21, ... s.
    Returns {family: {name: {eps_mean_m2, ci95_m2}}, "served_share": ..., "n": ...}."""
    from link.families import FAMILIES, family_batch
    from predict.data import family_seeds
    from predict.guard import guarded, replay_runs
    from predict.metrics import eps_mean_m2
    from tracking.batch import track_runs
    unknown = [f for f in families if f not in FAMILIES]
    if unknown:
        raise ValueError(f"unknown families {unknown}; expected some of {', '.join(FAMILIES)}")
    model = get_predictor("gkae", n_uavs, dims) if "gkae" in available(n_uavs, dims) else None
    out = {}
    for fam in families:
        seeds = family_seeds("test", runs)
        _, p, _ = family_batch(fam, seeds, n_uavs, seconds, 0.1, dims)
        tr = track_runs(p, 0.1, sigma, int(seeds[0]) * 31 + 11)
        guard = get_predictor("guard", n_uavs, dims) if model is not None else guarded(None, dims=dims)  # as the CU serves
        r = replay_runs(guard, p, tr.p_enu_m, tr.v_enu_m_s, 0.1, 100, eval_from_s)
        row: dict = {}
        for name, e in r["eps"].items():
            per_run = np.asarray(eps_mean_m2(e, 0.1)).reshape(runs, -1).mean(1)
            row[name] = {"eps_mean_m2": float(per_run.mean()),
                         "ci95_m2": float(1.96 * per_run.std(ddof=1) / np.sqrt(runs)) if runs > 1 else 0.0}
        row["served_share"] = r["served_share"]
        row["n_forecasts"] = int(len(r["eps"]["served"]))
        out[fam] = row
    return out


def print_families(tab: dict, n_uavs: int, dims: int, runs: int) -> None:
    print(f"\nOff-swarm families: L={n_uavs}, {dims}D, tracked sigma=5 m, {runs} held-out runs each, "
          "forecasts at t0 = 20, 21, ... s, eps_mean m2 (served: the guard)")
    cols = [c for c in ("gkae", "gkae_l4", "ct", "cv", "hold", "served") if any(c in r for r in tab.values())]
    print(f"{'family':<15}" + "".join(f"{c:>9}" for c in cols) + f"{'served/best trivial':>21}  served share")
    for fam, r in tab.items():
        triv = min(r["cv"]["eps_mean_m2"], r["hold"]["eps_mean_m2"])
        share = " ".join(f"{k} {v:.2f}" for k, v in r["served_share"].items() if v > 0.005)
        print(f"{fam:<15}" + "".join(f"{r[c]['eps_mean_m2']:>9.0f}" for c in cols)
              + f"{r['served']['eps_mean_m2'] / triv:>21.2f}  {share}")


def run(args) -> int:
    with Engine.from_args(args) as eng:  # covert.sweep: serial, or Ray tasks per seed block
        return _run(args, eng)


def _run(args, eng) -> int:
    Ls = _parse_uavs(args.uavs)
    if args.runs < 2:
        raise ValueError(f"--runs must be >= 2, got {args.runs}")
    speeds = _parse_speeds(args.speeds) if args.speeds else None
    sweep_Ls = _parse_uavs(args.sweep_uavs)
    if speeds and args.sweep_runs < 2:
        raise ValueError(f"--sweep-runs must be >= 2, got {args.sweep_runs}")
    methods = set(args.methods.split(",")) if args.methods else None
    if methods and not methods <= set(LEARNED + PHYSICAL):
        raise ValueError(f"unknown methods {sorted(methods - set(LEARNED + PHYSICAL))}")
    ckpt_dir = args.checkpoint_dir or (Path(args.plots) / "checkpoints" if args.plots else Path("checkpoints"))
    L_main = 4 if 4 in Ls else Ls[0]
    by_L = {}
    res, test, preds = evaluate(L_main, args.dims, args.sigma, args.runs, args.seed, methods, args, ckpt_dir, True,
                                engine=eng)
    by_L[L_main] = res
    _print_table(res, L_main, args.dims, args.sigma, args.runs)
    for L in Ls:
        if L == L_main:
            continue
        m = {"gkae", "ct", "cv", "oracle"} & (methods or {"gkae", "ct", "cv", "oracle"})
        by_L[L], _, _ = evaluate(L, args.dims, args.sigma, args.runs, args.seed, m, args, ckpt_dir, engine=eng)
        print(f"L={L}: " + ", ".join(f"{k} {v['eps_mean_m2']:.0f} m2" for k, v in by_L[L].items()))
    out = {"dims": args.dims, "n_uavs": L_main, "sigma_m": args.sigma, "runs": args.runs, "seed": args.seed,
           "test_seeds": [int(test.seeds[0]), int(test.seeds[-1])], "tracker": test.tracker,
           "available": available(L_main, args.dims), "config": eng.config(), "methods": res,
           "by_uavs": {str(L): {k: {"eps_mean_m2": v["eps_mean_m2"], "ci95_m2": v["ci95_m2"]} for k, v in r.items()}
                       for L, r in by_L.items()}}
    if args.families:
        fams = [f.strip() for f in args.families.split(",") if f.strip()]
        out["families"] = families_table(fams, args.family_uavs, args.dims, args.sigma, args.family_runs,
                                         args.family_seconds)
        out["families_setup"] = {"n_uavs": args.family_uavs, "runs": args.family_runs, "seconds": args.family_seconds,
                                 "seeds": "link.families 20000+", "eval_from_s": 20.0}
        print_families(out["families"], args.family_uavs, args.dims, args.family_runs)
    if speeds:
        sweep_methods = [m for m in SWEEP_METHODS if not methods or m in methods]
        out["speed_sweep"] = speed_sweep(sweep_Ls, speeds, args.dims, args.sigma, args.sweep_runs, args.seed,
                                         sweep_methods, engine=eng)
        out["speed_sweep_setup"] = {"runs": args.sweep_runs, "uavs": sweep_Ls, "v_max_m_s": speeds}
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1))
        print(f"wrote {args.json}")
    if args.plots:
        _plots(res, by_L, test, preds, args.dims, args.plots)
        if speeds:
            write_speed_sweep(out["speed_sweep"], args.plots)
        print(f"wrote figures to {args.plots}")
    return 0
