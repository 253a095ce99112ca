"""Filter banks: where the tracker keeps its per-track filters.

`NumpyBank` holds every track's filter in slot arrays and steps all tracks that have a report
in one vectorised call (tracking/filters.py); `FilterpyBank` keeps one filterpy-object filter
per track (tracking/reference.py), the slow reference. Both offer the same four methods:
  alloc(z (3,), t_s=0.0, swarm=False) -> slot;  free(slot);  update(slots (n,), z (n, 3), dt_s (n,));
  estimate(slots (n,), dt_s (n,)) -> ([p, v] (n, 6), cov (n, 6, 6)), the state predicted
  dt_s ahead of each slot's last update without changing the filter.
Both keep each slot's latest estimate, its time t_s (s, on the caller's clock) and whether it
belongs to the swarm (`swarm`: the identified tracks): with TrackerConfig.swarm_aware the
swarm's tracks steer each other's predictions (tracking/steering.py), every prediction of a
call from the estimates as they were before it.
"""
from __future__ import annotations

import copy

import numpy as np

from tracking import filters as fl
from tracking import motion as mo
from tracking import steering
from tracking.config import TrackerConfig
from tracking.reference import FilterpyTrackFilter


def _rows(slots):
    """Index for the slot arrays: a slice where `slots` (n,) are consecutive and ascending (views,
    the same layout as the copies fancy indexing makes), else `slots` itself."""
    lst = slots.tolist()
    k = lst[0]
    return slice(k, k + len(lst)) if lst == list(range(k, k + len(lst))) else slots


class _SwarmSlots:
    """Per-slot latest estimate (pv (cap, 6), C (cap, 6, 6)), its time t_s (cap,) and swarm
    membership (cap,), and the steering input of the swarm-aware mode from them."""

    def _init_swarm(self, cap: int) -> None:
        self.post_pv, self.post_C = np.zeros((cap, 6)), np.tile(np.eye(6), (cap, 1, 1))
        self.t_s, self.member = np.zeros(cap), np.zeros(cap, bool)

    def _grow_swarm(self, cap: int) -> None:
        old = len(self.t_s)
        pv, C, t, m = self.post_pv, self.post_C, self.t_s, self.member
        self._init_swarm(cap)
        self.post_pv[:old], self.post_C[:old], self.t_s[:old], self.member[:old] = pv, C, t, m

    def _steer(self, slots):
        """(phi_des, var_des, steered) for `slots` (n,), or None when nothing is steered."""
        slots = np.asarray(slots, int)
        if not self.cfg.swarm_aware or len(slots) == 0:
            return None
        steered = self.member[slots]
        if not steered.any():
            return None
        phi, var = steering.steer_among(self.cfg, self.post_pv, self.post_C, self.t_s, self.member, slots)
        return phi, var, steered


