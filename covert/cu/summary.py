"""The run summary, computed from log records alone.

`SummaryAccumulator.add(topic, t_ns, payload)` takes the records a run writes (the live sinks
feed it the very records they log; `covert evaluate` feeds it the log), so the live summary and
the offline evaluation agree by construction. Figures:

- datagrams in (/mavlink/in), and what the decoder made of them (last /cu/stats), in counts that
  add up: frames = positions + heartbeats + GPS_RAW_INT + HOME_POSITION + other message types +
  frames from a second sender of a sysid; positions = reports used + no fix + implausible + not
  placed (before the origin was known);
- UAVs tracked (at the end, the most at once, every sysid ever tracked);
- the reference (`reference`): where the UAVs really were. The simulated `/truth` when the stream
  has it ("truth"), else the vehicles' own reports ("reports": the raw fixes `/uav/<sysid>/fix`, or
  positions re-decoded from `/mavlink/in` with `reports_from="mavlink"`), never the CU's own
  tracks unless a log holds neither ("tracks", flagged: it understates every error);
- tracking RMSE (m) of /tracks against the reference at the tick time, after `warmup_s`;
- forecast error ε_mean (m², `eps_mean_m2`): the paper's, as in predict.metrics: per forecast the
  mean over its UAVs of the squared 3D error, averaged over the whole seconds Δt = 1..10 s of the
  horizon, then over forecasts; `eps_by_step_m2` keeps every 0.1 s step for the plot;
- P_det: the fraction of plans detected (any node, any step; on the paper's 1 s grid and on the
  0.1 s plan grid) against the truly safe power at the reference positions
  (covert.power.safe_power_w), and the mean used power fraction (covert.detection.power_fraction);
- tick latency p50/p99 (ms, /cu/stats total) and the predictor that served each tick;
- the ticks per fail-safe mode (`failsafe_ticks`: startup, blind, reach, normal; covert.failsafe,
  from /cu/stats `failsafe`; None when the run had no fail-safe).

A forecast or plan is scored once the reference has passed the end of its horizon, so the last H
seconds of a run are not scored (`*_ticks` say how many were; `unscored`: those the reference
never covered). Memory is bounded (covert.cu.scoring): what waits to be scored advances on time
as well as on the reference, and the plot's paths are thinned past `MAX_PATH_POINTS` per UAV.
(~415 lines, a little over the ~400 guide: the figures and the table that prints them.)
"""
from __future__ import annotations

from array import array
from collections import Counter, deque

import numpy as np

from covert.cu.scoring import STALE_S, FixRef, FrameRef, Scorer, parse_origin
from covert.failsafe import MODES as FAILSAFE_MODES
from link.codec import Decoder
from link.geodesy import Origin

MAX_PATH_POINTS = 5000  # per UAV in the plot's paths; past it every other point is dropped
KEPT_FORECASTS = 60  # forecasts kept for the plot (one every 10 s, the latest)
REFERENCE_NOTE = {
    "truth": "simulated truth",
    "reports": "the vehicles' own reports (raw fixes)",
    "tracks": "the CU's own tracks (no truth, no reports in the stream: understates every error)",
}
QUALITY_KEYS = ("no_fix_zero", "no_fix_gps", "bad_latlon", "bad_alt", "non_finite")


def is_fix_topic(topic: str) -> bool:
    return topic.startswith("/uav/") and topic.endswith("/fix")


class _Paths(dict):
    """sysid -> list of [x, y] (what covert.cu.plots draws), thinned to at most MAX_PATH_POINTS."""

    def __init__(self) -> None:
        super().__init__()
        self._stride: dict[int, int] = {}
        self._seen: dict[int, int] = {}

    def append(self, u: int, xy) -> None:
        k = self._seen.get(u, 0)
        self._seen[u] = k + 1
        stride = self._stride.setdefault(u, 1)
        if k % stride:
            return
        path = self.setdefault(u, [])
        path.append(xy)
        if len(path) > MAX_PATH_POINTS:
            del path[1::2]
            self._stride[u] = 2 * stride


