"""Which predictor serves a tick: the requested one where it exists for the number L of tracked
UAVs, else the fallback. This is the CU's one fallback path; every tick it serves is labelled with
the fallback's name (in `/forecast`, `/cu/stats` and the summary) and counted by the loop.

The fallback serves L when (1) the requested predictor has no checkpoint for that L and dims,
(2) its checkpoint cannot be loaded (reported once in `errors`), or (3) the predictor refuses
the tracks of a tick (a ValueError from `window` or `forecast_windows`; see
`covert.cu.loop.CentralUnit.forecast_batch`).
"""
from __future__ import annotations

import numpy as np

from predict import registry as _registry
from predict.base import Predictor, as_predictor


class PredictorSelector:
    """The predictor for L tracked UAVs: `name` where it exists for that L and dims, else `fallback`.

    Instances are cached per (name, L), or once per name for a predictor that serves any L
    (`n_uavs` None: the guard, the any-L gkae), so that one guard keeps its per-UAV scores (by
    sysid) when L changes; the name returned with each is what goes in `/forecast` and the summary. registry: anything with NAMES, PHYSICAL, available(L, dims) and
    get_predictor(name, n_uavs=, dims=) (default predict.registry). checkpoints: extra checkpoint
    files of `name`, each serving its own L.
    """

    def __init__(self, name: str, dims: int, fallback: str = "ct", registry=None, checkpoints=()):
        self.registry = registry or _registry
        if name not in self.registry.NAMES:
            raise ValueError(f"unknown predictor {name!r}; expected one of {', '.join(self.registry.NAMES)}")
        if fallback not in self.registry.PHYSICAL:
            raise ValueError(f"fallback predictor {fallback!r} must work for any L: expected one of "
                             f"{', '.join(self.registry.PHYSICAL)}")
        self.name, self.dims, self.fallback = name, int(dims), fallback
        self._cache: dict[tuple[str, int | None], Predictor] = {}  # L None: any L
        self._choice: dict[int, str] = {}
        self.errors: dict[int, str] = {}  # L -> why the requested predictor could not serve it
        self._any: Predictor | None = None  # an any-L model given in `checkpoints`
        if checkpoints:
            from predict.checkpoint import load_predictor  # torch: only when a learned model is asked for
            for path in checkpoints:
                pred = load_predictor(path, dims=self.dims)
                if pred.method != name:
                    raise ValueError(f"checkpoint {path} holds {pred.method!r}, not the predictor {name!r}")
                if pred.n_uavs is None:  # an any-L checkpoint (predict.gkae_any) serves every L
                    self._any = self._warm(pred, 4)
                    continue
                self._cache[(name, pred.n_uavs)] = self._warm(pred, pred.n_uavs)
                self._choice[pred.n_uavs] = name

    def choose(self, n_uavs: int) -> str:
        L = max(1, int(n_uavs))
        if L not in self._choice:  # checkpoints do not appear mid-run: look once per L
            self._choice[L] = self.name if self.name in self.registry.available(L, self.dims) else self.fallback
        return self._choice[L]

    def get(self, n_uavs: int) -> tuple[Predictor, str]:
        """(predictor, label) for L = n_uavs. A checkpoint that cannot be loaded (corrupt, made for
        other dims) is reported once in `errors` and the fallback serves that L from then on."""
        L = max(1, int(n_uavs))
        if self._any is not None:
            return self._any, self.name
        name = self.choose(L)
        shared = self._cache.get((name, None))
        if shared is not None:  # one instance for every L: its state (the guard's scores) survives changes of L
            return shared, name
        key: tuple[str, int | None] = (name, L)
        if key not in self._cache:
            try:
                pred = self.registry.get_predictor(name, n_uavs=L, dims=self.dims)
            except (ValueError, FileNotFoundError) as e:
                if name == self.fallback:
                    raise
                self.errors[L] = f"{name} for L={L}: {e}"
                self._choice[L] = self.fallback
                return self.get(L)
            pred = self._warm(as_predictor(pred), L)
            if getattr(pred, "n_uavs", 0) is None:  # serves any L (the guard, the any-L gkae)
                key = (name, None)
            self._cache[key] = pred
        return self._cache[key], name

    def fallback_for(self, n_uavs: int) -> tuple[Predictor, str]:
        """(the fallback predictor for L, its name), cached like the others."""
        L = max(1, int(n_uavs))
        key = (self.fallback, L)
        if key not in self._cache:
            pred = self.registry.get_predictor(self.fallback, n_uavs=L, dims=self.dims)
            self._cache[key] = as_predictor(pred)
        return self._cache[key], self.fallback

    @staticmethod
    def _warm(pred: Predictor, L: int) -> Predictor:
        """One throw-away batch, so the first real tick does not pay torch's first-call set-up."""
        predict_batch = getattr(pred, "predict_batch", None)
        if hasattr(pred, "model") and predict_batch is not None:
            z = np.zeros((1, 8, L, 3))
            z[..., 0] = np.arange(L) * 50.0
            predict_batch(z, z + 1.0, 10)
        return pred
