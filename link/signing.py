"""MAVLink2 message signing: keys, a sender that keeps its timestamp on the wall clock, and a
verifier without pymavlink 2.4.50's lock-out flaw.

Wire facts (MAVLink2 signing spec): a signed frame has bit 0 of `incompat_flags` set and ends with
a 13-byte block `link_id (u8) | timestamp (u48, little-endian) | signature (6 bytes)`, where the
timestamp counts 10 µs units since 2015-01-01 00:00:00 UTC and the signature is the first 6 bytes
of sha256(secret_key + frame[:-6]) (the whole frame up to and including the timestamp).

pymavlink's own `check_signature` stores the stream's timestamp *before* it compares the
signature, so a single forged frame stamped an hour in the future makes every genuine frame for
that hour look like a replay. `SigningVerifier.verify` compares the signature first and advances
the stream's timestamp only for an authentic frame; `check` + `commit` let a receiver advance it
only for a frame it goes on to accept.
"""
from __future__ import annotations

import hashlib
import hmac
import os
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

from link.mav import mavlink

KEY_LEN = 32
SIGNATURE_BLOCK_LEN = 13
IFLAG_SIGNED = 0x01
#: Unix time of the MAVLink signing epoch (2015-01-01 00:00:00 UTC), s.
SIGNING_EPOCH_UNIX_S = 1_420_070_400
#: Signing timestamp units per second (one unit = 10 µs).
SIGNING_TICKS_PER_S = 100_000

#: Verdicts returned by `SigningVerifier.verify` (also the names of its counters).
OK = "ok"
UNSIGNED = "unsigned"
BAD_SIGNATURE = "bad_signature"
REPLAYED = "replayed"
STALE = "stale"
MALFORMED = "malformed"
VERDICTS = (OK, UNSIGNED, BAD_SIGNATURE, REPLAYED, STALE, MALFORMED)
#: Only from a verifier given `future_window_s`: authentic, but stamped further ahead of the local
#: clock than that (a sender whose clock jumped; accepting it would lock the stream out until then).
FROM_FUTURE = "from_future"


def signing_timestamp(unix_s: float) -> int:
    """MAVLink signing timestamp (10 µs units since 2015-01-01 UTC) for a Unix time in seconds."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * SIGNING_TICKS_PER_S))


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte key MAVProxy derives from a passphrase (`signing setup PASS`): sha256(passphrase)."""
    if not isinstance(passphrase, str) or not passphrase:
        raise ValueError("signing passphrase must be a non-empty string")
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def load_key_file(path: str | os.PathLike) -> bytes:
    """Read a 32-byte signing key from a file: either exactly 32 raw bytes, or 64 hex digits
    (surrounding whitespace allowed). Raises FileNotFoundError or ValueError saying what was found."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"signing key file {str(p)!r} does not exist")
    raw = p.read_bytes()
    if len(raw) == KEY_LEN:
        return raw
    text = raw.strip()
    if len(text) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise ValueError(
        f"signing key file {str(p)!r} holds {len(raw)} bytes; expected 32 raw bytes or 64 hex digits"
    )


#: The environment variable a passphrase may come from, keeping it out of the process list.
PASSPHRASE_ENV = "COVERT_PASSPHRASE"
#: The same for the passphrase of the vehicles' signed telemetry (`covert run --vehicle-passphrase`).
VEHICLE_PASSPHRASE_ENV = "COVERT_VEHICLE_PASSPHRASE"


def key_file_warning(path: str | os.PathLike) -> str | None:
    """A one-line warning if the key file can be read or written by group or others (POSIX), else None."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return None
    if os.name == "posix" and mode & 0o077:
        return (f"signing key file {str(path)!r} is accessible by others (mode {mode & 0o777:o}); "
                f"chmod 600 {str(path)!r}")
    return None


def load_key(path_or_passphrase: str | os.PathLike | bytes) -> bytes:
    """A signing key from a key file (if the argument names an existing file, or is a Path), from
    32 raw bytes (returned as is), or else from a passphrase (sha256, as MAVProxy).

    A string that looks like a path (contains a path separator or ends in `.key`) but names no file
    raises FileNotFoundError rather than silently becoming a passphrase."""
    if isinstance(path_or_passphrase, (bytes, bytearray)):
        if len(path_or_passphrase) != KEY_LEN:
            raise ValueError(f"signing key must be {KEY_LEN} bytes, got {len(path_or_passphrase)}")
        return bytes(path_or_passphrase)
    if isinstance(path_or_passphrase, os.PathLike):
        return load_key_file(path_or_passphrase)
    if not isinstance(path_or_passphrase, str):
        raise ValueError(f"signing key must be a file path, a passphrase or 32 bytes, got {type(path_or_passphrase).__name__}")
    s = path_or_passphrase
    if os.path.isfile(s):
        return load_key_file(s)
    if os.sep in s or "/" in s or s.endswith(".key"):
        raise FileNotFoundError(f"signing key file {s!r} does not exist")
    return key_from_passphrase(s)


