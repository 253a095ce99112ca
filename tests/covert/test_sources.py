"""covert.cu.sources: file sources (tlog, ULog, MCAP) on real files, and the live source's input bounds
on real UDP sockets. The tlogs are written as Mission Planner / pymavlink write them: an 8-byte
big-endian µs time stamp, then the frame."""
from __future__ import annotations

import math
import shutil
import socket
import struct
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer

from covert.cu.sources import (
    InputLimiter,
    McapReplaySource,
    NotALogError,
    TlogSource,
    UdpMavlinkSource,
    UlogSource,
    file_source,
    rebase_clock,
)
from link.codec import (
    Decoder,
    encode_global_position_int_fields,
    encode_gps_raw_int,
    encode_heartbeat,
    encode_home_position,
)
from link.geodesy import EnuFrame, Origin
from link.mav import mavlink
from link.mcap_io import McapRecorder

ULOG_DIR = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "ulog"
T0_US = 1_765_000_000_000_000  # a wall-clock time in µs, as Mission Planner stamps a tlog
LAT, LON, ALT = 51.4545, -2.5879, 60.0  # a flight 17 000 km from the default origin (Bristol)


def write_tlog(path, records):
    """records: [(t_us, frame bytes)] -> a .tlog file."""
    with open(path, "wb") as f:
        for t_us, frame in records:
            f.write(struct.pack(">Q", int(t_us)) + frame)
    return str(path)


def flight(n=100, hz=10.0, pre_fix=0, sysid=1, home=False, speed_e=10.0):
    """A copter flight's tlog records: HEARTBEATs at 1 Hz, `pre_fix` GLOBAL_POSITION_INTs at lat/lon
    0 before the GPS fix (as ArduPilot sends them), then n fixes flying east at speed_e m/s, 30 m up."""
    fr = EnuFrame(Origin(LAT, LON, ALT))
    recs = []
    seq = 0
    if home:
        recs.append((T0_US, encode_home_position(sysid, round(LAT * 1e7), round(LON * 1e7), round(ALT * 1e3))))
    for k in range(pre_fix + n):
        t_us = T0_US + int(k * 1e6 / hz)
        if k % int(hz) == 0:
            recs.append((t_us, encode_heartbeat(sysid, seq=seq & 0xFF, mav_type=mavlink.MAV_TYPE_QUADROTOR)))
            seq += 1
        if k < pre_fix:
            f = encode_global_position_int_fields(sysid, k * 100, 0, 0, 0, 0, seq=seq & 0xFF)
        else:
            lat, lon, alt = fr.to_geodetic(speed_e * (k - pre_fix) / hz, 0.0, 30.0)
            f = encode_global_position_int_fields(sysid, k * 100, round(lat * 1e7), round(lon * 1e7),
                                                  round(alt * 1e3), 30_000, 0, round(speed_e * 100), 0, 9000,
                                                  seq=seq & 0xFF)
        recs.append((t_us, f))
        seq += 1
    return recs


def decode_all(source, decoder):
    reps, ticks = [], 0
    for tk in source.ticks():
        ticks += 1
        for d in tk.datagrams:
            reps += decoder.feed(d.data, d.t_ns, d.sender)
    return reps, ticks


def test_tlog_far_from_the_default_origin_finds_its_own_origin(tmp_path):
    src = TlogSource(write_tlog(tmp_path / "f.tlog", flight(100)), 10.0)
    assert src.home is None  # no HOME_POSITION in this log
    dec = Decoder(None)
    reps, ticks = decode_all(src, dec)
    assert dec.origin_source == "first_fix" and len(reps) == 100 and ticks == 100
    p = np.array([r.p_enu_m for r in reps])
    assert np.allclose(p[0], [250.0, 250.0, 30.0], atol=0.05)  # the flight starts inside [0, 500]^2
    assert np.allclose(p[-1], [250.0 + 99.0, 250.0, 30.0], atol=0.1)


