"""The run summary, computed from log records alone.

`SummaryAccumulator.add(topic, t_ns, payload)` takes the records a run writes (the live sinks
feed it the very records they log; `covert evaluate` feeds it the log), so the live summary and
the offline evaluation agree by construction. Figures:

- frames in (datagrams on /mavlink/in), decoder frames / positions / rejected (last /cu/stats);
- UAVs tracked (at the end, the most at once, every sysid ever tracked);
- tracking RMSE (m) of /tracks against /truth interpolated to the tick time, after `warmup_s`;
- forecast error ε_mean (m², mean over UAVs and the H steps, DESIGN.md's metric) of each /forecast
  against /truth at t + k·dt, or, in a log without truth, against the later /tracks;
- P_det: the fraction of ticks whose /power plan is detected (any node, any step; on the paper's
  1 s grid and on the 0.1 s plan grid), with the truly safe power from the same reference
  positions (covert.power.safe_power_w), and the mean used power fraction
  (covert.detection.power_fraction: min(P_tx, P_true)/P_true);
- tick latency p50/p99 (ms, /cu/stats total) and the predictor that served each tick.

A forecast or plan is scored once the reference stream has passed the end of its horizon, so
the last H seconds of a run are not scored (`*_ticks` say how many were).
"""
from __future__ import annotations

from collections import Counter, deque

import numpy as np

REF_MAX_GAP_S = 0.5  # reference samples further apart than this are not interpolated across


class _Ref:
    """Reference positions (truth or tracks) over time, for interpolation: a buffer of frames
    (t_ns, every UAV's position or NaN where a UAV was absent), trimmed as scoring moves on."""

    def __init__(self, keep_s: float):
        self.keep_ns = int(keep_s * 1e9)
        self.col: dict[int, int] = {}  # sysid -> column
        self._t = np.zeros(64, np.int64)
        self._p = np.full((64, 4, 3), np.nan)
        self._a = 0  # first live frame
        self._n = 0  # one past the last frame
        self.latest_ns: int | None = None
        self.version = 0  # changes with every add and trim (for caches of interpolated values)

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

    def trim(self, before_ns: int) -> None:
        """Forget frames older than `before_ns`, keeping the last one before it (to interpolate from)."""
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
        i0 = np.searchsorted(ts, q, side="right") - 1
        c0 = np.clip(i0, 0, len(ts) - 1)
        c1 = np.clip(i0 + 1, 0, len(ts) - 1)
        exact = (i0 >= 0) & (ts[c0] == q)
        between = (i0 >= 0) & (i0 + 1 < len(ts)) & ((ts[c1] - ts[c0]) <= REF_MAX_GAP_S * 1e9)
        w = ((q - ts[c0]) / np.maximum(ts[c1] - ts[c0], 1)).astype(float)[None, :, None]
        p0 = ps[c0].transpose(1, 0, 2)  # (U', K, 3)
        p1 = ps[c1].transpose(1, 0, 2)
        val = np.where(exact[None, :, None], p0, p0 * (1 - w) + p1 * w)
        val[:, ~(exact | between)] = np.nan
        out[known] = val
        return out

    def at(self, uav: int, t_ns) -> np.ndarray:
        """(K, 3) positions of one UAV at times t_ns (K,) (see at_many)."""
        return self.at_many([uav], t_ns)[0]


