"""Covert power allocation: the paper's Algorithm 2 and the fixed descaling factor λ (Section V-C).

For node n at step k (time t + k·dt), with the UAVs at u_l (ENU metres):
    w_n = max_l d_ln^(-η) = (min_l d_ln)^(-η)
    P_n = min(P_max, P̃_det / w_n) = min(P_max, P̃_det · (min_l d_ln)^η)          [watts]
P_n with true positions is the truly safe power; P̂_n with forecast positions is what the central
unit can compute. A fixed-λ allocator tells node n to transmit at most λ·P̂_n.

Everything is float64 and vectorised over (batch..., N nodes, L UAVs, H steps). The nearest-UAV
distance uses the matmul trick d² = |w|² + |u|² − 2 w·u (one (n, 5) × (5, L·H) product per block of
nodes, sized to stay in cache), then a minimum over L; nothing of size N·L·H is ever held at once.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from covert.types import Nodes, PowerPlan, check_positions

P_MAX_W = 20.0  # Table III: maximum transmit power
P_DET_W = 1e-6  # Table III: received-power threshold P̃_det (1 µW)
ETA = 1.0  # Table III: air-ground path-loss exponent
N0_DBM_HZ = -174.0  # Table III: noise spectral density
LAMBDA = 0.5  # Table III: descaling factor

_BLOCK_ELEMS = 1 << 17  # distances per block of runs (~1 MiB of float64): fits in L2


def check_power_params(p_max_w: float, p_det_w: float, eta: float) -> None:
    """Raise ValueError unless P_max > 0 W, P̃_det > 0 W and η > 0 (all finite)."""
    for name, v in (("p_max_w", p_max_w), ("p_det_w (the detection threshold P̃_det)", p_det_w), ("eta", eta)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {v}")


def check_lambda(lambda_: float) -> float:
    """Return λ as a float if it lies in (0, 1], else raise ValueError."""
    lam = float(lambda_)
    if not (0.0 < lam <= 1.0):
        raise ValueError(f"the descaling factor lambda must be in (0, 1], got {lambda_}")
    return lam


def _split_shapes(nodes_p: np.ndarray, uav_p: np.ndarray):
    """Validate shapes; return (batch_shape, N, L, H, nodes (B, N, 3) or (N, 3), uav (B, L, H, 3))."""
    w = check_positions(nodes_p, "node positions")
    u = check_positions(uav_p, "UAV positions")
    if u.ndim < 3:
        raise ValueError(f"UAV positions must have shape (..., L, H, 3), got {u.shape}")
    batch = u.shape[:-3]
    L, H = u.shape[-3], u.shape[-2]
    if w.ndim == 2:
        pass
    elif w.ndim == u.ndim - 1 and w.shape[:-2] == batch:
        w = w.reshape(-1, w.shape[-2], 3)
    else:
        raise ValueError(f"node positions must have shape (N, 3) or batch {batch} + (N, 3), got {w.shape}")
    N = w.shape[-2]
    if N == 0:
        raise ValueError("the node list is empty: at least one ground node is needed")
    B = int(np.prod(batch, dtype=np.int64))
    return batch, N, L, H, w, u.reshape(B, L, H, 3)


def min_distance_m(nodes_p, uav_p) -> np.ndarray:
    """Distance from each node to its nearest UAV at each step.

    nodes_p: (N, 3) or (B..., N, 3) ENU m; uav_p: (B..., L, H, 3) ENU m. Returns (B..., N, H) metres
    (inf where L = 0: no UAV in sight).
    """
    batch, N, L, H, w, u = _split_shapes(nodes_p, uav_p)
    B = u.shape[0]
    out = np.empty((B, N, H))
    if L == 0 or H == 0:
        out.fill(np.inf)
        return out.reshape(batch + (N, H))
    shared = w.ndim == 2
    wb = w[None] if shared else w  # (1 or B, N, 3)
    # A = [w, |w|², 1], M = [-2u, 1, |u|²]ᵀ, so A·M = |w|² − 2 w·u + |u|² = d².
    A = np.concatenate([wb, np.sum(wb * wb, -1, keepdims=True), np.ones(wb.shape[:-1] + (1,))], -1)
    uf = u.reshape(B, L * H, 3)
    M = np.concatenate([-2.0 * uf, np.ones((B, L * H, 1)), np.sum(uf * uf, -1, keepdims=True)], -1)
    M = np.ascontiguousarray(M.transpose(0, 2, 1))  # (B, 5, L·H)
    per_run = N * L * H
    if per_run <= _BLOCK_ELEMS:  # many small runs: blocks of runs
        cb = max(1, _BLOCK_ELEMS // per_run)
        for b0 in range(0, B, cb):
            b1 = min(B, b0 + cb)
            a = A if shared else A[b0:b1]
            d2 = np.matmul(a, M[b0:b1])  # (cb, N, L·H)
            np.min(d2.reshape(b1 - b0, N, L, H), axis=2, out=out[b0:b1])
    else:  # one big run: blocks of 16 nodes, laid out (L, n, H) so the minimum runs over long rows
        cn = 16
        Ml = np.ascontiguousarray(M.reshape(B, 5, L, H).transpose(0, 2, 1, 3))  # (B, L, 5, H)
        buf = np.empty((L, cn, H))
        for b in range(B):
            a_all = A[0] if shared else A[b]
            for n0 in range(0, N, cn):
                n1 = min(N, n0 + cn)
                d2 = buf if n1 - n0 == cn else np.empty((L, n1 - n0, H))
                np.matmul(a_all[None, n0:n1], Ml[b], out=d2)  # (L, n, H)
                np.min(d2, axis=0, out=out[b, n0:n1])
    np.maximum(out, 0.0, out=out)  # rounding can make d² of a coincident pair slightly negative
    np.sqrt(out, out=out)
    return out.reshape(batch + (N, H))


def power_from_distance_w(d_m, p_max_w: float = P_MAX_W, p_det_w: float = P_DET_W, eta: float = ETA) -> np.ndarray:
    """P = min(P_max, P̃_det · d^η) for nearest-UAV distances d (metres, any shape); watts."""
    check_power_params(p_max_w, p_det_w, eta)
    d = np.asarray(d_m, dtype=np.float64)
    p = d * p_det_w if eta == 1.0 else np.power(d, eta) * p_det_w
    return np.minimum(p, p_max_w, out=p)


def safe_power_w(nodes_p, uav_p, p_max_w: float = P_MAX_W, p_det_w: float = P_DET_W, eta: float = ETA) -> np.ndarray:
    """Algorithm 2: the highest power each node can use without any UAV receiving more than P̃_det.

    nodes_p: (N, 3) or (B..., N, 3) ENU m; uav_p: (B..., L, H, 3) ENU m (UAV l at t + k·dt, k = 1..H).
    Returns (B..., N, H) watts, P_n = min(P_max, P̃_det / max_l d_ln^(−η)); P_max where L = 0.
    """
    check_power_params(p_max_w, p_det_w, eta)
    return power_from_distance_w(min_distance_m(nodes_p, uav_p), p_max_w, p_det_w, eta)


@runtime_checkable
class Allocator(Protocol):
    """One verb: from a forecast and the nodes, the power plan for the horizon."""

    name: str

    def allocate(self, forecast, nodes: Nodes) -> PowerPlan: ...


@dataclass(frozen=True)
class FixedLambdaAllocator:
    """The paper's allocator: every node transmits λ·P̂_n, P̂_n from the forecast (Section V-C).

    lambda_ in (0, 1]; p_max_w, p_det_w in watts; eta the air-ground path-loss exponent.
    """

    lambda_: float = LAMBDA
    p_max_w: float = P_MAX_W
    p_det_w: float = P_DET_W
    eta: float = ETA
    name: str = "fixed"

    def __post_init__(self) -> None:
        check_lambda(self.lambda_)
        check_power_params(self.p_max_w, self.p_det_w, self.eta)

    def transmit_w(self, pred_p, nodes_p) -> np.ndarray:
        """Batched: pred_p (B..., L, H, 3), nodes_p (N, 3) or (B..., N, 3) -> (B..., N, H) watts."""
        return self.lambda_ * safe_power_w(nodes_p, pred_p, self.p_max_w, self.p_det_w, self.eta)

    def allocate(self, forecast, nodes: Nodes) -> PowerPlan:
        """forecast: a predict.types.Forecast (p_enu_m (L, H, 3)); returns a PowerPlan (N, H)."""
        p_hat = safe_power_w(nodes.p_enu_m, forecast.p_enu_m, self.p_max_w, self.p_det_w, self.eta)
        return PowerPlan(int(forecast.t_ns), self.lambda_, nodes.ids, self.lambda_ * p_hat,
                         float(forecast.dt_s), self.name, p_hat)
