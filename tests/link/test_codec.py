"""link.codec: frames byte-identical to pymavlink, round trips, and robustness to bad input."""
from __future__ import annotations

import numpy as np
import pytest

from link.codec import (
    Decoder,
    complete_prefix,
    decode,
    encode_frame,
    encode_global_position_int,
    encode_global_position_int_batch,
    encode_heartbeat,
    enu_to_gpi,
)
from link.geodesy import EnuFrame, Origin, enu_to_geodetic, geodetic_to_enu
from link.mav import mavlink


def _mav(sysid=1, compid=1, seq=0):
    m = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    m.seq = seq
    m.robust_parsing = True
    return m


def _pymavlink_parse(buf: bytes):
    m = _mav()
    return [x for x in (m.parse_buffer(buf) or []) if x.get_type() != "BAD_DATA"]


def _random_gpi_fields(rng, n):
    """Integer GLOBAL_POSITION_INT fields over their full ranges, with many zeros (MAVLink2 trims
    trailing zero bytes, so zeros exercise the padding path)."""
    f = np.stack([
        rng.integers(0, 2**32, n), rng.integers(-900_000_000, 900_000_000, n),
        rng.integers(-1_800_000_000, 1_800_000_000, n), rng.integers(-2**31, 2**31, n),
        rng.integers(-2**31, 2**31, n), rng.integers(-2**15, 2**15, n), rng.integers(-2**15, 2**15, n),
        rng.integers(-2**15, 2**15, n), rng.integers(0, 2**16, n)], axis=1)
    f[rng.random(f.shape) < 0.2] = 0
    return f


def test_frames_are_byte_identical_to_pymavlink(rng, origin):
    for _ in range(200):
        sysid, seq = int(rng.integers(1, 256)), int(rng.integers(0, 256))
        p, v = rng.uniform(-1000, 1000, 3), rng.uniform(-40, 40, 3)
        tb = int(rng.integers(0, 2**32))
        fields = [int(x) for x in enu_to_gpi(p, v, origin)]
        ref = mavlink.MAVLink_global_position_int_message(tb, *fields)
        for version in (1, 2):
            ours = encode_global_position_int(sysid, tb, p, v, origin, compid=1, seq=seq, mavlink_version=version)
            assert ours == ref.pack(_mav(sysid, 1, seq), force_mavlink1=(version == 1))
    hb = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 0, mavlink.MAV_STATE_ACTIVE, 3)
    assert encode_heartbeat(7, seq=9) == hb.pack(_mav(7, 1, 9))


def test_round_trip_enu_frame_enu(rng, origin):
    n = 3000
    p = np.column_stack([rng.uniform(-3000, 3500, n), rng.uniform(-3000, 3500, n), rng.uniform(-50, 1500, n)])
    v = rng.uniform(-60, 60, (n, 3))
    sysids = rng.integers(1, 256, n)
    frames = encode_global_position_int_batch(sysids, 123456, p, v, origin, seqs=np.arange(n) % 256)
    reps = Decoder(origin).feed(b"".join(frames), t_ns=42)
    assert len(reps) == n
    got_p = np.array([r.p_enu_m for r in reps])
    got_v = np.array([r.v_enu_m_s for r in reps])
    assert np.max(np.hypot(*(got_p - p)[:, :2].T)) < 0.02
    assert np.max(np.abs(got_p[:, 2] - p[:, 2])) < 0.01
    assert np.max(np.linalg.norm(got_v - v, axis=1)) < 0.01
    assert [r.sysid for r in reps] == list(sysids)
    assert all(r.t_ns == 42 and r.time_boot_ms == 123456 and r.compid == 1 for r in reps)
    rel = np.array([r.relative_alt_m for r in reps])
    assert np.max(np.abs(rel - p[:, 2])) < 0.001
    alt = np.array([r.alt_m for r in reps])
    assert np.max(np.abs(alt - enu_to_geodetic(p, origin)[2])) < 0.001


def test_scalar_and_vector_field_conversions_agree(rng, origin):
    from link.codec import _enu_to_gpi_scalar

    p = rng.uniform(-3000, 3000, (3000, 3))
    v = np.round(rng.uniform(-50, 50, (3000, 3)), int(rng.integers(0, 4)))  # some exact .5 cm/s ties
    v[:50] = 0.0
    vec = enu_to_gpi(p, v, origin)
    sca = np.array([_enu_to_gpi_scalar(*a, *b, origin) for a, b in zip(p, v)])
    assert np.array_equal(vec, sca)
    one = encode_global_position_int_batch([1], 5, p[:1], v[:1], origin, [0])[0]
    assert encode_global_position_int(1, 5, p[0], v[0], origin) == one


def test_heading_and_unknown_heading(origin):
    east = decode(encode_global_position_int(1, 0, [0, 0, 100], [20, 0, 0], origin), 0)[0]
    north_west = decode(encode_global_position_int(1, 0, [0, 0, 100], [-5, 5, 0], origin), 0)[0]
    still = decode(encode_global_position_int(1, 0, [0, 0, 100], [0, 0, 1], origin), 0)[0]
    assert east.hdg_deg == pytest.approx(90.0)
    assert north_west.hdg_deg == pytest.approx(315.0)
    assert still.hdg_deg is None


