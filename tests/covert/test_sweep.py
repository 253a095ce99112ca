"""covert.sweep: seed blocks, their order and seeding, and the same JSON serially and on a local Ray."""
from __future__ import annotations

import json
import socket
import sys

import numpy as np
import pytest

import predict.data as data
from covert import sweep
from covert.cu.cli import main
from covert.sweep import BLOCK_RUNS, Engine, EngineUnavailable, block_rng, eval_set, merge_eval_sets, seed_blocks
from link.swarm import SwarmConfig

ENGINE_KEYS = ("engine", "workers", "ray_address", "seconds")


def _square_plus(offset, x):
    return x * x + offset


def _block_draw(block):
    return block_rng(block, stream=7).integers(0, 1 << 30, size=3).tolist()


def test_seed_blocks_cover_the_seeds_in_order():
    seeds = np.arange(1000, 1000 + 70)
    blocks = seed_blocks(seeds, 16)
    assert [len(b) for b in blocks] == [16, 16, 16, 16, 6]
    assert np.array_equal(np.concatenate(blocks), seeds)
    assert [len(b) for b in seed_blocks(seeds[:5], 16)] == [5]
    with pytest.raises(ValueError, match="non-empty"):
        seed_blocks([], 16)
    with pytest.raises(ValueError, match="block_runs"):
        seed_blocks(seeds, 0)


def test_block_rng_depends_on_the_block_only():
    blocks = seed_blocks(np.arange(64), 16)
    forward = [_block_draw(b) for b in blocks]
    backward = [_block_draw(b) for b in reversed(blocks)][::-1]
    assert forward == backward  # the order the blocks run in changes nothing
    assert len({tuple(d) for d in forward}) == len(blocks)  # each block its own stream
    assert _block_draw(blocks[0]) != block_rng(blocks[0], stream=8).integers(0, 1 << 30, size=3).tolist()


def test_serial_map_keeps_task_order_and_shares_inputs():
    eng = Engine()
    assert eng.kind == "serial" and eng.config() == {"engine": "serial", "workers": 1, "ray_address": None,
                                                      "block_runs": BLOCK_RUNS}
    assert eng.map(_square_plus, [(3,), (1,), (2,)], shared=(10,)) == [19, 11, 14]
    # `first` changes when a task runs, never the order of the results
    assert eng.map(_square_plus, [(3,), (1,), (2,)], shared=(10,), first=(2, 9, 2)) == [19, 11, 14]


@pytest.mark.parametrize("kw, msg", [({"workers": 0}, "--workers must be an integer >= 1"),
                                     ({"workers": True}, "--workers must be an integer >= 1"),
                                     ({"block_runs": 0}, "--block-runs must be an integer >= 1"),
                                     ({"address": " "}, "--ray-address is empty")])
def test_engine_rejects_bad_settings(kw, msg):
    with pytest.raises(ValueError, match=msg):
        Engine(**kw)


def test_blocks_match_one_call_when_aligned_to_the_chunk(monkeypatch):
    """A block that is a whole number of make_eval_set's chunks is simulated and tracked exactly as
    in one call over all the seeds (so --workers 1 gives the same numbers as before the engine)."""
    assert BLOCK_RUNS % data._CHUNK == 0
    monkeypatch.setattr(data, "_CHUNK", 4)
    cfg = SwarmConfig(n_uavs=2, dims=3)
    seeds = data.split_seeds("test", 20, 1)
    whole = data.make_eval_set(cfg, seeds, horizon_steps=30)
    blocked = eval_set(Engine(block_runs=8), cfg, seeds, horizon_steps=30)
    for k in ("hist_p", "hist_v", "true_p0", "true_v0", "future_p", "seeds", "t0_s"):
        assert np.array_equal(getattr(whole, k), getattr(blocked, k)), k
    assert blocked.meta == whole.meta and blocked.meta["n_runs"] == 20
    blocks = seed_blocks(seeds, 8)
    parts = [whole.subset(np.isin(whole.seeds, b)) for b in blocks]
    assert np.array_equal(merge_eval_sets(parts[::-1]).seeds, np.concatenate(blocks[::-1]))  # merged as given


