"""A guard at serving time: per UAV, serve the candidate whose own recent forecasts were best.

Every tick each candidate (by default the GKAE, ct, cv and hold) forecasts every tracked UAV.
The guard keeps those forecasts for one horizon; when a later tick's tracks arrive, the tracked
position of each UAV is the truth its earlier forecasts are scored on: at each whole-second lead
Δt = 1, 2, ... s that has come due, the squared error ‖p̂_c(t0 + Δt) − p_track(t)‖² (over `dims`)
updates, per (UAV, candidate, lead), an exponentially weighted mean with time constant `tau_s`.
A candidate's score for a UAV is the mean of those over the leads seen so far, the same for
every candidate, so the comparison is fair from the first matured second on; it is ε_mean of
the paper measured on that UAV's own recent past.

Per UAV the guard serves the candidate with the lowest score; it changes only when another is
below `switch_ratio` × the current one's (hysteresis against flapping), and serves `default`
(the first candidate) until `min_evidence_s` of 1 s leads have matured for that UAV. The defaults
(tau_s 30 s, switch_ratio 0.9) were chosen on validation seeds (link.families 1000+, swarm 5000+)
among tau 10/30/60 s and ratios 0.7/0.8/0.9: at tau 10 s the hover family was served 1.07x the
better trivial forecast, at 30 s 1.00x. The Forecast
says which served each UAV (`served`); its `predictor` is the guard's name. `spread_m` is the
served candidate's realised RMS error per lead (interpolated over the steps; 0 at t), where
every lead has been seen, else the candidate's own spread, else None.

mode "mix" (the default) serves, per UAV with evidence, the mean of the candidates' forecasts
weighted by 1/score² (`served` then names the candidate the choice above picks, the mix's
leader); mode "best" serves that candidate alone. On the validation seeds the mix was better than
"best" for every family (waypoints 3 160 against 3 720 m², circles 1 963 / 2 370, near-hover
151 / 159, swarm 3 383 / 3 720).

The guard is a one-tick predictor (`forecast`, `reset`): it must see every tick in order (the CU
wraps it with predict.base.OneTick). Scores are kept per sysid across changes of the tracked set;
a UAV that is no longer tracked is forgotten after one horizon.
"""
from __future__ import annotations

from collections import deque

import numpy as np

from predict.base import BatchPredictor, check_hist
from predict.types import Forecast


class HoldPredictor(BatchPredictor):
    """Hold the latest tracked position over the whole horizon (the trivial forecast for a
    hovering or erratic vehicle)."""

    name = "hold"
    window_steps = 1
    dt_s = None

    def predict_batch(self, hist_p, hist_v, horizon_steps: int = 100) -> np.ndarray:
        hist_p, _ = check_hist(hist_p, hist_v)
        return np.repeat(hist_p[:, -1, :, None, :], horizon_steps, axis=2)


