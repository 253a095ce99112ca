"""covert.cu.summary / covert.cu.scoring on hand-made streams whose answers are known: which
reference is scored against, the one ε_mean, frame counts that add up, bounded pending state.

The records are what a CU writes: real MAVLink frames (link.codec) decoded by the real decoder,
`/uav/<sysid>/fix` records made from its reports (link.foxglove.location_fix)."""
from __future__ import annotations

import re
import struct

import numpy as np
import pytest

from covert.cu import summary as summary_mod
from covert.cu.summary import SummaryAccumulator, format_table
from link.codec import Decoder, encode_frame, encode_global_position_int_batch, encode_heartbeat
from link.foxglove import location_fix
from link.geodesy import Origin
from predict.metrics import eps_mean_m2, summarise

T0 = 1_900_000_000_000_000_000
DT = 100_000_000
H = 20
CFG = {"horizon_steps": H, "rate_hz": 10.0, "p_max_w": 20.0, "p_det_w": 1e-6, "eta": 1.0, "origin": str(Origin())}
UAVS = (1, 2)
TRACK_OFFSET_M = 7.0  # the CU's tracks are 7 m east of the vehicles
FC_GROWTH_M_S = 4.0  # forecasts drift north at 4 m per second of lead time


def true_p(u: int, t_ns) -> np.ndarray:
    """UAV u flies east at 10 m/s, 60 m apart in y, at 100 m."""
    t = (np.asarray(t_ns, np.int64) - T0) / 1e9
    return np.stack([100.0 + 10.0 * t, 100.0 + 60.0 * u + 0 * t, 100.0 + 0 * t], -1)


def stream(n_ticks: int, truth: bool = True, fixes: bool = True, raw: bool = True, tracks: bool = True,
           report_every: int = 1, extras: bool = False, t_start: int = 0):
    """Records in the CU's log order, tick by tick. The plan at each tick is the truly safe power
    at the tracks' positions (7 m farther from the node at the origin than the vehicles): detected
    against the vehicles, not against the tracks."""
    dec = Decoder(Origin())
    seq = 0
    for k in range(t_start, t_start + n_ticks):
        t = T0 + k * DT
        rx = t - 3_000_000
        recs: list[tuple[str, int, object]] = []
        dgs: list[bytes] = []
        if k % report_every == 0:
            p = np.stack([true_p(u, rx) for u in UAVS])
            dgs += encode_global_position_int_batch(list(UAVS), k * 100, p, np.zeros_like(p), Origin(), [seq] * 2)
            seq += 1
        if extras and k % 10 == 0:
            dgs.append(encode_heartbeat(1) + encode_frame(30, bytes(28), 1) + b"junk!")  # + ATTITUDE + junk
            dgs.append(encode_frame(33, struct.pack("<IiiiihhhH", k * 100, 0, 0, 0, 0, 0, 0, 0, 65535), 2))  # no fix
        reports = []
        for d in dgs:
            reports += dec.feed(d, rx)
            if raw:
                recs.append(("/mavlink/in", rx, d))
        if truth:
            recs.append(("/truth", t - 1000, {"t_ns": t - 1000, "uav": list(UAVS),
                                              "p_enu_m": [true_p(u, t - 1000).tolist() for u in UAVS]}))
        if fixes:
            for r in reports:
                fx = location_fix(r)
                recs.append((fx.topic, fx.t_ns, fx.payload))
        trk = np.stack([true_p(u, t) for u in UAVS]) + [TRACK_OFFSET_M, 0, 0]
        if tracks:
            recs.append(("/tracks", t, {"t_ns": t, "tracks": [
                {"uav": u, "p_enu_m": trk[i].tolist(), "v_enu_m_s": [10.0, 0, 0], "cov": [], "age_s": 1.0}
                for i, u in enumerate(UAVS)]}))
        steps = t + np.arange(1, H + 1) * DT
        fc = np.stack([true_p(u, steps) for u in UAVS])  # (L, H, 3)
        fc[..., 1] += FC_GROWTH_M_S * np.arange(1, H + 1) * 0.1
        recs.append(("/forecast", t, {"t_ns": t, "predictor": "cv", "dt_s": 0.1, "uav": list(UAVS), "p_enu_m": fc}))
        trk_future = np.stack([true_p(u, steps) for u in UAVS]) + [TRACK_OFFSET_M, 0, 0]
        safe = 1e-6 * np.min(np.linalg.norm(trk_future, axis=-1), axis=0)  # (H,) for the node at the origin
        recs.append(("/power", t, {"t_ns": t, "lambda": None, "node": [7], "dt_s": 0.1, "power_w": [safe.tolist()]}))
        recs.append(("/cu/stats", t, {"t_ns": t, "tick": k, "predictor": "cv", "positions_tick": len(reports),
                                      "latency_ms": {"total_ms": 1.0},
                                      "counters": {f"decoder_{a}": int(b) for a, b in dec.stats.items()}}))
        yield recs


