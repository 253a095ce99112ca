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

The guard must see every tick in order. It has the loop's two verbs (predict.base.Predictor):
`window` takes a tick into every candidate's history, `forecast_windows` makes one model call per
candidate (and L) for many ticks, as a pipelined replay hands them over, then scores and chooses
tick by tick, in order; the candidates' windows do not depend on the scores, so the forecasts are
those of `forecast` tick by tick. The scores live in arrays over (UAV row, candidate, lead), one
row per sysid, updated with numpy over UAVs and candidates (tests/predict/test_guard_batched.py
checks them against the earlier per-UAV loop, tests/predict/guard_reference.py).

One guard serves every L (`n_uavs` None; the selector keeps one for the run), so the scores are
kept per sysid across changes of the tracked set, and of L; a candidate made for some L only
(gkae_l4 at L = 4) sits the other L out, keeping its scores, and is compared with the others only
once it has been scored on every lead they have. A UAV no longer tracked is forgotten after one
horizon.

(Over 400 lines: the guard, its score arrays and `replay_runs`, which streams runs through it as the
CU does, belong together.)
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from predict.base import BatchPredictor, Predictor, Window, as_predictor, check_hist, empty_forecast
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


@dataclass(frozen=True, eq=False)
class GuardWindow(Window):
    """A tick's input to the guard: the tracks, and each candidate's own Window (`parts`, in the
    order of the candidates active at this L)."""

    parts: tuple = ()


