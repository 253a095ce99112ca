"""Sweeps over seed blocks, serially or as Ray tasks (issue 16).

Work is cut into blocks of consecutive seeds (`BLOCK_RUNS` runs, a multiple of predict.data's
simulation chunk, so a block's runs are simulated and tracked exactly as in one call over all the
seeds); each block is one task whose randomness comes from its own seeds only (`block_rng`), and
the results are merged in block order. The output therefore depends on the seeds and the block
size, never on the engine or the number of workers:

    with Engine(workers=2) as eng:              # a local Ray with 2 CPUs, started at the first map, shut down on exit
        es = eval_set(eng, SwarmConfig(n_uavs=4, dims=3), split_seeds("test", 2000))
        rows = eng.map(cell_fn, [(L, v) for L in Ls for v in Vs])   # results in the order given

- `Engine(workers=1)` runs everything in this process and needs nothing extra.
- `Engine(workers=N)`, N > 1, starts a local Ray for the run (`ray.init(num_cpus=N)`, no dashboard,
  workers at nice 0 unless RAY_worker_niceness says otherwise: Ray's default 15 starves them next to
  other work, which the serial engine, at nice 0, does not suffer).
- `Engine(address="HOST:6379")` joins a running cluster (`ray start --head` on one machine,
  `ray start --address HOST:6379` on the others; each needs this project installed at the same commit).
Ray is the optional extra `cluster` (`pip install -e '.[cluster]'`); without it an engine that
needs Ray raises `EngineUnavailable` (a ValueError: one line, exit 2 at the command line).
Tasks must be module-level functions (Ray ships them by reference); shared inputs go through
`map(..., shared=...)`, put in Ray's object store once rather than once per task.
"""
from __future__ import annotations

import importlib
import os
import socket
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

BLOCK_RUNS = 256  # runs per task; a multiple of predict.data._CHUNK (checked by tests/covert/test_sweep.py)
RAY_MISSING = "--workers > 1 and --ray-address need Ray, which is not installed: pip install -e '.[cluster]' " \
              "(or run with --workers 1)"


class EngineUnavailable(ValueError):
    """The engine asked for cannot run here (Ray missing, cluster unreachable)."""


def add_arguments(parser, block_help: bool = True) -> None:
    """--workers, --ray-address and --block-runs for a sweeping command."""
    parser.add_argument("--workers", type=int, default=1,
                        help="1 (default): serial, in this process; N > 1: Ray tasks on a local Ray with N CPUs "
                             "(needs the 'cluster' extra); results are the same either way")
    parser.add_argument("--ray-address", default=None, metavar="ADDR",
                        help="join this running Ray cluster (e.g. HOST:6379, or 'auto') instead of a local one")
    if block_help:
        parser.add_argument("--block-runs", type=int, default=BLOCK_RUNS,
                            help=f"runs per task (default {BLOCK_RUNS}); results depend on it, not on --workers")


def seed_blocks(seeds, block_runs: int = BLOCK_RUNS) -> list[np.ndarray]:
    """Consecutive blocks of `block_runs` seeds (the last one shorter), in order."""
    seeds = np.atleast_1d(np.asarray(seeds, dtype=np.int64))
    if seeds.ndim != 1 or len(seeds) == 0:
        raise ValueError("seeds must be a non-empty 1-D sequence of ints")
    if block_runs < 1:
        raise ValueError(f"block_runs must be >= 1, got {block_runs}")
    return [seeds[i:i + block_runs] for i in range(0, len(seeds), block_runs)]


def block_rng(block_seeds, stream: int = 0) -> np.random.Generator:
    """A generator for one block's own randomness: from its first seed, its length and a stream
    word only, so a block draws the same numbers whichever worker runs it and whenever."""
    b = np.atleast_1d(np.asarray(block_seeds, dtype=np.int64))
    if b.size == 0:
        raise ValueError("a block needs at least one seed")
    return np.random.default_rng([int(b[0]), int(b.size), int(stream)])


def _import_ray():
    try:
        return importlib.import_module("ray")
    except ImportError:
        raise EngineUnavailable(RAY_MISSING) from None


def check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Fail in seconds, with one line, where no Ray head listens at HOST:PORT (ray.init itself
    retries for minutes). 'auto' (the head of this machine's `ray start`) is left to Ray."""
    if address == "auto":
        return
    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--ray-address {address!r}: expected HOST:PORT of a Ray head (e.g. 10.0.0.5:6379) or 'auto'")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise EngineUnavailable(f"--ray-address {address!r}: no Ray head answers there ({e.strerror or e}); "
                                "start one with 'ray start --head' or leave the option out for a local Ray") from None


