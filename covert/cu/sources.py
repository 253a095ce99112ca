"""Where a CU's ticks come from. A source owns the clock and yields one `SourceTick` per tick.

- `UdpMavlinkSource`: live, any MAVLink connection string (`link.connection.MavlinkReceiver`);
  wall clock (scaled by `time_scale` for an accelerated simulation), ticks paced in real time.
- `McapReplaySource`: a recorded log's `/mavlink/in`, with the log's clock and the live run's
  tick boundaries (from `/cu/stats`), as fast as the machine goes.
- `TlogSource` (a telemetry log) and `UlogSource` (a PX4 ULog, `link.ulog`): a flight's frames
  with their recorded clock. `file_source(path, rate_hz, duration_s)` picks one by content.

All hand the CU the same `link.connection.Datagram`s, so one loop serves live and replay.
File sources have `home`: (lat, lon, alt, kind) from a pre-scan of the file for HOME_POSITION /
GPS_GLOBAL_ORIGIN / home_position, or None, for `Decoder.propose_origin(*source.home)`.
The live source bounds its input (`InputLimiter`): oversize datagrams and what a sender sends
beyond its datagram and byte budget per second are dropped before decode and record, counted.

~590 lines, over the ~400 guide: every way ticks reach the CU is here, side by side, so the live,
replay and file sources stay one contract (SourceTick, stats, home, done) that the loop relies on.
A truth side channel (the simulated swarm's `--truth-out`, JSON over UDP; APIS.md) is optional.
"""
from __future__ import annotations

import json
import math
import os
import socket
import struct
import sys
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol

from link.codec import Decoder, count_frames
from link.connection import Datagram, MavlinkReceiver
from link.mcap_io import MCAP_MAGIC, log_header, read_log
from link.ulog import is_ulog, read_ulog


class NotALogError(ValueError):
    """A file source that is not a tlog, ULog or MCAP log of ours (one line: what was expected)."""


EXPECTED_FILES = ("a MAVLink telemetry log (.tlog: 8-byte big-endian µs time stamp before each frame), "
                  "a PX4 ULog (.ulg) or an MCAP log recorded by covert")


@dataclass(frozen=True)
class SourceTick:
    """t_ns: the tick's time on the source clock (int ns). datagrams: received since the last tick
    (each stamped on the same clock). truth: simulation truth dicts received since the last tick,
    each with its receive time `t_ns`. done: the sender said it has finished (truth `done`)."""

    t_ns: int
    datagrams: tuple
    truth: tuple = ()
    done: bool = False


class Source(Protocol):
    """One verb: yield ticks until the stream ends."""

    stats: Counter

    def ticks(self) -> Iterator[SourceTick]: ...

    def close(self) -> None: ...


class _ScaledClock:
    """Source time = start + (wall - start) * scale, in integer ns."""

    def __init__(self, scale: float, t0_ns: int | None = None):
        self.scale = float(scale)
        self.t0 = time.time_ns() if t0_ns is None else int(t0_ns)

    def __call__(self, wall_ns: int | None = None) -> int:
        w = time.time_ns() if wall_ns is None else wall_ns
        if self.scale == 1.0:
            return w
        return self.t0 + int(round((w - self.t0) * self.scale))


_SO_TIMESTAMPNS = 35  # Linux: the kernel stamps each datagram on arrival (SCM_TIMESTAMPNS = 35)