def test_tlog_home_position_prescan_sets_the_origin_even_when_it_comes_late(tmp_path):
    recs = flight(50)
    home = (LAT + 0.001, LON, ALT)  # home 111 m north of the first fix, sent after it (as Mission Planner asks)
    recs.insert(30, (recs[29][0], encode_home_position(1, round(home[0] * 1e7), round(home[1] * 1e7), 60_000)))
    src = TlogSource(write_tlog(tmp_path / "h.tlog", recs), 10.0)
    assert src.home[3] == "home_position" and src.home[:2] == pytest.approx(home[:2])
    dec = Decoder(None)
    assert dec.propose_origin(*src.home)
    reps, _ = decode_all(src, dec)
    assert dec.origin_source == "home_position"
    assert reps[0].p_enu_m[:2] == pytest.approx([250.0, 250.0 - 111.2], abs=0.5)


def test_pre_fix_frames_never_reach_the_tracker(tmp_path):
    src = TlogSource(write_tlog(tmp_path / "p.tlog", flight(60, pre_fix=200)), 10.0)
    dec = Decoder(None)
    reps, _ = decode_all(src, dec)
    assert dec.stats["no_fix_zero"] == 200 and len(reps) == 60
    p = np.array([r.p_enu_m for r in reps])
    assert np.all(np.isfinite(p)) and np.max(np.abs(p[:, :2] - [250.0 + 30.0, 250.0])) < 40.0


def test_a_record_stamped_a_day_late_is_no_tick_storm(tmp_path):
    recs = flight(200)
    recs[120] = (recs[120][0] + 86_400 * 10**6, recs[120][1])  # one record a day late
    recs[150:] = [(t - 30 * 10**6, f) for t, f in recs[150:]]  # and the clock steps 30 s back
    src = TlogSource(write_tlog(tmp_path / "j.tlog", recs), 10.0)
    ticks = list(src.ticks())
    assert src.stats["clock_jumps"] == 3
    assert len(ticks) < 260  # 20 s of flight: ~200 ticks, plus at most a few seconds per jump
    assert sum(len(t.datagrams) for t in ticks) == len(recs)  # every record still handed over
    assert all(b.t_ns >= a.t_ns for a, b in zip(ticks, ticks[1:]))


def test_rebase_clock():
    s = 10**9
    assert rebase_clock([0, s, 2 * s, 86_400 * s, 3 * s, 4 * s]) == ([0, s, 2 * s, 7 * s, 7 * s, 8 * s], 2)
    assert rebase_clock([10 * s, 9 * s, 11 * s]) == ([10 * s, 10 * s, 11 * s], 0)  # a small step back is held
    assert rebase_clock([100 * s, 50 * s, 51 * s]) == ([100 * s, 100 * s, 101 * s], 1)


def test_duration_applies_to_file_sources(tmp_path):
    path = write_tlog(tmp_path / "d.tlog", flight(100))
    ticks = list(TlogSource(path, 10.0, duration_s=2.0).ticks())
    assert len(ticks) == 21 and ticks[-1].done and ticks[-1].t_ns - ticks[0].t_ns == 2 * 10**9
    assert len(list(file_source(path, 10.0, 1.0).ticks())) == 11
    with pytest.raises(ValueError, match="duration"):
        TlogSource(path, 10.0, duration_s=float("inf"))


@pytest.mark.parametrize("content", [b"", b"hello, this is not a telemetry log\n" * 40, bytes(range(256)) * 8])
def test_a_tlog_that_is_not_mavlink_is_one_clear_error(tmp_path, content):
    p = tmp_path / "junk.tlog"
    p.write_bytes(content)
    with pytest.raises(NotALogError, match="no valid MAVLink frame.*8-byte big-endian"):
        TlogSource(str(p))


def test_file_source_picks_by_content_and_refuses_the_rest(tmp_path):
    tl = write_tlog(tmp_path / "a.tlog", flight(10))
    assert isinstance(file_source(tl), TlogSource)
    txt = tmp_path / "notes.txt"
    txt.write_text("x")
    with pytest.raises(NotALogError, match="not a log this CU reads"):
        file_source(str(txt))
    with pytest.raises(NotALogError, match="folder"):
        file_source(str(tmp_path))
    with pytest.raises(FileNotFoundError):
        file_source(str(tmp_path / "missing.tlog"))
    fake = tmp_path / "fake.ulg"
    fake.write_bytes(b"ULog\x01\x12\x35\x01" + bytes(30))
    with pytest.raises(ValueError, match="no position topic"):
        file_source(str(fake))


