"""`covert run`: the central unit against any MAVLink stream (the swarm, SITL, a router).

Also home of the CU options that `demo` shares (`add_cu_arguments`) and the configuration from
defaults < TOML < flags (`config_from_args`). The session itself (a CU over a source into a
log, the summary, the PNG) is covert.cu.session.run_session.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from covert.cu.config import ALLOCATORS, ON_ERROR, CUConfig, load_toml
from covert.cu.margins import allocator_label
from covert.cu.session import default_log, make_nodes, preflight, run_session, sigterm_as_interrupt
from link.mcap_io import check_log_path
from link.signing import PASSPHRASE_ENV, VEHICLE_PASSPHRASE_ENV
from link.sim import parse_host_port

NAME = "run"
HELP = "the central unit against any MAVLink stream: track, forecast, allocate, publish, record to MCAP"

# flag -> CUConfig field (flags default to None so that a TOML file can sit under them)
_FLAG_FIELDS = {
    "rate": "rate_hz", "horizon_steps": "horizon_steps", "speedup": "time_scale", "origin": "origin",
    "dims": "dims", "radar_sigma": "radar_sigma_m", "radar_p_detect": "radar_p_detect",
    "radar_seed": "radar_seed", "predictor": "predictor", "checkpoints": "checkpoints", "fallback_predictor": "fallback_predictor",
    "allocator": "allocator", "lambda_": "lambda_", "margin": "margin_file", "nodes": "nodes_n",
    "node_seed": "nodes_seed", "nodes_file": "nodes_file", "publish": "publish", "key": "key",
    "passphrase": "passphrase", "vehicle_key": "vehicle_key", "vehicle_passphrase": "vehicle_passphrase",
    "swarm_kinematics": "swarm_kinematics", "margin_floor": "margin_floor", "failsafe": "failsafe", "vmax": "vmax_m_s", "forget_s": "forget_s",
    "expect_uavs": "expect_uavs",
    "on_log_error": "on_sink_error", "on_publish_error": "publish_on_error",
}


def add_cu_arguments(parser: argparse.ArgumentParser, publish_help: str | None = None) -> None:
    """The pipeline options shared by run and demo (defaults: CUConfig, i.e. Table III)."""
    d = CUConfig()
    g = parser.add_argument_group("central unit")
    g.add_argument("--log", default=None, metavar="PATH",
                   help="the MCAP log to write (default logs/<command>-<UTC time>.mcap); a PNG goes next to it")
    g.add_argument("--config", default=None, metavar="TOML", help="configuration file ([cu] table; flags win)")
    g.add_argument("--predictor", default=None, help=f"forecaster (default {d.predictor}: per UAV the best of gkae, "
                   "gkae_l4 (L = 4), ct, cv and hold on its realised error); gkae (any L), gkae_l4, gkae_paper, "
                   "gkae_positions, rnn, gru, lstm, bilstm, lstm_ae, cv, ct, oracle")
    g.add_argument("--checkpoint", dest="checkpoints", action="append", default=None, metavar="PT",
                   help="a checkpoint of the predictor for its L (repeatable; before the shipped ones)")
    g.add_argument("--fallback-predictor", default=None,
                   help=f"serves any number of UAVs the predictor has no checkpoint for (default {d.fallback_predictor})")
    g.add_argument("--lambda", dest="lambda_", type=float, default=None, metavar="X",
                   help=f"descaling factor of --allocator fixed (the paper's Algorithm 2), in (0, 1]; given alone it "
                   f"selects that allocator (default {d.lambda_})")
    g.add_argument("--allocator", choices=ALLOCATORS, default=None, help=f"power allocator (default {d.allocator}: calibrated margins that keep learning "
                   "from the stream; fixed: one λ for every node)")
    g.add_argument("--margin", default=None, metavar="JSON",
                   help="margin of the adaptive allocators: a calibrated margin file (covert.adaptive.Margin JSON), "
                        "'shipped' (default: calibrated for the shipped GKAE on the simulated swarm) or 'linear' "
                        "(uncalibrated)")
    g.add_argument("--margin-floor", choices=("evidence", "calibrated"), default=None,
                   help="adaptive-online from a calibrated --margin: how far the learned shape may fall below the "
                        "calibrated one (default evidence: as far as the stream's own scored plans allow; calibrated: never)")
    g.add_argument("--swarm-kinematics", action="store_const", const=True, default=None,
                   help="use the margin file's kinematic bound (vehicles at exactly V_max turning at most θ_max: "
                        "the simulated swarm only; default: dropped, with a warning)")
    g.add_argument("--vmax", type=float, default=None, metavar="M/S",
                   help=f"fail-safe: least top speed of a UAV no longer heard (default {d.vmax_m_s:g})")
    g.add_argument("--forget-s", type=float, default=None, metavar="S",
                   help=f"fail-safe: drop a UAV not heard for this long, loudly (default {d.forget_s:g})")
    g.add_argument("--expect-uavs", type=int, default=None, metavar="N",
                   help="fail-safe: every node gets its safe minimum (0 W) until N UAVs are known")
    g.add_argument("--no-failsafe", dest="failsafe", action="store_const", const=False, default=None,
                   help="no fail-safe wrapper: plans ignore UAVs no longer heard and the CU's blindness")
    nodes = g.add_mutually_exclusive_group()
    nodes.add_argument("--nodes", type=int, default=None, metavar="N",
                       help=f"N ground nodes uniform over the area (default {d.nodes_n})")
    nodes.add_argument("--nodes-file", default=None, metavar="FILE",
                       help="ground nodes from a CSV with id,e_m,n_m[,u_m] (ENU m) or [id,]lat,lon[,alt] columns, "
                            "or GeoJSON points (lat/lon nodes are placed once the origin is known)")
    g.add_argument("--node-seed", type=int, default=None, help="seed of the uniform nodes (default 0)")
    g.add_argument("--origin", default=None, metavar="LAT,LON,ALT",
                   help="site origin, the south-west corner of the area (default auto: from the vehicle's "
                        "HOME_POSITION, GPS_GLOBAL_ORIGIN or first valid fix, placed at the area's centre); "
                        "write --origin=LAT,LON,ALT (with '=') when LAT is negative")
    g.add_argument("--publish", default=None, metavar="CONN",
                   help=publish_help or "send the power plans to udpout:HOST:PORT (default: do not publish)")
    add_key_arguments(g)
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


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def add_key_arguments(g) -> None:
    """--key FILE | --passphrase P: how published plans are signed (as `covert node` takes them)."""
    k = g.add_mutually_exclusive_group()
    k.add_argument("--key", default=None, metavar="FILE",
                   help="MAVLink2 signing key FILE for published plans (32 raw bytes or 64 hex digits)")
    k.add_argument("--passphrase", default=None, metavar="P",
                   help=f"signing passphrase (key = sha256(P), as MAVProxy); or set {PASSPHRASE_ENV} in the "
                        "environment, which keeps it out of the process list")


def add_vehicle_key_arguments(g) -> None:
    """--vehicle-key FILE | --vehicle-passphrase P: accept only telemetry signed with that key."""
    k = g.add_mutually_exclusive_group()
    k.add_argument("--vehicle-key", default=None, metavar="FILE",
                   help="accept only frames MAVLink2-signed with this key FILE (32 raw bytes or 64 hex digits; "
                        "ArduPilot signs its link with it, `covert sim --key` too); unsigned, wrongly signed, "
                        "replayed and stale frames are dropped and counted")
    k.add_argument("--vehicle-passphrase", default=None, metavar="P",
                   help=f"the same key from a passphrase (sha256, as MAVProxy's `signing setup P`); or set "
                        f"{VEHICLE_PASSPHRASE_ENV} in the environment")


def config_from_args(args, **override) -> CUConfig:
    """CUConfig from defaults, then `--config` TOML, then the flags given, then `override`; a
    passphrase from $COVERT_PASSPHRASE when neither --key nor --passphrase (nor the TOML) gives one;
    for a command with --vehicle-key, likewise from $COVERT_VEHICLE_PASSPHRASE."""
    values: dict = {}
    if getattr(args, "config", None):
        values.update(load_toml(args.config))
    for flag, fld in _FLAG_FIELDS.items():
        v = getattr(args, flag, None)
        if v is not None:
            values[fld] = v
    if values.get("nodes_file"):
        values.pop("nodes_n", None)
    if getattr(args, "key", None):  # a flag wins over the TOML's key or passphrase
        values.pop("passphrase", None)
    elif getattr(args, "passphrase", None):
        values.pop("key", None)
    if not values.get("key") and not values.get("passphrase") and os.environ.get(PASSPHRASE_ENV):
        values["passphrase"] = os.environ[PASSPHRASE_ENV]
    if getattr(args, "vehicle_key", None):
        values.pop("vehicle_passphrase", None)
    elif getattr(args, "vehicle_passphrase", None):
        values.pop("vehicle_key", None)
    if hasattr(args, "vehicle_key") and not values.get("vehicle_key") and not values.get("vehicle_passphrase") \
            and os.environ.get(VEHICLE_PASSPHRASE_ENV):
        values["vehicle_passphrase"] = os.environ[VEHICLE_PASSPHRASE_ENV]
    if "lambda_" in values:  # λ is the fixed allocator's: given alone, it asks for that allocator
        allocator = values.setdefault("allocator", "fixed")
        if allocator != "fixed":
            raise ValueError(f"--lambda {values['lambda_']:g} is the descaling factor of --allocator fixed; "
                             f"--allocator {allocator} sizes its margins from --margin instead (give one of the two)")
    values.update(override)
    return CUConfig.from_dict(values)


def foxglove_address(text: str | None):
    """'[HOST:]PORT' -> (host, port), or None."""
    if not text:
        return None
    host, _, port = str(text).rpartition(":")
    if not port.isdigit() or not 0 <= int(port) < 65536:
        raise ValueError(f"--foxglove {text!r}: expected [HOST:]PORT such as 8765 or 0.0.0.0:8765")
    return host or "127.0.0.1", int(port)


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
    add_vehicle_key_arguments(parser.add_argument_group("signed telemetry"))


def run(args) -> int:
    from covert.cu.sources import TruthListener, UdpMavlinkSource, file_source, is_file_source
    from link.connection import check_connection_string

    from_file = is_file_source(args.source)
    if not from_file:
        check_connection_string(args.source)
    sigterm_as_interrupt()
    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        raise ValueError(f"--duration must be > 0 seconds (finite; leave it out to run until Ctrl-C), "
                         f"got {args.duration}")
    if args.truth_in:
        try:
            parse_host_port(args.truth_in)
        except ValueError as e:
            raise ValueError(f"--truth-in: {e}") from None
    if args.truth_in and from_file:
        raise ValueError("--truth-in listens to a live simulation: it cannot go with a file --source")
    cfg = config_from_args(args)
    fox = foxglove_address(args.foxglove)
    nodes = make_nodes(cfg)
    preflight(cfg, nodes, warn=_stderr)
    log = check_log_path(Path(args.log) if args.log else default_log("run"))  # before anything runs

    def make_source():
        truth = TruthListener(args.truth_in) if args.truth_in else None
        try:  # the clock starts with the stream: --duration counts from the first datagram
            return UdpMavlinkSource(args.source, cfg.rate_hz, cfg.time_scale, args.duration, truth=truth,
                                    wait_first_s=float("inf"))
        except BaseException:
            if truth is not None:
                truth.close()
            raise

    # a recorded stream (tlog, ULog, MCAP): read (and refused, if it is none of them) before the
    # CU starts; its own clock, as fast as possible
    source = file_source(args.source, cfg.rate_hz, args.duration) if from_file else make_source
    what = f"reading {args.source}" if from_file else f"waiting for MAVLink on {args.source}"
    print(f"covert run: {what}; {cfg.rate_hz:g} Hz, predictor {cfg.predictor}, {len(nodes)} nodes, "
          f"allocator {allocator_label(cfg)}, log {log}"
          + (f", publishing to {cfg.publish}" if cfg.publish else "")
          + (", only signed telemetry" if cfg.vehicle_key or cfg.vehicle_passphrase else ""), flush=True)
    total = int(args.duration * cfg.rate_hz) if args.duration else None
    run_session(cfg, source, log, nodes=nodes, run_meta={"command": "run", "source": args.source},
                plot=not args.no_plot, progress_total=total, quiet=args.quiet, title="covert run",
                foxglove=fox)
    return 0
