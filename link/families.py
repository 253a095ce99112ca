"""Vehicle path families that do not fly the swarm rule: for tests, benches and training.

    t_s, p, v = family_runs("circles", n_uavs=4, duration_s=60, dt_s=0.1, seed=20000)
    t_s, p, v = family_batch("waypoints", seeds=range(20000, 20100), n_uavs=4, duration_s=60, dt_s=0.1)

`t_s` is (T,) with T = round(duration_s / dt_s) + 1 samples from t = 0; `p` and `v` are (T, L, 3)
(batched: (B, T, L, 3)) ENU metres and m/s about the site origin, inside or around the 500 m area
of the swarm (link/swarm.py), altitudes in [50, 150] m (fixed at 100 m when dims = 2, v_z = 0).
Each path is a function of (family, seed) only: the same seed gives the same path, whatever else
is run. Velocities are the exact derivatives of the positions (analytic for circles, figure-eights
and loiter; the integrated velocity for the simulated families).

Families (FAMILIES):
- "swarm": the paper's swarm (link.swarm, Algorithm 1), started from `seed` as `init_state` does.
- "circles": constant-speed circles, either sign, radius 40-150 m, speed 8-25 m/s (lateral
  acceleration kept <= 10 m/s^2, so radius >= v^2 / 10).
- "figure_eights": Lissajous figure-eights (x = A sin wt, y = B/2 sin 2wt), rotated, A 80-180 m,
  mean speed 8-20 m/s: the turn rate changes sign twice a lap and the speed varies along it.
- "waypoints": legs between random waypoints; each leg has its own speed (5-25 m/s, reached at
  <= 3 m/s^2) and altitude (climb <= 3 m/s); turns at a bounded rate (<= 30 deg/s, lateral
  acceleration <= 8 m/s^2), so corners are arcs of varying radius and the speed changes at corners.
- "loiter": racetrack holding patterns (two straight legs joined by half circles), 10-22 m/s.
- "near_hover": copters holding or drifting, 0-5 m/s: a mean velocity per segment (hold, or a slow
  move of 1-5 m/s, segments of 3-15 s) plus Ornstein-Uhlenbeck wander, speed capped at 5 m/s.

Seeds: tune on 1000-1999, report on 20000+ (the held-out range the benches already use).
"""
from __future__ import annotations

from collections.abc import Iterable

import numpy as np

FAMILIES: tuple[str, ...] = ("swarm", "circles", "figure_eights", "waypoints", "loiter", "near_hover")
TUNE_SEEDS = range(1000, 2000)
HELD_OUT_SEEDS = range(20000, 30000)

AREA_M = 500.0
Z_MIN_M, Z_MAX_M, ALT_2D_M = 50.0, 150.0, 100.0


def _rng(family: str, seed: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), FAMILIES.index(family)])


def _alt(rng: np.random.Generator, L: int, dims: int) -> np.ndarray:
    return rng.uniform(Z_MIN_M, Z_MAX_M, L) if dims == 3 else np.full(L, ALT_2D_M)


def _swarm(L, t, dt, seed, dims):
    from link.swarm import SwarmConfig, init_state, rollout

    cfg = SwarmConfig(n_uavs=L, dims=dims, dt_s=dt)
    p, v = rollout(cfg, init_state(cfg, [seed]), len(t) - 1)
    return p[0], v[0]


def _circles(L, t, rng, dims):
    speed = rng.uniform(8.0, 25.0, L)
    r = np.maximum(rng.uniform(40.0, 150.0, L), speed**2 / 10.0)
    sign = rng.choice([-1.0, 1.0], L)
    c = rng.uniform(150.0, 350.0, (L, 2))
    phi0 = rng.uniform(-np.pi, np.pi, L)
    z = _alt(rng, L, dims)
    w = sign * speed / r
    ph = phi0[None] + w[None] * t[:, None]  # (T, L)
    p = np.stack([c[:, 0] + r * np.cos(ph), c[:, 1] + r * np.sin(ph), np.broadcast_to(z, ph.shape)], -1)
    v = np.stack([-r * w * np.sin(ph), r * w * np.cos(ph), np.zeros_like(ph)], -1)
    return p, v