class TruthListener:
    """Non-blocking UDP socket for the simulation's truth JSON (`HOST:PORT`; port 0 picks one).

    Each truth dict gets `t_ns`, its arrival time on the source clock: the kernel's receive stamp
    (SO_TIMESTAMPNS) where the platform has it, so truth is timed like the MAVLink frames it
    belongs to even though it is read only once a tick; else the time it is read.
    Bad datagrams are counted in `stats["truth_rejected"]`, never raised."""

    def __init__(self, addr: str):
        host, _, port = addr.rpartition(":")
        if not host or not port.isdigit():
            raise ValueError(f"truth address {addr!r}: expected HOST:PORT such as 127.0.0.1:14600")
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, int(port)))
        except OSError as e:
            self._sock.close()
            raise ValueError(f"cannot listen for truth on {addr!r}: {e.strerror or e}") from None
        self._sock.setblocking(False)
        self._kernel_stamps = sys.platform.startswith("linux")
        if self._kernel_stamps:
            try:
                self._sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
            except OSError:
                self._kernel_stamps = False
        self.address = self._sock.getsockname()
        self.stats: Counter = Counter(truth=0, truth_rejected=0)

    def drain(self, clock) -> list[dict]:
        out = []
        while True:
            try:
                data, anc, _, _ = self._sock.recvmsg(1 << 20, 64)
            except (BlockingIOError, InterruptedError):
                break
            wall_ns = None
            for level, kind, blob in anc:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(blob) >= 16:
                    sec, nsec = struct.unpack("qq", blob[:16])
                    wall_ns = sec * 1_000_000_000 + nsec
            try:
                d = json.loads(data)
                if not isinstance(d, dict):
                    raise ValueError("not a JSON object")
            except ValueError:
                self.stats["truth_rejected"] += 1
                continue
            d["t_ns"] = clock(wall_ns)
            self.stats["truth"] += 1
            out.append(d)
        return out

    def close(self) -> None:
        self._sock.close()


class InputLimiter:
    """Bounds what the network can make the CU decode and record, per sender.

    A datagram over `max_datagram_b` bytes is dropped (`oversize`, `oversize_bytes`): one MAVLink
    frame is at most 280 bytes and a router packs a few into one MTU, so more is a flood. Each
    sender then has two token buckets refilled on the source clock, `max_datagrams_s` datagrams and
    `max_bytes_s` bytes per second (a burst of one second's worth); a datagram beyond either is
    dropped (`rate_limited`, `rate_limited_bytes`, and `budget_exceeded` once per sender and
    second it happens in). What is dropped here is neither decoded nor recorded on /mavlink/in, so
    a replay of the log sees what the live CU saw. At most `max_senders` senders are tracked
    (idle ones are forgotten first); datagrams from more are dropped (`senders_full`).
    None for a limit switches it off. stats: the counters above plus `passed`.
    """

    def __init__(self, max_datagram_b: int | None = 2048, max_datagrams_s: float | None = 2000.0,
                 max_bytes_s: float | None = 256 * 1024, max_senders: int = 4096):
        for name, v in (("max_datagram_b", max_datagram_b), ("max_datagrams_s", max_datagrams_s),
                        ("max_bytes_s", max_bytes_s)):
            if v is not None and not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a finite number > 0 (or None: no limit), got {v}")
        self.max_datagram_b = max_datagram_b
        self.max_datagrams_s = max_datagrams_s
        self.max_bytes_s = max_bytes_s
        self.max_senders = int(max_senders)
        self.stats: Counter = Counter(passed=0, oversize=0, oversize_bytes=0, rate_limited=0, rate_limited_bytes=0,
                                      budget_exceeded=0, senders_full=0)
        self._buckets: dict = {}  # sender -> [t_ns last refill, datagram tokens, byte tokens, second over]

    def _bucket(self, sender, t_ns: int):
        b = self._buckets.get(sender)
        if b is None:
            if len(self._buckets) >= self.max_senders:
                idle = [s for s, x in self._buckets.items() if t_ns - x[0] > 2_000_000_000]
                for s in idle:
                    del self._buckets[s]
                if len(self._buckets) >= self.max_senders:
                    return None
            b = self._buckets[sender] = [t_ns, self.max_datagrams_s or 0.0, self.max_bytes_s or 0.0, -1]
        return b

    def admit(self, t_ns: int, size: int, sender, datagram_limit: bool = True) -> bool:
        """Whether a datagram of `size` bytes from `sender` at source time t_ns may pass (counted)."""
        st = self.stats
        if datagram_limit and self.max_datagram_b is not None and size > self.max_datagram_b:
            st["oversize"] += 1
            st["oversize_bytes"] += size
            return False
        if self.max_datagrams_s is None and self.max_bytes_s is None:
            st["passed"] += 1
            return True
        b = self._bucket(sender, t_ns)
        if b is None:
            st["senders_full"] += 1
            return False
        dt = max(0, t_ns - b[0]) * 1e-9
        b[0] = max(b[0], t_ns)
        if self.max_datagrams_s is not None:
            b[1] = min(self.max_datagrams_s, b[1] + dt * self.max_datagrams_s)
        if self.max_bytes_s is not None:
            b[2] = min(self.max_bytes_s, b[2] + dt * self.max_bytes_s)
        if (self.max_datagrams_s is not None and b[1] < 1.0) or (self.max_bytes_s is not None and b[2] < size):
            st["rate_limited"] += 1
            st["rate_limited_bytes"] += size
            second = t_ns // 1_000_000_000
            if b[3] != second:
                b[3] = second
                st["budget_exceeded"] += 1
            return False
        b[1] -= 1.0
        b[2] -= size
        st["passed"] += 1
        return True


