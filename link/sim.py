"""The simulated swarm as MAVLink vehicles: what `covert sim` runs.

Each UAV is its own MAVLink2 vehicle (sysid 1..L, compid 1, its own sequence counter): a
HEARTBEAT once a second (a fixed-wing ArduPilot, MAV_TYPE_FIXED_WING / MAV_AUTOPILOT_ARDUPILOTMEGA)
and a GLOBAL_POSITION_INT at every simulation step, one frame per datagram, all from one socket
(as a radio or router in front of the swarm would). time_boot_ms is simulated time since start.

Rate and time step: the paper's model has Δt = 0.1 s and θ_max = π/100 per step, i.e. 10 Hz and a
turn rate of 18°/s. `rate_hz` sets Δt = 1/rate_hz and scales θ_max by Δt/0.1 s so the turn rate
(and the turn radius, ≈ 64 m) stays the same at any rate (`config_for_rate`).

Signed telemetry (`sign_key`): every frame MAVLink2-signed with that key (`link.signing.FrameSigner`,
link id 0, timestamps on the simulation's clock: the start's Unix time plus simulated time, which
is the clock of a CU run with the same --speedup), as ArduPilot signs its link.

Truth side channel (simulation only): with `truth_out="HOST:PORT"`, one JSON UDP datagram per step
{"t_s", "time_boot_ms", "uav", "p_enu_m" (L x 3), "v_enu_m_s" (L x 3), "sent"} after that step's
frames, and a last one {"done": true, "sent": N}. "sent" counts every frame sent so far.
"""
from __future__ import annotations

import json
import math
import socket
import time

import numpy as np

from link.codec import encode_global_position_int_batch, encode_heartbeat, encode_home_position
from link.connection import MavlinkSender
from link.geodesy import Origin, enu_to_geodetic
from link.signing import FrameSigner
from link.swarm import Swarm, SwarmConfig

PAPER_DT_S = 0.1


def config_for_rate(cfg: SwarmConfig, rate_hz: float) -> SwarmConfig:
    """`cfg` stepped at `rate_hz`: Δt = 1/rate_hz, θ_max scaled so θ_max/Δt (the turn rate) is kept."""
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise ValueError(f"rate_hz must be a positive number of steps per second, got {rate_hz}")
    dt = 1.0 / rate_hz
    theta = cfg.theta_max_rad * dt / cfg.dt_s
    if theta > math.pi:
        raise ValueError(f"rate_hz {rate_hz} is too low: the turn limit per step would exceed pi (use >= "
                         f"{cfg.theta_max_rad / cfg.dt_s / math.pi:.3f} Hz)")
    return cfg.with_(dt_s=dt, theta_max_rad=theta)


def parse_host_port(text: str) -> tuple[str, int]:
    """'HOST:PORT' -> (host, port); ValueError naming the expected form."""
    host, sep, port = str(text).rpartition(":")
    try:
        p = int(port)
        if not sep or not host or not 0 < p <= 65535:
            raise ValueError
    except ValueError:
        raise ValueError(f"bad address {text!r}: expected HOST:PORT such as 127.0.0.1:14600") from None
    return host, p