def _figure_eights(L, t, rng, dims):
    A = rng.uniform(80.0, 180.0, L)
    B = A * rng.uniform(0.8, 1.2, L)
    mean_speed = rng.uniform(8.0, 20.0, L)
    # Mean speed of x = A sin(s), y = B/2 sin(2s) per unit of s, then w = mean_speed / that.
    s = np.linspace(0.0, 2 * np.pi, 721)[:, None]
    unit = np.mean(np.hypot(A * np.cos(s), B * np.cos(2 * s)), axis=0)
    w = mean_speed / unit * rng.choice([-1.0, 1.0], L)
    rot = rng.uniform(-np.pi, np.pi, L)
    c = rng.uniform(200.0, 300.0, (L, 2))
    ph0 = rng.uniform(0.0, 2 * np.pi, L)
    z = _alt(rng, L, dims)
    ph = ph0[None] + w[None] * t[:, None]
    x, y = A * np.sin(ph), 0.5 * B * np.sin(2 * ph)
    vx, vy = A * w * np.cos(ph), B * w * np.cos(2 * ph)
    cr, sr = np.cos(rot), np.sin(rot)
    p = np.stack([c[:, 0] + cr * x - sr * y, c[:, 1] + sr * x + cr * y, np.broadcast_to(z, ph.shape)], -1)
    v = np.stack([cr * vx - sr * vy, sr * vx + cr * vy, np.zeros_like(ph)], -1)
    return p, v


def _loiter(L, t, rng, dims):
    speed = rng.uniform(10.0, 22.0, L)
    r = np.maximum(rng.uniform(40.0, 100.0, L), speed**2 / 10.0)
    leg = rng.uniform(80.0, 250.0, L)
    sign = rng.choice([-1.0, 1.0], L)
    rot = rng.uniform(-np.pi, np.pi, L)
    c = rng.uniform(200.0, 300.0, (L, 2))
    z = _alt(rng, L, dims)
    lap = 2 * leg + 2 * np.pi * r
    s = np.mod(rng.uniform(0, 1, L)[None] * lap + speed[None] * t[:, None], lap)  # arc length on the lap
    # Lap in a local frame, counter-clockwise: straight (-leg/2, -r) -> (leg/2, -r), half circle about
    # (leg/2, 0), straight back along y = +r, half circle about (-leg/2, 0).
    x, y = np.zeros_like(s), np.zeros_like(s)
    vx, vy = np.zeros_like(s), np.zeros_like(s)
    hl, arc = leg / 2, np.pi * r
    m1 = s < leg
    m2 = (s >= leg) & (s < leg + arc)
    m3 = (s >= leg + arc) & (s < 2 * leg + arc)
    m4 = s >= 2 * leg + arc
    hlb, rb, sp = np.broadcast_to(hl, s.shape), np.broadcast_to(r, s.shape), np.broadcast_to(speed, s.shape)
    back = s - leg - arc  # arc length along the return leg
    x[m1], y[m1], vx[m1] = -hlb[m1] + s[m1], -rb[m1], sp[m1]
    a2 = -np.pi / 2 + (s - leg) / r
    x[m2], y[m2] = hlb[m2] + rb[m2] * np.cos(a2[m2]), rb[m2] * np.sin(a2[m2])
    vx[m2], vy[m2] = -sp[m2] * np.sin(a2[m2]), sp[m2] * np.cos(a2[m2])
    x[m3], y[m3], vx[m3] = hlb[m3] - back[m3], rb[m3], -sp[m3]
    a4 = np.pi / 2 + (s - 2 * leg - arc) / r
    x[m4], y[m4] = -hlb[m4] + rb[m4] * np.cos(a4[m4]), rb[m4] * np.sin(a4[m4])
    vx[m4], vy[m4] = -sp[m4] * np.sin(a4[m4]), sp[m4] * np.cos(a4[m4])
    y, vy = sign * y, sign * vy  # clockwise laps mirror the local frame
    cr, sr = np.cos(rot), np.sin(rot)
    p = np.stack([c[:, 0] + cr * x - sr * y, c[:, 1] + sr * x + cr * y, np.broadcast_to(z, s.shape)], -1)
    v = np.stack([cr * vx - sr * vy, sr * vx + cr * vy, np.zeros_like(s)], -1)
    return p, v