class UdpMavlinkSource:
    """Live MAVLink from `conn`, ticked at `rate_hz` of source time.

    time_scale: source seconds per wall second (the simulation's --speedup; 1 for real vehicles).
    duration_s: stop after this much source time (None: run until `done` or interrupted).
    truth: an optional `TruthListener`. After the sender's `done`, the source drains for
    `drain_after_done_s` of wall time more, then ends.
    wait_first_s: if set, the clock starts at the first datagram (waiting up to this many wall
    seconds for it; no ticks at all if none comes). stop_when: an optional callable checked every
    tick; True ends the source (e.g. the simulation process exited). wall_timeout_s: a wall-clock
    bound on the whole run. limiter: the `InputLimiter` every datagram passes first (default one
    with its default limits; the datagram size limit applies to UDP only, a TCP read being a
    stream chunk); its counters are in `stats` as `input_<name>`. recv_batch: datagrams read per
    receive call at most, so a flood cannot hold the tick for long in one call (256 x 64 KB is ~10 ms).
    The receiver gives each sender of valid MAVLink its own kernel queue (link.connection
    `MavlinkReceiver` peer sockets), so a flood from elsewhere fills only the shared one; its
    counters are in `stats` as `rx_<name>` (`rx_rcvbuf_bytes`: the buffer the kernel granted).
    """

    def __init__(self, conn: str, rate_hz: float = 10.0, time_scale: float = 1.0, duration_s: float | None = None,
                 truth: TruthListener | None = None, drain_after_done_s: float = 0.3,
                 wait_first_s: float | None = None, stop_when=None, wall_timeout_s: float | None = None,
                 limiter: InputLimiter | None = None, recv_batch: int = 256):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        if duration_s is not None and not duration_s > 0:
            raise ValueError(f"duration must be > 0 s, got {duration_s}")
        self.home = None
        self.receiver = MavlinkReceiver(conn, max_batch=recv_batch)
        self.rate_hz = float(rate_hz)
        self.time_scale = float(time_scale)
        self.duration_s = duration_s
        self.truth = truth
        self.drain_after_done_s = drain_after_done_s
        self.wait_first_s = wait_first_s
        self.stop_when = stop_when
        self.wall_timeout_s = wall_timeout_s
        self.clock = _ScaledClock(time_scale)
        self.limiter = limiter if limiter is not None else InputLimiter()
        self._udp = self.receiver.endpoint.kind in ("udpin", "udp", "udpout")
        if self._udp:  # the limit is applied as each datagram is read, before it is even copied
            self.receiver.admit = self._gate
            self.receiver.read_cap = self.limiter.max_datagram_b  # an oversize one is never copied whole
        self.stats: Counter = Counter(datagrams=0, ticks=0, late_ticks=0)
        if self.receiver.rcvbuf_bytes is not None:
            self.stats["rx_rcvbuf_bytes"] = self.receiver.rcvbuf_bytes
        self.sim_sent: int | None = None

    @property
    def address(self):
        return self.receiver.address

    def _gate(self, t_ns: int, size: int, sender) -> bool:
        return self.limiter.admit(self.clock(t_ns) if self.time_scale != 1.0 else t_ns, size, sender, True)

    def _admit(self, batch) -> list:
        """The datagrams of one receive call on the source clock that the limiter lets through
        (UDP: the receiver applied it already, as each was read)."""
        if self.time_scale != 1.0:
            batch = [Datagram(self.clock(d.t_ns), d.data, d.sender) for d in batch]
        if self._udp:
            return batch
        admit = self.limiter.admit
        return [d for d in batch if admit(d.t_ns, len(d.data), d.sender, False)]

    def ticks(self) -> Iterator[SourceTick]:
        period_wall_s = 1.0 / (self.rate_hz * self.time_scale)
        wall_start = time.monotonic()
        first: list = []
        if self.wait_first_s is not None:
            while not first and time.monotonic() - wall_start < self.wait_first_s:
                if self.stop_when is not None and self.stop_when():
                    break
                first = self.receiver.recv(0.05)
            if not first:
                self.stats["no_data"] += 1
                return
            self.clock = _ScaledClock(self.time_scale, first[0].t_ns)
        start = time.monotonic() - (time.time_ns() - self.clock.t0) / 1e9
        t_start_ns = self.clock.t0
        k = 0
        done_at = None
        while True:
            k += 1
            due = start + k * period_wall_s
            got: list = self._admit(first)
            first = []
            while True:  # each batch is bounded (limiter) as it arrives: a flood never piles up here
                wait = due - time.monotonic()
                got.extend(self._admit(self.receiver.recv(max(0.0, wait))))
                if wait <= 0:
                    break
            if time.monotonic() - due > period_wall_s:
                self.stats["late_ticks"] += 1
                start += (time.monotonic() - due)  # do not burst to catch up: re-anchor the schedule
            t_ns = self.clock()
            dgs = tuple(got)
            for k_, v in self.limiter.stats.items():
                self.stats[f"input_{k_}"] = v
            for k_, v in self.receiver.stats.items():
                self.stats[f"rx_{k_}"] = v
            truth = tuple(self.truth.drain(self.clock)) if self.truth is not None else ()
            for d in truth:
                if d.get("done"):
                    self.sim_sent = int(d.get("sent", 0))
                    done_at = time.monotonic() if done_at is None else done_at
            truth = tuple(d for d in truth if not d.get("done"))
            self.stats["datagrams"] += len(dgs)
            self.stats["ticks"] += 1
            ended = (done_at is not None and time.monotonic() - done_at >= self.drain_after_done_s) or \
                (self.duration_s is not None and t_ns - t_start_ns >= self.duration_s * 1e9) or self.receiver.eof or \
                (self.wall_timeout_s is not None and time.monotonic() - wall_start >= self.wall_timeout_s) or \
                (self.stop_when is not None and done_at is None and self.stop_when())
            yield SourceTick(t_ns, dgs, truth, done=ended)
            if ended:
                return

    def close(self) -> None:
        self.receiver.close()
        if self.truth is not None:
            self.truth.close()


