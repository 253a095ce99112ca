"""The CU loop in-process: real codec, radar, tracker, predictors, allocator; datagrams made from the
real swarm by the real encoder (no sockets here; the UDP path is covered by test_demo / test_cli_*)."""
from __future__ import annotations

import numpy as np
import pytest

from covert.cu.config import CUConfig
from covert.cu.driver import run_loop
from covert.cu.loop import CentralUnit
from covert.cu.sinks import McapSink, SummarySink
from covert.cu.sources import McapReplaySource, SourceTick
from covert.cu.summary import SummaryAccumulator
from covert.types import Nodes
from link.codec import encode_global_position_int, encode_heartbeat
from link.connection import Datagram
from link.geodesy import Origin
from link.mcap_io import McapRecorder, read_log
from link.swarm import Swarm, SwarmConfig
from predict import registry
from predict.selector import PredictorSelector

T0 = 1_700_000_000_000_000_000
DT_NS = 100_000_000


def _scene(n_ticks, uavs_at, seed=3, garbage_every=0):
    """SourceTicks from a 7-UAV swarm, with only the sysids `uavs_at(k)` on the air at tick k."""
    sw = Swarm(SwarmConfig(n_uavs=7, dims=3), seed=seed)
    origin = Origin()
    out = []
    for k in range(n_ticks):
        t = T0 + k * DT_NS
        dgs = []
        for sid in uavs_at(k):
            i = sid - 1
            if k % 10 == 0:
                dgs.append(Datagram(t - 2_000_000, encode_heartbeat(sid), ("127.0.0.1", 5000 + sid)))
            f = encode_global_position_int(sid, k * 100, sw.p_m[i], sw.v_m_s[i], origin, seq=k & 0xFF)
            dgs.append(Datagram(t - 1_000_000, f, ("127.0.0.1", 5000 + sid)))
        if garbage_every and k % garbage_every == 0:
            dgs.append(Datagram(t - 500_000, b"\xfd\x09garbage-bytes", ("127.0.0.1", 4999)))
        truth = {"t_ns": t - 1_000_000, "uav": list(uavs_at(k)),
                 "p_enu_m": [sw.p_m[s - 1].tolist() for s in uavs_at(k)],
                 "v_enu_m_s": [sw.v_m_s[s - 1].tolist() for s in uavs_at(k)]}
        out.append(SourceTick(t, tuple(dgs), (truth,)))
        sw.step()
    return out


class _ListSource:
    def __init__(self, ticks):
        self._ticks = ticks
        self.sim_sent = None

    def ticks(self):
        yield from self._ticks

    def close(self):
        pass


def _cu(**kw):
    cfg = CUConfig(predictor="gkae", origin=str(Origin()), **kw)  # the site the scene is encoded about
    return CentralUnit.from_config(cfg, Nodes.uniform(25, 500.0, seed=1)), cfg


def test_every_tick_has_tracks_forecast_and_plan_and_counts_bad_bytes():
    cu, cfg = _cu(allocator="fixed")
    ticks = [cu.tick(st.t_ns, st.datagrams, st.truth) for st in _scene(40, lambda k: [1, 2, 3, 4], garbage_every=7)]
    for t in ticks:
        assert t.tracks is not None and t.forecast is not None and t.plan is not None
        assert t.forecast.p_enu_m.shape == (len(t.tracks.tracks), cfg.horizon_steps, 3)
        assert t.plan.power_w.shape == (25, cfg.horizon_steps)
        assert t.stats["tracks"] == len(t.tracks.tracks)
        assert set(t.stats["latency_ms"]) >= {"decode_ms", "radar_ms", "track_ms", "predict_ms", "allocate_ms",
                                               "total_ms"}
    assert ticks[-1].tracks.uavs == [1, 2, 3, 4]
    c = ticks[-1].stats["counters"]
    assert c["decoder_positions"] == 160 and c["decoder_rejected"] == 6  # k = 0, 7, ..., 35
    # λ·P̂ is what the fixed allocator hands out
    plan = ticks[-1].plan
    assert np.allclose(plan.power_w, cfg.lambda_ * plan.safe_w)


