"""MAVLink2 signing: keys, the verifier's verdicts, and the lock-out flaw it must not have."""
import hashlib
import time

import pytest

from link.mav import mavlink
from link.signing import (
    BAD_SIGNATURE,
    MALFORMED,
    OK,
    REPLAYED,
    STALE,
    UNSIGNED,
    SigningVerifier,
    bump_timestamp,
    frame_signature_fields,
    key_from_passphrase,
    load_key,
    load_key_file,
    signed_mav,
    signing_timestamp,
)

KEY = key_from_passphrase("genuine")
OTHER = key_from_passphrase("attacker")


def heartbeat(mav):
    return bytes(mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav))


def test_passphrase_key_is_sha256_like_mavproxy():
    assert key_from_passphrase("secret") == hashlib.sha256(b"secret").digest()
    assert load_key("secret") == hashlib.sha256(b"secret").digest()
    with pytest.raises(ValueError, match="non-empty"):
        key_from_passphrase("")


def test_key_files_raw_and_hex(tmp_path):
    raw = bytes(range(32))
    (tmp_path / "raw.key").write_bytes(raw)
    (tmp_path / "hex.key").write_text(raw.hex() + "\n")
    assert load_key_file(tmp_path / "raw.key") == raw
    assert load_key(str(tmp_path / "hex.key")) == raw
    (tmp_path / "short.key").write_bytes(b"x" * 31)
    with pytest.raises(ValueError, match="31 bytes; expected 32 raw bytes or 64 hex digits"):
        load_key(str(tmp_path / "short.key"))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_key(str(tmp_path / "missing.key"))  # a typo in a path never becomes a passphrase
    with pytest.raises(ValueError, match="32 bytes"):
        load_key(b"short")


def test_verdicts():
    v = SigningVerifier(KEY)
    good = signed_mav(KEY, 255, 190)
    f1, f2 = heartbeat(good), heartbeat(good)
    assert v.verify(f1) == OK
    assert v.verify(f1) == REPLAYED
    assert v.verify(f2) == OK
    assert v.verify(heartbeat(mavlink.MAVLink(None, 255, 190))) == UNSIGNED
    assert v.verify(heartbeat(signed_mav(OTHER, 255, 190))) == BAD_SIGNATURE
    tampered = bytearray(heartbeat(good))
    tampered[12] ^= 1
    assert v.verify(bytes(tampered)) == BAD_SIGNATURE
    assert v.verify(heartbeat(good)[:-1]) == MALFORMED
    assert v.stats[OK] == 2 and v.stats[REPLAYED] == 1 and v.stats[BAD_SIGNATURE] == 2


def test_stale_first_frame_of_a_stream_is_rejected():
    old = signed_mav(KEY, 255, 190, clock=lambda: time.time() - 3600)
    v = SigningVerifier(KEY, new_stream_window_s=60)
    assert v.verify(heartbeat(old)) == STALE
    assert v.verify(heartbeat(signed_mav(KEY, 255, 190))) == OK


def test_forged_future_frame_does_not_lock_out_the_genuine_sender():
    genuine = signed_mav(KEY, 255, 190)
    forger = signed_mav(OTHER, 255, 190, clock=lambda: time.time() + 3600)
    v = SigningVerifier(KEY)
    assert v.verify(heartbeat(genuine)) == OK
    assert v.verify(heartbeat(forger)) == BAD_SIGNATURE
    assert v.verify(heartbeat(genuine)) == OK  # pymavlink would say "replay" for the next hour
    # and for a stream the forger opened first
    v2 = SigningVerifier(KEY)
    assert v2.verify(heartbeat(forger)) == BAD_SIGNATURE
    assert v2.verify(heartbeat(genuine)) == OK