class NumpyBank(_SwarmSlots):
    """Vectorised bank; grows its slot arrays by doubling."""

    def __init__(self, cfg: TrackerConfig, capacity: int = 8):
        self.cfg = cfg
        self._free: list[int] = []
        self._cap = 0
        self.n_updates = np.zeros(0, int)
        self._init_swarm(0)
        self._grow(capacity)

    def _grow(self, cap: int) -> None:
        old = self._cap
        M = fl.n_modes(self.cfg)

        def ext(a, shape):
            b = np.zeros((cap,) + shape)
            b[:old] = a
            return b

        if old == 0:
            self.xcv = np.zeros((cap, mo.NX_CV))
            self.Pcv = np.zeros((cap, mo.NX_CV, mo.NX_CV))
            self.x = np.zeros((cap, M, mo.NX))
            self.P = np.zeros((cap, M, mo.NX, mo.NX))
            self.mu = np.zeros((cap, M))
            self.xv = np.zeros((cap, mo.NV))
            self.Pv = np.zeros((cap, mo.NV, mo.NV))
        else:
            self.xcv, self.Pcv = ext(self.xcv, (mo.NX_CV,)), ext(self.Pcv, (mo.NX_CV, mo.NX_CV))
            self.x, self.P = ext(self.x, (M, mo.NX)), ext(self.P, (M, mo.NX, mo.NX))
            self.mu = ext(self.mu, (M,))
            self.xv, self.Pv = ext(self.xv, (mo.NV,)), ext(self.Pv, (mo.NV, mo.NV))
        n = np.zeros(cap, int)
        n[:old] = self.n_updates
        self.n_updates = n
        self._grow_swarm(cap)
        self._free.extend(range(cap - 1, old - 1, -1))
        self._cap = cap

    def alloc(self, z, t_s: float = 0.0, swarm: bool = False) -> int:
        if not self._free:
            self._grow(2 * self._cap)
        s = self._free.pop()
        xcv, Pcv = fl.cv_start(self.cfg, np.asarray(z, float)[None])
        self.xcv[s], self.Pcv[s] = xcv[0], Pcv[0]
        self.n_updates[s] = 1
        self.post_pv[s], self.post_C[s], self.t_s[s], self.member[s] = xcv[0], Pcv[0], t_s, swarm
        return s

    def free(self, slot: int) -> None:
        self.n_updates[slot] = 0
        self.member[slot] = False
        self._free.append(slot)

    def update(self, slots, z, dt_s) -> None:
        cfg = self.cfg
        slots, z, dt = np.asarray(slots, int), np.asarray(z, float), np.asarray(dt_s, float)
        n = self.n_updates[slots]
        imm = n >= cfg.init_reports
        if slots.ndim == 1 and len(slots) and imm.all():
            self._update_imm(slots, z, dt, n)
            return
        steer = self._steer(slots[imm]) if imm.any() else None
        cv = ~imm
        if cv.any():
            s = slots[cv]
            x, P = fl.cv_predict(cfg, self.xcv[s], self.Pcv[s], dt[cv])
            self.xcv[s], self.Pcv[s] = fl.cv_update(cfg, x, P, z[cv])
        switch = n == cfg.init_reports
        if switch.any():
            s = slots[switch]
            self.x[s], self.P[s], self.mu[s], self.xv[s], self.Pv[s] = fl.imm_start(cfg, self.xcv[s], self.Pcv[s])
        if imm.any():
            s = slots[imm]
            x, P, cbar = fl.imm_predict(cfg, self.x[s], self.P[s], self.mu[s], dt[imm], steer)
            self.x[s], self.P[s], self.mu[s] = fl.imm_update(cfg, x, P, cbar, z[imm])
            xv, Pv = fl.vert_predict(cfg, self.xv[s], self.Pv[s], dt[imm])
            self.xv[s], self.Pv[s] = fl.vert_update(cfg, xv, Pv, z[imm])
        self.n_updates[slots] += 1
        self.t_s[slots] += dt
        if cv.any():
            self.post_pv[slots[cv]], self.post_C[slots[cv]] = self.xcv[slots[cv]], self.Pcv[slots[cv]]
        if imm.any():
            s = slots[imm]
            xc, Pc = fl.imm_combine(self.x[s], self.P[s], self.mu[s])
            self.post_pv[s], self.post_C[s] = mo.ct_to_pv(xc, Pc, self.xv[s], self.Pv[s])

    def _update_imm(self, slots, z, dt, n) -> None:
        """`update` where every slot runs the IMM (the steady state): the same steps, no masks."""
        cfg = self.cfg
        steer = self._steer(slots)
        switch = n == cfg.init_reports
        if switch.any():
            s = slots[switch]
            self.x[s], self.P[s], self.mu[s], self.xv[s], self.Pv[s] = fl.imm_start(cfg, self.xcv[s], self.Pcv[s])
        s = _rows(slots)
        x, P, cbar = fl.imm_predict(cfg, self.x[s], self.P[s], self.mu[s], dt, steer)
        self.x[s], self.P[s], self.mu[s] = fl.imm_update(cfg, x, P, cbar, z)
        xv, Pv = fl.vert_predict(cfg, self.xv[s], self.Pv[s], dt)
        self.xv[s], self.Pv[s] = fl.vert_update(cfg, xv, Pv, z)
        self.n_updates[s] += 1
        self.t_s[s] += dt
        xc, Pc = fl.imm_combine(self.x[s], self.P[s], self.mu[s])
        self.post_pv[s], self.post_C[s] = mo.ct_to_pv(xc, Pc, self.xv[s], self.Pv[s])

    def estimate(self, slots, dt_s):
        cfg = self.cfg
        slots, dt = np.asarray(slots, int), np.asarray(dt_s, float)
        moved = dt > 0
        cv = moved & (self.n_updates[slots] <= cfg.init_reports)
        imm = moved & ~cv
        if slots.ndim == 1 and len(slots) and imm.all():   # every row an IMM predicted ahead
            s = _rows(slots)
            xp, Pp, cbar = fl.imm_predict(cfg, self.x[s], self.P[s], self.mu[s], dt, self._steer(slots))
            xv, Pv = fl.vert_predict(cfg, self.xv[s], self.Pv[s], dt)
            xc, Pc = fl.imm_combine(xp, Pp, cbar)
            return mo.ct_to_pv(xc, Pc, xv, Pv)
        pv, C = self.post_pv[slots].copy(), self.post_C[slots].copy()   # dt = 0: the posterior itself
        if cv.any():
            s = slots[cv]
            pv[cv], C[cv] = fl.cv_predict(cfg, self.xcv[s], self.Pcv[s], dt[cv])
        if imm.any():
            s = slots[imm]
            xp, Pp, cbar = fl.imm_predict(cfg, self.x[s], self.P[s], self.mu[s], dt[imm], self._steer(s))
            xv, Pv = fl.vert_predict(cfg, self.xv[s], self.Pv[s], dt[imm])
            xc, Pc = fl.imm_combine(xp, Pp, cbar)
            pv[imm], C[imm] = mo.ct_to_pv(xc, Pc, xv, Pv)
        return pv, C

    def mode_prob(self, slot: int) -> np.ndarray:
        if self.n_updates[slot] <= self.cfg.init_reports:
            M = fl.n_modes(self.cfg)
            return np.full(M, 1.0 / M)
        return self.mu[slot].copy()


