"""Training / evaluation windows from recorded CU logs (MCAP): `/tracks` as the inputs and
`/truth` (simulation logs) as the reference, or, for logs without truth, the later tracked
positions themselves (`reference="tracks"`, noisier but available for real flights).

Only ticks whose set of tracked sysids is the log's most common set of size L are used; a window
needs W + max(H, F) consecutive such ticks spaced one dt apart (within 30%).
"""
from __future__ import annotations

from collections import Counter

import numpy as np

from link.swarm import SwarmConfig
from predict.data import EvalSet


def _read(path):
    from link.mcap_io import read_log

    tracks, truth = [], {}
    for m in read_log(path, topics=["/tracks", "/truth"]):
        d = m.data
        if m.topic == "/tracks":
            tracks.append((int(d["t_ns"]), {int(t["uav"]): (t["p_enu_m"], t["v_enu_m_s"]) for t in d["tracks"]}))
        elif "p_enu_m" in d and "uav" in d:
            truth[int(m.t_ns)] = {int(u): (p, v) for u, p, v in zip(d["uav"], d["p_enu_m"], d.get("v_enu_m_s", d["p_enu_m"]))}
    return tracks, truth


def eval_set_from_log(path, dims: int = 3, horizon_steps: int = 100, window_steps: int = 8, stride_steps: int = 10,
                      track_future_steps: int = 0, reference: str = "truth", dt_s: float = 0.1) -> EvalSet:
    """Windows cut every `stride_steps` ticks from one log. Shapes as predict.data.EvalSet;
    seeds are -1. Raises ValueError when the log holds no usable window."""
    if reference not in ("truth", "tracks"):
        raise ValueError(f"reference must be 'truth' or 'tracks', got {reference!r}")
    tracks, truth = _read(path)
    if not tracks:
        raise ValueError(f"{path}: no /tracks messages")
    sets = Counter(tuple(sorted(d)) for _, d in tracks if d)
    if not sets:
        raise ValueError(f"{path}: every /tracks message is empty")
    uavs = sets.most_common(1)[0][0]
    ticks = [(t, d) for t, d in tracks if tuple(sorted(d)) == uavs]
    t = np.array([x[0] for x in ticks], np.int64)
    tp = np.array([[d[u][0] for u in uavs] for _, d in ticks], float)  # (T, L, 3)
    tv = np.array([[d[u][1] for u in uavs] for _, d in ticks], float)
    if reference == "truth":
        if not truth:
            raise ValueError(f"{path}: no /truth messages; use reference='tracks' for logs of real flights")
        tt = np.array(sorted(truth), np.int64)
        j = np.clip(np.searchsorted(tt, t), 1, len(tt) - 1)
        j = np.where(np.abs(tt[j - 1] - t) < np.abs(tt[j] - t), j - 1, j)
        ok_truth = (np.abs(tt[j] - t) <= 0.5 * dt_s * 1e9) & np.array([all(u in truth[tt[k]] for u in uavs) for k in j])
        rp = np.array([[truth[tt[k]][u][0] if u in truth[tt[k]] else (np.nan,) * 3 for u in uavs] for k in j], float)
        rv = np.array([[truth[tt[k]][u][1] if u in truth[tt[k]] else (np.nan,) * 3 for u in uavs] for k in j], float)
    else:
        ok_truth, rp, rv = np.ones(len(t), bool), tp, tv
    gap_ok = np.abs(np.diff(t) * 1e-9 - dt_s) <= 0.3 * dt_s  # (T-1,) tick i -> i+1 regular
    W, H, F = window_steps, horizon_steps, track_future_steps
    span = max(H, F)
    cum = np.concatenate([[0], np.cumsum(~gap_ok)])
    bad_truth = np.concatenate([[0], np.cumsum(~ok_truth)])
    starts = []
    for s0 in range(W - 1, len(t) - span, stride_steps):
        a, b = s0 - W + 1, s0 + span
        if cum[b] - cum[a] == 0 and bad_truth[b + 1] - bad_truth[s0] == 0:
            starts.append(s0)
    if not starts:
        raise ValueError(f"{path}: no window of {W} + {span} regular ticks with {len(uavs)} UAVs and a reference")
    n = np.array(starts)
    win = n[:, None] + np.arange(-W + 1, 1)[None]
    fut = n[:, None] + np.arange(1, H + 1)[None]
    tf = n[:, None] + np.arange(1, F + 1)[None]
    return EvalSet(tp[win], tv[win], rp[n], rv[n], np.swapaxes(rp[fut], 1, 2), np.full(len(n), -1, np.int64),
                   (t[n] - t[0]) * 1e-9, dt_s, float("nan"), SwarmConfig(n_uavs=len(uavs), dims=dims),
                   f"log:{path}", tp[tf] if F else None, tv[tf] if F else None,
                   {"uav": list(uavs), "reference": reference, "window_steps": W, "horizon_steps": H})


def concat_sets(a: EvalSet, b: EvalSet) -> EvalSet:
    """Samples of a then b (same W, H, L, F)."""
    if a.hist_p.shape[1:] != b.hist_p.shape[1:] or a.future_p.shape[1:] != b.future_p.shape[1:]:
        raise ValueError(f"cannot join sets of shapes {a.hist_p.shape}/{a.future_p.shape} and {b.hist_p.shape}/{b.future_p.shape}")
    f = lambda x, y: None if x is None or y is None else np.concatenate([x, y])
    c = {k: np.concatenate([getattr(a, k), getattr(b, k)])
         for k in ("hist_p", "hist_v", "true_p0", "true_v0", "future_p", "seeds", "t0_s")}
    return EvalSet(c["hist_p"], c["hist_v"], c["true_p0"], c["true_v0"], c["future_p"], c["seeds"], c["t0_s"],
                   a.dt_s, a.sigma_m, a.swarm_cfg, f"{a.tracker} + {b.tracker}",
                   f(a.track_future_p, b.track_future_p), f(a.track_future_v, b.track_future_v), dict(a.meta))