def test_changing_swarm_uses_a_model_for_that_l_or_the_documented_fallback():
    def on_air(k):  # 4 UAVs, then UAV 4 vanishes (3), then 7
        return [1, 2, 3, 4] if k < 30 else ([1, 2, 3] if k < 70 else [1, 2, 3, 4, 5, 6, 7])

    cu, cfg = _cu(horizon_steps=30)
    ticks = [cu.tick(st.t_ns, st.datagrams, st.truth) for st in _scene(120, on_air)]
    seen = {}
    for t in ticks:
        L = len(t.tracks.tracks)
        expected = "gkae" if "gkae" in registry.available(max(L, 1), 3) else "ct"
        assert t.predictor == expected == t.forecast.predictor
        assert t.forecast.uav == tuple(t.tracks.uavs)
        seen.setdefault(L, set()).add(t.predictor)
    assert {4, 3, 7} <= set(seen)  # the tracker followed the vanishing and the new UAVs
    assert sum(cu.predictor_ticks.values()) == len(ticks)


class _StubRegistry:
    """A registry that has a 'gkae' only for L = 4 (tests the selection, not a model)."""

    NAMES = registry.NAMES
    PHYSICAL = registry.PHYSICAL

    def __init__(self):
        self.built = []

    def available(self, n_uavs, dims):
        return (["gkae"] if n_uavs == 4 else []) + list(self.PHYSICAL)

    def get_predictor(self, name, n_uavs=4, dims=3):
        self.built.append((name, n_uavs))
        return registry.get_predictor("cv" if name == "gkae" else name, n_uavs=n_uavs, dims=dims)


def test_selector_prefers_a_model_for_that_l_and_caches_it():
    reg = _StubRegistry()
    sel = PredictorSelector("gkae", 3, "ct", registry=reg)
    assert [sel.get(L)[1] for L in (4, 3, 4, 7, 3)] == ["gkae", "ct", "gkae", "ct", "ct"]
    assert reg.built == [("gkae", 4), ("ct", 3), ("ct", 7)]
    with pytest.raises(ValueError, match="unknown predictor"):
        PredictorSelector("transformer", 3)
    with pytest.raises(ValueError, match="must work for any L"):
        PredictorSelector("gkae", 3, fallback="gkae")


def test_log_replay_and_summary_from_one_code_path(tmp_path):
    """A run recorded to MCAP, replayed through McapReplaySource, gives the same tracks, forecasts
    and plans; the summary built from the log equals the live one."""
    scene = _scene(60, lambda k: [1, 2, 3, 4], garbage_every=9)
    logs = {}
    sums = {}
    for name, source in (("live", _ListSource(scene)), ("replay", None)):
        cu, cfg = _cu(horizon_steps=20)
        if source is None:
            source = McapReplaySource(logs["live"])
        acc = SummaryAccumulator(cfg.to_dict())
        path = tmp_path / f"{name}.mcap"
        with McapRecorder(path, metadata={"cu": cfg.to_dict()}) as rec:
            sinks = [McapSink(rec), SummarySink(acc)]  # run_loop writes /nodes before the first tick
            assert run_loop(source, cu, sinks) == 60
        logs[name], sums[name] = path, acc.result()
    for topic in ("/tracks", "/forecast", "/power"):
        a = [m.data for m in read_log(logs["live"], topics=[topic])]
        b = [m.data for m in read_log(logs["replay"], topics=[topic])]
        assert len(a) == len(b) == 60
        for x, y in zip(a, b):
            assert x["t_ns"] == y["t_ns"]
            if topic == "/tracks":
                px = np.array([t["p_enu_m"] for t in x["tracks"]])
                py = np.array([t["p_enu_m"] for t in y["tracks"]])
                assert np.allclose(px, py, atol=1e-9)
            elif topic == "/forecast":
                assert np.allclose(x["p_enu_m"], y["p_enu_m"], atol=1e-6)
            else:
                assert np.allclose(x["power_w"], y["power_w"], rtol=1e-6)
    n_in = sum(1 for _ in read_log(logs["live"], topics=["/mavlink/in"]))
    assert n_in == sum(len(st.datagrams) for st in scene) == sums["live"]["frames_in"]
    offline = SummaryAccumulator({"horizon_steps": 20, "rate_hz": 10.0, "predictor": "gkae", "publish": None})
    for m in read_log(logs["live"], order="file"):
        offline.add(m.topic, m.t_ns, m.data)
    assert offline.result() == sums["live"]
    assert sums["live"]["tracking_rmse_m"] is not None and sums["live"]["tracking_rmse_m"] < 4.0
    assert sums["live"]["pdet_ticks"] > 0


