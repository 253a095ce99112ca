"""One session: a CU over a source into an MCAP log, the summary table and the PNG (what `covert
run`, `demo` and `replay` share).

Everything the session opens (the CU and its publisher, the Foxglove server, the source, the
progress bar, the log) is closed by one `contextlib.ExitStack`, in reverse order of opening, on
every way out. One early stop: covert.cu.commands.RunStopped, raised where the failure happens
(a publish or a log write configured to stop), is caught once here; the log is finished, the
summary printed, then it is raised again with `summary` set (`covert` exits 2 with its line).
"""
from __future__ import annotations

import datetime as _dt
import sys
import time
from contextlib import ExitStack, closing
from pathlib import Path

from covert.cu.commands import RunStopped
from covert.cu.config import CUConfig
from covert.cu.driver import run_loop
from covert.cu.geonodes import GeoNodes, load_nodes_file
from covert.cu.loop import CentralUnit
from covert.cu.margins import check_margin
from covert.cu.publish import check_node_ids
from covert.cu.sinks import FoxgloveSink, McapSink, Sink, SummarySink, summary_record
from covert.cu.summary import SummaryAccumulator, format_table
from covert.types import Nodes
from link.connection import check_connection_string
from link.geodesy import Origin
from link.mcap_io import CONFIG_METADATA, McapRecorder, check_log_path

__all__ = ["RunStopped", "default_log", "make_nodes", "preflight", "run_session", "sigterm_as_interrupt"]


ORIGIN_SAYS = {
    "configured": "--origin, the south-west corner of the area",
    "home_position": "from the vehicle's HOME_POSITION, placed at the centre of the area",
    "gps_global_origin": "from the vehicle's GPS_GLOBAL_ORIGIN (EKF origin), placed at the centre of the area",
    "first_fix": "from the first valid fix, placed at the centre of the area",
}


def make_nodes(cfg: CUConfig) -> Nodes | GeoNodes:
    """The ground nodes: from `cfg.nodes_file` (ENU or lat/lon, covert.cu.geonodes), else uniform."""
    if cfg.nodes_file:
        return load_nodes_file(cfg.nodes_file)
    return Nodes.uniform(cfg.nodes_n, cfg.area_m, cfg.nodes_seed)


def preflight(cfg: CUConfig, nodes: Nodes | GeoNodes, warn=None) -> None:
    """What must hold before any work starts (one-line ValueError / FileNotFoundError otherwise):
    the predictor names, checkpoint and margin files; the signing key files (publishing,
    --vehicle-key) exist and hold a key (`warn(line)` if others can read them); with --publish, the destination is a connection
    string and every node id fits a MAVLink sysid."""
    from predict import registry
    if cfg.predictor not in registry.NAMES:
        raise ValueError(f"unknown predictor {cfg.predictor!r}; expected one of {', '.join(registry.NAMES)}")
    if cfg.fallback_predictor not in registry.PHYSICAL:
        raise ValueError(f"fallback predictor {cfg.fallback_predictor!r} must work for any L: expected one of "
                         f"{', '.join(registry.PHYSICAL)}")
    for c in cfg.checkpoints:
        if not Path(c).is_file():
            raise FileNotFoundError(f"checkpoint {c!r} does not exist")
    check_margin(cfg.margin_file)
    cfg.signing_key(warn)
    cfg.vehicle_signing_key(warn)
    if cfg.publish:
        check_connection_string(cfg.publish)
        try:
            check_node_ids(nodes.ids)
        except ValueError as e:
            raise ValueError(f"--publish: {e}" + (f" (--nodes-file {cfg.nodes_file})" if cfg.nodes_file else "")) from None


def default_log(command: str) -> Path:
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    return Path("logs") / f"{command}-{stamp}.mcap"


def sigterm_as_interrupt() -> None:
    """Let SIGTERM end a run like Ctrl-C: the log is finished and the summary printed."""
    import signal

    def _raise(signum, frame):
        raise KeyboardInterrupt

    try:
        signal.signal(signal.SIGTERM, _raise)
    except ValueError:  # not the main thread (e.g. under a test runner's thread): leave it
        pass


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


