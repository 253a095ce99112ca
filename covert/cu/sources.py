"""Where a CU's ticks come from. A source owns the clock and yields one `SourceTick` per tick.

- `UdpMavlinkSource`: live, any MAVLink connection string (`link.connection.MavlinkReceiver`);
  wall clock (scaled by `time_scale` for an accelerated simulation), ticks paced in real time.
- `McapReplaySource`: a recorded log's `/mavlink/in`, with the log's clock and the live run's
  tick boundaries (from `/cu/stats`), as fast as the machine goes.

Both hand the CU the same `link.connection.Datagram`s, so one loop serves live and replay.
A truth side channel (the simulated swarm's `--truth-out`, JSON over UDP; APIS.md) is optional.
"""
from __future__ import annotations

import json
import socket
import struct
import sys
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol

from link.connection import Datagram, MavlinkReceiver
from link.mcap_io import read_log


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


class UdpMavlinkSource:
    """Live MAVLink from `conn`, ticked at `rate_hz` of source time.

    time_scale: source seconds per wall second (the simulation's --speedup; 1 for real vehicles).
    duration_s: stop after this much source time (None: run until `done` or interrupted).
    truth: an optional `TruthListener`. After the sender's `done`, the source drains for
    `drain_after_done_s` of wall time more, then ends.
    wait_first_s: if set, the clock starts at the first datagram (waiting up to this many wall
    seconds for it; no ticks at all if none comes). stop_when: an optional callable checked every
    tick; True ends the source (e.g. the simulation process exited). wall_timeout_s: a wall-clock
    bound on the whole run.
    """

    def __init__(self, conn: str, rate_hz: float = 10.0, time_scale: float = 1.0, duration_s: float | None = None,
                 truth: TruthListener | None = None, drain_after_done_s: float = 0.3,
                 wait_first_s: float | None = None, stop_when=None, wall_timeout_s: float | None = None):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        if duration_s is not None and not duration_s > 0:
            raise ValueError(f"duration must be > 0 s, got {duration_s}")
        self.receiver = MavlinkReceiver(conn)
        self.rate_hz = float(rate_hz)
        self.time_scale = float(time_scale)
        self.duration_s = duration_s
        self.truth = truth
        self.drain_after_done_s = drain_after_done_s
        self.wait_first_s = wait_first_s
        self.stop_when = stop_when
        self.wall_timeout_s = wall_timeout_s
        self.clock = _ScaledClock(time_scale)
        self.stats: Counter = Counter(datagrams=0, ticks=0, late_ticks=0)
        self.sim_sent: int | None = None

    @property
    def address(self):
        return self.receiver.address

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
            got: list = first
            first = []
            while True:
                wait = due - time.monotonic()
                got.extend(self.receiver.recv(max(0.0, wait)))
                if wait <= 0:
                    break
            if time.monotonic() - due > period_wall_s:
                self.stats["late_ticks"] += 1
                start += (time.monotonic() - due)  # do not burst to catch up: re-anchor the schedule
            t_ns = self.clock()
            dgs = tuple(Datagram(self.clock(d.t_ns), d.data, d.sender) for d in got) if self.time_scale != 1.0 \
                else tuple(got)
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
    datagram instead.
    """

    def __init__(self, path, rate_hz: float = 10.0):
        self.path = path
        self.rate_hz = float(rate_hz)
        self.stats: Counter = Counter(datagrams=0, ticks=0)
        self.sim_sent: int | None = None
        self._dgs: list[Datagram] = []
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
        self._dgs = [d for _, d in sorted(self._dgs, key=lambda x: x[0])]  # the order they were received
        self._truth.sort(key=lambda d: int(d["t_ns"]))
        self._ticks.sort(key=lambda x: x[0])

    def ticks(self) -> Iterator[SourceTick]:
        dgs, truth = self._dgs, self._truth
        i = j = 0
        schedule = self._ticks or fixed_schedule([d.t_ns for d in dgs], self.rate_hz)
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


class TlogSource:
    """A telemetry log (`PATH.tlog`): its frames with their recorded times, ticked every 1/rate_hz
    s of log time from the first frame, as fast as possible (the clock comes from the file)."""

    def __init__(self, path: str, rate_hz: float = 10.0):
        self.rate_hz = float(rate_hz)
        self.stats: Counter = Counter(datagrams=0, ticks=0)
        self.sim_sent = None
        rx = MavlinkReceiver(path)
        self._dgs: list = []
        try:
            while not rx.eof:
                self._dgs.extend(rx.recv(0.0))
        finally:
            rx.close()
        # frames without a usable time stamp (junk before the first frame) take the next good time
        good = [d.t_ns for d in self._dgs if d.t_ns > 0]
        t_fill = good[0] if good else 0
        fixed = []
        for d in reversed(self._dgs):
            t_fill = d.t_ns if d.t_ns > 0 else t_fill
            fixed.append(Datagram(t_fill, d.data, d.sender))
        self._dgs = sorted(reversed(fixed), key=lambda d: d.t_ns)

    def ticks(self) -> Iterator[SourceTick]:
        i = 0
        schedule = fixed_schedule([d.t_ns for d in self._dgs], self.rate_hz)
        for k, (t_ns, n) in enumerate(schedule):
            batch = tuple(self._dgs[i:i + n])
            i += n
            self.stats["datagrams"] += n
            self.stats["ticks"] += 1
            yield SourceTick(t_ns, batch, (), done=k == len(schedule) - 1)

    def close(self) -> None:
        pass
