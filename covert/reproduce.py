"""`covert reproduce covert`: P_det, used power and rate on held-out runs (Figs. 5-6, the frontier).

Protocol (DESIGN.md): test runs use the test seeds from `--seed` on (`predict.data.split_seeds`),
margins and calibrated λ use validation seeds only, from the 10 000th of the block on (the first
ones chose the learned predictors' best epochs); L = 4, 3D wrapped dynamics, σ = 5 m tracked
inputs, nodes uniform over the area (a fresh layout per run, drawn from the run's seed, nested so
the first N of a run's nodes are the N-node scene). P_det is reported on the paper's 1 s grid
(`pdet`) and on the central unit's 0.1 s grid (`pdet_0p1s`), each with a Wilson 95% interval.
Used power fraction = mean over runs, nodes and steps of min(P_tx, P_true) / P_true; rate = mean
Shannon rate per node (covert.network defaults), Mbit/s.

Outputs: `--json PATH` (the summary; see `run`), `--plots DIR` (PNG + CSV per figure).

~450 lines, over the ~400 guide: the scenes, the four figures' rows, their plots and
the JSON share one protocol (seed blocks, nested node layouts) that is clearer in one place.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from covert import network
from covert.adaptive import AdaptiveAllocator
from covert.calibration import Calibrator, allowed_detections
from covert.detection import detected_run, pdet, power_fraction
from covert.power import check_lambda, safe_power_w
from covert.sweep import Engine, eval_set
from covert.sweep import add_arguments as add_sweep_arguments
from covert.types import uniform_nodes_p
from predict.data import EvalSet

PREDICTORS = ("gkae", "lstm_ae", "cv", "ct", "oracle")
FRONTIER_PREDICTORS = ("gkae", "cv", "oracle")
FIG6B_LEARNED = ("gkae",)  # the any-L model (predict.gkae_any): one checkpoint serves every L and speed
N_SWEEP = (5, 10, 25, 50, 100)
LAMBDAS_6A = (0.3, 0.5, 0.6, 0.8, 0.9)
L_SWEEP = (2, 3, 4, 5, 6, 7)
V_SWEEP = (10.0, 20.0, 30.0)
LAMBDA_SWEEP = (0.1, 0.2, 0.25, 0.3, 0.35, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
TARGET_SWEEP = (0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2)
KIN_QUANTILES = (0.99, 1.0)  # the adaptive margins' shapes with the kinematic bound: error quantile q
KIN_HEADING_SCALES = (0.2,)  # ... and its heading error (rad; the set turned by it, Margin.heading_mode 'rotate'):
# fixed, chosen on validation seeds (bench/covert_margins.py); set A picking among (0.1, 0.2) chose 0.1 by chance
VAL_SKIP = 10_000  # calibration skips the first validation seeds, which the predictors' training used
_NODE_STREAM = 0xC0FE  # second word of each run's node-layout generator seed


def add_arguments(parser) -> None:
    parser.add_argument("--runs", type=int, default=500, help="held-out test runs (default 500)")
    parser.add_argument("--val-runs", type=int, default=3000,
                        help="validation runs for margins and calibrated λ (a third choose the margin's shape)")
    parser.add_argument("--seed", type=int, default=0, help="base seed of the test/validation seed blocks (0..9)")
    parser.add_argument("--json", type=Path, default=None, help="write the summary JSON here")
    parser.add_argument("--plots", type=Path, default=None, help="write PNG and CSV figures into this folder")
    parser.add_argument("--figures", choices=("all", "headline", "fig6b", "l4"), default="all",
                        help="headline: only L=4, N=25, λ=0.6 and the allocator frontier (a few minutes); l4: "
                             "those and Figs. 5 and 6a (all L = 4); fig6b: the (L, V_max) cells alone; all: everything")
    parser.add_argument("--predictors", default="auto",
                        help="comma-separated predictor names; auto = gkae,lstm_ae,cv,ct,oracle (with "
                             "--figures all, also every other learned predictor that has a checkpoint)")
    parser.add_argument("--sigma", type=float, default=5.0, help="radar noise of the tracked inputs, m")
    parser.add_argument("--lambda", dest="lambda_", metavar="LAMBDA", type=float, default=0.6,
                        help="headline descaling factor, in (0, 1]")
    parser.add_argument("--target", type=float, default=0.01, help="the adaptive allocator's P_det target")
    parser.add_argument("--confidence", type=float, default=0.95,
                        help="confidence of the calibration's P_det bound (0 = plain conformal)")
    parser.add_argument("--no-kinematic", action="store_true",
                        help="adaptive margins without the kinematic bound (speed V_max, turn rate θ_max/Δt)")
    parser.add_argument("--fig6b-runs", type=int, default=400, help="held-out runs per (L, V_max) cell of Fig. 6b")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_sweep_arguments(parser)


@dataclass(frozen=True, eq=False)
class Scene:
    """Held-out runs: es (predict.data.EvalSet), nodes_p (B, N_max, 3) ENU m."""

    es: EvalSet
    nodes_p: np.ndarray

    @property
    def true_p(self) -> np.ndarray:
        return self.es.future_p


def make_scene(swarm_cfg, split: str, runs: int, seed: int, sigma_m: float, n_max: int = 100,
               horizon_steps: int = 100, progress: bool = False, engine: Engine | None = None) -> Scene:
    """The runs simulated and tracked in seed blocks by `engine` (covert.sweep; None: serially)."""
    from predict.data import split_seeds

    skip = VAL_SKIP if split == "val" else 0
    seeds = split_seeds(split, skip + runs, seed)[skip:]
    es = eval_set(engine, swarm_cfg, seeds, sigma_m=sigma_m, horizon_steps=horizon_steps, progress=progress)
    nodes = np.stack([uniform_nodes_p(n_max, swarm_cfg.area_m, np.random.default_rng([int(s), _NODE_STREAM]))
                      for s in es.seeds])
    return Scene(es, nodes)


def forecasts(names, scenes, n_uavs: int, dims: int, swarm_cfg):
    """{name: [pred (B, L, H, 3) per scene]} and {name: why it is missing}."""
    from predict.registry import get_predictor

    out, missing = {}, {}
    for name in names:
        try:
            pr = get_predictor(name, n_uavs, dims, swarm_cfg=swarm_cfg)
        except (FileNotFoundError, ValueError) as e:
            missing[name] = str(e)
            continue
        H = scenes[0].true_p.shape[2]
        out[name] = [np.asarray(pr.predict_batch(s.es.hist_p, s.es.hist_v, H), float) for s in scenes]
    return out, missing


def metrics(true_w, tx_w, nodes_p, net_cfg, dt_s: float = 0.1) -> dict:
    """P_det on both grids, used power fraction and mean rate for one plan over the runs."""
    r1 = pdet(detected_run(true_w, tx_w, dt_s, 1.0))
    r01 = pdet(detected_run(true_w, tx_w, dt_s, 0.1))
    return {"pdet": r1.p, "pdet_ci95": [r1.lo, r1.hi], "pdet_0p1s": r01.p, "pdet_0p1s_ci95": [r01.lo, r01.hi],
            "runs": r1.n, "power_fraction": float(power_fraction(tx_w, true_w).mean()),
            "rate_mbps": float(network.rate_bps(tx_w, nodes_p, net_cfg).mean() / 1e6)}


def calibrated_lambda(true_w, hat_w, target: float, confidence: float | None) -> float:
    """The largest λ that leaves few enough validation runs detected on the 0.1 s grid.

    A run is detected at λ iff λ > λ*_b = min over nodes and steps of P_true / P̂.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(hat_w > 0, true_w / hat_w, np.inf)
    lam_star = np.sort(ratio.reshape(ratio.shape[0], -1).min(axis=1))
    c = allowed_detections(lam_star.size, target, confidence)
    if c < 0:  # too few runs for the target: below every run's limit
        return float(min(1.0, lam_star[0] * 0.999))
    return float(min(1.0, lam_star[c]))


