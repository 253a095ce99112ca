"""The selector keeps one guard for every L, so a UAV's scores (by sysid) survive a change of L."""
import numpy as np

from predict.selector import PredictorSelector
from tracking.types import Track, TrackSet

DT = 0.1


def _tick(k, uavs, rng):
    """UAV 1 hovers with a noisy velocity (hold is right for it), the others fly straight lines."""
    t_ns = int(round(k * DT * 1e9))
    tracks = []
    for u in uavs:
        if u == 1:
            p, v = np.array([0.0, 0.0, 50.0]) + rng.normal(0, 0.3, 3), rng.normal(0, 4.0, 3)
        else:
            v = np.array([12.0, 3.0 * u, 0.0])
            p = np.array([100.0 * u, -50.0 * u, 80.0]) + v * k * DT
        tracks.append(Track(u, t_ns, p, v, np.eye(6), k * DT))
    return TrackSet(t_ns, tuple(tracks))


def test_one_guard_keeps_each_uavs_scores_when_a_uav_appears_and_leaves():
    sel = PredictorSelector("guard", 3)
    rng = np.random.default_rng(1)
    g4, label = sel.get(4)
    assert label == "guard" and sel.get(5)[0] is g4 and sel.get(64)[0] is g4
    served = {}
    for k in range(160):  # UAV 5 is tracked from 8 to 12 s: L = 4 -> 5 -> 4
        uavs = (1, 2, 3, 4, 5) if 80 <= k < 120 else (1, 2, 3, 4)
        ts = _tick(k, uavs, rng)
        pred, _ = sel.get(len(uavs))
        w = pred.window(ts, 30, DT)
        served[k] = dict(zip(uavs, pred.forecast_windows([w], 30, DT)[0].served))
    assert served[79][1] == "hold"
    assert served[80][1] == "hold"  # the first tick at L = 5: UAV 1's evidence came along
    assert served[80][5] == g4.default  # the new UAV has none yet
    assert served[120][1] == "hold" and served[159][1] == "hold"
    assert all("gkae_l4" not in s.values() for k, s in served.items() if 80 <= k < 120)  # it sits L = 5 out
    s1 = g4.scores(1)
    assert s1 is not None and s1["hold"] < 0.2 * s1["cv"]
    assert g4.scores(5) is None  # gone 4 s, longer than one horizon (3 s): forgotten
