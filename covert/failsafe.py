"""Unknown is not empty: a fail-safe wrapper around any allocator (fixed λ, adaptive, online).

`FailSafeAllocator(inner).allocate_tick(t_ns, tracks, forecast, nodes) -> PowerPlan` is called
every tick, also when there is no forecast. It remembers every UAV it has seen tracked: the last
position heard (the track's estimate while the track is fresh and not coasting: between a slow
stream's reports the ball would grow from the last report, not from an extrapolation), its time, its position spread
and the highest speed seen for it. A UAV whose track is no longer fresh (coasting, silent longer
than `stale_after_s`, or deleted by the tracker) is still there, somewhere in a ball that grows at
its top speed v = max(vmax_m_s, speed_margin · highest speed seen) from where it was last heard:

    d_n,k = max(0, |w_n − p_last| − r0 − v · (t + k·dt − t_last)),   r0 = pos_sigmas · σ_pos
    P_n,k = min(P_max, P̃_det · max(d_n,k, min_alt_m − z_n)^η)

(`min_alt_m`: the lowest altitude a UAV can fly at; None, the default: anywhere, down to the
node). The plan is the elementwise minimum of the inner allocator's plan and these limits, so
the nodes near where an unheard UAV may be go quiet while the far ones keep transmitting. A UAV is
dropped only after `forget_s` without a fresh track, and never silently: `tick_stats["forgotten"]`
names it on that tick and `stats["forgotten"]` counts it.

Fresh is judged per UAV, at its own report rate (`gap_factor`): real telemetry is often slower
than the tick (a 2015 APM:Copter ground-station log reports position at about 2.7 Hz, with jitter),
and a stream that is merely slow must not look lost between its reports. Each UAV's interval
between track updates (`last_update_ns`) is measured; with at least `rate_min_intervals` of its
last `rate_window` intervals, its typical long gap g = the `gap_quantile` quantile (the lower
order statistic, so the 2 longest of 20 are ignored: one stall does not stretch the limit) gives
its rate limit R = min(max_stale_s, gap_factor · g). Its track is then stale once older than
L = max(stale_after_s, R), and a track the tracker calls coasting (silent for its own fixed
coast_after_s) stays fresh only while no older than R. Without that history (a new UAV) the
rule is the fixed one: coasting or older than stale_after_s is stale. So a 10 Hz stream's tracks
are judged as before (R = 0.15 s at gap_factor 1.5; only blind is now counted from the last report,
not from the last fresh tick: about 0.2 s sooner), a 2.7 Hz one is fresh between its reports, and a
stall is caught about one long gap and a half after the last report (at most max_stale_s). The
limit is per UAV: one slow sender never makes another UAV fresh. A sender slow on purpose (a
spoofer) only delays its own stall detection, to at most max_stale_s (2 s), and each interval
counts, so a slow sender can stretch its limit no further than its real gaps.

The safe minimum is the power that is safe against a UAV anywhere the physics allows: P̃_det ·
(min_alt_m − z_n)^η, i.e. 0 W with the default min_alt_m = None, which is also the ground node's
own fallback (covert.cu.node.NodeConfig.safe_min_w = 0 W, "do not transmit"). Every node gets it

- at start-up, before the picture is established (no UAV tracked yet, or fewer UAVs known than
  `expect_uavs` when given): mode "startup";
- while the CU is blind: no UAV has had a fresh report for longer than its blind limit (the
  source is lost: link loss, jamming, a stalled router), or there are no tracks at all: mode
  "blind". A UAV's blind limit is `blind_after_s` past its last report, stretched by as much as
  its stale limit L is (B = max(blind_after_s, L + blind_after_s − stale_after_s)).

A UAV that is freshly tracked but whose forecast is not to be trusted gets its ball too, grown
from its current track: missing from the forecast (no forecast this tick, or the predictor left it
out), or a track still in its start-up phase ('tentative': its velocity is not known yet; e.g.
the first second after a stall) unless trust_tentative=True. A UAV heard but not tracked (a new
sysid before its track is confirmed, a report the tracker did not take) is a ball too, from its
last reported position, for `heard_keep_s` after that report: the tick's identified position
reports reach `observe` (`observes_reports`), and such balls never move the memory of a tracked
UAV. Modes: "normal" (the inner
plan as is), "reach" (limited by some UAVs' balls), "startup", "blind". Each tick's `tick_stats`
says which mode served it and why (mode, reason, blind, known, unheard: the UAVs not freshly
heard, reach: the UAVs allocated by their balls, limited: node-steps the balls lowered,
forgotten, and per UAV sysid as a string: stale_limit_s, the age limit its track was judged by
this tick (0 for a coasting track without a rate history: stale at any age), and interval_s, its
measured long gap g, null before it has one); `stats` counts ticks per mode and the UAVs forgotten.
An inner allocator that judges freshness itself (`observes_staleness`: covert.online) is given
the same per-UAV limits (`observe(..., stale_s=)`, the UAVs with a rate history). The loop puts them in `/cu/stats`; the plan's
`allocator` stays the inner allocator's name.
"""
from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from covert.power import ETA, P_DET_W, P_MAX_W, check_power_params, power_from_distance_w
from covert.types import Nodes, PowerPlan

