"""Sockets and connection strings: MAVLink bytes in and out, exactly as they cross the wire.

Connection strings follow pymavlink's forms:

    udpin:HOST:PORT   listen for UDP datagrams on HOST:PORT (what a ground station does)
    udp:HOST:PORT     the same as udpin for a receiver (pymavlink's meaning); for a sender it
                      means "send to HOST:PORT" (MAVProxy's --out=udp: meaning)
    udpout:HOST:PORT  send to HOST:PORT; a receiver sends a GCS HEARTBEAT there once a second so
                      the peer learns where to reply, and reads what comes back
    tcp:HOST:PORT     connect to a TCP server
    tcpin:HOST:PORT   listen for TCP clients
    PATH.tlog         a telemetry log (8-byte big-endian µs timestamp before each frame)

The UDP and TCP code uses its own sockets (not pymavlink's), so every datagram comes back as it
was received, with its sender's address and the CU's receive time: that is what the CU records on
/mavlink/in and what `link.codec.Decoder` parses. TCP and tlog streams are cut at frame
boundaries (`link.codec.complete_prefix`) so a frame split across reads is never lost.

A flood cannot crowd out a vehicle (udpin/udp on Linux): the first sender whose datagram begins
with a CRC-valid MAVLink frame gets a socket of its own, bound to the same port with SO_REUSEPORT
and connected to that sender, so the kernel queues its datagrams apart from everyone else's
(`MavlinkReceiver`, `peer_sockets`). No Python reader keeps up with a sender flooding loopback
(~350 k datagrams/s against ~270 k/s read at best); separate kernel queues make that not matter.

~750 lines, over the ~400 guide: the receivers (UDP with per-sender kernel queues, budgets and
drop counts; TCP; tlog) and the sender (with its bounded per-subscriber queues) share the
connection-string parsing and socket set-up; split, each half would import the other's internals.
A candidate split, not done: the UDP receive path (`_drain`, `_promote`, the budgets) into a
module of its own behind MavlinkReceiver.
"""
from __future__ import annotations

import math
import select
import socket
import struct
import sys
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from link.codec import MAGIC_V1, MAGIC_V2, complete_prefix, encode_heartbeat, starts_with_frame
from link.mav import GCS_COMPID, GCS_SYSID, mavlink

ACCEPTED_FORMS = "udpin:HOST:PORT, udpout:HOST:PORT, udp:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or PATH.tlog"
RCVBUF_BYTES = 8 * 1024 * 1024  # asked for; Linux caps it at net.core.rmem_max (x2)
PEER_RCVBUF_BYTES = 1024 * 1024  # each vehicle's own queue: seconds of its frames
_TLOG_TS = struct.Struct(">Q")


@dataclass(frozen=True)
class Datagram:
    """Bytes as received. t_ns: CU receive time (int ns; the recorded time for a tlog).
    sender: (host, port) for UDP/TCP, the file path for a tlog, None when unknown."""

    t_ns: int
    data: bytes
    sender: tuple | str | None


@dataclass(frozen=True)
class Endpoint:
    kind: str  # udpin | udpout | udp | tcp | tcpin | tlog
    host: str = ""
    port: int = 0
    path: str = ""


def parse_connection_string(conn: str) -> Endpoint:
    """Parse a connection string; ValueError (one line, naming the accepted forms) if it is bad."""
    if not isinstance(conn, str) or not conn.strip():
        raise ValueError(f"bad connection string {conn!r}: expected {ACCEPTED_FORMS}")
    text = conn.strip()
    if text.lower().endswith(".tlog"):
        return Endpoint("tlog", path=text)
    kind, sep, rest = text.partition(":")
    kind = kind.lower()
    if not sep or kind not in ("udpin", "udpout", "udp", "tcp", "tcpin"):
        raise ValueError(f"bad connection string {conn!r}: expected {ACCEPTED_FORMS}")
    host, sep, port_s = rest.rpartition(":")
    try:
        port = int(port_s)
        if not sep or not host or not 0 <= port <= 65535:
            raise ValueError
    except ValueError:
        raise ValueError(f"bad connection string {conn!r}: expected {ACCEPTED_FORMS} (PORT in 0..65535)") from None
    return Endpoint(kind, host.strip("[]"), port)


