"""link.connection over real sockets and files: UDP, TCP, tlog, and connection-string errors."""
from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from link.codec import Decoder, encode_global_position_int, encode_heartbeat
from link.connection import (
    ACCEPTED_FORMS,
    Datagram,
    MavlinkReceiver,
    MavlinkSender,
    check_connection_string,
    parse_connection_string,
)
from link.mav import mavutil
from tests.conftest import free_tcp_port


def _frames(origin, n, rng):
    return [encode_global_position_int(k % 7 + 1, 100 * k, rng.uniform(0, 500, 3), rng.uniform(-20, 20, 3), origin,
                                       seq=k % 256) for k in range(n)]


def _drain(rx, want, deadline_s=5.0):
    out, t_end = [], time.monotonic() + deadline_s
    while len(out) < want and time.monotonic() < t_end:
        out += rx.recv(0.05)
    return out


def test_udp_datagrams_arrive_whole_with_sender_and_time(origin, rng):
    frames = _frames(origin, 200, rng)
    with MavlinkReceiver("udpin:127.0.0.1:0") as rx:
        port = rx.address[1]
        with MavlinkSender(f"udpout:127.0.0.1:{port}") as tx:
            t0 = time.time_ns()
            for f in frames:
                tx.send(f)
            got = _drain(rx, len(frames))
            assert all(isinstance(d, Datagram) for d in got)
            assert [d.data for d in got] == frames
            assert {d.sender for d in got} == {("127.0.0.1", tx.address[1])} and tx.address[1] > 0
            assert all(t0 <= d.t_ns <= time.time_ns() for d in got)
            assert tx.stats["sent"] == len(frames)


def test_udpout_receiver_announces_itself_and_udpin_sender_replies(origin, rng):
    frames = _frames(origin, 20, rng)
    with MavlinkSender("udpin:127.0.0.1:0") as tx:
        tx.send(frames[0])  # nobody heard yet: dropped and counted
        assert tx.stats["dropped"] == 1
        with MavlinkReceiver(f"udpout:127.0.0.1:{tx.address[1]}") as rx:  # sends a GCS HEARTBEAT
            time.sleep(0.05)
            for f in frames:
                tx.send(f)
            got = _drain(rx, len(frames))
            assert [d.data for d in got] == frames


@pytest.mark.parametrize("receiver_listens", [True, False])
def test_tcp_stream_split_anywhere_loses_no_frame(origin, rng, receiver_listens):
    frames = _frames(origin, 150, rng)
    stream = b"".join(frames)
    cuts = np.unique(rng.integers(1, len(stream), 120))
    port = free_tcp_port()
    if receiver_listens:
        rx = MavlinkReceiver(f"tcpin:127.0.0.1:{port}")
        tx = MavlinkSender(f"tcp:127.0.0.1:{port}")
    else:
        tx = MavlinkSender(f"tcpin:127.0.0.1:{port}")
        rx = MavlinkReceiver(f"tcp:127.0.0.1:{port}")
    dec, reps = Decoder(origin), []
    try:
        rx.recv(0.1)
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(stream)]):
            tx.send(stream[a:b])
            reps += [r for d in rx.recv(0.0) for r in dec.feed(d.data, d.t_ns, d.sender)]
        t_end = time.monotonic() + 5
        while len(reps) < len(frames) and time.monotonic() < t_end:
            reps += [r for d in rx.recv(0.05) for r in dec.feed(d.data, d.t_ns, d.sender)]
    finally:
        tx.close()
        rx.close()
    assert [r.raw for r in reps] == frames
    assert dec.stats["rejected"] == 0


def test_tlog_written_here_reads_back_here_and_in_pymavlink(tmp_path, origin, rng):
    path = str(tmp_path / "run.tlog")
    frames = _frames(origin, 50, rng) + [encode_heartbeat(1)]
    with MavlinkSender(path) as tx:
        for f in frames:
            tx.send(f)
    with MavlinkReceiver(path) as rx:
        got = []
        while not rx.eof:
            got += rx.recv()
    assert [d.data for d in got] == frames
    assert all(d.sender == path and d.t_ns > 0 for d in got)
    m = mavutil.mavlink_connection(path)
    n = 0
    while m.recv_match(type="GLOBAL_POSITION_INT") is not None:
        n += 1
    assert n == 50


def test_corrupt_tlog_is_counted_not_fatal(tmp_path, origin, rng):
    path = tmp_path / "bad.tlog"
    frames = _frames(origin, 30, rng)
    with MavlinkSender(str(path)) as tx:
        for f in frames:
            tx.send(f)
    raw = bytearray(path.read_bytes())
    raw[8 + 3 * (8 + len(frames[0])) + 8] = 0x00  # a frame's magic byte destroyed
    path.write_bytes(bytes(raw) + b"\x00\x01\x02")
    dec, reps = Decoder(origin), []
    with MavlinkReceiver(str(path)) as rx:
        while not rx.eof:
            reps += [r for d in rx.recv() for r in dec.feed(d.data, d.t_ns, d.sender)]
    assert len(reps) >= 28
    assert dec.stats["rejected"] >= 1