def check_key(key: bytes) -> bytes:
    """Return `key` as bytes, raising ValueError unless it is exactly 32 bytes."""
    if not isinstance(key, (bytes, bytearray)) or len(key) != KEY_LEN:
        n = len(key) if isinstance(key, (bytes, bytearray)) else type(key).__name__
        raise ValueError(f"signing key must be {KEY_LEN} bytes, got {n}")
    return bytes(key)


def signed_mav(key: bytes | None, src_system: int, src_component: int, link_id: int = 0,
               clock: Callable[[], float] = time.time) -> mavlink.MAVLink:
    """A pymavlink encoder (no file) that signs every frame it packs with `key` (unsigned if None).
    Call `bump_timestamp` before each burst so the timestamp follows the wall clock."""
    mav = mavlink.MAVLink(None, srcSystem=src_system, srcComponent=src_component)
    if key is not None:
        mav.signing.secret_key = check_key(key)
        mav.signing.sign_outgoing = True
        mav.signing.link_id = int(link_id) & 0xFF
        bump_timestamp(mav, clock)
    return mav


def bump_timestamp(mav: mavlink.MAVLink, clock: Callable[[], float] = time.time) -> int:
    """Advance the encoder's signing timestamp to the wall clock if it is behind (it only moves
    10 µs per frame by itself, so a receiver that restarts would soon reject it as stale).
    Never moves it backwards. Returns the new timestamp."""
    mav.signing.timestamp = max(mav.signing.timestamp, signing_timestamp(clock()))
    return mav.signing.timestamp


def sign_frame(frame: bytes, key: bytes, timestamp: int, link_id: int = 0) -> bytes:
    """An unsigned MAVLink2 frame (as `link.codec.encode_frame` makes it) signed with `key`: the
    signed flag set, the CRC recomputed over the new header, the 13-byte block appended (what
    pymavlink's encoder makes with the same key, link id and timestamp; tested equal)."""
    frame = bytes(frame)
    if len(frame) < 12 or frame[0] != mavlink.PROTOCOL_MARKER_V2 or len(frame) != 12 + frame[1]:
        raise ValueError("sign_frame takes one unsigned MAVLink2 frame")
    if frame[2] & ~IFLAG_SIGNED:
        raise ValueError(f"unknown incompat flags 0x{frame[2]:02x}")
    msgid = frame[7] | (frame[8] << 8) | (frame[9] << 16)
    cls = mavlink.mavlink_map.get(msgid)
    if cls is None:
        raise ValueError(f"message id {msgid} is not in the MAVLink dialect")
    if not 0 <= timestamp < 1 << 48:
        raise ValueError(f"signing timestamp must fit 48 bits, got {timestamp}")
    body = bytearray(frame[:-2])
    body[2] |= IFLAG_SIGNED
    crc = mavlink.x25crc(bytes(body[1:]))
    crc.accumulate(bytes((cls.crc_extra,)))
    signed = bytes(body) + crc.crc.to_bytes(2, "little") + bytes((link_id & 0xFF,)) + timestamp.to_bytes(6, "little")
    return signed + hashlib.sha256(check_key(key) + signed).digest()[:6]


class FrameSigner:
    """Signs frames for one link with `key`: each gets a timestamp newer than the last and no
    older than `clock()` (Unix s; a simulation passes its own clock so that a CU on the same
    accelerated clock finds them fresh)."""

    def __init__(self, key: bytes, link_id: int = 0, clock: Callable[[], float] = time.time):
        self.key = check_key(key)
        self.link_id = int(link_id) & 0xFF
        self.clock = clock
        self.timestamp = 0

    def sign(self, frame: bytes) -> bytes:
        self.timestamp = max(self.timestamp + 1, signing_timestamp(self.clock()))
        return sign_frame(frame, self.key, self.timestamp, self.link_id)


def frame_signature_fields(frame: bytes) -> tuple[int, int, int, int] | None:
    """(sysid, compid, link_id, timestamp) of a signed MAVLink2 frame, or None if not signed."""
    if len(frame) < 12 + SIGNATURE_BLOCK_LEN or frame[0] != mavlink.PROTOCOL_MARKER_V2 or not frame[2] & IFLAG_SIGNED:
        return None
    return frame[5], frame[6], frame[-13], int.from_bytes(frame[-12:-6], "little")


