"""The CU on a real recorded flight: an ArduCopter's DataFlash log (tests/data/real, MIT; its README
says where it comes from), run through `covert run --source` as the tlog of its GPS fixes that is
committed beside it with the CU's default flags (but --radar-sigma 0: the autopilot's positions go
straight to the tracker), and checked against the positions read from the original .BIN by
pymavlink's own DFReader (an independent reader), on the origin the run recorded. The longer real
flights (LGPL, not in the repository) are measured by `python bench/real_flights.py --fetch`."""
from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np
import pytest

REAL = Path(__file__).resolve().parents[1] / "data" / "real"
BIN = REAL / "mavparser_00000081.BIN"
TLOG = REAL / "mavparser_00000081.tlog"
DT = 0.1


def bin_fixes(path: Path):
    """(t s, lat deg, lon deg, alt m) of every 3D fix of GPS receiver 0, read by pymavlink's DFReader."""
    from pymavlink import DFReader
    r = DFReader.DFReader_binary(str(path), zero_time_base=False)
    out = []
    while (m := r.recv_match(type="GPS")) is not None:
        if getattr(m, "I", 0) == 0 and int(m.Status) >= 3:
            out.append((m._timestamp, m.Lat, m.Lng, m.Alt))
    return np.array(out)


def tlog_positions(path: Path):
    """(t s, lat deg, lon deg, alt m) of every GLOBAL_POSITION_INT in a tlog, read by pymavlink's mavutil."""
    from pymavlink import mavutil
    m = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = []
    while (msg := m.recv_match(type="GLOBAL_POSITION_INT")) is not None:
        out.append((msg._timestamp, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3))
    return np.array(out)


@pytest.fixture(scope="module")
def fixes():
    return bin_fixes(BIN)


def test_the_committed_tlog_is_the_dataflash_logs_own_fixes(fixes):
    tl = tlog_positions(TLOG)
    assert len(fixes) >= 200 and len(tl) == len(fixes)
    assert np.abs(tl[:, 0] - fixes[:, 0]).max() < 2e-6  # µs time stamps
    assert np.abs(tl[:, 1:3] - fixes[:, 1:3]).max() < 1.01e-7  # degE7 on the wire
    assert np.abs(tl[:, 3] - fixes[:, 3]).max() < 1.01e-3  # mm


def run_and_score(tmp_path, fixes, flags):
    """`covert run --source TLOG FLAGS`, read back: (tracking errors (n, 3) m, per-plan detected flags,
    per-plan used power fractions), all against the .BIN's own fixes on the run's origin; a plan is
    scored only where its whole horizon lies inside the log."""
    from covert.cu.cli import main as cli
    from covert.detection import detected_run, power_fraction
    from covert.power import safe_power_w
    from link.geodesy import EnuFrame, Origin
    from link.mcap_io import read_log
    log = tmp_path / "real.mcap"
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        rc = cli(["run", "--source", str(TLOG), "--log", str(log), "--no-plot", "--quiet", *flags])
    assert rc in (0, None)
    origin = nodes = None
    ticks = []
    for m in read_log(log, topics=("/origin", "/nodes", "/tracks", "/power")):
        d = m.data
        if m.topic == "/origin":
            origin = Origin(float(d["lat_deg"]), float(d["lon_deg"]), float(d["alt_m"]))
        elif m.topic == "/nodes":
            nodes = np.asarray(d["p_enu_m"], float)
        else:
            ticks.append((m.topic, int(d["t_ns"]) * 1e-9, d))
    assert origin is not None and nodes is not None
    frame = EnuFrame(origin)
    t_log = fixes[:, 0]
    p_log = np.array([frame.to_enu(la, lo, al) for _, la, lo, al in fixes])
    assert np.ptp(p_log[:, :2], axis=0).max() > 8.0  # the vehicle moved: this is no bench test

    def at(t):
        t = np.asarray(t, float)
        return np.stack([np.interp(t, t_log, p_log[:, a]) for a in range(3)], -1)

    err, det, frac = [], [], []
    for topic, t, d in ticks:
        if topic == "/tracks":
            for tr in d["tracks"]:
                assert int(tr["uav"]) == 1
                if t_log[0] <= t <= t_log[-1]:
                    err.append(np.asarray(tr["p_enu_m"], float) - at(t))
        elif d.get("power_w") is not None:
            tx = np.asarray(d["power_w"], float)
            steps = t + np.arange(1, tx.shape[1] + 1) * DT
            if steps[-1] > t_log[-1]:
                continue  # where it went after the log ends is not known
            true_w = safe_power_w(nodes, at(steps)[None])
            det.append(bool(detected_run(true_w, tx, DT, 0.1)))
            frac.append(float(power_fraction(tx, true_w).mean()))
    return np.array(err), det, frac


def test_the_cu_tracks_the_real_copter_and_no_fixed_plan_is_a_detection(tmp_path, fixes):
    # the autopilot's positions straight to the tracker, the paper's Algorithm 2 (fixed λ = 0.5)
    err, det, frac = run_and_score(tmp_path, fixes, ["--radar-sigma", "0", "--allocator", "fixed", "--lambda", "0.5"])
    assert len(err) > 400  # every tick of the 50 s flight, 10 Hz
    rmse = float(np.sqrt((err ** 2).sum(-1).mean()))
    assert rmse < 1.0, f"tracking RMSE {rmse:.2f} m against the log's own fixes"
    assert len(det) > 300
    assert sum(det) == 0, f"{sum(det)} of {len(det)} plans are detections against the logged positions"
    assert np.mean(frac) > 0.3  # and not silence: the plans use the safe power


def test_the_cu_default_keeps_pdet_within_2_percent_on_the_real_copter(tmp_path, fixes):
    """Every flag at its default (radar stand-in σ 5 m, adaptive-online from the shipped margin,
    the fail-safe): issue 15's P_det bar holds on this real flight. Its power bar (0.5) does not:
    0.40-0.41 used here (the swarm's calibrated margin is far wider than this copter's errors and
    the online learner gives it back slowly; README, "Covertness where the model was not trained"),
    so this asserts what holds and a floor under today's figure, not the bar."""
    err, det, frac = run_and_score(tmp_path, fixes, [])
    rmse = float(np.sqrt((err ** 2).sum(-1).mean()))
    assert rmse < 4.0, f"tracking RMSE {rmse:.2f} m against the log's own fixes (radar σ 5 m)"
    assert len(det) > 300
    assert np.mean(det) <= 0.02, f"P_det {np.mean(det):.3f} ({sum(det)} of {len(det)} plans) against the logged positions"
    assert np.mean(frac) >= 0.35, f"used power {np.mean(frac):.2f} (0.40 when written)"
