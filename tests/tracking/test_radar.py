"""RadarModel: pass-through, noise, missed reports, latency, clutter, validation."""
from __future__ import annotations

import numpy as np
import pytest

from tracking.radar import CLUTTER_SYSID, RadarConfig, RadarModel, truth_reports

DT_NS = 100_000_000


def _truth(k, L=4):
    return truth_reports(k * DT_NS, np.arange(L * 3, dtype=float).reshape(L, 3) + k)


def test_zero_settings_pass_reports_through_unchanged():
    radar = RadarModel(RadarConfig(sigma_m=0.0))
    reps = _truth(3)
    out = radar.observe(3 * DT_NS, reps)
    assert len(out) == len(reps) and all(a is b for a, b in zip(out, reps))


def test_noise_has_the_configured_sigma_and_is_seeded():
    a, b = RadarModel(RadarConfig(sigma_m=5.0, seed=1)), RadarModel(RadarConfig(sigma_m=5.0, seed=1))
    errs = []
    for k in range(500):
        reps = _truth(k)
        out, out2 = a.observe(k * DT_NS, reps), b.observe(k * DT_NS, reps)
        np.testing.assert_array_equal([r.p_enu_m for r in out], [r.p_enu_m for r in out2])
        errs.append([o.p_enu_m - r.p_enu_m for o, r in zip(out, reps)])
        assert [o.sysid for o in out] == [1, 2, 3, 4]
    assert abs(np.std(errs) - 5.0) < 0.15 and abs(np.mean(errs)) < 0.15


def test_missed_reports_follow_p_detect():
    radar = RadarModel(RadarConfig(sigma_m=0.0, p_detect=0.7, seed=2))
    n = sum(len(radar.observe(k * DT_NS, _truth(k))) for k in range(500))
    assert abs(n / 2000 - 0.7) < 0.03
    assert radar.stats["missed"] == 2000 - n


def test_latency_delays_delivery_and_keeps_measurement_time():
    radar = RadarModel(RadarConfig(sigma_m=0.0, latency_s=0.25))
    got = {k: radar.observe(k * DT_NS, _truth(k)) for k in range(10)}
    assert got[0] == got[1] == got[2] == []
    assert [r.t_ns for r in got[3]] == [0] * 4 and [r.t_ns for r in got[9]] == [6 * DT_NS] * 4


def test_clutter_rate_and_identity():
    radar = RadarModel(RadarConfig(sigma_m=0.0, clutter_per_s=20.0, seed=3))
    out = [r for k in range(300) for r in radar.observe(k * DT_NS, _truth(k))]
    clutter = [r for r in out if r.sysid == CLUTTER_SYSID]
    assert abs(len(clutter) - 20.0 * 29.9) < 4 * np.sqrt(20 * 29.9)
    pos = np.array([r.p_enu_m for r in clutter])
    assert pos[:, :2].min() >= 0 and pos[:, :2].max() <= 500 and 50 <= pos[:, 2].min()
    assert len(out) - len(clutter) == 1200


@pytest.mark.parametrize("kw, match", [
    ({"sigma_m": -1.0}, "sigma_m"), ({"p_detect": 1.5}, "p_detect"),
    ({"latency_s": -0.1}, "latency_s"), ({"clutter_per_s": -2.0}, "clutter_per_s"),
    ({"clutter_box_m": ((0, 1), (0, 1))}, "clutter_box_m"),
])
def test_bad_config(kw, match):
    with pytest.raises(ValueError, match=match):
        RadarConfig(**kw)


def test_truth_reports_shapes():
    reps = truth_reports(5, np.zeros((3, 3)), sysids=[7, 8, 9])
    assert [r.sysid for r in reps] == [7, 8, 9] and reps[0].t_ns == 5
    with pytest.raises(ValueError, match="matching shapes"):
        truth_reports(0, np.zeros((3, 3)), sysids=[1])
