"""Checkpoints made by `covert train`: enough to rebuild the model and its inputs.

A checkpoint is a torch file holding only plain types and tensors (loaded with weights_only):
format_version, method, model_kind, model_config, state_dict, normalisation (feat_mean,
feat_std, res_std), data (dims, n_uavs, sigma_m, seed ranges, swarm config, tracker), horizon_steps,
dt_s, epochs, epochs_by_phase, best_val_eps_m2, val_rmse_by_step, train_seconds, params.
"""
from __future__ import annotations

from pathlib import Path

import torch

from predict.features import Normaliser
from predict.learned import RECIPES, LearnedPredictor, build_model

FORMAT_VERSION = 1
_REQUIRED = ("format_version", "method", "model_kind", "model_config", "state_dict", "normalisation", "data",
             "horizon_steps", "dt_s", "epochs")


def save_checkpoint(ckpt: dict, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(ckpt, tmp)
    tmp.replace(path)
    return path


def read_checkpoint(path) -> dict:
    """Load and validate the dict; ValueError for a file that is not a readable covert checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for a torn or foreign file
        raise ValueError(f"checkpoint {path} is corrupt or not a torch checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ckpt, dict) or any(k not in ckpt for k in _REQUIRED):
        missing = [k for k in _REQUIRED if not isinstance(ckpt, dict) or k not in ckpt]
        raise ValueError(f"checkpoint {path} is not a covert predictor checkpoint (missing {missing})")
    if ckpt["format_version"] != FORMAT_VERSION:
        raise ValueError(f"checkpoint {path} has format_version {ckpt['format_version']}, expected {FORMAT_VERSION}")
    if ckpt["method"] not in RECIPES and ckpt["model_kind"] != "gkae_node":
        raise ValueError(f"checkpoint {path} holds unknown method {ckpt['method']!r}")
    return ckpt


def load_predictor(path, n_uavs: int | None = None, dims: int | None = None):
    """Rebuild the predictor in `path`; refuse (ValueError) one made for other dims or another L.
    An any-L checkpoint (model_kind "gkae_node", data dims and n_uavs "any") serves every L >= 1
    and dims 2 and 3 (predict.gkae_any). A fixed-L GKAE saved as method "gkae" before the any-L
    model became the default loads as "gkae_l4" (the same model and weights)."""
    ckpt = read_checkpoint(path)
    data = ckpt["data"]
    if ckpt["model_kind"] == "gkae_node":
        from predict.gkae_any import load_any
        if dims is not None and int(dims) not in (2, 3):
            raise ValueError(f"dims must be 2 or 3, got {dims}")
        if n_uavs is not None and int(n_uavs) < 1:
            raise ValueError(f"n_uavs must be >= 1, got {n_uavs}")
        try:
            return load_any(ckpt, path, dims)
        except (RuntimeError, TypeError, KeyError) as e:
            raise ValueError(f"checkpoint {path} does not rebuild its model: {e}") from e
    if dims is not None and int(data["dims"]) != int(dims):
        raise ValueError(f"checkpoint {path} was made for dims={data['dims']}, not dims={dims}")
    if n_uavs is not None and int(data["n_uavs"]) != int(n_uavs):
        raise ValueError(f"checkpoint {path} was made for L={data['n_uavs']} UAVs, not L={n_uavs}")
    method = ckpt["method"]
    if method == "gkae" and ckpt["model_kind"] == "gkae":  # a fixed-L GKAE made before the any-L default
        method = "gkae_l4"
    try:
        model = build_model(ckpt["model_kind"], dict(ckpt["model_config"]))
        model.load_state_dict(ckpt["state_dict"])
        norm = Normaliser.from_state(ckpt["normalisation"])
    except (RuntimeError, TypeError, KeyError) as e:
        raise ValueError(f"checkpoint {path} does not rebuild its model: {e}") from e
    info = {k: ckpt.get(k) for k in ("epochs", "epochs_by_phase", "best_val_eps_m2", "train_seconds", "data", "features")}
    return LearnedPredictor(method, model, norm, int(data["dims"]), int(data["n_uavs"]),
                            int(ckpt["horizon_steps"]), float(ckpt["dt_s"]), ckpt.get("val_rmse_by_step"), info)
