"""The forecast type and the predictor interface."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

FORECAST_SCHEMA = {
    "type": "object",
    "title": "forecast",
    "properties": {
        "t_ns": {"type": "integer"},
        "predictor": {"type": "string"},
        "dt_s": {"type": "number"},
        "uav": {"type": "array", "items": {"type": "integer"}},
        "p_enu_m": {"type": "array"},
        "spread_m": {"type": ["array", "null"]},
        "served": {"type": "array", "items": {"type": "string"}},
    },
}


@dataclass(frozen=True, eq=False)
class Forecast:
    """Predicted positions of each tracked UAV at t + k·dt_s, k = 1..H (the `/forecast` record).

    p_enu_m: (L, H, 3) ENU metres, UAVs in the order of `uav` (sysids).
    spread_m: optional (L, H) one-sigma position spread in metres.
    served: optional, per UAV (in the order of `uav`) the name of the candidate that made its
    forecast, for a predictor that picks per UAV (predict.guard); None for a single model. It is
    written to JSON only when set, so records without it read back as before.
    """

    t_ns: int
    predictor: str
    dt_s: float
    uav: tuple[int, ...]
    p_enu_m: np.ndarray
    spread_m: np.ndarray | None = None
    served: tuple[str, ...] | None = None

    topic = "/forecast"
    schema_name = "covert.Forecast"
    json_schema = FORECAST_SCHEMA

    @property
    def horizon_steps(self) -> int:
        return int(self.p_enu_m.shape[1])

    def to_json(self) -> dict:
        d = {
            "t_ns": int(self.t_ns),
            "predictor": self.predictor,
            "dt_s": float(self.dt_s),
            "uav": [int(u) for u in self.uav],
            "p_enu_m": np.round(np.asarray(self.p_enu_m, float), 4).tolist(),
            "spread_m": None if self.spread_m is None else np.round(np.asarray(self.spread_m, float), 4).tolist(),
        }
        if self.served is not None:
            d["served"] = [str(s) for s in self.served]
        return d

    @classmethod
    def from_json(cls, d: dict) -> Forecast:
        p = np.asarray(d["p_enu_m"], float).reshape(len(d["uav"]), -1, 3)
        s = d.get("spread_m")
        served = d.get("served")
        if served is not None and len(served) != len(d["uav"]):
            raise ValueError(f"forecast 'served' has {len(served)} names for {len(d['uav'])} UAVs")
        return cls(int(d["t_ns"]), d["predictor"], float(d["dt_s"]), tuple(int(u) for u in d["uav"]), p,
                   None if s is None else np.asarray(s, float).reshape(p.shape[:2]),
                   None if served is None else tuple(str(x) for x in served))


@runtime_checkable
class Predictor(Protocol):
    """One verb: from the tracks at time t, forecast every tracked UAV over the horizon.

    Predictors that need a history (the recurrent baselines' 0.8 s window) keep it themselves
    from successive calls; `reset()` forgets it.
    """

    name: str

    def forecast(self, tracks, horizon_steps: int = 100, dt_s: float = 0.1) -> Forecast: ...

    def reset(self) -> None: ...