NODES = ("/nodes", T0 - 1, {"t_ns": T0 - 1, "node": [7], "p_enu_m": [[0.0, 0.0, 0.0]]})


def run(acc: SummaryAccumulator, n_ticks: int, **kw) -> dict:
    acc.add(*NODES)
    for recs in stream(n_ticks, **kw):
        for r in recs:
            acc.add(*r)
    return acc.result()


# expected ε_mean: the squared drift (4 m/s · Δt)² averaged over Δt = 1, 2 s (H = 20 at 0.1 s)
EPS_EXPECTED = float(np.mean([(FC_GROWTH_M_S * s) ** 2 for s in (1.0, 2.0)]))


def test_eps_mean_is_the_papers_whole_seconds_in_both_places():
    assert EPS_EXPECTED == pytest.approx(40.0)
    e = (FC_GROWTH_M_S * np.arange(1, H + 1) * 0.1) ** 2
    assert eps_mean_m2(e, 0.1) == pytest.approx(EPS_EXPECTED)
    assert eps_mean_m2(e, 0.1) != pytest.approx(e.mean())  # not the mean of every step
    assert eps_mean_m2(e[:5], 0.1) == pytest.approx(e[:5].mean())  # under 1 s: every step
    rng = np.random.default_rng(3)
    pred, fut = rng.normal(0, 5, (6, 3, 100, 3)), rng.normal(0, 5, (6, 3, 100, 3))
    per_step = np.mean(np.sum((pred - fut) ** 2, -1), 1)
    assert summarise(pred, fut)["eps_mean_m2"] == pytest.approx(float(np.mean(eps_mean_m2(per_step, 0.1))))
    # the summary's figure is the same definition
    res = run(SummaryAccumulator(CFG), 80)
    assert res["reference"] == "truth"
    assert res["eps_mean_m2"] == pytest.approx(EPS_EXPECTED, rel=1e-6)
    assert len(res["eps_by_step_m2"]) == H and res["eps_by_step_m2"][-1] == pytest.approx(64.0, rel=1e-4)
    assert res["eps_whole_s"] == [1.0, 2.0] and "eps_mean (dt = 1..2 s)" in format_table(res)


def test_scored_against_truth_when_the_stream_has_it():
    res = run(SummaryAccumulator(CFG), 80)
    assert res["reference"] == "truth" and res["reference_note"] == "simulated truth"
    assert res["pdet"] == 1.0 and res["pdet_ticks"] == 80 - H - 1  # every plan detected by the vehicles
    assert res["tracking_rmse_m"] == pytest.approx(TRACK_OFFSET_M, rel=1e-6)
    table = format_table(res)
    assert "P_det vs truth" in table and "scored against" in table and "simulated truth" in table


def test_without_truth_the_raw_fixes_not_the_tracks():
    res = run(SummaryAccumulator(CFG), 80, truth=False)
    assert res["reference"] == "reports" and "raw fixes" in res["reference_note"]
    assert res["pdet"] == 1.0 and res["pdet_ticks"] > 40  # the tracks would say 0: they are the plan's own input
    assert res["eps_mean_m2"] == pytest.approx(EPS_EXPECTED, abs=0.5)  # fixes are rounded to 1e-7 deg, 1 mm
    assert res["tracking_rmse_m"] == pytest.approx(TRACK_OFFSET_M, abs=0.05)
    assert "P_det vs reports" in format_table(res)
    assert res["publishing"] is None and "does not publish" not in format_table(res)  # not said: cfg has no publish
    res_np = run(SummaryAccumulator({**CFG, "publish": None}), 30, truth=False)
    assert res_np["publishing"] is False and "does not publish" in format_table(res_np)
    # a log of only the CU's own tracks: scored against them, and flagged
    res = run(SummaryAccumulator(CFG), 80, truth=False, fixes=False, raw=False)
    assert res["reference"] == "tracks" and "understates" in res["reference_note"]
    assert res["pdet"] == 0.0 and res["tracking_rmse_m"] is None


def test_reports_score_as_much_of_the_run_as_truth():
    """Scoring waits for the oldest last report of the vehicles still reporting, not a fixed lag:
    at 10 Hz the reports cover the run to within a tick of where truth does."""
    a = run(SummaryAccumulator(CFG), 80)
    b = run(SummaryAccumulator(CFG), 80, truth=False)
    assert a["pdet_ticks"] - 1 <= b["pdet_ticks"] <= a["pdet_ticks"] and b["forecast_ticks"] >= a["forecast_ticks"] - 1


def test_fixes_re_decoded_from_mavlink_in_give_the_same_figures():
    a = run(SummaryAccumulator(CFG), 80, truth=False)
    b = run(SummaryAccumulator(CFG, reports_from="mavlink"), 80, truth=False, fixes=False)
    assert b["reference"] == "reports"
    for k in ("pdet", "pdet_ticks", "eps_mean_m2", "forecast_ticks", "tracking_rmse_m", "power_fraction"):
        assert a[k] == pytest.approx(b[k], rel=1e-9), k
    with pytest.raises(ValueError, match="reports_from"):
        SummaryAccumulator(CFG, reports_from="tracks")


