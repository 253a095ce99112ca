"""The radar stand-in between the receiver and the tracker (the paper's assumption A1).

`RadarModel(cfg).observe(t_ns, reports)` takes the position reports that arrived by t_ns and
returns what the radar delivers at t_ns: each report detected with probability p_detect,
its ENU position perturbed by N(0, sigma_m^2) per axis and its reported velocity (when finite)
by N(0, sigma_v_m_s^2) (default sigma_m / 10 per second: 0.5 m/s at 5 m), delivered latency_s later (keeping its
own t_ns, the measurement time, so the tracker applies it where it belongs), plus clutter:
false reports with sysid 0 (no UAV), uniform over `clutter_box_m`, Poisson at clutter_per_s.
Only `p_enu_m` and `v_enu_m_s` are perturbed (lat/lon/alt are left as sent). All settings zero
(sigma 0, p_detect 1, no latency, no clutter)
pass the reports through unchanged, so SITL or real streams can go straight in.
"""
from __future__ import annotations

import heapq
from collections import Counter
from dataclasses import dataclass, replace

import numpy as np

from link.types import PositionReport

CLUTTER_SYSID = 0


@dataclass(frozen=True)
class RadarConfig:
    """sigma_m: position noise std per ENU axis (m); sigma_v_m_s: reported-velocity noise std per
    axis (m/s; None: sigma_m / 10 s); p_detect: detection probability;
    latency_s: delivery delay (s); clutter_per_s: mean false reports per second;
    clutter_box_m: ((x0, x1), (y0, y1), (z0, z1)) ENU box clutter is drawn in; seed: RNG seed."""

    sigma_m: float = 5.0
    p_detect: float = 1.0
    latency_s: float = 0.0
    clutter_per_s: float = 0.0
    seed: int = 0
    clutter_box_m: tuple = ((0.0, 500.0), (0.0, 500.0), (50.0, 150.0))
    sigma_v_m_s: float | None = None

    def __post_init__(self) -> None:
        if self.sigma_v_m_s is not None and not (np.isfinite(self.sigma_v_m_s) and self.sigma_v_m_s >= 0):
            raise ValueError(f"RadarConfig.sigma_v_m_s must be >= 0 (m/s) or None, got {self.sigma_v_m_s!r}")
        if not (np.isfinite(self.sigma_m) and self.sigma_m >= 0):
            raise ValueError(f"RadarConfig.sigma_m must be >= 0 (m), got {self.sigma_m!r}")
        if not 0.0 <= self.p_detect <= 1.0:
            raise ValueError(f"RadarConfig.p_detect must be in [0, 1], got {self.p_detect!r}")
        if not (np.isfinite(self.latency_s) and self.latency_s >= 0):
            raise ValueError(f"RadarConfig.latency_s must be >= 0 (s), got {self.latency_s!r}")
        if not (np.isfinite(self.clutter_per_s) and self.clutter_per_s >= 0):
            raise ValueError(f"RadarConfig.clutter_per_s must be >= 0, got {self.clutter_per_s!r}")
        box = np.asarray(self.clutter_box_m, float)
        if box.shape != (3, 2) or not np.all(box[:, 1] >= box[:, 0]):
            raise ValueError(f"RadarConfig.clutter_box_m must be ((x0, x1), (y0, y1), (z0, z1)) with lo <= hi, "
                             f"got {self.clutter_box_m!r}")

    @property
    def velocity_sigma_m_s(self) -> float:
        return self.sigma_m / 10.0 if self.sigma_v_m_s is None else float(self.sigma_v_m_s)

    @property
    def passthrough(self) -> bool:
        return self.sigma_m == 0 and self.velocity_sigma_m_s == 0 and self.p_detect == 1 and self.latency_s == 0 and self.clutter_per_s == 0


