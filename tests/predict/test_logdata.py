"""Windows from a real MCAP log (written by link.mcap_io.McapRecorder, read back by mcap)."""
import numpy as np
import pytest

from link.mcap_io import McapRecorder
from link.swarm import SwarmConfig, init_state, rollout
from predict.data import make_eval_set
from predict.logdata import concat_sets, eval_set_from_log
from tracking.batch import track_runs
from tracking.types import Track, TrackSet


def _write_log(path, cfg, seed=11, n=300, drop_tick=None):
    p, v = rollout(cfg, init_state(cfg, [seed]), n)
    tr = track_runs(p, cfg.dt_s, 5.0, seed)
    with McapRecorder(path) as rec:
        for k in range(n):
            t_ns = 1_000_000_000 + k * 100_000_000
            if k == drop_tick:
                continue
            ts = TrackSet(t_ns, tuple(Track(i + 1, t_ns, tr.p_enu_m[0, k, i], tr.v_enu_m_s[0, k, i], np.eye(6), k * 0.1)
                                      for i in range(cfg.n_uavs)))
            rec.write(ts, t_ns)
            rec.write_json("/truth", "covert.Truth", {"type": "object"},
                           {"t_ns": t_ns + 3_000_000, "uav": [1, 2, 3, 4], "p_enu_m": p[0, k].tolist(),
                            "v_enu_m_s": v[0, k].tolist()}, t_ns + 3_000_000)
    return p, tr


def test_windows_from_log_match_the_run(tmp_path):
    cfg = SwarmConfig()
    p, tr = _write_log(tmp_path / "run.mcap", cfg)
    es = eval_set_from_log(tmp_path / "run.mcap", horizon_steps=50, stride_steps=20, track_future_steps=5)
    n0 = 7  # the first window ends at tick W-1
    np.testing.assert_allclose(es.hist_p[0, -1], tr.p_enu_m[0, n0])
    np.testing.assert_allclose(es.future_p[0, :, 49], p[0, n0 + 50])
    np.testing.assert_allclose(es.true_p0[1], p[0, n0 + 20])
    assert es.track_future_p.shape == (len(es), 5, 4, 3)
    both = concat_sets(es, es)
    assert len(both) == 2 * len(es)
    sim = make_eval_set(cfg, [1], horizon_steps=50, track_future_steps=5)
    assert len(concat_sets(sim, es)) == len(es) + 1


def test_gap_in_the_log_is_not_bridged(tmp_path):
    cfg = SwarmConfig()
    _write_log(tmp_path / "gap.mcap", cfg, n=120, drop_tick=60)
    with pytest.raises(ValueError, match="no window"):
        eval_set_from_log(tmp_path / "gap.mcap", horizon_steps=100)
    es = eval_set_from_log(tmp_path / "gap.mcap", horizon_steps=40, stride_steps=1)
    assert len(es) > 0 and np.all(np.diff(es.t0_s) > 0)


def test_log_without_truth(tmp_path):
    path = tmp_path / "none.mcap"
    with McapRecorder(path) as rec:
        rec.write_json("/nodes", "covert.Nodes", {"type": "object"}, {"t_ns": 1, "node": [], "p_enu_m": []}, 1)
    with pytest.raises(ValueError, match="no /tracks"):
        eval_set_from_log(path)


def test_training_reads_a_log(tmp_path):
    from predict.train import train

    cfg = SwarmConfig()
    _write_log(tmp_path / "run.mcap", cfg, n=200)
    ck = train("gkae_paper", minutes=0.2, epochs=3, train_runs=8, windows_per_run=2, val_runs=8,
               horizon_steps=50, batch_size=16, tau=3, progress=False, logs=[tmp_path / "run.mcap"])
    n_log = len(eval_set_from_log(tmp_path / "run.mcap", horizon_steps=50, track_future_steps=3))
    assert ck["data"]["n_train_samples"] == 16 + n_log and ck["data"]["logs"] == [str(tmp_path / "run.mcap")]
    with pytest.raises(ValueError, match="L=3"):
        train("gru", n_uavs=3, minutes=0.1, epochs=1, train_runs=4, windows_per_run=1, val_runs=4,
              horizon_steps=50, progress=False, logs=[tmp_path / "run.mcap"])
