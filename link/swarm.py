"""The simulated surveillance swarm: the paper's Algorithm 1 (Couzin zones), vectorised.

Arrays are batched over independent swarms and UAVs: positions `p_m` and velocities `v_m_s`
have shape (B, L, 3), ENU metres about the site origin, area [0, area_m]^2. In 2D the
altitude is fixed at `alt_2d_m` and distances ignore it; in 3D each UAV keeps the altitude it
was started at (Algorithm 1 never gives it a vertical velocity).

Each swarm in a batch is started from its own seed, so swarm `s` is the same whether it is run
alone or inside a batch; the dynamics themselves are deterministic.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class SwarmConfig:
    """Table III defaults. Distances in metres, speed m/s, theta_max in radians per step."""

    n_uavs: int = 4
    dims: int = 3
    v_max_m_s: float = 20.0
    dt_s: float = 0.1
    theta_max_rad: float = np.pi / 100
    r_rep_m: float = 300.0
    r_ori_m: float = 0.0
    r_att_m: float = 500.0
    z_min_m: float = 50.0
    z_max_m: float = 150.0
    area_m: float = 500.0
    alt_2d_m: float = 100.0
    wrap_heading: bool = True

    def __post_init__(self) -> None:
        checks = [
            (self.n_uavs >= 1, f"n_uavs must be >= 1, got {self.n_uavs}"),
            (self.dims in (2, 3), f"dims must be 2 or 3, got {self.dims}"),
            (self.v_max_m_s > 0, f"v_max_m_s must be > 0, got {self.v_max_m_s}"),
            (self.dt_s > 0, f"dt_s must be > 0, got {self.dt_s}"),
            (0 <= self.theta_max_rad <= np.pi, f"theta_max_rad must be in [0, pi], got {self.theta_max_rad}"),
            (min(self.r_rep_m, self.r_ori_m, self.r_att_m) >= 0, "zone radii must be >= 0"),
            (self.z_min_m <= self.z_max_m, f"z_min_m ({self.z_min_m}) must be <= z_max_m ({self.z_max_m})"),
            (self.area_m > 0, f"area_m must be > 0, got {self.area_m}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)

    def with_(self, **kw) -> SwarmConfig:
        return replace(self, **kw)


@dataclass(eq=False)
class SwarmState:
    """Batched state. p_m, v_m_s: (B, L, 3). t_s: simulated time since start."""

    p_m: np.ndarray
    v_m_s: np.ndarray
    t_s: float = 0.0

    def copy(self) -> SwarmState:
        return SwarmState(self.p_m.copy(), self.v_m_s.copy(), self.t_s)


def init_state(cfg: SwarmConfig, seeds) -> SwarmState:
    """Random start per Algorithm 1: positions uniform over the area, altitudes uniform in
    [z_min, z_max] (fixed in 2D), headings uniform, speed V_max. One generator per seed."""
    seeds = np.atleast_1d(np.asarray(seeds, dtype=np.int64))
    B, L = len(seeds), cfg.n_uavs
    p = np.empty((B, L, 3))
    v = np.zeros((B, L, 3))
    for b, s in enumerate(seeds):
        rng = np.random.default_rng(int(s))
        p[b, :, :2] = rng.uniform(0.0, cfg.area_m, size=(L, 2))
        z = rng.uniform(cfg.z_min_m, cfg.z_max_m, size=L)
        p[b, :, 2] = z if cfg.dims == 3 else cfg.alt_2d_m
        phi = rng.uniform(-np.pi, np.pi, size=L)
        v[b, :, 0] = cfg.v_max_m_s * np.cos(phi)
        v[b, :, 1] = cfg.v_max_m_s * np.sin(phi)
    return SwarmState(p, v, 0.0)


def desired_velocity(cfg: SwarmConfig, p: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v_des = v_i + f_rep + f_ori + f_att (Algorithm 1, lines 8-18), before the speed limit.

    p, v: (B, L, 3). Zones are tested in order: repulsion, else orientation, else attraction.
    """
    k = 3 if cfg.dims == 3 else 2
    d = p[:, :, None, :k] - p[:, None, :, :k]  # (B, L, L, k): u_i - u_j
    dist = np.sqrt(np.sum(d**2, axis=-1))  # (B, L, L)
    L = p.shape[1]
    not_self = ~np.eye(L, dtype=bool)[None]
    rep = (dist < cfg.r_rep_m) & not_self
    ori = (~rep) & (dist < cfg.r_ori_m) & not_self
    att = (~rep) & (~ori) & (dist < cfg.r_att_m) & not_self
    # sum_j m_ij (u_i - u_j) = u_i * sum_j m_ij - (m @ u)_i: a matmul, not a (B, L, L, 3) reduction.
    w = rep.astype(float) - att.astype(float)  # +1 repulsion, -1 attraction
    f_rep_att = p * w.sum(axis=-1, keepdims=True) - w @ p
    f_ori = ori.astype(float) @ v
    if cfg.dims == 2:
        f_rep_att[..., 2] = 0.0
    return v + f_rep_att + f_ori


