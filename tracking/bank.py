"""Filter banks: where the tracker keeps its per-track filters.

`NumpyBank` holds every track's filter in slot arrays and steps all tracks that have a report
in one vectorised call (tracking/filters.py); `FilterpyBank` keeps one filterpy-object filter
per track (tracking/reference.py), the slow reference. Both offer the same four methods:
  alloc(z (3,)) -> slot;  free(slot);  update(slots (n,), z (n, 3), dt_s (n,));
  estimate(slots (n,), dt_s (n,)) -> ([p, v] (n, 6), cov (n, 6, 6)), the state predicted
  dt_s ahead of each slot's last update without changing the filter.
"""
from __future__ import annotations

import copy

import numpy as np

from tracking import filters as fl
from tracking import motion as mo
from tracking.config import TrackerConfig
from tracking.reference import FilterpyTrackFilter


class NumpyBank:
    """Vectorised bank; grows its slot arrays by doubling."""

    def __init__(self, cfg: TrackerConfig, capacity: int = 8):
        self.cfg = cfg
        self._free: list[int] = []
        self._cap = 0
        self.n_updates = np.zeros(0, int)
        self._grow(capacity)

    def _grow(self, cap: int) -> None:
        old = self._cap
        M = fl.N_MODES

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
        self._free.extend(range(cap - 1, old - 1, -1))
        self._cap = cap

    def alloc(self, z) -> int:
        if not self._free:
            self._grow(2 * self._cap)
        s = self._free.pop()
        xcv, Pcv = fl.cv_start(self.cfg, np.asarray(z, float)[None])
        self.xcv[s], self.Pcv[s] = xcv[0], Pcv[0]
        self.n_updates[s] = 1
        return s

    def free(self, slot: int) -> None:
        self.n_updates[slot] = 0
        self._free.append(slot)

    def update(self, slots, z, dt_s) -> None:
        cfg = self.cfg
        slots, z, dt = np.asarray(slots, int), np.asarray(z, float), np.asarray(dt_s, float)
        n = self.n_updates[slots]
        cv = n < cfg.init_reports
        if cv.any():
            s = slots[cv]
            x, P = fl.cv_predict(cfg, self.xcv[s], self.Pcv[s], dt[cv])
            self.xcv[s], self.Pcv[s] = fl.cv_update(cfg, x, P, z[cv])
        switch = n == cfg.init_reports
        if switch.any():
            s = slots[switch]
            self.x[s], self.P[s], self.mu[s], self.xv[s], self.Pv[s] = fl.imm_start(cfg, self.xcv[s], self.Pcv[s])
        imm = ~cv
        if imm.any():
            s = slots[imm]
            x, P, cbar = fl.imm_predict(cfg, self.x[s], self.P[s], self.mu[s], dt[imm])
            self.x[s], self.P[s], self.mu[s] = fl.imm_update(cfg, x, P, cbar, z[imm])
            xv, Pv = fl.vert_predict(cfg, self.xv[s], self.Pv[s], dt[imm])
            self.xv[s], self.Pv[s] = fl.vert_update(cfg, xv, Pv, z[imm])
        self.n_updates[slots] += 1

    def estimate(self, slots, dt_s):
        cfg = self.cfg
        slots, dt = np.asarray(slots, int), np.asarray(dt_s, float)
        pv = np.zeros((len(slots), 6))
        C = np.zeros((len(slots), 6, 6))
        cv = self.n_updates[slots] <= cfg.init_reports
        if cv.any():
            s = slots[cv]
            pv[cv], C[cv] = fl.cv_predict(cfg, self.xcv[s], self.Pcv[s], dt[cv])
        imm = ~cv
        if imm.any():
            s = slots[imm]
            x, P, w, xv, Pv = self.x[s], self.P[s], self.mu[s], self.xv[s], self.Pv[s]
            moved = dt[imm] > 0   # dt = 0: the posterior itself
            if moved.any():
                xp, Pp, cbar = fl.imm_predict(cfg, x, P, w, dt[imm])
                x = np.where(moved[:, None, None], xp, x)
                P = np.where(moved[:, None, None, None], Pp, P)
                w = np.where(moved[:, None], cbar, w)
                xv, Pv = fl.vert_predict(cfg, xv, Pv, dt[imm])   # dt = 0 leaves them as they are
            xc, Pc = fl.imm_combine(x, P, w)
            pv[imm], C[imm] = mo.ct_to_pv(xc, Pc, xv, Pv)
        return pv, C

    def mode_prob(self, slot: int) -> np.ndarray:
        if self.n_updates[slot] <= self.cfg.init_reports:
            return np.full(fl.N_MODES, 1.0 / fl.N_MODES)
        return self.mu[slot].copy()


class FilterpyBank:
    """One filterpy-object filter per track (reference; slow)."""

    def __init__(self, cfg: TrackerConfig):
        self.cfg = cfg
        self._f: dict[int, FilterpyTrackFilter] = {}
        self._next = 0

    def alloc(self, z) -> int:
        s = self._next
        self._next += 1
        self._f[s] = FilterpyTrackFilter(self.cfg, z)
        return s

    def free(self, slot: int) -> None:
        del self._f[slot]

    def update(self, slots, z, dt_s) -> None:
        for s, zi, d in zip(slots, z, dt_s):
            self._f[int(s)].update(zi, float(d))

    def estimate(self, slots, dt_s):
        pv, C = [], []
        for s, d in zip(slots, dt_s):
            f = self._f[int(s)]
            if d > 0:
                f = copy.deepcopy(f)
                a, b = f.predict_only(float(d))
            else:
                a, b = f.estimate()
            pv.append(a)
            C.append(b)
        return np.array(pv).reshape(-1, 6), np.array(C).reshape(-1, 6, 6)

    def mode_prob(self, slot: int) -> np.ndarray:
        return self._f[slot].mode_prob