def test_one_hz_reports_are_interpolated_and_a_stalled_vehicle_is_not():
    res = run(SummaryAccumulator(CFG), 80, truth=False, report_every=10)  # 1 Hz, as many autopilot links
    assert res["reference"] == "reports" and res["pdet"] == 1.0
    assert res["eps_mean_m2"] == pytest.approx(EPS_EXPECTED, abs=0.5)  # straight flight: interpolation is exact
    res = run(SummaryAccumulator(CFG), 80, truth=False, report_every=20)  # 2 s apart: beyond FIX_MAX_GAP_S
    assert res["forecast_ticks"] == 0 and res["pdet_ticks"] == 0 and res["unscored"] > 0


def test_the_origin_record_places_the_fixes():
    far = Origin(-35.0, 149.0, 584.0)  # ~40 km from the default origin the frames were encoded about
    res = run(SummaryAccumulator({**CFG, "origin": str(far)}), 60, truth=False)
    assert res["eps_mean_m2"] > 1e6  # fixes placed about the wrong origin are kilometres off
    acc = SummaryAccumulator({**CFG, "origin": str(far)})
    acc.add("/origin", T0 - 2, {"lat_deg": Origin().lat_deg, "lon_deg": Origin().lon_deg, "alt_m": Origin().alt_m})
    assert run(acc, 60, truth=False)["eps_mean_m2"] == pytest.approx(EPS_EXPECTED, abs=0.5)


def test_frame_counts_add_up():
    res = run(SummaryAccumulator(CFG), 60, extras=True)
    n_pos = 60 * len(UAVS) + 6  # + one frame at lat = lon = 0 every second
    assert res["frames_decoded"] == n_pos + 6 + 6  # + heartbeats + ATTITUDE
    assert res["positions"] == n_pos and res["heartbeats"] == 6 and res["other_messages"] == 6
    assert res["frames_decoded"] == (res["positions"] + res["heartbeats"] + res["gps_raw"] + res["home_positions"]
                                     + res["other_messages"] + res["wrong_sender_frames"])
    assert res["reports_used"] == 60 * len(UAVS) and res["positions_no_fix"] == 6
    assert res["positions_not_placed"] == 0 and res["rejected"] == 6 and res["rejected_bytes"] == 30
    table = format_table(res).splitlines()
    for label in ("frames by type", "positions by use"):
        line = next(row for row in table if label in row)
        total, *parts = (int(x) for x in re.findall(r"(?<![A-Z_])\d+", line.split(label, 1)[1]))
        assert total == sum(parts) and len(parts) >= 4, line


def _sizes_over(acc, n_ticks, every=100, **kw):
    acc.add(*NODES)
    seen = []
    for i, recs in enumerate(stream(n_ticks, **kw)):
        for r in recs:
            acc.add(*r)
        if i % every == every - 1:
            seen.append(acc.pending_sizes())
    return seen


@pytest.mark.parametrize("kw", [dict(truth=False), dict(truth=False, fixes=False, raw=False, tracks=False),
                                dict(truth=True)], ids=["reports", "no-reference", "truth"])
def test_pending_state_stays_bounded_over_many_ticks(kw):
    """3 000 ticks (5 min at 10 Hz): what waits to be scored, the reference samples and the
    plot's data (capped) hold no more at the end than after 30 s."""
    acc = SummaryAccumulator(CFG)
    sizes = _sizes_over(acc, 3000, **kw)
    early, late = sizes[2], sizes[-1]
    horizon_ticks = H + int(10 * (summary_mod.STALE_S + 2))
    for k in ("forecasts_and_plans", "tracks", "reference_samples"):
        assert max(s[k] for s in sizes[2:]) <= max(early[k], 1) * 1.1 + 4, (k, early, late)
    assert late["forecasts_kept"] <= summary_mod.KEPT_FORECASTS
    assert late["path_points"] <= 2 * len(UAVS) * summary_mod.MAX_PATH_POINTS
    assert late["forecasts_and_plans"] <= 2 * horizon_ticks
    assert late["tracks"] <= horizon_ticks
    if kw.get("fixes", True) and not kw.get("truth"):
        assert acc.result()["pdet_ticks"] > 2900
    if not kw.get("tracks", True):
        assert acc.result()["unscored"] > 2900  # nothing to score against: dropped on time, counted


def test_plot_paths_are_thinned(monkeypatch):
    monkeypatch.setattr(summary_mod, "MAX_PATH_POINTS", 50)
    acc = SummaryAccumulator(CFG)
    run(acc, 400)
    for paths in (acc.truth_path, acc.track_path):
        for u in UAVS:
            p = np.asarray(paths[u])
            assert 25 <= len(p) <= 50
            assert p[0, 0] < 110.0 and p[-1, 0] > 100.0 + 10.0 * 35  # spans the run (the tracks are 7 m east)
