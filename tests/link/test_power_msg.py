"""The power-limits wire format: the documented layout, round trips, conservative quantisation."""
import struct

import numpy as np
import pytest

from link.mav import mavlink
from link.power_msg import (
    MAX_LEVELS,
    PAYLOAD_TYPE_POWER_LIMITS,
    PowerLimits,
    PowerMsgError,
    decode_power_w,
    encode_power_w,
    node_sysid,
    split_levels,
)


def test_payload_type_is_private():
    assert 32768 <= PAYLOAD_TYPE_POWER_LIMITS <= 65535 and PAYLOAD_TYPE_POWER_LIMITS == 49374


def test_documented_layout_decodes():
    """A payload built by hand from the table in the module doc (and docs/power-limits.md)."""
    head = struct.pack("<BBBBHHIIQHHI", 1, 1, 3, 2, 7, 48, 1_700_000_000, 42,
                       1_765_000_000_123_456, 100, 0, 10_000)
    body = struct.pack("<HH", 0, 12_000)  # do not transmit, then 1e-6 W (-30 dBm)
    lim = PowerLimits.unpack(head + body)
    assert (lim.part_index, lim.part_count, lim.node_id, lim.first_step) == (1, 3, 7, 48)
    assert (lim.session, lim.seq, lim.issue_us, lim.dt_ms, lim.expiry_ms) == (1_700_000_000, 42, 1_765_000_000_123_456, 100, 10_000)
    np.testing.assert_allclose(lim.power_w, [0.0, 1e-6], rtol=1e-12)
    assert lim.pack() == head + body


def test_quantisation_never_rounds_up():
    p = 10 ** np.random.default_rng(1).uniform(-14, 2.5, 50_000)
    d = decode_power_w(encode_power_w(p))
    assert np.all(d <= p)
    assert np.all(d[p > 1e-14] >= p[p > 1e-14] * 10 ** (-0.01 / 10) * (1 - 1e-12))  # within one 0.01 dB step
    assert list(encode_power_w([0.0, -1.0, np.nan, 1e-20])) == [0, 0, 0, 0]
    assert encode_power_w([np.inf])[0] == 0xFFFF


def test_quantisation_survives_float_round_off_at_every_step():
    """Just below each exact level, log10 can round up onto that level: it must still decode lower."""
    levels = decode_power_w(np.arange(1, 0x10000))
    below = np.nextafter(levels, 0.0)
    assert np.all(decode_power_w(encode_power_w(below)) <= below)
    assert np.all(decode_power_w(encode_power_w(levels)) <= levels)


def test_round_trip_through_tunnel_and_pymavlink():
    codes = encode_power_w(np.geomspace(1e-6, 1e-3, 100))
    frames = split_levels(3, 1_700_000_000, 9, 1_765_000_000_000_000, 100, codes, 10_000)
    assert [len(f.codes) for f in frames] == [48, 48, 4] and {f.part_count for f in frames} == {3}
    mav = mavlink.MAVLink(None, 255, 190)
    rx = mavlink.MAVLink(None)
    rx.robust_parsing = True
    got = []
    for f in frames:
        (msg,) = rx.parse_buffer(f.to_tunnel(node_sysid(3)).pack(mav))
        assert msg.get_type() == "TUNNEL" and msg.target_system == 103
        got.append(PowerLimits.from_tunnel(msg))
    assert sum((g.codes for g in got), ()) == tuple(int(c) for c in codes)
    assert got[2].first_step == 96


def test_level_at_and_expiry():
    lim = split_levels(1, 5, 0, 1_000_000, 100, encode_power_w([1e-3, 2e-3, 3e-3]), expiry_ms=250)[0]
    t0 = 1_000_000 * 1000
    assert lim.level_at(t0 - 1) is None
    assert lim.level_at(t0) == pytest.approx(1e-3, rel=3e-3)
    assert lim.level_at(t0 + 150_000_000) == pytest.approx(2e-3, rel=3e-3)
    assert lim.level_at(t0 + 260_000_000) is None  # step 2 exists but the frame expired at 250 ms


@pytest.mark.parametrize("payload,match", [
    (b"\x01" * 10, "at least"),
    (struct.pack("<BBBBHHIIQHHI", 2, 0, 1, 1, 1, 0, 0, 0, 0, 100, 0, 100) + b"\0\0", "version 2"),
    (struct.pack("<BBBBHHIIQHHI", 1, 0, 1, 3, 1, 0, 0, 0, 0, 100, 0, 100) + b"\0\0", "n_levels=3"),
    (struct.pack("<BBBBHHIIQHHI", 1, 2, 2, 1, 1, 0, 0, 0, 0, 100, 0, 100) + b"\0\0", "part 2 of 2"),
    (struct.pack("<BBBBHHIIQHHI", 1, 0, 1, 1, 1, 0, 0, 0, 0, 0, 0, 100) + b"\0\0", "dt_ms is 0"),
])
def test_bad_payloads_raise_clear_errors(payload, match):
    with pytest.raises(PowerMsgError, match=match):
        PowerLimits.unpack(payload)


def test_bad_arguments():
    with pytest.raises(ValueError, match="sysid 255; expected 1..254"):
        node_sysid(155)
    with pytest.raises(ValueError, match="1..48 levels"):
        PowerLimits(1, 0, 0, 0, 100, 100, 0, tuple(range(MAX_LEVELS + 1))).pack()
    with pytest.raises(ValueError, match="at least one"):
        split_levels(1, 0, 0, 0, 100, [], 100)
