"""The nearest worst case: from each node to the UAVs' margin cylinders, reach balls and kinematic sets.

The adaptive allocator (`covert.adaptive.AdaptiveAllocator`) gives each node the safe power for
the worst place in the UAVs' margins: at step k each predicted UAV position is widened into a
cylinder, horizontal radius r_h,k and vertical half-height r_z,k (the swarm holds its altitude, so
the two errors differ), and

    d_worst,n,k = min_l sqrt(max(ρ̂_ln,k − r_h,k, 0)² + max(ẑ_ln,k − r_z,k, 0)²)
    P_n,k      = min(P_max, P̃_det · d_worst,n,k^η)

where ρ̂, ẑ are the horizontal and vertical distances from node n to forecast UAV l. If every UAV
lies inside its cylinder, no node is detected (triangle inequality), whatever the node's distance.
Optionally (`covert.adaptive.Margin`'s v_max_m_s) the UAVs' top speed bounds the late steps too: a UAV inside its
step-1 cylinder is at step k inside that cylinder grown by v·(k − 1)·dt, so each UAV's distance
is the larger of the two worst cases (the late margins of a heavy-tailed forecast error are often
wider than what the UAV can fly).

Optionally (Margin.turn_rad_s, with v_max_m_s) the UAVs' kinematics bound them tighter: a vehicle
that flies at exactly v_max and turns at most turn_rad_s (the swarm of Algorithm 1: V_max, θ_max
per Δt, constant altitude) is, m steps after forecast step 1, inside an annular sector around its
step-1 heading (chord between the full-turn chord 2R·sin(mθ/2)-ish and m·v·Δt, at most (m + 1)θ/2
off the heading) and inside the box of its least forward and most sideways progress
(`kinematic_distance_m`, exact for the discrete dynamics). The step-1 position and heading come
from the forecast itself (steps 1 and 2), so the set is grown by r_h,1 for the position error and,
for a heading error of heading_rad, either grown further by v·(k − 1)·Δt·heading_rad
(Margin.heading_mode "grow", the files of earlier sessions) or turned by up to ±heading_rad about
its anchor ("rotate", what `covert.calibration.Calibrator` makes now: a turned set moves along its
arc, so it widens the sector instead of thickening the annulus; gkae's used power at the same
P_det 0.778 -> 0.785 on validation, 0.777 -> 0.785 held out, logs/covert/headline_s5.txt); a
third lower bound beside the cylinder and the reach ball.

Margins are per step, shared by the UAVs; `worst_case_distance_m` also takes per-UAV radii
(B, L, H), e.g. from a forecast's spread.

The cost is in the nearest worst case: every node against every UAV at every step. Only the UAVs
near a node can be its nearest, so from PRUNE_MIN_PAIRS nodes × UAVs `worst_case_distance_m`
skips, per chunk of steps, the UAVs whose lower bound exceeds a candidate's exact distance
(`_nearest_pruned`), with the same result bit for bit (L = 64, N = 1 000, H = 100: ≈ 3 % of the
pairs are left on spread-out swarms; UAVs bunched in one spot leave nothing to skip, and those
nodes are computed densely). The PRUNE_* constants are read from this module at each call (a
caller that changes them sets covert.nearest's).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from covert.types import check_positions

_BLOCK_ELEMS = 1 << 19
PRUNE_MIN_PAIRS = 256  # nodes x UAVs from which worst_case_distance_m prunes by default (below, dense is faster)
PRUNE_CHUNK_STEPS = 10  # steps per chunk of the pruning bounds
BOUND_SLACK = 1e-5  # the bounds' distances are lowered by this times the scene's scale (float32 rounding)
PRUNE_DENSE_SHARE = 0.3  # above this share of pairs left, a block of nodes is computed densely (cheaper)
FLOAT32_SAFE_M = 1e12  # coordinates beyond this (m) are not pruned: the float32 bounds' squares would overflow
PRUNE_BLOCK_ELEMS = 1 << 17  # (node, chunk, UAV) bounds per block: a block's few arrays stay in cache
HEADING_MODES = ("grow", "rotate")


def check_heading_mode(mode: str) -> None:
    if mode not in HEADING_MODES:
        raise ValueError(f"heading_mode must be one of {HEADING_MODES}, got {mode!r}")


def reach_m(H: int, dt_s: float, v_max_m_s: float, vz_max_m_s: float):
    """Horizontal and vertical growth allowed after step 1: v·(k − 1)·dt, (H,) metres."""
    t = np.arange(H) * dt_s
    return float(v_max_m_s) * t, float(vz_max_m_s) * t


def kinematic_sets(H: int, dt_s: float, speed_m_s: float, turn_rad_s: float) -> dict:
    """The discrete kinematic set m = 0..H-1 steps after the anchor (module docstring), (H,) each:
    x_min (least forward progress), y_max (most sideways), r_in, r_out (chord), beta (half-angle)."""
    th = float(turn_rad_s) * dt_s  # turn per step
    step = float(speed_m_s) * dt_s
    m = np.arange(H)
    j = np.arange(1, H)
    x_min = np.concatenate([[0.0], np.cumsum(np.cos(np.minimum(j * th, np.pi)))]) * step
    y_max = np.concatenate([[0.0], np.cumsum(np.sin(np.minimum(j * th, np.pi / 2)))]) * step
    if th > 0:
        r_in = step * np.abs(np.sin(np.minimum(m, np.pi / th) * th / 2)) / np.sin(min(th, np.pi) / 2)
    else:
        r_in = m * step
    return {"x_min": x_min, "y_max": y_max, "r_in": np.minimum(r_in, m * step), "r_out": m * step,
            "beta": np.minimum((m + 1) * th / 2, np.pi)}


def _anchor(u: np.ndarray):
    """Each UAV's kinematic anchor: its step-1 position (..., 3) and unit heading (..., 2) from steps 1
    to 2 (a UAV forecast to stand still: any heading, +x). u (..., H, 3)."""
    H = u.shape[-2]
    p1 = u[..., 0, :]
    hd = u[..., min(1, H - 1), :2] - p1[..., :2]
    n = np.linalg.norm(hd, axis=-1, keepdims=True)
    return p1, np.where(n > 1e-9, hd / np.maximum(n, 1e-12), [1.0, 0.0])


def _kinematic_core(x, y, k: dict, rotate_rad: float):
    """Horizontal distance to the kinematic set from a node at forward offset x and sideways offset
    y >= 0 from the anchor (heading frame), (..., 1) each; k: `kinematic_sets` arrays broadcast
    against them (e.g. (H,)). Returns (..., H) metres (`kinematic_distance_m`)."""
    r, phi = np.hypot(x, y), np.arctan2(y, x)
    beta = k["beta"]
    if rotate_rad > 0:
        if not (np.isfinite(rotate_rad) and rotate_rad <= np.pi):
            raise ValueError(f"rotate_rad must be in [0, pi], got {rotate_rad}")
        lo, hi = np.maximum(phi - rotate_rad, 0.0), np.minimum(phi + rotate_rad, np.pi)
        x_near, x_far = r * np.cos(lo), r * np.cos(hi)  # the node's forward offset over the arc: [x_far, x_near]
        y_in = r * np.minimum(np.sin(lo), np.sin(hi))  # its least sideways offset (sin is concave on [0, pi])
        beta = np.minimum(beta + rotate_rad, np.pi)
    else:
        x_near = x_far = x
        y_in = y
    d_box = np.hypot(np.maximum(np.maximum(k["x_min"] - x_near, x_far - k["r_out"]), 0.0),
                     np.maximum(y_in - k["y_max"], 0.0))
    if rotate_rad > 0:  # the set lies within r_out of its anchor, so a turned set is within r_out·ε of it
        d0 = np.hypot(np.maximum(np.maximum(k["x_min"] - x, x - k["r_out"]), 0.0), np.maximum(y - k["y_max"], 0.0))
        d_box = np.maximum(d_box, d0 - k["r_out"] * rotate_rad)
    rho = np.clip(r * np.cos(phi - beta), k["r_in"], k["r_out"])
    d_edge = np.hypot(x - rho * np.cos(beta), y - rho * np.sin(beta))
    d_sec = np.where(phi <= beta, np.maximum(np.maximum(k["r_in"] - r, r - k["r_out"]), 0.0), d_edge)
    return np.maximum(d_box, d_sec)


def kinematic_distance_m(nodes_p, uav_p, speed_m_s: float, turn_rad_s: float, dt_s: float = 0.1,
                         rotate_rad: float = 0.0):
    """Horizontal distance from each node to each UAV's kinematic set at each step (a lower bound
    on its true horizontal distance when the forecast's step-1 position and heading are right), and
    the step-1 vertical distance. nodes_p (B, N, 3), uav_p (B, L, H >= 2, 3). Returns
    ((B, N, L, H), (B, N, L)) metres.

    rotate_rad > 0: the distance to the union of the sets turned by up to ±rotate_rad about the
    anchor (a heading error): the sector's half-angle grows by rotate_rad, and the box is tested
    at the node's own angle ± rotate_rad (its least forward and sideways offsets over that arc), so
    the result stays a lower bound for any heading within ±rotate_rad, and never below the set's
    distance less r_out·rotate_rad (the "grow" bound). rotate_rad = 0: the set itself."""
    u = np.asarray(uav_p, float)
    w = np.asarray(nodes_p, float)
    k = kinematic_sets(u.shape[2], dt_s, speed_m_s, turn_rad_s)
    p1, e = _anchor(u)  # (B, L, 3), (B, L, 2)
    q = w[:, :, None, :2] - p1[:, None, :, :2]  # (B, N, L, 2)
    x = (q[..., 0] * e[:, None, :, 0] + q[..., 1] * e[:, None, :, 1])[..., None]
    y = np.abs(q[..., 1] * e[:, None, :, 0] - q[..., 0] * e[:, None, :, 1])[..., None]
    dz = np.abs(w[:, :, None, 2] - p1[:, None, :, 2])
    return _kinematic_core(x, y, k, rotate_rad), dz


def worst_case_distance_m(nodes_p, uav_p, radius_h_m, radius_z_m, v_max_m_s: float | None = None,
                          vz_max_m_s: float = 0.0, dt_s: float = 0.1, turn_rad_s: float | None = None,
                          heading_rad: float = 0.0, heading_mode: str = "grow",
                          prune: bool | None = None) -> np.ndarray:
    """Nearest worst-case distance from each node to the UAV cylinders.

    nodes_p: (N, 3) or (B, N, 3); uav_p: (L, H, 3) or (B, L, H, 3) ENU m; radius_h_m, radius_z_m:
    (H,), (L, H) or (B, L, H) metres (>= 0). Returns (N, H) or (B, N, H) metres; inf when L = 0.

    v_max_m_s (optional): the UAVs' top speed. A UAV inside its step-1 cylinder cannot then be
    farther than v·(k − 1)·dt (horizontally; vz_max_m_s vertically) from it at step k, so each
    UAV's distance is also bounded below by the distance to that grown step-1 cylinder, and the
    larger of the two lower bounds is used.

    turn_rad_s (optional, with v_max_m_s): the kinematic set (`kinematic_distance_m`) is a third
    lower bound, for a heading error of heading_rad: heading_mode "grow" grows the set by
    r_h,1 + v·(k − 1)·dt·heading_rad; "rotate" takes the union of the set turned by up to
    ±heading_rad about its anchor, grown by r_h,1 only (tighter: a turned set moves along its arc).

    prune: skip the (node, UAV) pairs that cannot be a node's nearest worst case (`_nearest_pruned`;
    the result is the same, bit for bit); None (default): at PRUNE_MIN_PAIRS nodes × UAVs and more,
    where it pays; False: every pair (the reference the tests hold the pruned path to).
    """
    w = check_positions(nodes_p, "node positions")
    u = check_positions(uav_p, "UAV positions")
    single = u.ndim == 3
    if single:
        u = u[None]
    if u.ndim != 4:
        raise ValueError(f"UAV positions must have shape (L, H, 3) or (B, L, H, 3), got {u.shape}")
    B, L, H, _ = u.shape
    if w.ndim == 2:
        w = np.broadcast_to(w, (B,) + w.shape)
    if w.ndim != 3 or w.shape[0] != B or w.shape[1] == 0:
        raise ValueError(f"node positions must have shape (N >= 1, 3) or ({B}, N >= 1, 3), got {w.shape}")
    rh = np.broadcast_to(np.asarray(radius_h_m, float), (B, L, H))
    rz = np.broadcast_to(np.asarray(radius_z_m, float), (B, L, H))
    if np.isnan(rh).any() or np.isnan(rz).any() or (rh < 0).any() or (rz < 0).any():
        raise ValueError("margin radii must be >= 0 metres (no NaN)")
    check_heading_mode(heading_mode)
    rotate = heading_mode == "rotate"
    rh2 = rz2 = kin = None
    if v_max_m_s is not None:
        if not (np.isfinite(v_max_m_s) and v_max_m_s >= 0 and np.isfinite(vz_max_m_s) and vz_max_m_s >= 0):
            raise ValueError(f"v_max_m_s and vz_max_m_s must be >= 0, got {v_max_m_s}, {vz_max_m_s}")
        gh, gz = reach_m(H, dt_s, v_max_m_s, vz_max_m_s)
        rh2 = rh[..., :1] + gh  # (B, L, H): the step-1 cylinder grown by the reach
        rz2 = rz[..., :1] + gz
        if turn_rad_s is not None and H > 1:
            kin = _Kinematics(kinematic_sets(H, dt_s, v_max_m_s, turn_rad_s), heading_rad if rotate else 0.0,
                              0.0 if rotate else v_max_m_s * np.arange(H) * dt_s * heading_rad)
    N = w.shape[1]
    if L == 0:
        out = np.full((B, N, H), np.inf)
        return out[0] if single else out
    if prune is None:
        prune = L > 1 and N * L >= PRUNE_MIN_PAIRS
    if prune:
        d2 = np.stack([_nearest_pruned(w[b], u[b], rh[b], rz[b], None if rh2 is None else rh2[b],
                                       None if rz2 is None else rz2[b], kin) for b in range(B)])
    else:
        d2 = _nearest_dense(w, u, rh, rz, rh2, rz2, kin)
    out = np.sqrt(d2)
    return out[0] if single else out


@dataclass(frozen=True, eq=False)
class _Kinematics:
    """The kinematic bound's inputs: `kinematic_sets` (H,) arrays, the heading's rotation (rad, 0:
    "grow") and the "grow" mode's growth v·(k − 1)·dt·heading_rad ((H,) metres, or 0.0)."""

    sets: dict
    rotate_rad: float
    grow_m: np.ndarray | float


