"""The multi-UAV tracker: one track per sysid, pushed one step at a time.

`KalmanTracker.step(t_ns, reports) -> TrackSet` is the only entry point, shared by the live
loop and by replay (the clock is whatever t_ns the caller passes: wall clock live, log time
in replay). Per step:
  1. reports are checked (bad ones counted under `invalid`, never fatal) and sorted by their
     own t_ns (measurement time), so a radar latency or a reordered batch is applied in order;
  2. identified reports (sysid >= 1): at most the newest plausible report per sysid reaches the
     filter (the others are counted: `superseded`); a report older than its track's last update
     is dropped (`out_of_order`); a report a UAV could not have made (beyond
     `uav_max_speed_m_s` / `uav_max_accel_m_s2` from the track, or a reported speed beyond it)
     or outside the chi^2 innovation gate `gate_ident_chi2` is rejected and counted by reason
     (`rejected_speed`, `rejected_accel`, `rejected_velocity`, `rejected_chi2`): a jump is not a
     teleport; when a sysid has several reports in a tick, all are checked (one vectorised
     prediction) and the newest inside the gate is the one filtered. `reacquire_reports` consecutive rejected reports that agree with each other over
     at least `reacquire_min_s`, none accepted meanwhile, restart the track there
     (`reacquired`), and a track silent longer than `delete_after_s` is restarted. A new
     sysid is output only once `confirm_reports` reports were accepted within
     `confirm_within_s` (`ident_confirmed`; else `ident_dropped`); a sysid confirmed once is
     trusted again at once after a restart. Reports with a finite velocity update position and
     velocity (TrackerConfig.use_reported_velocity);
  3. anonymous reports (sysid 0: radar clutter or an unidentified target) are gated against
     every track; inside an identified track's gate they are discarded (`clutter_gated`),
     otherwise they feed anonymous tracks (ids -1, -2, ...), reported only once confirmed by
     `confirm_hits` of their first `confirm_window` steps;
  4. every track is predicted to t_ns for the output; tracks silent longer than
     `delete_after_s` are deleted.
With TrackerConfig.swarm_aware the confirmed identified tracks are one swarm whose estimates
steer each other's predictions by the Couzin rule (tracking/steering.py); anonymous tracks
neither steer nor are steered. The filters live in a bank (tracking/bank.py) passed in as an
object: NumpyBank (the default, every track in one vectorised step) or FilterpyBank (filterpy
objects, the slow reference).
Status: 'tentative' (start-up CV phase, or unconfirmed anonymous), 'confirmed', 'coasting'
(silent longer than `coast_after_s`).

~410 lines, a little over the ~400 guide: the tracker's bookkeeping (identities, gating
of several reports per sysid, confirmation, re-acquisition, deletion) reads best next to the step
it wraps; the filter maths is in tracking/filters.py.
"""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from tracking.bank import NumpyBank
from tracking.config import TrackerConfig
from tracking.types import Track, TrackSet

__all__ = ["KalmanTracker", "TrackerConfig"]

STAT_KEYS = ("reports", "updates", "started", "restarted", "deleted", "out_of_order", "reordered",
             "invalid", "anonymous", "clutter_gated", "anon_started", "anon_confirmed", "anon_dropped",
             "superseded", "rejected", "rejected_speed", "rejected_accel", "rejected_velocity", "rejected_chi2",
             "reacquired", "ident_confirmed", "ident_dropped")
REJECT_REASONS = ("speed", "accel", "velocity", "chi2")


@dataclass
class _TrackRec:
    uav: int
    slot: int
    start_ns: int
    last_ns: int
    n_reports: int = 1
    confirmed: bool = True
    steps_seen: list = field(default_factory=list)   # anonymous: hit (1) / miss (0) per step
    rejected: list = field(default_factory=list)     # identified: the last rejected (t_ns, z) since the last accepted ...
    rejected_since: int = -1                         # ... and the time of the first of them (-1: none)


