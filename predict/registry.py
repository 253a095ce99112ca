"""One place that builds any predictor by name.

Physical (always available): cv, ct; evaluation only: oracle. Learned (need a checkpoint made by
`covert train`): gkae (any L, predict/checkpoints/gkae_any.pt), gkae_l4 (the earlier fixed-L
default), gkae_paper, gkae_positions, rnn, gru, lstm, bilstm, lstm_ae; fixed-L checkpoints live in
predict/checkpoints/<name>_L<L>_<dims>d.pt. Serving: guard (predict.guard; any L).
"""
from __future__ import annotations

from pathlib import Path

from link.swarm import SwarmConfig

PHYSICAL = ("cv", "ct", "oracle")
LEARNED = ("gkae", "gkae_l4", "gkae_paper", "gkae_positions", "rnn", "gru", "lstm", "bilstm", "lstm_ae")
SERVING = ("guard",)  # predict.guard: gkae, ct, cv, hold scored per UAV on its realised error; any L
NAMES = LEARNED + SERVING + PHYSICAL
CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"


def default_checkpoint(name: str, n_uavs: int, dims: int) -> Path:
    """Where the shipped checkpoint of `name` for L UAVs in `dims` D lives (it may not exist): the
    any-L file `<name>_any.pt` (predict.gkae_any: every L >= 1, dims 2 and 3) where there is one."""
    any_l = CHECKPOINT_DIR / f"{name}_any.pt"
    if any_l.is_file():
        return any_l
    return CHECKPOINT_DIR / f"{name}_L{int(n_uavs)}_{int(dims)}d.pt"


def fixed_l_checkpoints(name: str, dims: int) -> list[int]:
    """The L that shipped fixed-L checkpoints of `name` in `dims` D exist for (none where an any-L
    file `<name>_any.pt` stands in for them)."""
    if (CHECKPOINT_DIR / f"{name}_any.pt").is_file():
        return []
    out = []
    for p in CHECKPOINT_DIR.glob(f"{name}_L*_{int(dims)}d.pt"):
        L = p.name[len(name) + 2:-len(f"_{int(dims)}d.pt")]
        if L.isdigit():
            out.append(int(L))
    return sorted(out)


def available(n_uavs: int = 4, dims: int = 3) -> list[str]:
    """Names that `get_predictor` can build for this L and dims without training anything."""
    return [n for n in LEARNED if default_checkpoint(n, n_uavs, dims).is_file()] + list(SERVING) + list(PHYSICAL)


def get_predictor(name: str, n_uavs: int = 4, dims: int = 3, checkpoint=None, swarm_cfg: SwarmConfig | None = None):
    """Build predictor `name` for L = n_uavs UAVs in `dims` (2 | 3) dimensions.

    checkpoint: path of a learned model's checkpoint (default: the shipped one). A checkpoint made
    for other dims or another L raises ValueError. swarm_cfg: the dynamics the oracle re-simulates
    (default: Table III with this L and dims).
    """
    if dims not in (2, 3):
        raise ValueError(f"dims must be 2 or 3, got {dims}")
    if n_uavs < 1:
        raise ValueError(f"n_uavs must be >= 1, got {n_uavs}")
    if name == "cv":
        from predict.physical import ConstantVelocityPredictor
        return ConstantVelocityPredictor()
    if name == "ct":
        from predict.physical import ConstantTurnPredictor
        return ConstantTurnPredictor()
    if name == "guard":
        from predict.guard import guarded
        has = checkpoint is not None or default_checkpoint("gkae", n_uavs, dims).is_file()
        # a fixed-L GKAE (gkae_l4 at L = 4) is one more candidate at the L it was made for: on its
        # own swarm it is the most accurate, and the guard stops serving it where it is not. The
        # guard serves every L (n_uavs only picks the any-L gkae's checks), keeping its scores.
        fixed = fixed_l_checkpoints("gkae_l4", dims)
        extra = [("gkae_l4", {L: get_predictor("gkae_l4", L, dims) for L in fixed})] if fixed else []
        return guarded(get_predictor("gkae", n_uavs, dims, checkpoint) if has else None, dims=dims, extra=extra)
    if name == "oracle":
        from predict.oracle import OraclePredictor
        return OraclePredictor(swarm_cfg or SwarmConfig(n_uavs=n_uavs, dims=dims))
    if name in LEARNED:
        from predict.checkpoint import load_predictor
        path = Path(checkpoint) if checkpoint is not None else default_checkpoint(name, n_uavs, dims)
        if not path.is_file():
            raise FileNotFoundError(
                f"no checkpoint for {name} with L={n_uavs}, dims={dims} at {path}; "
                f"make one with `covert train --method {name} --uavs {n_uavs} --dims {dims} --out {path}`")
        pred = load_predictor(path, n_uavs=n_uavs, dims=dims)
        if pred.method != name:
            raise ValueError(f"checkpoint {path} holds method {pred.method!r}, not {name!r}")
        return pred
    raise ValueError(f"unknown predictor {name!r}; expected one of {', '.join(NAMES)}")