def test_an_mcap_from_another_tool_is_a_clear_error(tmp_path):
    p = tmp_path / "other.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="someone-else 1.0")
        sid = w.register_schema("std_msgs/String", "jsonschema", b"{}")
        cid = w.register_channel("/chatter", "json", sid)
        for k in range(10):
            w.add_message(cid, k, b'{"data": "hi"}', k)
        w.finish()
    with pytest.raises(NotALogError, match="another tool.*someone-else.*no /mavlink/in"):
        McapReplaySource(str(p))
    with pytest.raises(NotALogError):
        file_source(str(p))


def test_an_mcap_of_ours_replays_through_file_source(tmp_path):
    p = tmp_path / "ours.mcap"
    recs = flight(30)
    with McapRecorder(p) as rec:
        for t_us, f in recs:
            rec.write_raw("/mavlink/in", f, t_us * 1000, ("10.0.0.1", 14550))
    src = file_source(str(p), 10.0)
    dec = Decoder(None)
    reps, ticks = decode_all(src, dec)
    assert len(reps) == 30 and ticks == 30 and dec.origin_source == "first_fix"


# -------------------------------------------------------------------------------------- ULog

def _ulog(name):
    p = ULOG_DIR / name
    if not p.is_file():
        pytest.fail(f"the PX4 sample logs are expected in {ULOG_DIR} (beside the repository)")
    return str(p)


def test_ulog_small_sample_gps_positions_on_utc(tmp_path):
    src = UlogSource(_ulog("sample_log_small.ulg"), 10.0)
    assert src.topic == "vehicle_gps_position" and src.clock == "utc" and src.home is None
    dec = Decoder(None)
    reps, ticks = decode_all(src, dec)
    assert len(reps) == 32 and dec.stats["gps_raw"] == 32 and dec.origin_source == "first_fix"
    assert abs(reps[0].t_ns / 1e9 - 1618986658.6) < 0.01  # 2021-04-21, the flight's own UTC
    assert dec.first_fix[:2] == pytest.approx((63.4170622, 10.4082151))
    p = np.array([r.p_enu_m for r in reps])
    assert np.all(np.isfinite(p)) and np.max(np.abs(p[:, :2] - 250.0)) < 20.0
    assert 55 <= ticks <= 65  # 6.2 s of log at 10 Hz


def test_ulog_without_3d_fix_at_first_and_invalid_home(tmp_path):
    src = UlogSource(_ulog("sample_logging_tagged_and_default_params.ulg"), 10.0, duration_s=30.0)
    assert src.home is None  # its home_position has valid_hpos = 0 (lat/lon 0): not an origin
    dec = Decoder(None)
    reps, _ = decode_all(src, dec)
    assert dec.stats["no_fix_gps"] == 160 and len(reps) == 30  # fix_type 0 until the GPS had a 3D fix
    assert dec.first_fix[:2] == pytest.approx((47.3977419, 8.5455939), abs=1e-6)


def test_ulog_copy_is_read_by_content_not_name(tmp_path):
    p = tmp_path / "flight.bin"
    shutil.copy(_ulog("sample_log_small.ulg"), p)
    assert isinstance(file_source(str(p)), UlogSource)


# -------------------------------------------------------------------------- live input bounds

def test_input_limiter_token_buckets():
    lim = InputLimiter(max_datagram_b=100, max_datagrams_s=10, max_bytes_s=500)
    a, b = ("10.0.0.1", 1), ("10.0.0.2", 1)
    assert not lim.admit(0, 101, a) and lim.admit(0, 101, a, datagram_limit=False)
    got = sum(lim.admit(k * 1_000_000, 10, a) for k in range(100))  # 100 in 0.1 s
    assert 9 <= got <= 11 and lim.stats["rate_limited"] == 100 - got and lim.stats["budget_exceeded"] == 1
    assert lim.admit(0, 10, b)  # another sender has its own budget
    assert sum(lim.admit(2 * 10**9 + k, 100, b) for k in range(10)) == 5  # bytes: 500 B/s
    with pytest.raises(ValueError, match="max_bytes_s"):
        InputLimiter(max_bytes_s=float("inf"))
    full = InputLimiter(max_senders=2)
    assert full.admit(0, 10, a) and full.admit(0, 10, b) and not full.admit(0, 10, ("c", 1))
    assert full.admit(3 * 10**9, 10, ("c", 1))  # idle senders make room


