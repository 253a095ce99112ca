"""Training any learned predictor on tracked swarm data, to a checkpoint that rebuilds it.

The default `gkae` is the any-L model (predict.gkae_any.train_any: its own data mixture of L,
speeds, 2D/3D and path families; `dims`, `n_uavs`, `swarm_cfg` and `augment` do not apply).
Fixed-L GKAE methods (gkae_l4, gkae_paper, gkae_positions) train in the paper's two steps, then
end to end (our addition, documented):
  1. graph autoencoder (L_grec): SAGE encoder + graph decoder reconstruct each node's true
     position at t (as a scaled correction to its tracked position) from the graph at t;
  2. KAE on the frozen graph embeddings: L_rec + L_pred, α1 = α2 = 1, over τ = `tau` ticks,
     h_G(t+Δt) being the embeddings of the tracked graphs at t + Δt;
  3. end-to-end fine-tuning of every part on the forecast error over the whole horizon (m²).
Epochs and minutes are split 10% / 20% / 70% over the three phases. Recurrent baselines train
directly on the forecast error with the same data, batch size and budget. The model kept is the
one with the lowest validation ε_mean (whole-second steps, m²). Adam throughout.
"""
from __future__ import annotations

import time
from dataclasses import asdict
from typing import Any

import numpy as np
import torch

from link.swarm import SwarmConfig
from predict.baselines import RecurrentConfig
from predict.checkpoint import FORMAT_VERSION
from predict.data import make_eval_set, split_seeds
from predict.features import Normaliser, base_forecast, node_features
from predict.gkae import GkaeConfig
from predict.learned import RECIPES, WINDOW_STEPS, LearnedPredictor, build_model, n_params
from predict.metrics import eps_by_step_m2, whole_second_steps

PHASES = (0.1, 0.2, 0.7)


def _model_config(method, n_uavs, dims, in_features, horizon_steps) -> tuple[str, dict]:
    r = RECIPES[method]
    if r["kind"] == "gkae":
        return "gkae", GkaeConfig(n_uavs=n_uavs, in_features=in_features, out_dims=dims, **r["sizes"]).to_dict()
    return r["kind"], RecurrentConfig(kind=r["kind"], n_uavs=n_uavs, in_features=n_uavs * 2 * dims,
                                      out_dims=dims, horizon_steps=horizon_steps).to_dict()


def _val_eps(pred: LearnedPredictor, val) -> tuple[float, np.ndarray]:
    """Validation ε_mean (m², whole-second steps) and RMS error per step (m)."""
    p = pred.predict_batch(val.hist_p, val.hist_v, pred.horizon_steps)
    e = eps_by_step_m2(p, val.future_p, pred.dims)
    steps = whole_second_steps(e.shape[1], pred.dt_s if pred.dt_s is not None else 0.1)
    return float(np.asarray(e)[:, steps].mean()), np.sqrt(e.mean(0))


class _Augmenter:
    """Random rotation about z (per sample) and random UAV order (per batch) of normalised inputs
    and scaled targets; valid because features are d-vector groups with isotropic x, y scaling."""

    def __init__(self, d: int, n_uavs: int, seed: int) -> None:
        self.d, self.L = d, n_uavs
        self.g = torch.Generator().manual_seed(seed + 12345)

    def __call__(self, inputs, y, layout: str):
        from predict.features import rotate_xy
        b = inputs[0].shape[0]
        th = torch.rand(b, generator=self.g) * (2 * np.pi)
        c, s = torch.cos(th), torch.sin(th)
        perm = torch.randperm(self.L, generator=self.g)
        d = self.d
        if layout == "gkae":  # x (b, L, F), a (b, L, L); y (b, L, ..., d)
            x, a = inputs
            x = rotate_xy(x, c[:, None], s[:, None], d)[:, perm]
            a = a[:, perm][:, :, perm]
            inputs = (x, a)
        elif layout == "gkae_seq":  # x (b, T, L, F), a (b, T, L, L)
            x, a = inputs
            x = rotate_xy(x, c[:, None, None], s[:, None, None], d)[:, :, perm]
            inputs = (x, a[:, :, perm][:, :, :, perm])
        else:  # recurrent: x (b, W, L·2d)
            (x,) = inputs
            x = rotate_xy(x, c[:, None], s[:, None], d)
            x = x.unflatten(-1, (self.L, 2 * d))[:, :, perm].flatten(-2)
            inputs = (x,)
        if y is not None:
            shape = (b,) + (1,) * (y.dim() - 2)
            y = rotate_xy(y, c.view(shape), s.view(shape), d)[:, perm]
        return inputs, y