def test_fast_path_matches_pymavlink_parser(rng, origin):
    fields = _random_gpi_fields(rng, 1500)
    frames, version = [], []
    for k, f in enumerate(fields):
        msg = mavlink.MAVLink_global_position_int_message(*[int(x) for x in f])
        v1 = bool(k % 3 == 0)
        frames.append(msg.pack(_mav(int(k % 255 + 1), 1, k % 256), force_mavlink1=v1))
        version.append(1 if v1 else 2)
    ref = _pymavlink_parse(b"".join(frames))
    dec = Decoder(origin, quality=False)  # the parser alone: these fields span every integer, absurd ones too
    ours = dec.feed(b"".join(frames), 0)
    assert len(ours) == len(ref) == len(frames)
    frame = EnuFrame(origin)
    for r, m, fb, ver in zip(ours, ref, frames, version):
        assert (r.sysid, r.compid, r.time_boot_ms) == (m.get_srcSystem(), m.get_srcComponent(), m.time_boot_ms)
        assert (round(r.lat_deg * 1e7), round(r.lon_deg * 1e7), round(r.alt_m * 1e3)) == (m.lat, m.lon, m.alt)
        assert round(r.relative_alt_m * 1e3) == m.relative_alt
        assert np.allclose(r.v_enu_m_s, [m.vy / 100, m.vx / 100, -m.vz / 100], atol=1e-12)
        assert (r.hdg_deg is None) == (m.hdg == 65535)
        if m.hdg != 65535:
            assert round(r.hdg_deg * 100) == m.hdg
        assert np.allclose(r.p_enu_m, frame.to_enu(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3), atol=1e-9)
        assert r.raw == fb == bytes(m.get_msgbuf())
        assert r.mavlink_version == ver
    assert dec.stats["frames"] == dec.stats["positions"] == len(frames)
    assert dec.stats["rejected"] == 0


def test_enu_frame_agrees_with_pymap3d(rng, origin):
    p = rng.uniform(-5000, 5000, (200, 3))
    lat, lon, alt = enu_to_geodetic(p, origin)
    fr = EnuFrame(origin)
    ours = np.array([fr.to_enu(a, b, c) for a, b, c in zip(lat, lon, alt)])
    assert np.max(np.abs(ours - p)) < 1e-6
    back = np.array([fr.to_geodetic(*row) for row in p])
    assert np.max(np.abs(geodetic_to_enu(back[:, 0], back[:, 1], back[:, 2], origin) - p)) < 1e-6


def _bad_items(rng, origin, n):
    """A seeded scene: valid frames mixed with each kind of bad input. Returns [(kind, bytes)]."""
    items = []
    for k in range(n):
        good = encode_global_position_int(k % 5 + 1, 100 * k, rng.uniform(0, 500, 3), rng.uniform(-20, 20, 3),
                                          origin, seq=k % 256, mavlink_version=1 if k % 4 == 0 else 2)
        items.append(("good", good))
        kind = ["random", "truncated", "badcrc", "unknown", "heartbeat"][k % 5]
        if kind == "random":
            junk = rng.integers(0, 256, int(rng.integers(1, 120))).astype(np.uint8).tobytes()
            items.append(("random", b"\xfd" + junk if k % 2 else junk))
        elif kind == "truncated":
            items.append(("truncated", good[:int(rng.integers(1, len(good)))]))
        elif kind == "badcrc":
            b = bytearray(good)
            b[12] ^= 0x5A
            items.append(("badcrc", bytes(b)))
        elif kind == "unknown":
            items.append(("unknown", bytes([0xFD, 6, 0, 0, 1, 9, 1, 0x40, 0x9C, 0x00]) + bytes(6) + b"\x12\x34"))
        else:
            items.append(("heartbeat", encode_heartbeat(k % 5 + 1, seq=k % 256)))
    return items


def test_bad_datagrams_cost_no_valid_frame_and_are_counted(rng, origin):
    items = _bad_items(rng, origin, 400)
    dec = Decoder(origin)
    reps = []
    for kind, data in items:
        before = dict(dec.stats)
        got = dec.feed(data, 0, ("127.0.0.1", 5000))
        reps += got
        d = {k: dec.stats[k] - before[k] for k in before}
        if kind == "good":
            assert len(got) == 1 and d["positions"] == 1 and d["rejected"] == d["unknown"] == 0
        elif kind == "heartbeat":
            assert d["heartbeats"] == 1 and d["rejected"] == d["unknown"] == 0
        elif kind == "unknown":
            assert d["unknown"] == 1 and d["rejected"] == 0 and d["frames"] == 0
        else:  # random bytes may hold something shaped like a frame of an unknown message
            assert got == [] and d["frames"] == 0 and d["rejected"] + d["unknown"] >= 1
            assert d["rejected_bytes"] + 12 * d["unknown"] >= 1
    assert [r.raw for r in reps] == [d for k, d in items if k == "good"]
    assert dec.stats["datagrams"] == len(items)