def _nearest_dense(w, u, rh, rz, rh2, rz2, kin, block_elems: int = _BLOCK_ELEMS) -> np.ndarray:
    """min over UAVs of the squared worst-case distance, every (node, UAV) pair: (B, N, H). w (B, N, 3),
    u (B, L, H, 3), rh, rz (B, L, H); rh2, rz2 (B, L, H) the reach bound's or None; kin a _Kinematics
    or None (`worst_case_distance_m`); block_elems: distances per block."""
    B, L, H, _ = u.shape
    N = w.shape[1]
    out = np.empty((B, N, H))
    cb = max(1, block_elems // max(1, N * L * H))
    cn = N if N * L * H <= block_elems else max(1, block_elems // (L * H))
    for b0 in range(0, B, cb):
        b1 = min(B, b0 + cb)
        for n0 in range(0, N, cn):
            n1 = min(N, n0 + cn)
            diff = u[b0:b1, None] - w[b0:b1, n0:n1, None, None, :]  # (b, n, L, H, 3)
            rho = np.sqrt(diff[..., 0] ** 2 + diff[..., 1] ** 2)  # (b, n, L, H)
            dh = np.maximum(rho - rh[b0:b1, None], 0.0)
            dz = np.maximum(np.abs(diff[..., 2]) - rz[b0:b1, None], 0.0)
            d2 = dh * dh + dz * dz  # (b, n, L, H)
            if rh2 is not None:
                dh = np.maximum(rho[..., :1] - rh2[b0:b1, None], 0.0)
                dz = np.maximum(np.abs(diff[..., :1, 2]) - rz2[b0:b1, None], 0.0)
                d2 = np.maximum(d2, dh * dh + dz * dz)
            if kin is not None:
                p1, e = _anchor(u[b0:b1])  # (b, L, 3), (b, L, 2)
                q = w[b0:b1, n0:n1, None, :2] - p1[:, None, :, :2]  # (b, n, L, 2)
                x = (q[..., 0] * e[:, None, :, 0] + q[..., 1] * e[:, None, :, 1])[..., None]
                y = np.abs(q[..., 1] * e[:, None, :, 0] - q[..., 0] * e[:, None, :, 1])[..., None]
                dk = _kinematic_core(x, y, kin.sets, kin.rotate_rad)  # (b, n, L, H)
                dh = np.maximum(dk - (rh[b0:b1, None, :, :1] + kin.grow_m), 0.0)
                dz = np.maximum(np.abs(diff[..., :1, 2]) - rz2[b0:b1, None], 0.0)
                d2 = np.maximum(d2, dh * dh + dz * dz)
            out[b0:b1, n0:n1] = np.min(d2, axis=2)
    return out


def _pair_d2(w, f, g, kin_sets, rotate_rad: float) -> np.ndarray:
    """The squared worst-case distance of T (node, UAV) pairs over S steps each, the same arithmetic
    as `_nearest_dense` (so the same bits). w (T, 3) the nodes; f (T, 5 or 7, S) the UAV per step:
    x, y, z, r_h, r_z and, with the reach bound, its r_h, r_z; g (T, 6) the UAV's step 1 x, y, z,
    its heading (2) and r_h,1; kin_sets: `kinematic_sets` arrays and "grow_m" (T, S), or None.
    Returns (T, S)."""
    dx, dy = f[:, 0] - w[:, :1], f[:, 1] - w[:, 1:2]  # (T, S)
    rho = np.sqrt(dx ** 2 + dy ** 2)
    dh = np.maximum(rho - f[:, 3], 0.0)
    dz = np.maximum(np.abs(f[:, 2] - w[:, 2:]) - f[:, 4], 0.0)
    d2 = dh * dh + dz * dz
    if f.shape[1] > 5:
        d1 = g[:, :3] - w  # (T, 3)
        dz1 = np.abs(d1[:, 2:])
        dh = np.maximum(np.sqrt(d1[:, :1] ** 2 + d1[:, 1:2] ** 2) - f[:, 5], 0.0)
        dz = np.maximum(dz1 - f[:, 6], 0.0)
        d2 = np.maximum(d2, dh * dh + dz * dz)
    if kin_sets is not None:
        q = w[:, :2] - g[:, :2]  # (T, 2)
        x = (q[:, 0] * g[:, 3] + q[:, 1] * g[:, 4])[:, None]
        y = np.abs(q[:, 1] * g[:, 3] - q[:, 0] * g[:, 4])[:, None]
        dk = _kinematic_core(x, y, kin_sets, rotate_rad)  # (T, S)
        dh = np.maximum(dk - (g[:, 5:] + kin_sets["grow_m"]), 0.0)
        dz = np.maximum(dz1 - f[:, 6], 0.0)
        d2 = np.maximum(d2, dh * dh + dz * dz)
    return d2


def _nearest_pruned(w, u, rh, rz, rh2, rz2, kin) -> np.ndarray:
    """`_nearest_dense` for one run, w (N, 3), u (L, H, 3), rh, rz, rh2, rz2 (L, H), computing only
    the pairs that can be a node's nearest: (N, H).

    The steps are cut into chunks of S (PRUNE_CHUNK_STEPS). Per (node, chunk, UAV), a lower bound on
    the UAV's squared worst-case distance at every step of the chunk (`_ChunkBounds`); per (node,
    chunk), an upper bound on the nearest: the exact distance of the UAV with the least lower bound,
    its largest over the chunk. A UAV whose lower bound exceeds that is farther than this candidate
    at every step of the chunk, so it is nobody's nearest there and is skipped; the rest are computed
    exactly (`_pair_d2`, in blocks of _BLOCK_ELEMS distances), so the minimum is the dense one's.
    A block of nodes with more than PRUNE_DENSE_SHARE of its pairs left (UAVs bunched in one spot)
    is computed densely, and so is a scene beyond FLOAT32_SAFE_M (the bounds are float32)."""
    N, (L, H) = w.shape[0], u.shape[:2]
    if not max(float(np.abs(w).max()), float(np.abs(u).max())) < FLOAT32_SAFE_M:
        return _nearest_dense(w[None], u[None], rh[None], rz[None], None if rh2 is None else rh2[None],
                              None if rz2 is None else rz2[None], kin)[0]
    S = int(PRUNE_CHUNK_STEPS)
    C = -(-H // S)
    idx = np.minimum(np.arange(C * S), H - 1).reshape(C, S)  # steps of each chunk, the last one repeated
    fields = [u[..., 0], u[..., 1], u[..., 2], rh, rz] + ([] if rh2 is None else [rh2, rz2])
    f = np.stack([a[:, idx] for a in fields], axis=2).reshape(L * C, len(fields), S)  # row l·C + c
    p1, e = _anchor(u) if kin is not None else (u[:, 0], np.zeros((L, 2)))
    g = np.concatenate([p1, e, rh[:, :1]], axis=1)  # (L, 6)
    kc = None
    if kin is not None:
        kc = {name: np.asarray(a, float)[idx] for name, a in kin.sets.items()}  # (C, S)
        kc["grow_m"] = np.broadcast_to(np.asarray(kin.grow_m, float), (H,))[idx]
    bound = _ChunkBounds(f.reshape(L, C, len(fields), S), p1, w)

    def exact(wb, ni, ci, li):  # (T, S) for nodes wb[ni], UAVs li, chunks ci
        return _pair_d2(wb[ni], f[li * C + ci], g[li], None if kc is None else {k: a[ci] for k, a in kc.items()},
                        0.0 if kin is None else kin.rotate_rad)

    out = np.empty((N, H))
    cn = max(1, PRUNE_BLOCK_ELEMS // (L * C))
    per = max(1, _BLOCK_ELEMS // S)
    for n0 in range(0, N, cn):
        wb = w[n0:n0 + cn]
        n = wb.shape[0]
        lb = bound(wb)  # (n, C, L)
        cand = np.argmin(lb, axis=2).ravel()  # (n·C,)
        ni, ci = np.divmod(np.arange(n * C), C)
        best = exact(wb, ni, ci, cand)  # (n·C, S): an upper bound on the nearest
        keep = lb <= best.max(axis=1).reshape(n, C, 1)
        keep[ni, ci, cand] = False  # done
        if np.count_nonzero(keep) > PRUNE_DENSE_SHARE * keep.size:  # UAVs bunched up: little to skip
            out[n0:n0 + n] = _nearest_dense(wb[None], u[None], rh[None], rz[None], None if rh2 is None else rh2[None],
                                            None if rz2 is None else rz2[None], kin, PRUNE_BLOCK_ELEMS)[0]
            continue
        ni, ci, li = np.nonzero(keep)  # ordered by (node, chunk)
        grp = ni * C + ci
        for t0 in range(0, grp.size, per):
            sl = slice(t0, t0 + per)
            gs = grp[sl]
            start = np.flatnonzero(np.r_[True, gs[1:] != gs[:-1]])
            gu = gs[start]
            best[gu] = np.minimum(best[gu], np.minimum.reduceat(exact(wb, ni[sl], ci[sl], li[sl]), start, axis=0))
        out[n0:n0 + n] = best.reshape(n, C * S)[:, :H]
    return out


class _ChunkBounds:
    """Per (node, chunk, UAV), a lower bound on the UAV's squared worst-case distance at every step
    of the chunk (`_nearest_pruned`). The cylinder's: the node's horizontal distance to the centre of
    the chunk's bounding box less the path's largest distance R from that centre and the chunk's
    largest r_h (triangle inequality), and its vertical distance to the box less the largest r_z;
    with the reach bound, also the grown step-1 cylinder's at the chunk's largest r_h, r_z (computed
    as `_pair_d2` does). The kinematic bound only adds to a distance, so leaving it out keeps this a
    lower bound. Computed in float32 (half the memory traffic of the costliest pass), every distance
    lowered by BOUND_SLACK × the scene's scale (1 m + its largest coordinate and r_h), some 100 times
    float32's rounding over these few operations, so it stays below the float64 distances
    (tests/covert/test_adaptive.py). f (L, C, 5 or 7, S) as `_pair_d2`'s, p1 (L, 3) the step-1
    positions, w the nodes."""

    def __init__(self, f, p1, w):
        lo, hi = f[:, :, :3].min(axis=3), f[:, :, :3].max(axis=3)  # (L, C, 3) the chunk's bounding box
        ctr = (lo[..., :2] + hi[..., :2]) / 2
        reach = np.sqrt((f[:, :, 0] - ctr[..., :1]) ** 2 + (f[:, :, 1] - ctr[..., 1:]) ** 2).max(axis=2)  # (L, C)
        top = f.max(axis=3)  # (L, C, F) the largest radii
        scale = 1.0 + max(float(np.abs(w).max()), float(np.abs(f[:, :, :3]).max())) + float(top[..., 3].max())
        slack = BOUND_SLACK * scale

        def less(r):  # what a distance is lowered by, (C, L) float32: a radius past float32's range stays past any distance
            return np.minimum(r.T + slack, np.finfo(np.float32).max).astype(np.float32)

        self.shrink = less(reach + top[..., 3])
        self.cx, self.cy = ctr[..., 0].T.astype(np.float32), ctr[..., 1].T.astype(np.float32)
        self.zlo, self.zhi = lo[..., 2].T.astype(np.float32), hi[..., 2].T.astype(np.float32)
        self.rz = less(top[..., 4])
        self.reach = f.shape[2] > 5
        self.p1 = p1.astype(np.float32)
        if self.reach:
            self.rh2, self.rz2 = less(top[..., 5]), less(top[..., 6])

    def __call__(self, wb) -> np.ndarray:
        """(n, C, L) squared metres (float32) for nodes wb (n, 3) (in place: a few passes over one block)."""
        wb = wb.astype(np.float32)
        lb = wb[:, None, None, 0] - self.cx  # (n, C, L)
        t = wb[:, None, None, 1] - self.cy
        lb *= lb
        t *= t
        lb += t
        np.sqrt(lb, out=lb)
        lb -= self.shrink
        np.maximum(lb, 0.0, out=lb)
        lb *= lb  # the horizontal part
        wz = wb[:, None, None, 2]
        np.subtract(self.zlo, wz, out=t)
        np.maximum(t, wz - self.zhi, out=t)
        t -= self.rz
        np.maximum(t, 0.0, out=t)
        t *= t
        lb += t
        if self.reach:
            d1 = self.p1[None] - wb[:, None]  # (n, L, 3)
            np.subtract(np.sqrt(d1[..., 0] ** 2 + d1[..., 1] ** 2)[:, None], self.rh2, out=t)
            np.maximum(t, 0.0, out=t)
            t *= t
            t2 = np.abs(d1[..., 2])[:, None] - self.rz2
            np.maximum(t2, 0.0, out=t2)
            t2 *= t2
            t += t2
            np.maximum(lb, t, out=lb)
        return lb