class _Scorer:
    """Scores forecasts and plans against one reference stream (truth or tracks)."""

    def __init__(self, cfg: dict, horizon_s: float):
        self.ref = _Ref(keep_s=horizon_s + 2.0)
        self.cfg = cfg
        self.pending: deque = deque()  # (t_end_ns, kind, t_ns, payload)
        self.eps_sum = 0.0
        self.eps_n = 0
        self.eps_by_step: np.ndarray | None = None
        self.eps_by_step_n = 0
        self.det_01 = 0
        self.det_1s = 0
        self.det_n = 0
        self.frac_sum = 0.0
        self.frac_n = 0
        self._at_cache = None
        self._pos_cache = None

    def push(self, kind: str, t_ns: int, payload: dict, nodes) -> None:
        if kind == "power":
            pw = payload["power_w"]
            h = len(pw[0]) if len(pw) else 0
        else:
            h = len(payload["p_enu_m"][0]) if len(payload["uav"]) else 0  # (L, H, 3)
        t_end = t_ns + int(round(h * float(payload.get("dt_s", 0.1)) * 1e9))
        self.pending.append((t_end, kind, t_ns, payload, nodes))

    def advance(self) -> None:
        lt = self.ref.latest_ns
        while self.pending and lt is not None and self.pending[0][0] <= lt:
            _, kind, t_ns, payload, nodes = self.pending.popleft()
            if kind == "forecast":
                self._forecast(t_ns, payload)
            elif nodes is not None:
                self._power(t_ns, payload, nodes)
        oldest = self.pending[0][2] if self.pending else lt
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
        if not uav:
            return
        p = np.asarray(d["p_enu_m"], float).reshape(len(uav), -1, 3)
        H = p.shape[1]
        true = self._ref_at(t_ns, H, float(d["dt_s"]), uav)  # (L, H, 3)
        ok = ~np.isnan(true).any(axis=(1, 2))  # a UAV that left the reference within the horizon is not scored
        if not ok.any():
            return
        e = np.sum((p[ok] - true[ok]) ** 2, axis=-1).mean(axis=0)  # (H,) mean over UAVs
        self.eps_sum += float(e.mean())
        self.eps_n += 1
        if self.eps_by_step is None or len(self.eps_by_step) != H:
            self.eps_by_step, self.eps_by_step_n = np.zeros(H), 0
        self.eps_by_step += e
        self.eps_by_step_n += 1

    def _power(self, t_ns, d, nodes) -> None:
        from covert.detection import detected, grid_steps, power_fraction
        from covert.power import safe_power_w
        tx = np.asarray(d["power_w"], float)
        ids = tuple(int(i) for i in d["node"])
        c = self._pos_cache  # (the nodes dict itself, ids, positions): a new /nodes is a new dict
        if c is None or c[0] is not nodes or c[1] != ids:
            c = self._pos_cache = (nodes, ids, np.array([nodes[i] for i in ids], float))
        pos = c[2]
        H, dt_s = tx.shape[1], float(d.get("dt_s", 0.1))
        if not self.ref.col:
            return
        up = self._ref_at(t_ns, H, dt_s)  # (L, H, 3)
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
            "forecast_eps_m2": self.eps_sum / self.eps_n if self.eps_n else None,
            "forecast_ticks": self.eps_n,
            "pdet": self.det_01 / self.det_n if self.det_n else None,
            "pdet_1s": self.det_1s / self.det_n if self.det_n else None,
            "pdet_ticks": self.det_n,
            "power_fraction": self.frac_sum / self.frac_n if self.frac_n else None,
            "eps_by_step_m2": None if not self.eps_by_step_n else (self.eps_by_step / self.eps_by_step_n).round(3).tolist(),
        }


