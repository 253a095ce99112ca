"""The CU's default allocator: the shipped calibrated margin, learning online (covert.cu.margins)."""
from __future__ import annotations

import argparse
import json
from dataclasses import replace

import numpy as np
import pytest

from covert.adaptive import AdaptiveAllocator, Margin
from covert.cu.commands.run import add_cu_arguments, config_from_args
from covert.cu.config import CUConfig
from covert.cu.driver import run_loop
from covert.cu.loop import CentralUnit
from covert.cu.margins import SHIPPED, check_margin, load_margin, resampled
from covert.cu.sinks import SummarySink
from covert.cu.summary import SummaryAccumulator
from covert.failsafe import FailSafeAllocator
from covert.online import OnlineAdaptiveAllocator
from covert.types import Nodes, uniform_nodes_p
from tests.covert.test_loop import _ListSource, _scene


def _args(*argv):
    ap = argparse.ArgumentParser()
    add_cu_arguments(ap)
    return ap.parse_args(list(argv))


def test_the_default_cu_runs_the_shipped_calibration_online():
    cfg = CUConfig()
    assert cfg.allocator == "adaptive-online" and cfg.margin_file == "shipped"
    cu = CentralUnit.from_config(cfg, nodes=Nodes((1, 2), np.array([[0.0, 0, 0], [100.0, 0, 0]])))
    assert isinstance(cu.allocator, FailSafeAllocator)
    inner = cu.allocator.inner
    assert isinstance(inner, OnlineAdaptiveAllocator)
    shipped = json.loads(SHIPPED.read_text())
    assert shipped["target"] == 0.01 and shipped["n_runs"] >= 2000 and shipped["turn_rad_s"] is None
    m = inner.margin
    assert np.allclose(m.radius_h_m, shipped["radius_h_m"]) and m.dt_s == shipped["dt_s"]
    # the reach bound's top speed raised from the swarm's 20 m/s to --vmax (30 m/s)
    assert shipped["v_max_m_s"] == 20.0 and m.v_max_m_s == cfg.vmax_m_s == 30.0
    # ... and vertically (the swarm's calibration has none: it holds its altitude; a plane dives)
    assert shipped["vz_max_m_s"] == 0.0 and m.vz_max_m_s == 30.0
    assert cu.allocator.reach_floor  # the fail-safe raises it further to 1.5 x the fastest speed seen


def test_a_vehicle_faster_than_vmax_raises_the_reach_ball():
    """A UAV tracked at 40 m/s (a plane, faster than --vmax 30): the inner margin's reach ball grows
    at 1.5 x 40 m/s, so no node is told more than that ball allows; the swarm-only kinematic bound
    (exact speed) is never touched."""
    from covert.failsafe import FailSafeAllocator
    from predict.types import Forecast
    from tracking.types import Track, TrackSet
    m = load_margin("shipped", dt_s=0.1, horizon_steps=100, vmax_m_s=30.0)
    t0 = 1_700_000_000 * 10**9
    nodes = Nodes(tuple(range(1, 26)), np.c_[uniform_nodes_p(25, 500.0, np.random.default_rng(2))[:, :2], np.zeros(25)])
    p0 = np.array([250.0, 250.0, 80.0])
    v = np.array([40.0, 0.0, 0.0])
    pred = p0 + v * (np.arange(1, 101) * 0.1)[:, None]  # straight on: the forecast stays with it
    plans = {}
    for floor in (False, True):
        fs = FailSafeAllocator(AdaptiveAllocator(m), reach_floor=floor)
        for k in range(12):  # confirmed, fresh, fast
            t = t0 + k * 10**8
            tr = TrackSet(t, (Track(1, t, p0 + v * k * 0.1, v, np.eye(6), 10.0, "confirmed", t),))
            fc = Forecast(t, "cv", 0.1, (1,), (pred + v * k * 0.1)[None])
            plans[floor] = fs.allocate_tick(t, tr, fc, nodes)
        assert fs.tick_stats["mode"] == "normal"
    assert fs.inner.reach_floor_m_s == pytest.approx(60.0)
    lo, hi = plans[True].power_w, plans[False].power_w
    assert np.all(lo <= hi + 1e-12) and np.any(lo < 0.9 * hi)
    kin = replace(m, turn_rad_s=0.3, v_max_m_s=20.0)  # --swarm-kinematics: the exact speed stays
    a = AdaptiveAllocator(kin)
    object.__setattr__(a, "reach_floor_m_s", 60.0)
    fc = Forecast(t0, "cv", 0.1, (1,), pred[None])
    assert np.array_equal(a.allocate(fc, nodes).power_w, AdaptiveAllocator(kin).allocate(fc, nodes).power_w)


def test_a_faster_reach_bound_only_lowers_the_limits():
    """Why raising V_max keeps the calibration's guarantee: every node's limit can only fall."""
    m = Margin.load(SHIPPED)
    rng = np.random.default_rng(11)
    pred = rng.uniform(0, 500, (8, 4, 1, 3)) + np.cumsum(rng.normal(0, 2, (8, 4, 100, 3)), axis=2)
    nodes = np.c_[uniform_nodes_p(25, 500.0, rng)[:, :2], np.zeros(25)]
    slow = AdaptiveAllocator(m).transmit_w(pred, nodes)
    fast = AdaptiveAllocator(replace(m, v_max_m_s=30.0)).transmit_w(pred, nodes)
    assert np.all(fast <= slow + 1e-12) and np.any(fast < slow * 0.99)