def test_bad_bytes_inside_one_stream_cost_no_valid_frame(rng, origin):
    items = _bad_items(rng, origin, 400)
    dec = Decoder(origin)
    reps = dec.feed(b"".join(d for _, d in items), 0)
    assert [r.raw for r in reps] == [d for k, d in items if k == "good"]
    assert dec.stats["rejected"] >= 200  # runs of junk between good frames
    assert dec.stats["unknown"] >= sum(k == "unknown" for k, _ in items)
    # Pure garbage of every length never raises.
    for size in range(0, 300, 7):
        dec.feed(rng.integers(0, 256, size).astype(np.uint8).tobytes(), 0)


def test_signed_frames_decoded_and_counted(origin):
    m = _mav(3, 1, 0)
    m.signing.secret_key = bytes(range(32))
    m.signing.sign_outgoing = True
    m.signing.link_id = 1
    m.signing.timestamp = 1
    frame = mavlink.MAVLink_global_position_int_message(1, -353632610, 1491652300, 584000, 0, 0, 0, 0, 0).pack(m)
    dec = Decoder(origin)
    reps = dec.feed(frame, 0)
    assert frame[2] & 0x01 and len(frame) > 13 + 12
    assert len(reps) == 1 and reps[0].sysid == 3 and dec.stats["signed"] == 1
    assert np.allclose(reps[0].p_enu_m, [0.0, 0.0, 0.0], atol=0.02)


def test_counts_collisions_restarts_and_reordering(origin):
    dec = Decoder(origin)
    f = lambda tb, s=4: encode_global_position_int(s, tb, [1, 2, 3], [1, 0, 0], origin)  # noqa: E731
    dec.feed(f(10_000), 0, ("10.0.0.1", 14550))
    dec.feed(f(10_100), 0, ("10.0.0.1", 14550))
    dec.feed(f(10_050), 0, ("10.0.0.1", 14550))  # late by 50 ms
    dec.feed(f(200), 0, ("10.0.0.1", 14550))  # rebooted
    dec.feed(f(300), 0, ("10.0.0.2", 14550))  # same sysid, another sender
    dec.feed(f(300, s=5), 0, ("10.0.0.2", 14550))
    assert dec.stats["out_of_order"] == 1
    assert dec.stats["restarts"] == 1
    assert dec.stats["sysid_collisions"] == 1


def test_complete_prefix_reassembles_a_split_stream(rng, origin):
    items = _bad_items(rng, origin, 60)
    stream = b"".join(d for _, d in items)
    cuts = np.sort(rng.integers(0, len(stream), 80))
    dec, buf, reps = Decoder(origin), b"", []
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(stream)]):
        buf += stream[a:b]
        k = complete_prefix(buf)
        reps += dec.feed(buf[:k], 0)
        buf = buf[k:]
    reps += dec.feed(buf, 0)
    assert [r.raw for r in reps] == [d for k, d in items if k == "good"]


def test_encoder_rejects_bad_arguments(origin):
    with pytest.raises(ValueError, match="finite"):
        encode_global_position_int(1, 0, [np.nan, 0, 0], [0, 0, 0], origin)
    with pytest.raises(ValueError, match="327"):
        encode_global_position_int(1, 0, [0, 0, 0], [400, 0, 0], origin)
    with pytest.raises(ValueError, match="sysid"):
        encode_global_position_int(300, 0, [0, 0, 0], [0, 0, 0], origin)
    with pytest.raises(ValueError, match="shape"):
        encode_global_position_int(1, 0, [0, 0], [0, 0], origin)
    with pytest.raises(ValueError, match="sysids"):
        encode_global_position_int_batch([1, 2], 0, np.zeros((3, 3)), np.zeros((3, 3)), origin, [0, 0])
    with pytest.raises(ValueError, match="dialect"):
        encode_frame(40000, bytes(6), 1)
    with pytest.raises(ValueError, match="mavlink_version"):
        encode_frame(0, bytes(9), 1, mavlink_version=3)


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_coord = st.floats(-20_000, 20_000, allow_nan=False)
_speed = st.floats(-150, 150, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(e=_coord, n=_coord, u=st.floats(-400, 8000, allow_nan=False), ve=_speed, vn=_speed, vu=_speed,
       lat=st.floats(-80, 80), lon=st.floats(-179, 179), version=st.sampled_from([1, 2]))
def test_round_trip_property(e, n, u, ve, vn, vu, lat, lon, version):
    """Any state within 20 km of any origin on Earth survives ENU -> frame -> ENU."""
    origin = Origin(lat, lon, 100.0)
    frame = encode_global_position_int(9, 77, [e, n, u], [ve, vn, vu], origin, mavlink_version=version)
    (r,) = Decoder(origin, quality=False).feed(frame, 0)  # the codec alone: (0, 0) itself reads as "no fix"
    assert np.hypot(r.p_enu_m[0] - e, r.p_enu_m[1] - n) < 0.02
    assert abs(r.p_enu_m[2] - u) < 0.01
    assert np.linalg.norm(r.v_enu_m_s - [ve, vn, vu]) < 0.01
    assert r.mavlink_version == version