class FilterpyBank(_SwarmSlots):
    """One filterpy-object filter per track (reference; slow)."""

    def __init__(self, cfg: TrackerConfig):
        self.cfg = cfg
        self._f: dict[int, FilterpyTrackFilter] = {}
        self._next = 0
        self._init_swarm(8)

    def alloc(self, z, t_s: float = 0.0, swarm: bool = False) -> int:
        s = self._next
        self._next += 1
        if s >= len(self.t_s):
            self._grow_swarm(2 * len(self.t_s))
        f = self._f[s] = FilterpyTrackFilter(self.cfg, z)
        self.post_pv[s], self.post_C[s] = f.estimate()
        self.t_s[s], self.member[s] = t_s, swarm
        return s

    def free(self, slot: int) -> None:
        del self._f[slot]
        self.member[slot] = False

    def _steer_of(self, slots):
        """Per slot: (phi_des, var_des) or None (not steered)."""
        st = self._steer(slots)
        if st is None:
            return [None] * len(slots)
        return [(p, v) if m else None for p, v, m in zip(*st)]

    def update(self, slots, z, dt_s) -> None:
        slots = [int(s) for s in slots]
        steer = self._steer_of(slots)                 # from the estimates before this call
        for s, zi, d, st in zip(slots, z, dt_s, steer):
            f = self._f[s]
            f.update(zi, float(d), st)
            self.post_pv[s], self.post_C[s] = f.estimate()
            self.t_s[s] += float(d)

    def estimate(self, slots, dt_s):
        slots = [int(s) for s in slots]
        steer = self._steer_of(slots)
        pv, C = [], []
        for s, d, st in zip(slots, dt_s, steer):
            f = self._f[s]
            if d > 0:
                f = copy.deepcopy(f)
                a, b = f.predict_only(float(d), st)
            else:
                a, b = f.estimate()
            pv.append(a)
            C.append(b)
        return np.array(pv).reshape(-1, 6), np.array(C).reshape(-1, 6, 6)

    def mode_prob(self, slot: int) -> np.ndarray:
        return self._f[slot].mode_prob
