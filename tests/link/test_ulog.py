"""A PX4 ULog whose GPS says its velocity is invalid: the frames say "velocity unknown", the
decoder gives NaN, and the tracker updates on the positions alone instead of reading 0 m/s as
hovering. The ULog is a real one (pyulog's sample), modified and written back by pyulog."""
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from link.codec import VEL_UNKNOWN_CM_S, Decoder
from link.ulog import read_ulog
from tracking.tracker import KalmanTracker

SAMPLE = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "ulog" / "sample_log_small.ulg"
SPEED_E = 8.0  # m/s east, written into the copy
N_VALID = 10  # the first samples keep a valid velocity


def _moving_copy(tmp_path):
    """The sample (a vehicle standing still) made to fly east at SPEED_E; from sample N_VALID on
    its GPS says the velocity is invalid (and reports 0 m/s, as a receiver does)."""
    pyulog = pytest.importorskip("pyulog")
    u = pyulog.ULog(str(SAMPLE))
    g = next(d for d in u.data_list if d.name == "vehicle_gps_position").data
    t = (g["timestamp"] - g["timestamp"][0]) * 1e-6
    lat = float(g["lat"][0]) * 1e-7
    g["lon"] = (g["lon"] + np.round(SPEED_E * t / (111_319.49 * math.cos(math.radians(lat))) * 1e7)).astype(g["lon"].dtype)
    g["vel_e_m_s"][:] = SPEED_E
    g["vel_n_m_s"][:] = g["vel_d_m_s"][:] = 0.0
    g["vel_ned_valid"][N_VALID:] = 0
    g["vel_e_m_s"][N_VALID:] = 0.0
    path = tmp_path / "moving.ulg"
    u.write_ulog(str(path))
    return path, len(t)


def _reports(path):
    fr = read_ulog(path)
    dec = Decoder(origin=None)
    reps = [r for t_ns, frame in fr.frames for r in dec.feed(frame, t_ns)]
    return fr, reps


def _final_speed_e(reps):
    trk = KalmanTracker()
    ts = None
    for r in reps:
        ts = trk.step(r.t_ns, [r])
    assert ts is not None and ts.uavs == [1]
    return float(ts.velocities()[0, 0])


def test_invalid_gps_velocity_is_unknown_not_zero(tmp_path):
    path, n = _moving_copy(tmp_path)
    fr, reps = _reports(path)
    assert fr.topic == "vehicle_gps_position" and fr.velocity_unknown == n - N_VALID
    assert len(reps) == n
    v = np.array([r.v_enu_m_s for r in reps])
    assert np.all(np.isnan(v[N_VALID:])) and np.allclose(v[:N_VALID], [SPEED_E, 0, 0], atol=0.01)
    # the tracker: from the positions it keeps the vehicle flying; fed the 0 m/s the log held
    # (what these frames said before), it would slow down as if it hovered
    known = _final_speed_e(reps)
    as_zero = _final_speed_e([dataclasses.replace(r, v_enu_m_s=np.zeros(3)) if np.isnan(r.v_enu_m_s).any() else r
                              for r in reps])
    assert abs(known - SPEED_E) < 1.5, known
    assert as_zero < 0.5 * SPEED_E, as_zero


def test_valid_velocities_are_carried_and_never_read_as_unknown(tmp_path):
    fr, reps = _reports(SAMPLE)
    assert fr.velocity_unknown == 0 and reps
    assert all(np.all(np.isfinite(r.v_enu_m_s)) for r in reps)
    assert VEL_UNKNOWN_CM_S == 32767