def run_swarm(conn: str, cfg: SwarmConfig = SwarmConfig(), seed: int = 0, rate_hz: float = 10.0,
              duration_s: float = 60.0, speedup: float = 1.0, origin: Origin = Origin(),
              truth_out: str | None = None, progress: bool = False, sign_key: bytes | None = None) -> dict:
    """Fly the swarm for `duration_s` simulated seconds, sending MAVLink to `conn`.

    speedup: simulated seconds per wall second (1 = real time); 0 or inf = as fast as possible.
    Returns counters: steps, frames, positions, heartbeats, homes (HOME_POSITION, at the area
    centre and the origin's altitude), dropped (frames the sender had no one to give to), sim_s,
    wall_s, late_s (how far behind the schedule the run ended).
    """
    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise ValueError(f"duration_s must be a positive number of seconds, got {duration_s}")
    if not (speedup >= 0):
        raise ValueError(f"speedup must be >= 0 (0 or inf = as fast as possible), got {speedup}")
    if cfg.n_uavs > 255:
        raise ValueError(f"at most 255 UAVs fit MAVLink sysids 1..255, got {cfg.n_uavs}")
    cfg = config_for_rate(cfg, rate_hz)
    truth_addr = parse_host_port(truth_out) if truth_out else None
    n_steps = int(round(duration_s * rate_hz))
    L = cfg.n_uavs
    sysids = list(range(1, L + 1))
    seq = np.zeros(L, dtype=np.int64)
    swarm = Swarm(cfg, seed)
    fast = speedup == 0 or math.isinf(speedup)
    counts: dict[str, float] = {"steps": 0, "frames": 0, "positions": 0, "heartbeats": 0, "homes": 0, "dropped": 0}
    # home at the centre of the [0, 500 m]^2 area: a CU with origin "auto" then finds this origin
    # (link.codec.Decoder places a discovered home 250 m east and north of the origin)
    h_lat, h_lon, _ = enu_to_geodetic(np.array([250.0, 250.0, 0.0]), origin)
    home = (int(round(float(h_lat) * 1e7)), int(round(float(h_lon) * 1e7)), int(round(origin.alt_m * 1e3)))
    truth = socket.socket(socket.AF_INET, socket.SOCK_DGRAM) if truth_addr else None
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_steps, unit="step", desc=f"sim {L} UAVs")
    tx = MavlinkSender(conn)
    t0 = time.monotonic()
    unix0 = time.time()
    sim_time = {"t_s": 0.0}
    signer = FrameSigner(sign_key, clock=lambda: unix0 + sim_time["t_s"]) if sign_key is not None else None

    def send(frame: bytes) -> None:
        tx.send(signer.sign(frame) if signer is not None else frame)

    last_beat = -1
    try:
        for k in range(n_steps):
            t_s = k * cfg.dt_s
            if not fast:
                wait = t0 + t_s / speedup - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            sim_time["t_s"] = t_s
            boot_ms = int(round(t_s * 1000.0))
            if int(t_s) != last_beat:  # HEARTBEAT and HOME_POSITION once a simulated second, from every vehicle
                last_beat = int(t_s)
                for i, s in enumerate(sysids):
                    send(encode_heartbeat(s, seq=int(seq[i])))
                    send(encode_home_position(s, *home, seq=int(seq[i])))
                seq += 1
                counts["heartbeats"] += L
                counts["homes"] += L
            for f in encode_global_position_int_batch(sysids, boot_ms, swarm.p_m, swarm.v_m_s, origin, seq & 0xFF):
                send(f)
            seq += 1
            counts["positions"] += L
            counts["steps"] += 1
            counts["frames"] = counts["positions"] + counts["heartbeats"] + counts["homes"]
            if truth is not None and truth_addr is not None:
                msg = {"t_s": round(t_s, 6), "time_boot_ms": boot_ms, "uav": sysids,
                       "p_enu_m": np.round(swarm.p_m, 6).tolist(), "v_enu_m_s": np.round(swarm.v_m_s, 6).tolist(),
                       "sent": counts["frames"]}
                truth.sendto(json.dumps(msg).encode(), truth_addr)
            if bar is not None:
                bar.update(1)
            swarm.step()
    finally:
        counts["dropped"] = tx.stats["dropped"]
        tx.close()
        if truth is not None and truth_addr is not None:
            truth.sendto(json.dumps({"done": True, "sent": counts["frames"]}).encode(), truth_addr)
            truth.close()
        if bar is not None:
            bar.close()
    counts["sim_s"] = n_steps * cfg.dt_s
    counts["wall_s"] = time.monotonic() - t0
    counts["late_s"] = 0.0 if fast else max(0.0, counts["wall_s"] - counts["sim_s"] / speedup)
    return counts
