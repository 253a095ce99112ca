import numpy as np
import pytest
import torch

from predict.checkpoint import load_predictor, read_checkpoint, save_checkpoint
from predict.registry import get_predictor
from tracking.types import Track, TrackSet


def test_round_trip_rebuilds_the_same_model(tiny_ckpt, test_set3, tmp_path):
    path, ck = tiny_ckpt
    a = load_predictor(path, n_uavs=4, dims=3)
    p1 = a.predict_batch(test_set3.hist_p[:4], test_set3.hist_v[:4], 20)
    copy = save_checkpoint(read_checkpoint(path), tmp_path / "copy.pt")
    p2 = get_predictor("gkae_l4", 4, 3, checkpoint=copy).predict_batch(test_set3.hist_p[:4], test_set3.hist_v[:4], 20)
    np.testing.assert_array_equal(p1, p2)
    assert a.params == ck["params"] and a.epochs == ck["epochs"]
    for key in ("format_version", "model_config", "state_dict", "normalisation", "data", "best_val_eps_m2"):
        assert key in ck
    assert ck["data"]["dims"] == 3 and ck["data"]["n_uavs"] == 4 and ck["data"]["train_seeds"][1] < ck["data"]["val_seeds"][0]


def test_refuses_other_dims_and_L(tiny_ckpt):
    path, _ = tiny_ckpt
    with pytest.raises(ValueError, match="dims=3"):
        get_predictor("gkae_l4", 4, 2, checkpoint=path)
    with pytest.raises(ValueError, match="L=4"):
        get_predictor("gkae_l4", 7, 3, checkpoint=path)
    with pytest.raises(ValueError, match="not 'lstm'"):
        get_predictor("lstm", 4, 3, checkpoint=path)


def test_refuses_corrupt_files(tiny_ckpt, tmp_path):
    path, _ = tiny_ckpt
    torn = tmp_path / "torn.pt"
    torn.write_bytes(path.read_bytes()[: 2000])
    with pytest.raises(ValueError, match="corrupt"):
        load_predictor(torn)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match="corrupt"):
        load_predictor(junk)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(ValueError, match="not a covert predictor checkpoint"):
        load_predictor(other)
    with pytest.raises(FileNotFoundError):
        load_predictor(tmp_path / "missing.pt")


def test_forecast_from_tracksets_and_fallback(tiny_ckpt):
    g = load_predictor(tiny_ckpt[0])
    p = np.array([[100.0, 100, 80], [300, 100, 90], [100, 300, 100], [300, 300, 110]])
    v = np.array([[20.0, 0, 0], [0, 20, 0], [-20, 0, 0], [0, -20, 0]])
    ts = TrackSet(0, tuple(Track(i + 1, 0, p[i], v[i], np.eye(6), 3.0) for i in range(4)))
    f = g.forecast(ts, horizon_steps=20)
    assert f.p_enu_m.shape == (4, 20, 3) and f.spread_m.shape == (4, 20) and f.predictor == "gkae_l4"
    three = TrackSet(1, ts.tracks[:3])
    with pytest.raises(ValueError, match="trained for L=4 UAVs, got 3"):  # the CU's one fallback serves it
        g.forecast(three, horizon_steps=20)
    with pytest.raises(ValueError, match="horizon_steps"):
        g.predict_batch(np.zeros((1, 8, 4, 3)), np.zeros((1, 8, 4, 3)), 50)