def test_without_ray_workers_is_one_line_exit_2(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # how Python blocks an import: `import ray` raises ImportError
    assert main(["reproduce", "predictors", "--runs", "4", "--methods", "cv", "--workers", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pip install -e '.[cluster]'" in err and "--workers 1" in err


def test_unreachable_cluster_is_one_line_exit_2(capsys):
    with socket.socket() as s:  # a port that was free a moment ago: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert main(["reproduce", "predictors", "--runs", "4", "--methods", "cv", "--ray-address", f"127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no Ray head answers" in err
    assert main(["reproduce", "covert", "--runs", "4", "--ray-address", "nohostport"]) == 2
    assert "expected HOST:PORT" in capsys.readouterr().err


def _json_without_engine(path):
    d = json.loads(path.read_text())
    cfg = d.pop("config")
    return d, {k: v for k, v in cfg.items() if k not in ENGINE_KEYS}, cfg


def test_covert_reproduce_same_json_on_local_ray_with_2_workers(tmp_path):
    """The sweep (seed blocks of 16 runs, one task per predictor) serially and as Ray tasks (oracle,
    a frontier predictor, submitted before ct: the results stay in the order given)."""
    argv = ["reproduce", "covert", "--runs", "32", "--val-runs", "32", "--figures", "headline", "--block-runs", "16",
            "--predictors", "ct,oracle", "--no-progress"]
    assert main([*argv, "--json", str(tmp_path / "serial.json")]) == 0
    assert main([*argv, "--json", str(tmp_path / "ray.json"), "--workers", "2"]) == 0
    serial, serial_cfg, s_eng = _json_without_engine(tmp_path / "serial.json")
    on_ray, ray_cfg, r_eng = _json_without_engine(tmp_path / "ray.json")
    assert (s_eng["engine"], s_eng["workers"], r_eng["engine"], r_eng["workers"]) == ("serial", 1, "ray-local", 2)
    assert serial_cfg == ray_cfg and serial_cfg["block_runs"] == 16
    assert serial == on_ray
    assert serial["fixed"]["ct"]["runs"] == 32 and list(serial["adaptive"]) == ["ct", "oracle"]


def test_engine_module_reports_missing_ray_cleanly(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(EngineUnavailable, match="cluster"), Engine(workers=2):
        pass
    assert sweep.Engine(workers=1).__enter__().kind == "serial"  # the serial engine needs no Ray


def test_train_seed_sweep_matches_single_runs(tmp_path, capsys):
    import torch

    tiny = ["train", "--method", "gru", "--dims", "2", "--uavs", "2", "--minutes", "1", "--epochs", "1",
            "--train-runs", "12", "--windows-per-run", "2", "--val-runs", "4"]
    assert main([*tiny, "--seeds", "2,1", "--out", str(tmp_path / "gru_s{seed}.pt")]) == 0
    assert main([*tiny, "--seed", "1", "--out", str(tmp_path / "single.pt")]) == 0
    load = lambda name: torch.load(tmp_path / name, weights_only=False)
    s1, s2, single = load("gru_s1.pt"), load("gru_s2.pt"), load("single.pt")
    assert s1["training"]["sweep"] == {"seeds": [2, 1], "engine": "serial", "workers": 1}
    assert all(torch.equal(s1["state_dict"][k], v) for k, v in single["state_dict"].items())
    assert not all(torch.equal(s2["state_dict"][k], v) for k, v in single["state_dict"].items())
    assert main([*tiny, "--seeds", "1,1", "--out", str(tmp_path / "x{seed}.pt")]) == 2
    assert main([*tiny, "--seeds", "1", "--out", str(tmp_path / "x.pt")]) == 2
    assert "must hold {seed}" in capsys.readouterr().err