def headline_one(setup: dict, tn, vn, true_t, true_v, val_true_p, net_cfg, name: str, pt, pv) -> tuple:
    """One predictor's share of run_headline (a task of the sweep): ({allocator: entry}, headline rows,
    frontier rows, {file suffix: margin}). setup: lam, conf, target, v_max_m_s."""
    lam, conf, target = setup["lam"], setup["conf"], setup["target"]
    entries, rows, frontier, margins = {}, [], [], {}
    hat_t, hat_v = safe_power_w(tn, pt), safe_power_w(vn, pv)
    entries["fixed"] = {"lambda": lam, **metrics(true_t, lam * hat_t, tn, net_cfg)}
    lam_c = calibrated_lambda(true_v, hat_v, target, conf)
    entries["fixed_calibrated"] = {"lambda": lam_c, "target": target, **metrics(true_t, lam_c * hat_t, tn, net_cfg)}
    cals = {}
    for key, vmax in (("adaptive", setup["v_max_m_s"]), ("adaptive_margin_only", None)):
        kin = {} if vmax is None or setup.get("turn_rad_s") is None else {
            "turn_rad_s": setup["turn_rad_s"], "quantiles": KIN_QUANTILES, "heading_scales": KIN_HEADING_SCALES}
        cal = cals[key] = Calibrator(pv, val_true_p, vn, predictor=name, v_max_m_s=vmax, vz_max_m_s=0.0, **kin)
        margin = margins["" if key == "adaptive" else "_margin_only"] = cal.margin(target, conf)
        tx = AdaptiveAllocator(margin).transmit_w(pt, tn)
        entries[key] = {"target": target, "confidence": conf, "quantile": margin.quantile,
                        "v_max_m_s": margin.v_max_m_s, "turn_rad_s": margin.turn_rad_s,
                        "heading_rad": margin.heading_rad, "alpha": margin.alpha, "val_runs": margin.n_runs,
                        "radius_h_m_at_1s_5s_10s": [float(margin.radius_h_m[k]) for k in (9, 49, 99)],
                        **metrics(true_t, tx, tn, net_cfg)}
    for key in ("fixed", "fixed_calibrated", "adaptive", "adaptive_margin_only"):
        r = entries[key]
        rows.append([name, key, r.get("lambda", r.get("target")), r["pdet"], *r["pdet_ci95"], r["pdet_0p1s"],
                     r["power_fraction"], r["rate_mbps"]])
    if name in FRONTIER_PREDICTORS:
        for lv in LAMBDA_SWEEP:
            r = metrics(true_t, lv * hat_t, tn, net_cfg)
            frontier.append([name, "fixed", lv, r["pdet"], r["pdet_0p1s"], r["power_fraction"], r["rate_mbps"]])
        for key, cal in cals.items():  # the shape chosen at the headline target; α moves with the target
            shape = cal.best_shape(target)
            for tg in TARGET_SWEEP:
                r = metrics(true_t, AdaptiveAllocator(cal.margin_for(shape, tg, conf)).transmit_w(pt, tn), tn, net_cfg)
                frontier.append([name, key, tg, r["pdet"], r["pdet_0p1s"], r["power_fraction"], r["rate_mbps"]])
    return entries, rows, frontier, margins


