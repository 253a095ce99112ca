"""The terrestrial ad-hoc network (Section II-B): SNR, links and the rate each node gets.

    γ_{i→j} = P_i · D_ij^(−η̃) / (N_0 · B)          (ν_ij = 1: the mean small-scale fading)
    M̃_i = {j ≠ i : γ_{i→j} ≥ γ̃},  the network needs |M̃_i| ≥ M̄ for every node i.

D_ij ≥ ‖w_i − w_j‖ is the effective distance (obstacles lengthen the path); here
D_ij = detour · ‖w_i − w_j‖ with detour ≥ 1. A node's rate is the Shannon rate
B·log2(1 + γ) on the weakest of the M̄ links it must keep (to its M̄-th nearest neighbour), and 0
when that link falls under γ̃: the rate it can sustain to each of its required neighbours.

The paper leaves η̃, γ̃, M̄ and B open. Defaults (documented choices): η̃ = 4 (two-ray ground
reflection, the usual exponent between antennas near the ground), B = 10 MHz, γ̃ = 0 dB, M̄ = 2,
detour 1. With Table III's P̃_det = 1 µW a node 100 m from the nearest UAV may use 100 µW, which
over a 75 m link gives γ ≈ 19 dB, so descaling the power costs rate in proportion, visibly.

Shapes: node positions (N, 3) or (B, N, 3) ENU m; powers (..., N, H) watts.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from covert.power import N0_DBM_HZ
from covert.types import check_positions


@dataclass(frozen=True)
class NetworkConfig:
    """Ground-network parameters: eta_ground η̃, bandwidth_hz B, snr_min_db γ̃, min_links M̄,
    n0_dbm_hz N_0 (Table III), detour = D_ij / ‖w_i − w_j‖ ≥ 1."""

    eta_ground: float = 4.0
    bandwidth_hz: float = 10e6
    snr_min_db: float = 0.0
    min_links: int = 2
    n0_dbm_hz: float = N0_DBM_HZ
    detour: float = 1.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.eta_ground) and self.eta_ground > 0):
            raise ValueError(f"eta_ground must be > 0, got {self.eta_ground}")
        if not (np.isfinite(self.bandwidth_hz) and self.bandwidth_hz > 0):
            raise ValueError(f"bandwidth_hz must be > 0, got {self.bandwidth_hz}")
        if not np.isfinite(self.snr_min_db):
            raise ValueError(f"snr_min_db must be finite, got {self.snr_min_db}")
        if int(self.min_links) < 1:
            raise ValueError(f"min_links must be >= 1, got {self.min_links}")
        if not (np.isfinite(self.detour) and self.detour >= 1.0):
            raise ValueError(f"detour must be >= 1 (effective distance >= straight line), got {self.detour}")

    @property
    def noise_w(self) -> float:
        """N_0 · B in watts."""
        return 10.0 ** ((self.n0_dbm_hz - 30.0) / 10.0) * self.bandwidth_hz

    @property
    def snr_min(self) -> float:
        return 10.0 ** (self.snr_min_db / 10.0)


def effective_distance_m(nodes_p, cfg: NetworkConfig = NetworkConfig()) -> np.ndarray:
    """D_ij for every pair: (..., N, N) metres, inf on the diagonal (no link to oneself)."""
    w = check_positions(nodes_p, "node positions")
    if w.ndim < 2 or w.shape[-2] == 0:
        raise ValueError(f"node positions must have shape (..., N >= 1, 3), got {w.shape}")
    d = np.sqrt(np.sum((w[..., :, None, :] - w[..., None, :, :]) ** 2, axis=-1)) * cfg.detour
    n = w.shape[-2]
    d[..., np.arange(n), np.arange(n)] = np.inf
    return d


def required_link_m(nodes_p, cfg: NetworkConfig = NetworkConfig()) -> np.ndarray:
    """Effective distance from each node to its M̄-th nearest neighbour: (..., N) metres."""
    d = effective_distance_m(nodes_p, cfg)
    n = d.shape[-1]
    if n - 1 < cfg.min_links:
        raise ValueError(f"{n} node(s) cannot give each node min_links = {cfg.min_links} neighbours")
    return np.sort(d, axis=-1)[..., cfg.min_links - 1]


def snr(power_w, d_m, cfg: NetworkConfig = NetworkConfig()) -> np.ndarray:
    """γ = P · d^(−η̃) / (N_0 B); power_w and d_m broadcast; linear (not dB)."""
    return np.asarray(power_w, float) * np.power(np.asarray(d_m, float), -cfg.eta_ground) / cfg.noise_w


def links(power_w, nodes_p, cfg: NetworkConfig = NetworkConfig()) -> np.ndarray:
    """The link sets M̃_i as a matrix: (..., N, N) bool, [i, j] = γ_{i→j} ≥ γ̃, for powers (..., N) W."""
    p = np.asarray(power_w, float)
    d = effective_distance_m(nodes_p, cfg)
    return snr(p[..., :, None], d, cfg) >= cfg.snr_min


def nominal_power_w(nodes_p, cfg: NetworkConfig = NetworkConfig()) -> np.ndarray:
    """The least power that gives each node M̄ links: γ̃ N_0 B D_(M̄)^η̃, (..., N) watts."""
    return cfg.snr_min * cfg.noise_w * np.power(required_link_m(nodes_p, cfg), cfg.eta_ground)


def rate_bps(power_w, nodes_p, cfg: NetworkConfig = NetworkConfig()) -> np.ndarray:
    """Shannon rate on each node's M̄-th link at its power: (..., N, H) bit/s for power (..., N, H).

    Zero where γ < γ̃ (the node cannot keep its M̄ links at that power).
    """
    p = np.asarray(power_w, float)
    d_req = required_link_m(nodes_p, cfg)  # (..., N)
    g = snr(p, d_req[..., None], cfg)
    return np.where(g >= cfg.snr_min, cfg.bandwidth_hz * np.log2(1.0 + g), 0.0)


def connected_fraction(power_w, nodes_p, cfg: NetworkConfig = NetworkConfig()) -> np.ndarray:
    """Fraction of nodes that keep their M̄ links, per step: (..., H)."""
    p = np.asarray(power_w, float)
    g = snr(p, required_link_m(nodes_p, cfg)[..., None], cfg)
    return np.mean(g >= cfg.snr_min, axis=-2)
