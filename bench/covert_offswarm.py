"""Covertness where the model was not trained: P_det against the *true* paths and used power.

    python bench/covert_offswarm.py [--runs 3] [--seconds 90] [--predictor gkae] [--val-runs 600]
                                    [--margin JSON] [--save-margin JSON] [--plot PNG]

The CU's per-tick chain without the network: simulated truth -> radar model (σ = 5 m, --radar-sigma) ->
KalmanTracker -> predictor (the per-tick `forecast` the live loop uses) -> allocator, every plan
scored against the vehicles' true positions over its 10 s horizon on the 0.1 s grid
(covert.detection). Cases, L = 4 UAVs, 25 uniform nodes per run (drawn from the run's seed):
- swarm: held-out test seeds of the training swarm (predict.data.split_seeds("test"), from the
  500th on);
- circles, figure_eights: link.families on its held-out seeds (from 20500 on; the online
  learner's settings bias_ewma and (two sessions ago) lr were chosen looking at runs 20010-20011
  and test seeds 100-101; lr = 0.05 and jump = 0.25 (fourth session), the window shape's window,
  cold_alpha and noise_sigmas (fifth) at --seed-offset 700, so the table's runs, from 500 on,
  were never tuned on);
- circles_radar, figure_eights_radar: the same runs seen by a radar only (no reported velocity,
  so the tracker must infer it: it lags the manoeuvres);
- stall: a held-out swarm run whose telemetry stops for 15 s from a third of the run on (30 s to
  45 s at --seconds 90) while the UAVs fly on;
- slow (not in the default --cases): the same held-out swarm runs with each UAV reporting at about
  2.7 Hz (log-normally jittered intervals around 3.7 ticks, each UAV at its own phase: the 2015
  APM:Copter tlog's rate), with a row of the fail-safe's fixed freshness rules
  (gap_factor=None) beside the rate-aware default.
Allocators, each inside covert.failsafe.FailSafeAllocator (as the CU runs them; expect_uavs = 4,
vmax 30 m/s): fixed λ = 0.6; adaptive with the offline margin (calibrated here on validation
swarm runs, target 1%, unless --margin); adaptive-online warm-started from the same margin
(covert.online, target 1%), also learning from the tracks only (no reports); and both again from
the CU's default, uncalibrated linear margin (Margin.linear: what `--allocator adaptive` uses
without --margin). The stall case also runs the bare adaptive allocator (no fail-safe).
--online-variants adds rows of the online learner from the default margin with other
OnlineMargin settings (e.g. 'shape=track,cold_alpha=1,noise_sigmas=0': the fourth session's learner,
lr 0.05 and jump 0.25; add 'lr=0.03,jump=0' for the third's); --offline-variants adds the same
from the offline margin (e.g. 'floor=calibrated': the learner before the evidence floor, whose
shape never fell below the calibrated one); --only keeps the allocators
whose names contain one of its ';'-separated substrings; --seed-offset moves every case's runs.
Columns: plans scored, P_det (Wilson 95%), used power fraction (mean min(P_tx, P_true)/P_true,
start-up and blind ticks included, where the nodes are told 0 W), plans issued while blind and
how many of them are detections, and the online α at the end.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from covert.adaptive import AdaptiveAllocator, Margin
from covert.detection import detected_run, pdet, power_fraction
from covert.failsafe import FailSafeAllocator, tick_allocator
from covert.online import OnlineAdaptiveAllocator, OnlineMargin
from covert.power import FixedLambdaAllocator, safe_power_w
from covert.types import Nodes, uniform_nodes_p

DT, H, L = 0.1, 100, 4
T0_NS = 1_700_000_000 * 10**9
PLOT_ALLOCATOR = "adaptive-online, default margin"
STALL_S = 15.0  # from a third of the run on
SLOW_TICKS = 3.7  # slow: each UAV's mean report interval in ticks (2.7 Hz, as the 2015 APM:Copter tlog)


def slow_heard(T: int, seed: int) -> np.ndarray:
    """(T, L) which UAV is heard at which tick (tracking.radar.slow_schedule at SLOW_TICKS)."""
    from tracking.radar import slow_schedule
    return slow_schedule(T, L, np.random.default_rng([seed, 0x51]), SLOW_TICKS)


def calibrated_margin(predictor: str, val_runs: int, target: float = 0.01) -> Margin:
    """The offline margin as `covert reproduce covert` makes it: validation swarm runs only."""
    from covert.calibration import Calibrator
    from covert.reproduce import forecasts, make_scene
    from link.swarm import SwarmConfig

    cfg = SwarmConfig(n_uavs=L)
    val = make_scene(cfg, "val", val_runs, 0, 5.0, n_max=25)
    preds, missing = forecasts([predictor], [val], L, 3, cfg)
    if predictor in missing:
        raise SystemExit(f"predictor {predictor}: {missing[predictor]}")
    cal = Calibrator(preds[predictor][0], val.true_p, val.nodes_p, predictor=predictor, v_max_m_s=cfg.v_max_m_s)
    return cal.margin(target, 0.95)


def truth(case: str, i: int, seconds: float, offset: int = 500):
    n = int(round(seconds / DT)) + H
    case = case.removesuffix("_radar")
    if case in ("swarm", "stall", "slow"):
        from link.swarm import SwarmConfig, init_state, rollout
        from predict.data import split_seeds

        seed = int(split_seeds("test", offset + i + 1, 0)[offset + i])
        cfg = SwarmConfig(n_uavs=L)
        p, v = rollout(cfg, init_state(cfg, [seed]), n)
        return seed, p[0], v[0]
    from link.families import HELD_OUT_SEEDS, family_runs

    seed = HELD_OUT_SEEDS[0] + offset + i
    _, p, v = family_runs(case, n_uavs=L, duration_s=n * DT, dt_s=DT, seed=seed, dims=3)
    return seed, p, v


def simulate(p, v, heard, predictor: str, seed: int, velocity: bool = True, sigma_m: float = 5.0):
    """Per tick (t_ns, tracks, forecast, true safe power (N, H), the radar's reports) and the nodes."""
    from predict.registry import get_predictor
    from tracking.radar import RadarConfig, RadarModel, truth_reports
    from tracking.tracker import KalmanTracker, TrackerConfig

    nodes = Nodes(tuple(range(1, 26)), uniform_nodes_p(25, 500.0, np.random.default_rng([seed, 0xC0FE])))
    radar, tracker = RadarModel(RadarConfig(sigma_m=sigma_m, seed=seed)), KalmanTracker(TrackerConfig(sigma_m=max(sigma_m, 0.5)))
    pred = get_predictor(predictor, n_uavs=L, dims=3)
    out = []
    for i in range(p.shape[0] - H):
        t_ns = T0_NS + i * 10**8
        on = np.broadcast_to(heard[i], (p.shape[1],))  # heard (T,) for every UAV, or (T, L) per UAV
        ids = np.flatnonzero(on)
        reps = truth_reports(t_ns, p[i, ids], v[i, ids] if velocity else np.full_like(v[i, ids], np.nan),
                             sysids=ids + 1) if len(ids) else []
        observed = radar.observe(t_ns, reps)
        tracks = tracker.step(t_ns, observed)
        fc = pred.forecast(tracks, horizon_steps=H, dt_s=DT)
        true_w = safe_power_w(nodes.p_enu_m, np.swapaxes(p[i + 1:i + 1 + H], 0, 1))
        out.append((t_ns, tracks, fc, true_w, observed))
    return out, nodes


def score(ticks, nodes, allocator, reports: bool = True):
    """Per tick: detected (bool), used fraction, blind (bool), online α and learner's miss rate.
    reports: hand the online learner the radar's reports as well as the tracks (as the CU does)."""
    rows = []
    for t_ns, tracks, fc, true_w, observed in ticks:
        plan = tick_allocator(allocator, t_ns, tracks, fc, nodes, observed if reports else None)
        assert plan is not None  # None only without nodes
        det = bool(detected_run(true_w, plan.power_w, DT, 0.1))
        frac = float(power_fraction(plan.power_w, true_w).mean())
        blind = bool(getattr(allocator, "tick_stats", {}).get("blind", False))
        rec = allocator.margin_record(t_ns) if hasattr(allocator, "margin_record") else None
        rows.append((det, frac, blind, None if rec is None else rec["alpha"], None if rec is None else rec["miss_rate"]))
    return rows


def _kwargs(spec: str) -> dict:
    """'lr=0.1,jump=0.2,shape=track' -> {'lr': 0.1, 'jump': 0.2, 'shape': 'track'} (OnlineMargin's keyword
    arguments; count, shape and floor are words, the rest numbers)."""
    out = {}
    for item in filter(None, (x.strip() for x in spec.split(","))):
        k, sep, v = item.partition("=")
        if not sep:
            raise SystemExit(f"--online-variants: expected KEY=VALUE items, got {item!r}")
        out[k.strip()] = v.strip() if k.strip() in ("count", "shape", "floor") else float(v)
    return out


def allocators(margin: Margin, case: str, variants=(), only: str = "", offline_variants=()):
    wrap = lambda a: FailSafeAllocator(a, expect_uavs=L)
    out = _allocators(margin, case, wrap)
    for spec in offline_variants:  # the online learner from the offline margin with other settings
        kw = _kwargs(spec)
        out[f"adaptive-online, offline margin, {spec}"] = (
            lambda kw=kw: wrap(OnlineAdaptiveAllocator(margin, online=OnlineMargin(margin, target=0.01, **kw))))
    for spec in variants:  # the online learner from the default margin with other settings
        kw = _kwargs(spec)
        out[f"adaptive-online, default margin, {spec}"] = (
            lambda kw=kw: wrap(OnlineAdaptiveAllocator(Margin.linear(), online=OnlineMargin(Margin.linear(), **kw))))
    keep = [x.strip() for x in only.split(";") if x.strip()]  # substrings, or '=NAME': that allocator alone
    return {k: v for k, v in out.items()
            if not keep or any(k == x[1:] if x.startswith("=") else x in k for x in keep)}


def _allocators(margin: Margin, case: str, wrap):
    out = {"fixed λ=0.6": lambda: wrap(FixedLambdaAllocator(0.6)),
           "adaptive": lambda: wrap(AdaptiveAllocator(margin)),
           "adaptive-online": lambda: wrap(OnlineAdaptiveAllocator(margin, target=0.01)),
           "adaptive-online, tracks only": lambda: wrap(OnlineAdaptiveAllocator(margin, target=0.01)),
           "adaptive, default margin": lambda: wrap(AdaptiveAllocator(Margin.linear())),
           "adaptive-online, default margin": lambda: wrap(OnlineAdaptiveAllocator(Margin.linear(), target=0.01))}
    if case == "stall":
        out["adaptive, no fail-safe"] = lambda: AdaptiveAllocator(margin)
    if case == "slow":  # the fail-safe's fixed freshness rules (0.5 s stale, 1 s blind), as before rate-aware freshness
        out["adaptive-online, fixed freshness"] = lambda: FailSafeAllocator(OnlineAdaptiveAllocator(margin, target=0.01),
                                                                            expect_uavs=L, gap_factor=None)
    return out


def plot(path: Path, rows, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(len(rows)) * DT
    alpha = np.array([r[3] for r in rows], float)
    det = np.array([r[0] for r in rows], float)
    own = np.array([np.nan if r[4] is None else r[4] for r in rows], float)
    fig, ax = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    ax[0].plot(t, alpha)
    ax[0].set_ylabel("online α (margin scale)")
    ax[0].set_title(title)
    ax[1].plot(t, np.cumsum(det) / np.arange(1, len(det) + 1), label="running P_det vs true paths")
    ax[1].plot(t, own, label="learner's own miss rate (vs later reports)")
    ax[1].axhline(0.01, color="k", ls="--", lw=0.8, label="target 1%")
    ax[1].set_ylim(0, 0.1)
    ax[1].set_xlabel("time (s)")
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3, help="runs per case (default 3)")
    ap.add_argument("--seconds", type=float, default=90.0, help="plans per run: this many seconds at 10 Hz")
    ap.add_argument("--predictor", default="gkae")
    ap.add_argument("--val-runs", type=int, default=600, help="validation swarm runs for the offline margin")
    ap.add_argument("--margin", default=None,
                    help="use this offline margin instead: a JSON file, or 'shipped' (the CU's default margin as the "
                         "CU loads it: covert.cu.margins.load_margin, 3D reach at >= 30 m/s, no kinematic bound); "
                         "needed for --predictor guard")
    ap.add_argument("--save-margin", type=Path, default=None, help="write the calibrated margin here")
    ap.add_argument("--cases", default="swarm,circles,figure_eights,circles_radar,figure_eights_radar,stall")
    ap.add_argument("--plot", type=Path, default=None, help="PNG of the online margin (from the default margin) and running P_det "
                                                             "over the first figure_eights(_radar) run (or the first case's)")
    ap.add_argument("--seed-offset", type=int, default=500,
                    help="first run of each case's held-out seeds (default 500: the table; tune elsewhere)")
    ap.add_argument("--online-variants", default="",
                    help="';'-separated OnlineMargin settings to add, e.g. 'lr=0.1,jump=0.2;lr=0.05'")
    ap.add_argument("--offline-variants", default="",
                    help="';'-separated OnlineMargin settings from the offline margin, e.g. 'floor=calibrated'")
    ap.add_argument("--radar-sigma", type=float, default=5.0,
                    help="the radar model's position noise σ (m; default 5, the CU's default stand-in; 0: the reports "
                         "are the true positions, as `covert run --radar-sigma 0` passes an autopilot's)")
    ap.add_argument("--only", default="", help="';'-separated substrings: run only the allocators naming one "
                                                "('=NAME': the allocator of exactly that name, e.g. '=adaptive-online', "
                                                "the CU default)")
    args = ap.parse_args()
    if args.runs < 1 or args.seconds < 20:
        ap.error("--runs must be >= 1 and --seconds >= 20")
    import torch
    torch.set_num_threads(1)
    c0 = time.perf_counter()
    if args.margin == "shipped":
        from covert.cu.margins import load_margin
        margin = load_margin("shipped", dt_s=DT, horizon_steps=H, vmax_m_s=30.0, warn=lambda _line: None)
    elif args.margin:
        margin = Margin.load(args.margin)
    elif args.predictor == "guard":
        raise SystemExit("--predictor guard needs --margin (a JSON file or 'shipped'): the guard has no batch "
                         "forecast for the bench to calibrate a margin on")
    else:
        margin = calibrated_margin(args.predictor, args.val_runs)
    if args.save_margin:
        margin.save(args.save_margin)
    print(f"offline margin: α {margin.alpha:.3g}, q {margin.quantile}, {margin.n_runs} runs, "
          f"v_max {margin.v_max_m_s}; r_h at 1/5/10 s {margin.radius_h_m[[9, 49, 99]].round(1).tolist()} m "
          f"({time.perf_counter() - c0:.0f} s)", flush=True)
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    print(f"\n{args.predictor}, L = {L}, N = 25, radar σ {args.radar_sigma:g} m, {args.runs} runs x {args.seconds:g} s per case; "
          f"P_det vs true paths, "
          f"0.1 s grid\n")
    print("| case | allocator | plans | P_det [95% CI] | used power | blind plans | blind detections | online α |")
    print("|---|---|---|---|---|---|---|---|")
    plot_rows = None
    plot_case = next((c for c in ("figure_eights_radar", "figure_eights") if c in cases), cases[0])
    for case in cases:
        res: dict[str, list] = {}
        alphas: dict[str, list] = {}
        for i in range(args.runs):
            seed, p, v = truth(case, i, args.seconds, args.seed_offset)
            heard = np.ones(p.shape[0], bool)
            if case == "stall":
                k0 = int(round(args.seconds / 3 / DT))
                heard[k0:k0 + int(round(STALL_S / DT))] = False
            elif case == "slow":
                heard = slow_heard(p.shape[0], seed)
            ticks, nodes = simulate(p, v, heard, args.predictor, seed, velocity=not case.endswith("_radar"),
                                    sigma_m=args.radar_sigma)
            variants = [x for x in args.online_variants.split(";") if x.strip()]
            offline = [x for x in args.offline_variants.split(";") if x.strip()]
            for name, make in allocators(margin, case, variants, args.only, offline).items():
                rows = score(ticks, nodes, make(), reports="tracks only" not in name)
                res.setdefault(name, []).extend(rows)
                alphas.setdefault(name, []).append(rows[-1][3])
                if name == PLOT_ALLOCATOR and case == plot_case and i == 0:
                    plot_rows = (rows, f"{case} run {i} (seed {seed}), {args.predictor}, {name}")
        for name, rows in res.items():
            r = pdet([x[0] for x in rows])
            frac = np.mean([x[1] for x in rows])
            blind = [x for x in rows if x[2]]
            a = [x for x in alphas[name] if x is not None]
            a_txt = f"{np.mean(a):.2f}" if a else "-"
            print(f"| {case} | {name} | {r.n} | {r.p:.3f} [{r.lo:.3f}, {r.hi:.3f}] | {frac:.3f} | {len(blind)} | "
                  f"{sum(x[0] for x in blind)} | {a_txt} |", flush=True)
    if args.plot and plot_rows is not None:
        plot(args.plot, *plot_rows)
        print(f"\nwrote {args.plot}")
    print(f"\n({time.perf_counter() - c0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