class KalmanTracker:
    """Multi-UAV tracker. bank: where the filters live: None (a NumpyBank, vectorised over
    tracks), a bank object (tracking.bank.NumpyBank / FilterpyBank: same numbers, the latter
    slower) or a callable cfg -> bank. `.stats`: Counter of STAT_KEYS."""

    def __init__(self, cfg: TrackerConfig | None = None, bank=None):
        self.cfg = cfg or TrackerConfig()
        if bank is None:
            bank = NumpyBank(self.cfg)
        elif isinstance(bank, type) or (callable(bank) and not hasattr(bank, "update")):
            bank = bank(self.cfg)
        if not all(callable(getattr(bank, m, None)) for m in ("alloc", "free", "update", "estimate")):
            raise ValueError(f"bank must be a filter bank (tracking.bank.NumpyBank or FilterpyBank), got {bank!r}")
        if getattr(bank, "cfg", self.cfg) != self.cfg:
            raise ValueError("bank was built for another TrackerConfig than the tracker's")
        self.bank = bank
        self.tracks: dict[int, _TrackRec] = {}
        self.stats: Counter = Counter({k: 0 for k in STAT_KEYS})
        self._next_anon = -1
        self._t0_ns: int | None = None
        self._known: set[int] = set()                # sysids confirmed once
        self.t_ns: int | None = None

    # ---- helpers -------------------------------------------------------------------------
    def _valid(self, r):
        """(z (3,), v (3,) or None) of a usable report, else None."""
        try:
            sysid, t = int(r.sysid), int(r.t_ns)
            z = np.asarray(r.p_enu_m, float).reshape(3)
        except (AttributeError, TypeError, ValueError):
            return None
        if sysid < 0 or t < 0 or not (math.isfinite(z[0]) and math.isfinite(z[1]) and math.isfinite(z[2])):
            return None
        v = None
        if self.cfg.use_reported_velocity:
            try:
                v = np.asarray(r.v_enu_m_s, float).reshape(3)
            except (AttributeError, TypeError, ValueError):
                v = None
            if v is not None and not (math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])):
                v = None
        return z, v

    def _start(self, uav: int, z, t_ns: int, confirmed: bool = True, v=None) -> _TrackRec:
        if self._t0_ns is None:
            self._t0_ns = t_ns                       # the banks' clock: s since the first track
        slot = self.bank.alloc(z, (t_ns - self._t0_ns) * 1e-9, swarm=uav > 0 and confirmed, v=v)
        rec = _TrackRec(uav, slot, t_ns, t_ns, confirmed=confirmed)
        self.tracks[uav] = rec
        return rec

    def _start_ident(self, uav: int, z, t_ns: int, v) -> None:
        known = uav in self._known or self.cfg.confirm_reports <= 1
        self._start(uav, z, t_ns, confirmed=known, v=v)
        if known:
            self._known.add(uav)

    def _delete(self, uav: int) -> None:
        self.bank.free(self.tracks.pop(uav).slot)

    def _update(self, recs, zs, ts, vs=None, gate=None):
        """One report per track; returns the accepted mask."""
        dt = np.array([(t - r.last_ns) * 1e-9 for r, t in zip(recs, ts)])
        v = None
        if vs is not None and any(x is not None for x in vs):
            v = np.array([np.full(3, np.nan) if x is None else x for x in vs])
        res = self.bank.update([r.slot for r in recs], np.array(zs), dt, v, gate)
        for r, t, ok in zip(recs, ts, res.accepted):
            if ok:
                r.last_ns, r.n_reports = t, r.n_reports + 1
                if r.rejected:
                    r.rejected.clear()
                    r.rejected_since = -1
        self.stats["updates"] += int(res.accepted.sum())
        return res.accepted

    # ---- identified reports --------------------------------------------------------------
    def _plausible(self, rec: _TrackRec, t: int, z, v, pv, C) -> str | None:
        """None if a UAV could have made report (t, z, v) given its track's last estimate pv, C
        (at rec.last_ns), else the reason."""
        cfg = self.cfg
        if v is not None and float(np.linalg.norm(v)) > cfg.uav_max_speed_m_s:
            return "velocity"
        dt = (t - rec.last_ns) * 1e-9
        slack = 4.0 * (math.sqrt(3.0) * cfg.sigma_m + math.sqrt(max(float(np.trace(C[:3, :3])), 0.0)))
        if float(np.linalg.norm(z - pv[:3])) > cfg.uav_max_speed_m_s * dt + slack:
            return "speed"
        sv = math.sqrt(max(float(np.trace(C[3:, 3:])), 0.0))
        miss = float(np.linalg.norm(z - pv[:3] - pv[3:] * dt))
        if miss > 0.5 * cfg.uav_max_accel_m_s2 * dt * dt + 4.0 * sv * dt + slack:
            return "accel"
        return None

    def _implausible(self, recs, items) -> list:
        """_plausible for one report (t, z, v) per track, vectorised: the reason or None each."""
        cfg = self.cfg
        slots = [r.slot for r in recs]
        pv, C = self.bank.post_pv[slots], self.bank.post_C[slots]
        dt = (np.array([it[0] for it in items]) - np.array([r.last_ns for r in recs])) * 1e-9
        z = np.array([it[1] for it in items])
        sp = np.sqrt(np.maximum(np.einsum("nii->n", C[:, :3, :3]), 0.0))
        sv = np.sqrt(np.maximum(np.einsum("nii->n", C[:, 3:, 3:]), 0.0))
        slack = 4.0 * (math.sqrt(3.0) * cfg.sigma_m + sp)
        d = z - pv[:, :3]
        speed = np.sqrt(np.einsum("ni,ni->n", d, d)) > cfg.uav_max_speed_m_s * dt + slack
        m = d - pv[:, 3:] * dt[:, None]
        accel = np.sqrt(np.einsum("ni,ni->n", m, m)) > 0.5 * cfg.uav_max_accel_m_s2 * dt * dt + 4.0 * sv * dt + slack
        vel = [it[2] is not None and float(it[2] @ it[2]) > cfg.uav_max_speed_m_s ** 2 for it in items]
        return ["velocity" if a else "speed" if b else "accel" if c else None for a, b, c in zip(vel, speed, accel)]

    def _reject(self, rec: _TrackRec, t: int, z, reason: str) -> None:
        self.stats["rejected"] += 1
        self.stats["rejected_" + reason] += 1
        if not rec.rejected:
            rec.rejected_since = t
        rec.rejected_since = min(rec.rejected_since, t)
        rec.rejected.append((t, z))
        del rec.rejected[:-self.cfg.reacquire_reports]

    def _reacquire(self, uav: int, rec: _TrackRec, v) -> bool:
        """Restart the track at its rejected reports when they agree with each other."""
        cfg, rej = self.cfg, rec.rejected
        rej.sort(key=lambda it: it[0])
        if len(rej) < cfg.reacquire_reports or (rej[-1][0] - rec.rejected_since) * 1e-9 < cfg.reacquire_min_s:
            return False
        slack = 4.0 * math.sqrt(6.0) * cfg.sigma_m
        for (t0, z0), (t1, z1) in zip(rej[:-1], rej[1:]):
            if float(np.linalg.norm(z1 - z0)) > cfg.uav_max_speed_m_s * (t1 - t0) * 1e-9 + slack:
                return False
        t, z = rej[-1]
        self._delete(uav)
        self._start_ident(uav, z, t, v)
        self.stats["reacquired"] += 1
        return True

    def _apply_identified(self, items) -> None:
        """items: list of (t_ns, sysid, z, v) sorted by t_ns. Per sysid, the newest plausible
        report updates its track (one vectorised bank update for all tracks)."""
        per: dict[int, list] = {}
        for t, uav, z, v in items:
            per.setdefault(uav, []).append((t, z, v))
        cand = []                                        # (uav, rec, fresh reports), newest last
        for uav, lst in per.items():
            rec = self.tracks.get(uav)
            if rec is not None and (lst[-1][0] - rec.last_ns) * 1e-9 > self.cfg.delete_after_s:
                self._delete(uav)
                self.stats["restarted"] += 1
                rec = None
            if rec is None:
                t, z, v = lst[-1]
                self._start_ident(uav, z, t, v)
                self.stats["started"] += 1
                self.stats["superseded"] += len(lst) - 1
                continue
            fresh = lst if lst[0][0] >= rec.last_ns else [it for it in lst if it[0] >= rec.last_ns]
            if len(fresh) < len(lst):
                self.stats["out_of_order"] += len(lst) - len(fresh)
            if fresh:
                cand.append((uav, rec, fresh))
        if not cand:
            return
        bad = self._implausible([c[1] for c in cand], [c[2][-1] for c in cand])
        pend = []                                        # (uav, rec, chosen (t, z, v), reports superseded)
        multi = []
        for (uav, rec, fresh), reason in zip(cand, bad):
            if len(fresh) > 1:                           # several reports this tick: gated together below
                multi.append((uav, rec, fresh))
            elif reason:
                self._reject(rec, fresh[0][0], fresh[0][1], reason)
                self._reacquire(uav, rec, fresh[0][2])
            else:
                pend.append((uav, rec, fresh[0], 0))
        if multi:
            pend += self._choose_gated(multi)
        if not pend:
            return
        ok = self._update([e[1] for e in pend], [e[2][1] for e in pend], [e[2][0] for e in pend],
                          [e[2][2] for e in pend], self.cfg.gate_ident_chi2)
        for (uav, rec, cur, n_sup), good in zip(pend, ok):
            self.stats["superseded"] += n_sup
            if not good:
                self._reject(rec, cur[0], cur[1], "chi2")
                self._reacquire(uav, rec, cur[2])
            elif not rec.confirmed:
                self._confirm_ident(uav, rec)

    def _choose_gated(self, multi) -> list:
        """Tracks with several reports this tick: every report checked for plausibility and gated
        against the track's prediction at its time (one vectorised bank.estimate), and the newest
        inside the gate chosen; newer ones are rejected, older ones superseded. A spoofer's newer
        frames cannot hide the genuine report behind them."""
        cfg = self.cfg
        recs = [rec for _, rec, fresh in multi for _ in fresh]
        items = [it for _, _, fresh in multi for it in fresh]
        why = self._implausible(recs, items)
        pv, C = self.bank.estimate([r.slot for r in recs], [(it[0] - r.last_ns) * 1e-9 for r, it in zip(recs, items)])
        z = np.array([it[1] for it in items])
        Sh = C[:, :2, :2] + cfg.sigma_m ** 2 * np.eye(2)
        yh = z[:, :2] - pv[:, :2]
        d2 = np.einsum("ni,nij,nj->n", yh, np.linalg.inv(Sh), yh) + (z[:, 2] - pv[:, 2]) ** 2 / (C[:, 2, 2] + cfg.sigma_m ** 2)
        gate = np.inf if cfg.gate_ident_chi2 is None else cfg.gate_ident_chi2
        out, i = [], 0
        for uav, rec, fresh in multi:
            n = len(fresh)
            chosen = None
            for j in range(n - 1, -1, -1):               # newest first
                w = why[i + j] or ("chi2" if d2[i + j] > gate else None)
                if w is None:
                    chosen = j
                    break
                self._reject(rec, fresh[j][0], fresh[j][1], w)
            if chosen is None:
                self._reacquire(uav, rec, fresh[-1][2])
            else:
                out.append((uav, rec, fresh[chosen], chosen))
            i += n
        return out

    def _confirm_ident(self, uav: int, rec: _TrackRec) -> None:
        cfg = self.cfg
        if rec.n_reports < cfg.confirm_reports:
            return
        if (rec.last_ns - rec.start_ns) * 1e-9 <= cfg.confirm_within_s:
            rec.confirmed = True
            self.bank.member[rec.slot] = True
            self._known.add(uav)
            self.stats["ident_confirmed"] += 1
        else:
            self._delete(uav)
            self.stats["ident_dropped"] += 1

    # ---- anonymous reports ---------------------------------------------------------------
    def _apply_anonymous(self, items) -> set:
        """Gate each anonymous report against all tracks at its time; returns the anonymous
        track ids that got a report this step."""
        hit: set = set()
        R = self.cfg.sigma_m ** 2 * np.eye(3)
        for t, _, z, _v in items:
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
        ident: list = []
        anon: list = []
        prev_t = None
        for r in reports:
            self.stats["reports"] += 1
            zv = self._valid(r)
            if zv is None:
                self.stats["invalid"] += 1
                continue
            t = int(r.t_ns)
            if prev_t is not None and t < prev_t:
                self.stats["reordered"] += 1
            prev_t = t
            (ident if int(r.sysid) > 0 else anon).append((t, int(r.sysid), zv[0], zv[1]))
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