class RadarModel:
    """Seeded radar stand-in. `.stats`: Counter with in, detected, missed, clutter, delivered."""

    def __init__(self, cfg: RadarConfig | None = None):
        self.cfg = cfg or RadarConfig()
        self.rng = np.random.default_rng(self.cfg.seed)
        self._pending: list = []      # heap of (deliver_ns, seq, report)
        self._seq = 0
        self._last_ns: int | None = None
        self.stats: Counter = Counter({k: 0 for k in ("in", "detected", "missed", "clutter", "delivered")})

    def observe(self, t_ns: int, reports) -> list[PositionReport]:
        """Reports that arrived by t_ns (integer ns) -> the reports the radar delivers at t_ns,
        in measurement-time order."""
        cfg, t_ns = self.cfg, int(t_ns)
        reports = list(reports)
        self.stats["in"] += len(reports)
        if cfg.passthrough:
            self.stats["detected"] += len(reports)
            self.stats["delivered"] += len(reports)
            return reports
        lat_ns = int(round(cfg.latency_s * 1e9))
        for r in reports:
            if cfg.p_detect < 1.0 and self.rng.random() >= cfg.p_detect:
                self.stats["missed"] += 1
                continue
            self.stats["detected"] += 1
            p = np.asarray(r.p_enu_m, float)
            if cfg.sigma_m > 0:
                p = p + cfg.sigma_m * self.rng.standard_normal(3)
            v = np.asarray(r.v_enu_m_s, float)
            sv = cfg.velocity_sigma_m_s
            if sv > 0 and v.shape == (3,) and np.all(np.isfinite(v)):
                v = v + sv * self.rng.standard_normal(3)
            self._push(int(r.t_ns) + lat_ns, replace(r, p_enu_m=p, v_enu_m_s=v))
        if cfg.clutter_per_s > 0 and self._last_ns is not None and t_ns > self._last_ns:
            n = self.rng.poisson(cfg.clutter_per_s * (t_ns - self._last_ns) * 1e-9)
            box = np.asarray(cfg.clutter_box_m, float)
            for _ in range(n):
                t_meas = int(self.rng.integers(self._last_ns, t_ns)) + 1
                p = box[:, 0] + (box[:, 1] - box[:, 0]) * self.rng.random(3)
                self._push(t_meas + lat_ns, clutter_report(t_meas, p))
                self.stats["clutter"] += 1
        self._last_ns = t_ns if self._last_ns is None else max(self._last_ns, t_ns)
        out = []
        while self._pending and self._pending[0][0] <= t_ns:
            out.append(heapq.heappop(self._pending)[2])
        out.sort(key=lambda r: r.t_ns)
        self.stats["delivered"] += len(out)
        return out

    def _push(self, deliver_ns: int, r: PositionReport) -> None:
        heapq.heappush(self._pending, (deliver_ns, self._seq, r))
        self._seq += 1


def clutter_report(t_ns: int, p_enu_m) -> PositionReport:
    """A false report (sysid 0, no UAV) at ENU position p_enu_m; geodetic fields are NaN."""
    nan = float("nan")
    return PositionReport(sysid=CLUTTER_SYSID, compid=0, t_ns=int(t_ns), time_boot_ms=0, lat_deg=nan,
                          lon_deg=nan, alt_m=nan, relative_alt_m=nan, p_enu_m=np.asarray(p_enu_m, float),
                          v_enu_m_s=np.full(3, nan), hdg_deg=None)


def truth_reports(t_ns: int, p_enu_m, v_enu_m_s=None, sysids=None) -> list[PositionReport]:
    """Reports straight from simulated truth (no MAVLink): p_enu_m (L, 3), v_enu_m_s (L, 3) or
    None (no velocity reported: NaN, so the tracker uses positions only); sysids default 1..L.
    Geodetic fields are NaN (not needed by the tracker)."""
    p = np.asarray(p_enu_m, float).reshape(-1, 3)
    v = np.full_like(p, np.nan) if v_enu_m_s is None else np.asarray(v_enu_m_s, float).reshape(-1, 3)
    ids = list(range(1, len(p) + 1)) if sysids is None else [int(s) for s in sysids]
    if len(ids) != len(p) or v.shape != p.shape:
        raise ValueError(f"truth_reports needs matching shapes: {len(ids)} sysids, p {p.shape}, v {v.shape}")
    nan = float("nan")
    return [PositionReport(sysid=s, compid=1, t_ns=int(t_ns), time_boot_ms=int(t_ns // 1_000_000), lat_deg=nan,
                           lon_deg=nan, alt_m=nan, relative_alt_m=nan, p_enu_m=p[i].copy(),
                           v_enu_m_s=v[i].copy(), hdg_deg=None)
            for i, s in enumerate(ids)]


def slow_schedule(T: int, L: int, rng: np.random.Generator, mean_ticks: float = 3.7,
                  sigma: float = 0.35) -> np.ndarray:
    """(T, L) bool: which of L vehicles reports at which of T ticks when telemetry is slower than
    the tick: each from its own random phase (one of the first 4 ticks), at log-normally jittered
    intervals of mean_ticks x lognormal(0, sigma) ticks (at least one). The default is about 2.7 Hz
    at 10 Hz ticks, the rate of a 2015 APM:Copter ground-station tlog."""
    m = np.zeros((T, L), bool)
    for u in range(L):
        i = int(rng.integers(0, 4))
        while i < T:
            m[i, u] = True
            i += max(1, int(round(mean_ticks * rng.lognormal(0.0, sigma))))
    return m
