"""Scoring forecasts and power plans against where the UAVs really went, in bounded memory.

A reference is one of:

- `FrameRef`: frames of every UAV at once: the simulated `/truth`, or the CU's own `/tracks`;
- `FixRef`: the vehicles' own reports, one UAV at a time: the raw fixes (`/uav/<sysid>/fix`, or
  positions re-decoded from `/mavlink/in`), kept as WGS84 and placed in the CU's ENU frame about
  the run's origin. Reports come at the vehicle's rate (1 Hz on many autopilot links), so two
  reports up to `FIX_MAX_GAP_S` apart are interpolated across (frames: `REF_MAX_GAP_S`).

`Scorer` keeps the forecasts and plans still waiting for their reference in a queue ordered by
the end of their horizon. One is scored once the reference is complete past that end
(`ready_ns`); one the reference never covers (no truth in the stream, a vehicle's reports stopped)
is dropped `STALE_S` after its end and counted in `unscored`. A plan is scored only where the
reference covers, over its whole horizon, every UAV its tick's forecast was made for (else it
too is `unscored`); other reference UAVs count where they are covered, as absent elsewhere. So the queue advances on time as well
as on the reference, and holds at most (horizon + STALE_S) seconds of ticks whatever the stream.

The forecast error is the paper's ε (predict.metrics): per step the mean over UAVs of the squared
3D error, ε_mean its mean over the whole seconds of the horizon (Δt = 1..10 s at H = 100, dt 0.1 s).

Who else could use it: anything that keeps forecasts or plans pending until later reports cover
their horizon (the guard's per-UAV realised error, predict/guard.py; the online margin's pending
plans, covert/online.py) can keep the reports in a `FixRef` (or frames in a `FrameRef`) and ask
`at_many(uavs, times)` once per tick for every pending item's horizon, instead of scoring per
report in Python. (~460 lines, over the ~400 guide: the two references and the queue that reads
them belong together.)
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

from covert.detection import detected, grid_steps, power_fraction
from covert.power import safe_power_w
from link.geodesy import EnuFrame, Origin
from predict.metrics import eps_by_step_m2, eps_mean_m2, whole_second_steps

REF_MAX_GAP_S = 0.5  # frames (truth, tracks) further apart than this are not interpolated across
FIX_MAX_GAP_S = 1.5  # a vehicle's reports further apart than this are not interpolated across
STALE_S = 5.0  # a forecast or plan whose horizon ended this long ago without a reference is dropped
TRIM_EVERY_NS = 1_000_000_000  # references are trimmed at most once per second of their clock


class FrameRef:
    """Reference positions over time, for interpolation: a buffer of frames (t_ns, every UAV's
    position or NaN where a UAV was absent), trimmed as scoring moves on."""

    max_gap_s = REF_MAX_GAP_S

    def __init__(self) -> None:
        self.col: dict[int, int] = {}  # sysid -> column
        self._t = np.zeros(64, np.int64)
        self._p = np.full((64, 4, 3), np.nan)
        self._a = 0  # first live frame
        self._n = 0  # one past the last frame
        self.latest_ns: int | None = None
        self.version = 0  # changes with every add and trim (for caches of interpolated values)
        self._trimmed_ns = -(1 << 62)

    def __len__(self) -> int:
        return self._n - self._a

    def add(self, t_ns: int, uavs, p) -> None:
        p = np.asarray(p, float).reshape(-1, 3)
        for u in uavs:
            if int(u) not in self.col:
                self.col[int(u)] = len(self.col)
        if len(self.col) > self._p.shape[1]:
            grown = np.full((self._p.shape[0], max(2 * self._p.shape[1], len(self.col)), 3), np.nan)
            grown[:, :self._p.shape[1]] = self._p
            self._p = grown
        if self._n == len(self._t):  # full: drop trimmed frames, grow if still needed
            live = self._n - self._a
            cap = max(64, 2 * live) if live > len(self._t) // 2 else len(self._t)
            t, pp = np.zeros(cap, np.int64), np.full((cap,) + self._p.shape[1:], np.nan)
            t[:live], pp[:live] = self._t[self._a:self._n], self._p[self._a:self._n]
            self._t, self._p, self._a, self._n = t, pp, 0, live
        row = self._p[self._n]
        row[:] = np.nan
        if len(uavs):
            row[[self.col[int(u)] for u in uavs]] = p
        self._t[self._n] = int(t_ns)
        self._n += 1
        self.version += 1
        self.latest_ns = t_ns if self.latest_ns is None else max(self.latest_ns, t_ns)

    def ready_ns(self) -> int | None:
        """Scoring may use the reference up to this time: every UAV is in every frame."""
        return self.latest_ns

    def trim(self, before_ns: int) -> None:
        """Forget frames older than `before_ns`, keeping the last one before it (to interpolate from).
        Lazily: only once `before_ns` is TRIM_EVERY_S past the last trim (what is kept longer
        changes no interpolation at or after `before_ns`)."""
        if before_ns < self._trimmed_ns + TRIM_EVERY_NS:
            return
        self._trimmed_ns = before_ns
        k = int(np.searchsorted(self._t[self._a:self._n], before_ns, side="left"))
        self._a = min(self._a + max(k - 1, 0), self._n)
        self.version += 1

    def uavs(self) -> list[int]:
        return sorted(self.col)

    def at_many(self, uavs, t_ns) -> np.ndarray:
        """(len(uavs), K, 3) positions at times t_ns (K,); NaN where a UAV is absent or the time is
        not bracketed by two frames at most REF_MAX_GAP_S apart (or hit exactly)."""
        q = np.asarray(t_ns, np.int64)
        out = np.full((len(uavs), len(q), 3), np.nan)
        ts = self._t[self._a:self._n]
        if len(ts) == 0 or len(uavs) == 0:
            return out
        cols = np.array([self.col.get(int(u), -1) for u in uavs])
        known = cols >= 0
        if not known.any():
            return out
        ps = self._p[self._a:self._n][:, cols[known]]  # (T, U', 3)
        out[known] = _interp(ts, ps, q, self.max_gap_s)
        return out


def _interp(ts, ps, q, max_gap_s: float) -> np.ndarray:
    """Positions ps (T, U, 3) at sorted times ts (T,) interpolated to q (K,): (U, K, 3), NaN where
    q is neither hit exactly nor bracketed by two samples at most max_gap_s apart."""
    i0 = np.searchsorted(ts, q, side="right") - 1
    c0 = np.clip(i0, 0, len(ts) - 1)
    c1 = np.clip(i0 + 1, 0, len(ts) - 1)
    exact = (i0 >= 0) & (ts[c0] == q)
    between = (i0 >= 0) & (i0 + 1 < len(ts)) & ((ts[c1] - ts[c0]) <= max_gap_s * 1e9)
    w = ((q - ts[c0]) / np.maximum(ts[c1] - ts[c0], 1)).astype(float)[None, :, None]
    p0 = ps[c0].transpose(1, 0, 2)  # (U, K, 3)
    p1 = ps[c1].transpose(1, 0, 2)
    val = np.where(exact[None, :, None], p0, p0 * (1 - w) + p1 * w)
    val[:, ~(exact | between)] = np.nan
    return val


def parse_origin(value) -> Origin | None:
    """An origin from a config value or an `/origin` payload: "lat,lon,alt", a dict with lat_deg /
    lon_deg / alt_m (or latitude / longitude / altitude, or an "origin" string). None: not one."""
    try:
        if isinstance(value, Origin):
            return value
        if isinstance(value, str):
            return Origin.parse(value)
        if isinstance(value, dict):
            if isinstance(value.get("origin"), str):
                return Origin.parse(value["origin"])
            for k in (("lat_deg", "lon_deg", "alt_m"), ("latitude", "longitude", "altitude")):
                if all(x in value for x in k):
                    return Origin(*(float(value[x]) for x in k))
    except (ValueError, TypeError):
        return None
    return None


class FixRef:
    """The vehicles' own reports, per UAV: (t_ns, lat, lon, alt) kept, ENU about the origin
    derived (again, should the origin change). A report that is no position (lat = lon = 0,
    outside WGS84, non-finite) or older than the UAV's last one is counted in `rejected`.

    Storage is one row per UAV in padded arrays (times (R, C), positions (R, C, 3), the live
    span [a, n) of each row), so that interpolating every UAV at many times (`at_many`), the
    reference's readiness and trimming are a few numpy calls whatever the number of UAVs."""

    max_gap_s = FIX_MAX_GAP_S

    def __init__(self, origin: Origin | None = None) -> None:
        self.frame = EnuFrame(origin or Origin())
        self.row: dict[int, int] = {}  # sysid -> row
        self._t = np.zeros((4, 64), np.int64)
        self._geo = np.zeros((4, 64, 3))
        self._enu = np.zeros((4, 64, 3))
        self._a = np.zeros(4, np.int64)  # first live report of each row
        self._n = np.zeros(4, np.int64)  # one past the last
        self.latest_ns: int | None = None
        self.version = 0
        self.added = 0
        self.rejected = 0
        self._trimmed_ns = -(1 << 62)
        self._ready: tuple[int, int] = (-1, 0)  # (reports added, ready_ns) of the last ready_ns

    def __len__(self) -> int:
        R = len(self.row)
        return int((self._n[:R] - self._a[:R]).sum())

    @property
    def origin(self) -> Origin:
        return self.frame.origin

    def set_origin(self, origin: Origin) -> None:
        if origin == self.frame.origin:
            return
        self.frame = EnuFrame(origin)
        for r in self.row.values():
            for i in range(int(self._a[r]), int(self._n[r])):
                self._enu[r, i] = self.frame.to_enu(*self._geo[r, i])
        self.version += 1

    def _new_row(self, u: int) -> int:
        r = len(self.row)
        if r == len(self._a):  # more UAVs than rows: twice the rows
            R, C = 2 * r, self._t.shape[1]
            for name, shape in (("_t", (R, C)), ("_geo", (R, C, 3)), ("_enu", (R, C, 3)), ("_a", (R,)), ("_n", (R,))):
                old = getattr(self, name)
                new = np.zeros(shape, old.dtype)
                new[:r] = old
                setattr(self, name, new)
        self.row[u] = r
        return r

    def _make_room(self, r: int) -> None:
        """Row r is full: move its live reports to the front, or give every row twice the room."""
        a, n = int(self._a[r]), int(self._n[r])
        live = n - a
        C = self._t.shape[1]
        if live > C // 2:
            for name in ("_t", "_geo", "_enu"):
                old = getattr(self, name)
                new = np.zeros((old.shape[0], 2 * C) + old.shape[2:], old.dtype)
                new[:, :C] = old
                setattr(self, name, new)
            return
        for d in (self._t, self._geo, self._enu):
            d[r, :live] = d[r, a:n]
        self._a[r], self._n[r] = 0, live

    def add_fix(self, sysid: int, t_ns: int, lat_deg: float, lon_deg: float, alt_m: float,
                enu: tuple[float, float, float] | None = None) -> bool:
        """Add one report; `enu`: its ENU position about this reference's origin where the caller
        has it already (else computed here)."""
        u, t = int(sysid), int(t_ns)
        ok = all(map(math.isfinite, (lat_deg, lon_deg, alt_m))) and abs(lat_deg) <= 90 and abs(lon_deg) <= 180 \
            and (lat_deg, lon_deg) != (0.0, 0.0)
        r = self.row.get(u)
        if ok and r is not None and self._n[r] > self._a[r] and t <= self._t[r, self._n[r] - 1]:
            ok = False  # not after the UAV's last report
        if not ok:
            self.rejected += 1
            return False
        if r is None:
            r = self._new_row(u)
        if self._n[r] == self._t.shape[1]:
            self._make_room(r)
        n = int(self._n[r])
        self._t[r, n] = t
        self._geo[r, n] = (lat_deg, lon_deg, alt_m)
        self._enu[r, n] = self.frame.to_enu(lat_deg, lon_deg, alt_m) if enu is None else enu
        self._n[r] = n + 1
        self.added += 1
        self.version += 1
        self.latest_ns = t if self.latest_ns is None else max(self.latest_ns, t)
        return True

    def ready_ns(self) -> int | None:
        """Scoring may use the reference up to this time: the oldest last report of the UAVs still
        reporting (last report at most FIX_MAX_GAP_S before the latest of any). A UAV silent for
        longer cannot be interpolated past its last report plus the gap whatever comes next, so
        it holds nothing up; everything before this time is final."""
        if self.latest_ns is None:
            return None
        if self._ready[0] == self.added:  # no report since: the same answer (trimming keeps it)
            return self._ready[1]
        R = len(self.row)
        a, n = self._a[:R], self._n[:R]
        live = n > a
        last = self._t[np.arange(R)[live], n[live] - 1]
        alive = last[last >= self.latest_ns - int(self.max_gap_s * 1e9)]
        ready = int(alive.min()) if len(alive) else self.latest_ns
        self._ready = (self.added, ready)
        return ready

    def trim(self, before_ns: int) -> None:
        """Forget each UAV's reports older than `before_ns`, keeping the last one before it; lazily,
        as FrameRef.trim."""
        R = len(self.row)
        if not R or before_ns < self._trimmed_ns + TRIM_EVERY_NS:
            return
        self._trimmed_ns = before_ns
        a, n = self._a[:R], self._n[:R]
        k = self._t.shape[1]
        idx = np.arange(k)
        older = ((self._t[:R] < before_ns) & (idx >= a[:, None]) & (idx < n[:, None])).sum(axis=1)  # sorted rows
        self._a[:R] = np.minimum(a + np.maximum(older - 1, 0), n)
        self.version += 1

    def uavs(self) -> list[int]:
        live = self._n > self._a
        return sorted(u for u, r in self.row.items() if live[r])

    def at_many(self, uavs, t_ns) -> np.ndarray:
        """(len(uavs), K, 3) ENU positions at times t_ns (K,); NaN where a UAV has no report or the
        time is not bracketed by two of its reports at most FIX_MAX_GAP_S apart (or hit exactly).
        One searchsorted per UAV; the rest is vectorised over UAVs and times (the same arithmetic,
        element by element, as `_interp`)."""
        q = np.asarray(t_ns, np.int64)
        out = np.full((len(uavs), len(q), 3), np.nan)
        pos, rows = [], []
        for i, u in enumerate(uavs):
            r = self.row.get(int(u))
            if r is not None and self._n[r] > self._a[r]:
                pos.append(i)
                rows.append(r)
        if not rows:
            return out
        ra = np.array(rows)
        a, n = self._a[ra], self._n[ra]
        i0 = np.empty((len(rows), len(q)), np.int64)  # within each live span
        for j, (r, a_, n_) in enumerate(zip(rows, a.tolist(), n.tolist())):
            i0[j] = self._t[r, a_:n_].searchsorted(q, side="right")
        i0 -= 1
        last = (n - 1)[:, None]
        c0 = np.maximum(i0, 0)
        c0 += a[:, None]
        c1 = np.minimum(c0 + 1, last)  # i0 + 1 within the span (where i0 = -1 neither is used)
        np.minimum(c0, last, out=c0)
        rr = ra[:, None]
        t0, t1 = self._t[rr, c0], self._t[rr, c1]
        dt = t1 - t0
        ok = i0 >= 0
        exact = ok & (t0 == q)
        between = ok & (i0 + 1 < (n - a)[:, None]) & (dt <= self.max_gap_s * 1e9)
        w = ((q - t0) / np.maximum(dt, 1))[..., None]
        p0, p1 = self._enu[rr, c0], self._enu[rr, c1]
        val = np.where(exact[..., None], p0, p0 * (1 - w) + p1 * w)
        val[~(exact | between)] = np.nan
        out[pos] = val
        return out


