"""Domain types emitted by `covert`: the ground nodes (`/nodes`) and the power plan (`/power`).

Frames: ENU metres about the site origin (the area of operation is [0, area_m]^2, nodes at z = 0
unless a CSV says otherwise). Powers in watts. Times in integer nanoseconds.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

NODES_SCHEMA = {
    "type": "object",
    "title": "nodes",
    "properties": {
        "t_ns": {"type": "integer"},
        "node": {"type": "array", "items": {"type": "integer"}},
        "p_enu_m": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
    },
    "required": ["t_ns", "node", "p_enu_m"],
}

POWER_SCHEMA = {
    "type": "object",
    "title": "power",
    "properties": {
        "t_ns": {"type": "integer"},
        "lambda": {"type": ["number", "null"]},
        "allocator": {"type": "string"},
        "dt_s": {"type": "number"},
        "node": {"type": "array", "items": {"type": "integer"}},
        "power_w": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
    },
    "required": ["t_ns", "lambda", "node", "power_w"],
}


def check_positions(p, name: str, ndim_last: int = 3) -> np.ndarray:
    """Return `p` as a float64 array of shape (..., 3) or raise ValueError naming `name`."""
    a = np.asarray(p, dtype=np.float64)
    if a.ndim < 1 or a.shape[-1] != ndim_last:
        raise ValueError(f"{name} must have shape (..., {ndim_last}) in ENU metres, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
        raise ValueError(f"{name} holds {bad} NaN/inf value(s); positions must be finite ENU metres")
    return a


@dataclass(frozen=True, eq=False)
class Nodes:
    """The covert ground nodes (the `/nodes` record).

    ids: node identifiers (unique ints), p_enu_m: (N, 3) ENU metres, N >= 1.
    """

    ids: tuple[int, ...]
    p_enu_m: np.ndarray

    topic = "/nodes"
    schema_name = "covert.Nodes"
    json_schema = NODES_SCHEMA

    def __post_init__(self) -> None:
        ids = tuple(int(i) for i in self.ids)
        p = check_positions(self.p_enu_m, "node positions p_enu_m")
        if p.ndim != 2:
            raise ValueError(f"node positions p_enu_m must have shape (N, 3), got {p.shape}")
        if len(ids) == 0 or p.shape[0] == 0:
            raise ValueError("the node list is empty: at least one ground node is needed")
        if len(ids) != p.shape[0]:
            raise ValueError(f"{len(ids)} node ids for {p.shape[0]} node positions; they must match")
        if len(set(ids)) != len(ids):
            raise ValueError(f"node ids must be unique, got {list(ids)}")
        p = p.copy()
        p.setflags(write=False)
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "p_enu_m", p)

    def __len__(self) -> int:
        return len(self.ids)

    @classmethod
    def uniform(cls, n: int = 25, area_m: float = 500.0, seed: int = 0, z_m: float = 0.0) -> Nodes:
        """n nodes uniform over [0, area_m]^2 at altitude z_m (Table III: 25 over 500 m at z = 0).
        Ids are 1..n."""
        if int(n) < 1:
            raise ValueError(f"the node list is empty: n must be >= 1, got {n}")
        if not area_m > 0:
            raise ValueError(f"area_m must be > 0, got {area_m}")
        p = uniform_nodes_p(int(n), float(area_m), np.random.default_rng(int(seed)), z_m)
        return cls(tuple(range(1, int(n) + 1)), p)

    @classmethod
    def from_csv(cls, path) -> Nodes:
        """Read a CSV with header `id,e_m,n_m[,u_m]` (ENU metres; u_m defaults to 0)."""
        path = Path(path)
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
        if not rows:
            raise ValueError(f"{path}: the node list is empty (expected a header id,e_m,n_m[,u_m] and rows)")
        missing = {"id", "e_m", "n_m"} - set(rows[0])
        if missing:
            raise ValueError(f"{path}: missing column(s) {sorted(missing)}; expected id,e_m,n_m[,u_m]")
        try:
            ids = tuple(int(r["id"]) for r in rows)
            p = np.array([[float(r["e_m"]), float(r["n_m"]), float(r.get("u_m") or 0.0)] for r in rows])
        except (TypeError, ValueError) as e:
            raise ValueError(f"{path}: bad value ({e}); expected integer id and numeric e_m,n_m,u_m") from None
        return cls(ids, p)

    def to_csv(self, path) -> None:
        with Path(path).open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["id", "e_m", "n_m", "u_m"])
            for i, p in zip(self.ids, self.p_enu_m):
                w.writerow([i, *(f"{x:.4f}" for x in p)])

    def to_json(self, t_ns: int = 0) -> dict:
        return {"t_ns": int(t_ns), "node": list(self.ids), "p_enu_m": np.round(self.p_enu_m, 4).tolist()}

    @classmethod
    def from_json(cls, d: dict) -> Nodes:
        return cls(tuple(d["node"]), np.asarray(d["p_enu_m"], float).reshape(-1, 3))


def uniform_nodes_p(n: int, area_m: float, rng: np.random.Generator, z_m: float = 0.0) -> np.ndarray:
    """(n, 3) positions uniform over [0, area_m]^2 at altitude z_m."""
    p = np.full((n, 3), float(z_m))
    p[:, :2] = rng.uniform(0.0, area_m, size=(n, 2))
    return p


@dataclass(frozen=True, eq=False)
class PowerPlan:
    """The transmit-power limits for every node over the horizon (the `/power` record).

    power_w: (N, H) watts; column k-1 is the limit for node `node[i]` at t_ns + k·dt_s, k = 1..H.
    lambda_: the descaling factor of a fixed-λ plan; None for allocators without one.
    safe_w: optional (N, H) predicted safe power P̂ (before any descaling or margin), watts.
    """

    t_ns: int
    lambda_: float | None
    node: tuple[int, ...]
    power_w: np.ndarray
    dt_s: float
    allocator: str = "fixed"
    safe_w: np.ndarray | None = field(default=None)

    topic = "/power"
    schema_name = "covert.PowerPlan"
    json_schema = POWER_SCHEMA

    def __post_init__(self) -> None:
        pw = np.asarray(self.power_w, dtype=np.float64)
        if pw.ndim != 2 or pw.shape[0] != len(self.node):
            raise ValueError(f"power_w must have shape (N={len(self.node)}, H), got {pw.shape}")
        if not np.all(np.isfinite(pw)) or np.any(pw < 0):
            raise ValueError("power_w must be finite and >= 0 watts")
        if not self.dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {self.dt_s}")
        object.__setattr__(self, "power_w", pw)
        object.__setattr__(self, "node", tuple(int(i) for i in self.node))

    @property
    def horizon_steps(self) -> int:
        return int(self.power_w.shape[1])

    def to_json(self) -> dict:
        return {
            "t_ns": int(self.t_ns),
            "lambda": None if self.lambda_ is None else float(self.lambda_),
            "allocator": self.allocator,
            "dt_s": float(self.dt_s),
            "node": list(self.node),
            # 6 significant digits: the limits span µW to W, so round relatively, not absolutely.
            "power_w": [[float(f"{x:.6g}") for x in row] for row in self.power_w],
        }

    @classmethod
    def from_json(cls, d: dict) -> PowerPlan:
        node = tuple(int(i) for i in d["node"])
        pw = np.asarray(d["power_w"], float).reshape(len(node), -1)
        lam = d.get("lambda")
        return cls(int(d["t_ns"]), None if lam is None else float(lam), node, pw,
                   float(d.get("dt_s", 0.1)), d.get("allocator", "fixed"))
