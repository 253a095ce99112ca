"""`covert sim`: only the simulated swarm, as MAVLink vehicles, to any connection string."""
from __future__ import annotations

import argparse
import math
import os

from link.connection import check_connection_string
from link.geodesy import Origin
from link.signing import VEHICLE_PASSPHRASE_ENV, key_file_warning, key_from_passphrase, load_key_file
from link.sim import parse_host_port, run_swarm
from link.swarm import SwarmConfig

NAME = "sim"
HELP = "run the simulated swarm alone: each UAV a MAVLink2 vehicle (sysid 1..L) sending to --out"


def _speedup(text: str) -> float:
    if str(text).strip().lower() in ("max", "inf"):
        return 0.0
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0 or 'max', got {text!r}") from None
    if not (x >= 0) or math.isnan(x):
        raise argparse.ArgumentTypeError(f"expected a number >= 0 or 'max', got {text!r}")
    return x


def _positive(kind):
    def conv(text: str):
        try:
            x = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a positive {kind.__name__}, got {text!r}") from None
        if not (x > 0) or (kind is float and not math.isfinite(x)):
            raise argparse.ArgumentTypeError(f"expected a positive {kind.__name__}, got {text!r}")
        return x
    return conv


def _uavs(text: str) -> int:
    x = _positive(int)(text)
    if x > 255:
        raise argparse.ArgumentTypeError(f"expected 1..255 UAVs (MAVLink sysids), got {text!r}")
    return x


def _conn(text: str) -> str:
    try:
        return check_connection_string(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _addr(text: str) -> str:
    try:
        parse_host_port(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


def _origin(text: str) -> Origin:
    try:
        return Origin.parse(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _seed(text: str) -> int:
    try:
        x = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if x < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return x


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # (a bad option is one line: covert.cu.cli's parser says so, with the '=' form for --origin)
    parser.add_argument("--out", type=_conn, default="udpout:127.0.0.1:14550",
                        help="where to send: udpout:HOST:PORT (default udpout:127.0.0.1:14550), udpin:, udp:, "
                             "tcp:, tcpin: or a .tlog file")
    parser.add_argument("--uavs", type=_uavs, default=4, help="number of UAVs L (sysids 1..L; default 4)")
    parser.add_argument("--dims", type=int, choices=(2, 3), default=3, help="2D or 3D swarm (default 3)")
    parser.add_argument("--duration", type=_positive(float), default=60.0, help="simulated seconds (default 60)")
    parser.add_argument("--rate", type=_positive(float), default=10.0,
                        help="steps (GLOBAL_POSITION_INT) per second; Δt = 1/rate, θ_max scaled to keep 18°/s (default 10)")
    parser.add_argument("--seed", type=_seed, default=0, help="swarm seed (default 0)")
    parser.add_argument("--speedup", type=_speedup, default=1.0,
                        help="simulated seconds per wall second; 0 or 'max' = as fast as possible (default 1)")
    parser.add_argument("--truth-out", type=_addr, default=None, metavar="HOST:PORT",
                        help="also send the true state as one JSON UDP datagram per step to HOST:PORT")
    parser.add_argument("--literal-heading", action="store_true",
                        help="the paper's pseudo-code taken literally (no heading wrap: the swarm drifts east)")
    parser.add_argument("--origin", type=_origin, default=Origin(), metavar="LAT,LON,ALT",
                        help="site origin, the south-west corner of the area (default ArduPilot SITL home); "
                             "write --origin=LAT,LON,ALT when LAT is negative")
    parser.add_argument("--progress", action="store_true", help="show a progress bar")
    k = parser.add_mutually_exclusive_group()
    k.add_argument("--key", default=None, metavar="FILE",
                   help="MAVLink2-sign every frame with this key FILE (32 raw bytes or 64 hex digits), as "
                        "ArduPilot signs its link; `covert run --vehicle-key FILE` then accepts only these")
    k.add_argument("--passphrase", default=None, metavar="P",
                   help=f"sign with the key sha256(P) (as MAVProxy); or set {VEHICLE_PASSPHRASE_ENV} in the environment")


def signing_key(args) -> bytes | None:
    """The key the simulated vehicles sign with: --key FILE, --passphrase, $COVERT_VEHICLE_PASSPHRASE, or None."""
    if args.key:
        key = load_key_file(args.key)
        w = key_file_warning(args.key)
        if w:
            print(f"covert: WARNING: {w}", flush=True)
        return key
    phrase = args.passphrase or os.environ.get(VEHICLE_PASSPHRASE_ENV)
    return key_from_passphrase(phrase) if phrase else None


def run(args) -> int:
    key = signing_key(args)  # a missing or malformed key file: one line, before anything is sent
    cfg = SwarmConfig(n_uavs=args.uavs, dims=args.dims, wrap_heading=not args.literal_heading)
    print(f"covert sim: {args.uavs} UAVs ({args.dims}D, seed {args.seed}) -> {args.out} at {args.rate:g} Hz "
          f"for {args.duration:g} s, speedup {'max' if args.speedup == 0 else f'{args.speedup:g}'}"
          + (", every frame signed" if key is not None else ""), flush=True)
    c = run_swarm(args.out, cfg, seed=args.seed, rate_hz=args.rate, duration_s=args.duration, speedup=args.speedup,
                  origin=args.origin, truth_out=args.truth_out, progress=args.progress, sign_key=key)
    print(f"covert sim: sent {c['frames']} frames ({c['positions']} GLOBAL_POSITION_INT, {c['heartbeats']} HEARTBEAT, "
          f"{c.get('homes', 0)} HOME_POSITION) "
          f"in {c['wall_s']:.2f} s wall, {c['dropped']} dropped", flush=True)
    return 0