def run_headline(args, test: Scene, val: Scene, preds: dict, net_cfg, progress: bool,
                 v_max_m_s: float | None = None, engine: Engine | None = None,
                 turn_rad_s: float | None = None) -> tuple[dict, list, list]:
    """Fixed λ, calibrated fixed λ and the adaptive allocator at N = 25 for every predictor;
    the frontier rows for FRONTIER_PREDICTORS. Returns (summary, headline rows, frontier rows).
    v_max_m_s: the swarm's top speed, the adaptive margins' reach bound (Algorithm 1 never
    changes altitude, so the vertical reach is 0); turn_rad_s: its top turn rate, the kinematic
    bound of the adaptive margins (covert.adaptive; None: none). One engine task per predictor (headline_one),
    merged in the order of `preds`."""
    setup = {"lam": check_lambda(args.lambda_), "conf": args.confidence if args.confidence > 0 else None,
             "target": args.target, "v_max_m_s": v_max_m_s,
             "turn_rad_s": None if getattr(args, "no_kinematic", False) else turn_rad_s}
    n = 25
    tn, vn = test.nodes_p[:, :n], val.nodes_p[:, :n]
    true_t, true_v = safe_power_w(tn, test.true_p), safe_power_w(vn, val.true_p)
    summary: dict = {"fixed": {}, "fixed_calibrated": {}, "adaptive": {}, "adaptive_margin_only": {}}
    rows, frontier = [], []
    shared = (setup, tn, vn, true_t, true_v, val.true_p, net_cfg)
    names = list(preds)
    longest = [i for i, nm in enumerate(names) if nm in FRONTIER_PREDICTORS]  # they also make the frontier rows
    parts = (engine or Engine()).map(headline_one, [(name, *preds[name]) for name in preds], shared=shared,
                                     progress=progress, desc="allocators", first=longest)
    for name, (entries, r, f, margins) in zip(preds, parts):
        for key, entry in entries.items():
            summary[key][name] = entry
        rows += r
        frontier += f
        if args.plots:  # for the central unit: AdaptiveAllocator.from_file(DIR/margin_<name>.json)
            args.plots.mkdir(parents=True, exist_ok=True)
            for suffix, margin in margins.items():
                margin.save(args.plots / f"margin_{name}{suffix}.json")
    summary["reference"] = {"rate_mbps_truly_safe": float(network.rate_bps(true_t, tn, net_cfg).mean() / 1e6),
                            "rate_mbps_pmax": float(network.rate_bps(np.full_like(true_t, 20.0), tn, net_cfg).mean()
                                                    / 1e6)}
    return summary, rows, frontier


