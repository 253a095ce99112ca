"""An allocator whose margin follows how wrong the forecast is likely to be.

One λ for every node and step wastes power on far nodes and is too little for near ones: a
detection needs the nearest UAV to be more than 1/λ times closer than predicted. Instead, at step
k each predicted UAV position is widened into a cylinder, horizontal radius r_h,k and vertical
half-height r_z,k (the swarm holds its altitude, so the two errors differ), and each node gets
the safe power for the worst place in the cylinders:

    d_worst,n,k = min_l sqrt(max(ρ̂_ln,k − r_h,k, 0)² + max(ẑ_ln,k − r_z,k, 0)²)
    P_n,k      = min(P_max, P̃_det · d_worst,n,k^η)

where ρ̂, ẑ are the horizontal and vertical distances from node n to forecast UAV l. If every UAV
lies inside its cylinder, no node is detected (triangle inequality), whatever the node's distance.

Calibration (split conformal on validation runs, never test runs): the radii are r_k = α·s_k,
s_k the q-quantile of the per-step forecast error over validation runs and UAVs (per Δt). For
each validation run, α*_b is the smallest α at which no node is detected at any step (detection
can only fall as α grows, so bisection finds it). α is then the smallest value that leaves at most
c runs detected, with c the largest count whose exact one-sided Clopper-Pearson bound at
`confidence` stays under the target: with that confidence over the calibration draw, held-out
P_det ≤ target. confidence=None gives the plain conformal quantile ⌈(n+1)(1 − target)⌉ / n.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from covert.detection import clopper_pearson_upper, grid_steps
from covert.power import ETA, P_DET_W, P_MAX_W, check_power_params, power_from_distance_w
from covert.types import Nodes, PowerPlan, check_positions

_BLOCK_ELEMS = 1 << 19


def worst_case_distance_m(nodes_p, uav_p, radius_h_m, radius_z_m) -> np.ndarray:
    """Nearest worst-case distance from each node to the UAV cylinders.

    nodes_p: (N, 3) or (B, N, 3); uav_p: (L, H, 3) or (B, L, H, 3) ENU m; radius_h_m, radius_z_m:
    (H,), (L, H) or (B, L, H) metres (>= 0). Returns (N, H) or (B, N, H) metres; inf when L = 0.
    """
    w = check_positions(nodes_p, "node positions")
    u = check_positions(uav_p, "UAV positions")
    single = u.ndim == 3
    if single:
        u = u[None]
    if u.ndim != 4:
        raise ValueError(f"UAV positions must have shape (L, H, 3) or (B, L, H, 3), got {u.shape}")
    B, L, H, _ = u.shape
    if w.ndim == 2:
        w = np.broadcast_to(w, (B,) + w.shape)
    if w.ndim != 3 or w.shape[0] != B or w.shape[1] == 0:
        raise ValueError(f"node positions must have shape (N >= 1, 3) or ({B}, N >= 1, 3), got {w.shape}")
    rh = np.broadcast_to(np.asarray(radius_h_m, float), (B, L, H))
    rz = np.broadcast_to(np.asarray(radius_z_m, float), (B, L, H))
    if np.isnan(rh).any() or np.isnan(rz).any() or (rh < 0).any() or (rz < 0).any():
        raise ValueError("margin radii must be >= 0 metres (no NaN)")
    N = w.shape[1]
    out = np.empty((B, N, H))
    if L == 0:
        out.fill(np.inf)
        return out[0] if single else out
    cb = max(1, _BLOCK_ELEMS // max(1, N * L * H))
    cn = N if N * L * H <= _BLOCK_ELEMS else max(1, _BLOCK_ELEMS // (L * H))
    for b0 in range(0, B, cb):
        b1 = min(B, b0 + cb)
        for n0 in range(0, N, cn):
            n1 = min(N, n0 + cn)
            diff = u[b0:b1, None] - w[b0:b1, n0:n1, None, None, :]  # (b, n, L, H, 3)
            rho = np.sqrt(diff[..., 0] ** 2 + diff[..., 1] ** 2)  # (b, n, L, H)
            dh = np.maximum(rho - rh[b0:b1, None], 0.0)
            dz = np.maximum(np.abs(diff[..., 2]) - rz[b0:b1, None], 0.0)
            out[b0:b1, n0:n1] = np.sqrt(np.min(dh * dh + dz * dz, axis=2))
    return out[0] if single else out


@dataclass(frozen=True, eq=False)
class Margin:
    """Per-step margins: radius_h_m, radius_z_m (H,) metres for steps t + k·dt_s, k = 1..H.

    alpha, scale_h_m, scale_z_m: how they were made (r = alpha · scale); target, confidence,
    quantile, n_runs, predictor: the calibration that chose alpha (None if set by hand).
    """

    dt_s: float
    radius_h_m: np.ndarray
    radius_z_m: np.ndarray
    alpha: float = 1.0
    target: float | None = None
    confidence: float | None = None
    quantile: float | None = None
    n_runs: int = 0
    predictor: str = ""

    def __post_init__(self) -> None:
        rh = np.asarray(self.radius_h_m, float).ravel()
        rz = np.asarray(self.radius_z_m, float).ravel()
        if rh.shape != rz.shape or rh.size == 0:
            raise ValueError(f"radius_h_m and radius_z_m must be (H,) with H >= 1, got {rh.shape}, {rz.shape}")
        if not (np.all(np.isfinite(rh)) and np.all(np.isfinite(rz)) and rh.min() >= 0 and rz.min() >= 0):
            raise ValueError("margin radii must be finite and >= 0 metres")
        if not self.dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {self.dt_s}")
        object.__setattr__(self, "radius_h_m", rh)
        object.__setattr__(self, "radius_z_m", rz)

    @property
    def horizon_steps(self) -> int:
        return int(self.radius_h_m.size)

    @classmethod
    def linear(cls, horizon_steps: int = 100, dt_s: float = 0.1, r0_m: float = 10.0,
               growth_m_s: float = 12.0, r_z_m: float = 15.0) -> "Margin":
        """An uncalibrated margin growing linearly with lead time: r_h,k = r0 + growth·k·dt."""
        t = np.arange(1, int(horizon_steps) + 1) * dt_s
        return cls(dt_s, r0_m + growth_m_s * t, np.full(t.shape, float(r_z_m)))

    def to_json(self) -> dict:
        return {"dt_s": self.dt_s, "radius_h_m": np.round(self.radius_h_m, 4).tolist(),
                "radius_z_m": np.round(self.radius_z_m, 4).tolist(), "alpha": self.alpha,
                "target": self.target, "confidence": self.confidence, "quantile": self.quantile,
                "n_runs": self.n_runs, "predictor": self.predictor}

    @classmethod
    def from_json(cls, d: dict) -> "Margin":
        return cls(float(d["dt_s"]), np.asarray(d["radius_h_m"], float), np.asarray(d["radius_z_m"], float),
                   float(d.get("alpha", 1.0)), d.get("target"), d.get("confidence"), d.get("quantile"),
                   int(d.get("n_runs", 0)), d.get("predictor", ""))

    def save(self, path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1))

    @classmethod
    def load(cls, path) -> "Margin":
        return cls.from_json(json.loads(Path(path).read_text()))


@dataclass(frozen=True)
class AdaptiveAllocator:
    """Worst case over per-step cylinders around the forecast (module docstring); a default
    linear margin if none is given. Units: watts, metres."""

    margin: Margin | None = None
    p_max_w: float = P_MAX_W
    p_det_w: float = P_DET_W
    eta: float = ETA
    name: str = "adaptive"

    def __post_init__(self) -> None:
        check_power_params(self.p_max_w, self.p_det_w, self.eta)
        if self.margin is None:
            object.__setattr__(self, "margin", Margin.linear())

    def _radii(self, H: int, dt_s: float):
        m = self.margin
        if abs(dt_s - m.dt_s) > 1e-9:
            raise ValueError(f"forecast dt_s {dt_s} differs from the margin's dt_s {m.dt_s}")
        if H > m.horizon_steps:
            raise ValueError(f"forecast horizon {H} steps exceeds the margin's {m.horizon_steps}")
        return m.radius_h_m[:H], m.radius_z_m[:H]

    def transmit_w(self, pred_p, nodes_p, dt_s: float | None = None) -> np.ndarray:
        """Batched: pred_p (B, L, H, 3), nodes_p (N, 3) or (B, N, 3) -> (B, N, H) watts."""
        H = np.shape(pred_p)[-2]
        rh, rz = self._radii(H, self.margin.dt_s if dt_s is None else dt_s)
        d = worst_case_distance_m(nodes_p, pred_p, rh, rz)
        return power_from_distance_w(d, self.p_max_w, self.p_det_w, self.eta)

    def allocate(self, forecast, nodes: Nodes) -> PowerPlan:
        """forecast: predict.types.Forecast (p_enu_m (L, H, 3)); returns a PowerPlan (N, H)."""
        p = self.transmit_w(forecast.p_enu_m, nodes.p_enu_m, float(forecast.dt_s))
        return PowerPlan(int(forecast.t_ns), None, nodes.ids, p, float(forecast.dt_s), self.name)


def error_scales(pred_p, true_p, quantile: float = 0.9):
    """Per-step q-quantiles of the horizontal and vertical forecast error over runs and UAVs.

    pred_p, true_p: (B, L, H, 3). Returns (s_h (H,), s_z (H,)) metres, each floored at 1 cm.
    """
    e = np.asarray(pred_p, float) - np.asarray(true_p, float)
    eh = np.sqrt(e[..., 0] ** 2 + e[..., 1] ** 2)  # (B, L, H)
    ez = np.abs(e[..., 2])
    H = e.shape[-2]
    s_h = np.quantile(eh.reshape(-1, H), quantile, axis=0)
    s_z = np.quantile(ez.reshape(-1, H), quantile, axis=0)
    return np.maximum(s_h, 0.01), np.maximum(s_z, 0.01)


def run_scores(pred_p, true_p, nodes_p, s_h, s_z, dt_s: float = 0.1, grid_s: float = 0.1,
               p_max_w: float = P_MAX_W, p_det_w: float = P_DET_W, eta: float = ETA,
               iters: int = 30, chunk_runs: int = 64) -> np.ndarray:
    """Per run: the smallest α at which no node is detected on the grid (bisection). (B,)

    pred_p, true_p: (B, L, H, 3); nodes_p: (N, 3) or (B, N, 3); s_h, s_z: (H,) or (B, L, H) m.
    Runs are independent, so they are done in chunks with their geometry computed once.
    """
    from covert.power import safe_power_w

    pred_p = check_positions(pred_p, "predicted positions")
    B, L, H, _ = pred_p.shape
    idx = grid_steps(H, dt_s, grid_s)
    nodes_p = np.broadcast_to(np.asarray(nodes_p, float), (B,) + np.shape(nodes_p)[-2:])
    sh = np.broadcast_to(np.asarray(s_h, float), (B, L, H))[..., idx]
    sz = np.broadcast_to(np.asarray(s_z, float), (B, L, H))[..., idx]
    true_w = safe_power_w(nodes_p, true_p, p_max_w, p_det_w, eta)[..., idx]  # (B, N, K)
    out = np.empty(B)
    for b0 in range(0, B, chunk_runs):
        b1 = min(B, b0 + chunk_runs)
        diff = pred_p[b0:b1, None, :, idx] - nodes_p[b0:b1, :, None, None, :]  # (b, N, L, K, 3)
        rho = np.sqrt(diff[..., 0] ** 2 + diff[..., 1] ** 2)
        zz = np.abs(diff[..., 2])
        shc, szc, tw = sh[b0:b1, None], sz[b0:b1, None], true_w[b0:b1]

        def detected(alpha):  # (b,) -> (b,) bool
            a = alpha[:, None, None, None]
            dh = np.maximum(rho - a * shc, 0.0)
            dz = np.maximum(zz - a * szc, 0.0)
            d = np.sqrt(np.min(dh * dh + dz * dz, axis=2))  # (b, N, K)
            return (tw < power_from_distance_w(d, p_max_w, p_det_w, eta)).any(axis=(-2, -1))

        n = b1 - b0
        lo, hi = np.zeros(n), np.ones(n)
        for _ in range(60):  # grow hi until every run is safe there
            bad = detected(hi)
            if not bad.any():
                break
            hi = np.where(bad, hi * 2.0, hi)
        det0 = detected(lo)
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            bad = detected(mid)
            lo, hi = np.where(bad, mid, lo), np.where(bad, hi, mid)
        out[b0:b1] = np.where(det0, hi, 0.0)
    return out


def allowed_detections(n: int, target: float = 0.01, confidence: float | None = 0.95) -> int:
    """How many of n calibration runs may stay detected (-1: not even zero is enough).

    confidence given: the largest c whose one-sided Clopper-Pearson bound at `confidence` is
    <= target; None: split conformal, n - ceil((n + 1)(1 - target)).
    """
    if not 0.0 < target < 1.0:
        raise ValueError(f"target P_det must be in (0, 1), got {target}")
    if n <= 0:
        raise ValueError("no validation runs to calibrate on")
    if confidence is None:
        return n - int(np.ceil((n + 1) * (1 - target)))
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    c = -1
    while c + 1 < n and clopper_pearson_upper(c + 1, n, confidence) <= target:
        c += 1
    return c


def choose_alpha(scores, target: float = 0.01, confidence: float | None = 0.95) -> float:
    """The smallest α leaving few enough validation runs detected (module docstring)."""
    s = np.sort(np.asarray(scores, float).ravel())[::-1]  # descending
    c = allowed_detections(s.size, target, confidence)
    if c < 0:
        return float(s[0]) * 1.0001 + 1e-9  # too few runs for the target: above every score
    return float(s[c]) * 1.0001 + 1e-12  # just above the (c+1)-th largest: c runs stay detected


def calibrate(pred_p, true_p, nodes_p, target: float = 0.01, confidence: float | None = 0.95,
              quantile: float = 0.9, dt_s: float = 0.1, grid_s: float = 0.1, predictor: str = "",
              p_max_w: float = P_MAX_W, p_det_w: float = P_DET_W, eta: float = ETA) -> Margin:
    """Calibrate per-step margins on validation runs (pred_p, true_p (B, L, H, 3); nodes (B, N, 3))."""
    s_h, s_z = error_scales(pred_p, true_p, quantile)
    scores = run_scores(pred_p, true_p, nodes_p, s_h, s_z, dt_s, grid_s, p_max_w, p_det_w, eta)
    alpha = choose_alpha(scores, target, confidence)
    return Margin(dt_s, alpha * s_h, alpha * s_z, alpha, target, confidence, quantile,
                  int(np.shape(pred_p)[0]), predictor)


class Calibrator:
    """Validation runs kept for calibrating margins at several targets (the frontier).

    pred_p, true_p: (B, L, H, 3) forecast and true positions of validation runs; nodes_p:
    (B, N, 3). For each candidate error quantile q it computes the per-step scales and the runs'
    scores once; `margin(target)` then picks, over the q's, the calibrated margin that leaves
    the validation nodes the most power (mean used fraction) -- a choice among a few shapes made
    on validation runs only.
    """

    def __init__(self, pred_p, true_p, nodes_p, quantiles=(0.9, 0.97, 0.99), dt_s: float = 0.1,
                 grid_s: float = 0.1, predictor: str = "", p_max_w: float = P_MAX_W,
                 p_det_w: float = P_DET_W, eta: float = ETA):
        from covert.power import safe_power_w

        self.pred_p = check_positions(pred_p, "predicted positions")
        self.nodes_p = np.asarray(nodes_p, float)
        self.dt_s, self.grid_s, self.predictor = dt_s, grid_s, predictor
        self.power = (p_max_w, p_det_w, eta)
        self.true_w = safe_power_w(self.nodes_p, true_p, *self.power)
        self.shapes = {}
        for q in quantiles:
            s_h, s_z = error_scales(self.pred_p, true_p, q)
            self.shapes[q] = (s_h, s_z, run_scores(self.pred_p, true_p, self.nodes_p, s_h, s_z, dt_s, grid_s,
                                                   *self.power))

    def margin_for(self, q: float, target: float, confidence: float | None = 0.95) -> Margin:
        s_h, s_z, scores = self.shapes[q]
        a = choose_alpha(scores, target, confidence)
        return Margin(self.dt_s, a * s_h, a * s_z, a, target, confidence, q, len(scores), self.predictor)

    def val_fraction(self, m: Margin) -> float:
        from covert.detection import power_fraction

        tx = AdaptiveAllocator(m, *self.power).transmit_w(self.pred_p, self.nodes_p, self.dt_s)
        return float(power_fraction(tx, self.true_w).mean())

    def margin(self, target: float = 0.01, confidence: float | None = 0.95) -> Margin:
        best = None
        for q in self.shapes:
            m = self.margin_for(q, target, confidence)
            f = self.val_fraction(m)
            if best is None or f > best[0]:
                best = (f, m)
        return best[1]