class SummaryAccumulator:
    """Builds the run summary from records. cfg: the run's effective configuration (CUConfig.to_dict
    or the log's metadata): horizon_steps, rate_hz, p_max_w, p_det_w, eta, origin are read from it.
    reports_from: "fix" (the /uav/<sysid>/fix records, what a CU log holds) or "mavlink" (re-decode
    the raw /mavlink/in datagrams: a log without fixes)."""

    def __init__(self, cfg: dict | None = None, warmup_s: float = 5.0, keep_paths: bool = True,
                 reports_from: str = "fix"):
        if reports_from not in ("fix", "mavlink"):
            raise ValueError(f"reports_from {reports_from!r}: expected 'fix' or 'mavlink'")
        self.cfg = dict(cfg or {})
        self.warmup_ns = int(warmup_s * 1e9)
        self.stale_ns = int(STALE_S * 1e9)
        origin = parse_origin(self.cfg.get("origin")) or Origin()
        self.reports_from = reports_from
        self._decoder = Decoder(origin) if reports_from == "mavlink" else None
        self.vs_truth = Scorer(FrameRef(), self.cfg)
        self.vs_reports = Scorer(FixRef(origin), self.cfg)
        self.vs_tracks = Scorer(FrameRef(), self.cfg)
        self.truth_ref = FrameRef()  # for the tracking error
        self.fix_ref = FixRef(origin)
        self.reports_seen = 0  # positions the CU decoded (its /uav/<sysid>/fix records, or re-decoded)
        self.counts: Counter = Counter()
        self.nodes: dict[int, list] = {}
        self.t_first: int | None = None
        self.t_last: int | None = None
        self.t_first_track: int | None = None
        self.tick_first: int | None = None
        self.tick_last: int | None = None
        self.latency = array("d")
        self.gaps = array("d")  # wall time between tick starts (ms): what input and recording cost the tick rate
        self.last_counters: dict = {}
        self.predictor_ticks: Counter = Counter()
        self.failsafe_ticks: Counter = Counter()  # ticks per fail-safe mode (/cu/stats failsafe.mode)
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
        self.truth_path = _Paths()
        self.track_path = _Paths()
        self.forecasts_kept: deque = deque(maxlen=KEPT_FORECASTS)
        self.last_power: dict | None = None
        self.power_sum_w: dict[int, float] = {}  # per node, the sum over plans of the first step's limit
        self.power_n = 0
        self._last_kept_fc_ns: int | None = None

    @property
    def reference(self) -> str:
        """What forecasts, plans and tracks are scored against: "truth", "reports" or "tracks"."""
        if self.counts["/truth"]:
            return "truth"
        return "reports" if self.fix_ref.added else "tracks"

    def _scorer(self) -> Scorer:
        return {"truth": self.vs_truth, "reports": self.vs_reports, "tracks": self.vs_tracks}[self.reference]

    def add(self, topic: str, t_ns: int, payload) -> None:
        self.counts[topic] += 1
        if self.t_first is None or t_ns < self.t_first:
            self.t_first = t_ns
        self.t_last = t_ns if self.t_last is None else max(self.t_last, t_ns)
        if topic == "/truth":
            self._truth(t_ns, payload)
        elif topic == "/tracks":
            self._tracks(t_ns, payload)
        elif is_fix_topic(topic):
            if self.reports_from == "fix":
                md = {m.get("key"): m.get("value") for m in payload.get("metadata", ())}
                sysid = md.get("sysid", topic.split("/")[2])
                self._fix(int(sysid), t_ns, payload["latitude"], payload["longitude"], payload["altitude"])
        elif topic == "/mavlink/in":
            if self._decoder is not None:
                for r in self._decoder.feed(payload, t_ns):
                    self._fix(r.sysid, r.t_ns, r.lat_deg, r.lon_deg, r.alt_m)
        elif topic == "/forecast":
            self._scorer().push("forecast", t_ns, payload, None)
            mature = self.t_first_track is not None and t_ns - self.t_first_track >= self.warmup_ns
            if self.keep_paths and mature and len(payload["uav"]) and (self._last_kept_fc_ns is None or
                                                                  t_ns - self._last_kept_fc_ns >= 10e9):
                self.forecasts_kept.append(payload)
                self._last_kept_fc_ns = t_ns
        elif topic == "/power":
            self._scorer().push("power", t_ns, payload, self.nodes)
            self.last_power = payload
            pw = np.asarray(payload["power_w"], float)
            now_w = pw[:, 0] if pw.ndim == 2 and pw.shape[1] else np.zeros(0)
            for i, w in zip(payload["node"], now_w):
                self.power_sum_w[int(i)] = self.power_sum_w.get(int(i), 0.0) + float(w)
            self.power_n += 1
        elif topic == "/nodes":
            self.nodes = {int(i): p for i, p in zip(payload["node"], payload["p_enu_m"])}
        elif topic == "/origin":
            o = parse_origin(payload)
            if o is not None:
                self.vs_reports.ref.set_origin(o)
                self.fix_ref.set_origin(o)
        elif topic == "/cu/stats":
            self._stats(t_ns, payload)
        elif topic == "/cu/summary" and payload.get("sim_sent") is not None:
            self.sim_sent = int(payload["sim_sent"])

    def _stats(self, t_ns, payload) -> None:
        self.tick_first = t_ns if self.tick_first is None else self.tick_first
        self.tick_last = t_ns
        self.latency.append(float(payload["latency_ms"]["total_ms"]))
        if payload["latency_ms"].get("gap_ms") is not None:
            self.gaps.append(float(payload["latency_ms"]["gap_ms"]))
        self.last_counters = payload["counters"]
        if payload.get("positions_tick", 0) > 0:  # the end = the last tick the stream was alive
            self.uavs_last = self._uavs_now
        if payload.get("predictor"):
            self.predictor_ticks[payload["predictor"]] += 1
        fs = payload.get("failsafe")
        if isinstance(fs, dict) and fs.get("mode"):
            self.failsafe_ticks[str(fs["mode"])] += 1
        for sc in self._live_scorers():  # time moves on, reference or not
            sc.advance(t_ns)
        self._score_tracks(t_ns)

    def _live_scorers(self) -> tuple[Scorer, ...]:
        """The scorers whose figures can still be reported. The reference only ever moves up from
        "tracks" to "reports" to "truth" (the counts behind it only grow), so a scorer below the
        current reference is never read again and is no longer fed."""
        ref = self.reference
        if ref == "truth":
            return (self.vs_truth,)
        return (self.vs_truth, self.vs_reports) if ref == "reports" else (self.vs_truth, self.vs_reports, self.vs_tracks)

    def _truth(self, t_ns, d) -> None:
        p = np.asarray(d["p_enu_m"], float).reshape(-1, 3)
        self.vs_truth.ref.add(t_ns, d["uav"], p)
        self.truth_ref.add(t_ns, d["uav"], p)
        self.vs_truth.advance()
        if self.keep_paths:
            for u, x in zip(d["uav"], p):
                self.truth_path.append(int(u), x[:2].tolist())
        self._score_tracks()

    def _fix(self, sysid: int, t_ns: int, lat, lon, alt) -> None:
        self.reports_seen += 1
        if self.counts["/truth"]:  # scored against the truth from now on: the reports are not needed
            return
        lat, lon, alt = float(lat), float(lon), float(alt)
        a, b = self.vs_reports.ref, self.fix_ref  # always about the same origin (/origin sets both)
        enu = a.frame.to_enu(lat, lon, alt) if a.origin == b.origin else None
        a.add_fix(sysid, t_ns, lat, lon, alt, enu)  # scored on the next /tracks or /cu/stats
        b.add_fix(sysid, t_ns, lat, lon, alt, enu)

    def _tracks(self, t_ns, d) -> None:
        tr = d["tracks"]
        uavs = [int(t["uav"]) for t in tr]
        self.uavs_ever.update(uavs)
        self.uavs_max = max(self.uavs_max, len(uavs))
        self._uavs_now = len(uavs)
        if tr and self.t_first_track is None:
            self.t_first_track = t_ns
        p = np.array([t["p_enu_m"] for t in tr], float).reshape(-1, 3)
        ref = self.reference
        if ref == "tracks":  # neither truth nor reports (yet): the tracks are the reference
            self.vs_tracks.ref.add(t_ns, uavs, p)
            self.vs_tracks.advance()
        if ref == "reports":
            self.vs_reports.advance()
        if self.keep_paths:
            for u, x in zip(uavs, p):
                self.track_path.append(u, x[:2].tolist())
        if tr and self.t_first_track is not None and t_ns - self.t_first_track >= self.warmup_ns \
                and self.reference != "tracks":
            self.track_pending.append((t_ns, uavs, p))
        self._score_tracks()

    def _score_tracks(self, now_ns: int | None = None) -> None:
        """Tracks against the reference at their tick time, once it covers them; tracks the
        reference never covers are dropped STALE_S later."""
        ref = self.truth_ref if self.counts["/truth"] else self.fix_ref
        lt = ref.ready_ns()
        while self.track_pending and lt is not None and self.track_pending[0][0] <= lt:
            t_ns, uavs, p = self.track_pending.popleft()
            true = ref.at_many(uavs, np.array([t_ns]))[:, 0]  # (L, 3)
            ok = ~np.isnan(true).any(axis=1)  # anonymous tracks and UAVs without a reference are not scored
            self.trk_se += float(np.sum((p[ok] - true[ok]) ** 2))
            self.trk_n += int(ok.sum())
        if now_ns is not None:
            while self.track_pending and self.track_pending[0][0] < now_ns - self.stale_ns:
                self.track_pending.popleft()
        for r in (self.truth_ref, self.fix_ref):
            if self.track_pending and r is ref:
                r.trim(self.track_pending[0][0] - int(1e9))
            elif r.latest_ns is not None:
                r.trim(r.latest_ns - int(1e9) - int(r.max_gap_s * 1e9))

    def pending_sizes(self) -> dict:
        """How much scoring state is held (queue lengths, reference samples): bounded over any run."""
        return {"forecasts_and_plans": sum(len(s.pending) for s in (self.vs_truth, self.vs_reports, self.vs_tracks)),
                "tracks": len(self.track_pending),
                "reference_samples": sum(len(s.ref) for s in (self.vs_truth, self.vs_reports, self.vs_tracks))
                + len(self.truth_ref) + len(self.fix_ref),
                "path_points": sum(map(len, self.truth_path.values())) + sum(map(len, self.track_path.values())),
                "forecasts_kept": len(self.forecasts_kept)}

    def _frame_counts(self) -> dict:
        """The decoder's counters (last /cu/stats) in rows that add up (module docstring)."""
        c = self.last_counters

        def g(k):
            return c.get(f"decoder_{k}")
        frames, positions = g("frames"), g("positions")
        out = {"frames_decoded": frames, "positions": positions, "rejected": g("rejected"),
               "rejected_bytes": g("rejected_bytes"), "unknown_messages": g("unknown"),
               "heartbeats": g("heartbeats"), "gps_raw": g("gps_raw") or 0, "home_positions": g("home_positions") or 0,
               "wrong_sender_frames": g("sysid_collisions"), "unauthentic_frames": g("unauthentic"), "other_messages": None,
               "reports_used": self.reports_seen if self.reference != "tracks" else None,
               "positions_no_fix": (g("no_fix_zero") or 0) + (g("no_fix_gps") or 0),
               "positions_implausible": sum(g(k) or 0 for k in QUALITY_KEYS[2:]), "positions_not_placed": None}
        if frames is not None and positions is not None:
            known = positions + (out["heartbeats"] or 0) + out["gps_raw"] + out["home_positions"] \
                + (out["wrong_sender_frames"] or 0) + (out["unauthentic_frames"] or 0)
            out["other_messages"] = frames - known  # GPS_GLOBAL_ORIGIN and every type the CU does not use
            if out["reports_used"] is not None and self.reports_from == "fix":
                out["positions_not_placed"] = positions - out["reports_used"] - out["positions_no_fix"] \
                    - out["positions_implausible"]
        return out

    def result(self) -> dict:
        """The summary as a JSON-ready dict (None where a figure cannot be computed)."""
        ref = self.reference
        sc = self._scorer().result()
        lat = np.asarray(self.latency, float)
        c = self.last_counters
        return {
            "duration_s": None if self.tick_first is None or self.tick_last is None
            else round((self.tick_last - self.tick_first) / 1e9, 3),
            "ticks": self.counts["/cu/stats"],
            "frames_in": self.counts["/mavlink/in"],
            **self._frame_counts(),
            "sysid_collisions": c.get("decoder_sysid_collisions"),
            "restarts": c.get("decoder_restarts"),
            "out_of_order": c.get("decoder_out_of_order"),
            "vehicle_signing": None if c.get("decoder_vehicle_verified") is None else {  # --vehicle-key
                r: c.get(f"decoder_vehicle_{r}", 0) for r in VEHICLE_VERDICTS},
            "publish_errors": c.get("publish_errors"),
            "sink_errors": c.get("sink_errors"),
            "frames_out": self.counts["/mavlink/out"],
            "publishing": None if "publish" not in self.cfg else bool(self.cfg.get("publish")),
            "sim_sent": self.sim_sent,
            "uavs_tracked": self.uavs_last,
            "uavs_tracked_max": self.uavs_max,
            "uav_ids": sorted(self.uavs_ever),
            "tracking_rmse_m": float(np.sqrt(self.trk_se / self.trk_n)) if self.trk_n else None,
            "reference": ref,
            "reference_note": REFERENCE_NOTE[ref],
            **sc,
            "latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
            "latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else None,
            "tick_gap_p99_ms": float(np.percentile(self.gaps, 99)) if self.gaps else None,
            "tick_gap_max_ms": float(np.max(self.gaps)) if self.gaps else None,
            "predictor": self.cfg.get("predictor"),
            "predictor_ticks": dict(sorted(self.predictor_ticks.items())),
            "failsafe_ticks": None if not self.failsafe_ticks else
            {m: self.failsafe_ticks[m] for m in (*FAILSAFE_MODES, *sorted(set(self.failsafe_ticks) - set(FAILSAFE_MODES)))},
            "ticks_with": {t: self.counts[t] for t in ("/tracks", "/forecast", "/power", "/cu/stats")},
        }


