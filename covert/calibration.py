"""Offline calibration of the adaptive allocator's margins (`covert.adaptive.Margin`).

Split conformal on validation runs, never test runs. The radii are r_k = α·s_k,
s_k the q-quantile of the per-step forecast error over validation runs and UAVs (per Δt). For
each validation run, α*_b is the smallest α at which no node is detected at any step (detection
can only fall as α grows; `run_scores` solves for it exactly, per node, UAV and step). α is then
the smallest value that leaves at most c runs detected, with c the largest count whose exact
one-sided Clopper-Pearson bound at `confidence` stays under the target: with that confidence over
the calibration draw, held-out P_det ≤ target. confidence=None gives the plain conformal quantile
⌈(n+1)(1 − target)⌉ / n. `Calibrator` picks q on one part of the validation runs and α on the rest.

Margins are per step, shared by the UAVs; `run_scores` also takes per-UAV scales (B, L, H), e.g.
from a forecast's spread. The online counterpart (margins that follow the realised errors of a
stream) warm-starts from a margin saved here (`Margin.save`).
"""
from __future__ import annotations

import numpy as np

from covert.adaptive import AdaptiveAllocator, Margin, check_heading_mode, kinematic_distance_m, reach_m
from covert.detection import clopper_pearson_upper, grid_steps, power_fraction
from covert.power import ETA, P_DET_W, P_MAX_W, min_distance_m, power_from_distance_w, safe_power_w
from covert.types import check_positions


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


def _alpha_bound(rho, zz, a, b, d):
    """The α at which sqrt(max(ρ − α a, 0)² + max(z − α b, 0)²) falls to d (0 if it starts below).

    All arrays broadcast; a, b > 0 are the horizontal and vertical scales, d >= 0 the true distance.
    The distance falls strictly until both terms are zero, so the solution is unique: the smaller
    root of the quadratic while both terms are positive, else the one-term root after the first
    term has run out.
    """
    A = a * a + b * b
    Bq = rho * a + zz * b
    C = rho * rho + zz * zz - d * d
    both = (Bq - np.sqrt(np.maximum(Bq * Bq - A * C, 0.0))) / A
    t_h, t_z = rho / a, zz / b
    t_lo = np.minimum(t_h, t_z)
    rest = np.where(t_h <= t_z, zz - t_lo * b, rho - t_lo * a)  # the term left at t_lo
    one = np.where(t_h <= t_z, (zz - d) / b, (rho - d) / a)
    alpha = np.where(rest * rest <= d * d, both, one)
    return np.where(C <= 0.0, 0.0, np.maximum(alpha, 0.0))