class Engine:
    """Maps a function over tasks and returns the results in task order (see the module doc)."""

    def __init__(self, workers: int = 1, address: str | None = None, block_runs: int = BLOCK_RUNS):
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"--workers must be an integer >= 1, got {workers!r}")
        if isinstance(block_runs, bool) or not isinstance(block_runs, int) or block_runs < 1:
            raise ValueError(f"--block-runs must be an integer >= 1, got {block_runs!r}")
        if address is not None and not str(address).strip():
            raise ValueError("--ray-address is empty; give HOST:PORT of a running Ray head, or 'auto'")
        self.workers, self.address, self.block_runs = workers, address, block_runs
        self._ray: Any = None
        self._started = False

    @classmethod
    def from_args(cls, args) -> Engine:
        return cls(getattr(args, "workers", 1), getattr(args, "ray_address", None),
                   getattr(args, "block_runs", BLOCK_RUNS))

    @property
    def kind(self) -> str:
        if self.address is not None:
            return "ray-cluster"
        return "serial" if self.workers == 1 else "ray-local"

    def start(self) -> Engine:
        if self.kind == "serial" or self._ray is not None:
            return self
        ray = _import_ray()
        if not ray.is_initialized():
            try:
                if self.address is not None:
                    ray.init(address=self.address, include_dashboard=False, log_to_driver=True)
                else:  # workers at the driver's priority (Ray's default nice 15 starves them on a busy machine)
                    os.environ.setdefault("RAY_worker_niceness", "0")
                    ray.init(address="local", num_cpus=self.workers, include_dashboard=False, log_to_driver=True)
            except Exception as e:  # ray raises ConnectionError, RuntimeError, ValueError, ...: all one line
                where = f"the Ray cluster at {self.address!r}" if self.address else "a local Ray"
                msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                raise EngineUnavailable(f"cannot start {where}: {msg}") from None
            self._started = True
        self._ray = ray
        if self.address is not None:
            self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        return self

    def close(self) -> None:
        if self._ray is not None and self._started:
            self._ray.shutdown()
        self._ray, self._started = None, False

    def __enter__(self) -> Engine:
        """Checks that the engine can run here (Ray importable); Ray itself starts at the first map."""
        if self.kind != "serial":
            _import_ray()
        if self.address is not None:
            check_reachable(self.address)
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def config(self) -> dict:
        """What the JSON's `config` records about the engine."""
        return {"engine": self.kind, "workers": self.workers, "ray_address": self.address,
                "block_runs": self.block_runs}

    def map(self, fn: Callable, tasks: Sequence[tuple], shared: tuple = (), progress: bool = False,
            desc: str = "tasks", first: Sequence[int] = ()) -> list:
        """[fn(*shared, *task) for task in tasks], the tasks run serially or as Ray tasks (one CPU
        each); the list is in task order whatever order they finish in. first: indices of the
        tasks to submit before the others (the longest ones: less idle time at the end on Ray);
        it changes when a task runs, never what it returns."""
        tasks = [tuple(t) for t in tasks]
        if self.kind == "serial":
            it: Any = tasks
            if progress:
                from tqdm import tqdm
                it = tqdm(tasks, desc=desc, unit="task")
            return [fn(*shared, *t) for t in it]
        self.start()
        ray = self._ray
        remote = ray.remote(num_cpus=1)(fn)
        refs = tuple(ray.put(s) for s in shared)
        lead = [i for i in dict.fromkeys(int(i) for i in first) if 0 <= i < len(tasks)]
        order = lead + [i for i in range(len(tasks)) if i not in set(lead)]
        by_index = {i: remote.remote(*refs, *tasks[i]) for i in order}
        futures = [by_index[i] for i in range(len(tasks))]
        if progress:
            from tqdm import tqdm
            pending = list(futures)
            with tqdm(total=len(futures), desc=f"{desc} ({self.kind}, {self.workers} workers)", unit="task") as bar:
                while pending:
                    done, pending = ray.wait(pending, num_returns=1)
                    bar.update(len(done))
        return list(ray.get(futures))


def merge_eval_sets(parts: Sequence):
    """One predict.data.EvalSet from blocks of it, in the order given (seeds, samples, meta)."""
    from predict.data import EvalSet

    if not parts:
        raise ValueError("nothing to merge")
    first = parts[0]
    cat = lambda k: np.concatenate([getattr(p, k) for p in parts])
    opt = lambda k: None if getattr(first, k) is None else cat(k)
    meta = dict(first.meta)
    if "n_runs" in meta:
        meta["n_runs"] = int(sum(p.meta["n_runs"] for p in parts))
    return EvalSet(hist_p=cat("hist_p"), hist_v=cat("hist_v"), true_p0=cat("true_p0"), true_v0=cat("true_v0"),
                   future_p=cat("future_p"), seeds=cat("seeds"), t0_s=cat("t0_s"), dt_s=first.dt_s,
                   sigma_m=first.sigma_m, swarm_cfg=first.swarm_cfg, tracker=first.tracker,
                   track_future_p=opt("track_future_p"), track_future_v=opt("track_future_v"), meta=meta)


def _eval_block(swarm_cfg, kwargs: dict, seeds):
    from predict.data import make_eval_set
    return make_eval_set(swarm_cfg, seeds, **kwargs)


def eval_set(engine: Engine | None, swarm_cfg, seeds, progress: bool = False, **kwargs):
    """predict.data.make_eval_set over `seeds`, one task per block of the engine's size, merged
    in seed order (engine None: serial, BLOCK_RUNS). kwargs go to make_eval_set."""
    engine = engine or Engine()
    blocks = seed_blocks(seeds, engine.block_runs)
    kwargs = {k: v for k, v in kwargs.items() if k != "progress"}
    parts = engine.map(_eval_block, [(b,) for b in blocks], shared=(swarm_cfg, kwargs), progress=progress,
                       desc="simulate+track blocks")
    return merge_eval_sets(parts)