class McapReplaySource:
    """A log's `/mavlink/in` (and `/truth`) replayed with the log's clock, as fast as possible.

    Tick times and the datagrams of each tick come from the live run's `/cu/stats` records
    (`t_ns`, `datagrams_tick`), so the replay steps the tracker exactly as the live run did. A log
    without `/cu/stats` (recorded by something else) is ticked every 1/rate_hz s from its first
    datagram instead. An MCAP file with neither `/mavlink/in` nor `/cu/stats` (another tool's log)
    is a `NotALogError`. duration_s: replay only that much log time from the first tick.
    """

    def __init__(self, path, rate_hz: float = 10.0, duration_s: float | None = None):
        self.path = path
        self.rate_hz = float(rate_hz)
        self.duration_s = _check_duration(duration_s)
        self.stats: Counter = Counter(datagrams=0, ticks=0)
        self.sim_sent: int | None = None
        self.home = None
        self._dgs: list = []
        self._truth: list[dict] = []
        self._ticks: list[tuple[int, int]] = []
        for m in read_log(path, topics=["/mavlink/in", "/truth", "/cu/stats", "/cu/summary"], order="file"):
            if m.topic == "/mavlink/in":
                self._dgs.append((m.sequence, Datagram(m.t_ns, m.data, m.sender)))
            elif m.topic == "/truth":
                self._truth.append(m.data)
            elif m.topic == "/cu/stats":
                self._ticks.append((int(m.data["t_ns"]), int(m.data.get("datagrams_tick", 0))))
            elif m.topic == "/cu/summary" and m.data.get("sim_sent") is not None:
                self.sim_sent = int(m.data["sim_sent"])
        if not self._dgs and not self._ticks:
            profile, library = log_header(path) or ("", "")
            who = "covert" if profile == "covert" else f"another tool ({library or 'unnamed'}, profile {profile!r})"
            raise NotALogError(f"{str(path)!r} is an MCAP file written by {who} with no /mavlink/in and no "
                               f"/cu/stats: nothing to replay; expected {EXPECTED_FILES}")
        self._dgs = [d for _, d in sorted(self._dgs, key=lambda x: x[0])]  # the order they were received
        self._truth.sort(key=lambda d: int(d["t_ns"]))
        self._ticks.sort(key=lambda x: x[0])

    def ticks(self) -> Iterator[SourceTick]:
        dgs, truth = self._dgs, self._truth
        i = j = 0
        schedule = _cut(self._ticks or fixed_schedule([d.t_ns for d in dgs], self.rate_hz), self.duration_s)
        for k, (t_ns, n) in enumerate(schedule):
            batch = tuple(dgs[i:i + n])
            i += n
            tr = []
            while j < len(truth) and int(truth[j]["t_ns"]) <= t_ns:
                tr.append(truth[j])
                j += 1
            self.stats["datagrams"] += len(batch)
            self.stats["ticks"] += 1
            yield SourceTick(t_ns, batch, tuple(tr), done=k == len(schedule) - 1)

    def close(self) -> None:
        pass