def run_scores(pred_p, true_p, nodes_p, s_h, s_z, dt_s: float = 0.1, grid_s: float = 0.1,
               p_max_w: float = P_MAX_W, p_det_w: float = P_DET_W, eta: float = ETA,
               v_max_m_s: float | None = None, vz_max_m_s: float = 0.0, chunk_runs: int = 64,
               turn_rad_s: float | None = None, heading_scale: float = 0.0,
               heading_mode: str = "grow") -> np.ndarray:
    """Per run: the smallest α at which no node is detected on the grid (exact). (B,)

    pred_p, true_p: (B, L, H, 3); nodes_p: (N, 3) or (B, N, 3); s_h, s_z: (H,) or (B, L, H) m.
    Node n is detected at step k iff every UAV's worst-case distance exceeds the true nearest
    distance (and the true safe power is under P_max), i.e. iff α < min_l α_l with α_l from
    `_alpha_bound`; the run's score is the largest such bound over nodes and grid steps. With a
    reach bound (v_max_m_s) a UAV's worst-case distance is the larger of two lower bounds, so
    its α_l is the larger of the two α's. With turn_rad_s too, the kinematic set
    (covert.adaptive.kinematic_distance_m) grown by α·(s_h,1 + v·(k − 1)·dt·heading_scale) is a
    third bound (the margin's heading_rad is α·heading_scale). heading_mode "rotate": the set is
    turned by up to ±heading_scale rad (fixed, not scaled by α; the margin's heading_rad is
    heading_scale) and grown by α·s_h,1 only.
    """
    check_heading_mode(heading_mode)
    rotate = heading_mode == "rotate"
    pred_p = check_positions(pred_p, "predicted positions")
    B, L, H, _ = pred_p.shape
    idx = grid_steps(H, dt_s, grid_s)
    nodes_p = np.broadcast_to(np.asarray(nodes_p, float), (B,) + np.shape(nodes_p)[-2:])
    sh_all = np.maximum(np.broadcast_to(np.asarray(s_h, float), (B, L, H)), 1e-9)
    sz_all = np.maximum(np.broadcast_to(np.asarray(s_z, float), (B, L, H)), 1e-9)
    sh, sz = sh_all[..., idx], sz_all[..., idx]
    if v_max_m_s is not None:
        gh, gz = (g[idx] for g in reach_m(H, dt_s, v_max_m_s, vz_max_m_s))
    d_true = min_distance_m(nodes_p, true_p)[..., idx]  # (B, N, K)
    capped = power_from_distance_w(d_true, p_max_w, p_det_w, eta) >= p_max_w  # never detectable there
    out = np.empty(B)
    for b0 in range(0, B, chunk_runs):
        b1 = min(B, b0 + chunk_runs)
        diff = pred_p[b0:b1, None, :, idx] - nodes_p[b0:b1, :, None, None, :]  # (b, N, L, K, 3)
        rho = np.sqrt(diff[..., 0] ** 2 + diff[..., 1] ** 2)
        zz = np.abs(diff[..., 2])
        dt = d_true[b0:b1, :, None]
        al = _alpha_bound(rho, zz, sh[b0:b1, None], sz[b0:b1, None], dt)  # (b, N, L, K)
        if v_max_m_s is not None:
            d1 = pred_p[b0:b1, None, :, :1] - nodes_p[b0:b1, :, None, None, :]  # (b, N, L, 1, 3)
            rho1 = np.maximum(np.sqrt(d1[..., 0] ** 2 + d1[..., 1] ** 2) - gh, 0.0)  # (b, N, L, K)
            z1 = np.maximum(np.abs(d1[..., 2]) - gz, 0.0)
            a1 = _alpha_bound(rho1, z1, sh_all[b0:b1, None, :, :1], sz_all[b0:b1, None, :, :1], dt)
            al = np.maximum(al, a1)
            if turn_rad_s is not None and H > 1:
                dk, dzk = kinematic_distance_m(nodes_p[b0:b1], pred_p[b0:b1], v_max_m_s, turn_rad_s, dt_s,
                                               heading_scale if rotate else 0.0)
                a_k = sh_all[b0:b1, None, :, :1] + (0.0 if rotate else v_max_m_s * (idx * dt_s) * heading_scale)
                zk = np.maximum(dzk[..., None] - gz, 0.0)
                al = np.maximum(al, _alpha_bound(dk[..., idx], zk, a_k, sz_all[b0:b1, None, :, :1], dt))
        per_nk = np.where(capped[b0:b1], 0.0, al.min(axis=2))  # (b, N, K)
        out[b0:b1] = per_nk.max(axis=(1, 2))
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
              p_max_w: float = P_MAX_W, p_det_w: float = P_DET_W, eta: float = ETA,
              v_max_m_s: float | None = None, vz_max_m_s: float = 0.0) -> Margin:
    """Calibrate per-step margins on validation runs (pred_p, true_p (B, L, H, 3); nodes (B, N, 3)).
    One shape (quantile), all runs for α; `Calibrator` also chooses the shape."""
    s_h, s_z = error_scales(pred_p, true_p, quantile)
    scores = run_scores(pred_p, true_p, nodes_p, s_h, s_z, dt_s, grid_s, p_max_w, p_det_w, eta,
                        v_max_m_s, vz_max_m_s)
    alpha = choose_alpha(scores, target, confidence)
    return Margin(dt_s, alpha * s_h, alpha * s_z, alpha, target, confidence, quantile,
                  int(np.shape(pred_p)[0]), predictor, v_max_m_s, vz_max_m_s)


