"""`covert evaluate LOG --json OUT --plots DIR`: P_det and forecast error from a log alone.

Forecasts and plans are scored against `/truth` when the log has it, else against the log's
later `/tracks`. The figures come from `covert.cu.summary.SummaryAccumulator` fed the log in the
order it was written: the same code and the same records as the live summary, which is in the
log as `/cu/summary`; the command says whether the two agree.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from covert.cu.summary import SummaryAccumulator, format_table
from link.mcap_io import read_log, read_metadata

NAME = "evaluate"
HELP = "offline P_det, forecast and tracking error from a log, as a table, JSON and plots"

COMPARED = ("frames_in", "ticks", "uavs_tracked", "tracking_rmse_m", "eps_mean_m2", "forecast_ticks", "pdet",
            "pdet_1s", "pdet_ticks", "power_fraction", "latency_p50_ms", "latency_p99_ms", "predictor_ticks")


def evaluate_log(path, warmup_s: float = 5.0) -> tuple[dict, dict | None, SummaryAccumulator]:
    """(summary computed from the log, the live summary recorded in it or None, the accumulator)."""
    meta = read_metadata(path)
    acc = SummaryAccumulator(meta.get("cu", {}), warmup_s=warmup_s)
    live = None
    for m in read_log(path, order="file"):
        if m.topic == "/cu/summary":
            live = m.data
        acc.add(m.topic, m.t_ns, m.data)
    res = acc.result()
    if live is not None:  # what only the live source knew: the sender's count, late ticks
        res["sim_sent"] = live.get("sim_sent")
        res["source_stats"] = live.get("source_stats")
    return res, live, acc


def differences(a: dict, b: dict, rel: float = 1e-9) -> list[str]:
    """Fields of COMPARED that differ between two summaries (floats within `rel`)."""
    out = []
    for k in COMPARED:
        x, y = a.get(k), b.get(k)
        if isinstance(x, float) and isinstance(y, float):
            if not math.isclose(x, y, rel_tol=rel, abs_tol=1e-12):
                out.append(f"{k}: {x} vs {y}")
        elif x != y:
            out.append(f"{k}: {x} vs {y}")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG", help="a finished MCAP log")
    parser.add_argument("--json", default=None, metavar="OUT", help="write the figures as JSON")
    parser.add_argument("--plots", default=None, metavar="DIR", help="write PNG plots into DIR")
    parser.add_argument("--warmup", type=float, default=5.0, help="seconds of tracks not scored at the start (default 5)")


def _plot_error_by_step(res: dict, path: Path, dt_s: float) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    e = res.get("eps_by_step_m2")
    if not e:
        return
    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    ax.plot([(k + 1) * dt_s for k in range(len(e))], e)
    ax.set_xlabel("forecast horizon Δt (s)")
    ax.set_ylabel(f"mean squared error vs {res.get('reference')} (m²)")
    ax.set_title("forecast error against horizon")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def run(args) -> int:
    if not Path(args.log).is_file():
        raise FileNotFoundError(f"no log at {args.log!r}")
    res, live, acc = evaluate_log(args.log, args.warmup)
    print(format_table(res, title=f"covert evaluate: {args.log}"))
    agree = None
    if live is not None:
        diff = differences(res, live)
        agree = not diff
        print("agrees with the live summary recorded in the log" if agree else
              "DIFFERS from the live summary recorded in the log: " + "; ".join(diff))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"summary": res, "live_summary": live, "agrees_with_live": agree},
                                              indent=2))
        print(f"json: {args.json}")
    if args.plots:
        from covert.cu.plots import plot_run
        d = Path(args.plots)
        d.mkdir(parents=True, exist_ok=True)
        stem = Path(args.log).stem
        plot_run(acc, d / f"{stem}_trajectories.png", title=f"covert evaluate: {Path(args.log).name}",
                 area_m=float(acc.cfg.get("area_m", 500.0)))
        _plot_error_by_step(res, d / f"{stem}_error_by_horizon.png", 1.0 / float(acc.cfg.get("rate_hz", 10.0)))
        print(f"plots: {d}")
    return 0