def test_recorded_power_payload_is_the_plans_own_json():
    from covert.cu.sinks import plan_payload
    from covert.types import PowerPlan
    rng = np.random.default_rng(5)
    pw = 10.0 ** rng.uniform(-7, 1.3, size=(40, 100))
    pw[0, :3] = [0.0, 20.0, 1e-6]
    plan = PowerPlan(T0, 0.5, tuple(range(1, 41)), pw, 0.1, "fixed")
    ref, got = plan.to_json(), plan_payload(plan)
    assert set(got) == set(ref)
    assert np.array_equal(np.asarray(got["power_w"]), np.asarray(ref["power_w"]))
    assert {k: v for k, v in got.items() if k != "power_w"} == {k: v for k, v in ref.items() if k != "power_w"}


def test_recorded_forecast_payload_is_the_forecasts_own_json():
    from covert.cu.sinks import forecast_payload
    from predict.types import Forecast
    rng = np.random.default_rng(6)
    for spread in (None, rng.uniform(0, 50, (3, 20))):
        fc = Forecast(T0, "gkae", 0.1, (1, 2, 5), rng.uniform(-100, 600, (3, 20, 3)), spread)
        ref, got = fc.to_json(), forecast_payload(fc)
        assert set(got) == set(ref)
        for k in ref:
            if k in ("p_enu_m", "spread_m") and ref[k] is not None:
                assert np.array_equal(np.asarray(got[k]), np.asarray(ref[k]))
            else:
                assert got[k] == ref[k]


def test_a_checkpoint_that_cannot_load_falls_back_and_says_why():
    class _Broken(_StubRegistry):
        def get_predictor(self, name, n_uavs=4, dims=3):
            if name == "gkae":
                raise ValueError("checkpoint made for dims=2")
            return super().get_predictor(name, n_uavs, dims)

    sel = PredictorSelector("gkae", 3, "ct", registry=_Broken())
    assert sel.get(4)[1] == "ct" and "dims=2" in sel.errors[4]
    assert sel.get(4)[1] == "ct"


class _Refuses:
    """A 'gkae' with only the one-tick verb, which refuses every tick."""

    name = "gkae"

    def forecast(self, tracks, horizon_steps=100, dt_s=0.1):
        raise ValueError("outside the training range")

    def reset(self):
        pass


class _RefusingRegistry(_StubRegistry):
    """The stub registry whose 'gkae' is `make_gkae()` (default _Refuses)."""

    def __init__(self, make_gkae=_Refuses):
        super().__init__()
        self.make_gkae = make_gkae

    def get_predictor(self, name, n_uavs=4, dims=3):
        return self.make_gkae() if name == "gkae" else super().get_predictor(name, n_uavs, dims)


def test_a_model_that_refuses_the_tracks_is_replaced_by_the_fallback_for_that_tick():
    cu, cfg = _cu(horizon_steps=10)
    cu.predictors = PredictorSelector("gkae", 3, "ct", registry=_RefusingRegistry())
    ticks = [cu.tick(st.t_ns, st.datagrams) for st in _scene(5, lambda k: [1, 2, 3, 4])]
    assert all(t.predictor == "ct" and t.plan is not None for t in ticks)
    n = sum(bool(t.tracks.tracks) for t in ticks)  # a new sysid is a track after a few reports (tracking.tracker)
    assert n >= 3 and cu.counters["predict_errors"] == n and ticks[-1].stats["counters"]["predict_errors"] == n


