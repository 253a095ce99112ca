import numpy as np
import pytest

from predict.metrics import eps_by_step_m2, summarise
from predict.registry import NAMES, available, get_predictor
from predict.types import Forecast, Predictor
from tracking.types import Track, TrackSet


def _trackset(p, v, t_ns=0):
    return TrackSet(t_ns, tuple(Track(i + 1, t_ns, p[i], v[i], np.eye(6), 1.0) for i in range(len(p))))


def test_cv_straight_line_exact():
    p0, v0 = np.array([[0.0, 0, 100]]), np.array([[20.0, 0, 0]])
    out = get_predictor("cv").predict_batch(p0[None, None], v0[None, None], 10)
    np.testing.assert_allclose(out[0, 0, :, 0], 2.0 * np.arange(1, 11))


def test_ct_recovers_a_circle():
    w, V, dt = 0.2, 20.0, 0.1
    t = np.arange(8) * dt
    hv = np.stack([V * np.cos(w * t), V * np.sin(w * t), 0 * t], -1)[None, :, None]  # (1, 8, 1, 3)
    hp = np.zeros_like(hv)
    hp[0, :, 0] = np.stack([V / w * np.sin(w * t), V / w * (1 - np.cos(w * t)), 0 * t + 80], -1)
    out = get_predictor("ct").predict_batch(hp, hv, 50)
    tf = t[-1] + np.arange(1, 51) * dt
    truth = np.stack([V / w * np.sin(w * tf), V / w * (1 - np.cos(w * tf))], -1)
    np.testing.assert_allclose(out[0, 0, :, :2], truth, atol=1e-6)


def test_oracle_from_true_state_is_exact(test_set3):
    es = test_set3
    o = get_predictor("oracle")
    p = o.predict_batch(es.true_p0[:, None], es.true_v0[:, None], 100)
    assert eps_by_step_m2(p, es.future_p).max() < 1e-12


def test_ordering_on_tracked_inputs(test_set3):
    es = test_set3
    r = {n: summarise(get_predictor(n).predict_batch(es.hist_p, es.hist_v, 100), es.future_p)["eps_mean_m2"]
         for n in ("cv", "ct", "oracle")}
    assert r["oracle"] < r["ct"] < r["cv"]


@pytest.mark.parametrize("name", ["cv", "ct", "oracle"])
def test_forecast_interface(name):
    pr = get_predictor(name, n_uavs=3)
    assert isinstance(pr, Predictor)
    p = np.array([[0.0, 0, 100], [100, 0, 100], [0, 100, 100]])
    v = np.array([[20.0, 0, 0], [0, 20, 0], [-20, 0, 0]])
    for k in range(3):
        f = pr.forecast(_trackset(p + k * 0.1 * v, v, k * 100_000_000), horizon_steps=25)
    assert isinstance(f, Forecast) and f.p_enu_m.shape == (3, 25, 3) and f.uav == (1, 2, 3)
    pr.reset()
    with pytest.raises(ValueError):
        pr.forecast(_trackset(p, v), horizon_steps=0)


def test_registry_errors():
    with pytest.raises(ValueError, match="unknown predictor"):
        get_predictor("kalman")
    with pytest.raises(ValueError, match="dims"):
        get_predictor("cv", dims=4)
    with pytest.raises(FileNotFoundError, match="covert train"):
        get_predictor("gru", n_uavs=13)
    assert {"cv", "ct", "oracle"} <= set(available(13, 3)) and set(available(4, 3)) <= set(NAMES)


def test_bad_history_shape():
    with pytest.raises(ValueError, match=r"\(B, W, L, 3\)"):
        get_predictor("cv").predict_batch(np.zeros((2, 4, 3)), np.zeros((2, 4, 3)), 5)
