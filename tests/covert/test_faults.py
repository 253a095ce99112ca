"""The CU under faults, over real UDP through a fault-injecting relay (link.faults): loss,
duplicates, reordering, a sender that restarts, a UAV that vanishes and returns, a spoofed UAV,
and sinks that fail. The CU must keep running, count and record what happened, and its tracks
must recover."""
import socket

import numpy as np
import pytest

from covert.cu.config import CUConfig
from covert.cu.loop import CentralUnit
from covert.cu.sinks import McapSink, SummarySink, nodes_record
from covert.cu.summary import SummaryAccumulator
from covert.types import Nodes
from link.connection import Datagram
from link.faults import FaultyRelay, Scenario, frame_pool, marker_frame, mutate, run_scenario
from link.geodesy import Origin
from link.mcap_io import McapRecorder, read_log

CFG = CUConfig(radar_sigma_m=0.0, predictor="cv", nodes_n=5, origin=str(Origin()))  # the scenarios' site
NODES = Nodes.uniform(5, 500.0, 0)


def run_recorded(sc, tmp_path, cfg=CFG):
    """Run a scenario through a full CU with an MCAP sink and a summary; read the log back."""
    cu = CentralUnit.from_config(cfg, NODES)
    acc = SummaryAccumulator(cfg.to_dict())
    path = tmp_path / f"{sc.name}.mcap"
    with McapRecorder(path, {"scenario": sc.name}) as rec:
        sinks = [McapSink(rec), SummarySink(acc)]

        def tick(t_ns, dgs):
            if cu.counters["ticks"] == 0:  # /nodes first, as covert run does
                for s in sinks:
                    s.put(nodes_record(NODES, t_ns - 1))
            t = cu.tick(t_ns, dgs)
            for s in sinks:
                s.write(t)
            return t

        run = run_scenario(sc, tick)
    cu.close()
    stats = [m.data for m in read_log(path, topics=["/cu/stats"])]
    n_in = sum(1 for _ in read_log(path, topics=["/mavlink/in"]))
    return cu, run, stats[-1]["counters"], acc.result(), n_in


def track_errors_m(tick, truth_p):
    return {tr.uav: float(np.linalg.norm(tr.p_enu_m - truth_p[tr.uav - 1])) for tr in tick.tracks.tracks}


def assert_recovered(run, uavs=(1, 2, 3), tol_m=5.0):
    err = track_errors_m(run.ticks[-1], run.truth_p_m[-1])
    assert sorted(err) == list(uavs), err
    assert max(err.values()) < tol_m, err


def assert_counted_everything(run, counters, n_in):
    got = sum(len(t.datagrams) for t in run.ticks)
    assert len(run.ticks) == int(run.scenario.duration_s * run.scenario.rate_hz) + 1  # it kept running
    assert counters["datagrams"] == got == n_in  # every datagram received is counted and recorded
    assert counters["decoder_frames"] == got  # one frame per datagram, none lost to a neighbour
    assert run.relay["forwarded"] == got  # everything the relay let through reached the CU


def test_thirty_percent_loss(tmp_path):
    cu, run, c, summary, n_in = run_recorded(Scenario("loss", duration_s=12, loss=0.3, seed=1), tmp_path)
    assert 0.2 < run.relay["dropped"] / run.relay["received"] < 0.4
    assert_counted_everything(run, c, n_in)
    assert c["decoder_positions"] < 0.8 * run.sent["positions"]
    assert_recovered(run)
    assert c["plans"] > 100 and summary["ticks"] == len(run.ticks)


def test_duplicates(tmp_path):
    cu, run, c, _, n_in = run_recorded(Scenario("dup", duration_s=10, duplicate=0.3, seed=2), tmp_path)
    assert run.relay["duplicated"] > 50
    assert_counted_everything(run, c, n_in)
    assert c["decoder_positions"] > run.sent["positions"]
    assert_recovered(run)


def test_reordering(tmp_path):
    cu, run, c, _, n_in = run_recorded(Scenario("reorder", duration_s=10, reorder=0.3, seed=3), tmp_path)
    assert_counted_everything(run, c, n_in)
    assert c["decoder_out_of_order"] > 10  # time_boot_ms went back a little, per sysid: counted
    assert c["decoder_restarts"] == 0
    assert_recovered(run)


def test_sender_restart(tmp_path):
    cu, run, c, _, n_in = run_recorded(Scenario("restart", duration_s=10, restart_at_s=5.0), tmp_path)
    assert_counted_everything(run, c, n_in)
    assert c["decoder_restarts"] == 1
    assert_recovered(run)


def test_uav_vanishes_and_returns(tmp_path):
    sc = Scenario("vanish", duration_s=14, vanish=(2, 4.0, 9.0))
    cu, run, c, _, n_in = run_recorded(sc, tmp_path)
    assert_counted_everything(run, c, n_in)
    during = run.ticks[int(8.5 * sc.rate_hz)]
    assert 2 not in during.tracks.uavs and {1, 3} <= set(during.tracks.uavs)  # dropped, others fine
    assert cu.tracker.stats["deleted"] >= 1
    assert_recovered(run)


def test_all_faults_at_once(tmp_path):
    sc = Scenario("all", duration_s=14, loss=0.3, duplicate=0.2, reorder=0.2, restart_at_s=4.0,
                  vanish=(3, 5.0, 9.0), seed=5)
    cu, run, c, _, n_in = run_recorded(sc, tmp_path)
    assert_counted_everything(run, c, n_in)
    assert c["decoder_restarts"] >= 1 and c["decoder_out_of_order"] >= 1
    assert_recovered(run)