def test_a_real_gkae_checkpoint_serves_its_l_and_the_rest_falls_back(tmp_path):
    """A (tiny, quickly trained) GKAE for L = 3 given with --checkpoint: the ticks with 3 tracks are
    forecast by it, the others by the shipped model for their L or the fallback."""
    from covert.cu.cli import main
    ckpt = tmp_path / "gkae_L3_3d.pt"
    assert main(["train", "--method", "gkae", "--uavs", "3", "--dims", "3", "--minutes", "1", "--epochs", "2",
                 "--train-runs", "16", "--val-runs", "4", "--windows-per-run", "2", "--out", str(ckpt)]) == 0

    def on_air(k):
        return [1, 2, 3] if k < 40 else [1, 2, 3, 4]

    cu, cfg = _cu(horizon_steps=20, checkpoints=(str(ckpt),))
    ticks = [cu.tick(st.t_ns, st.datagrams) for st in _scene(60, on_air)]
    for t in ticks:
        L = len(t.tracks.tracks)
        want = "gkae" if L == 3 or "gkae" in registry.available(L, 3) else "ct"
        assert t.predictor == want, (L, t.predictor)
        assert np.isfinite(t.forecast.p_enu_m).all() and t.forecast.p_enu_m.shape == (L, 20, 3)
    assert {len(t.tracks.tracks) for t in ticks} - {0} == {3, 4}  # 0: before the first tracks are confirmed


class _PacedSource(_ListSource):
    """Ticks a few ms apart, so an ICMP port-unreachable has time to come back between sends."""

    def ticks(self):
        import time
        for st in self._ticks:
            time.sleep(0.005)
            yield st


def _closed_udp_port():
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("policy", ["continue", "stop"])
def test_an_unreachable_publish_destination_is_counted_loudly_or_stops_cleanly(policy, tmp_path, capsys):
    from covert.cu.session import RunStopped, run_session
    cfg = CUConfig(predictor="cv", nodes_n=3, horizon_steps=10, origin=str(Origin()),
                   publish=f"udpout:127.0.0.1:{_closed_udp_port()}",
                   passphrase="test-passphrase", publish_on_error=policy)
    log, lines = tmp_path / "pub.mcap", []
    src = _PacedSource(_scene(30, lambda k: [1, 2]))
    if policy == "continue":
        s = run_session(cfg, src, log, plot=False, quiet=True, out=lines.append)
        assert s["ticks"] == 30 and s["publish_errors"] >= 1  # carried on to the end, counted
        assert capsys.readouterr().err.count("WARNING: publish to udpout:127.0.0.1:") == 1  # loud, once
    else:
        with pytest.raises(RunStopped, match="^stopped: publish to udpout:127.0.0.1:.*refused.*stop"):
            run_session(cfg, src, log, plot=False, quiet=True, out=lines.append)
    (summary,) = [m.data for m in read_log(log, topics=["/cu/summary"])]  # the log was finished
    stats = [m.data for m in read_log(log, topics=["/cu/stats"])]
    assert summary["publish_errors"] >= 1 and (summary["stopped"] is None) == (policy == "continue")
    assert summary["ticks"] == len(stats) and (len(stats) == 30 if policy == "continue" else len(stats) < 30)
    (row,) = [ln for ln in "\n".join(lines).splitlines() if ln.startswith("publish errors / sink errors")]
    assert row.split()[5] == str(summary["publish_errors"])


def _compare_ticks(a_ticks, b_ticks, tol=1e-3):
    """Ticks equal but for float rounding: forecasts within `tol` m, plans within a relative
    `tol` / 100 (the float32 GKAE rounds a batch of windows differently from one: ~1e-7 relative)."""
    worst = 0.0
    assert len(a_ticks) == len(b_ticks)
    for a, b in zip(a_ticks, b_ticks):
        assert a.t_ns == b.t_ns and a.predictor == b.predictor and a.index == b.index
        assert a.tracks.uavs == b.tracks.uavs
        assert np.array_equal(a.tracks.positions(), b.tracks.positions())  # the tracker is not batched
        assert a.forecast.uav == b.forecast.uav and a.forecast.predictor == b.forecast.predictor
        assert np.allclose(a.forecast.p_enu_m, b.forecast.p_enu_m, rtol=0, atol=tol)
        assert np.allclose(a.plan.power_w, b.plan.power_w, rtol=tol / 100, atol=1e-12)
        assert a.stats["counters"] == b.stats["counters"]
        if a.forecast.p_enu_m.size:
            worst = max(worst, float(np.abs(a.forecast.p_enu_m - b.forecast.p_enu_m).max()))
    return worst


