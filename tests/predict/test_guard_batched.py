"""The vectorised guard against the earlier per-UAV loop (tests/predict/guard_reference.py), tick
by tick and batched as a pipelined replay hands it ticks, on a tracked stream whose set of UAVs
changes (one leaves and comes back, one is forgotten, ticks with no UAV)."""
import numpy as np
import pytest

from link.families import family_batch
from predict.data import family_seeds
from predict.guard import GuardPredictor, HoldPredictor
from predict.physical import ConstantTurnPredictor, ConstantVelocityPredictor
from tests.predict.guard_reference import ReferenceGuard
from tracking.batch import track_runs
from tracking.types import Track, TrackSet

DT, H = 0.1, 30


def _stream(seconds=40.0, L=5):
    """TrackSets of a tracked figure-eight flight of L vehicles: UAV 5 is not tracked from 12 to
    20 s (L 5 -> 4 -> 5), UAV 2 leaves for good at 25 s, no UAV at all at 30.0-30.2 s."""
    _, p, _ = family_batch("figure_eights", family_seeds("val", 1), L, seconds, DT, 3)
    tr = track_runs(p, DT, 5.0, 3)
    out = []
    for k in range(p.shape[1]):
        t = k * DT
        uavs = [u for u in range(1, L + 1) if not (u == 5 and 12 <= t < 20) and not (u == 2 and t >= 25)]
        if 30.0 <= t < 30.25:
            uavs = []
        t_ns = int(round(t * 1e9))
        out.append(TrackSet(t_ns, tuple(Track(u, t_ns, tr.p_enu_m[0, k, u - 1], tr.v_enu_m_s[0, k, u - 1],
                                              np.eye(6), t) for u in uavs)))
    return out


def _physical():
    return {"ct": ConstantTurnPredictor(), "cv": ConstantVelocityPredictor(), "hold": HoldPredictor()}


def _tick_by_tick(g, stream):
    """As the CU serves a one-tick predictor: no call on a tick with no UAV."""
    return [g.forecast(ts, H, DT) if ts.uavs else None for ts in stream]


def _batched(g, stream, batch=7):
    out = []
    for i in range(0, len(stream), batch):
        ws = [g.window(ts, H, DT) for ts in stream[i:i + batch]]
        fcs = iter(g.forecast_windows([w for w in ws if w is not None], H, DT))
        out += [None if w is None else next(fcs) for w in ws]
    return out


def _same(a, b, atol=0.0):
    assert len(a) == len(b)
    for fa, fb in zip(a, b):
        assert (fa is None) == (fb is None)
        if fa is None:
            continue
        assert fa.uav == fb.uav and fa.served == fb.served and fa.predictor == fb.predictor
        np.testing.assert_allclose(fa.p_enu_m, fb.p_enu_m, rtol=0, atol=atol)
        assert fb.p_enu_m.flags.c_contiguous and (fb.spread_m is None or fb.spread_m.flags.c_contiguous)  # for orjson
        assert (fa.spread_m is None) == (fb.spread_m is None)
        if fa.spread_m is not None:
            np.testing.assert_allclose(fa.spread_m, fb.spread_m, rtol=0, atol=atol)


@pytest.mark.parametrize("mode", ["mix", "best"])
def test_vectorised_guard_serves_what_the_per_uav_loop_served(mode):
    stream = _stream()
    ref = _tick_by_tick(ReferenceGuard(_physical(), mode=mode, tau_s=5.0), stream)
    new = GuardPredictor(_physical(), mode=mode, tau_s=5.0)
    got = _tick_by_tick(new, stream)
    _same(ref, got)  # exactly
    served = {n for f in got if f is not None for n in f.served}
    assert len(served) >= 2  # the choice really moved on this stream
    assert any(f is not None and f.spread_m is not None for f in got)
    new.reset()
    _same(got, _batched(new, stream))  # batched as a replay: the same, exactly


def test_batched_guard_with_the_learned_candidates_matches_tick_by_tick():
    """gkae (any L) and gkae_l4 (L = 4 only, sits out L = 5): one model call per (candidate, L)
    for a batch of ticks serves what tick-by-tick serving does, to float32 batch rounding."""
    from predict.registry import fixed_l_checkpoints, get_predictor
    gkae = get_predictor("gkae", 4, 3)
    stream = _stream(seconds=24.0)
    ref = _tick_by_tick(ReferenceGuard({"gkae": gkae, **_physical()}, tau_s=5.0), stream)
    got = _tick_by_tick(GuardPredictor({"gkae": gkae, **_physical()}, tau_s=5.0), stream)
    _same(ref, got)  # the same model calls: exactly
    cands = {"gkae": gkae, **({"gkae_l4": {4: get_predictor("gkae_l4", 4, 3)}} if fixed_l_checkpoints("gkae_l4", 3) else {}),
             **_physical()}
    g = GuardPredictor(cands, tau_s=5.0)
    one = _tick_by_tick(g, stream)
    g.reset()
    _same(one, _batched(g, stream, batch=10), atol=1e-3)
    if "gkae_l4" in cands:
        assert "gkae_l4" in g.active(4) and "gkae_l4" not in g.active(5)


def test_a_candidate_for_one_l_only_joins_once_scored_on_every_lead():
    """hold made for L = 2 only: while L = 3 it sits out; when L drops to 2 it is compared with
    cv only once its forecasts have matured on every lead cv has been scored on (3 s here)."""
    rng = np.random.default_rng(4)
    g = GuardPredictor({"cv": ConstantVelocityPredictor(), "hold": {2: HoldPredictor()}}, mode="best")
    assert g.active(3) == ("cv",) and g.active(2) == ("cv", "hold")
    served = {}
    for k in range(140):
        uavs = (1, 2, 3) if k < 50 else (1, 2)
        t_ns = int(round(k * DT * 1e9))
        rows = []
        for u in uavs:
            if u == 1:  # hovers, its velocity noisy: hold is right for it
                p, v = np.array([0.0, 0.0, 50.0]) + rng.normal(0, 0.2, 3), rng.normal(0, 3.0, 3)
            else:
                v = np.array([10.0, 2.0 * u, 0.0])
                p = np.array([100.0 * u, 0.0, 60.0]) + v * k * DT
            rows.append(Track(u, t_ns, p, v, np.eye(6), k * DT))
        served[k] = dict(zip(uavs, g.forecast(TrackSet(t_ns, tuple(rows)), H, DT).served))
    assert all(s[1] == "cv" for k, s in served.items() if k < 80)  # hold not yet scored on every lead
    assert served[139][1] == "hold" and served[139][2] == "cv"
    s = g.scores(1)
    assert s is not None and s["hold"] < 0.2 * s["cv"]