def run_session(cfg: CUConfig, source, log_path, *, nodes: Nodes | GeoNodes | None = None,
                run_meta: dict | None = None,
                plot: bool = True, progress_total: int | None = None, quiet: bool = False,
                title: str = "covert central unit", out=print, foxglove=None, warn=None, batch: int = 1,
                pipeline: bool = False) -> dict:
    """Run a CU over `source` into an MCAP log at `log_path`; print the summary; write the PNG.

    source: a Source, or a callable that makes one; it is called once the CU is built (models
    loaded and warmed up), so that no datagram waits in a socket buffer, to be stamped late, while
    the CU starts. Returns the summary dict (with "log", "png", "wall_s" and "speed_x" added).
    Ctrl-C ends the run cleanly: the log is finished and the summary printed.
    foxglove: (host, port) to also serve the topics over the Foxglove WebSocket.

    Origin: the console says where the site origin came from once it is known (`--origin`, or the
    vehicle's HOME_POSITION / GPS_GLOBAL_ORIGIN / first valid fix; a file source's pre-scanned
    home is proposed to the decoder before the first tick). The log's configuration metadata
    (`covert.cu.config`) holds it as `origin` ("lat,lon,alt"), `origin_source` and `cu.origin`: at
    the start for a configured origin, else as soon as the vehicles give it (at the end, with
    `origin` null, if they never do); `/origin` carries it too.
    batch, pipeline: replay only, see covert.cu.driver.run_loop (batched forecasts; tracking in a child
    process).

    Faults: an unwritable `log_path` is a ValueError before anything is built or started. A log
    write that fails mid-run is handled per `cfg.on_sink_error` (covert.cu.sinks.McapSink), a failed
    publish per `cfg.publish_on_error`; "stop" finishes the log, prints the summary and raises
    RunStopped (one line; `covert` exits 2). `warn`: where the loud warnings go (default stderr).
    """
    log_path = check_log_path(log_path)
    nodes = nodes if nodes is not None else make_nodes(cfg)
    preflight(cfg, nodes)  # the commands ran it already, with its warnings; here for other callers
    if isinstance(nodes, Nodes):
        # Use the nodes exactly as /nodes records them (positions rounded to 0.1 mm), so that a
        # replay built from the log allocates from the same positions as the live run.
        nodes = Nodes.from_json(nodes.to_json())
    acc = SummaryAccumulator(cfg.to_dict())
    interrupted = False
    stopped: RunStopped | None = None
    summary: dict = {}
    with ExitStack() as stack:
        if not callable(source):
            stack.callback(source.close)
        cu = CentralUnit.from_config(cfg, nodes)
        stack.callback(cu.close)
        vehicle_key = cfg.vehicle_signing_key()
        if vehicle_key is not None:  # --vehicle-key: only frames signed with it are used
            cu.decoder.require_signed(vehicle_key)
        sinks: list[Sink] = []
        if foxglove is not None:
            fox = FoxgloveSink(*foxglove)
            stack.callback(fox.close)
            sinks.append(fox)
            out(f"covert: Foxglove WebSocket on ws://{foxglove[0]}:{fox.port} (Foxglove's Map panel: /uav/*/fix)")
        if callable(source):
            source = source()
            stack.callback(source.close)
        home = getattr(source, "home", None)  # a file source's pre-scanned HOME_POSITION / GPS_GLOBAL_ORIGIN
        if home is not None and cu.decoder.origin is None:
            cu.decoder.propose_origin(*home)
        progress = stack.enter_context(closing(_Progress(progress_total, title, not quiet)))
        wall0 = time.perf_counter()
        meta_done = cfg.origin_obj is not None

        def metadata(origin: Origin | None, how: str | None) -> dict:
            return {"cu": {**cfg.to_dict(), "origin": str(origin) if origin is not None else cfg.origin},
                    "run": dict(run_meta or {}), "origin": None if origin is None else str(origin),
                    "origin_source": how}

        rec = stack.enter_context(McapRecorder(log_path, metadata=metadata(cfg.origin_obj, "configured")
                                               if meta_done else None))

        def sink_failed(msg: str) -> None:
            cu.counters["sink_errors"] += 1

        mcap = McapSink(rec, cfg.on_sink_error, on_failure=sink_failed, warn=warn)
        sinks[:0] = [mcap, SummarySink(acc)]

        def write_metadata(origin: Origin | None, how: str | None) -> None:
            nonlocal meta_done
            meta_done = True
            try:
                rec.add_metadata(CONFIG_METADATA, metadata(origin, how))
            except OSError as e:
                mcap.failed(e)

        def on_origin(origin: Origin, how: str | None) -> None:
            out(f"covert: origin {origin} ({ORIGIN_SAYS.get(how or '', how)})")
            if not meta_done:
                write_metadata(origin, how)

        def on_notice(line: str) -> None:
            if "WARNING" in line:
                (warn or _stderr)(line)
            else:
                out(line)

        try:
            run_loop(source, cu, sinks, progress=progress, batch=batch, pipeline=pipeline, on_origin=on_origin,
                     on_notice=on_notice)
        except KeyboardInterrupt:
            interrupted = True
        except RunStopped as e:
            stopped = e
        summary = acc.result()
        summary["sim_sent"] = getattr(source, "sim_sent", None)
        summary["source_stats"] = {k: int(v) for k, v in getattr(source, "stats", {}).items()}
        summary["interrupted"] = interrupted
        summary["publish_errors"] = int(cu.counters["publish_errors"])
        summary["sink_errors"] = int(cu.counters["sink_errors"])
        summary["stopped"] = None if stopped is None else stopped.reason
        try:
            if not meta_done:
                write_metadata(None, None)  # the vehicles never gave an origin
            vs = summary.get("vehicle_signing") or {}
            if vs and not vs.get("verified") and summary.get("unauthentic_frames"):
                out(f"covert: WARNING: --vehicle-key: none of the {summary['unauthentic_frames']} frames received "
                    f"was signed with the vehicle key ({vs.get('unsigned', 0)} unsigned, "
                    f"{vs.get('bad_signature', 0)} with another key): is the vehicle's link signing with it?")
            if cu.origin is None and summary.get("ticks"):
                out("covert: WARNING: no origin: the vehicles sent no HOME_POSITION, GPS_GLOBAL_ORIGIN "
                    "or valid fix, so nothing was tracked")
            if acc.t_last is not None:
                sr = summary_record(summary, acc.t_last)
                for s in sinks:
                    s.put(sr)
            try:
                rec.close()  # now, before the table is printed; never raises for a recorder that already failed
            except OSError as e:
                mcap.failed(e)
        except RunStopped as e:
            stopped = stopped or e
    wall = time.perf_counter() - wall0
    summary["stopped"] = None if stopped is None else stopped.reason
    summary["sink_errors"] = int(cu.counters["sink_errors"])
    summary["sinks_dropped"] = [f"mcap log: {mcap.error}"] if mcap.error else []
    summary["log"] = str(log_path)
    summary["wall_s"] = round(wall, 3)
    summary["speed_x"] = round(summary["duration_s"] / wall, 2) if summary.get("duration_s") else None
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
        stopped.summary = summary
        raise stopped
    return summary



def _stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)
