"""The graph Koopman autoencoder for any L (predict.gkae.NodeGKAE) behind the predictor interface,
and its training on a mixture of swarms and vehicles that do not flock.

Inputs (always 3-D, so one model serves the 2-D and the 3-D swarm: in 2-D every UAV flies at
one altitude and z velocity 0, which the 3-D model sees as such):
  x (B, L, 45): the node features of predict.features.node_features over 8 ticks without the
    latest position (velocity, then the older ticks' offsets and velocities): translation-invariant;
  a (B, L, L): edges within EDGE_RADIUS_M (r_att) at t;
  r (B, L, L, 3): relative positions p_j − p_i / EDGE_SCALE_M.
Output: the scaled correction to constant velocity (predict.features), k = 0..H.

Training (`train_any`): end to end on the forecast error over the horizon (the k = 0 term is the
graph autoencoder's reconstruction), Adam with cosine decay, a random rotation about z per
sample (an exact symmetry of every family), batches of one L each. The data mixture
(`MIX`, documented in predict/checkpoints/README.md) and the validation score (the mean over
validation sets of ε_mean ÷ constant velocity's) are below; the weights kept are the best on it.
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from predict.base import BatchPredictor, check_hist
from predict.features import Normaliser, adjacency, base_forecast, node_features, rotate_xy
from predict.gkae import NodeGKAE, NodeGkaeConfig
from predict.metrics import eps_by_step_m2, whole_second_steps

WINDOW_STEPS = 8
EDGE_RADIUS_M = 500.0
EDGE_SCALE_M = 500.0
KIND = "gkae_node"
K_LR_SCALE = 0.05  # learning rate of the Koopman blocks relative to the rest (see train_any)


def features(hist_p, hist_v) -> np.ndarray:
    """(B, W, L, 3) -> (B, L, 45) raw translation-invariant node features."""
    return node_features(hist_p, hist_v, 3, WINDOW_STEPS, True)[..., 3:]


def graph_inputs(hist_p, hist_v, norm: Normaliser):
    p = hist_p[:, -1]
    x = torch.from_numpy(norm.norm(features(hist_p, hist_v)))
    a = torch.from_numpy(adjacency(hist_p, 3, EDGE_RADIUS_M))
    r = torch.from_numpy(((p[:, None, :, :] - p[:, :, None, :]) / EDGE_SCALE_M).astype(np.float32))
    return x, a, r


class AnyLGkaePredictor(BatchPredictor):
    """A trained NodeGKAE: predict_batch (B, W, L, 3) -> (B, L, H, 3) for any L >= 1, dims 2 | 3."""

    def __init__(self, method: str, model: NodeGKAE, norm: Normaliser, dims: int, horizon_steps: int,
                 dt_s: float, val_rmse_by_step=None, info: dict | None = None) -> None:
        self.window_steps = WINDOW_STEPS
        super().__init__()
        self.method = self.name = method
        self.model = model.eval()
        self.norm, self.dims = norm, int(dims)
        self.n_uavs = None  # any L
        self.horizon_steps, self.dt_s = int(horizon_steps), float(dt_s)
        self.val_rmse_by_step = None if val_rmse_by_step is None else np.asarray(val_rmse_by_step, float)
        self.info = info or {}
        self.params = int(sum(p.numel() for p in model.parameters()))
        self.epochs = int(self.info.get("epochs", 0) or 0)
        self.fallbacks = 0

    def model_outputs(self, inputs, horizon_steps: int, steps=None):
        if steps is None:  # 1..H: every step but k = 0
            return self.model(*inputs, int(horizon_steps))[:, 1:]
        steps = np.asarray(steps)
        return self.model(*inputs, int(steps.max()), steps=steps)

    def assemble(self, hist_p, hist_v, y: np.ndarray, horizon_steps: int) -> np.ndarray:
        base = base_forecast(hist_p, hist_v, horizon_steps, float(self.dt_s or 0.1), True)[:, :, 1:]
        s = self.norm.res_std[1:horizon_steps + 1][None, None, :, None]
        base += s * np.swapaxes(y, 1, 2)
        if self.dims == 2:
            base[..., 2] = hist_p[:, -1, :, None, 2]  # altitude is fixed in 2D
        return base

    def predict_batch(self, hist_p, hist_v, horizon_steps: int = 100) -> np.ndarray:
        hist_p, hist_v = check_hist(hist_p, hist_v)
        if not 1 <= horizon_steps <= self.horizon_steps:
            raise ValueError(f"horizon_steps must be in 1..{self.horizon_steps} for {self.name}, got {horizon_steps}")
        if hist_p.shape[2] == 0:
            return np.zeros((hist_p.shape[0], 0, horizon_steps, 3))
        with torch.no_grad():
            y = self.model_outputs(graph_inputs(hist_p, hist_v, self.norm), horizon_steps).numpy()
        return self.assemble(hist_p, hist_v, y, horizon_steps)

    def spread_batch(self, hist_p, hist_v, horizon_steps: int = 100) -> np.ndarray:
        B, L = np.shape(hist_p)[0], np.shape(hist_p)[2]
        s = self.norm.res_std[1:horizon_steps + 1] if self.val_rmse_by_step is None else self.val_rmse_by_step[:horizon_steps]
        return np.broadcast_to(np.asarray(s, float), (B, L, horizon_steps)).copy()


# ------------------------------------------------------------------------------- training data

# The training mixture: (family, L range, share of the runs). The swarm also draws V_max from
# SWARM_SPEEDS_M_S and 2-D / 3-D half and half. figure_eights is held out: never trained on.
MIX = (("swarm", (1, 16), 0.70), ("circles", (1, 8), 0.075), ("waypoints", (1, 8), 0.075),
       ("loiter", (1, 8), 0.075), ("near_hover", (1, 8), 0.075))
# The same families with more weight on small L (a second swarm entry at L = 1..3): the L = 2 row
# of Table IV was the one above 0.3x cv; used for the fine-tune of the shipped file (mix="small_l").
MIX_SMALL_L = (("swarm", (1, 16), 0.55), ("swarm", (1, 3), 0.15), ("circles", (1, 8), 0.075),
               ("waypoints", (1, 8), 0.075), ("loiter", (1, 8), 0.075), ("near_hover", (1, 8), 0.075))
# More still at L = 2..3 (the second fine-tune: L = 2 was 0.33x cv after the first), mix="l2".
MIX_L2 = (("swarm", (1, 16), 0.45), ("swarm", (2, 3), 0.25), ("circles", (1, 8), 0.075),
          ("waypoints", (1, 8), 0.075), ("loiter", (1, 8), 0.075), ("near_hover", (1, 8), 0.075))
# MIX_L2 made the model swarm-minded at small L (circles, loiter at L = 2 got worse): the same with
# the trained families at L = 2..3 too, mix="l2f" (the third fine-tune).
MIX_L2F = (("swarm", (1, 16), 0.40), ("swarm", (2, 3), 0.15), ("circles", (1, 8), 0.075),
           ("waypoints", (1, 8), 0.075), ("loiter", (1, 8), 0.075), ("near_hover", (1, 8), 0.075),
           ("circles", (2, 3), 0.05), ("waypoints", (2, 3), 0.05), ("loiter", (2, 3), 0.05))
MIXES = {"default": MIX, "small_l": MIX_SMALL_L, "l2": MIX_L2, "l2f": MIX_L2F}
HELD_OUT_FAMILIES = ("figure_eights",)
SWARM_SPEEDS_M_S = (10.0, 30.0)
_GROUP_RUNS = 32  # runs per (family, L, speed, dims) group


def mixture_sets(n_runs: int, sigma_m: float, horizon_steps: int, windows_per_run: int, seed: int = 0,
                 split: str = "train", mix=MIX) -> list:
    """EvalSets of the mixture `mix` (MIX unless given): groups of _GROUP_RUNS runs, each one
    family, L, speed and dims."""
    if any(m[0] in HELD_OUT_FAMILIES for m in mix):
        raise ValueError(f"the mixture must not hold the held-out families {HELD_OUT_FAMILIES}")
    from link.swarm import SwarmConfig
    from predict.data import SEED_STRIDE, family_seeds, make_eval_set, make_family_set, split_seeds
    rng = np.random.default_rng([seed, 4242, 0 if split == "train" else 1])
    sets: list = []
    used: dict[str, int] = {}
    n_groups = max(1, n_runs // _GROUP_RUNS)
    shares = np.array([m[2] for m in mix])
    fam_idx = rng.choice(len(mix), size=n_groups, p=shares / shares.sum())
    for fi in fam_idx:
        fam, (l_lo, l_hi), _ = mix[fi]
        L = int(rng.integers(l_lo, l_hi + 1))
        dims = int(rng.choice([2, 3]))
        off = used.get(fam, 0)
        used[fam] = off + _GROUP_RUNS
        if fam == "swarm":
            v = float(rng.uniform(*SWARM_SPEEDS_M_S))
            seeds = split_seeds(split, off + _GROUP_RUNS, seed)[off:]
            if off + _GROUP_RUNS > SEED_STRIDE:
                raise ValueError("too many swarm runs for one seed block")
            es = make_eval_set(SwarmConfig(n_uavs=L, dims=dims, v_max_m_s=v), seeds, sigma_m, horizon_steps,
                               WINDOW_STEPS, windows_per_run=windows_per_run)
        else:
            es = make_family_set(fam, family_seeds(split, _GROUP_RUNS, off + seed * 50_000), L, dims, sigma_m,
                                 horizon_steps, WINDOW_STEPS, windows_per_run=windows_per_run)
        es.meta.update(family=fam, n_uavs=L, dims=dims)
        sets.append(es)
    return sets


def validation_sets(sigma_m: float, horizon_steps: int, runs: int = 64, swarm_uavs=(4, 10),
                    families: bool = True, family_uavs=(4,)) -> dict:
    """Named validation sets (validation seeds only): the swarm at L in `swarm_uavs` (4 and 10),
    and (families) the trained families at L = 4 ("circles", ...) and the other L in
    `family_uavs` (circles and waypoints, "circles_L2", ...)."""
    from link.swarm import SwarmConfig
    from predict.data import family_seeds, make_eval_set, make_family_set, split_seeds
    out = {f"swarm_L{L}": make_eval_set(SwarmConfig(n_uavs=L), split_seeds("val", runs), sigma_m, horizon_steps,
                                         WINDOW_STEPS) for L in swarm_uavs}
    for fam in ("circles", "waypoints", "near_hover") if families else ():
        out[fam] = make_family_set(fam, family_seeds("val", runs // 2), 4, 3, sigma_m, horizon_steps, WINDOW_STEPS)
    for L in [L for L in family_uavs if L != 4] if families else ():
        for fam in ("circles", "waypoints"):
            out[f"{fam}_L{L}"] = make_family_set(fam, family_seeds("val", runs // 2, 500), L, 3, sigma_m, horizon_steps,
                                                 WINDOW_STEPS)
    return out


def _targets(es, horizon_steps: int, dt: float) -> np.ndarray:
    base = base_forecast(es.hist_p, es.hist_v, horizon_steps, dt, True)
    truth = np.concatenate([es.true_p0[:, :, None], es.future_p], 2)
    return (truth - base).astype(np.float32)  # (N, L, H+1, 3)


def train_any(method: str = "gkae", minutes: float = 30.0, epochs: int = 1000, seed: int = 0,
              train_runs: int = 3000, windows_per_run: int = 8, sigma_m: float = 5.0, horizon_steps: int = 100,
              nodes_per_batch: int = 512, lr: float = 2e-3, sizes: dict | None = None, val_runs: int = 64,
              progress: bool = True, log=print, data_cache=None, init_from=None, mix: str = "default",
              val_swarm_uavs=(4, 10), select_exclude=(), select_weights=None, val_family_uavs=(4,)) -> dict:
    """Train the any-L GKAE; return its checkpoint dict (predict.checkpoint). Stops at `epochs` or
    `minutes` (data generation included). data_cache: a pickle file for the simulated and
    tracked data of these arguments (written when missing, read when present; the data are a
    function of the arguments, so this only saves the simulation time on a rerun).
    init_from: an any-L checkpoint (path) to fine-tune: its model config, weights and feature
    normalisation are kept (the weights are only valid with the statistics they were trained
    on), and its validation score before any step is the one to beat (epoch 0), so the weights
    returned are never worse than the start on validation. mix: a key of MIXES. val_swarm_uavs:
    the L of the swarm validation sets; select_exclude: validation sets left out of the selection
    score (still logged), e.g. ("near_hover",), whose ratio to cv is noisy (cv ~ 190 m²);
    select_weights: {validation set: weight} in that score (a weighted mean; 1 for the others);
    val_family_uavs: L of the family validation sets (circles, waypoints) besides 4."""
    from predict.checkpoint import FORMAT_VERSION, read_checkpoint
    if minutes <= 0 or epochs < 1:
        raise ValueError(f"minutes must be > 0 and epochs >= 1, got {minutes} and {epochs}")
    if mix not in MIXES:
        raise ValueError(f"mix must be one of {sorted(MIXES)}, got {mix!r}")
    init = None
    if init_from is not None:
        init = read_checkpoint(init_from)
        if init.get("model_kind") != KIND or int(init.get("horizon_steps", -1)) != horizon_steps:
            raise ValueError(f"init_from {init_from} is not an any-L GKAE checkpoint ({KIND}) with horizon "
                             f"{horizon_steps}; expected e.g. predict/checkpoints/gkae_any.pt")
    mix_t = MIXES[mix]
    t_start = time.monotonic()
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    dt, H = 0.1, horizon_steps
    key = (train_runs, windows_per_run, sigma_m, H, seed, val_runs, mix_t, SWARM_SPEEDS_M_S, _GROUP_RUNS)  # val sets missing from a cache are made below
    cached = None
    if data_cache is not None:
        import pickle
        from pathlib import Path
        if Path(data_cache).is_file():
            with open(data_cache, "rb") as fin:
                cached = pickle.load(fin)
            if cached.get("key") != key:
                raise ValueError(f"data cache {data_cache} was made for other arguments; delete it")
    if cached is None:
        sets = mixture_sets(train_runs, sigma_m, H, windows_per_run, seed, "train", mix_t)
        val = validation_sets(sigma_m, H, val_runs, val_swarm_uavs, family_uavs=val_family_uavs)
        if data_cache is not None:
            with open(data_cache, "wb") as fout:
                pickle.dump({"key": key, "sets": sets, "val": val}, fout)
    else:
        sets, val = cached["sets"], cached["val"]
    missing = [L for L in val_swarm_uavs if f"swarm_L{L}" not in val]  # a cache made for other val L
    val.update(validation_sets(sigma_m, H, val_runs, missing, families=False) if missing else {})
    missing_f = [L for L in val_family_uavs if L != 4 and f"circles_L{L}" not in val]
    val.update({k: v for k, v in validation_sets(sigma_m, H, val_runs, (), family_uavs=missing_f).items()
                if k.endswith(tuple(f"_L{L}" for L in missing_f))} if missing_f else {})
    val = {k: v for k, v in val.items() if not k.startswith("swarm_L") or int(k[7:]) in val_swarm_uavs}
    sel_w = dict(select_weights or {})
    if "swarm_L4" not in val or any(k not in val for k in select_exclude):
        raise ValueError(f"val_swarm_uavs must hold 4 and select_exclude name validation sets ({sorted(val)})")
    if any(k not in val for k in sel_w):
        raise ValueError(f"select_weights name validation sets ({sorted(val)}), got {sorted(sel_w)}")
    if any(not w > 0 for w in sel_w.values()):
        raise ValueError(f"select_weights must be > 0, got {sel_w}")
    log(f"data: {len(sets)} groups, {sum(len(s) * s.hist_p.shape[2] for s in sets)} node windows, "
        f"{time.monotonic() - t_start:.0f} s")
    feats = np.concatenate([features(s.hist_p, s.hist_v).reshape(-1, 45) for s in sets])
    res = np.concatenate([_targets(s, H, dt).reshape(-1, H + 1, 3) for s in sets])
    if init is None:
        norm = Normaliser.fit(feats[:, None], res[:, None], isotropic_dims=3)
        cfg = NodeGkaeConfig(**(sizes or {}))
    else:
        norm = Normaliser.from_state(init["normalisation"])
        cfg = NodeGkaeConfig(**dict(init["model_config"]))
    del feats, res
    model = NodeGKAE(cfg)
    if init is not None:
        model.load_state_dict(init["state_dict"])
    pred = AnyLGkaePredictor(method, model, norm, 3, H, dt)
    s_k = norm.res_std.astype(np.float32)
    groups = []
    for s in sets:
        x, a, r = graph_inputs(s.hist_p, s.hist_v, norm)
        y = torch.from_numpy(_targets(s, H, dt) / s_k[None, None, :, None])
        groups.append((x, a, r, y))
    del sets
    w_step = torch.from_numpy(s_k / s_k[1:].mean())
    cv = {k: eps_by_step_m2(base_forecast(v.hist_p, v.hist_v, H, dt, True)[:, :, 1:], v.future_p, 3) for k, v in val.items()}
    cv_mean = {k: float(e[:, whole_second_steps(H, dt)].mean()) for k, e in cv.items()}
    best: dict[str, Any] = {"score": float("inf"), "state": None, "eps": None, "rmse": None}

    def evaluate():
        model.eval()
        out, sq = {}, []
        for k, v in val.items():
            e = eps_by_step_m2(pred.predict_batch(v.hist_p, v.hist_v, H), v.future_p, 3)
            out[k] = float(e[:, whole_second_steps(H, dt)].mean())
            if k.startswith("swarm"):
                sq.append(e.mean(0))
        model.train()
        keys = [k for k in out if k not in select_exclude]
        w = np.array([sel_w.get(k, 1.0) for k in keys])
        score = float(np.sum(w * np.array([out[k] / cv_mean[k] for k in keys])) / w.sum())
        if score < best["score"]:
            best.update(score=score, state={k: v.detach().clone() for k, v in model.state_dict().items()},
                        eps=out, rmse=np.sqrt(np.mean(sq, 0)))
        return score, out

    # The Koopman blocks act 100 times in a row: at the MLPs' learning rate they overshoot and the
    # model collapses to the zero correction (seen in training); they learn at K_LR_SCALE x lr.
    k_params = [p for n, p in model.named_parameters() if n.startswith("K_")]
    other = [p for n, p in model.named_parameters() if not n.startswith("K_")]
    opt = torch.optim.Adam([{"params": other, "lr": lr, "scale": 1.0}, {"params": k_params, "lr": lr * K_LR_SCALE,
                                                                       "scale": K_LR_SCALE}])
    if init is not None:
        score0, out0 = evaluate()  # epoch 0: the weights to beat
        if progress:
            log(f"epoch 0 (init_from {init_from}) val x cv {score0:.3f} " + " ".join(f"{k} {v:.0f}" for k, v in out0.items()))
    secs = max(1.0, minutes * 60.0 - (time.monotonic() - t_start) - 5.0)
    t0, ep, stride = time.monotonic(), 0, 5
    g_rot = torch.Generator().manual_seed(seed + 99)
    while ep < epochs and time.monotonic() - t0 < secs:
        order = []
        for gi, (x, *_rest) in enumerate(groups):
            n, L = x.shape[0], x.shape[1]
            bs = max(8, nodes_per_batch // L)
            perm = rng.permutation(n)
            order += [(gi, perm[i:i + bs]) for i in range(0, n, bs)]
        rng.shuffle(order)
        for gi, idx in order:
            frac = min(1.0, (time.monotonic() - t0) / secs)
            for g in opt.param_groups:
                g["lr"] = g["scale"] * lr * (0.03 + 0.97 * 0.5 * (1 + np.cos(np.pi * frac)))
            x, a, r, y = (t[torch.from_numpy(idx)] for t in groups[gi])
            steps = np.concatenate([[0], np.arange(1 + rng.integers(stride), H + 1, stride)])
            th = torch.rand(x.shape[0], generator=g_rot) * (2 * np.pi)
            c, s = torch.cos(th), torch.sin(th)
            x = rotate_xy(x, c[:, None], s[:, None], 3)
            r = rotate_xy(r, c[:, None, None], s[:, None, None], 3)
            tgt = rotate_xy(y[:, :, steps], c[:, None, None], s[:, None, None], 3).transpose(1, 2)  # (b, S, L, 3)
            out = model(x, a, r, int(steps.max()), steps=torch.as_tensor(steps))
            loss = torch.mean(((out - tgt) * w_step[steps][None, :, None, None]) ** 2)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            if time.monotonic() - t0 > secs:
                break
        ep += 1
        score, out = evaluate()
        if progress:
            log(f"epoch {ep} {time.monotonic() - t_start:.0f} s loss {loss.item():.4f} val x cv {score:.3f} "
                + " ".join(f"{k} {v:.0f}" for k, v in out.items()))
    if best["state"] is None:
        evaluate()
    model.load_state_dict(best["state"])
    return {
        "format_version": FORMAT_VERSION, "method": method, "model_kind": KIND, "model_config": cfg.to_dict(),
        "state_dict": model.state_dict(), "normalisation": norm.to_state(),
        "data": {"dims": "any", "n_uavs": "any", "sigma_m": float(sigma_m), "seed": int(seed),
                 "mix": [list(m[:1]) + [list(m[1]), m[2]] for m in mix_t], "swarm_speeds_m_s": list(SWARM_SPEEDS_M_S),
                 "held_out_families": list(HELD_OUT_FAMILIES), "train_runs": int(train_runs),
                 "windows_per_run": int(windows_per_run), "window_steps": WINDOW_STEPS, "t0_range_s": [5.0, 50.0],
                 "tracker": "tracking.batch.track_runs", "val_swarm_uavs": [int(L) for L in val_swarm_uavs],
                 "select_exclude": list(select_exclude), "select_weights": sel_w,
                 "val_family_uavs": [int(L) for L in val_family_uavs], "n_train_groups": len(groups),
                 "n_train_node_windows": int(sum(g[0].shape[0] * g[0].shape[1] for g in groups))},
        "horizon_steps": int(H), "dt_s": float(dt), "epochs": int(ep), "epochs_by_phase": [0, 0, int(ep)],
        "best_val_eps_m2": float(best["eps"]["swarm_L4"]), "best_val": best["eps"],
        "best_val_score_x_cv": float(best["score"]),
        "init_from": None if init is None else {"path": str(init_from), "epochs": int(init.get("epochs", 0) or 0),
                                                 "best_val_score_x_cv": init.get("best_val_score_x_cv")},
        "val_rmse_by_step": torch.as_tensor(best["rmse"], dtype=torch.float32),
        "train_seconds": float(time.monotonic() - t_start),
        "params": int(sum(p.numel() for p in model.parameters())),
        "features": {"translation_invariant": True, "augment": "rotation about z"},
        "training": {"minutes": float(minutes), "epochs_asked": int(epochs), "nodes_per_batch": nodes_per_batch,
                     "lr": lr, "k_lr_scale": K_LR_SCALE, "phases": [0.0, 0.0, 1.0], "end_to_end": True},
    }


def load_any(ckpt: dict, path, dims: int | None) -> AnyLGkaePredictor:
    """Rebuild an any-L checkpoint (already read and validated by predict.checkpoint)."""
    model = NodeGKAE(NodeGkaeConfig(**dict(ckpt["model_config"])))
    model.load_state_dict(ckpt["state_dict"])
    norm = Normaliser.from_state(ckpt["normalisation"])
    info = {k: ckpt.get(k) for k in ("epochs", "epochs_by_phase", "best_val_eps_m2", "train_seconds", "data",
                                     "features", "best_val")}
    return AnyLGkaePredictor(ckpt["method"], model, norm, 3 if dims is None else int(dims), int(ckpt["horizon_steps"]),
                             float(ckpt["dt_s"]), ckpt.get("val_rmse_by_step"), info)
