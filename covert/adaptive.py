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
Optionally (Margin.v_max_m_s) the UAVs' top speed bounds the late steps too: a UAV inside its
step-1 cylinder is at step k inside that cylinder grown by v·(k − 1)·dt, so each UAV's distance
is the larger of the two worst cases (the late margins of a heavy-tailed forecast error are often
wider than what the UAV can fly).

Optionally (Margin.turn_rad_s, with v_max_m_s) the UAVs' kinematics bound them tighter: a vehicle
that flies at exactly v_max and turns at most turn_rad_s (the swarm of Algorithm 1: V_max, θ_max
per Δt, constant altitude) is, m steps after forecast step 1, inside an annular sector around its
step-1 heading (chord between the full-turn chord 2R·sin(mθ/2)-ish and m·v·Δt, at most (m + 1)θ/2
off the heading) and inside the box of its least forward and most sideways progress
(`kinematic_distance_m`, exact for the discrete dynamics). The step-1 position and heading come
from the forecast itself (steps 1 and 2), so the set is grown by r_h,1 for the position error and,
for a heading error of heading_rad, either grown further by v·(k − 1)·Δt·heading_rad
(Margin.heading_mode "grow", the files of earlier sessions) or turned by up to ±heading_rad about
its anchor ("rotate", what `covert.calibration.Calibrator` makes now: a turned set moves along its
arc, so it widens the sector instead of thickening the annulus; gkae's used power at the same
P_det 0.778 -> 0.785 on validation, 0.777 -> 0.785 held out, logs/covert/headline_s5.txt); a
third lower bound beside the cylinder and the reach ball.

