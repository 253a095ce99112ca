"""The guard's scoring as it was before it was vectorised (predict/guard.py at 319cd91, a Python
loop per UAV): the reference the vectorised guard must match exactly (tests/predict/
test_guard_batched.py). Not used by the package."""
from __future__ import annotations

from collections import deque

import numpy as np

from predict.types import Forecast


class ReferenceGuard:
    """The per-UAV loop guard. candidates: {name: predictor with `forecast(tracks, H, dt)`}."""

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