class SummaryAccumulator:
    """Builds the run summary from records. cfg: the run's effective configuration (CUConfig.to_dict
    or the log's metadata): horizon_steps, rate_hz, p_max_w, p_det_w, eta are read from it."""

    def __init__(self, cfg: dict | None = None, warmup_s: float = 5.0, keep_paths: bool = True):
        self.cfg = dict(cfg or {})
        horizon_s = int(self.cfg.get("horizon_steps", 100)) / float(self.cfg.get("rate_hz", 10.0))
        self.warmup_ns = int(warmup_s * 1e9)
        self.vs_truth = _Scorer(self.cfg, horizon_s)
        self.vs_tracks = _Scorer(self.cfg, horizon_s)
        self.truth_ref = _Ref(keep_s=5.0)
        self.counts: Counter = Counter()
        self.nodes: dict[int, list] = {}
        self.t_first: int | None = None
        self.t_last: int | None = None
        self.t_first_track: int | None = None
        self.tick_first: int | None = None
        self.tick_last: int | None = None
        self.latency: list[float] = []
        self.last_counters: dict = {}
        self.predictor_ticks: Counter = Counter()
        self.uavs_ever: set[int] = set()
        self.uavs_max = 0
        self.uavs_last = 0
        self._uavs_now = 0
        self.track_pending: deque = deque()
        self.trk_se = 0.0
        self.trk_n = 0
        self.sim_sent: int | None = None
        self.keep_paths = keep_paths
        # For the plot: paths per UAV, a few forecasts, the latest plan.
        self.truth_path: dict[int, list] = {}
        self.track_path: dict[int, list] = {}
        self.forecasts_kept: list[dict] = []
        self.last_power: dict | None = None
        self.power_sum_w: dict[int, float] = {}  # per node, the sum over plans of the first step's limit
        self.power_n = 0
        self._last_kept_fc_ns: int | None = None

    def add(self, topic: str, t_ns: int, payload) -> None:
        self.counts[topic] += 1
        if self.t_first is None or t_ns < self.t_first:
            self.t_first = t_ns
        self.t_last = t_ns if self.t_last is None else max(self.t_last, t_ns)
        if topic == "/truth":
            self._truth(t_ns, payload)
        elif topic == "/tracks":
            self._tracks(t_ns, payload)
        elif topic == "/forecast":
            self.vs_truth.push("forecast", t_ns, payload, None)
            if not self.counts["/truth"]:  # with truth in the log, tracks are not the reference
                self.vs_tracks.push("forecast", t_ns, payload, None)
            mature = self.t_first_track is not None and t_ns - self.t_first_track >= self.warmup_ns
            if self.keep_paths and mature and len(payload["uav"]) and (self._last_kept_fc_ns is None or
                                                                  t_ns - self._last_kept_fc_ns >= 10e9):
                self.forecasts_kept.append(payload)
                self._last_kept_fc_ns = t_ns
        elif topic == "/power":
            self.vs_truth.push("power", t_ns, payload, self.nodes)
            if not self.counts["/truth"]:
                self.vs_tracks.push("power", t_ns, payload, self.nodes)
            self.last_power = payload
            pw = np.asarray(payload["power_w"], float)
            now_w = pw[:, 0] if pw.ndim == 2 and pw.shape[1] else []
            for i, w in zip(payload["node"], now_w):
                self.power_sum_w[int(i)] = self.power_sum_w.get(int(i), 0.0) + float(w)
            self.power_n += 1
        elif topic == "/nodes":
            self.nodes = {int(i): p for i, p in zip(payload["node"], payload["p_enu_m"])}
        elif topic == "/cu/stats":
            self.tick_first = t_ns if self.tick_first is None else self.tick_first
            self.tick_last = t_ns
            self.latency.append(float(payload["latency_ms"]["total_ms"]))
            self.last_counters = payload["counters"]
            if payload.get("positions_tick", 0) > 0:  # the end = the last tick the stream was alive
                self.uavs_last = self._uavs_now
            if payload.get("predictor"):
                self.predictor_ticks[payload["predictor"]] += 1
        elif topic == "/cu/summary" and payload.get("sim_sent") is not None:
            self.sim_sent = int(payload["sim_sent"])

    def _truth(self, t_ns, d) -> None:
        p = np.asarray(d["p_enu_m"], float).reshape(-1, 3)
        self.vs_truth.ref.add(t_ns, d["uav"], p)
        self.truth_ref.add(t_ns, d["uav"], p)
        self.vs_truth.advance()
        if self.keep_paths:
            for u, x in zip(d["uav"], p):
                self.truth_path.setdefault(int(u), []).append(x[:2].tolist())
        self._score_tracks()

    def _tracks(self, t_ns, d) -> None:
        tr = d["tracks"]
        uavs = [int(t["uav"]) for t in tr]
        self.uavs_ever.update(uavs)
        self.uavs_max = max(self.uavs_max, len(uavs))
        self._uavs_now = len(uavs)
        if tr and self.t_first_track is None:
            self.t_first_track = t_ns
        p = np.array([t["p_enu_m"] for t in tr], float).reshape(-1, 3)
        self.vs_tracks.ref.add(t_ns, uavs, p)
        self.vs_tracks.advance()
        if self.keep_paths:
            for u, x in zip(uavs, p):
                self.track_path.setdefault(u, []).append(x[:2].tolist())
        if tr and self.t_first_track is not None and t_ns - self.t_first_track >= self.warmup_ns:
            self.track_pending.append((t_ns, uavs, p))
        self._score_tracks()

    def _score_tracks(self) -> None:
        lt = self.truth_ref.latest_ns
        while self.track_pending and lt is not None and self.track_pending[0][0] <= lt:
            t_ns, uavs, p = self.track_pending.popleft()
            true = self.truth_ref.at_many(uavs, np.array([t_ns]))[:, 0]  # (L, 3)
            ok = ~np.isnan(true).any(axis=1)  # anonymous tracks and UAVs without truth are not scored
            self.trk_se += float(np.sum((p[ok] - true[ok]) ** 2))
            self.trk_n += int(ok.sum())
        if self.track_pending and lt is not None:
            self.truth_ref.trim(self.track_pending[0][0] - int(1e9))
        elif lt is not None:
            self.truth_ref.trim(lt - int(1e9))

    def result(self) -> dict:
        """The summary as a JSON-ready dict (None where a figure cannot be computed)."""
        has_truth = self.counts["/truth"] > 0
        sc = (self.vs_truth if has_truth else self.vs_tracks).result()
        lat = np.asarray(self.latency, float)
        c = self.last_counters
        return {
            "duration_s": None if self.tick_first is None else round((self.tick_last - self.tick_first) / 1e9, 3),
            "ticks": self.counts["/cu/stats"],
            "frames_in": self.counts["/mavlink/in"],
            "frames_decoded": c.get("decoder_frames"),
            "positions": c.get("decoder_positions"),
            "rejected": c.get("decoder_rejected"),
            "sysid_collisions": c.get("decoder_sysid_collisions"),
            "restarts": c.get("decoder_restarts"),
            "out_of_order": c.get("decoder_out_of_order"),
            "publish_errors": c.get("publish_errors"),
            "sink_errors": c.get("sink_errors"),
            "frames_out": self.counts["/mavlink/out"],
            "sim_sent": self.sim_sent,
            "uavs_tracked": self.uavs_last,
            "uavs_tracked_max": self.uavs_max,
            "uav_ids": sorted(self.uavs_ever),
            "tracking_rmse_m": float(np.sqrt(self.trk_se / self.trk_n)) if self.trk_n else None,
            "reference": "truth" if has_truth else "tracks",
            **sc,
            "latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
            "latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else None,
            "predictor": self.cfg.get("predictor"),
            "predictor_ticks": dict(sorted(self.predictor_ticks.items())),
            "ticks_with": {t: self.counts[t] for t in ("/tracks", "/forecast", "/power", "/cu/stats")},
        }


