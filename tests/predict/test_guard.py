"""The serving-time guard: per-UAV scoring on the realised (tracked) positions, and the choice."""
import numpy as np
import pytest

from link.families import family_batch
from predict.data import family_seeds
from predict.guard import GuardPredictor, HoldPredictor, guarded, replay_runs
from predict.metrics import eps_mean_m2
from predict.physical import ConstantVelocityPredictor
from predict.types import Forecast
from tracking.batch import track_runs
from tracking.types import Track, TrackSet

DT = 0.1


def _tracks(k, p, v, uavs):
    return TrackSet(int(round(k * DT * 1e9)), tuple(Track(u, int(round(k * DT * 1e9)), p[i], v[i], np.eye(6), k * DT)
                                                    for i, u in enumerate(uavs)))


def test_guard_serves_each_uav_the_candidate_that_was_right_for_it():
    """UAV 3 flies a straight line (cv exact), UAV 7 hovers and jitters in place (hold best)."""
    rng = np.random.default_rng(0)
    g = GuardPredictor({"cv": ConstantVelocityPredictor(), "hold": HoldPredictor()}, default="cv", mode="best")
    mix = GuardPredictor({"cv": ConstantVelocityPredictor(), "hold": HoldPredictor()}, default="cv")
    uavs = (3, 7)
    served = []
    for k in range(60):
        p = np.array([[10.0 * k * DT, 0.0, 100.0], [200.0, 200.0, 80.0] + rng.normal(0, 0.5, 3)])
        v = np.array([[10.0, 0.0, 0.0], rng.normal(0, 3.0, 3)])  # the hover's noisy velocity misleads cv
        fc = g.forecast(_tracks(k, p, v, uavs), horizon_steps=30, dt_s=DT)
        fm = mix.forecast(_tracks(k, p, v, uavs), horizon_steps=30, dt_s=DT)
        served.append(fc.served)
    assert served[0] == ("cv", "cv")  # no evidence yet: the default
    assert served[-1] == ("cv", "hold")
    assert fc.predictor == "guard" and fc.p_enu_m.shape == (2, 30, 3)
    # the hovering UAV's forecast is exactly hold's, the other cv's
    np.testing.assert_allclose(fc.p_enu_m[1], np.repeat(p[1][None], 30, 0))
    np.testing.assert_allclose(fc.p_enu_m[0, -1], p[0] + 30 * DT * v[0])
    s = g.scores(7)
    assert s["hold"] < 0.1 * s["cv"]
    assert fc.spread_m is not None and fc.spread_m.shape == (2, 30)  # 3 s horizon: every lead seen
    assert fc.spread_m[0, -1] < 1e-6 < fc.spread_m[1, -1]
    # the mix weights 1/score²: the exact cv dominates UAV 3; UAV 7 sits close to hold, far from cv
    assert fm.served == ("cv", "hold")
    np.testing.assert_allclose(fm.p_enu_m[0], fc.p_enu_m[0], atol=1e-6)
    d_hold = np.abs(fm.p_enu_m[1, -1] - p[1]).max()
    d_cv = np.abs(fm.p_enu_m[1, -1] - (p[1] + 30 * DT * v[1])).max()
    assert d_hold < 0.2 * d_cv


def test_served_survives_json_and_old_records_read_back():
    fc = Forecast(5, "guard", 0.1, (1, 2), np.zeros((2, 3, 3)), None, ("gkae", "cv"))
    back = Forecast.from_json(fc.to_json())
    assert back.served == ("gkae", "cv")
    old = Forecast(5, "cv", 0.1, (1, 2), np.zeros((2, 3, 3)))
    assert "served" not in old.to_json() and Forecast.from_json(old.to_json()).served is None
    bad = dict(fc.to_json(), served=["cv"])
    with pytest.raises(ValueError, match="1 names for 2 UAVs"):
        Forecast.from_json(bad)


def test_guard_refuses_bad_set_up():
    with pytest.raises(ValueError, match="at least one candidate"):
        GuardPredictor({})
    with pytest.raises(ValueError, match="not a candidate"):
        GuardPredictor({"cv": ConstantVelocityPredictor()}, default="gkae")
    with pytest.raises(ValueError, match="mode must be"):
        GuardPredictor({"cv": ConstantVelocityPredictor()}, mode="vote")


def test_guard_tracks_a_changing_set_of_uavs():
    g = guarded(None)
    for k in range(30):
        uavs = (1, 2, 3) if k < 15 else (2, 3)
        p = np.array([[k * 1.0, 0, 100], [0, k * 2.0, 100], [50, 50, 100]], float)[[u - 1 for u in uavs]]
        fc = g.forecast(_tracks(k, p, np.zeros_like(p), uavs), horizon_steps=20, dt_s=DT)
        assert fc.uav == uavs and len(fc.served) == len(uavs)
    empty = g.forecast(TrackSet(31 * 10**8, ()), horizon_steps=20, dt_s=DT)
    assert empty.uav == () and empty.p_enu_m.shape == (0, 20, 3)


@pytest.mark.parametrize("family", ["near_hover", "figure_eights"])
def test_guarded_trivial_forecasts_are_no_worse_than_the_better_trivial_one(family):
    """Held-out seeds of two families, tracked: ct/cv/hold behind the guard against cv and hold."""
    _, p, _ = family_batch(family, family_seeds("test", 3), 3, 45, DT, 3)
    tr = track_runs(p, DT, 5.0, 3)
    r = replay_runs(guarded(None), p, tr.p_enu_m, tr.v_enu_m_s, DT, 100, eval_from_s=15.0)
    e = {k: float(eps_mean_m2(v, DT).mean()) for k, v in r["eps"].items()}
    assert e["served"] <= 1.05 * min(e["cv"], e["hold"]), e
    assert abs(sum(r["served_share"].values()) - 1.0) < 1e-9
