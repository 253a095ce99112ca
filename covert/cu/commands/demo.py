"""`covert demo`: the main job with no set-up.

The simulated swarm runs as a separate process (`python -m covert.cu.cli sim`), each UAV a MAVLink2
vehicle sending over UDP loopback to the CU, with the simulation's truth on a side channel
(`--truth-out`). The CU tracks, forecasts, allocates, records everything to `logs/`, then prints
the summary table and writes the PNG next to the log.
"""
from __future__ import annotations

import argparse
import math
import subprocess
import sys
from pathlib import Path

from covert.cu.commands.run import add_cu_arguments, config_from_args, foxglove_address
from covert.cu.margins import allocator_label
from covert.cu.session import default_log, make_nodes, preflight, run_session, sigterm_as_interrupt
from link.geodesy import Origin
from link.mcap_io import check_log_path

NAME = "demo"
HELP = "the whole pipeline with no set-up: a simulated swarm over MAVLink/UDP loopback, the CU against it"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--uavs", type=int, default=4, help="number of UAVs L (default 4)")
    parser.add_argument("--duration", type=float, default=60.0, metavar="S",
                        help="simulated seconds (default 60)")
    parser.add_argument("--speedup", type=float, default=1.0,
                        help="simulated seconds per wall second (default 1: real time)")
    parser.add_argument("--seed", type=int, default=0, help="swarm seed (default 0)")
    parser.add_argument("--sim-dims", type=int, choices=(2, 3), default=None,
                        help="2D or 3D swarm (default: --dims, i.e. 3)")
    add_cu_arguments(parser)


def run(args) -> int:
    from covert.cu.sources import TruthListener, UdpMavlinkSource

    if not 1 <= args.uavs <= 255:
        raise ValueError(f"--uavs must be 1..255 (MAVLink sysids), got {args.uavs}")
    if not (args.duration > 0 and math.isfinite(args.duration)):
        raise ValueError(f"--duration must be a finite number > 0 of simulated seconds, got {args.duration}")
    if not (args.speedup > 0 and math.isfinite(args.speedup)):
        raise ValueError(f"--speedup must be a finite number > 0, got {args.speedup}")
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    cfg = config_from_args(args, time_scale=float(args.speedup))
    if cfg.origin_obj is None:  # the simulated site: the swarm and the CU share one origin (and truth one frame)
        cfg = cfg.with_(origin=str(Origin()))
    fox = foxglove_address(args.foxglove)
    sigterm_as_interrupt()
    dims = args.sim_dims or cfg.dims
    nodes = make_nodes(cfg)
    preflight(cfg, nodes, warn=lambda line: print(line, file=sys.stderr, flush=True))
    log = check_log_path(Path(args.log) if args.log else default_log("demo"))  # before anything runs
    wall_bound = args.duration / args.speedup + 60.0
    sim: dict[str, subprocess.Popen] = {}  # the swarm process, started by make_source once the CU is ready

    def sim_exited() -> bool:
        return "proc" in sim and sim["proc"].poll() is not None

    def make_source():
        truth = TruthListener("127.0.0.1:0")
        source = UdpMavlinkSource("udpin:127.0.0.1:0", cfg.rate_hz, cfg.time_scale, None, truth=truth,
                                  wait_first_s=60.0, stop_when=sim_exited, wall_timeout_s=wall_bound)
        port, tport = source.address[1], truth.address[1]
        cmd = [sys.executable, "-m", "covert.cu.cli", "sim", "--out", f"udpout:127.0.0.1:{port}",
               "--truth-out", f"127.0.0.1:{tport}", "--uavs", str(args.uavs), "--dims", str(dims),
               "--duration", str(args.duration), "--rate", str(cfg.rate_hz), "--seed", str(args.seed),
               "--speedup", str(args.speedup), f"--origin={cfg.origin}"]
        print(f"covert demo: CU ready on udpin:127.0.0.1:{port}; starting the swarm: {' '.join(cmd[2:])}", flush=True)
        run_meta["sim"] = " ".join(cmd[3:])
        sim["proc"] = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        return source

    print(f"covert demo: {args.uavs} UAVs ({dims}D, seed {args.seed}) for {args.duration:g} s at speedup "
          f"{args.speedup:g}; predictor {cfg.predictor}, {len(nodes)} nodes, allocator {allocator_label(cfg)}; log {log}",
          flush=True)
    run_meta = {"command": "demo", "uavs": args.uavs, "sim_dims": dims, "seed": args.seed,
                "duration_s": args.duration, "speedup": args.speedup}
    try:
        summary = run_session(cfg, make_source, log, nodes=nodes, quiet=args.quiet, plot=not args.no_plot,
                              foxglove=fox, progress_total=int(args.duration * cfg.rate_hz), title="covert demo",
                              run_meta=run_meta)
    finally:
        proc = sim.get("proc")
        sim_out = ""
        if proc is not None:
            if proc.poll() is None:
                proc.terminate()
            try:
                sim_out, _ = proc.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                sim_out, _ = proc.communicate()
    if proc is not None and proc.returncode not in (0, None, -15):
        print(f"covert demo: the swarm process failed (exit {proc.returncode}):\n{sim_out}", file=sys.stderr)
        return 1
    if summary.get("ticks", 0) == 0:
        print("covert demo: no MAVLink arrived from the swarm process", file=sys.stderr)
        return 1
    return 0