def test_batched_ticks_match_tick_by_tick_through_a_changing_swarm():
    """tick_many (replay's batched form) gives the ticks `tick` gives, in batches that straddle
    the swarm's changes (gkae for L = 4, the fallback for 3 and 7, each with its own history)."""
    def on_air(k):
        return [1, 2, 3, 4] if k < 30 else ([1, 2, 3] if k < 55 else ([1, 2, 3, 4, 5, 6, 7] if k < 75 else [1, 2, 3, 4]))

    scene = _scene(100, on_air)
    live, _ = _cu(horizon_steps=40)
    one = [live.tick(st.t_ns, st.datagrams, st.truth) for st in scene]
    rep, _ = _cu(horizon_steps=40)
    many = []
    for i in range(0, len(scene), 16):
        many += rep.tick_many([(st.t_ns, st.datagrams, st.truth) for st in scene[i:i + 16]])
    print("largest forecast difference, batched vs one by one (m):", _compare_ticks(one, many))
    assert {t.predictor for t in many} == {"gkae" if "gkae" in registry.available(L, 3) else "ct" for L in (3, 4, 7)}
    assert all(t.stats["batched"] == 16 for t in many[:96]) and many[-1].stats["batched"] == 4
    assert rep.predictor_ticks == live.predictor_ticks


def _one_by_one_and_batched(make_gkae, n_ticks):
    """The ticks of one scene through `tick` and through `tick_many`, with `make_gkae` as the
    model; each CU's predict_errors at the end."""
    scene = _scene(n_ticks, lambda k: [1, 2, 3, 4])
    out, errors = {}, {}
    for mode in ("one", "many"):
        cu, _ = _cu(horizon_steps=10)
        cu.predictors = PredictorSelector("gkae", 3, "ct", registry=_RefusingRegistry(make_gkae))
        out[mode] = ([cu.tick(st.t_ns, st.datagrams) for st in scene] if mode == "one" else
                     cu.tick_many([(st.t_ns, st.datagrams, ()) for st in scene]))
        errors[mode] = cu.counters["predict_errors"]
    return out["one"], out["many"], errors


def test_batched_ticks_fall_back_per_tick_when_the_model_refuses_the_batch():
    from predict.physical import ConstantVelocityPredictor

    class _RefusesBatches(ConstantVelocityPredictor):
        name = "gkae"

        def predict_batch(self, hist_p, hist_v, horizon_steps=100):
            raise ValueError("outside the training range")

    one, many, errors = _one_by_one_and_batched(_RefusesBatches, 12)
    n = sum(bool(t.tracks.tracks) for t in one)  # every tick with tracks (confirmed after a few reports)
    assert n >= 9 and all(t.predictor == "ct" for t in one + many) and errors == {"one": n, "many": n}
    _compare_ticks(one, many, tol=0)


def test_batched_ticks_serve_a_one_tick_predictor_and_its_refusals_like_tick():
    """A predictor with only `forecast` (no batched form) that refuses: tick_many serves each tick
    with the fallback and counts it, as `tick` does."""
    one, many, errors = _one_by_one_and_batched(_Refuses, 8)
    n = sum(bool(t.tracks.tracks) for t in one)  # every tick with tracks (confirmed after a few reports)
    assert n >= 5 and all(t.predictor == "ct" for t in one + many) and errors == {"one": n, "many": n}
    _compare_ticks(one, many, tol=0)


def test_the_tick_gap_is_the_wall_time_between_ticks_and_the_summary_reports_it():
    """`/cu/stats` latency_ms.gap_ms: wall time since the previous tick began (receive, record and
    everything between ticks); the summary's tick gap p99 / max come from it."""
    import dataclasses
    import time as _time

    from covert.cu.summary import SummaryAccumulator

    cu, cfg = _cu()
    acc = SummaryAccumulator(dataclasses.asdict(cfg))
    ticks = []
    for k, st in enumerate(_scene(6, lambda k: [1, 2])):
        if k == 4:
            _time.sleep(0.2)  # a stalled receive before tick 4
        ticks.append(cu.tick(st.t_ns, st.datagrams, st.truth))
        acc.add("/cu/stats", ticks[-1].t_ns, ticks[-1].stats)
    assert "gap_ms" not in ticks[0].stats["latency_ms"]
    gaps = [t.stats["latency_ms"]["gap_ms"] for t in ticks[1:]]
    assert gaps[3] >= 200.0 and max(gaps[:3] + gaps[4:]) < 200.0
    res = acc.result()
    assert res["tick_gap_max_ms"] == max(gaps) and res["tick_gap_p99_ms"] <= max(gaps)
