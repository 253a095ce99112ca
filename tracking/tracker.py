"""The multi-UAV tracker: one track per sysid, pushed one step at a time.

`KalmanTracker.step(t_ns, reports) -> TrackSet` is the only entry point, shared by the live
loop and by replay (the clock is whatever t_ns the caller passes: wall clock live, log time
in replay). Per step:
  1. reports are checked (bad ones counted under `invalid`, never fatal) and sorted by their
     own t_ns (measurement time), so a radar latency or a reordered batch is applied in order;
  2. identified reports (sysid >= 1) update their UAV's track at the report time; a UAV with
     no track starts one; a report older than its track's last update is dropped and counted
     (`out_of_order`); a track silent longer than `delete_after_s` is restarted;
  3. anonymous reports (sysid 0: radar clutter or an unidentified target) are gated against
     every track; inside an identified track's gate they are discarded (`clutter_gated`),
     otherwise they feed anonymous tracks (ids -1, -2, ...), reported only once confirmed by
     `confirm_hits` of their first `confirm_window` steps;
  4. every track is predicted to t_ns for the output; tracks silent longer than
     `delete_after_s` are deleted.
With TrackerConfig.swarm_aware the identified tracks (sysid >= 1) are one swarm whose
estimates steer each other's predictions by the Couzin rule (tracking/steering.py);
anonymous tracks neither steer nor are steered.
Status: 'tentative' (start-up CV phase, or unconfirmed anonymous), 'confirmed', 'coasting'
(silent longer than `coast_after_s`).
"""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from tracking.bank import FilterpyBank, NumpyBank
from tracking.config import TrackerConfig
from tracking.types import Track, TrackSet

__all__ = ["KalmanTracker", "TrackerConfig"]

STAT_KEYS = ("reports", "updates", "started", "restarted", "deleted", "out_of_order", "reordered",
             "invalid", "anonymous", "clutter_gated", "anon_started", "anon_confirmed", "anon_dropped")


@dataclass
class _TrackRec:
    uav: int
    slot: int
    start_ns: int
    last_ns: int
    n_reports: int = 1
    confirmed: bool = True
    steps_seen: list = field(default_factory=list)   # anonymous: hit (1) / miss (0) per step


