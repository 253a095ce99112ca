"""`covert evaluate LOG --json OUT --plots DIR`: P_det and forecast error from a log alone.

What the figures are scored against is said on the console and in the JSON (`reference`,
`reference_note`): the simulated `/truth` when the log has it; else the vehicles' own reports,
i.e. the raw fixes the CU decoded (`/uav/<sysid>/fix`, or, in a log without them, the positions
re-decoded from its `/mavlink/in` datagrams), never the CU's own tracks (which would understate
every error: they are what the forecasts were made from). Only a log with neither falls back to
the tracks, and says so.

The figures come from `covert.cu.summary.SummaryAccumulator` fed the log in the order it was
written: the same code and the same records as the live summary, which is in the log as
`/cu/summary`; the command says whether the two agree. Outputs (`--json`, `--plots`) are checked
before the log is read: a bad one is one line and exit 2.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import struct
import tempfile
from pathlib import Path

from covert.cu.commands import CliError, check_writable_file
from covert.cu.summary import SummaryAccumulator, format_table, is_fix_topic
from link.mcap_io import read_log, read_metadata, require_cu_log

NAME = "evaluate"
HELP = "offline P_det, forecast and tracking error from a log, as a table, JSON and plots"

COMPARED = ("frames_in", "ticks", "uavs_tracked", "tracking_rmse_m", "eps_mean_m2", "forecast_ticks", "pdet",
            "pdet_1s", "pdet_ticks", "power_fraction", "latency_p50_ms", "latency_p99_ms", "predictor_ticks",
            "reference")


def log_topics(path) -> set[str]:
    """The topics a finished log holds (from its summary section; a log without one is scanned)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except (McapError, struct.error, EOFError, OSError, ValueError):  # torn or foreign: read_log says what
            summary = None
    if summary is not None and summary.channels:
        return {c.topic for c in summary.channels.values()}
    return {m.topic for m in read_log(path, order="file")}


def evaluate_log(path, warmup_s: float = 5.0) -> tuple[dict, dict | None, SummaryAccumulator]:
    """(summary computed from the log, the live summary recorded in it or None, the accumulator)."""
    meta = read_metadata(path)
    topics = require_cu_log(path, log_topics(path))  # another tool's MCAP: one line, not an empty summary
    reports_from = "fix" if any(is_fix_topic(t) for t in topics) or "/mavlink/in" not in topics else "mavlink"
    acc = SummaryAccumulator(meta.get("cu", {}), warmup_s=warmup_s, reports_from=reports_from)
    live = None
    for m in read_log(path, order="file"):
        if m.topic == "/cu/summary":
            live = m.data
        acc.add(m.topic, m.t_ns, m.data)
    res = acc.result()
    res["reports_from"] = None if res["reference"] != "reports" else (
        "/uav/<sysid>/fix" if reports_from == "fix" else "/mavlink/in, re-decoded")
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


def check_json_out(path) -> Path:
    """A file the JSON can be written to (its folder is made); CliError in one line if not."""
    return check_writable_file(path, "--json")


def check_plots_dir(path) -> Path:
    """A folder the plots can be written into (made if missing); CliError in one line if not."""
    p = Path(path)
    try:
        if p.exists() and not p.is_dir():
            raise NotADirectoryError(20, "it exists and is not a folder")
        p.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=p, prefix=".covert-evaluate-", suffix=".probe")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise CliError(f"--plots {str(p)!r}: cannot write plots there ({e.strerror or e}); expected a folder") from None
    return p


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
    ax.set_title(f"forecast error against horizon (vs {res.get('reference_note')})", fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def run(args) -> int:
    if not Path(args.log).is_file():
        raise FileNotFoundError(f"no log at {args.log!r}")
    if not (math.isfinite(args.warmup) and args.warmup >= 0):
        raise CliError(f"--warmup {args.warmup}: expected seconds >= 0")
    json_out = check_json_out(args.json) if args.json else None
    plots = check_plots_dir(args.plots) if args.plots else None
    res, live, acc = evaluate_log(args.log, args.warmup)
    print(format_table(res, title=f"covert evaluate: {args.log}"))
    how = f" ({res['reports_from']})" if res.get("reports_from") else ""
    print(f"scored against {res['reference_note']}{how}")
    agree = None
    if live is not None:
        diff = differences(res, live)
        agree = not diff
        print("agrees with the live summary recorded in the log" if agree else
              "DIFFERS from the live summary recorded in the log: " + "; ".join(diff)
              + (f" (--warmup {args.warmup:g} s here, the live run's 5 s)" if args.warmup != 5.0 else ""))
    if json_out is not None:
        try:
            json_out.write_text(json.dumps({"summary": res, "live_summary": live, "agrees_with_live": agree}, indent=2))
        except OSError as e:
            raise CliError(f"--json {str(json_out)!r}: writing failed ({e.strerror or e})") from None
        print(f"json: {json_out}")
    if plots is not None:
        from covert.cu.plots import plot_run
        stem = Path(args.log).stem
        try:
            plot_run(acc, plots / f"{stem}_trajectories.png", title=f"covert evaluate: {Path(args.log).name}",
                     area_m=float(acc.cfg.get("area_m", 500.0)))
            _plot_error_by_step(res, plots / f"{stem}_error_by_horizon.png", 1.0 / float(acc.cfg.get("rate_hz", 10.0)))
        except OSError as e:
            raise CliError(f"--plots {str(plots)!r}: writing failed ({e.strerror or e})") from None
        print(f"plots: {plots}")
    return 0