def _fmt(v, spec="") -> str:
    if v is None:
        return "n/a"
    return format(v, spec) if spec else str(v)


def format_table(s: dict, title: str = "covert central unit: run summary") -> str:
    """A plain-text table of the summary dict from `SummaryAccumulator.result()`."""
    ref = s.get("reference", "truth")
    pt = s.get("predictor_ticks") or {}
    rows = [
        ("duration (source clock)", f"{_fmt(s.get('duration_s'), '.1f')} s, {s.get('ticks')} ticks"),
        ("frames in / decoded / rejected", f"{s.get('frames_in')} / {_fmt(s.get('frames_decoded'))} / {_fmt(s.get('rejected'))}"),
        ("sysid collisions / restarts / out-of-order", f"{_fmt(s.get('sysid_collisions'))} / "
         f"{_fmt(s.get('restarts'))} / {_fmt(s.get('out_of_order'))}" + (
             "   <- SYSID COLLISION: a second sender used a UAV's sysid (spoofed or misconfigured UAV)"
             if s.get("sysid_collisions") else "")),
        ("frames sent by the swarm", _fmt(s.get("sim_sent"))),
        ("frames out (power plans)", _fmt(s.get("frames_out"))),
        ("publish errors / sink errors", f"{_fmt(s.get('publish_errors'))} / {_fmt(s.get('sink_errors'))}"
         + (f"   <- dropped: {'; '.join(s['sinks_dropped'])}" if s.get("sinks_dropped") else "")),
        ("UAVs tracked (end / max / ids)", f"{s.get('uavs_tracked')} / {s.get('uavs_tracked_max')} / {s.get('uav_ids')}"),
        ("tracking RMSE vs truth", f"{_fmt(s.get('tracking_rmse_m'), '.2f')} m"),
        (f"forecast error eps_mean vs {ref}", f"{_fmt(s.get('forecast_eps_m2'), '.0f')} m^2 over {s.get('forecast_ticks')} ticks"),
        (f"P_det vs {ref} (0.1 s / 1 s grid)", f"{_fmt(s.get('pdet'), '.4f')} / {_fmt(s.get('pdet_1s'), '.4f')} over {s.get('pdet_ticks')} plans"),
        ("mean used power fraction", _fmt(s.get("power_fraction"), ".3f")),
        ("tick latency p50 / p99", f"{_fmt(s.get('latency_p50_ms'), '.2f')} / {_fmt(s.get('latency_p99_ms'), '.2f')} ms"
         + (f" ({s['source_stats']['late_ticks']} late ticks)" if (s.get("source_stats") or {}).get("late_ticks")
            else "")),
        ("predictor per tick", ", ".join(
            f"{k}: {v}" + (f" (fallback: no {s['predictor']} for that L)" if s.get("predictor") and
                            k != s["predictor"] and not k.startswith(s["predictor"] + ":") else "")
            for k, v in pt.items()) or "none"),
    ]
    if s.get("stopped"):
        rows.insert(0, ("STOPPED EARLY", s["stopped"]))
    if s.get("interrupted"):
        rows.insert(0, ("interrupted", "yes (Ctrl-C / SIGTERM): the log was finished"))
    w = max(len(r[0]) for r in rows)
    lines = [title, "-" * (w + 40)] + [f"{k:<{w}}  {v}" for k, v in rows]
    return "\n".join(lines)