The margins are calibrated offline in `covert.calibration` (split conformal on validation runs):
whatever the bounds assume, the calibrated P_det holds on held-out runs of the calibration's kind.
The kinematic bound assumes vehicles that never slow down or turn faster than turn_rad_s (the
swarm): a margin file with turn_rad_s is for such vehicles only (a hovering or slower vehicle is
outside the set's inner radius). The online learner (covert.online) drops it and learns without.

Margins are per step, shared by the UAVs; `worst_case_distance_m` and `run_scores` also take
per-UAV radii (B, L, H), e.g. from a forecast's spread.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from covert.power import ETA, P_DET_W, P_MAX_W, check_power_params, power_from_distance_w
from covert.types import Nodes, PowerPlan, check_positions

_BLOCK_ELEMS = 1 << 19
HEADING_MODES = ("grow", "rotate")


def check_heading_mode(mode: str) -> None:
    if mode not in HEADING_MODES:
        raise ValueError(f"heading_mode must be one of {HEADING_MODES}, got {mode!r}")


def reach_m(H: int, dt_s: float, v_max_m_s: float, vz_max_m_s: float):
    """Horizontal and vertical growth allowed after step 1: v·(k − 1)·dt, (H,) metres."""
    t = np.arange(H) * dt_s
    return float(v_max_m_s) * t, float(vz_max_m_s) * t


def kinematic_sets(H: int, dt_s: float, speed_m_s: float, turn_rad_s: float) -> dict:
    """The discrete kinematic set m = 0..H-1 steps after the anchor (module docstring), (H,) each:
    x_min (least forward progress), y_max (most sideways), r_in, r_out (chord), beta (half-angle)."""
    th = float(turn_rad_s) * dt_s  # turn per step
    step = float(speed_m_s) * dt_s
    m = np.arange(H)
    j = np.arange(1, H)
    x_min = np.concatenate([[0.0], np.cumsum(np.cos(np.minimum(j * th, np.pi)))]) * step
    y_max = np.concatenate([[0.0], np.cumsum(np.sin(np.minimum(j * th, np.pi / 2)))]) * step
    if th > 0:
        r_in = step * np.abs(np.sin(np.minimum(m, np.pi / th) * th / 2)) / np.sin(min(th, np.pi) / 2)
    else:
        r_in = m * step
    return {"x_min": x_min, "y_max": y_max, "r_in": np.minimum(r_in, m * step), "r_out": m * step,
            "beta": np.minimum((m + 1) * th / 2, np.pi)}


def kinematic_distance_m(nodes_p, uav_p, speed_m_s: float, turn_rad_s: float, dt_s: float = 0.1,
                         rotate_rad: float = 0.0):
    """Horizontal distance from each node to each UAV's kinematic set at each step (a lower bound
    on its true horizontal distance when the forecast's step-1 position and heading are right), and
    the step-1 vertical distance. nodes_p (B, N, 3), uav_p (B, L, H >= 2, 3). Returns
    ((B, N, L, H), (B, N, L)) metres.

    rotate_rad > 0: the distance to the union of the sets turned by up to ±rotate_rad about the
    anchor (a heading error): the sector's half-angle grows by rotate_rad, and the box is tested
    at the node's own angle ± rotate_rad (its least forward and sideways offsets over that arc), so
    the result stays a lower bound for any heading within ±rotate_rad, and never below the set's
    distance less r_out·rotate_rad (the "grow" bound). rotate_rad = 0: the set itself."""
    u = np.asarray(uav_p, float)
    w = np.asarray(nodes_p, float)
    H = u.shape[2]
    k = kinematic_sets(H, dt_s, speed_m_s, turn_rad_s)
    p1 = u[:, :, 0]
    hd = u[:, :, min(1, H - 1), :2] - p1[..., :2]
    n = np.linalg.norm(hd, axis=-1, keepdims=True)
    e = np.where(n > 1e-9, hd / np.maximum(n, 1e-12), [1.0, 0.0])  # a UAV forecast to stand still: any heading
    q = w[:, :, None, :2] - p1[:, None, :, :2]  # (B, N, L, 2)
    x = (q[..., 0] * e[:, None, :, 0] + q[..., 1] * e[:, None, :, 1])[..., None]
    y = np.abs(q[..., 1] * e[:, None, :, 0] - q[..., 0] * e[:, None, :, 1])[..., None]
    r, phi = np.hypot(x, y), np.arctan2(y, x)
    beta = k["beta"]
    if rotate_rad > 0:
        if not (np.isfinite(rotate_rad) and rotate_rad <= np.pi):
            raise ValueError(f"rotate_rad must be in [0, pi], got {rotate_rad}")
        lo, hi = np.maximum(phi - rotate_rad, 0.0), np.minimum(phi + rotate_rad, np.pi)
        x_near, x_far = r * np.cos(lo), r * np.cos(hi)  # the node's forward offset over the arc: [x_far, x_near]
        y_in = r * np.minimum(np.sin(lo), np.sin(hi))  # its least sideways offset (sin is concave on [0, pi])
        beta = np.minimum(beta + rotate_rad, np.pi)
    else:
        x_near = x_far = x
        y_in = y
    d_box = np.hypot(np.maximum(np.maximum(k["x_min"] - x_near, x_far - k["r_out"]), 0.0),
                     np.maximum(y_in - k["y_max"], 0.0))
    if rotate_rad > 0:  # the set lies within r_out of its anchor, so a turned set is within r_out·ε of it
        d0 = np.hypot(np.maximum(np.maximum(k["x_min"] - x, x - k["r_out"]), 0.0), np.maximum(y - k["y_max"], 0.0))
        d_box = np.maximum(d_box, d0 - k["r_out"] * rotate_rad)
    rho = np.clip(r * np.cos(phi - beta), k["r_in"], k["r_out"])
    d_edge = np.hypot(x - rho * np.cos(beta), y - rho * np.sin(beta))
    d_sec = np.where(phi <= beta, np.maximum(np.maximum(k["r_in"] - r, r - k["r_out"]), 0.0), d_edge)
    dz = np.abs(w[:, :, None, 2] - p1[:, None, :, 2])
    return np.maximum(d_box, d_sec), dz


def worst_case_distance_m(nodes_p, uav_p, radius_h_m, radius_z_m, v_max_m_s: float | None = None,
                          vz_max_m_s: float = 0.0, dt_s: float = 0.1, turn_rad_s: float | None = None,
                          heading_rad: float = 0.0, heading_mode: str = "grow") -> np.ndarray:
    """Nearest worst-case distance from each node to the UAV cylinders.

    nodes_p: (N, 3) or (B, N, 3); uav_p: (L, H, 3) or (B, L, H, 3) ENU m; radius_h_m, radius_z_m:
    (H,), (L, H) or (B, L, H) metres (>= 0). Returns (N, H) or (B, N, H) metres; inf when L = 0.

    v_max_m_s (optional): the UAVs' top speed. A UAV inside its step-1 cylinder cannot then be
    farther than v·(k − 1)·dt (horizontally; vz_max_m_s vertically) from it at step k, so each
    UAV's distance is also bounded below by the distance to that grown step-1 cylinder, and the
    larger of the two lower bounds is used.

    turn_rad_s (optional, with v_max_m_s): the kinematic set (`kinematic_distance_m`) is a third
    lower bound, for a heading error of heading_rad: heading_mode "grow" grows the set by
    r_h,1 + v·(k − 1)·dt·heading_rad; "rotate" takes the union of the set turned by up to
    ±heading_rad about its anchor, grown by r_h,1 only (tighter: a turned set moves along its arc).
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
    reach = v_max_m_s is not None
    check_heading_mode(heading_mode)
    rotate = heading_mode == "rotate"
    if v_max_m_s is not None:
        if not (np.isfinite(v_max_m_s) and v_max_m_s >= 0 and np.isfinite(vz_max_m_s) and vz_max_m_s >= 0):
            raise ValueError(f"v_max_m_s and vz_max_m_s must be >= 0, got {v_max_m_s}, {vz_max_m_s}")
        gh, gz = reach_m(H, dt_s, v_max_m_s, vz_max_m_s)
        rh2 = rh[..., :1] + gh  # (B, L, H): the step-1 cylinder grown by the reach
        rz2 = rz[..., :1] + gz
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
            d2 = dh * dh + dz * dz  # (b, n, L, H)
            if reach:
                dh = np.maximum(rho[..., :1] - rh2[b0:b1, None], 0.0)
                dz = np.maximum(np.abs(diff[..., :1, 2]) - rz2[b0:b1, None], 0.0)
                d2 = np.maximum(d2, dh * dh + dz * dz)
            if v_max_m_s is not None and turn_rad_s is not None and H > 1:
                dk, dzk = kinematic_distance_m(w[b0:b1, n0:n1], u[b0:b1], v_max_m_s, turn_rad_s, dt_s,
                                               heading_rad if rotate else 0.0)
                grow = rh[b0:b1, None, :, :1] + (0.0 if rotate else v_max_m_s * np.arange(H) * dt_s * heading_rad)
                dh = np.maximum(dk - grow, 0.0)
                dz = np.maximum(dzk[..., None] - rz2[b0:b1, None], 0.0)
                d2 = np.maximum(d2, dh * dh + dz * dz)
            out[b0:b1, n0:n1] = np.sqrt(np.min(d2, axis=2))
    return out[0] if single else out


@dataclass(frozen=True, eq=False)
class Margin:
    """Per-step margins: radius_h_m, radius_z_m (H,) metres for steps t + k·dt_s, k = 1..H.

    alpha, scale_h_m, scale_z_m: how they were made (r = alpha · scale); target, confidence,
    quantile, n_runs, predictor: the calibration that chose alpha (None if set by hand).
    v_max_m_s, vz_max_m_s: the UAVs' top horizontal / vertical speed used as a reach bound
    (`worst_case_distance_m`); None: no reach bound. Calibrated together with the radii.
    turn_rad_s, heading_rad, heading_mode: the kinematic bound and its heading error (rad);
    heading_mode "grow" (files without the field) or "rotate" (`worst_case_distance_m`).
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
    v_max_m_s: float | None = None
    vz_max_m_s: float = 0.0
    turn_rad_s: float | None = None
    heading_rad: float = 0.0
    heading_mode: str = "grow"

    def __post_init__(self) -> None:
        rh = np.asarray(self.radius_h_m, float).ravel()
        rz = np.asarray(self.radius_z_m, float).ravel()
        if rh.shape != rz.shape or rh.size == 0:
            raise ValueError(f"radius_h_m and radius_z_m must be (H,) with H >= 1, got {rh.shape}, {rz.shape}")
        if not (np.all(np.isfinite(rh)) and np.all(np.isfinite(rz)) and rh.min() >= 0 and rz.min() >= 0):
            raise ValueError("margin radii must be finite and >= 0 metres")
        if not self.dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {self.dt_s}")
        if self.turn_rad_s is not None and not (self.v_max_m_s is not None and np.isfinite(self.turn_rad_s)
                                                and self.turn_rad_s >= 0 and np.isfinite(self.heading_rad)
                                                and self.heading_rad >= 0):
            raise ValueError(f"turn_rad_s needs v_max_m_s and must be >= 0 rad/s with heading_rad >= 0, got "
                             f"{self.turn_rad_s}, {self.heading_rad} (v_max_m_s {self.v_max_m_s})")
        check_heading_mode(self.heading_mode)
        if self.heading_mode == "rotate" and self.heading_rad > np.pi:
            raise ValueError(f"heading_rad must be <= pi with heading_mode 'rotate', got {self.heading_rad}")
        object.__setattr__(self, "radius_h_m", rh)
        object.__setattr__(self, "radius_z_m", rz)

    @property
    def horizon_steps(self) -> int:
        return int(self.radius_h_m.size)

    @classmethod
    def linear(cls, horizon_steps: int = 100, dt_s: float = 0.1, r0_m: float = 10.0,
               growth_m_s: float = 12.0, r_z_m: float = 15.0) -> Margin:
        """An uncalibrated margin growing linearly with lead time: r_h,k = r0 + growth·k·dt."""
        t = np.arange(1, int(horizon_steps) + 1) * dt_s
        return cls(dt_s, r0_m + growth_m_s * t, np.full(t.shape, float(r_z_m)))

    def to_json(self) -> dict:
        return {"dt_s": self.dt_s, "radius_h_m": np.round(self.radius_h_m, 4).tolist(),
                "radius_z_m": np.round(self.radius_z_m, 4).tolist(), "alpha": self.alpha,
                "target": self.target, "confidence": self.confidence, "quantile": self.quantile,
                "n_runs": self.n_runs, "predictor": self.predictor, "v_max_m_s": self.v_max_m_s,
                "vz_max_m_s": self.vz_max_m_s, "turn_rad_s": self.turn_rad_s, "heading_rad": self.heading_rad,
                "heading_mode": self.heading_mode}

    @classmethod
    def from_json(cls, d: dict) -> Margin:
        return cls(float(d["dt_s"]), np.asarray(d["radius_h_m"], float), np.asarray(d["radius_z_m"], float),
                   float(d.get("alpha", 1.0)), d.get("target"), d.get("confidence"), d.get("quantile"),
                   int(d.get("n_runs", 0)), d.get("predictor", ""), d.get("v_max_m_s"),
                   float(d.get("vz_max_m_s", 0.0)), d.get("turn_rad_s"), float(d.get("heading_rad", 0.0)),
                   str(d.get("heading_mode", "grow")))

    def save(self, path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1))

    @classmethod
    def load(cls, path) -> Margin:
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
    reach_floor_m_s: float | None = None  # set per tick by covert.failsafe: the reach ball's least speed

    def __post_init__(self) -> None:
        check_power_params(self.p_max_w, self.p_det_w, self.eta)
        if self.margin is None:
            object.__setattr__(self, "margin", Margin.linear())

    @classmethod
    def from_file(cls, path, **kw) -> AdaptiveAllocator:
        """An allocator with a calibrated margin saved by `covert reproduce covert --plots DIR`
        (DIR/margin_<predictor>.json) or `Margin.save`."""
        return cls(Margin.load(path), **kw)

    def _margin(self) -> Margin:
        assert self.margin is not None  # set in __post_init__
        return self.margin

    def _radii(self, H: int, dt_s: float):
        m = self._margin()
        if abs(dt_s - m.dt_s) > 1e-9:
            raise ValueError(f"forecast dt_s {dt_s} differs from the margin's dt_s {m.dt_s}")
        if H > m.horizon_steps:
            raise ValueError(f"forecast horizon {H} steps exceeds the margin's {m.horizon_steps}")
        return m.radius_h_m[:H], m.radius_z_m[:H]

    def transmit_w(self, pred_p, nodes_p, dt_s: float | None = None) -> np.ndarray:
        """Batched: pred_p (B, L, H, 3), nodes_p (N, 3) or (B, N, 3) -> (B, N, H) watts."""
        H = np.shape(pred_p)[-2]
        m = self._margin()
        rh, rz = self._radii(H, m.dt_s if dt_s is None else dt_s)
        v, vz = m.v_max_m_s, m.vz_max_m_s
        if v is not None and m.turn_rad_s is None and self.reach_floor_m_s is not None and self.reach_floor_m_s > v:
            v, vz = float(self.reach_floor_m_s), max(vz, float(self.reach_floor_m_s))  # never the swarm's exact speed
        d = worst_case_distance_m(nodes_p, pred_p, rh, rz, v, vz, m.dt_s, m.turn_rad_s,
                                  m.heading_rad, m.heading_mode)
        return power_from_distance_w(d, self.p_max_w, self.p_det_w, self.eta)

    def allocate(self, forecast, nodes: Nodes) -> PowerPlan:
        """forecast: predict.types.Forecast (p_enu_m (L, H, 3)); returns a PowerPlan (N, H)."""
        p = self.transmit_w(forecast.p_enu_m, nodes.p_enu_m, float(forecast.dt_s))
        return PowerPlan(int(forecast.t_ns), None, nodes.ids, p, float(forecast.dt_s), self.name)
