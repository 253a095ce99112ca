"""link.codec.Decoder: fix quality, origin discovery and sender binding (issues 12 and 13)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from link.codec import (
    MSG_GPS_GLOBAL_ORIGIN,
    Decoder,
    encode_global_position_int_fields,
    encode_gps_raw_int,
    encode_home_position,
)
from link.geodesy import EnuFrame, Origin
from link.mav import mavlink

A = ("10.0.0.1", 14550)
B = ("10.0.0.66", 14550)
LAT, LON, ALT = 47.3977419, 8.5455938, 488.0  # a flight far from the default origin (Zurich)


def fix(sysid=1, tb=1000, lat=LAT, lon=LON, alt=ALT + 30.0, rel=30.0, seq=0):
    return encode_global_position_int_fields(sysid, tb, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3),
                                             round(rel * 1e3), 100, 200, -50, seq=seq)


def _mav(sysid, seq=0):
    m = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    m.seq = seq
    return m


def test_new_encoders_are_byte_identical_to_pymavlink():
    assert encode_gps_raw_int(3, 123, 10, 20, 30, 2, 7, seq=5) == mavlink.MAVLink_gps_raw_int_message(
        123, 2, 10, 20, 30, 65535, 65535, 65535, 65535, 7).pack(_mav(3, 5))
    assert encode_home_position(3, 10, 20, 30, 99, seq=1) == mavlink.MAVLink_home_position_message(
        10, 20, 30, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 99).pack(_mav(3, 1))
    assert encode_home_position(3, 10, 20, 30, 99, msgid=MSG_GPS_GLOBAL_ORIGIN) == \
        mavlink.MAVLink_gps_global_origin_message(10, 20, 30, 99).pack(_mav(3))
    ref = mavlink.MAVLink_global_position_int_message(7, 11, 12, 13, 14, 15, 16, 17, 18).pack(_mav(2))
    assert encode_global_position_int_fields(2, 7, 11, 12, 13, 14, 15, 16, 17, 18) == ref


def test_pre_fix_zero_frames_are_counted_never_emitted():
    dec = Decoder(None)
    for k in range(5):
        assert dec.feed(fix(tb=k, lat=0.0, lon=0.0, alt=0.0, rel=0.0), k, A) == []
    assert dec.stats["no_fix_zero"] == 5 and dec.origin is None and dec.first_fix is None
    (r,) = dec.feed(fix(tb=10), 10, A)
    assert dec.first_fix == pytest.approx((LAT, LON, ALT + 30.0))
    assert all(math.isfinite(x) for x in r.p_enu_m)


def test_gps_raw_int_without_3d_fix_means_no_position():
    dec = Decoder(None)
    assert dec.feed(fix(tb=1), 1, A) != []  # no GPS_RAW_INT yet: the report stands on its own
    dec.feed(encode_gps_raw_int(1, 0, 0, 0, 0, fix_type=1), 2, A)
    assert dec.feed(fix(tb=3), 3, A) == [] and dec.stats["no_fix_gps"] == 1
    dec.feed(encode_gps_raw_int(1, 0, 1, 1, 1, fix_type=3), 4, A)
    assert len(dec.feed(fix(tb=5), 5, A)) == 1
    dec.feed(encode_gps_raw_int(2, 0, 0, 0, 0, fix_type=0), 6, A)  # another vehicle's GPS says nothing about 1
    assert len(dec.feed(fix(tb=7), 7, A)) == 1 and dec.stats["gps_raw"] == 3
    nav = Decoder(None, require_gps_fix=False)  # flying on external navigation: the GPS says "no GPS"
    nav.feed(encode_gps_raw_int(1, 0, 0, 0, 0, fix_type=0), 0, A)
    assert len(nav.feed(fix(), 1, A)) == 1 and nav.stats["no_fix_gps"] == 0


@pytest.mark.parametrize("kw,reason", [
    (dict(lat=91.0), "bad_latlon"), (dict(lon=-181.0), "bad_latlon"),
    (dict(alt=60_000.0), "bad_alt"), (dict(alt=-2_000_000.0), "bad_alt"),
])
def test_absurd_reports_are_rejected_with_a_reason(kw, reason):
    dec = Decoder(Origin())
    assert dec.feed(fix(**kw), 0, A) == []
    assert dec.stats[reason] == 1 and dec.first_fix is None
    assert len(dec.feed(fix(), 1, A)) == 1  # and the next good one is not lost


def test_origin_from_the_first_fix_puts_the_vehicle_at_250_250():
    dec = Decoder(None)
    assert (dec.origin, dec.origin_source, dec.first_fix_distance_m()) == (None, None, None)
    (r,) = dec.feed(fix(alt=ALT + 30.0, rel=30.0), 0, A)
    assert dec.origin_source == "first_fix" and dec.first_fix_distance_m() == pytest.approx(250 * 2**0.5, abs=2.0)
    assert dec.origin.alt_m == pytest.approx(ALT)  # the fix's home altitude (alt - relative_alt)
    assert r.p_enu_m == pytest.approx([250.0, 250.0, 30.0], abs=0.05)
    assert EnuFrame(dec.origin).to_enu(LAT, LON, ALT) == pytest.approx((250.0, 250.0, 0.0), abs=0.05)
    (r2,) = dec.feed(fix(lat=LAT + 0.001, tb=2000), 1, A)  # later fixes do not move it
    assert r2.p_enu_m[1] == pytest.approx(250.0 + 111.2, abs=0.5)


@pytest.mark.parametrize("msgid,source", [(242, "home_position"), (MSG_GPS_GLOBAL_ORIGIN, "gps_global_origin")])
def test_origin_from_home_or_ekf_origin_before_the_first_fix(msgid, source):
    dec = Decoder(None)
    home = (LAT - 0.002, LON + 0.003, ALT - 5.0)
    dec.feed(fix(lat=0.0, lon=0.0, alt=0.0, rel=0.0), 0, A)  # pre-fix frames do not set it
    dec.feed(encode_home_position(1, round(home[0] * 1e7), round(home[1] * 1e7), round(home[2] * 1e3), msgid=msgid),
             1, A)
    assert dec.origin_source == source
    assert EnuFrame(dec.origin).to_enu(*home) == pytest.approx((250.0, 250.0, 0.0), abs=0.05)
    (r,) = dec.feed(fix(), 2, A)
    assert r.p_enu_m == pytest.approx(np.array(EnuFrame(dec.origin).to_enu(LAT, LON, ALT + 30.0)), abs=1e-6)
    dec.feed(encode_home_position(1, 0, round(LON * 1e7), 0), 3, A)  # a later home does not move it
    assert dec.origin_source == source


def test_configured_origin_is_kept_and_discovery_only_records():
    o = Origin()
    dec = Decoder(o)
    dec.feed(encode_home_position(1, round(LAT * 1e7), round(LON * 1e7), 0), 0, A)
    dec.feed(fix(), 1, A)
    assert dec.origin == o and dec.origin_source == "configured"
    assert dec.first_fix_distance_m() == pytest.approx(16_400e3, rel=0.02)  # Canberra to Zurich: far
    assert dec.first_fix == pytest.approx((LAT, LON, ALT + 30.0)) and dec.home[1][0] == pytest.approx(LAT)


def test_propose_origin_takes_a_pre_scan_and_refuses_nonsense():
    dec = Decoder(None)
    assert not dec.propose_origin(float("nan"), 0.0, 0.0, "home_position")
    assert not dec.propose_origin(0.0, 0.0, 0.0, "home_position")
    assert dec.propose_origin(LAT, LON, ALT, "home_position") and dec.origin_source == "home_position"
    assert not dec.propose_origin(1.0, 1.0, 0.0, "first_fix")


def test_a_second_sender_for_a_bound_sysid_is_quarantined():
    said = []
    dec = Decoder(None, warn=said.append)
    reps = []
    for k in range(50):
        reps += dec.feed(fix(tb=1000 + 100 * k, seq=k), k * 100_000_000, A)
        reps += dec.feed(fix(tb=5, lat=LAT + 0.03, seq=k), k * 100_000_000 + 1, B)  # 3 km away
    reps += dec.feed(fix(sysid=2), 6_000_000_000, B)  # B may own another sysid
    assert [r.sysid for r in reps] == [1] * 50 + [2]
    assert max(abs(r.p_enu_m[1] - 250.0) for r in reps) < 1.0  # nothing of B's 3 km jump got through
    assert dec.stats["quarantined"] == 50 and dec.stats["sysid_collisions"] == 50
    assert len(said) == 1 and "sysid 1" in said[0] and "10.0.0.66:14550" in said[0] and "10.0.0.1" in said[0]
    assert dec.stats["restarts"] == 0  # B's time_boot_ms never mixed into A's


def test_a_quarantined_sender_cannot_blind_or_move_a_vehicle():
    dec = Decoder(None, warn=lambda s: None)
    dec.feed(fix(), 0, A)
    origin = dec.origin
    dec.feed(encode_gps_raw_int(1, 0, 0, 0, 0, fix_type=0), 1, B)
    dec.feed(encode_home_position(1, 10, 10, 0), 2, B)
    assert len(dec.feed(fix(tb=2000), 3, A)) == 1 and dec.origin == origin
    assert dec.stats["sysid_collisions"] == 2 and dec.stats["quarantined"] == 0


def test_rebinding_after_the_owner_fell_silent():
    said = []
    dec = Decoder(Origin(LAT, LON, ALT), warn=said.append, rebind_after_s=10.0)
    dec.feed(fix(), 0, A)
    assert dec.feed(fix(), 5_000_000_000, B) == []  # A silent for 5 s: still A's
    assert dec.feed(fix(), 15_000_000_001, B) != []  # silent 15 s: the link came back elsewhere
    assert dec.owner[1] == B and dec.stats["rebinds"] == 1 and len(said) == 2
    assert dec.feed(fix(), 15_100_000_000, A) == []  # and now A is the second sender
    never = Decoder(Origin(), rebind_after_s=None, warn=lambda s: None)
    never.feed(fix(), 0, A)
    assert never.feed(fix(), 10**15, B) == [] and never.stats["rebinds"] == 0


def test_quarantine_warnings_stay_bounded_under_many_spoofed_senders():
    said = []
    dec = Decoder(Origin(LAT, LON, ALT), warn=said.append)
    dec.feed(fix(), 0, A)
    for k in range(3000):
        dec.feed(fix(), 1, (f"10.1.{k // 250}.{k % 250}", 9999))
    assert dec.stats["quarantined"] == 3000 and len(said) == 1001 and "only counted" in said[-1]