class SigningVerifier:
    """Checks MAVLink2 signatures, one monotonic timestamp per stream (link_id, sysid, compid),
    optionally split further by a `scope` the caller takes from the authenticated payload (the
    ground node uses the CU's session, so a restarted CU whose clock stepped back starts afresh
    while replays within a session stay rejected; see covert/cu/node.py).

    `verify(frame)` returns one of `VERDICTS`, counts it in `stats` and, for `ok`, advances the
    stream's timestamp. `check(frame)` returns the verdict and a token without advancing
    anything; `commit(token)` advances it later, for a caller that checks more (freshness,
    addressing) before it accepts the frame, so that an authentic frame it rejects (one signed
    an hour ahead by a CU whose clock jumped) moves nothing.
    - `unsigned`: a MAVLink1 frame, or a MAVLink2 frame without the signed flag;
    - `malformed`: the length does not match the header's payload length plus the signature block;
    - `bad_signature`: wrong key or altered bytes (stream state untouched);
    - `replayed`: authentic, but its timestamp is not newer than the stream's last one;
    - `stale`: authentic, first frame of a stream, but older than `new_stream_window_s` before
      the local clock (a recorded frame replayed to a freshly started receiver);
    - `from_future` (only with `future_window_s`): authentic, but stamped more than that ahead
      of the local clock;
    - `ok`: authentic and fresh.
    The local clock is `clock()` (Unix s), or the `now_s` given to `check` (a receiver that times
    frames by their arrival, e.g. the CU on its source clock, so that a replay of its log decides
    as the live run did).
    """

    def __init__(self, key: bytes, new_stream_window_s: float = 60.0,
                 clock: Callable[[], float] = time.time, future_window_s: float | None = None):
        self._key = check_key(key)
        if not new_stream_window_s >= 0:
            raise ValueError(f"new_stream_window_s must be >= 0 s, got {new_stream_window_s}")
        if future_window_s is not None and not future_window_s >= 0:
            raise ValueError(f"future_window_s must be >= 0 s (or None), got {future_window_s}")
        self._window = int(new_stream_window_s * SIGNING_TICKS_PER_S)
        self._future = None if future_window_s is None else int(future_window_s * SIGNING_TICKS_PER_S)
        self._clock = clock
        self.stream_timestamps: dict[tuple, int] = {}
        self.stats: Counter = Counter({v: 0 for v in VERDICTS})

    def signature_ok(self, frame: bytes) -> bool:
        """True if the frame's 6-byte signature matches the key (no freshness check, no state)."""
        digest = hashlib.sha256(self._key + bytes(frame[:-6])).digest()[:6]
        return hmac.compare_digest(digest, bytes(frame[-6:]))

    def verify(self, frame: bytes, scope: object = None, now_s: float | None = None) -> str:
        verdict, token = self.check(frame, scope, now_s)
        if token is not None:
            self.commit(token)
        return verdict

    def check(self, frame: bytes, scope: object = None, now_s: float | None = None) -> tuple[str, tuple | None]:
        """(verdict, token): token is not None only for `ok`; pass it to `commit` to accept."""
        verdict, token = self._check(bytes(frame), scope, now_s)
        self.stats[verdict] += 1
        return verdict, token

    def commit(self, token: tuple) -> None:
        """Advance the stream of an `ok` frame to its timestamp (never backwards)."""
        stream, ts = token
        if ts > self.stream_timestamps.get(stream, -1):
            self.stream_timestamps[stream] = ts

    def forget(self, scope: object) -> None:
        """Drop the streams of one scope (the caller no longer tracks it)."""
        for stream in [s for s in self.stream_timestamps if len(s) == 4 and s[3] == scope]:
            del self.stream_timestamps[stream]

    def _check(self, frame: bytes, scope: object, now_s: float | None) -> tuple[str, tuple | None]:
        if len(frame) < 3 or frame[0] != mavlink.PROTOCOL_MARKER_V2 or not frame[2] & IFLAG_SIGNED:
            return UNSIGNED, None
        if len(frame) != 10 + frame[1] + 2 + SIGNATURE_BLOCK_LEN:
            return MALFORMED, None
        # Authenticity first: a forged frame must not touch any state.
        if not self.signature_ok(frame):
            return BAD_SIGNATURE, None
        fields = frame_signature_fields(frame)
        if fields is None:  # shorter than a header and a signature block
            return MALFORMED, None
        sysid, compid, link_id, ts = fields
        stream: tuple = (link_id, sysid, compid) if scope is None else (link_id, sysid, compid, scope)
        last = self.stream_timestamps.get(stream)
        now = signing_timestamp(self._clock() if now_s is None else now_s)
        if self._future is not None and ts > now + self._future:
            return FROM_FUTURE, None
        if last is not None:
            if ts <= last:
                return REPLAYED, None
        elif ts + self._window < now:
            return STALE, None
        return OK, (stream, ts)