def test_margin_keywords_and_files(tmp_path, capsys):
    assert load_margin("linear", dt_s=0.1, horizon_steps=100, vmax_m_s=30.0) is None
    assert load_margin(None, dt_s=0.1, horizon_steps=100, vmax_m_s=30.0) is None  # older logs: linear
    kept = load_margin("shipped", dt_s=0.1, horizon_steps=100, vmax_m_s=30.0, swarm_kinematics=True)
    assert kept.v_max_m_s == 20.0  # the swarm's own speed kept with --swarm-kinematics
    assert capsys.readouterr().err == ""
    bad = tmp_path / "m.json"
    bad.write_text('{"dt_s": 0.1}')
    with pytest.raises(ValueError, match="is not a margin file"):
        check_margin(str(bad))
    with pytest.raises(ValueError, match="No such file.*shipped, linear"):
        check_margin(str(tmp_path / "none.json"))


def test_another_rate_resamples_by_lead_time(capsys):
    m = Margin.load(SHIPPED)
    got = load_margin("shipped", dt_s=0.2, horizon_steps=100, vmax_m_s=30.0)
    assert "resampled by lead time to 100 steps of 0.2 s" in capsys.readouterr().err
    assert got.dt_s == 0.2 and got.horizon_steps == 100
    assert got.radius_h_m[4] == pytest.approx(m.radius_h_m[9])  # 1 s ahead either way
    assert got.radius_h_m[49] == pytest.approx(m.radius_h_m[99])  # 10 s
    tail = got.radius_h_m[50:]  # beyond 10 s: extended at the last second's slope, never shrinking
    assert np.all(np.diff(tail) > 0) and tail[-1] > 1.5 * m.radius_h_m[-1]
    same = resampled(m, 0.1, 100)
    assert np.allclose(same.radius_h_m, m.radius_h_m) and np.allclose(same.radius_z_m, m.radius_z_m)


def test_margin_floor_reaches_the_learner():
    """--margin-floor picks how far the learned shape may fall below the calibrated one (covert.online)."""
    nodes = Nodes((1, 2), np.array([[0.0, 0, 0], [100.0, 0, 0]]))
    assert CentralUnit.from_config(config_from_args(_args()), nodes=nodes).allocator.inner.online.floor == "evidence"
    cfg = config_from_args(_args("--margin-floor", "calibrated"))
    assert cfg.margin_floor == "calibrated"
    assert CentralUnit.from_config(cfg, nodes=nodes).allocator.inner.online.floor == "calibrated"
    with pytest.raises(ValueError, match="margin_floor 'never'"):
        CUConfig(margin_floor="never")
    with pytest.raises(SystemExit):
        _args("--margin-floor", "never")


def test_lambda_alone_asks_for_the_fixed_allocator():
    assert config_from_args(_args("--lambda", "0.3")).allocator == "fixed"
    assert config_from_args(_args()).allocator == "adaptive-online"
    with pytest.raises(ValueError, match="--lambda 0.3 is the descaling factor of --allocator fixed"):
        config_from_args(_args("--lambda", "0.3", "--allocator", "adaptive"))
    # a recorded configuration (replay) carries both fields: taken as it is
    cfg = config_from_args(_args(), lambda_=0.5, allocator="adaptive")
    assert cfg.allocator == "adaptive"


def test_default_cu_is_covert_on_a_held_out_swarm_stream():
    """The CU as shipped (guard forecasts, the shipped margin learning online, the fail-safe) on 4
    vehicles of a 7-UAV swarm (the others unheard; a seed none of its parts was trained or
    calibrated on): P_det against the truth, used power. Here the fixed λ = 0.5 is detected on 49 %
    of its plans and the online learner from the uncalibrated linear margin on 10 %; the default
    on none, at 0.54 used power."""
    cfg = CUConfig(origin="-35.363261,149.16523,584.0", nodes_n=25, nodes_seed=4)
    nodes = Nodes(tuple(range(1, 26)), uniform_nodes_p(25, cfg.area_m, np.random.default_rng(4)))
    cu = CentralUnit.from_config(cfg, nodes=nodes)
    acc = SummaryAccumulator(cfg.to_dict())
    assert run_loop(_ListSource(_scene(320, lambda k: [1, 2, 3, 4], seed=90_017)), cu, [SummarySink(acc)]) == 320
    s = acc.result()
    assert s["pdet_ticks"] >= 150 and s["reference"] == "truth"
    assert s["pdet"] <= 0.02 and s["power_fraction"] >= 0.4, s


def test_an_allocation_slower_than_half_a_tick_is_said_once():
    """The adaptive allocators' cost grows with UAVs x nodes: 20 000 nodes under 4 UAVs take more than
    half a 10 Hz tick (about 120 ms with the pruning of covert.adaptive, 270 ms without); the CU says
    so once, in a tick notice."""
    from covert.cu.config import CUConfig as Cfg
    cfg = Cfg(origin="-35.363261,149.16523,584.0", nodes_n=20000, predictor="cv")
    cu = CentralUnit.from_config(cfg, nodes=Nodes(tuple(range(1, 20001)), uniform_nodes_p(20000, 500.0, np.random.default_rng(3))))
    said = []
    for st in _scene(20, lambda k: [1, 2, 3, 4], seed=7):
        tick = cu.tick(st.t_ns, st.datagrams, st.truth)
        said += [n for n in tick.notices if "more than half a tick" in n]
    assert len(said) == 1 and "20000 nodes" in said[0] and "--allocator" in said[0]
    fixed = CentralUnit.from_config(cfg.with_(allocator="fixed"), nodes=cu.nodes)
    assert not any("half a tick" in n for st in _scene(20, lambda k: [1, 2, 3, 4], seed=7)
                   for n in fixed.tick(st.t_ns, st.datagrams, st.truth).notices)