def check_connection_string(conn: str) -> str:
    """Return `conn` normalised if it is a connection string this module opens, else ValueError."""
    ep = parse_connection_string(conn)
    return ep.path if ep.kind == "tlog" else f"{ep.kind}:{ep.host}:{ep.port}"


# The kernel's arrival stamp of each datagram (Linux SO_TIMESTAMPNS = SCM_TIMESTAMPNS = 35: a
# struct timespec on CLOCK_REALTIME, the clock of time.time_ns() that the CU runs on). Python's
# socket module does not name it; other platforms fall back to the time the datagram is read.
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)
_TIMESPEC = struct.Struct("@qq")
# The socket's count of datagrams the kernel dropped (queue full, or refused by a filter), in the
# ancillary data of each datagram read (Linux SO_RXQ_OVFL = 40; unprivileged).
_SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40 if sys.platform.startswith("linux") else None)
_U32 = struct.Struct("@I")
# recvmsg flag: return a datagram's real length even when the buffer was shorter (Linux, UDP)
_MSG_TRUNC = getattr(socket, "MSG_TRUNC", 0) if sys.platform.startswith("linux") else 0
_ANC_BYTES = (socket.CMSG_SPACE(_TIMESPEC.size) + socket.CMSG_SPACE(_U32.size)) if hasattr(socket, "CMSG_SPACE") else 0
# A socket per vehicle needs SO_REUSEPORT (same user only, so no other user can bind the port) and
# a kernel that prefers a connected socket of a reuseport group for its peer (Linux >= 5.x).
PEER_SOCKETS_SUPPORTED = sys.platform.startswith("linux") and hasattr(socket, "SO_REUSEPORT")


def _udp_socket(rcvbuf: int = RCVBUF_BYTES, reuse_port: bool = False) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    if reuse_port:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    if _SO_RXQ_OVFL is not None:
        try:
            s.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 1)
        except OSError:
            pass
    return s


_STAMP_KEEPER: list[socket.socket] = []


def enable_kernel_timestamps(s: socket.socket) -> bool:
    """Ask the kernel to stamp each datagram on arrival (SO_TIMESTAMPNS); False where unsupported.

    Linux switches arrival stamping on for the whole system when the first socket asks, from a
    deferred work item, and off again when the last one closes: datagrams in between are stamped
    when read instead. One idle socket kept open for the life of the process keeps it on, so a
    receiver opened after another closed has no such gap."""
    if _SO_TIMESTAMPNS is None or not hasattr(s, "recvmsg") or not _ANC_BYTES:
        return False
    try:
        s.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        if not _STAMP_KEEPER:
            keeper = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            keeper.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
            _STAMP_KEEPER.append(keeper)
    except OSError:
        return False
    return True


def kernel_time_ns(ancdata) -> int | None:
    """The SO_TIMESTAMPNS arrival time (int ns, CLOCK_REALTIME) in recvmsg ancillary data, or None."""
    for level, kind, blob in ancdata:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(blob) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(blob)
            if sec > 0:
                return sec * 1_000_000_000 + nsec
    return None


def _kernel_drops(ancdata) -> int | None:
    """The socket's drop count (SO_RXQ_OVFL) in recvmsg ancillary data, or None if not there."""
    for level, kind, blob in ancdata:
        if level == socket.SOL_SOCKET and kind == _SO_RXQ_OVFL and len(blob) >= _U32.size:
            return _U32.unpack_from(blob)[0]
    return None


class _Stream:
    """Reassembles one byte stream into chunks of whole frames."""

    def __init__(self):
        self.buf = b""

    def push(self, data: bytes) -> bytes:
        self.buf += data
        k = complete_prefix(self.buf)
        if k == 0 and len(self.buf) > 4096:  # cannot happen with real frames; never grow unbounded
            k = len(self.buf)
        out, self.buf = self.buf[:k], self.buf[k:]
        return out


