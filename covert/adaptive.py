"""An allocator whose margin follows how wrong the forecast is likely to be.

One λ for every node and step wastes power on far nodes and is too little for near ones: a
detection needs the nearest UAV to be more than 1/λ times closer than predicted. Instead, at step
k each predicted UAV position is widened into a cylinder (`Margin`: horizontal radius r_h,k,
vertical half-height r_z,k), optionally bounded by the UAVs' top speed and kinematics, and each
node gets the safe power for the worst place in them, P_n,k = min(P_max, P̃_det · d_worst,n,k^η).
The nearest worst case d_worst and its bounds (the maths, and the pruning that makes it cheap) are
in `covert.nearest`; its functions and HEADING_MODES are re-exported here (`from covert.adaptive
import worst_case_distance_m` keeps working), its pruning constants are not: a caller that changes
them sets covert.nearest's.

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

from covert.nearest import (
    HEADING_MODES,
    check_heading_mode,
    kinematic_distance_m,
    kinematic_sets,
    reach_m,
    worst_case_distance_m,
)
from covert.power import ETA, P_DET_W, P_MAX_W, check_power_params, power_from_distance_w
from covert.types import Nodes, PowerPlan

__all__ = ["HEADING_MODES", "AdaptiveAllocator", "Margin", "check_heading_mode", "kinematic_distance_m",
           "kinematic_sets", "reach_m", "worst_case_distance_m"]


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