def _check_duration(duration_s):
    if duration_s is not None and not (duration_s > 0 and math.isfinite(duration_s)):
        raise ValueError(f"duration must be a finite number of seconds > 0, got {duration_s}")
    return None if duration_s is None else float(duration_s)


def _cut(schedule, duration_s):
    """The ticks of `schedule` within duration_s of its first (all when None)."""
    if duration_s is None or not schedule:
        return schedule
    end = schedule[0][0] + int(round(duration_s * 1e9))
    return [x for x in schedule if x[0] <= end]


def fixed_schedule(times_ns, rate_hz: float) -> list[tuple[int, int]]:
    """(tick t_ns, datagrams in that tick) every 1/rate_hz s from the first time, for datagram
    times in order; each tick takes the datagrams stamped at or before it."""
    period = int(round(1e9 / rate_hz))
    if not len(times_ns):
        return []
    schedule, t, i = [], int(times_ns[0]), 0
    while i < len(times_ns):
        n = 0
        while i < len(times_ns) and times_ns[i] <= t:
            i += 1
            n += 1
        schedule.append((t, n))
        t += period
    return schedule


def rebase_clock(times_ns, max_jump_s: float = 5.0) -> tuple[list[int], int]:
    """A recorded clock made monotonic and free of jumps: times in file order -> (times, jumps).

    A step forward by more than max_jump_s is cut to max_jump_s, a step back by more than
    max_jump_s is held at the previous time, and everything after either is shifted by the same
    amount (re-based), so one record stamped a day late costs two counted jumps, not 864 000 ticks.
    Smaller steps back (reordering within a few seconds) are held too, never reordered."""
    j = int(round(max_jump_s * 1e9))
    out: list[int] = []
    jumps = off = 0
    prev = None
    for t in times_ns:
        a = int(t) + off
        if prev is not None:
            step = a - prev
            if step > j or step < -j:
                jumps += 1
                target = prev + (j if step > 0 else 0)
                off += target - a
                a = target
            elif step < 0:
                a = prev  # held: ticks stay in order
        out.append(a)
        prev = a
    return out, jumps


def _prescan_home(datagrams) -> tuple | None:
    """(lat, lon, alt, kind) of the first HOME_POSITION in these datagrams, else of the first
    GPS_GLOBAL_ORIGIN, else None."""
    scan = Decoder(warn=lambda _text: None)  # configured origin: it only records what it sees
    for d in datagrams:
        scan.feed(d.data, d.t_ns, d.sender)
    for kind in ("home_position", "gps_global_origin"):
        if kind in scan.discovered:
            return (*scan.discovered[kind], kind)
    return None


class _FileSource:
    """What the tlog and ULog sources share: datagrams in time order, ticked every 1/rate_hz s of
    log time from the first, as fast as possible; duration_s bounds the log time replayed."""

    rate_hz: float
    duration_s: float | None
    stats: Counter
    _dgs: list

    def ticks(self) -> Iterator[SourceTick]:
        i = 0
        schedule = _cut(fixed_schedule([d.t_ns for d in self._dgs], self.rate_hz), self.duration_s)
        for k, (t_ns, n) in enumerate(schedule):
            batch = tuple(self._dgs[i:i + n])
            i += n
            self.stats["datagrams"] += n
            self.stats["ticks"] += 1
            yield SourceTick(t_ns, batch, (), done=k == len(schedule) - 1)

    def close(self) -> None:
        pass