class Scorer:
    """Scores forecasts and plans against one reference (module docstring). cfg: p_max_w,
    p_det_w, eta of the run."""

    def __init__(self, ref, cfg: dict, stale_s: float = STALE_S):
        self.ref = ref
        self.cfg = cfg
        self.stale_ns = int(stale_s * 1e9)
        self.pending: deque = deque()  # (t_end_ns, kind, t_ns, payload, nodes)
        self.unscored = 0
        self.eps_sum = 0.0
        self.eps_n = 0
        self.eps_by_step: np.ndarray | None = None
        self.eps_by_step_n = 0
        self.eps_dt_s: float | None = None  # the forecasts' step, for saying which Δt ε_mean averages
        self.det_01 = 0
        self.det_1s = 0
        self.det_n = 0
        self.frac_sum = 0.0
        self.frac_n = 0
        self._at_cache: tuple | None = None
        self._pos_cache: tuple | None = None
        self._fc_uavs: tuple[int, list] | None = None  # (t_ns, UAVs) of the last forecast scored

    def push(self, kind: str, t_ns: int, payload: dict, nodes) -> None:
        if kind == "power":
            pw = payload["power_w"]
            h = len(pw[0]) if len(pw) else 0
        else:
            h = len(payload["p_enu_m"][0]) if len(payload["uav"]) else 0  # (L, H, 3)
        t_end = t_ns + int(round(h * float(payload.get("dt_s", 0.1)) * 1e9))
        self.pending.append((t_end, kind, t_ns, payload, nodes))

    def advance(self, now_ns: int | None = None) -> None:
        """Score what the reference now covers; with now_ns, drop what it never will (stale)."""
        ready = self.ref.ready_ns()
        while self.pending and ready is not None and self.pending[0][0] <= ready:
            _, kind, t_ns, payload, nodes = self.pending.popleft()
            if kind == "forecast":
                self._forecast(t_ns, payload)
            elif nodes is not None:
                self._power(t_ns, payload, nodes)
        if now_ns is not None:
            while self.pending and self.pending[0][0] < now_ns - self.stale_ns:
                self.pending.popleft()
                self.unscored += 1
        oldest = self.pending[0][2] if self.pending else ready if ready is not None else now_ns
        if oldest is not None:
            self.ref.trim(oldest - int(1e9))

    def _times(self, t_ns, h, dt_s):
        return t_ns + np.round(np.arange(1, h + 1) * dt_s * 1e9).astype(np.int64)

    def _ref_at(self, t_ns, h, dt_s, uavs=None) -> np.ndarray:
        """(len(uavs), h, 3) reference positions at t_ns + k·dt_s, k = 1..h (every reference UAV,
        sorted, when uavs is None). A tick's forecast and plan are scored back to back against
        the same reference, so the interpolation of every UAV is made once and shared."""
        key = (t_ns, h, dt_s, self.ref.version)
        if self._at_cache is None or self._at_cache[0] != key:
            all_uavs = self.ref.uavs()
            self._at_cache = (key, {u: i for i, u in enumerate(all_uavs)},
                              self.ref.at_many(all_uavs, self._times(t_ns, h, dt_s)))
        _, index, at = self._at_cache
        if uavs is None:
            return at
        out = np.full((len(uavs), h, 3), np.nan)
        rows = [(k, index[int(u)]) for k, u in enumerate(uavs) if int(u) in index]
        if rows:
            dst, src = zip(*rows)
            out[list(dst)] = at[list(src)]
        return out

    def _forecast(self, t_ns, d) -> None:
        uav = list(d["uav"])
        self._fc_uavs = (t_ns, uav)
        if not uav:
            return
        p = np.asarray(d["p_enu_m"], float).reshape(len(uav), -1, 3)
        H, dt_s = p.shape[1], float(d["dt_s"])
        true = self._ref_at(t_ns, H, dt_s, uav)  # (L, H, 3)
        ok = ~np.isnan(true).any(axis=(1, 2))  # a UAV that left the reference within the horizon is not scored
        if not ok.any():
            return
        e = eps_by_step_m2(p[ok][None], true[ok][None])[0]  # (H,) ε_pred per step, mean over UAVs
        self.eps_sum += float(eps_mean_m2(e, dt_s))
        self.eps_n += 1
        if self.eps_by_step is None or len(self.eps_by_step) != H:
            self.eps_by_step, self.eps_by_step_n = np.zeros(H), 0
        self.eps_dt_s = dt_s
        self.eps_by_step += e
        self.eps_by_step_n += 1

    def _power(self, t_ns, d, nodes) -> None:
        tx = np.asarray(d["power_w"], float)
        ids = tuple(int(i) for i in d["node"])
        c = self._pos_cache  # (the nodes dict itself, ids, positions): a new /nodes is a new dict
        if c is None or c[0] is not nodes or c[1] != ids:
            if not all(i in nodes for i in ids):  # a plan for nodes no /nodes placed: not scored
                self.unscored += 1
                return
            c = self._pos_cache = (nodes, ids, np.array([nodes[i] for i in ids], float))
        pos = c[2]
        H, dt_s = tx.shape[1], float(d.get("dt_s", 0.1))
        if not self.ref.uavs():
            return
        up = self._ref_at(t_ns, H, dt_s)  # (L, H, 3)
        if self._fc_uavs is not None and self._fc_uavs[0] == t_ns:  # the UAVs the plan was made for
            need = self._ref_at(t_ns, H, dt_s, self._fc_uavs[1])
            if np.isnan(need).any():  # the reference lost one of them within the horizon: not scored
                self.unscored += 1
                return
        up = np.where(np.isnan(up), 1e12, up)  # a UAV absent at a step cannot detect anyone then
        true_w = safe_power_w(pos, up, self.cfg.get("p_max_w", 20.0), self.cfg.get("p_det_w", 1e-6),
                              self.cfg.get("eta", 1.0))
        det = detected(true_w, tx)  # (N, H): P_true < P_tx
        self.det_n += 1
        self.det_01 += bool(det.any())  # every plan step (the 0.1 s grid)
        if abs(round(1.0 / dt_s) * dt_s - 1.0) < 1e-9 and H * dt_s >= 1.0 - 1e-9:
            self.det_1s += bool(det[:, grid_steps(H, dt_s, 1.0)].any())  # the paper's 1 s grid
        self.frac_sum += float(power_fraction(tx, true_w).mean())
        self.frac_n += 1

    def result(self) -> dict:
        return {
            "eps_mean_m2": self.eps_sum / self.eps_n if self.eps_n else None,
            "forecast_ticks": self.eps_n,
            "pdet": self.det_01 / self.det_n if self.det_n else None,
            "pdet_1s": self.det_1s / self.det_n if self.det_n else None,
            "pdet_ticks": self.det_n,
            "power_fraction": self.frac_sum / self.frac_n if self.frac_n else None,
            "unscored": self.unscored,
            "eps_whole_s": None if self.eps_by_step is None or self.eps_dt_s is None else
            [float((i + 1) * self.eps_dt_s) for i in whole_second_steps(len(self.eps_by_step), self.eps_dt_s)],
            "eps_by_step_m2": None if self.eps_by_step is None or not self.eps_by_step_n else
            (self.eps_by_step / self.eps_by_step_n).round(3).tolist(),
        }