class _Handles:
    """What a receiver and a sender share: one socket or one file, closed once; a context manager."""

    _sock: Any = None  # a socket.socket once opened (typed loosely: each kind opens one)
    _file: Any = None

    def _close_handles(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        if self._file is not None:
            self._file.close()
            self._file = None

    def close(self) -> None:
        self._close_handles()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class MavlinkReceiver(_Handles):
    """Receive MAVLink bytes from any connection string; `recv(timeout_s)` returns what arrived.

    `address` is the bound (host, port) for udpin/tcpin (useful with port 0).
    UDP datagrams are stamped with the kernel's arrival time (SO_TIMESTAMPNS, on the CLOCK_REALTIME
    of time.time_ns()), so a CU that reads its socket late under load still times each frame when
    it arrived; `kernel_timestamps` says whether the platform gave that (else: the time read).

    Per-sender kernel queues (udpin/udp, `peer_sockets`, on where `PEER_SOCKETS_SUPPORTED`): a
    sender whose datagram begins with a CRC-valid frame of a known message gets its own socket,
    bound to the same address (SO_REUSEPORT) and connected to it, so its datagrams queue apart
    from the shared socket that a flood fills; at most `max_peers` (the longest idle, silent for
    `peer_idle_s`, gives way; else `peers_full` is counted). For SETTLE_S after a sender gets its
    queue, what it holds is held back, so that datagrams of that sender still on their way to the
    shared queue when it was connected come out first: each sender's datagrams stay in order. A sender with its own queue whose
    datagrams the `admit` gate refuses (16 or more in one read: a flood) loses it for
    `peer_idle_s` (`peers_demoted`): its flood goes back to the shared queue. Every ready socket
    is read each call, max_batch datagrams in all (shared fairly, at least 16 each); one call's
    datagrams are in arrival-time order. With per-sender queues the shared socket is read for at
    most `shared_per_s` datagrams a second (a burst of a tenth of that); a flood beyond it is left
    to the kernel, which drops it (`kernel_dropped`; `shared_paused` counts the calls that left the
    shared socket out), so a flood costs the CU a bounded share of a core instead of all of its
    idle time, and a vehicle with its own queue is read as before. A new sender's datagrams
    reach the CU through the shared socket, so under a flood its first ones may be among those
    dropped: it gets its queue with the first that is read. Of what the shared socket gives, a
    datagram that does not begin with a valid frame (no MAVLink sender sends one) from a sender
    without a queue passes only within `junk_per_s` a second over all such senders (a burst of a
    second's worth; `junk_dropped` beyond it), after the `admit` gate counted it as passed: a junk
    flood reaches the decoder and the log at that rate at most, whatever its sender budget.
    `rcvbuf_bytes`: the shared socket's receive buffer as the kernel granted it (Linux reports
    twice the usable size, capped by net.core.rmem_max; no privilege needed or used).
    `stats`: peer_sockets (opened), peers_closed, peers_full, kernel_dropped (datagrams the
    kernel dropped because a queue was full, summed over the sockets, from SO_RXQ_OVFL: the
    count the kernel had when the latest datagram read was queued).
    `admit(t_ns, size, sender) -> bool`: an optional gate (a per-sender rate limit) each UDP
    datagram passes right after it is read, before it is copied out of the receive buffer or
    looked at; what it refuses is not returned (the gate counts it). `read_cap`: with a gate, at
    most this many bytes (+1) of a datagram are copied from the kernel (Linux MSG_TRUNC still
    gives the gate its real size): a gate that refuses datagrams over the cap makes a flood of
    64 KB datagrams cost a 2 KB copy each; one it admits anyway is dropped (`truncated`).
    """

    SETTLE_S = 0.02  # a datagram in flight during connect() lands within microseconds, milliseconds under load

    def __init__(self, conn: str, max_batch: int = 4096, peer_sockets: bool = True, max_peers: int = 64,
                 peer_idle_s: float = 30.0, shared_per_s: float | None = 20_000.0,
                 junk_per_s: float | None = 500.0):
        self.endpoint = parse_connection_string(conn)
        self.max_batch = max_batch
        self.eof = False
        self._sock = None
        self._clients: dict[socket.socket, tuple[tuple, _Stream]] = {}
        self._file = None
        self._hb_at = 0.0
        self._hb_seq = 0
        self.kernel_timestamps = False
        self.peer_sockets = bool(peer_sockets) and PEER_SOCKETS_SUPPORTED and self.endpoint.kind in ("udpin", "udp")
        self.max_peers = int(max_peers)
        self.peer_idle_s = float(peer_idle_s)
        self._peers: dict[tuple, socket.socket] = {}  # sender -> its own connected socket
        self._peer_seen: dict[tuple, float] = {}  # sender -> monotonic time of its last datagram
        self._banned: dict[tuple, float] = {}  # sender demoted for flooding -> monotonic time it may return
        self._settle: dict[tuple, float] = {}  # newly promoted sender -> until when its own queue is held back
        self._held: dict[tuple, list] = {}
        self._drops: dict[int, int] = {}  # fileno -> the kernel's drop count last read
        self._buf = bytearray(65536)
        self._view = memoryview(self._buf)
        self.stats: Counter = Counter(peer_sockets=0, peers_closed=0, peers_full=0, peers_demoted=0,
                                      kernel_dropped=0, shared_paused=0, junk_dropped=0, truncated=0)
        self.read_cap: int | None = None
        for name, v in (("shared_per_s", shared_per_s), ("junk_per_s", junk_per_s)):
            if v is not None and not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a finite number > 0 (or None: no budget), got {v}")
        self.shared_per_s = shared_per_s if self.peer_sockets else None
        self.junk_per_s = junk_per_s if self.peer_sockets else None
        self._junk = junk_per_s or 0.0
        self._junk_at = time.monotonic()
        self._tokens = (shared_per_s or 0.0) * 0.1
        self._tokens_at = time.monotonic()
        self._paused = False
        self.rcvbuf_bytes: int | None = None
        self.admit: Callable[[int, int, Any], bool] | None = None
        try:
            self._open(self.endpoint)
        except OSError as e:
            self.close()
            raise ValueError(f"cannot open {conn!r} for receiving: {e.strerror or e}") from e
        self.address = self._sock.getsockname() if self._sock is not None else None

    def _open(self, ep: Endpoint) -> None:
        if ep.kind in ("udpin", "udp"):
            self._sock = _udp_socket()
            self.kernel_timestamps = enable_kernel_timestamps(self._sock)
            self._sock.bind((ep.host, ep.port))
            if self.peer_sockets:  # after bind: a port-0 bind never lands on a port another socket shares
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            self.rcvbuf_bytes = self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        elif ep.kind == "udpout":
            self._sock = _udp_socket()
            self.kernel_timestamps = enable_kernel_timestamps(self._sock)
            self._sock.bind(("0.0.0.0", 0))
            self._heartbeat()
        elif ep.kind == "tcp":
            self._sock = socket.create_connection((ep.host, ep.port), timeout=5.0)
            self._clients[self._sock] = ((ep.host, ep.port), _Stream())
        elif ep.kind == "tcpin":
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._sock.bind((ep.host, ep.port))
            self._sock.listen(8)
        else:
            self._file = open(ep.path, "rb")
            self._tlog = b""

    def _heartbeat(self) -> None:
        now = time.monotonic()
        if now - self._hb_at >= 1.0:
            self._hb_at = now
            hb = encode_heartbeat(GCS_SYSID, GCS_COMPID, mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                  self._hb_seq, base_mode=0, system_status=mavlink.MAV_STATE_ACTIVE)
            self._hb_seq = (self._hb_seq + 1) & 0xFF
            self._sock.sendto(hb, (self.endpoint.host, self.endpoint.port))

    def recv(self, timeout_s: float = 0.1) -> list[Datagram]:
        """Drain what is waiting (up to max_batch datagrams); wait up to timeout_s for the first."""
        if self._file is not None:
            return self._read_tlog()
        if self.endpoint.kind == "udpout":
            self._heartbeat()
        if self.endpoint.kind in ("udpin", "udp", "udpout"):
            return self._recv_udp(timeout_s)
        return self._recv_tcp(timeout_s)

    def _junk_ok(self) -> bool:
        """Whether one more datagram that begins with no frame, from a sender without a queue of
        its own, fits the junk budget (junk_per_s over all such senders, a burst of a second's)."""
        if self.junk_per_s is None:
            return True
        now = time.monotonic()
        self._junk = min(self.junk_per_s, self._junk + (now - self._junk_at) * self.junk_per_s)
        self._junk_at = now
        if self._junk < 1.0:
            return False
        self._junk -= 1.0
        return True

    def _shared_tokens(self) -> float:
        """Datagrams the shared socket may still be read for now (its budget refills at shared_per_s)."""
        if self.shared_per_s is None:
            return float("inf")
        now = time.monotonic()
        self._tokens = min(self.shared_per_s * 0.1, self._tokens + (now - self._tokens_at) * self.shared_per_s)
        self._tokens_at = now
        return self._tokens

    def _recv_udp(self, timeout_s: float) -> list[Datagram]:
        out: list[Datagram] = []
        wait = max(0.0, timeout_s)
        tokens = self._shared_tokens()
        if tokens >= (64.0 if self._paused else 1.0):
            self._paused = False
            socks = [self._sock, *self._peers.values()]
        else:  # spent: leave the shared socket to the kernel (it drops, counted) until 64 reads refilled
            socks = list(self._peers.values())
            wait = min(wait, (64.0 - tokens) / self.shared_per_s) if self.shared_per_s else wait
            self.stats["shared_paused"] += 1
            self._paused = True
        if self._settle:
            wait = min(wait, max(0.0, min(self._settle.values()) - time.monotonic()))
        if socks:
            r, _, _ = select.select(socks, [], [], wait)
        else:
            time.sleep(wait)
            r = []
        share = max(16, self.max_batch // max(1, len(r)))  # one call stays bounded however many are ready
        for s in r:  # the shared socket first: what it holds of a newly promoted sender is older
            if s is self._sock:
                self._tokens -= self._drain(s, out, True, int(min(share, max(1.0, tokens))))
            else:
                self._drain(s, out, False, share)
        if self._settle:
            now = time.monotonic()
            for addr in [a for a, t in self._settle.items() if now >= t]:
                del self._settle[addr]
                out.extend(self._held.pop(addr, ()))
        if len(r) > 1 or len(out) > 1:
            out.sort(key=lambda d: d.t_ns)
        return out

    def _drain(self, s: socket.socket, out: list, shared: bool, max_reads: int) -> int:
        """Read up to max_reads datagrams of `s` into `out`; returns how many were read."""
        s.setblocking(False)
        stamped = self.kernel_timestamps
        view, anc_bytes, admit = self._view, _ANC_BYTES, self.admit
        cap = self.read_cap
        trunc = 0
        if cap is not None and _MSG_TRUNC and admit is not None:  # copy at most cap + 1 bytes, learn the real size
            view, trunc = self._view[:cap + 1], _MSG_TRUNC
        n0 = len(out)
        drops = None
        reads = refused = 0
        try:
            while reads < max_reads:
                try:
                    if anc_bytes:
                        n, anc, _flags, addr = s.recvmsg_into((view,), anc_bytes, trunc)
                        drops = _kernel_drops(anc) if anc else drops
                    else:
                        n, addr = s.recvfrom_into(view, 0, trunc)
                        anc = []
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # an ICMP error surfacing on a connected socket: not data
                    reads += 1
                    continue
                reads += 1
                t_ns = (kernel_time_ns(anc) if stamped else None) or time.time_ns()
                if admit is not None and not admit(t_ns, n, addr):
                    refused += 1
                    continue
                if n > len(view):  # admitted past read_cap: only part of it was copied, so none of it is used
                    self.stats["truncated"] += 1
                    continue
                data = bytes(view[:n])
                if not shared and addr in self._settle:
                    self._held.setdefault(addr, []).append(Datagram(t_ns, data, addr))
                    continue
                if shared and self.peer_sockets and addr not in self._peers:
                    if starts_with_frame(data):
                        self._promote(addr)
                    elif not self._junk_ok():
                        self.stats["junk_dropped"] += 1
                        continue
                out.append(Datagram(t_ns, data, addr))
        finally:
            s.setblocking(True)
        if not shared and refused >= 16:  # a flood from a sender with its own queue: back to the shared one
            addr = next((a for a, p in self._peers.items() if p is s), None)
            if addr is not None:
                self._close_peer(addr)
                now = time.monotonic()
                if len(self._banned) >= 4096:
                    self._banned = {a: t for a, t in self._banned.items() if t > now}
                self._banned[addr] = now + self.peer_idle_s
                self.stats["peers_demoted"] += 1
                return reads
        if len(out) > n0 and not shared:
            self._peer_seen[out[-1].sender] = time.monotonic()
        if drops is not None:
            fd = s.fileno()
            self.stats["kernel_dropped"] += max(0, drops - self._drops.get(fd, 0))
            self._drops[fd] = drops
        return reads

    def _promote(self, addr: tuple) -> None:
        """Give `addr` its own kernel queue: a socket on our address connected to it."""
        if addr in self._banned:
            if time.monotonic() < self._banned[addr]:
                return
            del self._banned[addr]
        if len(self._peers) >= self.max_peers:
            now = time.monotonic()
            idle = [a for a, t in self._peer_seen.items() if now - t >= self.peer_idle_s]
            if not idle:
                self.stats["peers_full"] += 1
                return
            self._close_peer(min(idle, key=self._peer_seen.__getitem__))
        assert self._sock is not None
        p = _udp_socket(PEER_RCVBUF_BYTES, reuse_port=True)
        try:
            if self.kernel_timestamps:
                enable_kernel_timestamps(p)
            p.bind(self._sock.getsockname())
            p.connect(addr)
        except OSError:
            p.close()
            self.peer_sockets = False  # this kernel will not: one shared queue, as before
            return
        self._peers[addr] = p
        self._peer_seen[addr] = time.monotonic()
        self._settle[addr] = time.monotonic() + self.SETTLE_S
        self.stats["peer_sockets"] += 1

    def _close_peer(self, addr: tuple) -> None:
        p = self._peers.pop(addr)
        self._peer_seen.pop(addr, None)
        self._settle.pop(addr, None)
        self._held.pop(addr, None)
        self._drops.pop(p.fileno(), None)
        p.close()
        self.stats["peers_closed"] += 1

    @property
    def peers(self) -> list[tuple]:
        """The senders that have a kernel queue of their own now."""
        return list(self._peers)

    def _recv_tcp(self, timeout_s: float) -> list[Datagram]:
        socks = list(self._clients) + ([self._sock] if self.endpoint.kind == "tcpin" else [])
        if not socks:
            self.eof = True
            return []
        r, _, _ = select.select(socks, [], [], max(0.0, timeout_s))
        out: list[Datagram] = []
        for s in r:
            if s is self._sock and self.endpoint.kind == "tcpin":
                c, addr = s.accept()
                self._clients[c] = (addr, _Stream())
                continue
            addr, stream = self._clients[s]
            try:
                data = s.recv(65536)
            except ConnectionError:
                data = b""
            if not data:
                if stream.buf:
                    out.append(Datagram(time.time_ns(), stream.buf, addr))
                del self._clients[s]
                s.close()
                continue
            chunk = stream.push(data)
            if chunk:
                out.append(Datagram(time.time_ns(), chunk, addr))
        if self.endpoint.kind == "tcp" and not self._clients:
            self.eof = True
        return out

    def _read_tlog(self) -> list[Datagram]:
        out: list[Datagram] = []
        path = self.endpoint.path
        while len(out) < self.max_batch:
            if len(self._tlog) < 8 + 280:
                more = self._file.read(1 << 16)
                self._tlog += more
            buf = self._tlog
            if len(buf) < 9:
                if buf and not self.eof:
                    out.append(Datagram(0, buf, path))
                self._tlog = b""
                self.eof = True
                break
            (ts_us,) = _TLOG_TS.unpack_from(buf, 0)
            b = buf[8]
            if b == MAGIC_V2 and len(buf) >= 11:
                flen = 12 + buf[9] + (13 if buf[10] & 1 else 0)
            elif b == MAGIC_V1:
                flen = 8 + buf[9]
            else:  # not a frame where one should be: hand the bytes to the decoder as junk, resync
                j = min([k for k in (buf.find(b"\xfd", 9), buf.find(b"\xfe", 9)) if k >= 0] or [len(buf)])
                cut = max(9, j - 8)
                out.append(Datagram(0, buf[8:cut], path))
                self._tlog = buf[cut:]
                continue
            out.append(Datagram(ts_us * 1000, buf[8:8 + flen], path))
            self._tlog = buf[8 + flen:]
        return out

    def close(self) -> None:
        for c in list(self._clients):
            c.close()
        self._clients.clear()
        for p in self._peers.values():
            p.close()
        self._peers.clear()
        self._close_handles()


class _Subscriber:
    """One TCP peer of a non-blocking sender: whole frames queued, at most `max_bytes` of them;
    past that the oldest are dropped (never the frame being written, so the stream stays framed)."""

    def __init__(self, sock: socket.socket, addr, max_bytes: int, sndbuf: int | None):
        sock.setblocking(False)
        if sndbuf:  # a small kernel buffer too: a slow reader gets recent frames, not a backlog
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, sndbuf)
        self.sock, self.addr, self.max_bytes = sock, addr, max_bytes
        self.queue: deque[bytes] = deque()
        self.queued_bytes = 0
        self.head = memoryview(b"")  # what is left of the frame being written
        self.sent_bytes = 0
        self.dropped = 0

    def push(self, data: bytes) -> int:
        """Queue one frame; returns how many old frames were dropped to make room."""
        self.queue.append(data)
        self.queued_bytes += len(data)
        dropped = 0
        while self.queued_bytes > self.max_bytes and len(self.queue) > 1:
            self.queued_bytes -= len(self.queue.popleft())
            dropped += 1
        self.dropped += dropped
        return dropped

    def flush(self) -> bool:
        """Write what the socket takes now without blocking; False if the peer is gone."""
        while True:
            if not self.head:
                if not self.queue:
                    return True
                frame = self.queue.popleft()
                self.queued_bytes -= len(frame)
                self.head = memoryview(frame)
            try:
                n = self.sock.send(self.head)
            except (BlockingIOError, InterruptedError):
                return True
            except OSError:
                return False
            self.sent_bytes += n
            self.head = self.head[n:]

    def info(self) -> dict:
        return {"peer": self.addr, "queued_frames": len(self.queue) + bool(self.head),
                "queued_bytes": self.queued_bytes + len(self.head), "sent_bytes": self.sent_bytes,
                "dropped": self.dropped}


class MavlinkSender(_Handles):
    """Send MAVLink bytes to any connection string. `stats`: sent, bytes, dropped (frames that had
    no one to go to: udpin before any peer was heard, tcpin before a client connected).

    `queue_bytes=None` (the default) blocks until each peer took the frame: back-pressure, right
    for a simulator feeding a CU. `queue_bytes=N` never blocks, for a CU publishing to
    subscribers it does not control: each TCP peer gets its own queue of at most N bytes of whole
    frames, oldest dropped first (`queue_dropped`), and a UDP send the socket cannot take now is
    dropped (`would_block`); a peer that hung up is closed (`disconnected`). `subscribers()` gives
    each TCP peer's queue and drops. A stuck subscriber costs that subscriber, not the sender.
    """

    def __init__(self, conn: str, connect_timeout_s: float = 5.0, queue_bytes: int | None = None):
        self.endpoint = ep = parse_connection_string(conn)
        if queue_bytes is not None and not (isinstance(queue_bytes, int) and queue_bytes >= 1):
            raise ValueError(f"queue_bytes must be an integer >= 1 or None, got {queue_bytes!r}")
        self.queue_bytes = queue_bytes
        self.stats = {"sent": 0, "bytes": 0, "dropped": 0, "queue_dropped": 0, "would_block": 0,
                      "disconnected": 0}
        self._sock = None
        self._file = None
        self._peers: list[tuple] = []
        self._clients: list[socket.socket] = []
        self._subs: list[_Subscriber] = []
        try:
            self._open(ep, connect_timeout_s)
        except OSError as e:
            self.close()
            raise ValueError(f"cannot open {conn!r} for sending: {e.strerror or e}") from e
        self.address = self._sock.getsockname() if self._sock is not None else None

    def _open(self, ep: Endpoint, connect_timeout_s: float) -> None:
        if ep.kind in ("udpout", "udp"):
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, RCVBUF_BYTES)
            self._sock.bind(("0.0.0.0", 0))  # a fixed source port from the start: one sender, one address
            self._peers = [(ep.host, ep.port)]
        elif ep.kind == "udpin":
            self._sock = _udp_socket()
            self._sock.bind((ep.host, ep.port))
        elif ep.kind == "tcp":
            self._sock = socket.create_connection((ep.host, ep.port), timeout=connect_timeout_s)
            self._add_client(self._sock, (ep.host, ep.port))
        elif ep.kind == "tcpin":
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._sock.bind((ep.host, ep.port))
            self._sock.listen(8)
        else:
            self._file = open(ep.path, "wb")
        if self.queue_bytes is not None and self._sock is not None and ep.kind != "tcpin":
            self._sock.setblocking(False)

    def _add_client(self, c: socket.socket, addr) -> None:
        if self.queue_bytes is None:
            self._clients.append(c)
        else:
            self._subs.append(_Subscriber(c, addr, self.queue_bytes, min(self.queue_bytes, RCVBUF_BYTES)))

    def _poll(self) -> None:
        """udpin: learn peers from what they send us; tcpin: accept new clients. Never blocks."""
        if self.endpoint.kind not in ("udpin", "tcpin"):
            return
        assert self._sock is not None
        while select.select([self._sock], [], [], 0)[0]:
            if self.endpoint.kind == "udpin":
                try:
                    _, addr = self._sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # an ICMP error from an earlier send surfacing here
                    continue
                if addr not in self._peers:
                    self._peers.append(addr)
            else:
                try:
                    c, addr = self._sock.accept()
                except (BlockingIOError, InterruptedError, ConnectionAbortedError):
                    break
                c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._add_client(c, addr)

    def subscribers(self) -> list[dict]:
        """Each TCP peer's queue (frames, bytes), bytes sent and frames dropped (queue_bytes mode)."""
        return [sub.info() for sub in self._subs]

    def send(self, data: bytes) -> None:
        """Send one datagram (UDP), write to every client (TCP) or append one tlog record."""
        if self._file is not None:
            self._file.write(_TLOG_TS.pack(time.time_ns() // 1000) + data)
        else:
            assert self._sock is not None
            self._poll()
            if not self._peers and not self._clients and not self._subs:
                self.stats["dropped"] += 1
                return
            for addr in self._peers:
                try:
                    self._sock.sendto(data, addr)
                except (BlockingIOError, InterruptedError):  # only with queue_bytes: never wait
                    self.stats["would_block"] += 1
            for c in list(self._clients):
                try:
                    c.sendall(data)
                except OSError:
                    self._clients.remove(c)
                    c.close()
                    self.stats["disconnected"] += 1
            for sub in list(self._subs):
                self.stats["queue_dropped"] += sub.push(data)
                if not sub.flush():
                    self._drop_sub(sub)
        self.stats["sent"] += 1
        self.stats["bytes"] += len(data)

    def _drop_sub(self, sub: _Subscriber) -> None:
        self._subs.remove(sub)
        self.stats["disconnected"] += 1
        self.stats["queue_dropped"] += len(sub.queue) + bool(sub.head)
        if sub.sock is not self._sock:
            sub.sock.close()

    def close(self) -> None:
        for c in self._clients:
            if c is not self._sock:
                c.close()
        for sub in self._subs:
            if sub.sock is not self._sock:
                sub.sock.close()
        self._clients = []
        self._subs = []
        self._close_handles()
