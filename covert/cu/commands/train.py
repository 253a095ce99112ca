"""`covert train`: train one predictor on tracked swarm data and write its checkpoint."""
from __future__ import annotations

import math
from pathlib import Path

from covert.cu.commands import check_writable_file

NAME = "train"
HELP = "train a predictor (gkae, gkae_paper, gkae_positions, rnn, gru, lstm, bilstm, lstm_ae) to a checkpoint"


def add_arguments(parser) -> None:
    from predict.learned import RECIPES
    parser.add_argument("--method", required=True, choices=sorted(RECIPES), help="which predictor")
    parser.add_argument("--dims", type=int, default=3, choices=(2, 3), help="2D or 3D swarm (default 3)")
    parser.add_argument("--uavs", type=int, default=4, help="number of UAVs L (default 4)")
    parser.add_argument("--sigma", type=float, default=5.0, help="radar position noise, m (default 5)")
    parser.add_argument("--minutes", type=float, default=5.0, help="wall-clock budget incl. data (default 5)")
    parser.add_argument("--epochs", type=int, default=400, help="epoch cap over all phases (default 400)")
    parser.add_argument("--train-runs", type=int, default=4000, help="training runs (default 4000)")
    parser.add_argument("--windows-per-run", type=int, default=8, help="windows cut from each run (default 8)")
    parser.add_argument("--val-runs", type=int, default=400, help="validation runs (default 400)")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="seed block 0..9 (train/val seeds from it)")
    parser.add_argument("--augment", action="store_true",
                        help="centroid-relative inputs, random rotations about z and UAV orders (symmetries of the dynamics)")
    parser.add_argument("--from-log", action="append", default=[], metavar="MCAP",
                        help="add the windows of a recorded CU log (/tracks + /truth) to the training data (repeatable)")
    parser.add_argument("--init-from", default=None, metavar="PT",
                        help="any-L gkae only: fine-tune this checkpoint (its weights and normalisation)")
    parser.add_argument("--mix", default="default", help="any-L gkae only: training mixture (predict.gkae_any.MIXES)")
    parser.add_argument("--out", required=True, help="checkpoint path (.pt); with --seeds it holds {seed}")
    parser.add_argument("--seeds", default=None, metavar="LIST",
                        help="a sweep of seed blocks (e.g. 0,1,2): one checkpoint per seed, --out with {seed} "
                             "(e.g. ckpt/gkae_s{seed}.pt), trained in parallel with --workers")
    from covert.sweep import add_arguments as add_sweep_arguments
    add_sweep_arguments(parser, block_help=False)


def check_out(path) -> Path:
    """Probe that a checkpoint can be written at `path` before training (one-line CliError)."""
    return check_writable_file(path, "--out", "the checkpoint ")


def _check_args(args) -> None:
    from predict.data import SEED_STRIDE
    checks = [
        (args.uavs >= 1, f"--uavs must be >= 1, got {args.uavs}"),
        (math.isfinite(args.sigma) and args.sigma >= 0, f"--sigma must be a finite number >= 0 m, got {args.sigma}"),
        (math.isfinite(args.minutes) and args.minutes > 0, f"--minutes must be a finite number > 0, got {args.minutes}"),
        (args.epochs >= 1, f"--epochs must be >= 1, got {args.epochs}"),
        (1 <= args.train_runs <= SEED_STRIDE, f"--train-runs must be 1..{SEED_STRIDE}, got {args.train_runs}"),
        (1 <= args.val_runs <= SEED_STRIDE, f"--val-runs must be 1..{SEED_STRIDE}, got {args.val_runs}"),
        (args.windows_per_run >= 1, f"--windows-per-run must be >= 1, got {args.windows_per_run}"),
        (args.batch_size >= 1, f"--batch-size must be >= 1, got {args.batch_size}"),
        (math.isfinite(args.lr) and args.lr > 0, f"--lr must be a finite number > 0, got {args.lr}"),
        (args.threads >= 1, f"--threads must be >= 1, got {args.threads}"),
        (0 <= args.seed <= 9, f"--seed must be a seed block 0..9, got {args.seed}"),
    ]
    for ok, msg in checks:
        if not ok:
            raise ValueError(msg)
    for log in args.from_log:
        if not Path(log).is_file():
            raise FileNotFoundError(f"--from-log {log!r}: no such file")