def test_pymavlink_itself_has_the_flaw():
    """The threat is real: pymavlink 2.4.50's own check locks the genuine sender out."""
    genuine = signed_mav(KEY, 255, 190)
    forger = signed_mav(OTHER, 255, 190, clock=lambda: time.time() + 3600)
    rx = mavlink.MAVLink(None)
    rx.robust_parsing = True
    rx.signing.secret_key = KEY
    ok = rx.parse_buffer(heartbeat(genuine))
    assert ok[0].get_type() == "HEARTBEAT"
    rx.parse_buffer(heartbeat(forger))
    after = rx.parse_buffer(heartbeat(genuine))
    assert after[0].get_type() == "BAD_DATA"


def test_sender_timestamp_follows_wall_clock():
    t = [time.time()]
    mav = signed_mav(KEY, 255, 190, clock=lambda: t[0])
    f = heartbeat(mav)
    ts0 = frame_signature_fields(f)[3]
    assert abs(ts0 - signing_timestamp(t[0])) <= 1
    t[0] += 120.0  # two minutes later, a handful of frames sent meanwhile
    bump_timestamp(mav, lambda: t[0])
    ts1 = frame_signature_fields(heartbeat(mav))[3]
    assert ts1 - ts0 >= 120 * 100_000
    # a receiver started now accepts it (without the bump it is > 60 s old and stale)
    assert SigningVerifier(KEY, clock=lambda: t[0]).verify(heartbeat(mav)) == OK
    t[0] -= 10.0  # clock steps back: never moves the timestamp backwards
    before = mav.signing.timestamp
    assert bump_timestamp(mav, lambda: t[0]) == before


def test_sign_frame_is_what_pymavlink_signs_and_the_verifier_accepts():
    """Our encoder's unsigned frame + sign_frame == pymavlink's signed frame, byte for byte."""
    from link.codec import encode_heartbeat
    from link.signing import sign_frame
    mav = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.link_id = KEY, True, 5
    mav.signing.timestamp = ts = signing_timestamp(time.time())
    ref = bytes(mavlink.MAVLink_heartbeat_message(1, 3, 81, 0, 4, 3).pack(mav))
    mine = sign_frame(encode_heartbeat(3, 1, 1, 3, seq=0, base_mode=81, custom_mode=0, system_status=4), KEY, ts, 5)
    assert mine == ref
    assert SigningVerifier(KEY).verify(mine) == OK and SigningVerifier(OTHER).verify(mine) == BAD_SIGNATURE
    with pytest.raises(ValueError, match="one unsigned MAVLink2 frame"):
        sign_frame(mine, KEY, ts)


def test_frame_signer_timestamps_follow_its_clock_and_only_increase():
    from link.codec import encode_heartbeat
    from link.signing import FrameSigner
    t = {"now": 1_800_000_000.0}
    signer = FrameSigner(KEY, clock=lambda: t["now"])
    a, b = signer.sign(encode_heartbeat(1)), signer.sign(encode_heartbeat(1))
    t["now"] += 5.0
    c = signer.sign(encode_heartbeat(1))
    ts = [frame_signature_fields(f)[3] for f in (a, b, c)]
    assert ts[0] == signing_timestamp(1_800_000_000.0) and ts[1] == ts[0] + 1
    assert ts[2] == signing_timestamp(1_800_000_005.0)
    v = SigningVerifier(KEY, clock=lambda: t["now"])
    assert [v.verify(f) for f in (a, b, c, b)] == [OK, OK, OK, REPLAYED]


def test_future_window_rejects_and_moves_nothing():
    from link.signing import FROM_FUTURE
    now = time.time()
    v = SigningVerifier(KEY, future_window_s=10.0, clock=lambda: now)
    ahead = signed_mav(KEY, 1, 1, clock=lambda: now + 3600)
    genuine = signed_mav(KEY, 1, 1, clock=lambda: now)
    assert v.verify(heartbeat(ahead)) == FROM_FUTURE and v.stream_timestamps == {}
    assert v.verify(heartbeat(genuine)) == OK
    assert v.verify(heartbeat(ahead), now_s=now + 3600) == OK  # judged on the clock given