class GuardPredictor:
    """See the module docstring. candidates: {name: predictor with `forecast(tracks, H, dt)`}."""

    def __init__(self, candidates: dict, name: str = "guard", default: str | None = None, dims: int = 3,
                 tau_s: float = 30.0, switch_ratio: float = 0.9, min_evidence_s: float = 1.0,
                 mode: str = "mix") -> None:
        if not candidates:
            raise ValueError("the guard needs at least one candidate predictor")
        if mode not in ("best", "mix"):
            raise ValueError(f"mode must be 'best' or 'mix', got {mode!r}")
        self.mode = mode
        if dims not in (2, 3):
            raise ValueError(f"dims must be 2 or 3, got {dims}")
        if not tau_s > 0 or not 0 < switch_ratio <= 1 or min_evidence_s < 0:
            raise ValueError(f"need tau_s > 0, 0 < switch_ratio <= 1, min_evidence_s >= 0; got "
                             f"{tau_s}, {switch_ratio}, {min_evidence_s}")
        self.candidates = dict(candidates)
        self.names = tuple(self.candidates)
        self.default = default or self.names[0]
        if self.default not in self.candidates:
            raise ValueError(f"default {self.default!r} is not a candidate ({', '.join(self.names)})")
        self.name, self.dims = name, int(dims)
        self.tau_s, self.switch_ratio, self.min_evidence_s = float(tau_s), float(switch_ratio), float(min_evidence_s)
        self.reset()

    def reset(self) -> None:
        for c in self.candidates.values():
            c.reset()
        self._past: deque = deque()  # (t0_ns, dt_s, uavs, P (C, L, H, 3))
        self._score: dict[int, np.ndarray] = {}  # sysid -> (C, n_leads) EWMA of squared error, m²
        self._seen: dict[int, np.ndarray] = {}  # sysid -> (n_leads,) matured forecasts scored
        self._serving: dict[int, int] = {}  # sysid -> index of the candidate serving it
        self._last_t: dict[int, int] = {}
        self.served_ticks: dict[str, int] = {n: 0 for n in self.names}

    # ------------------------------------------------------------------ scoring
    def _score_matured(self, t_ns: int, uavs: tuple, pos: np.ndarray) -> None:
        idx = {u: i for i, u in enumerate(uavs)}
        d = self.dims
        keep: deque = deque()
        for t0, dt, u0, P in self._past:
            k = int(round((t_ns - t0) / (dt * 1e9)))
            H = P.shape[2]
            if k > H:
                continue  # older than one horizon: dropped
            keep.append((t0, dt, u0, P))
            per_s = int(round(1.0 / dt))
            if k < 1 or per_s < 1 or k % per_s:
                continue
            lead = k // per_s - 1
            rows = [(j, idx[u]) for j, u in enumerate(u0) if u in idx]
            if not rows:
                continue
            j0, i1 = np.array(rows).T
            err = np.sum((P[:, j0, k - 1, :d] - pos[i1][None, :, :d]) ** 2, axis=-1)  # (C, n)
            alpha = 1.0 - np.exp(-dt / self.tau_s)
            for col, u in enumerate(u0[j] for j in j0):
                S = self._score.get(u)
                if S is None or S.shape[1] <= lead:
                    n_leads = max(lead + 1, H // per_s)
                    S2, n2 = np.zeros((len(self.names), n_leads)), np.zeros(n_leads)
                    if S is not None:
                        S2[:, :S.shape[1]], n2[:S.shape[1]] = S, self._seen[u]
                    self._score[u], self._seen[u] = S2, n2
                    S = S2
                seen = self._seen[u]
                a = 1.0 if seen[lead] == 0 else max(alpha, 1.0 / (seen[lead] + 1))  # a plain mean at first
                S[:, lead] += a * (err[:, col] - S[:, lead])
                seen[lead] += 1
        self._past = keep

    def scores(self, uav: int) -> dict[str, float] | None:
        """The current score (m², mean over the leads seen) of each candidate for `uav`, or None."""
        S, seen = self._score.get(uav), self._seen.get(uav)
        if S is None or seen is None or not np.any(seen > 0):
            return None
        m = S[:, np.asarray(seen > 0)].mean(axis=1)
        return dict(zip(self.names, (float(x) for x in m)))

    def _choose(self, uav: int, dt_s: float) -> int:
        default = self.names.index(self.default)
        S, seen = self._score.get(uav), self._seen.get(uav)
        if S is None or seen is None or seen[0] * dt_s < self.min_evidence_s:
            self._serving[uav] = default
            return default
        m = S[:, np.asarray(seen > 0)].mean(axis=1)
        cur = self._serving.get(uav, default)
        best = int(np.argmin(m))
        if best != cur and m[best] < self.switch_ratio * m[cur]:
            cur = best
        self._serving[uav] = cur
        return cur

    def _spread(self, uav: int, c: int, H: int, dt_s: float, fallback):
        S, seen = self._score.get(uav), self._seen.get(uav)
        per_s = int(round(1.0 / dt_s))
        n_leads = H // per_s
        if S is not None and seen is not None and n_leads >= 1 and S.shape[1] >= n_leads and np.all(seen[:n_leads] > 0):
            t = np.arange(1, H + 1) / per_s
            return np.interp(t, np.arange(0, n_leads + 1), np.concatenate([[0.0], np.sqrt(S[c, :n_leads])]))
        return fallback

    # ------------------------------------------------------------------ the verb
    def forecast(self, tracks, horizon_steps: int = 100, dt_s: float = 0.1) -> Forecast:
        t_ns, uavs = int(tracks.t_ns), tuple(tracks.uavs)
        fcs = [self.candidates[n].forecast(tracks, horizon_steps=horizon_steps, dt_s=dt_s) for n in self.names]
        if not uavs:
            return Forecast(t_ns, self.name, float(dt_s), (), np.zeros((0, horizon_steps, 3)), None, ())
        P = np.stack([np.asarray(f.p_enu_m, float) for f in fcs])  # (C, L, H, 3)
        return self.serve(t_ns, uavs, np.asarray(tracks.positions(), float), P, [f.spread_m for f in fcs], dt_s)

    def serve(self, t_ns: int, uavs: tuple, pos: np.ndarray, P: np.ndarray, spreads=None,
              dt_s: float = 0.1) -> Forecast:
        """One tick from the candidates' forecasts P (C, L, H, 3) of the UAVs `uavs` tracked at
        `pos` (L, 3): score what has matured, choose per UAV, remember P. `forecast` is the
        candidates' forecasts then this; an offline evaluation may batch the candidates and call
        this tick by tick (bench/predict.py)."""
        t_ns, uavs, H = int(t_ns), tuple(int(u) for u in uavs), int(P.shape[2])
        if P.shape[:2] != (len(self.names), len(uavs)) or pos.shape != (len(uavs), 3):
            raise ValueError(f"P must be ({len(self.names)}, {len(uavs)}, H, 3) and pos ({len(uavs)}, 3), "
                             f"got {P.shape} and {pos.shape}")
        self._score_matured(t_ns, uavs, pos)
        for u in uavs:
            self._last_t[u] = t_ns
        horizon_ns = H * dt_s * 1e9
        for u in [u for u, t in self._last_t.items() if t_ns - t > horizon_ns]:
            for dct in (self._score, self._seen, self._serving, self._last_t):
                dct.pop(u, None)
        self._past.append((t_ns, float(dt_s), uavs, P))
        choice = [self._choose(u, dt_s) for u in uavs]
        out = P[choice, np.arange(len(uavs))]
        if self.mode == "mix":  # weights 1/score² per UAV where it has evidence (the chosen one leads)
            for i, u in enumerate(uavs):
                sc = self.scores(u)
                if sc is not None and self._seen[u][0] * dt_s >= self.min_evidence_s:
                    w = 1.0 / np.maximum(np.array([sc[n] for n in self.names]), 1e-6) ** 2
                    out[i] = np.tensordot(w / w.sum(), P[:, i], axes=1)
        spread_rows = []
        for i, (u, c) in enumerate(zip(uavs, choice)):
            own = None if spreads is None or spreads[c] is None else np.asarray(spreads[c])[i]
            spread_rows.append(self._spread(u, c, H, dt_s, own))
            self.served_ticks[self.names[c]] += 1
        spread = None if any(s is None for s in spread_rows) else np.stack(spread_rows)
        return Forecast(t_ns, self.name, float(dt_s), uavs, out, spread, tuple(self.names[c] for c in choice))


def guarded(model, n_uavs: int | None = None, dims: int = 3, name: str = "guard", extra=(), **kw) -> GuardPredictor:
    """The default guard: `model` (e.g. the GKAE; None: none) first, then the `extra` learned
    models (e.g. a fixed-L GKAE trained for this L), then ct, cv and hold."""
    from predict.physical import ConstantTurnPredictor, ConstantVelocityPredictor
    cands = {} if model is None else {getattr(model, "name", "model"): model}
    for m in extra:
        cands.setdefault(getattr(m, "name", f"model{len(cands)}"), m)
    cands.update(ct=ConstantTurnPredictor(), cv=ConstantVelocityPredictor(), hold=HoldPredictor())
    return GuardPredictor(cands, name=name, dims=dims, **kw)


def replay_runs(guard: GuardPredictor, p_true, tp, tv, dt_s: float = 0.1, horizon_steps: int = 100,
                eval_from_s: float = 20.0, eval_every_s: float = 1.0, window_steps: int = 8) -> dict:
    """Stream tracked runs through `guard` tick by tick, as the CU would, and score at forecast
    times t0 = eval_from_s, + eval_every_s, ... (whole horizon inside the run) the guard and each
    of its candidates against the truth (ε_pred per step over the guard's dims, m²).

    p_true: (B, T, L, 3) true positions; tp, tv: (B, T, L, 3) tracked positions / velocities.
    Every candidate must have `predict_batch` (all ticks of a run are forecast in one call each).
    Returns {"eps": {name: (N, H)} for every candidate and "served" (the guard), "served_share":
    {name: fraction of served UAV-ticks at the scored times}}.
    """
    from predict.metrics import eps_by_step_m2
    p_true, tp, tv = (np.asarray(a, float) for a in (p_true, tp, tv))
    if p_true.ndim != 4 or p_true.shape != tp.shape or tp.shape != tv.shape:
        raise ValueError(f"p_true, tp, tv must be (B, T, L, 3) alike, got {p_true.shape}, {tp.shape}, {tv.shape}")
    B, T, L, _ = tp.shape
    H = int(horizon_steps)
    n_ticks = T - H
    k0 = int(round(eval_from_s / dt_s))
    every = max(1, int(round(eval_every_s / dt_s)))
    if n_ticks <= k0:
        raise ValueError(f"runs of {T} ticks leave no forecast time from {eval_from_s} s with a {H}-step horizon")
    eps: dict[str, list] = {n: [] for n in guard.names + ("served",)}
    share = {n: 0 for n in guard.names}
    uavs = tuple(range(1, L + 1))
    win = np.clip(np.arange(n_ticks)[:, None] + np.arange(-window_steps + 1, 1)[None], 0, None)  # (n, W)
    for b in range(B):
        guard.reset()
        hp, hv = tp[b][win], tv[b][win]  # (n, W, L, 3)
        P = np.stack([guard.candidates[n].predict_batch(hp, hv, H) for n in guard.names])  # (C, n, L, H, 3)
        fut = np.stack([np.swapaxes(p_true[b, k + 1:k + H + 1], 0, 1) for k in range(k0, n_ticks, every)])
        served, cand = [], []
        for k in range(n_ticks):
            fc = guard.serve(int(round(k * dt_s * 1e9)), uavs, tp[b, k], P[:, k], None, dt_s)
            if k >= k0 and (k - k0) % every == 0:
                served.append(fc.p_enu_m)
                cand.append(P[:, k])
                for n in fc.served or ():
                    share[n] += 1
        served_a, cand_a = np.stack(served), np.stack(cand, 1)  # (N, L, H, 3), (C, N, L, H, 3)
        eps["served"].append(eps_by_step_m2(served_a, fut, guard.dims))
        for c, n in enumerate(guard.names):
            eps[n].append(eps_by_step_m2(cand_a[c], fut, guard.dims))
    tot = max(1, sum(share.values()))
    return {"eps": {n: np.concatenate(v) for n, v in eps.items()},
            "served_share": {n: share[n] / tot for n in guard.names}}