def _substeps(dt: float) -> int:
    return max(1, int(np.ceil(dt / 0.02)))


def _waypoints(L, t, dt, rng, dims):
    n_sub = _substeps(dt)
    h = dt / n_sub
    margin = 50.0
    wp = rng.uniform(margin, AREA_M - margin, (L, 2))
    p = np.zeros((L, 3))
    p[:, :2] = rng.uniform(margin, AREA_M - margin, (L, 2))
    p[:, 2] = _alt(rng, L, dims)
    z_goal = _alt(rng, L, dims)
    v_goal = rng.uniform(5.0, 25.0, L)
    speed = v_goal.copy()
    head = rng.uniform(-np.pi, np.pi, L)
    vz = np.zeros(L)
    leg_s = np.zeros(L)
    P, V = np.zeros((len(t), L, 3)), np.zeros((len(t), L, 3))

    def vel():
        return np.stack([speed * np.cos(head), speed * np.sin(head), vz], -1)

    P[0], V[0] = p, vel()
    for k in range(1, len(t)):
        for _ in range(n_sub):
            d = wp - p[:, :2]
            leg_s += h
            reached = (np.hypot(d[:, 0], d[:, 1]) < 25.0) | (leg_s > 40.0)  # a waypoint orbited too long is dropped
            leg_s[reached] = 0.0
            if reached.any():
                n = int(reached.sum())
                wp[reached] = rng.uniform(margin, AREA_M - margin, (n, 2))
                v_goal[reached] = rng.uniform(5.0, 25.0, n)
                if dims == 3:
                    z_goal[reached] = rng.uniform(Z_MIN_M, Z_MAX_M, n)
                d = wp - p[:, :2]
            want = np.arctan2(d[:, 1], d[:, 0])
            dh = np.pi - np.mod(np.pi - (want - head), 2 * np.pi)
            rate = np.minimum(np.deg2rad(30.0), 8.0 / np.maximum(speed, 1.0))
            head = head + np.clip(dh, -rate * h, rate * h)
            speed = speed + np.clip(v_goal - speed, -3.0 * h, 3.0 * h)
            if dims == 3:  # climb toward the leg's altitude: <= 3 m/s, vertical acceleration <= 1.5 m/s^2
                vz = vz + np.clip(np.clip(0.5 * (z_goal - p[:, 2]), -3.0, 3.0) - vz, -1.5 * h, 1.5 * h)
            p = p + vel() * h
        P[k], V[k] = p, vel()
    return P, V