def ratios(fixed: dict) -> dict:
    """GKAE's P_det against the others' at the headline λ (None where a figure is missing or 0)."""
    g = fixed.get("gkae", {}).get("pdet")
    out = {}
    for other, key in (("cv", "gkae_over_cv"), ("oracle", "gkae_over_oracle"), ("lstm_ae", "gkae_over_lstm_ae")):
        o = fixed.get(other, {}).get("pdet")
        out[key] = None if g is None or not o else g / o
    if out["gkae_over_lstm_ae"] is not None:
        out["gkae_reduction_vs_lstm_ae"] = 1.0 - out["gkae_over_lstm_ae"]
    return out


def fig5_rows(test: Scene, preds: dict, lam: float) -> list:
    rows = []
    for name, (pt, _) in preds.items():
        for n in N_SWEEP:
            nodes = test.nodes_p[:, :n]
            r = pdet(detected_run(safe_power_w(nodes, test.true_p), lam * safe_power_w(nodes, pt)))
            rows.append([name, n, lam, r.p, r.lo, r.hi])
    return rows


def fig6a_rows(test: Scene, preds: dict) -> list:
    rows = []
    nodes = test.nodes_p[:, :25]
    true_w = safe_power_w(nodes, test.true_p)
    for name, (pt, _) in preds.items():
        hat = safe_power_w(nodes, pt)
        for lam in LAMBDAS_6A:
            for h in range(1, 11):
                r = pdet(detected_run(true_w, lam * hat, horizon_s=float(h)))
                rows.append([name, lam, h, r.p, r.lo, r.hi])
    return rows


def fig6b_cell(v: float, L: int, runs: int, seed: int, sigma: float, lam: float, block_runs: int) -> list:
    """One (V_max, L) cell of Fig. 6b (a task of the sweep): its rows."""
    from link.swarm import SwarmConfig
    from predict.registry import available

    cfg = SwarmConfig(n_uavs=L, dims=3, v_max_m_s=v)
    names = ["oracle"] + [n for n in FIG6B_LEARNED if n in available(L, 3)]
    sc = make_scene(cfg, "test", runs, seed, sigma, n_max=25, engine=Engine(block_runs=block_runs))
    preds, _ = forecasts(names, [sc], L, 3, cfg)
    true_w = safe_power_w(sc.nodes_p, sc.true_p)
    rows = []
    for name, (p,) in preds.items():
        r = pdet(detected_run(true_w, lam * safe_power_w(sc.nodes_p, p)))
        rows.append([L, v, name, lam, r.p, r.lo, r.hi])
    return rows