def _fmt(v, spec="", unit="") -> str:
    if v is None:
        return "n/a"
    return (format(v, spec) if spec else str(v)) + unit


def _eps_span(s: dict) -> str:
    """Which Δt ε_mean averages: the whole seconds of the horizon (predict.metrics.eps_mean_m2)."""
    w = s.get("eps_whole_s")
    if not w:
        return "dt = 1..10 s" if w is None else "every step: horizon under 1 s"
    return f"dt = {w[0]:g}..{w[-1]:g} s" if len(w) > 1 else f"dt = {w[0]:g} s"


def _failsafe_row(ft: dict | None) -> str:
    """Ticks per fail-safe mode, in the order startup / blind / reach / normal (covert.failsafe)."""
    if not ft:
        return "n/a (no fail-safe: --no-failsafe, or no ground nodes)"
    order = ("startup", "blind", "reach", "normal")
    rest = [k for k in ft if k not in order]
    return " / ".join(f"{k} {ft.get(k, 0)}" for k in (*order, *rest)) + f" (of {sum(ft.values())} ticks)"


VEHICLE_VERDICTS = ("verified", "unsigned", "bad_signature", "replayed", "stale", "from_future", "malformed")


def _frame_rows(s: dict) -> list[tuple[str, str]]:
    rows = [("frames in / decoded / rejected", f"{s.get('frames_in')} datagrams / {_fmt(s.get('frames_decoded'))} "
             f"MAVLink frames / {_fmt(s.get('rejected'))} junk regions ({_fmt(s.get('rejected_bytes'))} bytes), "
             f"{_fmt(s.get('unknown_messages'))} unknown message ids")]
    if s.get("other_messages") is not None:
        rows.append(("  frames by type", f"{s['frames_decoded']} = {s['positions']} positions + "
                     f"{_fmt(s.get('heartbeats'))} heartbeats + {s.get('gps_raw')} GPS_RAW_INT + "
                     f"{s.get('home_positions')} HOME_POSITION + {s['other_messages']} other types + "
                     f"{_fmt(s.get('wrong_sender_frames'))} from a second sender"
                     + (f" + {s['unauthentic_frames']} not signed by the vehicle key" if s.get("vehicle_signing") else "")))
    vs = s.get("vehicle_signing")
    if vs:
        rows.append(("signed telemetry (--vehicle-key)", f"{vs['verified']} frames verified; rejected: "
                     + ", ".join(f"{vs[r]} {r.replace('_', ' ')}" for r in VEHICLE_VERDICTS[1:])))
    if s.get("positions_not_placed") is not None:
        rows.append(("  positions by use", f"{s['positions']} = {s['reports_used']} used + {s['positions_no_fix']} "
                     f"no fix + {s['positions_implausible']} implausible + {s['positions_not_placed']} before the origin"))
    return rows


