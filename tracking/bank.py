"""Filter banks: where the tracker keeps its per-track filters.

`NumpyBank` holds every track's filter in slot arrays and steps all tracks that have a report
in one vectorised call (tracking/filters.py); `FilterpyBank` keeps one filterpy-object filter
per track (tracking/reference.py), the slow reference. Both offer the same four methods:
  alloc(z (3,), t_s=0.0, swarm=False, v=None) -> slot;  free(slot);
  update(slots (n,), z (n, 3), dt_s (n,), v=None, gate_chi2=None) -> tracking.filters.StepResult;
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
        self._steer_cache: tuple | None = None  # (inputs' bytes, slots, phi_des, var_des) of the last steer_among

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
        pv = self.post_pv[slots]
        steered = self.member[slots] & (np.hypot(pv[:, 3], pv[:, 4]) >= self.cfg.steer_min_speed_m_s)
        if not steered.any():
            return None
        return (*self._steer_among(slots), steered)

    def _steer_among(self, slots):
        """steering.steer_among for `slots`, remembered: a tick's output prediction and the next
        tick's update of the same tracks steer from the same estimates (nothing changed them in
        between), so the second is the first's result, row for row (each row's value depends on
        that row and the swarm only). The key is the estimates' bytes, so any change is a miss."""
        key = (self.member.tobytes(), self.post_pv.tobytes(), self.post_C.tobytes(), self.t_s.tobytes())
        lst = slots.tolist()
        c = self._steer_cache
        if c is not None and c[0] == key and len(c[1]) == len(lst) and set(c[1]) == set(lst) \
                and len(set(lst)) == len(lst):
            if c[1] == lst:
                return c[2], c[3]
            where = {u: i for i, u in enumerate(c[1])}
            idx = [where[u] for u in lst]
            return c[2][idx], c[3][idx]
        phi, var = steering.steer_among(self.cfg, self.post_pv, self.post_C, self.t_s, self.member, slots)
        self._steer_cache = (key, lst, phi, var)
        return phi, var


class NumpyBank(_SwarmSlots):
    """Vectorised bank: one tracking.filters.FilterState for all slots, grown by doubling; every
    update is one tracking.filters.step over the slots that have a report."""

    def __init__(self, cfg: TrackerConfig, capacity: int = 8):
        self.cfg = cfg
        self.fs = fl.FilterState(cfg, 0)
        self._free: list[int] = []
        self._cap = 0
        self._init_swarm(0)
        self._grow(max(1, int(capacity)))

    @property
    def n_updates(self) -> np.ndarray:
        return self.fs.n_updates

    def _grow(self, cap: int) -> None:
        old = self._cap
        self.fs.grow(cap)
        self._grow_swarm(cap)
        self._free.extend(range(cap - 1, old - 1, -1))
        self._cap = cap

    def alloc(self, z, t_s: float = 0.0, swarm: bool = False, v=None) -> int:
        if not self._free:
            self._grow(2 * self._cap)
        s = self._free.pop()
        xcv, Pcv = self.fs.start([s], np.asarray(z, float)[None], None if v is None else np.asarray(v, float)[None])
        self.post_pv[s], self.post_C[s], self.t_s[s], self.member[s] = xcv[0], Pcv[0], t_s, swarm
        return s

    def free(self, slot: int) -> None:
        self.fs.n_updates[slot] = 0
        self.member[slot] = False
        self._free.append(slot)

    def update(self, slots, z, dt_s, v=None, gate_chi2=None) -> fl.StepResult:
        """One report per slot (z (n, 3), v (n, 3) or None, dt_s (n,) since each slot's last
        update); slots over the gate are left as they were. Returns tracking.filters.StepResult."""
        slots, dt = np.asarray(slots, int), np.asarray(dt_s, float)
        r = fl.step(self.cfg, self.fs, slots, z, dt, self._steer(slots), v, gate_chi2)
        ok = slots[r.accepted] if not r.accepted.all() else _rows(slots)
        self.t_s[ok] += dt[r.accepted]
        self.post_pv[ok], self.post_C[ok] = r.pv[r.accepted], r.C[r.accepted]
        return r

    def estimate(self, slots, dt_s):
        slots, dt = np.asarray(slots, int), np.asarray(dt_s, float)
        moved = dt > 0
        if not moved.any():
            return self.post_pv[slots].copy(), self.post_C[slots].copy()
        steer = self._steer(slots) if (moved & (self.fs.n_updates[slots] > self.cfg.init_reports)).any() else None
        return fl.predict(self.cfg, self.fs, slots, dt, steer)

    def mode_prob(self, slot: int) -> np.ndarray:
        if self.fs.n_updates[slot] <= self.cfg.init_reports:
            M = fl.n_modes(self.cfg)
            return np.full(M, 1.0 / M)
        return self.fs.mu[slot].copy()


class FilterpyBank(_SwarmSlots):
    """One filterpy-object filter per track (reference; slow)."""

    def __init__(self, cfg: TrackerConfig):
        self.cfg = cfg
        self._f: dict[int, FilterpyTrackFilter] = {}
        self._next = 0
        self._init_swarm(8)

    def alloc(self, z, t_s: float = 0.0, swarm: bool = False, v=None) -> int:
        s = self._next
        self._next += 1
        if s >= len(self.t_s):
            self._grow_swarm(2 * len(self.t_s))
        f = self._f[s] = FilterpyTrackFilter(self.cfg, z, v)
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

    def update(self, slots, z, dt_s, v=None, gate_chi2=None) -> fl.StepResult:
        slots = [int(s) for s in slots]
        steer = self._steer_of(slots)                 # from the estimates before this call
        n = len(slots)
        pv, C, acc, d2 = np.zeros((n, 6)), np.zeros((n, 6, 6)), np.ones(n, bool), np.zeros(n)
        vs = [None] * n if v is None else list(np.asarray(v, float))
        for i, (s, zi, d, st, vi) in enumerate(zip(slots, z, dt_s, steer, vs)):
            f = self._f[s]
            if gate_chi2 is not None:
                d2[i] = f.gate_d2(zi, float(d), st)
            if gate_chi2 is None or d2[i] <= gate_chi2:
                f.update(zi, float(d), st, vi)
                self.post_pv[s], self.post_C[s] = f.estimate()
                self.t_s[s] += float(d)
            else:
                acc[i] = False
            pv[i], C[i] = self.post_pv[s], self.post_C[s]
        return fl.StepResult(pv, C, acc, d2)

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