def fig6b_rows(args, lam: float, progress: bool, engine: Engine | None = None) -> list:
    """P_det against L for several V_max with oracle forecasts (re-simulated at each cell's own
    L and V_max) and the any-L GKAE (FIG6B_LEARNED, wherever its checkpoint is present: at every
    L and speed, including the speeds it was not trained at alone).
    One sweep task per cell, rows in (V_max, L) order."""
    engine = engine or Engine(block_runs=getattr(args, "block_runs", Engine().block_runs))
    cells = [(v, L, min(args.runs, args.fig6b_runs), args.seed, args.sigma, lam, engine.block_runs)
             for v in V_SWEEP for L in L_SWEEP]
    return [r for rows in engine.map(fig6b_cell, cells, progress=progress, desc="Fig 6b cells") for r in rows]


def _save(fig, path) -> None:
    """Lay out, write the PNG and free the figure."""
    import matplotlib.pyplot as plt  # already loaded (Agg) by the plotting function that calls this

    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _csv(path: Path, header, rows) -> None:
    with path.open("w") as f:
        f.write(",".join(header) + "\n")
        for r in rows:
            f.write(",".join(f"{x:.6g}" if isinstance(x, float) else str(x) for x in r) + "\n")


def write_plots(out: Path, headline_rows, frontier, f5=None, f6a=None, f6b=None) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    files = []
    if headline_rows is not None:
        _csv(out / "headline.csv", ["predictor", "allocator", "lambda_or_target", "pdet", "pdet_lo", "pdet_hi",
                                    "pdet_0p1s", "power_fraction", "rate_mbps"], headline_rows)
        _csv(out / "frontier.csv", ["predictor", "allocator", "lambda_or_target", "pdet", "pdet_0p1s",
                                    "power_fraction", "rate_mbps"], frontier)
        fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
        for name in dict.fromkeys(r[0] for r in frontier):
            for alloc, style in (("fixed", "--o"), ("adaptive", "-s"), ("adaptive_margin_only", ":^")):
                front = sorted((r[4], r[5], r[6]) for r in frontier if r[0] == name and r[1] == alloc)
                x = [max(p[0], 1e-3) for p in front]
                ax[0].plot(x, [p[1] for p in front], style, label=f"{name} {alloc}", ms=4)
                ax[1].plot(x, [p[2] for p in front], style, label=f"{name} {alloc}", ms=4)
        for a, yl in zip(ax, ("mean used power fraction (P_tx / truly safe)", "mean rate per node (Mbit/s)")):
            a.set_xscale("log")
            a.axvline(0.01, color="grey", lw=0.8, ls=":")
            a.set_xlabel("P_det (0.1 s grid, held-out runs; 0 drawn at 1e-3)")
            a.set_ylabel(yl)
            a.grid(alpha=0.3)
        ax[0].legend(fontsize=7)
        fig.suptitle("Allocator frontier: fixed λ vs uncertainty-aware margins (L=4, N=25, σ=5 m)")
        _save(fig, out / "frontier.png")
        files += ["headline.csv", "frontier.csv", "frontier.png"]
    if f5:
        _csv(out / "fig5_pdet_vs_nodes.csv", ["predictor", "n_nodes", "lambda", "pdet", "lo", "hi"], f5)
        fig, ax = plt.subplots(figsize=(6, 4))
        for name in dict.fromkeys(r[0] for r in f5):
            pts = [r for r in f5 if r[0] == name]
            ax.errorbar([r[1] for r in pts], [r[3] for r in pts],
                        yerr=[[r[3] - r[4] for r in pts], [r[5] - r[3] for r in pts]], marker="o", capsize=3,
                        label=name)
        ax.set_xlabel("ground nodes N")
        ax.set_ylabel("P_det (1 s grid, 10 s)")
        ax.set_title("Fig. 5: P_det vs N, λ = 0.6")
        ax.legend()
        ax.grid(alpha=0.3)
        _save(fig, out / "fig5_pdet_vs_nodes.png")
        files += ["fig5_pdet_vs_nodes.csv", "fig5_pdet_vs_nodes.png"]
    if f6a:
        _csv(out / "fig6a_pdet_vs_horizon.csv", ["predictor", "lambda", "horizon_s", "pdet", "lo", "hi"], f6a)
        names = list(dict.fromkeys(r[0] for r in f6a))
        fig, axs = plt.subplots(1, len(names), figsize=(4 * len(names), 3.8), squeeze=False)
        for a, name in zip(axs[0], names):
            for lam in LAMBDAS_6A:
                pts = [r for r in f6a if r[0] == name and r[1] == lam]
                a.plot([r[2] for r in pts], [r[3] for r in pts], marker="o", ms=3, label=f"λ={lam}")
            a.set_title(name)
            a.set_xlabel("operation length (s)")
            a.grid(alpha=0.3)
        axs[0][0].set_ylabel("P_det (1 s grid)")
        axs[0][0].legend(fontsize=7)
        fig.suptitle("Fig. 6a: P_det vs horizon (N = 25)")
        _save(fig, out / "fig6a_pdet_vs_horizon.png")
        files += ["fig6a_pdet_vs_horizon.csv", "fig6a_pdet_vs_horizon.png"]
    if f6b:
        _csv(out / "fig6b_pdet_vs_uavs.csv", ["n_uavs", "v_max_m_s", "predictor", "lambda", "pdet", "lo", "hi"], f6b)
        fig, ax = plt.subplots(figsize=(6, 4))
        for name in dict.fromkeys(r[2] for r in f6b):
            for v in V_SWEEP:
                pts = [r for r in f6b if r[1] == v and r[2] == name]
                if pts:
                    ax.plot([r[0] for r in pts], [r[4] for r in pts], marker="o" if name == "oracle" else "*", ls="-" if name == "oracle" else "--",
                            ms=5 if name == "oracle" else 9, label=f"{name}, V_max={v:g} m/s")
        ax.set_xlabel("UAVs L")
        ax.set_ylabel("P_det (1 s grid, 10 s)")
        ax.set_title("Fig. 6b: P_det vs L, λ = 0.6, N = 25")
        ax.legend()
        ax.grid(alpha=0.3)
        _save(fig, out / "fig6b_pdet_vs_uavs.png")
        files += ["fig6b_pdet_vs_uavs.csv", "fig6b_pdet_vs_uavs.png"]
    return files