def format_table(s: dict, title: str = "covert central unit: run summary") -> str:
    """A plain-text table of the summary dict from `SummaryAccumulator.result()`."""
    ref = s.get("reference", "truth")
    note = s.get("reference_note") or REFERENCE_NOTE.get(ref, ref)
    pt = s.get("predictor_ticks") or {}
    rows = [
        ("duration (source clock)", f"{_fmt(s.get('duration_s'), '.1f')} s, {s.get('ticks')} ticks"),
        *_frame_rows(s),
        ("sysid collisions / restarts / out-of-order", f"{_fmt(s.get('sysid_collisions'))} / "
         f"{_fmt(s.get('restarts'))} / {_fmt(s.get('out_of_order'))}" + (
             "   <- SYSID COLLISION: a second sender used a UAV's sysid (spoofed or misconfigured UAV)"
             if s.get("sysid_collisions") else "")),
        ("frames sent by the swarm", _fmt(s.get("sim_sent"))),
        ("frames out (power plans)", _fmt(s.get("frames_out")) + (
            " (this run does not publish: no --publish given)" if s.get("publishing") is False else "")),
        ("publish errors / sink errors", f"{_fmt(s.get('publish_errors'))} / {_fmt(s.get('sink_errors'))}"
         + (f"   <- dropped: {'; '.join(s['sinks_dropped'])}" if s.get("sinks_dropped") else "")),
        ("UAVs tracked (end / max / ids)", f"{s.get('uavs_tracked')} / {s.get('uavs_tracked_max')} / {s.get('uav_ids')}"),
        ("scored against", note),
        (f"tracking RMSE vs {ref}", _fmt(s.get("tracking_rmse_m"), ".2f", " m")),
        (f"forecast error eps_mean ({_eps_span(s)}) vs {ref}",
         f"{_fmt(s.get('eps_mean_m2'), '.0f', ' m^2')} over {s.get('forecast_ticks')} ticks"),
        (f"P_det vs {ref} (0.1 s / 1 s grid)", f"{_fmt(s.get('pdet'), '.4f')} / {_fmt(s.get('pdet_1s'), '.4f')} over "
         f"{s.get('pdet_ticks')} plans" + (f" ({s['unscored']} forecasts/plans never covered)" if s.get("unscored")
                                          else "")),
        ("mean used power fraction", _fmt(s.get("power_fraction"), ".3f")),
        ("tick latency p50 / p99", f"{_fmt(s.get('latency_p50_ms'), '.2f')} / {_fmt(s.get('latency_p99_ms'), '.2f')} ms"
         + (f" ({s['source_stats']['late_ticks']} late ticks)" if (s.get("source_stats") or {}).get("late_ticks")
            else "")),
        ("tick gap p99 / max (wall)", f"{_fmt(s.get('tick_gap_p99_ms'), '.1f')} / {_fmt(s.get('tick_gap_max_ms'), '.1f')} ms"),
        ("predictor per tick", ", ".join(
            f"{k}: {v}" + (f" (fallback: no {s['predictor']} for that L)" if s.get("predictor") and
                            k != s["predictor"] and not k.startswith(s["predictor"] + ":") else "")
            for k, v in pt.items()) or "none"),
        ("fail-safe ticks", _failsafe_row(s.get("failsafe_ticks"))),
    ]
    if s.get("stopped"):
        rows.insert(0, ("STOPPED EARLY", s["stopped"]))
    if s.get("interrupted"):
        rows.insert(0, ("interrupted", "yes (Ctrl-C / SIGTERM): the log was finished"))
    w = max(len(r[0]) for r in rows)
    lines = [title, "-" * (w + 40)] + [f"{k:<{w}}  {v}" for k, v in rows]
    return "\n".join(lines)
