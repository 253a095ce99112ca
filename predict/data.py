"""Training and evaluation data: the batched swarm, seen through the radar model and the tracker.

Every sample is one window of one simulated run: the tracked states of all L UAVs over the last
W ticks before a start time t0, and the true positions over the next H ticks. Runs are fully
determined by their seed, so disjoint seed ranges give disjoint train / validation / test sets:

- training   seeds `TRAIN_SEED0 + seed*SEED_STRIDE + i` (0 + ...),
- validation seeds `VAL_SEED0 + seed*SEED_STRIDE + i`   (1 000 000 + ...),
- test       seeds `TEST_SEED0 + seed*SEED_STRIDE + i`  (2 000 000 + ...),

with `i < SEED_STRIDE` (100 000) so the three ranges never overlap.

Tracking: `tracking.batch.track_runs`, the project's vectorised tracker (the same motion model
and tuning as the live `KalmanTracker`), so predictors learn from what the CU will see.
Frames: ENU metres about the site origin; velocities m/s; dt = the swarm's Δt (0.1 s).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from link.swarm import SwarmConfig, init_state, rollout
from tracking.batch import track_runs

TRAIN_SEED0 = 0
VAL_SEED0 = 1_000_000
TEST_SEED0 = 2_000_000
SEED_STRIDE = 100_000
_CHUNK = 256  # runs simulated and tracked at once (bounds memory: covariances are (B,T,L,6,6))


def split_seeds(split: str, n_runs: int, seed: int = 0) -> np.ndarray:
    """The seeds of `n_runs` runs of one split ('train' | 'val' | 'test') for base seed `seed`."""
    base = {"train": TRAIN_SEED0, "val": VAL_SEED0, "test": TEST_SEED0}
    if split not in base:
        raise ValueError(f"split must be one of {sorted(base)}, got {split!r}")
    if not 0 < n_runs <= SEED_STRIDE:
        raise ValueError(f"n_runs must be in 1..{SEED_STRIDE}, got {n_runs}")
    if seed < 0 or seed >= 10:
        raise ValueError(f"seed must be in 0..9 (each seed owns a block of {SEED_STRIDE} runs), got {seed}")
    return base[split] + seed * SEED_STRIDE + np.arange(n_runs, dtype=np.int64)


@dataclass(frozen=True, eq=False)
class EvalSet:
    """Windows of tracked state and the truth that follows. B samples, W window ticks, L UAVs,
    H horizon ticks, F extra tracked ticks after t0 (training only; 0 otherwise).

    hist_p, hist_v: (B, W, L, 3) tracked ENU position (m) / velocity (m/s), latest last (= t0).
    true_p0, true_v0: (B, L, 3) true state at t0. future_p: (B, L, H, 3) true positions at
    t0 + k·dt, k = 1..H. track_future_p/v: (B, F, L, 3) tracked states at t0 + 1..F ticks.
    seeds, t0_s: (B,) the run seed and start time of each sample.
    """

    hist_p: np.ndarray
    hist_v: np.ndarray
    true_p0: np.ndarray
    true_v0: np.ndarray
    future_p: np.ndarray
    seeds: np.ndarray
    t0_s: np.ndarray
    dt_s: float
    sigma_m: float
    swarm_cfg: SwarmConfig
    tracker: str
    track_future_p: np.ndarray | None = None
    track_future_v: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.hist_p.shape[0])

    def subset(self, idx) -> EvalSet:
        f = lambda a: None if a is None else a[idx]
        return EvalSet(self.hist_p[idx], self.hist_v[idx], self.true_p0[idx], self.true_v0[idx],
                       self.future_p[idx], self.seeds[idx], self.t0_s[idx], self.dt_s, self.sigma_m,
                       self.swarm_cfg, self.tracker, f(self.track_future_p), f(self.track_future_v),
                       dict(self.meta))


TRACKER_NAME = "tracking.batch.track_runs"


def _cat(parts: dict, k: str) -> np.ndarray:
    return np.concatenate(parts[k])


def _cat_opt(parts: dict, k: str) -> np.ndarray | None:
    return np.concatenate(parts[k]) if parts[k] else None


def _cut(parts: dict, p, v, tp, tv, k0, b_idx, W: int, H: int, F: int) -> None:
    """Append the windows ending at ticks k0 of runs b_idx (true p, v; tracked tp, tv: (b, T, L, 3))."""
    win = k0[:, None] + np.arange(-W + 1, 1)[None]  # (n, W)
    fut = k0[:, None] + np.arange(1, H + 1)[None]  # (n, H)
    parts["hp"].append(tp[b_idx[:, None], win])
    parts["hv"].append(tv[b_idx[:, None], win])
    parts["p0"].append(p[b_idx, k0])
    parts["v0"].append(v[b_idx, k0])
    parts["fp"].append(np.swapaxes(p[b_idx[:, None], fut], 1, 2))
    if F:
        tf = k0[:, None] + np.arange(1, F + 1)[None]
        parts["tfp"].append(tp[b_idx[:, None], tf])
        parts["tfv"].append(tv[b_idx[:, None], tf])


def make_eval_set(swarm_cfg: SwarmConfig, seeds, sigma_m: float = 5.0, horizon_steps: int = 100,
                  window_steps: int = 8, t0_range_s=(5, 50), windows_per_run: int = 1,
                  truth_inputs: bool = False, track_future_steps: int = 0,
                  progress: bool = False) -> EvalSet:
    """Simulate one run per seed, track it, and cut `windows_per_run` windows from each.

    t0 of each window is uniform over `t0_range_s` (whole ticks), drawn from the run's seed.
    truth_inputs=True puts the true states in hist_p/hist_v (the ablation without a tracker).
    Samples are ordered run by run. Returns an EvalSet (see its docstring for shapes).
    """
    seeds = np.atleast_1d(np.asarray(seeds, dtype=np.int64))
    if seeds.ndim != 1 or len(seeds) == 0:
        raise ValueError("seeds must be a non-empty 1-D sequence of ints")
    if sigma_m < 0:
        raise ValueError(f"sigma_m must be >= 0, got {sigma_m}")
    if horizon_steps < 1 or window_steps < 1 or windows_per_run < 1 or track_future_steps < 0:
        raise ValueError("horizon_steps, window_steps, windows_per_run must be >= 1 and track_future_steps >= 0")
    lo, hi = t0_range_s
    dt = swarm_cfg.dt_s
    lo_k, hi_k = int(round(lo / dt)), int(round(hi / dt))
    if lo_k < window_steps - 1 or hi_k < lo_k:
        raise ValueError(f"t0_range_s {t0_range_s} must satisfy {(window_steps - 1) * dt} <= lo <= hi")
    track_fn, tracker_name = track_runs, TRACKER_NAME
    W, H, F = window_steps, horizon_steps, track_future_steps
    t0_k = np.stack([np.random.default_rng([int(s), 17]).integers(lo_k, hi_k + 1, size=windows_per_run)
                     for s in seeds])  # (R, windows)
    parts: dict[str, list] = {k: [] for k in ("hp", "hv", "p0", "v0", "fp", "tfp", "tfv")}
    chunks = range(0, len(seeds), _CHUNK)
    if progress:
        from tqdm import tqdm
        chunks = tqdm(chunks, desc="simulate+track", unit="chunk")
    for c0 in chunks:
        cs = seeds[c0:c0 + _CHUNK]
        ck = t0_k[c0:c0 + _CHUNK]
        n_steps = int(ck.max()) + max(H, F)
        p, v = rollout(swarm_cfg, init_state(swarm_cfg, cs), n_steps)  # (b, T, L, 3)
        if truth_inputs:
            tp, tv = p, v
        else:
            tr = track_fn(p, dt, sigma_m, int(cs[0]) * 31 + 7)
            tp, tv = np.asarray(tr.p_enu_m), np.asarray(tr.v_enu_m_s)
        _cut(parts, p, v, tp, tv, ck.reshape(-1), np.repeat(np.arange(len(cs)), windows_per_run), W, H, F)
    return EvalSet(
        hist_p=_cat(parts, "hp"), hist_v=_cat(parts, "hv"), true_p0=_cat(parts, "p0"), true_v0=_cat(parts, "v0"), future_p=_cat(parts, "fp"),
        seeds=np.repeat(seeds, windows_per_run), t0_s=t0_k.reshape(-1) * dt, dt_s=dt, sigma_m=float(sigma_m),
        swarm_cfg=swarm_cfg, tracker="truth" if truth_inputs else tracker_name,
        track_future_p=_cat_opt(parts, "tfp"), track_future_v=_cat_opt(parts, "tfv"),
        meta={"window_steps": W, "horizon_steps": H, "t0_range_s": list(t0_range_s),
              "windows_per_run": windows_per_run, "n_runs": int(len(seeds))},
    )


# Off-swarm families (link.families): seed ranges that never meet the families' own tuning range
# (1000-1999, used here for validation) or their held-out range (20000+, the test sets).
FAMILY_TRAIN_SEED0 = 300_000
FAMILY_VAL_SEED0 = 1000
FAMILY_TEST_SEED0 = 20_000


def family_seeds(split: str, n_runs: int, offset: int = 0) -> np.ndarray:
    """Seeds of `n_runs` family runs of one split ('train' | 'val' | 'test'), from `offset` in it."""
    base = {"train": FAMILY_TRAIN_SEED0, "val": FAMILY_VAL_SEED0, "test": FAMILY_TEST_SEED0}
    if split not in base:
        raise ValueError(f"split must be one of {sorted(base)}, got {split!r}")
    cap = {"train": 600_000, "val": 1000, "test": 10_000}[split]
    if n_runs < 1 or offset < 0 or offset + n_runs > cap:
        raise ValueError(f"{split} family seeds: offset + n_runs must be in 1..{cap}, got {offset} + {n_runs}")
    return base[split] + offset + np.arange(n_runs, dtype=np.int64)


def make_family_set(family: str, seeds, n_uavs: int, dims: int = 3, sigma_m: float = 5.0,
                    horizon_steps: int = 100, window_steps: int = 8, t0_range_s=(5, 50),
                    windows_per_run: int = 1, track_future_steps: int = 0, dt_s: float = 0.1) -> EvalSet:
    """`make_eval_set` for a path family of link.families (circles, figure_eights, waypoints,
    loiter, near_hover, swarm): the same radar model, tracker and windowing; `swarm_cfg` of the
    result only records L, dims and dt (the vehicles do not fly the swarm rule)."""
    from link.families import FAMILIES, family_batch
    if family not in FAMILIES:
        raise ValueError(f"unknown family {family!r}; expected one of {', '.join(FAMILIES)}")
    seeds = np.atleast_1d(np.asarray(seeds, dtype=np.int64))
    if seeds.ndim != 1 or len(seeds) == 0:
        raise ValueError("seeds must be a non-empty 1-D sequence of ints")
    W, H, F = window_steps, horizon_steps, track_future_steps
    lo_k, hi_k = int(round(t0_range_s[0] / dt_s)), int(round(t0_range_s[1] / dt_s))
    if lo_k < W - 1 or hi_k < lo_k:
        raise ValueError(f"t0_range_s {t0_range_s} must satisfy {(W - 1) * dt_s} <= lo <= hi")
    t0_k = np.stack([np.random.default_rng([int(s), 19]).integers(lo_k, hi_k + 1, size=windows_per_run)
                     for s in seeds])
    parts: dict = {k: [] for k in ("hp", "hv", "p0", "v0", "fp", "tfp", "tfv")}
    duration = (int(t0_k.max()) + max(H, F)) * dt_s
    for c0 in range(0, len(seeds), _CHUNK):
        cs, ck = seeds[c0:c0 + _CHUNK], t0_k[c0:c0 + _CHUNK]
        _, p, v = family_batch(family, cs, n_uavs, duration, dt_s, dims)
        tr = track_runs(p, dt_s, sigma_m, int(cs[0]) * 31 + 11)
        _cut(parts, p, v, np.asarray(tr.p_enu_m), np.asarray(tr.v_enu_m_s), ck.reshape(-1),
             np.repeat(np.arange(len(cs)), windows_per_run), W, H, F)
    return EvalSet(
        hist_p=_cat(parts, "hp"), hist_v=_cat(parts, "hv"), true_p0=_cat(parts, "p0"), true_v0=_cat(parts, "v0"), future_p=_cat(parts, "fp"),
        seeds=np.repeat(seeds, windows_per_run), t0_s=t0_k.reshape(-1) * dt_s, dt_s=dt_s, sigma_m=float(sigma_m),
        swarm_cfg=SwarmConfig(n_uavs=n_uavs, dims=dims, dt_s=dt_s), tracker=TRACKER_NAME,
        track_future_p=_cat_opt(parts, "tfp"), track_future_v=_cat_opt(parts, "tfv"),
        meta={"family": family, "window_steps": W, "horizon_steps": H, "t0_range_s": list(t0_range_s),
              "windows_per_run": windows_per_run, "n_runs": int(len(seeds))},
    )