class Calibrator:
    """Validation runs kept for calibrating margins at several targets (the frontier).

    pred_p, true_p: (B, L, H, 3) forecast and true positions of validation runs; nodes_p:
    (B, N, 3). The runs are split in two: the first `select_frac` of them (set A) give, for each
    candidate shape (error quantile q, and with turn_rad_s the heading scale of the kinematic
    bound), the per-step scales s_k and the choice of shape (the one whose conformal margin at the
    target leaves A's nodes the most power); the rest (set B) only choose α, with the
    Clopper-Pearson rule of `choose_alpha`. So the shape is chosen without looking at the runs
    that certify P_det, and the bound on held-out P_det stays honest. Set B is scored only for
    the shapes chosen (lazily). heading_mode (the kinematic bound's heading error, see
    `run_scores`): "rotate" (default: the heading scale is a fixed heading error in rad, the set
    turned by it) or "grow" (the previous sessions' margins: grown by α·scale·v·(k − 1)·dt).
    """

    def __init__(self, pred_p, true_p, nodes_p, quantiles=(0.9, 0.97, 0.99, 0.995, 1.0),
                 dt_s: float = 0.1, grid_s: float = 0.1, predictor: str = "", select_frac: float = 1 / 3,
                 p_max_w: float = P_MAX_W, p_det_w: float = P_DET_W, eta: float = ETA,
                 v_max_m_s: float | None = None, vz_max_m_s: float = 0.0, turn_rad_s: float | None = None,
                 heading_scales=(0.05, 0.1, 0.2), heading_mode: str = "rotate"):
        pred_p = check_positions(pred_p, "predicted positions")
        true_p = check_positions(true_p, "true positions")
        B = pred_p.shape[0]
        nodes_p = np.broadcast_to(np.asarray(nodes_p, float), (B,) + np.shape(nodes_p)[-2:])
        if not 0.0 < select_frac < 1.0:
            raise ValueError(f"select_frac must be in (0, 1), got {select_frac}")
        if turn_rad_s is not None and v_max_m_s is None:
            raise ValueError("turn_rad_s (the kinematic bound) needs v_max_m_s")
        nA = int(round(B * select_frac))
        if nA < 1 or B - nA < 1:
            raise ValueError(f"need at least 2 validation runs to split, got {B}")
        self.A, self.B = slice(0, nA), slice(nA, B)
        self.pred_p, self.true_p, self.nodes_p = pred_p, true_p, nodes_p
        self.dt_s, self.grid_s, self.predictor = dt_s, grid_s, predictor
        self.power = (p_max_w, p_det_w, eta)
        self.reach = (v_max_m_s, vz_max_m_s)
        self.turn_rad_s = turn_rad_s
        check_heading_mode(heading_mode)
        self.heading_mode = heading_mode
        self.true_w = safe_power_w(nodes_p, true_p, *self.power)
        psis = (0.0,) if turn_rad_s is None else tuple(float(x) for x in heading_scales)
        self.shapes: dict = {}  # (q, heading scale) -> (s_h, s_z, {split: scores})
        for q in quantiles:
            s_h, s_z = error_scales(pred_p[self.A], true_p[self.A], q)
            for psi in psis:
                self.shapes[(q, psi)] = (s_h, s_z, {"A": self._scores(self.A, s_h, s_z, psi)})
        self._best: dict = {}

    def _scores(self, sl: slice, s_h, s_z, psi: float) -> np.ndarray:
        return run_scores(self.pred_p[sl], self.true_p[sl], self.nodes_p[sl], s_h, s_z, self.dt_s, self.grid_s,
                          *self.power, *self.reach, turn_rad_s=self.turn_rad_s, heading_scale=psi,
                          heading_mode=self.heading_mode)

    @property
    def n_select(self) -> int:
        return self.A.stop

    @property
    def n_certify(self) -> int:
        return self.B.stop - self.B.start

    def margin_for(self, shape, target: float, confidence: float | None = 0.95, split: str = "B") -> Margin:
        """The margin of `shape` ((q, heading scale), or q alone) with α chosen on set `split` ('A' or 'B')."""
        shape = shape if isinstance(shape, tuple) else next(k for k in self.shapes if k[0] == shape)
        s_h, s_z, scores = self.shapes[shape]
        sl = self.A if split == "A" else self.B
        if split not in scores:
            scores[split] = self._scores(sl, s_h, s_z, shape[1])
        a = choose_alpha(scores[split], target, confidence)
        heading = shape[1] if self.heading_mode == "rotate" else a * shape[1]
        return Margin(self.dt_s, a * s_h, a * s_z, a, target, confidence, shape[0], len(scores[split]),
                      self.predictor, *self.reach, self.turn_rad_s, heading, self.heading_mode)

    def fraction(self, m: Margin, split: str = "A") -> float:
        sl = self.A if split == "A" else self.B
        tx = AdaptiveAllocator(m, *self.power).transmit_w(self.pred_p[sl], self.nodes_p[sl], self.dt_s)
        return float(power_fraction(tx, self.true_w[sl]).mean())

    def best_shape(self, target: float = 0.01) -> tuple:
        """The shape that, calibrated by plain conformal on set A, leaves A's nodes the most power."""
        if target not in self._best:
            self._best[target] = max(self.shapes, key=lambda k: self.fraction(self.margin_for(k, target, None, "A")))
        return self._best[target]

    def best_quantile(self, target: float = 0.01) -> float:
        return float(self.best_shape(target)[0])

    def margin(self, target: float = 0.01, confidence: float | None = 0.95) -> Margin:
        return self.margin_for(self.best_shape(target), target, confidence, "B")