class TlogSource(_FileSource):
    """A telemetry log (`PATH.tlog`): its frames with their recorded times, ticked every 1/rate_hz
    s of log time from the first frame, as fast as possible (the clock comes from the file).

    The recorded clock is re-based where it jumps (`rebase_clock`, max_jump_s; counted in
    stats["clock_jumps"]). A file with no valid MAVLink frame in it is a `NotALogError`.
    duration_s: only that much log time from the first frame. `home`: see the module docstring."""

    def __init__(self, path: str, rate_hz: float = 10.0, duration_s: float | None = None, max_jump_s: float = 5.0):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self.duration_s = _check_duration(duration_s)
        self.stats: Counter = Counter(datagrams=0, ticks=0, clock_jumps=0)
        self.sim_sent = None
        if not os.path.isfile(path):
            raise FileNotFoundError(f"no telemetry log at {path!r}")
        rx = MavlinkReceiver(path)
        dgs: list = []
        try:
            while not rx.eof:
                dgs.extend(rx.recv(0.0))
        finally:
            rx.close()
        frames = sum(count_frames(d.data) for d in dgs)
        if frames == 0:
            raise NotALogError(f"{path!r} holds no valid MAVLink frame: expected {EXPECTED_FILES}")
        # frames without a usable time stamp (junk before the first frame) take the next good time
        good = [d.t_ns for d in dgs if d.t_ns > 0]
        t_fill = good[0] if good else 0
        fixed = []
        for d in reversed(dgs):
            t_fill = d.t_ns if d.t_ns > 0 else t_fill
            fixed.append(t_fill)
        times, jumps = rebase_clock(reversed(fixed), max_jump_s)
        self.stats["clock_jumps"] = jumps
        self._dgs = [Datagram(t, d.data, d.sender) for t, d in zip(times, dgs)]
        self.home = _prescan_home(self._dgs)


class UlogSource(_FileSource):
    """A PX4 ULog (`PATH.ulg`, `link.ulog.read_ulog`): its positions as the MAVLink frames the
    vehicle would have sent, on the log's own clock (UTC where the log has GPS time), ticked every
    1/rate_hz s of log time, as fast as possible. `home`: the log's valid home_position, if any.
    stats: datagrams, ticks, dropped_<reason> (samples the reader could not use)."""

    def __init__(self, path: str, rate_hz: float = 10.0, duration_s: float | None = None):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self.duration_s = _check_duration(duration_s)
        self.sim_sent = None
        u = read_ulog(path)
        self.topic, self.clock, self.sysid = u.topic, u.clock, u.sysid
        self.stats: Counter = Counter(datagrams=0, ticks=0, **{f"dropped_{k}": v for k, v in u.dropped.items()})
        self._dgs = [Datagram(t, b, str(path)) for t, b in u.frames]
        self.home = (*u.home, "home_position") if u.home is not None else None


def file_kind(path) -> str | None:
    """"ulog", "mcap" or "tlog" by the file's content (tlog: by its name), None otherwise."""
    try:
        with open(os.fspath(path), "rb") as f:
            head = f.read(8)
    except OSError:
        return None
    if is_ulog(path):
        return "ulog"
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if str(path).lower().endswith(".tlog"):
        return "tlog"
    return None


def is_file_source(conn: str) -> bool:
    """Whether a --source names a file (an existing path, or one ending .tlog/.ulg/.mcap)."""
    return os.path.isfile(conn) or str(conn).lower().endswith((".tlog", ".ulg", ".mcap"))


def file_source(path: str, rate_hz: float = 10.0, duration_s: float | None = None):
    """The source for a recorded file by its content: ULog, MCAP (our log's /mavlink/in) or tlog.
    Raises FileNotFoundError, or NotALogError (one line) for anything else."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"no file at {path!r}: expected {EXPECTED_FILES}")
    if os.path.isdir(path):
        raise NotALogError(f"{path!r} is a folder: expected {EXPECTED_FILES}")
    kind = file_kind(path)
    if kind == "ulog":
        return UlogSource(path, rate_hz, duration_s)
    if kind == "mcap":
        return McapReplaySource(path, rate_hz, duration_s)
    if kind == "tlog":
        return TlogSource(path, rate_hz, duration_s)
    raise NotALogError(f"{path!r} is not a log this CU reads: expected {EXPECTED_FILES}")