def _sweep_seeds(args) -> list[int]:
    """--seeds as a list of distinct seed blocks 0..9 (one-line ValueError otherwise)."""
    try:
        seeds = [int(x) for x in str(args.seeds).split(",") if x.strip()]
    except ValueError:
        seeds = []
    if not seeds or len(set(seeds)) != len(seeds) or not all(0 <= s <= 9 for s in seeds):
        raise ValueError(f"--seeds must be a comma list of distinct seed blocks 0..9 (e.g. 0,1,2), got {args.seeds!r}")
    if "{seed}" not in str(args.out):
        raise ValueError(f"--out {str(args.out)!r} must hold {{seed}} with --seeds (e.g. ckpt/gkae_s{{seed}}.pt)")
    return seeds


def train_one(kw: dict, threads: int, seed: int) -> dict:
    """One seed of a `covert train --seeds` sweep (a covert.sweep task): the checkpoint dict, saved by
    the caller (so a cluster's workers need no shared disk)."""
    import torch

    from predict.train import train
    torch.set_num_threads(threads)
    return train(seed=seed, **kw)


def run_sweep(args) -> int:
    """--seeds: one training per seed block, serially or as Ray tasks (--workers/--ray-address), each
    from its own seed; checkpoints written here in seed order. With --epochs reached before --minutes
    the weights do not depend on the engine (a wall-clock budget can stop workers at other epochs)."""
    from covert.sweep import Engine
    from predict.checkpoint import save_checkpoint

    seeds = _sweep_seeds(args)
    outs = [check_out(str(args.out).replace("{seed}", str(s))) for s in seeds]
    kw = {"method": args.method, "dims": args.dims, "n_uavs": args.uavs, "sigma_m": args.sigma, "minutes": args.minutes,
          "epochs": args.epochs, "train_runs": args.train_runs, "windows_per_run": args.windows_per_run,
          "val_runs": args.val_runs, "batch_size": args.batch_size, "lr": args.lr, "progress": False,
          "logs": args.from_log, "augment": args.augment}
    with Engine.from_args(args) as eng:
        ckpts = eng.map(train_one, [(s,) for s in seeds], shared=(kw, args.threads), progress=True,
                        desc=f"train {args.method}")
        engine = eng.config()
    for s, ckpt, out in zip(seeds, ckpts, outs):
        ckpt.setdefault("training", {})["sweep"] = {"seeds": seeds, **{k: engine[k] for k in ("engine", "workers")}}
        path = save_checkpoint(ckpt, out)
        print(f"{args.method} seed {s}: {ckpt['params']} params, {ckpt['epochs']} epochs, best val eps_mean "
              f"{ckpt['best_val_eps_m2']:.0f} m2, {ckpt['train_seconds']:.0f} s -> {path}")
    print(f"{len(seeds)} checkpoints ({engine['engine']}, {engine['workers']} workers)")
    return 0


def run(args) -> int:
    _check_args(args)
    if args.seeds is not None:
        if args.init_from is not None or args.mix != "default":
            raise ValueError("--init-from and --mix do not apply to a --seeds sweep")
        return run_sweep(args)
    check_out(args.out)  # before any training: a checkpoint that cannot be written fails now, not in 5 minutes

    import torch

    from predict.checkpoint import save_checkpoint
    from predict.train import train

    torch.set_num_threads(args.threads)
    if args.init_from is not None or args.mix != "default":  # the any-L GKAE's fine-tune (predict.gkae_any)
        from predict.gkae_any import train_any
        from predict.learned import RECIPES
        if RECIPES[args.method]["kind"] != "gkae_node":
            raise ValueError(f"--init-from and --mix apply to the any-L gkae only, not {args.method}")
        ckpt = train_any(args.method, minutes=args.minutes, epochs=args.epochs, seed=args.seed,
                         train_runs=args.train_runs, windows_per_run=args.windows_per_run, sigma_m=args.sigma,
                         nodes_per_batch=2 * args.batch_size, lr=args.lr, val_runs=args.val_runs,
                         init_from=args.init_from, mix=args.mix)
    else:
        ckpt = train(args.method, dims=args.dims, n_uavs=args.uavs, sigma_m=args.sigma, minutes=args.minutes,
                     epochs=args.epochs, seed=args.seed, train_runs=args.train_runs,
                     windows_per_run=args.windows_per_run, val_runs=args.val_runs, batch_size=args.batch_size,
                     lr=args.lr, progress=True, logs=args.from_log, augment=args.augment)
    path = save_checkpoint(ckpt, args.out)
    print(f"{args.method}: {ckpt['params']} params, {ckpt['epochs']} epochs {ckpt['epochs_by_phase']}, "
          f"best val eps_mean {ckpt['best_val_eps_m2']:.0f} m2, {ckpt['train_seconds']:.0f} s -> {path}")
    return 0