@pytest.mark.parametrize("bad", ["", "udp:127.0.0.1", "serial:/dev/ttyUSB0", "udpin:0.0.0.0:70000", "log.bin",
                                 "tcp::14550", "udpin:host:port", "14550"])
def test_bad_connection_string_is_one_line_naming_forms(bad):
    with pytest.raises(ValueError) as e:
        check_connection_string(bad)
    msg = str(e.value)
    assert "\n" not in msg and ACCEPTED_FORMS in msg and repr(bad) in msg
    with pytest.raises(ValueError):
        MavlinkReceiver(bad)
    with pytest.raises(ValueError):
        MavlinkSender(bad)


def test_good_connection_strings_normalise():
    assert check_connection_string("UDPIN:0.0.0.0:14550") == "udpin:0.0.0.0:14550"
    assert check_connection_string("tcp:localhost:5760") == "tcp:localhost:5760"
    assert parse_connection_string("flight.tlog").kind == "tlog"
    assert parse_connection_string("udp:[::1]:14550").host == "::1"


def test_unopenable_endpoint_is_a_value_error(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        with pytest.raises(ValueError, match="cannot open"):
            MavlinkReceiver(f"tcpin:127.0.0.1:{port}")
    with pytest.raises(ValueError, match="cannot open"):
        MavlinkReceiver(str(tmp_path / "missing.tlog"))


def _through(transport, frames, tmp_path):
    """Send `frames` through one transport and return what a receiver hands back."""
    if transport == "tlog":
        path = str(tmp_path / "c.tlog")
        with MavlinkSender(path) as tx:
            for f in frames:
                tx.send(f)
        with MavlinkReceiver(path) as rx:
            out = []
            while not rx.eof:
                out += rx.recv()
            return out
    if transport == "udp":
        rx = MavlinkReceiver("udpin:127.0.0.1:0")
        tx = MavlinkSender(f"udp:127.0.0.1:{rx.address[1]}")
    else:
        rx = MavlinkReceiver("tcpin:127.0.0.1:0")
        tx = MavlinkSender(f"tcp:127.0.0.1:{rx.address[1]}")
    with rx, tx:
        rx.recv(0.05)
        for f in frames:
            tx.send(f)
        return _drain_frames(rx, len(frames))


def _drain_frames(rx, n_frames, deadline_s=5.0):
    out, t_end, seen = [], time.monotonic() + deadline_s, 0
    while seen < n_frames and time.monotonic() < t_end:
        got = rx.recv(0.05)
        out += got
        seen += sum(len(Decoder().feed(d.data, 0)) for d in got)
    return out


@pytest.mark.parametrize("transport", ["udp", "tcp", "tlog"])
def test_every_transport_yields_the_same_reports(transport, tmp_path, origin, rng):
    frames = _frames(origin, 120, rng)
    expected = [(r.sysid, r.time_boot_ms, tuple(r.p_enu_m)) for r in Decoder(origin).feed(b"".join(frames), 0)]
    dec = Decoder(origin)
    reports = [r for d in _through(transport, frames, tmp_path) for r in dec.feed(d.data, d.t_ns, d.sender)]
    assert [(r.sysid, r.time_boot_ms, tuple(r.p_enu_m)) for r in reports] == expected
    assert dec.stats["rejected"] == 0


def test_udp_datagrams_carry_the_kernels_arrival_time_not_the_read_time():
    """Stamped on arrival (SO_TIMESTAMPNS, CLOCK_REALTIME like time.time_ns()): a datagram read
    0.2 s late is still timed when it came in."""
    with MavlinkReceiver("udpin:127.0.0.1:0") as rx, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        assert rx.kernel_timestamps  # Linux has it; elsewhere the receiver falls back to the read time
        t_send = time.time_ns()
        tx.sendto(encode_heartbeat(3), rx.address)
        t_sent = time.time_ns()
        time.sleep(0.2)
        (d,) = rx.recv(1.0)
        t_read = time.time_ns()
    # arrival: during the send (loopback delivers within sendto; 100 ms of slack for a loaded
    # machine's soft interrupts, still half the 0.2 s the read comes later), however long the
    # test was descheduled around it ...
    assert t_send <= d.t_ns <= t_sent + 100_000_000
    assert t_read - d.t_ns >= 190_000_000  # ... not when the CU got round to reading it


def test_queued_sender_never_blocks_on_a_peer_that_does_not_read_and_counts_what_it_dropped(origin, rng):
    """tcp: to a server that accepts and never reads; queue_bytes mode drops the oldest frames
    (counted) instead of blocking, and a peer that hangs up is counted and closed."""
    frame = _frames(origin, 1, rng)[0]
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        tx = MavlinkSender(f"tcp:127.0.0.1:{srv.getsockname()[1]}", queue_bytes=8192)
        peer, _ = srv.accept()
        peer.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        t0, n = time.perf_counter(), 40_000  # ~2 MB: far more than the socket buffers hold
        for _ in range(n):
            tx.send(frame)
        took = time.perf_counter() - t0
        (sub,) = tx.subscribers()
        assert took < 10 and tx.stats["sent"] == n
        assert tx.stats["queue_dropped"] == sub["dropped"] > n // 2 and sub["queued_bytes"] <= 8192
        peer.close()
        for _ in range(50):  # the reset comes back on a later send
            tx.send(frame)
            if tx.stats["disconnected"]:
                break
            time.sleep(0.01)
        assert tx.stats["disconnected"] == 1 and tx.subscribers() == []
        tx.close()
    with pytest.raises(ValueError, match="queue_bytes"):
        MavlinkSender("udpout:127.0.0.1:9", queue_bytes=0)


def _flood(addr, seconds: float, payload: bytes) -> None:
    """Another process (no GIL shared with the reader): sendto as fast as it goes."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        for _ in range(200):
            try:
                s.sendto(payload, addr)
            except OSError:
                pass
    s.close()


@pytest.mark.parametrize("own_queues", [True, False])
def test_a_max_rate_flood_from_another_sender_costs_a_vehicle_no_frame(origin, rng, own_queues):
    """The vehicle's first valid frame gives it a kernel queue of its own (a socket connected to
    it): a junk flood at the maximum rate fills only the shared queue. Without that (the control)
    the same flood costs most of its frames, so the test can fail."""
    import multiprocessing as mp

    from link.connection import PEER_SOCKETS_SUPPORTED
    if own_queues and not PEER_SOCKETS_SUPPORTED:
        pytest.fail("per-sender kernel queues need Linux SO_REUSEPORT")
    frames = _frames(origin, 61, rng)
    junk = rng.integers(0, 256, 64).astype(np.uint8).tobytes()
    with MavlinkReceiver("udpin:127.0.0.1:0", peer_sockets=own_queues) as rx, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as vehicle:
        vehicle.bind(("127.0.0.1", 0))
        me = vehicle.getsockname()
        vehicle.sendto(frames[0], rx.address)
        assert [d.data for d in _drain(rx, 1)] == frames[:1]
        assert rx.peers == ([me] if own_queues else [])
        flood = mp.get_context("fork").Process(target=_flood, args=(rx.address, 1.5, junk))
        flood.start()
        try:
            time.sleep(0.3)  # the shared queue is full by now: the reader is not reading
            for f in frames[1:]:
                vehicle.sendto(f, rx.address)
                time.sleep(0.01)
            flood.join(5)
            got = []
            t_read = time.monotonic()
            for last in (False, True):  # the last datagram, queued after the flood, carries its drop count
                while True:  # until a call finds nothing: none returned, none paused for, none dropped as junk
                    before = (rx.stats["shared_paused"], rx.stats["junk_dropped"])
                    batch = rx.recv(0.05)
                    if not batch and (rx.stats["shared_paused"], rx.stats["junk_dropped"]) == before:
                        break
                    got += batch
                if not last:
                    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other:
                        other.sendto(junk, rx.address)
        finally:
            flood.kill()
            flood.join()
    t_read = time.monotonic() - t_read
    kept = [d.data for d in got if d.sender == me]
    assert rx.stats["kernel_dropped"] > 1000  # the flood overflowed the shared queue
    if own_queues:  # the shared socket is read within its budget (a tenth of a second's burst)
        assert sum(d.data == junk for d in got) + rx.stats["junk_dropped"] <= rx.shared_per_s * (t_read + 0.1) + 1
        assert rx.stats["shared_paused"] > 0
        # junk from a sender without a queue passes at junk_per_s at most (a second's burst)
        assert 0 < sum(d.data == junk for d in got) <= rx.junk_per_s * (t_read + 1.0) + 1
        assert kept == frames[1:] and rx.stats["peer_sockets"] == 1
        assert not any(d.data == junk and d.sender in rx.peers for d in got)  # junk never got a queue
    else:
        assert len(kept) < len(frames[1:]) // 2


def test_receivers_never_share_a_port_though_their_vehicles_get_sockets_on_it():
    """SO_REUSEPORT is set after bind: 800 port-0 receivers get 800 ports (set before bind,
    Linux hands out some ten of them twice), and a second receiver on a port in use is refused."""
    rs = []
    try:
        for _ in range(800):  # under the usual 1 024 open files
            rs.append(MavlinkReceiver("udpin:127.0.0.1:0"))
        ports = [r.address[1] for r in rs]
        assert len(set(ports)) == len(ports)
        with pytest.raises(ValueError, match="Address already in use"):
            MavlinkReceiver(f"udpin:127.0.0.1:{ports[0]}")
    finally:
        for r in rs:
            r.close()