class GuardPredictor:
    """See the module docstring. candidates: {name: predictor with `forecast(tracks, H, dt)`} for
    those that serve any L, or {name: {L: predictor}} for one made for some L only (a fixed-L
    GKAE): it is a candidate at those L and sits out the others. One guard serves every L
    (`n_uavs` None): PredictorSelector keeps one for the whole run."""

    n_uavs = None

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
        self._any: list[Predictor | None] = []  # per candidate: the predictor for every L, or None
        self._by_l: list[dict[int, Predictor]] = []  # per candidate made for some L only: {L: predictor}
        for n, c in self.candidates.items():
            fixed = isinstance(c, dict)
            if fixed and not c:
                raise ValueError(f"candidate {n!r} has no predictor for any L")
            self._any.append(None if fixed else as_predictor(c))
            self._by_l.append({int(L): as_predictor(p) for L, p in c.items()} if fixed else {})
        if self._any[self.names.index(self.default)] is None:
            raise ValueError(f"default {self.default!r} must serve every L (it is made for L in "
                             f"{sorted(self._by_l[self.names.index(self.default)])} only)")
        self.name, self.dims = name, int(dims)
        self.tau_s, self.switch_ratio, self.min_evidence_s = float(tau_s), float(switch_ratio), float(min_evidence_s)
        self._act_at: dict[int, np.ndarray] = {}
        self.reset()

    # ------------------------------------------------------------------ candidates per L
    def _act(self, n_uavs: int) -> np.ndarray:
        """Indices of the candidates that serve L = n_uavs."""
        a = self._act_at.get(n_uavs)
        if a is None:
            a = self._act_at[n_uavs] = np.array([c for c in range(len(self.names))
                                                 if self._any[c] is not None or n_uavs in self._by_l[c]], np.intp)
        return a

    def active(self, n_uavs: int) -> tuple[str, ...]:
        """The names of the candidates at L = n_uavs, in the order `serve` takes their forecasts."""
        return tuple(self.names[c] for c in self._act(int(n_uavs)))

    def candidate(self, name: str, n_uavs: int):
        """The predictor of candidate `name` at L = n_uavs (KeyError where it sits that L out)."""
        c = self.names.index(name)
        pred = self._any[c] or self._by_l[c].get(int(n_uavs))
        if pred is None:
            raise KeyError(f"candidate {name!r} does not serve L={n_uavs}")
        return getattr(pred, "inner", pred)

    def _pred(self, c: int, n_uavs: int) -> Predictor:
        return self._any[c] or self._by_l[c][n_uavs]

    def reset(self) -> None:
        for c in range(len(self.names)):
            anyl = self._any[c]
            for p in ([anyl] if anyl is not None else list(self._by_l[c].values())):
                p.reset()
        C = len(self.names)
        self._past: deque = deque()  # (t0_ns, dt_s, uavs, active candidates, H, P (C_active, L, H, 3))
        self._meta: list[list] = [[], [], []]  # t0_ns, dt_s, H of each entry of _past
        self._slot: dict[int, int] = {}  # sysid -> row of the arrays below
        self._S = np.zeros((0, C, 0))  # row, candidate, lead: EWMA of squared error, m²
        self._N = np.zeros((0, C, 0))  # matured forecasts scored
        self._serv = np.zeros(0, np.intp)  # the candidate serving the row's UAV
        self._last = np.zeros(0, np.int64)  # when the row's UAV was last tracked
        self._sys = np.zeros(0, np.int64)  # the row's sysid, -1 when free
        self._rows_of: tuple = ((), np.zeros(0, np.intp))
        self._last_l: int | None = None
        self.served_ticks: dict[str, int] = {n: 0 for n in self.names}

    # ------------------------------------------------------------------ per-UAV rows
    def _rows(self, uavs: tuple) -> np.ndarray:
        if uavs == self._rows_of[0]:
            return self._rows_of[1]
        rows = np.empty(len(uavs), np.intp)
        default = self.names.index(self.default)
        for i, u in enumerate(uavs):
            r = self._slot.get(u)
            if r is None:
                free = np.flatnonzero(self._sys < 0)
                if free.size:
                    r = int(free[0])
                else:
                    r = len(self._sys)
                    grow = max(8, r)
                    self._S = np.concatenate([self._S, np.zeros((grow,) + self._S.shape[1:])])
                    self._N = np.concatenate([self._N, np.zeros((grow,) + self._N.shape[1:])])
                    self._serv = np.concatenate([self._serv, np.zeros(grow, np.intp)])
                    self._last = np.concatenate([self._last, np.zeros(grow, np.int64)])
                    self._sys = np.concatenate([self._sys, np.full(grow, -1, np.int64)])
                self._S[r], self._N[r], self._serv[r], self._sys[r] = 0.0, 0.0, default, u
                self._slot[u] = r
            rows[i] = r
        self._rows_of = (uavs, rows)
        return rows

    def _leads(self, n: int) -> None:
        if self._S.shape[2] < n:
            pad = ((0, 0), (0, 0), (0, n - self._S.shape[2]))
            self._S, self._N = np.pad(self._S, pad), np.pad(self._N, pad)

    # ------------------------------------------------------------------ scoring
    def _score_matured(self, t_ns: int, uavs: tuple, pos: np.ndarray, rows: np.ndarray, act: np.ndarray) -> None:
        """Score every remembered forecast that has a whole-second lead due now against `pos`."""
        if not self._past:
            return
        t0, dt, H = (np.array(a) for a in self._meta)
        k = np.rint((t_ns - t0) / (dt * 1e9)).astype(np.int64)  # steps since each forecast, as round()
        per_s = np.rint(1.0 / dt).astype(np.int64)
        keep = k <= H  # older than one horizon: dropped
        due = np.flatnonzero(keep & (k >= 1) & (per_s >= 1) & (k % np.maximum(per_s, 1) == 0))
        leads = k[due] // np.maximum(per_s[due], 1) - 1
        if due.size:
            self._leads(int(max(leads.max() + 1, (H[due] // per_s[due]).max())))
        alpha = 1.0 - np.exp(-dt[due] / self.tau_s)
        same = [self._past[e][2] == uavs and (self._past[e][3] is act or np.array_equal(self._past[e][3], act))
                for e in due]
        if all(same) and len(set(leads.tolist())) == len(due):  # the usual case: one update for every lead due
            if due.size:
                d = self.dims
                Pk = np.stack([self._past[e][5][:, :, ke - 1, :d] for e, ke in zip(due, k[due])])  # (E, C, L, d)
                self._update(rows[None, :, None], act[None, None, :], leads[:, None, None], alpha[:, None, None],
                             np.swapaxes(np.sum((Pk - pos[None, None, :, :d]) ** 2, axis=-1), 1, 2))
        else:
            for e, lead, a in zip(due, leads, alpha):
                self._score_one(self._past[e], int(k[e]), int(lead), float(a), uavs, pos, rows)
        if not keep.all():
            n_old = int(np.argmax(keep)) if keep.any() else len(keep)
            if keep[n_old:].all():  # the usual case: the oldest ones
                for _ in range(n_old):
                    self._past.popleft()
                self._meta = [col[n_old:] for col in self._meta]
            else:
                self._past = deque(e for e, kp in zip(self._past, keep) if kp)
                self._meta = [[m for m, kp in zip(col, keep) if kp] for col in self._meta]

    def _score_one(self, entry, k: int, lead: int, alpha: float, uavs: tuple, pos: np.ndarray, rows: np.ndarray) -> None:
        """One remembered forecast made for another set of UAVs (or candidates) than now's."""
        _, _, u0, act0, _, P = entry
        where = {u: i for i, u in enumerate(uavs)}
        pairs = [(j, where[u]) for j, u in enumerate(u0) if u in where]
        if not pairs:
            return
        j0, i1 = np.array(pairs).T
        err = np.sum((P[:, j0, k - 1, :self.dims] - pos[i1][None, :, :self.dims]) ** 2, axis=-1)  # (C0, n)
        self._update(rows[i1][:, None], act0[None, :], lead, alpha, err.T)

    def _update(self, r, c, lead, alpha, err) -> None:
        """EWMA of the squared errors `err` at [rows r, candidates c, leads], a plain mean at first."""
        S, n = self._S[r, c, lead], self._N[r, c, lead]
        a = np.where(n == 0, 1.0, np.maximum(alpha, 1.0 / (n + 1)))
        self._S[r, c, lead] = S + a * (err - S)
        self._N[r, c, lead] = n + 1

    def _means(self, rows: np.ndarray, act: np.ndarray, dt_s: float):
        """(m (L, C_act) the scores, inf where a candidate has not been seen on every lead the
        others have; ok (L,) the UAVs with evidence)."""
        L = len(rows)
        m = np.full((L, len(act)), np.inf)
        if self._S.shape[2] == 0:
            return m, np.zeros(L, bool)
        N = self._N[rows][:, act]
        has = N > 0
        seen = has.any(axis=1)  # (L, leads): seen for some candidate
        ok = seen.any(axis=1) & ~(N[:, :, 0].max(axis=1) * dt_s < self.min_evidence_s)
        okr = np.flatnonzero(ok)
        if okr.size:
            S = self._S[rows[okr]][:, act]
            sk = seen[okr]
            if (sk == sk[0]).all():  # the usual case: every UAV seen on the same leads
                m[okr] = S[:, :, sk[0]].mean(axis=-1)
            else:
                pats, inv = np.unique(sk, axis=0, return_inverse=True)
                inv = inv.reshape(-1)
                for g, pat in enumerate(pats):  # the same leads: one mean (as numpy sums them one UAV at a time)
                    sel = np.flatnonzero(inv == g)
                    m[okr[sel]] = S[sel][:, :, pat].mean(axis=-1)
            m[~np.all(has | ~seen[:, None, :], axis=2)] = np.inf
        return m, ok

    def scores(self, uav: int) -> dict[str, float] | None:
        """The current score (m², mean over the leads seen) of each candidate for `uav`, or None."""
        r = self._slot.get(int(uav))
        if r is None or self._S.shape[2] == 0 or not np.any(self._N[r] > 0):
            return None
        out = {}
        for c, n in enumerate(self.names):
            seen = self._N[r, c] > 0
            if seen.any():
                out[n] = float(self._S[r, c, seen].mean())
        return out

    # ------------------------------------------------------------------ the verbs
    def window(self, tracks, horizon_steps: int = 100, dt_s: float = 0.1) -> GuardWindow | None:
        """Take `tracks` into every active candidate's history (None when no UAV is tracked)."""
        uavs = tuple(int(u) for u in tracks.uavs)
        if not uavs:
            return None
        L = len(uavs)
        act = self._act(L)
        if L != self._last_l:  # a candidate that sits this L out forgets its history
            for c in range(len(self.names)):
                if c not in act:
                    for p in self._by_l[c].values():
                        p.reset()
            self._last_l = L
        parts = tuple(self._pred(c, L).window(tracks, horizon_steps, dt_s) for c in act)
        z = np.zeros((0, L, 3))
        return GuardWindow(int(tracks.t_ns), uavs, z, z, tracks, parts)

    def forecast_windows(self, windows, horizon_steps: int = 100, dt_s: float = 0.1) -> list[Forecast]:
        """One model call per (candidate, L) for all `windows`, then the scoring and choice tick by
        tick, in order: the same forecasts as `forecast` tick by tick (to the rounding of a
        batched float32 model). A candidate that refuses raises before any tick is served."""
        groups: dict[tuple[int, int], list] = {}
        for i, w in enumerate(windows):
            for c, part in zip(self._act(len(w.uavs)), w.parts):
                groups.setdefault((int(c), len(w.uavs)), []).append((i, part))
        made: dict[tuple[int, int], Forecast] = {}
        for (c, L), members in groups.items():
            fcs = self._pred(c, L).forecast_windows([p for _, p in members], horizon_steps, dt_s)
            made.update({(i, c): f for (i, _), f in zip(members, fcs)})
        out = []
        for i, w in enumerate(windows):
            fcs = [made[(i, int(c))] for c in self._act(len(w.uavs))]
            P = np.stack([np.asarray(f.p_enu_m, float) for f in fcs])  # (C_active, L, H, 3)
            out.append(self.serve(w.t_ns, w.uavs, np.asarray(w.tracks.positions(), float), P,
                                  [f.spread_m for f in fcs], dt_s))
        return out

    def forecast(self, tracks, horizon_steps: int = 100, dt_s: float = 0.1) -> Forecast:
        w = self.window(tracks, horizon_steps, dt_s)
        if w is None:
            return empty_forecast(tracks.t_ns, self.name, dt_s, horizon_steps)
        return self.forecast_windows([w], horizon_steps, dt_s)[0]

    def serve(self, t_ns: int, uavs: tuple, pos: np.ndarray, P: np.ndarray, spreads=None,
              dt_s: float = 0.1) -> Forecast:
        """One tick from the active candidates' forecasts P (C_active, L, H, 3) (in the order of
        `active(L)`) of the UAVs `uavs` tracked at `pos` (L, 3): score what has matured, choose
        per UAV, remember P. `forecast` is the candidates' forecasts then this; an offline
        evaluation may batch the candidates and call this tick by tick (`replay_runs`)."""
        t_ns, uavs, H, L = int(t_ns), tuple(int(u) for u in uavs), int(P.shape[2]), len(uavs)
        act = self._act(L)
        if P.shape[:2] != (len(act), L) or pos.shape != (L, 3):
            raise ValueError(f"P must be ({len(act)}, {L}, H, 3) and pos ({L}, 3), got {P.shape} and {pos.shape}")
        rows = self._rows(uavs)
        self._score_matured(t_ns, uavs, pos, rows, act)
        self._last[rows] = t_ns
        stale = np.flatnonzero((self._sys >= 0) & (t_ns - self._last > H * dt_s * 1e9))
        for r in stale:  # not tracked for one horizon: forgotten
            self._slot.pop(int(self._sys[r]), None)
            self._sys[r] = -1
        self._past.append((t_ns, float(dt_s), uavs, act, H, P))
        for col, v in zip(self._meta, (t_ns, float(dt_s), H)):
            col.append(v)
        m, ok = self._means(rows, act, dt_s)
        where = np.full(len(self.names), -1, np.intp)
        where[act] = np.arange(len(act))
        ar = np.arange(L)
        best = np.argmin(m, axis=1)
        cur = where[self._serv[rows]]
        cur = np.where((cur < 0) | ~np.isfinite(m[ar, np.maximum(cur, 0)]), best, cur)
        cur = np.where((best != cur) & (m[ar, best] < self.switch_ratio * m[ar, cur]), best, cur)
        choice = np.where(ok, cur, where[self.names.index(self.default)])  # index into act
        self._serv[rows] = act[choice]
        out = P[choice, ar]
        okr = np.flatnonzero(ok)
        if self.mode == "mix" and okr.size:  # weights 1/score² per UAV where it has evidence (the chosen one leads)
            w = 1.0 / np.maximum(m[okr], 1e-6) ** 2
            w = w / w.sum(axis=1, keepdims=True)
            Pm = np.swapaxes(P[:, okr].reshape(len(act), okr.size, -1), 0, 1)  # (n, C_active, H·3)
            out[okr] = (w[:, None, :] @ Pm)[:, 0].reshape(okr.size, H, 3)
        spread = self._spread(rows, act[choice], H, dt_s, spreads, choice)
        for c, k in zip(*np.unique(act[choice], return_counts=True)):
            self.served_ticks[self.names[c]] += int(k)
        return Forecast(t_ns, self.name, float(dt_s), uavs, out, spread, tuple(self.names[c] for c in act[choice]))

    def _spread(self, rows, cand, H: int, dt_s: float, spreads, choice):
        """(L, H): the served candidate's realised RMS error per lead (interpolated over the steps,
        0 at t) where every lead has been seen, else its own spread, else None."""
        per_s = int(round(1.0 / dt_s))
        n = H // per_s
        L = len(rows)
        own = np.ones(L, bool)
        out = np.zeros((L, H))
        if n >= 1 and self._S.shape[2] >= n:
            own = ~np.all(self._N[rows, cand, :n] > 0, axis=1)
            y = np.concatenate([np.zeros((L, 1)), np.sqrt(self._S[rows, cand, :n])], axis=1)  # at 0, 1, .. n s
            j, j1, tx, knot = _interp_grid(H, per_s, n)
            yj = y[:, j]
            out = np.ascontiguousarray(np.where(knot, yj, (y[:, j1] - yj) * tx + yj))  # np.interp(t, 0..n, y) per row
        for i in np.flatnonzero(own):
            s = None if spreads is None else spreads[choice[i]]
            if s is None:
                return None
            out[i] = np.asarray(s)[i]
        return out


@lru_cache(maxsize=16)
def _interp_grid(H: int, per_s: int, n: int):
    """np.interp of t = 1/per_s .. H/per_s s on the knots 0, 1, .. n s, as index arrays: the left
    knot j, the right one, t - j (the slope's divisor is 1 s), and where t is a knot or past n."""
    t = np.arange(1, H + 1) / per_s
    x = np.arange(0, n + 1).astype(float)
    j = np.clip(np.searchsorted(x, t, side="right") - 1, 0, n)
    j1 = np.minimum(j + 1, n)
    return j, j1, t - x[j], (x[j] == t) | (j == n)


def guarded(model, n_uavs: int | None = None, dims: int = 3, name: str = "guard", extra=(), **kw) -> GuardPredictor:
    """The default guard: `model` (e.g. the GKAE; None: none) first, then the `extra` learned
    models (each a predictor for any L, or {L: predictor} for a model made for some L only, e.g.
    a fixed-L GKAE), then ct, cv and hold. `extra` items are (name, predictor-or-dict) pairs or
    predictors (named by their `name`)."""
    from predict.physical import ConstantTurnPredictor, ConstantVelocityPredictor
    cands: dict = {} if model is None else {getattr(model, "name", "model"): model}
    for m in extra:
        nm, m = m if isinstance(m, tuple) else (getattr(m, "name", f"model{len(cands)}"), m)
        cands.setdefault(nm, m)
    cands.update(ct=ConstantTurnPredictor(), cv=ConstantVelocityPredictor(), hold=HoldPredictor())
    return GuardPredictor(cands, name=name, dims=dims, **kw)


def replay_runs(guard: GuardPredictor, p_true, tp, tv, dt_s: float = 0.1, horizon_steps: int = 100,
                eval_from_s: float = 20.0, eval_every_s: float = 1.0, window_steps: int = 8) -> dict:
    """Stream tracked runs through `guard` tick by tick, as the CU would, and score at forecast
    times t0 = eval_from_s, + eval_every_s, ... (whole horizon inside the run) the guard and each
    of its candidates against the truth (ε_pred per step over the guard's dims, m²).

    p_true: (B, T, L, 3) true positions; tp, tv: (B, T, L, 3) tracked positions / velocities.
    Every candidate must have `predict_batch` (all ticks of a run are forecast in one call each).
    Returns {"eps": {name: (N, H)} for every candidate at this L and "served" (the guard), "served_share":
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
    names = guard.active(L)
    eps: dict[str, list] = {n: [] for n in names + ("served",)}
    share = {n: 0 for n in guard.names}
    uavs = tuple(range(1, L + 1))
    win = np.clip(np.arange(n_ticks)[:, None] + np.arange(-window_steps + 1, 1)[None], 0, None)  # (n, W)
    for b in range(B):
        guard.reset()
        hp, hv = tp[b][win], tv[b][win]  # (n, W, L, 3)
        P = np.stack([guard.candidate(n, L).predict_batch(hp, hv, H) for n in names])  # (C, n, L, H, 3)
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
        for c, n in enumerate(names):
            eps[n].append(eps_by_step_m2(cand_a[c], fut, guard.dims))
    tot = max(1, sum(share.values()))
    return {"eps": {n: np.concatenate(v) for n, v in eps.items()},
            "served_share": {n: share[n] / tot for n in guard.names}}