def test_live_source_drops_oversize_and_floods_counted(tmp_path):
    origin = Origin()
    lim = InputLimiter(max_datagram_b=2048, max_datagrams_s=50, max_bytes_s=64 * 1024)
    src = UdpMavlinkSource("udpin:127.0.0.1:0", 10.0, 1.0, duration_s=1.0, wait_first_s=5.0, limiter=lim)
    good = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    bad = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        fr = EnuFrame(origin)
        lat, lon, alt = fr.to_geodetic(100.0, 100.0, 50.0)
        frame = encode_global_position_int_fields(1, 0, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3))
        good.sendto(frame, src.address)
        bad.sendto(frame * 1600, src.address)  # a 64 KB datagram packed with valid frames
        for _ in range(500):  # 500 frames at once from one sender: over its 50/s
            bad.sendto(encode_gps_raw_int(9, 0, 0, 0, 0, 3), src.address)
        got = []
        t_end = time.monotonic() + 3.0
        for tk in src.ticks():
            got += tk.datagrams
            if len(got) <= 1 and time.monotonic() < t_end:
                good.sendto(frame, src.address)
    finally:
        good.close()
        bad.close()
        src.close()
    st = src.stats
    assert st["input_oversize"] == 1 and st["input_oversize_bytes"] == len(frame) * 1600
    assert st["input_rate_limited"] >= 400 and st["input_budget_exceeded"] >= 1
    assert all(len(d.data) <= 2048 for d in got)
    senders = {d.sender for d in got}
    assert len(senders) == 2 and sum(1 for d in got if len(d.data) == len(frame)) >= 1
    assert st["datagrams"] == len(got) and math.isfinite(st["input_passed"])


def test_ulog_global_position_with_home_and_invalid_samples():
    from link.ulog import ulog_frames
    n = 50
    t = np.arange(n, dtype=np.uint64) * 100_000 + 5_000_000  # 10 Hz from 5 s after boot
    fr = EnuFrame(Origin(LAT, LON, ALT))
    geo = np.array([fr.to_geodetic(2.0 * k, 0.0, 20.0) for k in range(n)])
    valid = np.ones(n, dtype=np.uint8)
    valid[:5] = 0  # the estimator has no position yet
    topics = {
        "vehicle_global_position": {"timestamp": t, "lat": geo[:, 0], "lon": geo[:, 1], "alt": geo[:, 2].astype(np.float32),
                                    "vel_n": np.zeros(n), "vel_e": np.full(n, 20.0), "vel_d": np.zeros(n),
                                    "lat_lon_valid": valid},
        "vehicle_gps_position": {"timestamp": t, "time_utc_usec": np.zeros(n, dtype=np.uint64)},  # no UTC: boot time
        "home_position": {"timestamp": t[:1], "lat": np.array([LAT]), "lon": np.array([LON]),
                          "alt": np.array([ALT], dtype=np.float32), "valid_hpos": np.array([1], dtype=np.int8)},
    }
    u = ulog_frames(topics, sysid=7)
    assert u.topic == "vehicle_global_position" and u.clock == "boot" and u.dropped == {"lat_lon_invalid": 5}
    assert u.home == pytest.approx((LAT, LON, ALT))
    dec = Decoder(None)
    assert dec.propose_origin(*u.home, "home_position")
    reps = [r for t_ns, f in u.frames for r in dec.feed(f, t_ns, "x.ulg")]
    assert len(reps) == 45 and {r.sysid for r in reps} == {7} and dec.stats["home_positions"] == 1
    assert reps[0].t_ns == 5_500_000_000 and reps[0].time_boot_ms == 5500
    assert reps[0].p_enu_m == pytest.approx([250.0 + 10.0, 250.0, 20.0], abs=0.05)
    assert reps[0].relative_alt_m == pytest.approx(20.0, abs=0.01)
    assert reps[0].v_enu_m_s == pytest.approx([20.0, 0.0, 0.0])