class KalmanTracker:
    """Multi-UAV tracker. backend: 'numpy' (vectorised over tracks) or 'filterpy' (one
    filterpy filter object per track; same numbers, slower). `.stats`: Counter of STAT_KEYS."""

    def __init__(self, cfg: TrackerConfig | None = None, backend: str = "numpy"):
        self.cfg = cfg or TrackerConfig()
        if backend == "numpy":
            self.bank = NumpyBank(self.cfg)
        elif backend == "filterpy":
            self.bank = FilterpyBank(self.cfg)
        else:
            raise ValueError(f"backend must be 'numpy' or 'filterpy', got {backend!r}")
        self.backend = backend
        self.tracks: dict[int, _TrackRec] = {}
        self.stats: Counter = Counter({k: 0 for k in STAT_KEYS})
        self._next_anon = -1
        self._t0_ns: int | None = None
        self.t_ns: int | None = None

    # ---- helpers -------------------------------------------------------------------------
    def _valid(self, r) -> np.ndarray | None:
        try:
            sysid, t = int(r.sysid), int(r.t_ns)
            z = np.asarray(r.p_enu_m, float).reshape(3)
        except (AttributeError, TypeError, ValueError):
            return None
        if sysid < 0 or t < 0 or not (math.isfinite(z[0]) and math.isfinite(z[1]) and math.isfinite(z[2])):
            return None
        return z

    def _start(self, uav: int, z, t_ns: int, confirmed: bool = True) -> _TrackRec:
        if self._t0_ns is None:
            self._t0_ns = t_ns                       # the banks' clock: s since the first track
        slot = self.bank.alloc(z, (t_ns - self._t0_ns) * 1e-9, swarm=uav > 0)
        rec = _TrackRec(uav, slot, t_ns, t_ns, confirmed=confirmed)
        self.tracks[uav] = rec
        return rec

    def _delete(self, uav: int) -> None:
        self.bank.free(self.tracks.pop(uav).slot)

    def _update(self, recs, zs, ts) -> None:
        dt = np.array([(t - r.last_ns) * 1e-9 for r, t in zip(recs, ts)])
        self.bank.update([r.slot for r in recs], np.array(zs), dt)
        for r, t in zip(recs, ts):
            r.last_ns, r.n_reports = t, r.n_reports + 1
        self.stats["updates"] += len(recs)

    # ---- identified reports --------------------------------------------------------------
    def _apply_identified(self, items) -> None:
        """items: list of (t_ns, sysid, z) sorted by t_ns; applied in rounds so each track
        takes its reports in time order while tracks are batched together."""
        per: dict[int, list] = {}
        for t, uav, z in items:
            per.setdefault(uav, []).append((t, z))
        rounds = max((len(v) for v in per.values()), default=0)
        for k in range(rounds):
            recs, zs, ts = [], [], []
            for uav, lst in per.items():
                if k >= len(lst):
                    continue
                t, z = lst[k]
                rec = self.tracks.get(uav)
                if rec is not None and t < rec.last_ns:
                    self.stats["out_of_order"] += 1
                    continue
                if rec is not None and (t - rec.last_ns) * 1e-9 > self.cfg.delete_after_s:
                    self._delete(uav)
                    self.stats["restarted"] += 1
                    rec = None
                if rec is None:
                    self._start(uav, z, t)
                    self.stats["started"] += 1
                    continue
                recs.append(rec)
                zs.append(z)
                ts.append(t)
            if recs:
                self._update(recs, zs, ts)

    # ---- anonymous reports ---------------------------------------------------------------
    def _apply_anonymous(self, items) -> set:
        """Gate each anonymous report against all tracks at its time; returns the anonymous
        track ids that got a report this step."""
        hit: set = set()
        R = self.cfg.sigma_m ** 2 * np.eye(3)
        for t, _, z in items:
            uavs = [u for u, r in self.tracks.items() if r.last_ns <= t and u not in hit]
            if uavs:
                recs = [self.tracks[u] for u in uavs]
                pv, C = self.bank.estimate([r.slot for r in recs], [(t - r.last_ns) * 1e-9 for r in recs])
                d = z - pv[:, :3]
                S = C[:, :3, :3] + R
                m2 = np.einsum("ni,ni->n", d, np.linalg.solve(S, d[:, :, None])[:, :, 0])
                inside = m2 <= self.cfg.gate_chi2
                # anonymous tracks also need the jump to be flyable (their gates grow while they coast)
                anon = np.array([r.uav < 0 for r in recs])
                if anon.any():
                    reach = self.cfg.max_speed_m_s * np.array([(t - r.last_ns) * 1e-9 for r in recs])
                    reach += 4.0 * np.sqrt(3.0) * self.cfg.sigma_m
                    inside &= ~anon | (np.linalg.norm(d, axis=1) <= reach)
                if inside.any():
                    best = int(np.argmin(np.where(inside, m2, np.inf)))
                    rec = recs[best]
                    if rec.uav > 0:
                        self.stats["clutter_gated"] += 1
                        continue
                    self._update([rec], [z], [t])
                    hit.add(rec.uav)
                    continue
            uav = self._next_anon
            self._next_anon -= 1
            self._start(uav, z, t, confirmed=False)
            hit.add(uav)
            self.stats["anon_started"] += 1
        return hit

    def _manage_anonymous(self, hit: set) -> None:
        cfg = self.cfg
        for uav in [u for u in self.tracks if u < 0]:
            rec = self.tracks[uav]
            rec.steps_seen.append(1 if uav in hit else 0)
            if rec.confirmed:
                recent = rec.steps_seen = rec.steps_seen[-cfg.confirm_window:]
                if len(recent) == cfg.confirm_window and sum(recent) < cfg.keep_hits:
                    self._delete(uav)
                    self.stats["anon_dropped"] += 1
                continue
            hits, n = sum(rec.steps_seen), len(rec.steps_seen)
            if hits >= cfg.confirm_hits:
                pv, _ = self.bank.estimate([rec.slot], [0.0])
                if np.linalg.norm(pv[0, 3:]) > cfg.max_speed_m_s:   # clutter strung together
                    self._delete(uav)
                    self.stats["anon_dropped"] += 1
                    continue
                rec.confirmed = True
                self.stats["anon_confirmed"] += 1
            elif n - hits > cfg.confirm_window - cfg.confirm_hits:
                self._delete(uav)
                self.stats["anon_dropped"] += 1

    # ---- the step ------------------------------------------------------------------------
    def step(self, t_ns: int, reports=()) -> TrackSet:
        """Take the reports that arrived since the last step (any order) and return the
        tracks predicted to t_ns (integer ns, the caller's clock)."""
        t_ns = int(t_ns)
        ident, anon = [], []
        prev_t = None
        for r in reports:
            self.stats["reports"] += 1
            z = self._valid(r)
            if z is None:
                self.stats["invalid"] += 1
                continue
            t = int(r.t_ns)
            if prev_t is not None and t < prev_t:
                self.stats["reordered"] += 1
            prev_t = t
            (ident if int(r.sysid) > 0 else anon).append((t, int(r.sysid), z))
        ident.sort(key=lambda it: it[0])
        anon.sort(key=lambda it: it[0])
        self.stats["anonymous"] += len(anon)
        self._apply_identified(ident)
        self._manage_anonymous(self._apply_anonymous(anon))
        for uav in [u for u, r in self.tracks.items()
                    if (t_ns - r.last_ns) * 1e-9 > self.cfg.delete_after_s]:
            self._delete(uav)
            self.stats["deleted"] += 1
        self.t_ns = t_ns
        return self._output(t_ns)

    def _output(self, t_ns: int) -> TrackSet:
        order = sorted(self.tracks, key=lambda u: (u < 0, abs(u)))   # sysids, then anonymous
        recs = [self.tracks[u] for u in order if self.tracks[u].confirmed]
        if not recs:
            return TrackSet(t_ns, ())
        dt = [max(0, t_ns - r.last_ns) * 1e-9 for r in recs]
        pv, C = self.bank.estimate([r.slot for r in recs], dt)
        out = []
        for i, r in enumerate(recs):
            if dt[i] > self.cfg.coast_after_s:
                status = "coasting"
            elif r.n_reports <= self.cfg.init_reports:
                status = "tentative"
            else:
                status = "confirmed"
            out.append(Track(uav=r.uav, t_ns=t_ns, p_enu_m=pv[i, :3].copy(), v_enu_m_s=pv[i, 3:].copy(),
                             cov=C[i], age_s=max(0, t_ns - r.start_ns) * 1e-9, status=status,
                             last_update_ns=r.last_ns))
        return TrackSet(t_ns, tuple(out))
