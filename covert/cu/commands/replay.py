"""`covert replay LOG --log OUT`: re-run the pipeline from a log's `/mavlink/in`, on the log's clock.

The configuration comes from the log's metadata and the ground nodes from its `/nodes`, so a
replay of a recorded run reproduces its `/tracks`, `/forecast` and `/power`; the replay runs as
fast as the machine allows. Power plans are published only with `--publish`.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from covert.cu.commands.run import add_key_arguments, add_vehicle_key_arguments
from covert.cu.config import CUConfig
from covert.cu.session import default_log, preflight, run_session
from covert.cu.sources import McapReplaySource
from link.mcap_io import check_log_path, read_log, read_metadata
from link.signing import PASSPHRASE_ENV, VEHICLE_PASSPHRASE_ENV

NAME = "replay"
BATCH_TICKS = 10  # ticks per forecast-model call (1 s of a 10 Hz log): see covert.cu.driver.run_loop
HELP = "re-run the pipeline from a recorded log's /mavlink/in (as fast as possible) into a new log"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log_in", metavar="LOG", help="a finished MCAP log (run `covert recover` on a torn one)")
    parser.add_argument("--log", default=None, metavar="OUT", help="the log to write (default logs/replay-<time>.mcap)")
    parser.add_argument("--predictor", default=None, help="forecast with another predictor than the recorded run")
    parser.add_argument("--lambda", dest="lambda_", type=float, default=None, help="another descaling factor")
    parser.add_argument("--publish", default=None, metavar="CONN", help="also publish the plans to udpout:HOST:PORT")
    add_key_arguments(parser)
    add_vehicle_key_arguments(parser)  # a log recorded with --vehicle-key replays only with it
    parser.add_argument("--batch", type=int, default=BATCH_TICKS, metavar="TICKS",
                        help=f"ticks per forecast-model call, with the tracking in a second process (default "
                             f"{BATCH_TICKS}; 1: one process, tick by tick, as live)")
    parser.add_argument("--no-plot", action="store_true", help="do not write the PNG")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def load_run(path):
    """(CUConfig, Nodes | None) of a recorded run, from its metadata, first /origin and first
    /nodes; a log without them (recorded by something else) gets the default configuration
    and nodes. The origin is the recorded run's effective one (its metadata's `origin`, else its
    `/origin`), so the replay places everything where the run did; "auto" if it had none."""
    from covert.types import Nodes
    meta = read_metadata(path)
    cu = dict(meta.get("cu", {}))  # a log from another writer (only /mavlink/in): the defaults
    nodes, origin = None, meta.get("origin")
    for m in read_log(path, topics=["/nodes", "/origin"], order="file"):
        if m.topic == "/nodes" and nodes is None:
            nodes = Nodes.from_json(m.data)
        elif m.topic == "/origin" and origin is None:
            origin = m.data.get("origin")
        if nodes is not None and origin is not None:
            break
    if origin:
        cu["origin"] = origin
    return CUConfig.from_dict(cu), nodes


def replay(path, out, predictor=None, lambda_=None, publish=None, plot=True, quiet=True, printer=print,
           batch: int = BATCH_TICKS, key: str | None = None, passphrase: str | None = None, warn=None,
           vehicle_key: str | None = None, vehicle_passphrase: str | None = None) -> dict:
    """Re-run the recorded log `path` into `out`; `publish` with `key` (a file) or `passphrase` signs
    the plans (the recorded run's key is never in its log)."""
    cfg, nodes = load_run(path)
    over = {"publish": publish, "key": key, "passphrase": passphrase}
    if vehicle_key or vehicle_passphrase:
        over.update(vehicle_key=vehicle_key, vehicle_passphrase=vehicle_passphrase)
    if predictor:
        over["predictor"] = predictor
    if lambda_ is not None:
        over["lambda_"] = lambda_
    cfg = cfg.with_(**over)
    if nodes is not None:
        preflight(cfg, nodes, warn=warn)
    t0 = time.perf_counter()
    source = McapReplaySource(path, cfg.rate_hz)
    load_s = time.perf_counter() - t0
    summary = run_session(cfg, source, out, nodes=nodes, plot=plot, quiet=quiet, title="covert replay",
                          run_meta={"command": "replay", "replay_of": str(path)}, out=printer,
                          progress_total=len(source._ticks) or None, batch=batch,
                          pipeline=batch > 1)
    summary["load_s"] = round(load_s, 3)
    return summary


def run(args) -> int:
    if not Path(args.log_in).is_file():
        raise FileNotFoundError(f"no log at {args.log_in!r}")
    out = Path(args.log) if args.log else default_log("replay")
    if out.resolve() == Path(args.log_in).resolve() or (out.exists() and os.path.samefile(out, args.log_in)):
        raise ValueError("--log must differ from the log being replayed")
    check_log_path(out)
    if args.batch < 1:
        raise ValueError(f"--batch must be >= 1 tick, got {args.batch}")
    passphrase = args.passphrase
    if not args.key and not passphrase:
        passphrase = os.environ.get(PASSPHRASE_ENV) or None
    s = replay(args.log_in, out, args.predictor, args.lambda_, args.publish, plot=not args.no_plot, quiet=args.quiet,
               batch=args.batch, key=args.key, passphrase=passphrase,
               warn=lambda line: print(line, file=sys.stderr, flush=True), vehicle_key=args.vehicle_key,
               vehicle_passphrase=args.vehicle_passphrase or (None if args.vehicle_key else
                                                              os.environ.get(VEHICLE_PASSPHRASE_ENV) or None))
    if s.get("speed_x"):
        print(f"replayed {s['duration_s']:.1f} s of log in {s['wall_s']:.2f} s: {s['speed_x']:.0f}x real time")
    return 0