MODES = ("normal", "reach", "startup", "blind")
VMAX_M_S = 30.0
FORGET_S = 300.0


@dataclass
class _Seen:
    """What is remembered of one UAV: last fresh position (ENU m), its time (ns), its 1-σ position
    spread (m) and the highest speed seen (m/s)."""

    p_enu_m: np.ndarray
    t_ns: int
    sigma_m: float
    v_seen_m_s: float


@dataclass
class _Rate:
    """One UAV's report timing: its track's last update (ns), the intervals between its last
    updates (s), and the tracker's status at that update (None: seen only coasting since); gap_s:
    their long gap (`FailSafeAllocator.interval_s`), kept as the intervals change."""

    last_ns: int
    intervals: deque
    status: str | None = None
    gap_s: float | None = None


def _last_update_ns(track) -> int:
    return int(getattr(track, "last_update_ns", 0) or 0)


def safe_minimum_w(nodes: Nodes, min_alt_m: float | None = None, p_max_w: float = P_MAX_W,
                   p_det_w: float = P_DET_W, eta: float = ETA) -> np.ndarray:
    """(N,) watts safe against a UAV anywhere at or above `min_alt_m` (None: anywhere, so 0 W)."""
    if min_alt_m is None:
        return np.zeros(len(nodes))
    d = np.maximum(float(min_alt_m) - nodes.p_enu_m[:, 2], 0.0)
    return power_from_distance_w(d, p_max_w, p_det_w, eta)


def tick_allocator(allocator, t_ns: int, tracks, forecast, nodes: Nodes, reports=None) -> PowerPlan | None:
    """One tick of any allocator, as the CU runs it: `observe` first where it has it (with the tick's
    position reports where it learns from them, `observes_reports`: covert.online), then
    `allocate_tick` where it has it (FailSafeAllocator: every tick, forecast or not), else
    `allocate` (None without a forecast)."""
    observe = getattr(allocator, "observe", None)
    if observe is not None:
        if reports is not None and getattr(allocator, "observes_reports", False):
            observe(t_ns, tracks, reports)
        else:
            observe(t_ns, tracks)
    if hasattr(allocator, "allocate_tick"):
        return allocator.allocate_tick(t_ns, tracks, forecast, nodes)
    return allocator.allocate(forecast, nodes) if forecast is not None else None