class _Budget:
    def __init__(self, seconds: float, epochs: int) -> None:
        self.t_end, self.epochs = time.monotonic() + seconds, max(1, int(epochs))

    def more(self, done: int) -> bool:
        return done < self.epochs and time.monotonic() < self.t_end


def train(method: str, dims: int = 3, n_uavs: int = 4, sigma_m: float = 5.0, minutes: float = 5.0,
          epochs: int = 400, seed: int = 0, train_runs: int = 4000, windows_per_run: int = 8,
          val_runs: int = 400, horizon_steps: int = 100, batch_size: int = 256, lr: float = 2e-3,
          tau: int = 10, progress: bool = True, swarm_cfg: SwarmConfig | None = None, logs=(),
          augment: bool = False) -> dict:
    """Train `method`; return the checkpoint dict (see predict.checkpoint). Stops at `epochs` or
    `minutes` (data generation included), whichever comes first. `logs`: recorded CU logs (MCAP
    with /tracks and /truth) whose windows are added to the simulated training set.
    augment: centroid-relative features and, per batch, a random rotation about z and a random
    UAV order (exact symmetries of the swarm dynamics), in every phase."""
    if method not in RECIPES:
        raise ValueError(f"unknown method {method!r}; expected one of {', '.join(RECIPES)}")
    if RECIPES[method]["kind"] == "gkae_node":  # the any-L GKAE: its own mixture of L, dims and families
        from predict.gkae_any import train_any
        if logs:
            raise ValueError(f"{method} does not train from logs yet; use gkae_l4 (fixed L) for --from-log")
        return train_any(method, minutes=minutes, epochs=epochs, seed=seed, train_runs=train_runs,
                         windows_per_run=windows_per_run, sigma_m=sigma_m, horizon_steps=horizon_steps,
                         nodes_per_batch=2 * batch_size, lr=lr, val_runs=val_runs, progress=progress)
    if dims not in (2, 3):
        raise ValueError(f"dims must be 2 or 3, got {dims}")
    if minutes <= 0 or epochs < 1:
        raise ValueError(f"minutes must be > 0 and epochs >= 1, got {minutes} and {epochs}")
    t_start = time.monotonic()
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    cfg = swarm_cfg or SwarmConfig(n_uavs=n_uavs, dims=dims)
    if cfg.n_uavs != n_uavs or cfg.dims != dims:
        raise ValueError("swarm_cfg must agree with n_uavs and dims")
    r = RECIPES[method]
    is_gkae = r["kind"] == "gkae"
    tr_seeds, va_seeds = split_seeds("train", train_runs, seed), split_seeds("val", val_runs, seed)
    train_set = make_eval_set(cfg, tr_seeds, sigma_m, horizon_steps, WINDOW_STEPS, windows_per_run=windows_per_run,
                              track_future_steps=tau if is_gkae else 0, progress=progress)
    for log in logs:
        from predict.logdata import concat_sets, eval_set_from_log
        extra = eval_set_from_log(log, dims, horizon_steps, WINDOW_STEPS, track_future_steps=tau if is_gkae else 0)
        if extra.hist_p.shape[2] != n_uavs:
            raise ValueError(f"log {log} has {extra.hist_p.shape[2]} UAVs, training is for L={n_uavs}")
        train_set = concat_sets(train_set, extra)
    val_set = make_eval_set(cfg, va_seeds, sigma_m, horizon_steps, WINDOW_STEPS)
    dt = cfg.dt_s
    # --- normalisation from the training set only
    feats = node_features(train_set.hist_p, train_set.hist_v, dims, r["feat_steps"], r["use_velocity"], augment)
    base = base_forecast(train_set.hist_p, train_set.hist_v, horizon_steps, dt, r["use_velocity"])
    truth = np.concatenate([train_set.true_p0[:, :, None], train_set.future_p], 2)  # (N, L, H+1, 3)
    residual = (truth - base)[..., :dims]
    norm = Normaliser.fit(feats, residual, isotropic_dims=dims if augment else 0)
    del base, truth
    kind, mcfg = _model_config(method, n_uavs, dims, feats.shape[-1], horizon_steps)
    model: Any = build_model(kind, mcfg)  # a GKAE or a recurrent model: its own submodules
    pred = LearnedPredictor(method, model, norm, dims, n_uavs, horizon_steps, dt)
    pred.centroid = augment
    aug = _Augmenter(dims, n_uavs, seed) if augment else None
    # tensors for the end-to-end loss: y target = residual / s_k, k = 0..H
    s = norm.res_std.astype(np.float32)
    y_all = torch.from_numpy((residual / s[None, None, :, None]).astype(np.float32))  # (N, L, H+1, d)
    del residual
    inputs_all = pred.inputs(train_set.hist_p, train_set.hist_v)
    w_step = torch.from_numpy(s / s[1:].mean())  # loss in (m / mean s)²: weights steps like the metric
    N = y_all.shape[0]
    remaining = minutes * 60.0 - (time.monotonic() - t_start)
    fr = PHASES if is_gkae else (0.0, 0.0, 1.0)
    ep_by_phase = [0, 0, 0]
    best: dict[str, Any] = {"eps": float("inf"), "state": None, "rmse": None}
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=int(sum(max(1, round(f * epochs)) if f else 0 for f in fr)), desc=f"train {method}", unit="ep")

    def batches():
        perm = rng.permutation(N)
        for i in range(0, N - batch_size + 1 if N >= batch_size else 1, batch_size):
            yield torch.from_numpy(perm[i:i + batch_size])

    def evaluate():
        model.eval()
        eps, rmse = _val_eps(pred, val_set)
        model.train()
        if eps < best["eps"]:
            best.update(eps=eps, state={k: v.detach().clone() for k, v in model.state_dict().items()}, rmse=rmse)
        return eps

    model.train()
    # --- phase 1: graph autoencoder (L_grec)
    if is_gkae:
        opt = torch.optim.Adam(list(model.graph_encoder.parameters()) + list(model.graph_decoder.parameters()), lr=lr)
        bud = _Budget(fr[0] * remaining, max(1, round(fr[0] * epochs)))
        while bud.more(ep_by_phase[0]):
            for idx in batches():
                x, a, yt = inputs_all[0][idx], inputs_all[1][idx], y_all[idx, :, 0]
                if aug:
                    (x, a), yt = aug((x, a), yt, "gkae")
                out0 = model.graph_decoder(model.graph_encoder(x, a))  # (b, L, d)
                loss = torch.mean((out0 - yt) ** 2)
                opt.zero_grad(); loss.backward(); opt.step()
            ep_by_phase[0] += 1
            if bar:
                bar.update(1); bar.set_postfix(phase="1 L_grec", loss=f"{loss.item():.4f}")
        # --- phase 2: KAE on frozen embeddings (L_rec + L_pred over tau)
        seq_p = np.concatenate([train_set.hist_p, train_set.track_future_p], 1)  # (N, W+tau, L, 3)
        seq_v = np.concatenate([train_set.hist_v, train_set.track_future_v], 1)
        from predict.features import adjacency
        # node features and adjacency of the tracked graphs at t + Δt, Δt = 0..tau: (N, tau+1, L, F)
        fut_x = torch.from_numpy(np.stack([norm.norm(node_features(
            seq_p[:, d:d + WINDOW_STEPS], seq_v[:, d:d + WINDOW_STEPS], dims, r["feat_steps"], r["use_velocity"],
            augment))
            for d in range(tau + 1)], 1))
        fut_a = torch.from_numpy(np.stack([adjacency(seq_p[:, d:d + WINDOW_STEPS], dims, 500.0)
                                           for d in range(tau + 1)], 1))
        del seq_p, seq_v
        kparams = list(model.koopman_encoder.parameters()) + [model.K] + list(model.koopman_decoder.parameters())
        opt = torch.optim.Adam(kparams, lr=lr)
        bud = _Budget(fr[1] * remaining, max(1, round(fr[1] * epochs)))
        while bud.more(ep_by_phase[1]):
            for idx in batches():
                with torch.no_grad():
                    xb, ab = fut_x[idx], fut_a[idx]  # (b, tau+1, L, F), (b, tau+1, L, L)
                    if aug:
                        (xb, ab), _ = aug((xb, ab), None, "gkae_seq")
                    b_, t_ = xb.shape[:2]
                    hs = model.embed(xb.flatten(0, 1), ab.flatten(0, 1)).view(b_, t_, -1)  # (b, tau+1, L·G)
                zs = model.advance(model.koopman_encoder(hs[:, 0]), tau)  # (b, tau+1, M)
                hhat = model.koopman_decoder(zs)
                l_rec = torch.mean((hhat[:, 0] - hs[:, 0]) ** 2)
                l_pred = torch.mean((hhat[:, 1:] - hs[:, 1:]) ** 2)
                loss = 1.0 * l_rec + 1.0 * l_pred  # α1 = α2 = 1
                opt.zero_grad(); loss.backward(); opt.step()
            ep_by_phase[1] += 1
            if bar:
                bar.update(1); bar.set_postfix(phase="2 L_rec+L_pred", loss=f"{loss.item():.4f}")
        del fut_x, fut_a
    # --- phase 3 (GKAE) / the only phase (baselines): forecast error over the horizon
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    n3 = max(1, round(fr[2] * epochs))
    secs3 = max(1.0, minutes * 60.0 - (time.monotonic() - t_start) - 2.0)
    bud = _Budget(secs3, n3)
    t3 = time.monotonic()
    stride = 5
    while bud.more(ep_by_phase[2]):
        for idx in batches():
            # cosine decay over the phase, on whichever runs out first: epochs or time
            frac = min(1.0, max(ep_by_phase[2] / n3, (time.monotonic() - t3) / secs3))
            for g in opt.param_groups:
                g["lr"] = lr * (0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * frac)))
            steps = np.arange(1 + rng.integers(stride), horizon_steps + 1, stride)
            inp, tgt = tuple(t[idx] for t in inputs_all), y_all[idx][:, :, steps]  # tgt (b, L, S, d)
            if aug:
                inp, tgt = aug(inp, tgt, "gkae" if is_gkae else "seq")
            y = pred.model_outputs(inp, horizon_steps, steps)  # (b, S, L, d)
            tgt = tgt.transpose(1, 2)  # (b, S, L, d)
            w = w_step[steps][None, :, None, None]
            loss = torch.mean(((y - tgt) * w) ** 2)
            opt.zero_grad(); loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
        ep_by_phase[2] += 1
        v = evaluate()
        if bar:
            bar.update(1); bar.set_postfix(phase="3 forecast", loss=f"{loss.item():.4f}", val_m2=f"{v:.0f}")
    if bar:
        bar.close()
    model.load_state_dict(best["state"])
    return {
        "format_version": FORMAT_VERSION,
        "method": method,
        "model_kind": kind,
        "model_config": mcfg,
        "state_dict": model.state_dict(),
        "normalisation": norm.to_state(),
        "data": {"dims": dims, "n_uavs": n_uavs, "sigma_m": float(sigma_m), "seed": int(seed),
                 "train_seeds": [int(tr_seeds[0]), int(tr_seeds[-1])], "val_seeds": [int(va_seeds[0]), int(va_seeds[-1])],
                 "windows_per_run": int(windows_per_run), "window_steps": WINDOW_STEPS, "t0_range_s": [5.0, 50.0],
                 "tracker": train_set.tracker, "swarm_config": asdict(cfg), "n_train_samples": int(N),
                 "logs": [str(x) for x in logs]},
        "horizon_steps": int(horizon_steps),
        "dt_s": float(dt),
        "epochs": int(sum(ep_by_phase)),
        "epochs_by_phase": [int(e) for e in ep_by_phase],
        "best_val_eps_m2": float(best["eps"]),
        "val_rmse_by_step": torch.as_tensor(best["rmse"], dtype=torch.float32),
        "train_seconds": float(time.monotonic() - t_start),
        "params": n_params(model),
        "features": {"centroid": bool(augment), "augment": bool(augment)},
        "training": {"minutes": float(minutes), "epochs_asked": int(epochs), "batch_size": batch_size, "lr": lr,
                     "tau": tau, "phases": list(fr), "end_to_end_finetune": is_gkae},
    }
