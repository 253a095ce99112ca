"""PowerPublisher over real UDP sockets: addressing, sequence, expiry, signing, conservative levels,
and what it does when the destination is unreachable."""
import socket
import time

import numpy as np
import pytest

from covert.cu.publish import PowerPublisher, PublishError, interval_levels
from covert.types import PowerPlan
from link.mav import mavlink
from link.power_msg import PowerLimits
from link.signing import OK, SigningVerifier, frame_signature_fields, key_from_passphrase, signing_timestamp

KEY = key_from_passphrase("cu-test")


def plan(t_ns=None, nodes=(1, 2), h=100, seed=0):
    p = np.random.default_rng(seed).uniform(1e-6, 1e-3, (len(nodes), h))
    return PowerPlan(t_ns=time.time_ns() if t_ns is None else t_ns, lambda_=0.5, node=nodes, power_w=p, dt_s=0.1)


@pytest.fixture
def udp_sink():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    yield s, f"udpout:127.0.0.1:{s.getsockname()[1]}"
    s.close()


def decode(frame):
    rx = mavlink.MAVLink(None)
    rx.robust_parsing = True
    (msg,) = rx.parse_buffer(frame)
    return msg, PowerLimits.from_tunnel(msg)


def test_frames_reach_the_socket_signed_and_addressed(udp_sink):
    sock, conn = udp_sink
    p = plan(nodes=(1, 2, 7))
    with PowerPublisher(conn, KEY, session=77) as pub:
        sent = pub.publish(p)
        again = pub.publish(plan(seed=1, nodes=(1, 2, 7)))
    got = [sock.recv(4096) for _ in range(len(sent) + len(again))]
    assert got == sent + again and len(sent) == 9  # 3 nodes x ceil(100 / 48) frames
    v = SigningVerifier(KEY)
    assert [v.verify(f) for f in got] == [OK] * len(got)
    for f in sent:
        msg, lim = decode(f)
        assert msg.target_system == 100 + lim.node_id and msg.get_srcSystem() == 255 and msg.get_srcComponent() == 190
        assert (lim.session, lim.seq, lim.dt_ms, lim.expiry_ms) == (77, 0, 100, 10_000)
        assert lim.issue_us == p.t_ns // 1000
    assert {decode(f)[1].seq for f in again} == {1}
    assert abs(frame_signature_fields(sent[0])[3] - signing_timestamp(time.time())) < 2 * 100_000


def test_levels_are_safe_at_both_ends_of_each_step():
    p = plan(h=100, seed=3)
    frames = PowerPublisher(None, KEY).frames_for(p)
    for node_index, node in enumerate(p.node):
        lims = [decode(f)[1] for n, f in frames if n == node]
        for lim in lims:
            for j in range(len(lim.codes)):
                k = lim.first_step + j
                t_mid = lim.step_start_ns(k) + 50_000_000
                ends = p.power_w[node_index, max(k - 1, 0):k + 1]  # columns at t + k dt and t + (k+1) dt
                assert lim.level_at(t_mid) <= ends.min()
        assert lims[-1].level_at(p.t_ns + 10_000_000_000) is None  # nothing past the horizon


def test_interval_levels_with_stride_and_nan():
    p = np.array([[5.0, 4.0, 6.0, 1.0, 7.0, 8.0, np.nan]])
    np.testing.assert_array_equal(interval_levels(p), [[5.0, 4.0, 4.0, 1.0, 1.0, 7.0, 0.0]])
    np.testing.assert_array_equal(interval_levels(p, stride=3), [[4.0, 1.0, 0.0]])
    pub = PowerPublisher(None, KEY, stride=10)
    (_, f), *_ = pub.frames_for(plan(nodes=(1,)))
    assert decode(f)[1].dt_ms == 1000 and len(decode(f)[1].codes) == 10


def test_max_age_shortens_expiry():
    (_, f), *_ = PowerPublisher(None, KEY, max_age_s=2.5).frames_for(plan(nodes=(1,)))
    assert decode(f)[1].expiry_ms == 2500


def test_bad_arguments():
    with pytest.raises(ValueError, match="bad connection string"):
        PowerPublisher("nonsense", KEY)
    with pytest.raises(ValueError, match="on_error"):
        PowerPublisher(None, KEY, on_error="ignore")
    with pytest.raises(ValueError, match="32 bytes"):
        PowerPublisher(None, b"short")
    with pytest.raises(ValueError, match="sysid 355"):
        PowerPublisher(None, KEY).frames_for(plan(nodes=(255,)))