def run(args) -> int:
    """JSON: {"config", "fixed": {PRED: {"lambda", "pdet", "pdet_ci95", "pdet_0p1s", "power_fraction",
    "rate_mbps", ...}}, "fixed_calibrated": {...}, "adaptive": {PRED: {"target", "pdet", "pdet_ci95",
    "power_fraction", ...}}, "ratios", "missing": {PRED: why}, "reference", "figures"}.
    --workers / --ray-address: the engine (covert.sweep) that makes the scenes and runs the
    per-predictor and per-cell tasks; the results do not depend on it."""
    with Engine.from_args(args) as eng:
        return _run(args, eng)


def _run(args, eng: Engine) -> int:
    from link.swarm import SwarmConfig

    if args.runs < 1 or args.val_runs < 1:
        raise ValueError(f"--runs and --val-runs must be >= 1, got {args.runs} and {args.val_runs}")
    check_lambda(args.lambda_)
    if not 0 < args.target < 1:
        raise ValueError(f"--target must be in (0, 1), got {args.target}")
    if not 0 <= args.confidence < 1:
        raise ValueError(f"--confidence must be in [0, 1), got {args.confidence}")
    from predict.registry import LEARNED, NAMES, available

    if args.predictors == "auto":
        names = list(PREDICTORS)
        if args.figures in ("all", "l4"):
            names += [n for n in LEARNED if n not in names and n in available(4, 3)]
    else:
        names = [n.strip() for n in args.predictors.split(",") if n.strip()]
    if not names:
        raise ValueError("--predictors is empty; give e.g. gkae,lstm_ae,cv,ct,oracle")
    unknown = [n for n in names if n not in NAMES]
    if unknown:
        raise ValueError(f"unknown predictor(s) {unknown}; expected names from {', '.join(NAMES)}")
    progress = not args.no_progress
    t0 = time.time()
    if args.figures == "fig6b":  # the (L, V_max) cells alone: no L = 4 scenes, no headline
        cells = fig6b_rows(args, args.lambda_, progress, engine=eng)
        files = write_plots(args.plots, None, None, f6b=cells) if args.plots else []
        out6 = {"config": {"fig6b_runs": min(args.runs, args.fig6b_runs), "seed": args.seed, "sigma_m": args.sigma,
                           "lambda": args.lambda_, "n_nodes": 25, "figures": "fig6b", **eng.config(),
                           "seconds": round(time.time() - t0, 1)}, "figures": {"fig6b": cells}, "plots": files}
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(out6, indent=1))
        for r in cells:
            print(f"L={r[0]} V_max={r[1]:g} {r[2]:8s} P_det {r[4]:.4f} [{r[5]:.4f}, {r[6]:.4f}]")
        return 0
    cfg = SwarmConfig(n_uavs=4, dims=3)
    test = make_scene(cfg, "test", args.runs, args.seed, args.sigma, progress=progress, engine=eng)
    val = make_scene(cfg, "val", args.val_runs, args.seed, args.sigma, n_max=25, progress=progress, engine=eng)
    raw, missing = forecasts(names, [test, val], 4, 3, cfg)
    preds = {k: tuple(v) for k, v in raw.items()}
    net_cfg = network.NetworkConfig()
    summary, rows, frontier = run_headline(args, test, val, preds, net_cfg, progress, cfg.v_max_m_s, engine=eng,
                                           turn_rad_s=cfg.theta_max_rad / cfg.dt_s)
    f5 = f6a = f6b = None
    if args.figures in ("all", "l4"):
        f5 = fig5_rows(test, preds, args.lambda_)
        f6a = fig6a_rows(test, {k: v for k, v in preds.items() if k in ("gkae", "cv", "oracle")})
    if args.figures == "all":
        f6b = fig6b_rows(args, args.lambda_, progress, engine=eng)
    files = write_plots(args.plots, rows, frontier, f5, f6a, f6b) if args.plots else []
    out = {"config": {"runs": args.runs, "val_runs": args.val_runs, "seed": args.seed, "sigma_m": args.sigma,
                      "n_uavs": 4, "dims": 3, "wrap_heading": True, "n_nodes": 25, "horizon_s": 10.0,
                      "figures": args.figures, "kinematic_bound": not args.no_kinematic, "tracker": test.es.tracker, "network": asdict(net_cfg),
                      "val_seed_skip": VAL_SKIP, **eng.config(), "seconds": round(time.time() - t0, 1)},
           **summary, "ratios": ratios(summary["fixed"]), "missing": missing,
           "figures": {"fig5": f5, "fig6a": f6a, "fig6b": f6b}, "plots": files}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))
    print(f"held-out runs: {args.runs} test, {args.val_runs} validation; L=4 3D wrapped, σ={args.sigma} m; "
          f"N=25; {time.time() - t0:.0f} s")
    print(f"{'predictor':10s} {'allocator':20s} {'λ/target':>8s} {'P_det 1s':>9s} {'95% CI':>15s} "
          f"{'P_det .1s':>9s} {'power':>6s} {'Mbit/s':>7s}")
    for r in rows:
        print(f"{r[0]:10s} {r[1]:20s} {r[2]:8.3f} {r[3]:9.4f} [{r[4]:.4f},{r[5]:.4f}] {r[6]:9.4f} "
              f"{r[7]:6.3f} {r[8]:7.2f}")
    for k, v in out["ratios"].items():
        print(f"{k}: {'n/a' if v is None else f'{v:.3f}'}")
    for k, v in missing.items():
        print(f"missing {k}: {v}")
    return 0
