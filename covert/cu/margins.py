"""The adaptive allocators' margin as the CU runs it: the shipped calibration by default.

`--margin` is a margin file (covert.adaptive.Margin JSON), `shipped` (the default: the margin
calibrated offline for the shipped GKAE, covert/margins/gkae_L4_3d.json, see its README) or
`linear` (the uncalibrated linear margin, Margin.linear; a config recorded with no margin file,
as older logs were, means this one too).

What the CU changes on the way in, each time with one warning line on stderr:
- a kinematic bound (turn_rad_s) is dropped unless --swarm-kinematics: it holds only for the
  simulated swarm's vehicles (covert.adaptive);
- without --swarm-kinematics the reach bound's top speed is raised to at least --vmax (the
  fail-safe's top speed for any vehicle), vertically too (the swarm holds its altitude, so its
  calibration has no vertical reach; a plane climbs and dives): a larger speed only lowers every
  node's limit, so what the calibration certified still holds, and a vehicle faster than the
  swarm (calibrated at its V_max, 20 m/s) does not break it; the fail-safe raises it further,
  tick by tick, to 1.5 x the fastest speed seen (covert.failsafe, `reach_floor`);
- a margin calibrated for another tick (dt) or a shorter horizon is resampled by lead time
  (linear interpolation; held below its first lead time; beyond its last, extended at the slope
  of its last second): the radii are the calibration's at the same lead time, not certified
  (the online allocator then learns the rest).
"""
from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from covert.adaptive import Margin

SHIPPED = Path(__file__).resolve().parents[1] / "margins" / "gkae_L4_3d.json"
KEYWORDS = ("shipped", "linear")


def margin_path(name: str | None) -> Path | None:
    """The file a --margin value names (None for the linear margin)."""
    if name is None or name == "linear":
        return None
    return SHIPPED if name == "shipped" else Path(name)


def resampled(margin: Margin, dt_s: float, horizon_steps: int) -> Margin:
    """`margin`'s radii at lead times k·dt_s, k = 1..horizon_steps (module docstring)."""
    tau = np.arange(1, margin.horizon_steps + 1) * margin.dt_s
    t = np.arange(1, int(horizon_steps) + 1) * float(dt_s)

    def at(r: np.ndarray) -> np.ndarray:
        out = np.interp(t, tau, r)
        back = max(1, int(round(1.0 / margin.dt_s)))
        if tau.size > back:
            slope = max(0.0, float(r[-1] - r[-1 - back]) / (tau[-1] - tau[-1 - back]))
            out = np.where(t > tau[-1], r[-1] + slope * (t - tau[-1]), out)
        return out

    return replace(margin, dt_s=float(dt_s), radius_h_m=at(margin.radius_h_m), radius_z_m=at(margin.radius_z_m))


def load_margin(name: str | None, *, dt_s: float, horizon_steps: int, vmax_m_s: float,
                swarm_kinematics: bool = False, warn=None) -> Margin | None:
    """The margin the adaptive allocators use (None: their linear margin). warn(line): where the
    changes go (default stderr)."""
    say = warn or (lambda line: print(line, file=sys.stderr, flush=True))
    path = margin_path(name)
    if path is None:
        return None
    margin = Margin.load(path)
    label = "shipped margin" if name == "shipped" else f"--margin {name}"
    if margin.turn_rad_s is not None and not swarm_kinematics:
        say(f"warning: {label}: its kinematic bound (V_max {margin.v_max_m_s:g} m/s, turns <= "
            f"{margin.turn_rad_s:g} rad/s) holds only for the simulated swarm's vehicles; dropped (pass "
            "--swarm-kinematics to use it)")
        margin = replace(margin, turn_rad_s=None, heading_rad=0.0)
    if margin.v_max_m_s is not None and not swarm_kinematics:  # looser: what was certified still holds
        v = max(float(margin.v_max_m_s), float(vmax_m_s))
        margin = replace(margin, v_max_m_s=v, vz_max_m_s=max(float(margin.vz_max_m_s), v))
    if abs(margin.dt_s - dt_s) > 1e-9 or margin.horizon_steps < horizon_steps:
        say(f"warning: {label} was calibrated for {margin.horizon_steps} steps of {margin.dt_s:g} s; resampled by "
            f"lead time to {horizon_steps} steps of {dt_s:g} s (not certified there; calibrate for this rate with "
            "`covert reproduce covert`)")
        margin = resampled(margin, dt_s, horizon_steps)
    return margin


def check_margin(name: str | None) -> None:
    """One-line ValueError unless `name` is a keyword or a readable margin file."""
    path = margin_path(name)
    if path is None:
        return
    try:
        Margin.load(path)
    except OSError as e:
        raise ValueError(f"--margin {name!r}: {e.strerror or e} (expected a margin file, "
                         f"or one of {', '.join(KEYWORDS)})") from None
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"--margin {name!r} is not a margin file (covert.adaptive.Margin JSON): {e}") from None


def allocator_label(cfg) -> str:
    """One phrase for start-up lines: 'fixed λ 0.5' or 'adaptive-online, margin shipped'."""
    if cfg.allocator == "fixed":
        return f"fixed λ {cfg.lambda_:g}"
    return f"{cfg.allocator}, margin {cfg.margin_file or 'linear'}"