def step(cfg: SwarmConfig, state: SwarmState, out: SwarmState | None = None) -> SwarmState:
    """Advance every swarm in the batch by one Δt (Algorithm 1, lines 19-23)."""
    p, v = state.p_m, state.v_m_s
    v_des = desired_velocity(cfg, p, v)
    # limit_speed only rescales v_des; the heading is all limit_turning uses.
    phi_cur = np.arctan2(v[..., 1], v[..., 0])
    phi_des = np.arctan2(v_des[..., 1], v_des[..., 0])
    dphi = phi_des - phi_cur
    if cfg.wrap_heading:
        # Wrap to (-pi, pi] so a UAV turns the short way round (REFERENCE.md, "Heading wrap").
        dphi = np.pi - np.mod(np.pi - dphi, 2 * np.pi)
    dphi = np.clip(dphi, -cfg.theta_max_rad, cfg.theta_max_rad)
    phi = phi_cur + dphi
    v_new = np.zeros_like(v)
    v_new[..., 0] = cfg.v_max_m_s * np.cos(phi)
    v_new[..., 1] = cfg.v_max_m_s * np.sin(phi)
    p_new = p + v_new * cfg.dt_s
    if cfg.dims == 3:
        p_new[..., 2] = np.clip(p_new[..., 2], cfg.z_min_m, cfg.z_max_m)
    if out is None:
        return SwarmState(p_new, v_new, state.t_s + cfg.dt_s)
    out.p_m[...] = p_new
    out.v_m_s[...] = v_new
    out.t_s = state.t_s + cfg.dt_s
    return out


def rollout(cfg: SwarmConfig, state: SwarmState, n_steps: int, include_start: bool = True):
    """Run n_steps from `state`. Returns (p, v) of shape (B, T, L, 3) with T = n_steps (+1)."""
    ps, vs = ([state.p_m.copy()], [state.v_m_s.copy()]) if include_start else ([], [])
    s = state
    for _ in range(n_steps):
        s = step(cfg, s)
        ps.append(s.p_m)
        vs.append(s.v_m_s)
    return np.stack(ps, axis=1), np.stack(vs, axis=1)


class Swarm:
    """A single live swarm (batch of one) that steps in place; what `covert sim` drives."""

    def __init__(self, cfg: SwarmConfig = SwarmConfig(), seed: int = 0):
        self.cfg = cfg
        self.state = init_state(cfg, [seed])

    @property
    def t_s(self) -> float:
        return self.state.t_s

    @property
    def p_m(self) -> np.ndarray:
        """(L, 3) ENU positions."""
        return self.state.p_m[0]

    @property
    def v_m_s(self) -> np.ndarray:
        """(L, 3) ENU velocities."""
        return self.state.v_m_s[0]

    def step(self) -> None:
        self.state = step(self.cfg, self.state)
