"""`covert run`: the central unit against any MAVLink stream (the swarm, SITL, a router).

Also home of what `demo` and `replay` share: the CU options (`add_cu_arguments`), the
configuration from defaults < TOML < flags (`config_from_args`), and `run_session`, which runs a
CU over a source into a log and prints the summary table and the PNG.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import sys
import time
from pathlib import Path

from covert.cu.cli import CliError
from covert.cu.config import ALLOCATORS, ON_ERROR, CUConfig, load_toml
from covert.cu.loop import CentralUnit, RunStopped, run_loop
from covert.cu.sinks import McapSink, SinkFailed, SummarySink, nodes_record, summary_record
from covert.cu.summary import SummaryAccumulator, format_table
from link.mcap_io import McapRecorder, check_log_path

NAME = "run"
HELP = "the central unit against any MAVLink stream: track, forecast, allocate, publish, record to MCAP"

# flag -> CUConfig field (flags default to None so that a TOML file can sit under them)
_FLAG_FIELDS = {
    "rate": "rate_hz", "horizon_steps": "horizon_steps", "speedup": "time_scale", "origin": "origin",
    "dims": "dims", "radar_sigma": "radar_sigma_m", "radar_p_detect": "radar_p_detect",
    "radar_seed": "radar_seed", "predictor": "predictor", "checkpoints": "checkpoints", "fallback_predictor": "fallback_predictor",
    "allocator": "allocator", "lambda_": "lambda_", "margin": "margin_file", "nodes": "nodes_n",
    "node_seed": "nodes_seed", "nodes_file": "nodes_file", "publish": "publish", "key": "key",
    "on_log_error": "on_sink_error", "on_publish_error": "publish_on_error",
}


def add_cu_arguments(parser: argparse.ArgumentParser, publish_help: str | None = None) -> None:
    """The pipeline options shared by run and demo (defaults: CUConfig, i.e. Table III)."""
    d = CUConfig()
    g = parser.add_argument_group("central unit")
    g.add_argument("--log", default=None, metavar="PATH",
                   help="the MCAP log to write (default logs/<command>-<UTC time>.mcap); a PNG goes next to it")
    g.add_argument("--config", default=None, metavar="TOML", help="configuration file ([cu] table; flags win)")
    g.add_argument("--predictor", default=None, help=f"forecaster (default {d.predictor}); gkae, gkae_paper, "
                   "gkae_positions, rnn, gru, lstm, bilstm, lstm_ae, cv, ct, oracle")
    g.add_argument("--checkpoint", dest="checkpoints", action="append", default=None, metavar="PT",
                   help="a checkpoint of the predictor for its L (repeatable; before the shipped ones)")
    g.add_argument("--fallback-predictor", default=None,
                   help=f"serves any number of UAVs the predictor has no checkpoint for (default {d.fallback_predictor})")
    g.add_argument("--lambda", dest="lambda_", type=float, default=None, metavar="X",
                   help=f"descaling factor of the fixed allocator, in (0, 1] (default {d.lambda_})")
    g.add_argument("--allocator", choices=ALLOCATORS, default=None, help=f"power allocator (default {d.allocator})")
    g.add_argument("--margin", default=None, metavar="JSON",
                   help="calibrated margin of the adaptive allocator (covert.adaptive.Margin; default its linear margin)")
    nodes = g.add_mutually_exclusive_group()
    nodes.add_argument("--nodes", type=int, default=None, metavar="N",
                       help=f"N ground nodes uniform over the area (default {d.nodes_n})")
    nodes.add_argument("--nodes-file", default=None, metavar="CSV", help="ground nodes from a CSV: id,e_m,n_m[,u_m]")
    g.add_argument("--node-seed", type=int, default=None, help="seed of the uniform nodes (default 0)")
    g.add_argument("--origin", default=None, metavar="LAT,LON,ALT",
                   help=f"site origin (default {d.origin}); write --origin=LAT,... when LAT is negative")
    g.add_argument("--publish", default=None, metavar="CONN",
                   help=publish_help or "send the power plans to udpout:HOST:PORT (default: do not publish)")
    g.add_argument("--key", default=None, metavar="FILE|PASSPHRASE", help="MAVLink2 signing key for published plans")
    g.add_argument("--on-log-error", choices=ON_ERROR, default=None,
                   help=f"a log write fails mid-run (disk full): stop cleanly with exit status 2, or continue "
                        f"without the log, warning loudly (default {d.on_sink_error})")
    g.add_argument("--on-publish-error", choices=ON_ERROR, default=None,
                   help=f"sending power limits fails (destination unreachable): continue, warning loudly and "
                        f"counting, or stop cleanly with exit status 2 (default {d.publish_on_error})")
    g.add_argument("--rate", type=float, default=None, metavar="HZ", help=f"ticks per second (default {d.rate_hz:g})")
    g.add_argument("--horizon-steps", type=int, default=None, help=f"forecast steps (default {d.horizon_steps})")
    g.add_argument("--dims", type=int, choices=(2, 3), default=None, help=f"2D or 3D predictors (default {d.dims})")
    g.add_argument("--radar-sigma", type=float, default=None, metavar="M",
                   help=f"radar stand-in position noise, m (default {d.radar_sigma_m:g}; 0 = pass through)")
    g.add_argument("--radar-p-detect", type=float, default=None, help="radar detection probability (default 1)")
    g.add_argument("--radar-seed", type=int, default=None, help="radar noise seed (default 0)")
    g.add_argument("--foxglove", default=None, metavar="[HOST:]PORT",
                   help="also serve the topics live over the Foxglove WebSocket (e.g. 8765; needs the 'live' extra)")
    g.add_argument("--no-plot", action="store_true", help="do not write the PNG")
    g.add_argument("--quiet", action="store_true", help="no progress bar")


def config_from_args(args, **override) -> CUConfig:
    """CUConfig from defaults, then `--config` TOML, then the flags given, then `override`."""
    values: dict = {}
    if getattr(args, "config", None):
        values.update(load_toml(args.config))
    for flag, fld in _FLAG_FIELDS.items():
        v = getattr(args, flag, None)
        if v is not None:
            values[fld] = v
    if values.get("nodes_file"):
        values.pop("nodes_n", None)
    values.update(override)
    return CUConfig.from_dict(values)


def make_nodes(cfg: CUConfig):
    from covert.types import Nodes
    if cfg.nodes_file:
        return Nodes.from_csv(cfg.nodes_file)
    return Nodes.uniform(cfg.nodes_n, cfg.area_m, cfg.nodes_seed)


def default_log(command: str) -> Path:
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    return Path("logs") / f"{command}-{stamp}.mcap"


class _Progress:
    def __init__(self, total_ticks: int | None, desc: str, enabled: bool):
        self.bar = None
        if enabled and sys.stderr.isatty():  # a bar in a log file is only noise
            from tqdm import tqdm
            self.bar = tqdm(total=total_ticks, unit="tick", desc=desc, leave=False, file=sys.stderr)

    def __call__(self, tick) -> None:
        if self.bar is not None:
            self.bar.update(1)
            if tick.index % 10 == 0:
                self.bar.set_postfix(tracks=tick.stats["tracks"], pred=tick.predictor or "-")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def foxglove_address(text: str | None):
    """'[HOST:]PORT' -> (host, port), or None."""
    if not text:
        return None
    host, _, port = str(text).rpartition(":")
    if not port.isdigit() or not 0 <= int(port) < 65536:
        raise ValueError(f"--foxglove {text!r}: expected [HOST:]PORT such as 8765 or 0.0.0.0:8765")
    return host or "127.0.0.1", int(port)


class SessionStopped(CliError, ValueError):  # ValueError too: `python -m covert.cu.cli` has its own CliError
    """The run stopped early as configured (a failed log write with on_sink_error "stop", a failed
    publish with publish_on_error "stop"): the message is one line; `summary` is what was printed."""

    def __init__(self, message: str, summary: dict | None = None):
        super().__init__(message)
        self.summary = summary or {}


def run_session(cfg: CUConfig, source, log_path, *, nodes=None, run_meta: dict | None = None, plot: bool = True,
                progress_total: int | None = None, quiet: bool = False, title: str = "covert central unit",
                out=print, foxglove=None, warn=None, batch: int = 1,
                pipeline: bool = False) -> dict:
    """Run a CU over `source` into an MCAP log at `log_path`; print the summary; write the PNG.

    source: a Source, or a callable that makes one; it is called once the CU is built (models
    loaded and warmed up), so that no datagram waits in a socket buffer, to be stamped late, while
    the CU starts. Returns the summary dict (with "log", "png", "wall_s", "speed_x" and "missing_stages" added).
    Ctrl-C ends the run cleanly: the log is finished and the summary printed.
    foxglove: (host, port) to also serve the topics over the Foxglove WebSocket.
    batch, pipeline: replay only, see covert.cu.loop.run_loop (batched forecasts; tracking in a child
    process).

    Faults: an unwritable `log_path` is a ValueError before anything is built or started. A log
    write that fails mid-run is handled per `cfg.on_sink_error` (covert.cu.sinks.McapSink), a failed
    publish per `cfg.publish_on_error`; "stop" closes everything that can be closed, prints the
    summary and raises SessionStopped (one line; `covert` exits 2). `warn`: where the loud
    warnings go (default stderr).
    """
    log_path = check_log_path(log_path)
    nodes = nodes if nodes is not None else make_nodes(cfg)
    # Use the nodes exactly as /nodes records them (positions rounded to 0.1 mm), so that a replay
    # built from the log allocates from the same positions as the live run.
    nodes = type(nodes).from_json(nodes.to_json())
    cu = CentralUnit.from_config(cfg, nodes)
    for m in cu.missing:
        out(f"covert: stage not built in this checkout, skipped: {m}")
    acc = SummaryAccumulator(cfg.to_dict())
    interrupted = False
    stopped: str | None = None
    fox = None
    try:
        if foxglove is not None:
            from covert.cu.sinks import FoxgloveSink
            fox = FoxgloveSink(*foxglove)
            out(f"covert: Foxglove WebSocket on ws://{foxglove[0]}:{fox.port} (Foxglove's Map panel: /uav/*/fix)")
        if callable(source):
            source = source()
    except BaseException:
        if fox is not None:
            fox.close()
        if not callable(source):
            source.close()
        cu.close()
        raise
    progress = _Progress(progress_total, title, not quiet)
    wall0 = time.perf_counter()
    meta = {"cu": cfg.to_dict(), "run": dict(run_meta or {}), "missing_stages": cu.missing}
    try:
        rec = McapRecorder(log_path, metadata=meta)
    except BaseException:
        for c in (progress, source, cu) + ((fox,) if fox is not None else ()):
            c.close()
        raise

    def sink_failed(msg: str) -> None:
        cu.counters["sink_errors"] += 1

    mcap = McapSink(rec, cfg.on_sink_error, on_failure=sink_failed, warn=warn)
    summary: dict = {}
    try:
        sinks = [mcap, SummarySink(acc)] + ([fox] if fox is not None else [])
        started = {"done": False}

        class _NodesFirst:  # /nodes once, just before the first tick's records
            def write(self, tick):
                if not started["done"]:
                    started["done"] = True
                    r = nodes_record(nodes, tick.t_ns - 1)
                    for s in sinks:
                        s.put(r)

        try:
            run_loop(source, cu, [_NodesFirst(), *sinks], progress=progress, batch=batch,
                     pipeline=pipeline)
        except KeyboardInterrupt:
            interrupted = True
        except SinkFailed as e:
            stopped = str(e)
        except RunStopped as e:
            stopped = f"stopped: {e} (--on-publish-error stop)"
        summary = acc.result()
        summary["sim_sent"] = getattr(source, "sim_sent", None)
        summary["source_stats"] = {k: int(v) for k, v in getattr(source, "stats", {}).items()}
        summary["interrupted"] = interrupted
        summary["publish_errors"] = int(cu.counters["publish_errors"])
        summary["sink_errors"] = int(cu.counters["sink_errors"])
        summary["stopped"] = stopped
        if acc.t_last is not None:
            sr = summary_record(summary, acc.t_last)
            try:
                for s in sinks:
                    s.put(sr)
            except SinkFailed as e:
                stopped = stopped or str(e)
    finally:
        progress.close()
        try:
            rec.close()  # never raises for a recorder that already failed; at most once otherwise
        except OSError as e:
            try:
                mcap.failed(e)
            except SinkFailed as e2:
                stopped = stopped or str(e2)
        if fox is not None:
            fox.close()
        source.close()
        cu.close()
    wall = time.perf_counter() - wall0
    summary["stopped"] = stopped
    summary["sink_errors"] = int(cu.counters["sink_errors"])
    summary["sinks_dropped"] = [f"mcap log: {mcap.error}"] if mcap.error else []
    summary["log"] = str(log_path)
    summary["wall_s"] = round(wall, 3)
    summary["speed_x"] = round(summary["duration_s"] / wall, 2) if summary.get("duration_s") else None
    summary["missing_stages"] = cu.missing
    png = None
    if plot and acc.t_first is not None and stopped is None:
        from covert.cu.plots import plot_run  # matplotlib only when a plot is made
        try:
            png = plot_run(acc, log_path.with_suffix(".png"), title=f"{title}: {log_path.name}", area_m=cfg.area_m)
        except OSError as e:  # the disk that failed the log may fail the picture too: say so, carry on
            out(f"covert: WARNING: could not write the plot: {e.strerror or e}")
    summary["png"] = None if png is None else str(png)
    out(format_table(summary, title=f"{title}: summary"))
    out(f"log: {log_path}" + (f" (INCOMPLETE: {mcap.error}; salvage it with `covert recover`)" if mcap.error else "")
        + (f"   plot: {png}" if png else ""))
    if stopped is not None:
        raise SessionStopped(stopped, summary)
    return summary


def sigterm_as_interrupt() -> None:
    """Let SIGTERM end a run like Ctrl-C: the log is finished and the summary printed."""
    import signal

    def _raise(signum, frame):
        raise KeyboardInterrupt

    try:
        signal.signal(signal.SIGTERM, _raise)
    except ValueError:  # not the main thread (e.g. under a test runner's thread): leave it
        pass


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--source", default="udpin:0.0.0.0:14550", metavar="CONN",
                        help="MAVLink connection string to listen to (default udpin:0.0.0.0:14550)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S seconds of the source clock, counted from the first datagram "
                             "(default: run until Ctrl-C)")
    parser.add_argument("--speedup", type=float, default=None,
                        help="the source runs this many times faster than real time (an accelerated sim; default 1)")
    parser.add_argument("--truth-in", default=None, metavar="HOST:PORT",
                        help="listen for the simulation's truth JSON (covert sim --truth-out) and record it on /truth")
    add_cu_arguments(parser)


def run(args) -> int:
    from covert.cu.sources import TruthListener, UdpMavlinkSource
    from link.connection import check_connection_string

    check_connection_string(args.source)
    sigterm_as_interrupt()
    if args.duration is not None and not args.duration > 0:
        raise ValueError(f"--duration must be > 0 seconds, got {args.duration}")
    cfg = config_from_args(args)
    nodes = make_nodes(cfg)
    log = check_log_path(Path(args.log) if args.log else default_log("run"))  # before anything runs

    def make_source():
        if args.source.lower().endswith(".tlog"):  # a recorded stream: its own clock, as fast as possible
            from covert.cu.sources import TlogSource
            return TlogSource(args.source, cfg.rate_hz)
        truth = TruthListener(args.truth_in) if args.truth_in else None
        try:  # the clock starts with the stream: --duration counts from the first datagram
            return UdpMavlinkSource(args.source, cfg.rate_hz, cfg.time_scale, args.duration, truth=truth,
                                    wait_first_s=float("inf"))
        except BaseException:
            if truth is not None:
                truth.close()
            raise

    print(f"covert run: waiting for MAVLink on {args.source}; {cfg.rate_hz:g} Hz, predictor {cfg.predictor}, "
          f"{len(nodes)} nodes, log {log}" + (f", publishing to {cfg.publish}" if cfg.publish else ""), flush=True)
    total = int(args.duration * cfg.rate_hz) if args.duration else None
    run_session(cfg, make_source, log, nodes=nodes, run_meta={"command": "run", "source": args.source},
                plot=not args.no_plot, progress_total=total, quiet=args.quiet, title="covert run",
                foxglove=foxglove_address(args.foxglove))
    return 0