def _near_hover(L, t, dt, rng, dims):
    n_sub = _substeps(dt)
    h = dt / n_sub
    k3 = 3 if dims == 3 else 2
    p = np.zeros((L, 3))
    p[:, :2] = rng.uniform(100.0, 400.0, (L, 2))
    p[:, 2] = _alt(rng, L, dims)
    v = np.zeros((L, 3))
    mean = np.zeros((L, 3))
    seg_left = np.zeros(L)
    tau, sig = 2.0, 0.4  # OU wander: ~0.4 m/s standard deviation per axis about the mean
    P, V = np.zeros((len(t), L, 3)), np.zeros((len(t), L, 3))
    P[0] = p
    for k in range(1, len(t)):
        for _ in range(n_sub):
            new = seg_left <= 0
            if new.any():
                n = int(new.sum())
                move = rng.uniform(0, 1, n) < 0.5
                spd = np.where(move, rng.uniform(1.0, 4.5, n), 0.0)
                az = rng.uniform(-np.pi, np.pi, n)
                m = np.zeros((n, 3))
                m[:, 0], m[:, 1] = spd * np.cos(az), spd * np.sin(az)
                if dims == 3:
                    m[:, 2] = np.where(move, rng.uniform(-1.0, 1.0, n), 0.0)
                # Keep inside the area / altitude band: head back toward the middle when near an edge.
                back = (np.abs(p[new, :2] - AREA_M / 2) > 180.0).any(axis=1)
                if back.any():
                    d = AREA_M / 2 - p[new][back, :2]
                    m[back, :2] = 2.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
                if dims == 3:
                    m[:, 2] = np.where(p[new, 2] > Z_MAX_M - 10, -0.5, np.where(p[new, 2] < Z_MIN_M + 10, 0.5, m[:, 2]))
                mean[new] = m
                seg_left[new] = rng.uniform(3.0, 15.0, n)
            dW = rng.standard_normal((L, 3)) * np.sqrt(h)
            dW[:, k3:] = 0.0
            v = v + (mean - v) * (h / tau) + sig * np.sqrt(2.0 / tau) * dW
            s = np.linalg.norm(v, axis=1, keepdims=True)
            v = np.where(s > 5.0, v * 5.0 / np.maximum(s, 1e-9), v)
            p = p + v * h
            seg_left -= h
        P[k], V[k] = p, v
    return P, V


def family_runs(family: str, n_uavs: int, duration_s: float, dt_s: float, seed: int, dims: int = 3):
    """One run of `family`: (t_s (T,), p_enu_m (T, L, 3), v_enu_m_s (T, L, 3)), T = round(duration/dt) + 1."""
    if family not in FAMILIES:
        raise ValueError(f"unknown family {family!r}; expected one of {', '.join(FAMILIES)}")
    if int(n_uavs) < 1:
        raise ValueError(f"n_uavs must be >= 1, got {n_uavs}")
    if not (np.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt_s must be a finite number > 0, got {dt_s}")
    if not (np.isfinite(duration_s) and duration_s >= 0):
        raise ValueError(f"duration_s must be a finite number >= 0, got {duration_s}")
    if dims not in (2, 3):
        raise ValueError(f"dims must be 2 or 3, got {dims}")
    L = int(n_uavs)
    t = np.arange(int(round(duration_s / dt_s)) + 1) * float(dt_s)
    if family == "swarm":
        p, v = _swarm(L, t, float(dt_s), int(seed), dims)
    else:
        rng = _rng(family, seed)
        if family == "circles":
            p, v = _circles(L, t, rng, dims)
        elif family == "figure_eights":
            p, v = _figure_eights(L, t, rng, dims)
        elif family == "loiter":
            p, v = _loiter(L, t, rng, dims)
        elif family == "waypoints":
            p, v = _waypoints(L, t, float(dt_s), rng, dims)
        else:
            p, v = _near_hover(L, t, float(dt_s), rng, dims)
    return t, np.ascontiguousarray(p, dtype=float), np.ascontiguousarray(v, dtype=float)


def family_batch(family: str, seeds: Iterable[int], n_uavs: int, duration_s: float, dt_s: float, dims: int = 3):
    """Runs for each seed: (t_s (T,), p (B, T, L, 3), v (B, T, L, 3)); run b is family_runs(..., seeds[b])."""
    runs = [family_runs(family, n_uavs, duration_s, dt_s, int(s), dims) for s in seeds]
    if not runs:
        raise ValueError("seeds is empty; expected at least one seed")
    return runs[0][0], np.stack([r[1] for r in runs]), np.stack([r[2] for r in runs])