def closed_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_unreachable_destination_warns_loudly_and_carries_on():
    warnings = []
    pub = PowerPublisher(f"udpout:127.0.0.1:{closed_port()}", KEY, warn=warnings.append)
    for _ in range(5):
        frames = pub.publish(plan())
        time.sleep(0.01)  # let the ICMP port-unreachable come back
    assert len(frames) == 6 and pub.stats["plans"] == 5
    assert pub.stats["send_errors"] >= 1 and len(warnings) == 1  # rate-limited, but said
    assert "WARNING: publish to udpout:127.0.0.1:" in warnings[0] and "ConnectionRefusedError" in warnings[0]
    pub.close()


def test_unreachable_destination_can_stop_the_cu():
    pub = PowerPublisher(f"udpout:127.0.0.1:{closed_port()}", KEY, on_error="raise")
    with pytest.raises(PublishError, match="publish to udpout:127.0.0.1:.*refused"):
        for _ in range(20):
            pub.publish(plan())
            time.sleep(0.01)
    pub.close()


def test_unresolvable_destination_is_a_clear_error():
    with pytest.raises(PublishError, match="cannot resolve 'no-such-host.invalid'"):
        PowerPublisher("udpout:no-such-host.invalid:14600", KEY)


def test_publishing_unsigned_is_said_loudly(udp_sink):
    _, conn = udp_sink
    warnings = []
    PowerPublisher(conn, None, warn=warnings.append).close()
    assert len(warnings) == 1 and "UNSIGNED" in warnings[0]
    PowerPublisher(None, None, warn=warnings.append)  # building frames only: nothing goes out
    assert len(warnings) == 1


def test_a_subscriber_that_never_reads_costs_itself_not_the_cu():
    """`--publish tcpin:` with one client that connects and never reads (before: the CU blocked in
    sendall after 16.6 s) and one that reads: publish never waits, the stuck one loses its
    oldest frames (counted), the reading one gets every frame, whole and authentic."""
    import threading

    from link.signing import SigningVerifier
    from tests.conftest import free_tcp_port

    port = free_tcp_port()
    pub = PowerPublisher(f"tcpin:127.0.0.1:{port}", KEY, queue_bytes=64 * 1024)
    stuck = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # fills at once
    stuck.connect(("127.0.0.1", port))
    reader = socket.create_connection(("127.0.0.1", port))
    reader.setblocking(False)
    nodes = tuple(range(1, 26))
    got, sent, took = bytearray(), [], []

    def cu():
        for i in range(300):
            t = time.perf_counter()
            sent.extend(pub.publish(plan(nodes=nodes, seed=i)))
            took.append(time.perf_counter() - t)
            try:
                while True:
                    chunk = reader.recv(1 << 20)
                    if not chunk:
                        break
                    got.extend(chunk)
            except BlockingIOError:
                pass

    th = threading.Thread(target=cu, daemon=True)
    th.start()
    th.join(60)
    assert not th.is_alive(), "publish blocked on a subscriber that does not read"
    reader.setblocking(True)
    reader.settimeout(0.5)
    try:
        while len(got) < sum(map(len, sent)):
            chunk = reader.recv(1 << 20)
            if not chunk:
                break
            got.extend(chunk)
    except TimeoutError:
        pass
    subs = {s["peer"][1]: s for s in pub.subscribers()}
    assert subs[stuck.getsockname()[1]]["dropped"] > 1000 and subs[reader.getsockname()[1]]["dropped"] == 0
    assert pub.stats["queue_dropped"] == subs[stuck.getsockname()[1]]["dropped"] and pub.stats["plans"] == 300
    assert bytes(got) == b"".join(sent)  # the reading subscriber: every frame, in order
    assert max(took) < 0.5 and sorted(took)[-len(took) // 100] < 0.1  # never waited on the stuck one
    # what the stuck one does get, late, is whole frames: dropping never tears one
    pub.close()
    stuck.settimeout(1.0)
    late = bytearray()
    try:
        while chunk := stuck.recv(1 << 16):
            late.extend(chunk)
    except TimeoutError:
        pass
    rx = mavlink.MAVLink(None)
    rx.robust_parsing = True
    msgs = rx.parse_buffer(bytes(late)) or []
    v = SigningVerifier(KEY)
    assert msgs and all(m.get_type() == "TUNNEL" and v.verify(m.get_msgbuf()) == OK for m in msgs)
    stuck.close()
    reader.close()


def test_node_ids_that_do_not_fit_the_wire_are_refused_up_front():
    from covert.cu.publish import check_node_ids

    check_node_ids([0, 1, 154])
    with pytest.raises(ValueError, match=r"node ids \[500\] cannot be published to: .* in 0..154"):
        check_node_ids([1, 500])
    with pytest.raises(ValueError, match=r"\[-101\]"):
        check_node_ids([-101])