class FailSafeAllocator:
    """Wraps `inner` (any allocator with `allocate(forecast, nodes)`); see the module docstring.

    vmax_m_s: the least top speed assumed for an unheard UAV (m/s); speed_margin: factor on the
    highest speed seen for it; forget_s: how long an unheard UAV is kept (s); expect_uavs: how many
    UAVs must be known before the picture counts as established (None: one); blind_after_s: no
    fresh report of any UAV for this long means the CU is blind (s); stale_after_s: a track not
    updated for this long is not fresh (s); pos_sigmas: how many position σ of the last track
    widen the ball; horizon_steps, dt_s: the plan's shape when there is no forecast. gap_factor
    (None: off, the fixed limits alone), gap_quantile, rate_window, rate_min_intervals,
    max_stale_s: the rate-aware limits of the module docstring. reach_floor:
    raise the inner adaptive allocator's reach-ball speed (`reach_floor_m_s`) each tick to that
    same max(vmax_m_s, speed_margin · fastest speed seen), so the inner margin's reach bound holds
    for a vehicle faster than its calibration assumed (never its swarm-only kinematic bound).
    """

    def __init__(self, inner, *, vmax_m_s: float = VMAX_M_S, speed_margin: float = 1.5,
                 forget_s: float = FORGET_S, expect_uavs: int | None = None, blind_after_s: float = 1.0,
                 stale_after_s: float = 0.5, pos_sigmas: float = 3.0, min_alt_m: float | None = None,
                 trust_tentative: bool = False, horizon_steps: int = 100, dt_s: float = 0.1,
                 report_sigma_m: float = 5.0, heard_keep_s: float = 5.0, reach_floor: bool = False,
                 gap_factor: float | None = 1.5, gap_quantile: float = 0.9, rate_window: int = 20,
                 rate_min_intervals: int = 5, max_stale_s: float = 2.0):
        checks = [
            (np.isfinite(vmax_m_s) and vmax_m_s > 0, f"vmax must be a speed > 0 m/s, got {vmax_m_s}"),
            (np.isfinite(speed_margin) and speed_margin >= 1, f"speed_margin must be >= 1, got {speed_margin}"),
            (forget_s > 0, f"forget_s must be > 0 s, got {forget_s}"),
            (expect_uavs is None or int(expect_uavs) >= 1, f"expect_uavs must be >= 1, got {expect_uavs}"),
            (blind_after_s > 0, f"blind_after_s must be > 0 s, got {blind_after_s}"),
            (stale_after_s > 0, f"stale_after_s must be > 0 s, got {stale_after_s}"),
            (pos_sigmas >= 0, f"pos_sigmas must be >= 0, got {pos_sigmas}"),
            (report_sigma_m >= 0 and heard_keep_s > 0,
             f"report_sigma_m >= 0 m and heard_keep_s > 0 s, got {report_sigma_m}, {heard_keep_s}"),
            (int(horizon_steps) >= 1 and dt_s > 0, f"horizon_steps >= 1 and dt_s > 0, got {horizon_steps}, {dt_s}"),
            (gap_factor is None or (np.isfinite(gap_factor) and gap_factor >= 1),
             f"gap_factor must be >= 1 (or None: off), got {gap_factor}"),
            (0 < gap_quantile <= 1, f"gap_quantile must be in (0, 1], got {gap_quantile}"),
            (2 <= int(rate_min_intervals) <= int(rate_window),
             f"need 2 <= rate_min_intervals <= rate_window, got {rate_min_intervals}, {rate_window}"),
            (np.isfinite(max_stale_s) and max_stale_s >= stale_after_s,
             f"max_stale_s must be >= stale_after_s ({stale_after_s} s), got {max_stale_s}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)
        self.inner = inner
        self.name = getattr(inner, "name", "allocator")
        self.p_max_w = float(getattr(inner, "p_max_w", P_MAX_W))
        self.p_det_w = float(getattr(inner, "p_det_w", P_DET_W))
        self.eta = float(getattr(inner, "eta", ETA))
        check_power_params(self.p_max_w, self.p_det_w, self.eta)
        self.vmax_m_s, self.speed_margin = float(vmax_m_s), float(speed_margin)
        self.reach_floor = bool(reach_floor)
        self.forget_s, self.blind_after_s, self.stale_after_s = float(forget_s), float(blind_after_s), float(stale_after_s)
        self.expect_uavs = None if expect_uavs is None else int(expect_uavs)
        self.pos_sigmas, self.min_alt_m = float(pos_sigmas), min_alt_m
        self.horizon_steps, self.dt_s = int(horizon_steps), float(dt_s)
        self.trust_tentative = bool(trust_tentative)
        self.report_sigma_m, self.heard_keep_s = float(report_sigma_m), float(heard_keep_s)
        self.gap_factor = None if gap_factor is None else float(gap_factor)
        self.gap_quantile, self.max_stale_s = float(gap_quantile), float(max_stale_s)
        self.rate_window, self.rate_min_intervals = int(rate_window), int(rate_min_intervals)
        self.rates: dict[int, _Rate] = {}  # per UAV: its report timing (see _observe_rates)
        self.heard_ns: dict[int, int] = {}  # per known UAV: its last report while fresh (the blind test)
        self._limits_tick: dict[int, float] = {}  # the age limit each UAV's track was judged by this tick
        self.seen: dict[int, _Seen] = {}
        self.heard: dict[int, _Seen] = {}  # reported without a fresh track (see _remember_heard)
        self._reports: list = []
        self.last_fresh_ns: int | None = None
        self.stats: Counter = Counter({m: 0 for m in MODES} | {"forgotten": 0, "heard_untracked": 0})
        self.tick_stats: dict = {}

    # --- what the CU saw ----------------------------------------------------------------------
    def _observe_rates(self, tracks) -> None:
        """Measure each UAV's interval between track updates (idempotent within a tick: only a
        later `last_update_ns` adds an interval). A track restarted on an older report starts over."""
        for tr in () if tracks is None else tracks.tracks:
            last = _last_update_ns(tr)
            if last <= 0:
                continue
            uav, status = int(tr.uav), getattr(tr, "status", "confirmed")
            seen_status = None if status == "coasting" else status
            r = self.rates.get(uav)
            if r is None or last < r.last_ns:
                self.rates[uav] = _Rate(last, deque(maxlen=self.rate_window), seen_status)
            elif last > r.last_ns:
                r.intervals.append((last - r.last_ns) * 1e-9)
                if len(r.intervals) >= self.rate_min_intervals:  # once per new interval, not per question
                    r.gap_s = float(np.quantile(np.fromiter(r.intervals, float), self.gap_quantile, method="lower"))
                r.last_ns, r.status = last, seen_status
            elif seen_status is not None:
                r.status = seen_status  # the status the tracker gave this update

    def interval_s(self, uav: int) -> float | None:
        """The UAV's typical long gap between updates (s): the `gap_quantile` quantile (lower order
        statistic) of its last `rate_window` intervals; None with fewer than `rate_min_intervals`."""
        r = self.rates.get(int(uav))
        return None if r is None else r.gap_s

    def rate_limit_s(self, uav: int) -> float | None:
        """R = min(max_stale_s, gap_factor · interval_s): how old the UAV's coasting track may be
        and still be fresh; None without a rate history (or gap_factor None)."""
        if self.gap_factor is None:
            return None
        g = self.interval_s(uav)
        return None if g is None else min(self.max_stale_s, self.gap_factor * g)

    def stale_limit_s(self, uav: int) -> float:
        """L = max(stale_after_s, R): a track older than this is stale (stale_after_s without R)."""
        r = self.rate_limit_s(uav)
        return self.stale_after_s if r is None else max(self.stale_after_s, r)

    def blind_limit_s(self, uav: int) -> float:
        """B = max(blind_after_s, L + blind_after_s - stale_after_s): no report of the UAV for
        longer than this and it no longer says the CU can hear."""
        return max(self.blind_after_s, self.stale_limit_s(uav) + max(0.0, self.blind_after_s - self.stale_after_s))

    def _track_limit_s(self, track) -> float:
        """The age limit the track is judged by now: L, or for a coasting track R (0 without: stale)."""
        if getattr(track, "status", "confirmed") == "coasting":
            r = self.rate_limit_s(int(track.uav))
            return 0.0 if r is None else r
        return self.stale_limit_s(int(track.uav))

    def _fresh(self, track, t_ns: int) -> bool:
        coasting = getattr(track, "status", "confirmed") == "coasting"
        last = _last_update_ns(track)
        if last <= 0:  # no update time: only the tracker's word
            return not coasting
        if coasting and self.rate_limit_s(int(track.uav)) is None:
            return False
        return (t_ns - last) * 1e-9 <= self._track_limit_s(track)

    def stale_limits(self, t_ns: int, tracks) -> dict[int, float]:
        """Per UAV with a rate history, the age limit its track is judged by this tick (what an inner
        allocator that judges freshness is given as `stale_s`); the others keep stale_after_s."""
        self._observe_rates(tracks)
        out = {}
        for tr in () if tracks is None else tracks.tracks:
            uav = int(tr.uav)
            if self.rate_limit_s(uav) is not None:
                out[uav] = self._track_limit_s(tr)
        return out

    def _remember(self, t_ns: int, tracks) -> tuple[set[int], set[int]]:
        """Update the memory from the fresh tracks; (fresh UAVs, those of them to trust)."""
        self._observe_rates(tracks)
        fresh: set[int] = set()
        trusted: set[int] = set()
        self._limits_tick = {}
        for tr in () if tracks is None else tracks.tracks:
            self._limits_tick[int(tr.uav)] = self._track_limit_s(tr)
            if not self._fresh(tr, t_ns):
                continue
            uav = int(tr.uav)
            status = getattr(tr, "status", "confirmed")
            p = np.asarray(tr.p_enu_m, float).reshape(3)
            v = float(np.linalg.norm(np.asarray(tr.v_enu_m_s, float)))
            cov = getattr(tr, "cov", None)
            cov = None if cov is None else np.asarray(cov, float)
            sigma = 0.0
            if cov is not None and cov.shape[-1] >= 3:  # sqrt of the trace of the position block
                sigma = math.sqrt(max(float(cov[0, 0]) + float(cov[1, 1]) + float(cov[2, 2]), 0.0))
            x, y, z = p.tolist()
            if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z) and math.isfinite(v)
                    and math.isfinite(sigma)):
                continue  # a diverged track is not a fresh position
            prev = self.seen.get(uav)
            v_seen = max(v, prev.v_seen_m_s if prev else 0.0)
            if status == "coasting" and prev is not None:
                # fresh at its own rate, but between reports: the ball (if it needs one) still grows
                # from where the UAV was last tracked on a report, not from the extrapolation
                prev.v_seen_m_s = v_seen
            else:
                self.seen[uav] = _Seen(p.copy(), int(t_ns), sigma, v_seen)
            last = _last_update_ns(tr)
            self.heard_ns[uav] = last if last > 0 else int(t_ns)
            fresh.add(uav)
            if status == "coasting":  # trusted only if the tracker confirmed it at its last report
                ok = self.rates[uav].status == "confirmed" if uav in self.rates else False
            else:
                ok = status != "tentative"
            if self.trust_tentative or ok:
                trusted.add(uav)
        for u in self.seen:  # known, not tracked this tick (deleted): judged by L were it back
            self._limits_tick.setdefault(u, self.stale_limit_s(u))
        if fresh:
            self.last_fresh_ns = int(t_ns)
        return fresh, trusted

    def _forget(self, t_ns: int) -> list[int]:
        gone = [u for u, s in self.seen.items() if (t_ns - s.t_ns) * 1e-9 > self.forget_s]
        for u in gone:
            del self.seen[u]
            self.heard_ns.pop(u, None)
        for u in [u for u, r in self.rates.items() if u not in self.seen and (t_ns - r.last_ns) * 1e-9 > self.forget_s]:
            del self.rates[u]
        self.stats["forgotten"] += len(gone)
        return sorted(gone)

    def _mode(self, t_ns: int, tracks) -> tuple[str, str]:
        if self.last_fresh_ns is None:
            return "startup", "no UAV tracked yet"
        if self.expect_uavs is not None and len(self.seen) < self.expect_uavs:
            return "startup", f"{len(self.seen)} of {self.expect_uavs} expected UAVs known"
        if tracks is None:
            return "blind", "no tracks this tick"
        if not self.seen:
            return "blind", f"no UAV known, no fresh report for {(t_ns - self.last_fresh_ns) * 1e-9:.1f} s"
        quiet = {u: (t_ns - self.heard_ns.get(u, s.t_ns)) * 1e-9 for u, s in self.seen.items()}
        if all(q > self.blind_limit_s(u) for u, q in quiet.items()):
            u = min(quiet, key=lambda k: quiet[k])
            return "blind", (f"no fresh report of any UAV for {quiet[u]:.2f} s "
                             f"(> {self.blind_limit_s(u):.2f} s, the blind limit of the latest heard, {u})")
        return "normal", ""

    # --- limits -------------------------------------------------------------------------------
    def reach_limits_w(self, nodes: Nodes, uavs, t0_ns: int, horizon_steps: int, dt_s: float,
                       heard=()) -> np.ndarray:
        """(N, H) watts safe against the reachable balls of the remembered UAVs `uavs` (and of the
        heard-but-not-tracked UAVs `heard`) at t0 + k·dt (k = 1..H); P_max where both are empty."""
        N, H = len(nodes), int(horizon_steps)
        s = [self.seen[u] for u in uavs] + [self.heard[u] for u in heard]
        if not s:
            return np.full((N, H), self.p_max_w)
        p = np.stack([x.p_enu_m for x in s])  # (G, 3)
        r0 = self.pos_sigmas * np.array([x.sigma_m for x in s])  # (G,)
        v = np.maximum(self.vmax_m_s, self.speed_margin * np.array([x.v_seen_m_s for x in s]))
        tau = (t0_ns - np.array([x.t_ns for x in s], dtype=np.int64))[:, None] * 1e-9 \
            + np.arange(1, H + 1)[None] * dt_s  # (G, H) seconds since last heard
        dist = np.linalg.norm(nodes.p_enu_m[:, None, :] - p[None], axis=-1)  # (N, G)
        d = np.maximum(dist[:, :, None] - r0[None, :, None] - (v[:, None] * np.maximum(tau, 0.0))[None], 0.0)
        d = d.min(axis=1)  # (N, H): the nearest point of the nearest ball
        if self.min_alt_m is not None:
            d = np.maximum(d, np.maximum(float(self.min_alt_m) - nodes.p_enu_m[:, 2], 0.0)[:, None])
        return power_from_distance_w(d, self.p_max_w, self.p_det_w, self.eta)

    def safe_minimum_w(self, nodes: Nodes) -> np.ndarray:
        return safe_minimum_w(nodes, self.min_alt_m, self.p_max_w, self.p_det_w, self.eta)

    # --- the verbs ----------------------------------------------------------------------------
    observes_reports = True  # the heard-but-not-yet-tracked UAVs come from the tick's reports

    def observe(self, t_ns: int, tracks, reports=None) -> None:
        """Keep the tick's identified position reports (for `allocate_tick`: a sysid heard but not
        yet tracked is a UAV there) and pass tracks (and reports) to an inner allocator that learns
        from them (covert.online), with the per-UAV staleness limits where it judges freshness
        (`observes_staleness`: `stale_s`, see `stale_limits`)."""
        self._reports = list(reports or ())
        if hasattr(self.inner, "observe"):
            kw = {"stale_s": self.stale_limits(int(t_ns), tracks)} if getattr(self.inner, "observes_staleness", False) else {}
            if getattr(self.inner, "observes_reports", False):
                self.inner.observe(t_ns, tracks, reports, **kw)
            else:
                self.inner.observe(t_ns, tracks, **kw)

    def _remember_heard(self, t_ns: int, tracked: set[int]) -> list[int]:
        """The identified UAVs reported without a fresh track (a new sysid before its track is
        confirmed, a report the tracker did not take): each is a ball from its last reported
        position (`report_sigma_m`), kept `heard_keep_s` after its last such report, so a vehicle
        heard is never a vehicle ignored. Kept apart from `seen`: a report the tracker rejected
        (a spoofed jump) never moves the memory of a tracked UAV, it only adds a ball. Returns the
        UAVs with such a ball this tick."""
        for r in self._reports:
            uav = int(getattr(r, "sysid", 0))
            if uav <= 0 or uav in tracked:
                continue
            p = np.asarray(r.p_enu_m, float).reshape(3)
            if not np.all(np.isfinite(p)):
                continue
            v = np.asarray(getattr(r, "v_enu_m_s", (0.0, 0.0, 0.0)), float).reshape(3)
            speed = float(np.linalg.norm(v)) if np.all(np.isfinite(v)) else 0.0
            prev = self.heard.get(uav)
            self.heard[uav] = _Seen(p.copy(), int(t_ns), self.report_sigma_m,
                                    max(speed, prev.v_seen_m_s if prev else 0.0))
        self._reports = []
        for u in [u for u, h in self.heard.items()
                  if u in tracked or (t_ns - h.t_ns) * 1e-9 > self.heard_keep_s]:
            del self.heard[u]
        self.stats["heard_untracked"] += len(self.heard)
        return sorted(self.heard)

    def allocate(self, forecast, nodes: Nodes) -> PowerPlan:
        """The one-verb Allocator form: without the tracks nothing is known to be heard, so the
        plan is the safe minimum (fail safe). Use `allocate_tick`."""
        return self.allocate_tick(int(forecast.t_ns), None, forecast, nodes)

    def allocate_tick(self, t_ns: int, tracks, forecast, nodes: Nodes) -> PowerPlan:
        """The plan for this tick: the inner plan limited by every UAV not freshly heard, or the
        safe minimum at start-up and while blind. forecast may be None."""
        t_ns = int(t_ns)
        fresh, trusted = self._remember(t_ns, tracks)
        heard = self._remember_heard(t_ns, fresh)
        forgotten = self._forget(t_ns)
        mode, reason = self._mode(t_ns, tracks)
        if forecast is not None:
            t0, H, dt = int(forecast.t_ns), int(forecast.horizon_steps), float(forecast.dt_s)
        else:
            t0, H, dt = t_ns, self.horizon_steps, self.dt_s
        lam, label, safe_w = None, self.name, None
        unheard = sorted(set(self.seen) - fresh)
        reach = sorted(set(self.seen) - (trusted & set(() if forecast is None else forecast.uav)))
        limited = 0
        if mode in ("startup", "blind"):
            power = np.repeat(self.safe_minimum_w(nodes)[:, None], H, axis=1)
        else:
            if forecast is not None:
                if self.reach_floor and hasattr(self.inner, "reach_floor_m_s"):
                    # the inner margin's reach ball at least as fast as any UAV could be (a plane faster than --vmax)
                    fastest = max((x.v_seen_m_s for x in self.seen.values()), default=0.0)
                    object.__setattr__(self.inner, "reach_floor_m_s", max(self.vmax_m_s, self.speed_margin * fastest))
                base = self.inner.allocate(forecast, nodes)
                power, lam, label, safe_w = base.power_w, base.lambda_, base.allocator, base.safe_w
            else:
                power = np.full((len(nodes), H), self.p_max_w)
            if reach or heard:
                lim = self.reach_limits_w(nodes, reach, t0, H, dt, heard)
                limited = int(np.count_nonzero(lim < power))
                power = np.minimum(power, lim)
                why = [f"not freshly heard: {unheard}"] if unheard else []
                if len(reach) > len(unheard):
                    why.append(f"forecast missing or untrusted: {sorted(set(reach) - set(unheard))}")
                if heard:
                    why.append(f"heard, not tracked: {heard}")
                mode, reason = "reach", "reachable sets for " + "; ".join(why)
        self.stats[mode] += 1
        self.tick_stats = {"mode": mode, "reason": reason, "blind": mode == "blind", "known": len(self.seen),
                           "unheard": unheard, "reach": reach, "heard": heard, "limited": limited,
                           "forgotten": forgotten,
                           "stale_limit_s": {str(u): round(v, 3) for u, v in sorted(self._limits_tick.items())},
                           "interval_s": {str(u): None if (g := self.interval_s(u)) is None else round(g, 3)
                                          for u in sorted(self._limits_tick)}}
        return PowerPlan(t0, lam, nodes.ids, power, dt, label, safe_w)

    def margin_record(self, t_ns: int) -> dict | None:
        """The inner allocator's online margin (covert.online), if it has one."""
        f = getattr(self.inner, "margin_record", None)
        return None if f is None else f(t_ns)