def test_spoofed_uav_shows_as_sysid_collision(tmp_path):
    cu, run, c, summary, n_in = run_recorded(Scenario("spoof", duration_s=6, spoof_sysid=2), tmp_path)
    assert run.sent["spoofed"] == 60
    assert c["decoder_sysid_collisions"] >= 60  # in the log's /cu/stats
    assert summary["sysid_collisions"] == c["decoder_sysid_collisions"]  # and in the summary
    assert len(run.ticks) == 61
    # the UAVs not spoofed are untouched
    err = track_errors_m(run.ticks[-1], run.truth_p_m[-1])
    assert err[1] < 5.0 and err[3] < 5.0


def closed_udp_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_unreachable_publish_destination_cu_carries_on_and_says_so(tmp_path, capfd):
    cfg = CUConfig(radar_sigma_m=0.0, predictor="cv", nodes_n=5, origin=str(Origin()), publish=f"udpout:127.0.0.1:{closed_udp_port()}",
                   passphrase="a passphrase")
    cu, run, c, _, n_in = run_recorded(Scenario("unreachable", duration_s=4), tmp_path, cfg)
    assert len(run.ticks) == 41 and c["plans"] > 20
    assert c["publish_errors"] > 0 and cu.publisher.stats["send_errors"] == c["publish_errors"]
    err = capfd.readouterr().err
    assert "WARNING: publish to udpout:127.0.0.1:" in err and "ground nodes will fall back" in err
    assert_recovered(run)


def test_unwritable_log_path_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(ValueError, match="cannot write the log"):
        McapRecorder(blocker / "run.mcap")


def test_relay_arguments():
    with pytest.raises(ValueError, match="loss probability must be in"):
        FaultyRelay(("127.0.0.1", 9), loss=1.5)


def test_cu_receive_path_fuzz_loses_no_valid_frame(tmp_path):
    """5 000 mutated/random datagrams and 500 valid markers through CentralUnit.tick and the MCAP
    sink (bench/faults.py runs 100 000): nothing raises, every datagram is recorded, every marker
    is decoded and recorded as a fix."""
    rng = np.random.default_rng(11)
    pool = frame_pool(rng, 64)
    cu = CentralUnit.from_config(CFG, NODES)
    t0 = 1_765_000_000_000_000_000
    path = tmp_path / "fuzz.mcap"
    sent = 0
    with McapRecorder(path, {"test": "fuzz"}) as rec:
        sink = McapSink(rec)
        for k in range(50):
            dgs = []
            for j in range(100):
                t = t0 + (k * 110 + j) * 1_000_000
                dgs.append(Datagram(t, mutate(rng, pool), ("192.0.2.9", 5000)))
                if j % 10 == 9:
                    dgs.append(Datagram(t, marker_frame(sent % 256), ("192.0.2.9", 5000)))
                    sent += 1
            tick = cu.tick(dgs[-1].t_ns, dgs)
            assert sum(r.sysid == 250 for r in tick.reports) == 10
            sink.write(tick)
    topics = [m.topic for m in read_log(path, order="file")]
    assert topics.count("/mavlink/in") == 5_500 and topics.count("/uav/250/fix") == sent == 500
    assert cu.decoder.stats["rejected"] > 2_500


def _junk_flood(addr, seconds: float) -> None:
    """Another process: 64-byte random datagrams as fast as it goes."""
    import time
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    junk = np.random.default_rng(3).integers(0, 256, 64).astype(np.uint8).tobytes()
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        for _ in range(200):
            try:
                s.sendto(junk, addr)
            except OSError:
                pass
    s.close()


def test_a_max_rate_junk_flood_costs_the_live_source_no_honest_frame():
    """Issue 13: the live source against a junk flood at the maximum rate from another process,
    while one vehicle sends 4 UAVs at 20 Hz: every honest datagram reaches the CU (its own kernel
    queue), the junk reaches it at the junk budget at most, the rest is dropped and counted."""
    import multiprocessing as mp
    import threading
    import time

    from covert.cu.sources import UdpMavlinkSource
    from link.codec import encode_global_position_int
    src = UdpMavlinkSource("udpin:127.0.0.1:0", 10.0, 1.0, duration_s=2.5, wait_first_s=5.0)
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    me, sent = vehicle.getsockname(), []
    stop = threading.Event()

    def fly():
        k = 0
        while not stop.is_set():
            for sysid in range(1, 5):
                f = encode_global_position_int(sysid, 50 * k, [100.0 * sysid, 50.0 + k, 40.0], [0, 20.0, 0], Origin(),
                                               seq=k & 0xFF)
                vehicle.sendto(f, src.address)
                sent.append(f)
            k += 1
            time.sleep(0.05)

    flood = mp.get_context("fork").Process(target=_junk_flood, args=(src.address, 4.0))
    th = threading.Thread(target=fly, daemon=True)
    th.start()
    time.sleep(0.2)
    flood.start()
    got = []
    try:
        for tk in src.ticks():
            got += tk.datagrams
            if tk.done:
                stop.set()
    finally:
        stop.set()
        th.join(5)
        flood.kill()
        flood.join()
        vehicle.close()
        src.close()
    honest = [d.data for d in got if d.sender == me]
    st = src.stats
    assert st["rx_peer_sockets"] == 1 and st["rx_kernel_dropped"] > 10_000  # the flood overflowed the shared queue
    assert honest == sent[:len(honest)] and len(sent) - len(honest) <= 8  # in order; only the last step in flight
    junk = sum(1 for d in got if d.sender != me)
    assert 0 < junk <= 500 * 3.5 + 1 and st["rx_junk_dropped"] > 0
