"""Signed telemetry (`covert run --vehicle-key`, issue 13): only frames MAVLink2-signed with the
vehicle key move the CU; everything else is dropped and counted by reason. Real UDP sockets,
frames signed by pymavlink's own encoder, the CU's live source and session, the log read back."""
from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from covert.cu.cli import main
from covert.cu.config import CUConfig
from covert.cu.session import run_session
from covert.cu.sources import UdpMavlinkSource
from link.codec import Decoder, encode_global_position_int
from link.geodesy import EnuFrame, Origin
from link.mav import mavlink
from link.mcap_io import read_log
from link.signing import VEHICLE_PASSPHRASE_ENV, key_from_passphrase, signing_timestamp
from link.sim import run_swarm
from link.swarm import SwarmConfig

KEY = key_from_passphrase("vehicle-passphrase")
WRONG = key_from_passphrase("not-the-key")
FRAME = EnuFrame(Origin())


def _vehicle(key: bytes | None, sysid: int = 1) -> mavlink.MAVLink:
    """pymavlink's encoder, signing as ArduPilot does (timestamp from the wall clock)."""
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = signing_timestamp(time.time())
    return mav


def _position(mav: mavlink.MAVLink, k: int, e: float, n: float) -> bytes:
    lat, lon, alt = FRAME.to_geodetic(e, n, 40.0)
    msg = mavlink.MAVLink_global_position_int_message(100 * k, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3),
                                                      40_000, 0, 1000, 0, 65535)
    return bytes(msg.pack(mav))


def _socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def test_only_the_signed_vehicle_is_tracked_and_every_impostor_is_counted(tmp_path):
    """A genuine signed vehicle (sysid 1, flying east from (100, 100)); an unsigned spoofer with the
    same sysid 3 km away that starts first; a sender signing with the wrong key; a replayer
    re-sending captured genuine frames; one genuine frame signed an hour ahead (a clock that jumped)."""
    src = UdpMavlinkSource("udpin:127.0.0.1:0", 10.0, 1.0, duration_s=2.0, wait_first_s=10.0)
    stop = threading.Event()
    sent = {"genuine": 0, "spoof": 0, "forged": 0, "replayed": 0, "future": 0}

    def senders():
        socks = {k: _socket() for k in ("genuine", "spoof", "forged", "replayer")}
        genuine, forged, spoof = _vehicle(KEY), _vehicle(WRONG), _vehicle(None)
        captured = []
        try:
            for k in range(3):  # the spoofer is first: it must not bind sysid 1
                socks["spoof"].sendto(_position(spoof, k, 3000.0, 3000.0), src.address)
                sent["spoof"] += 1
                time.sleep(0.02)
            k = 0
            while not stop.is_set() and k < 200:
                f = _position(genuine, k, 100.0 + k, 100.0)
                socks["genuine"].sendto(f, src.address)
                sent["genuine"] += 1
                captured.append(f)
                socks["spoof"].sendto(_position(spoof, k, 3000.0, 3000.0), src.address)
                socks["forged"].sendto(_position(forged, k, 2000.0, 0.0), src.address)
                sent["spoof"] += 1
                sent["forged"] += 1
                if k >= 5 and k % 2 == 0:  # an old genuine frame, from elsewhere and from the vehicle's own port
                    for who in ("replayer", "genuine"):
                        socks[who].sendto(captured[k - 5], src.address)
                        sent["replayed"] += 1
                if k == 8:  # authentic, stamped 1 h ahead: rejected, and it moves nothing
                    ahead = _vehicle(KEY)
                    ahead.signing.timestamp = signing_timestamp(time.time() + 3600)
                    socks["genuine"].sendto(_position(ahead, k, 5000.0, 5000.0), src.address)
                    sent["future"] += 1
                k += 1
                time.sleep(0.02)
        finally:
            for s in socks.values():
                s.close()

    th = threading.Thread(target=senders, daemon=True)
    th.start()
    lines: list[str] = []
    log = tmp_path / "signed.mcap"
    try:
        s = run_session(CUConfig(predictor="cv", nodes_n=3, horizon_steps=10, vehicle_passphrase="vehicle-passphrase",
                                 origin=str(Origin())), src, log, plot=False, quiet=True, out=lines.append)
    finally:
        stop.set()
        th.join(5)
    stats = [m.data for m in read_log(log, topics=["/cu/stats"])][-1]
    c = {k[len("decoder_"):]: v for k, v in stats["counters"].items() if k.startswith("decoder_")} \
        if "counters" in stats else {k[len("decoder_"):]: v for k, v in stats.items() if k.startswith("decoder_")}
    # everything the impostors sent that reached the CU is rejected, by reason
    assert c["vehicle_unsigned"] >= sent["spoof"] - 3 and c["vehicle_unsigned"] > 0
    assert c["vehicle_bad_signature"] >= sent["forged"] - 3 and c["vehicle_bad_signature"] > 0
    assert c["vehicle_replayed"] >= sent["replayed"] - 3 and c["vehicle_replayed"] > 0
    assert c["vehicle_from_future"] == sent["future"] == 1
    # the genuine vehicle: each of its frames that arrived is verified, none lost to the frame from the future
    assert c["vehicle_verified"] >= sent["genuine"] - 3 and c["vehicle_verified"] <= sent["genuine"]
    assert c["unauthentic"] == sum(c[f"vehicle_{r}"] for r in ("unsigned", "bad_signature", "replayed", "stale",
                                                                  "from_future", "malformed"))
    assert c["sysid_collisions"] == 0  # the spoofer never got as far as the sender binding
    tracks = [t for m in read_log(log, topics=["/tracks"]) for t in m.data["tracks"] if t["uav"] == 1]
    assert tracks and s["uav_ids"] == [1]
    far = max(abs(t["p_enu_m"][1] - 100.0) for t in tracks)
    assert far < 40.0, far  # north stays at 100 m (5 m radar noise): never pulled toward 3 km, 2 km or 5 km
    table = "\n".join(lines)
    assert "signed telemetry" in table and str(c["vehicle_unsigned"]) in table


def test_a_decoder_without_the_key_would_have_been_fooled():
    """The control: the same frames into a decoder that does not verify -> the forged frames bind."""
    dec, ver = Decoder(Origin()), Decoder(Origin())
    ver.require_signed(KEY)
    forged = _position(_vehicle(WRONG), 0, 2000.0, 0.0)
    t = time.time_ns()
    assert len(dec.feed(forged, t, ("10.0.0.9", 1))) == 1
    assert ver.feed(forged, t, ("10.0.0.9", 1)) == [] and ver.stats["vehicle_bad_signature"] == 1


def test_stale_and_future_frames_are_judged_on_the_receive_clock():
    """The verifier is timed by the frame's receive time (the CU's source clock), so a replay of
    the log decides as the live run did; a stream's first frame 2 min old is stale."""
    dec = Decoder(Origin())
    dec.require_signed(KEY)
    mav = _vehicle(KEY)
    mav.signing.timestamp = signing_timestamp(1_800_000_000.0)
    f = _position(mav, 0, 100.0, 100.0)
    assert dec.feed(f, int((1_800_000_000 + 120) * 1e9), "a") == [] and dec.stats["vehicle_stale"] == 1
    assert dec.feed(f, int((1_800_000_000 - 60) * 1e9), "a") == [] and dec.stats["vehicle_from_future"] == 1
    assert len(dec.feed(f, int((1_800_000_000 + 1) * 1e9), "a")) == 1 and dec.stats["vehicle_verified"] == 1
    assert dec.feed(f, int((1_800_000_000 + 2) * 1e9), "a") == [] and dec.stats["vehicle_replayed"] == 1


def test_covert_sim_signs_and_covert_run_verifies_end_to_end(tmp_path, monkeypatch, capsys):
    """`covert sim --passphrase` (here run_swarm with the key) into `covert run --vehicle-passphrase`
    (from the environment): every frame verified, the swarm tracked; the same stream with the
    wrong key: every frame rejected, nothing tracked."""
    from tests.conftest import free_udp_port
    for key, phrase in ((KEY, "vehicle-passphrase"), (KEY, "another")):
        port = free_udp_port()
        monkeypatch.setenv(VEHICLE_PASSPHRASE_ENV, phrase)
        log = tmp_path / f"{phrase}.mcap"

        def sim(port=port, key=key):
            time.sleep(1.0)  # the CU is listening by then
            run_swarm(f"udpout:127.0.0.1:{port}", SwarmConfig(n_uavs=3), seed=1, duration_s=3.0, speedup=2.0,
                      sign_key=key)

        th = threading.Thread(target=sim, daemon=True)
        th.start()
        rc = main(["run", "--source", f"udpin:127.0.0.1:{port}", "--duration", "2.5", "--speedup", "2",
                   "--predictor", "cv", "--nodes", "3", "--no-plot", "--quiet", "--log", str(log),
                   f"--origin={Origin()}"])
        th.join(10)
        out = capsys.readouterr().out
        assert rc == 0 and "only signed telemetry" in out
        (summary,) = [m.data for m in read_log(log, topics=["/cu/summary"])]
        c = [m.data for m in read_log(log, topics=["/cu/stats"])][-1]
        c = c.get("counters", c)
        if phrase == "vehicle-passphrase":
            assert c["decoder_vehicle_verified"] == c["decoder_frames"] > 60 and c["decoder_unauthentic"] == 0
            assert summary["uav_ids"] == [1, 2, 3] and "WARNING" not in out
        else:
            assert c["decoder_vehicle_bad_signature"] == c["decoder_frames"] > 60
            assert c["decoder_vehicle_verified"] == 0 and summary["uav_ids"] == []
            assert "WARNING: --vehicle-key: none of the" in out


def test_a_signed_log_replays_only_with_its_key_and_then_as_it_ran(tmp_path, capsys):
    """The log records "<given>", never the key: replaying it without the key is one line, exit 2
    (a replay that skipped the check would accept what the live run rejected); with the key, the
    replay's verifier (timed by the recorded receive times) rejects exactly what the live one did."""
    src = UdpMavlinkSource("udpin:127.0.0.1:0", 10.0, 1.0, duration_s=1.0, wait_first_s=5.0)
    real, spoof = _socket(), _socket()
    mav, fake = _vehicle(KEY), _vehicle(None)

    def send():
        for k in range(40):
            real.sendto(_position(mav, k, 100.0 + k, 100.0), src.address)
            spoof.sendto(_position(fake, k, 3000.0, 3000.0), src.address)
            time.sleep(0.02)

    th = threading.Thread(target=send, daemon=True)
    th.start()
    try:
        run_session(CUConfig(predictor="cv", nodes_n=3, horizon_steps=10, vehicle_passphrase="vehicle-passphrase"),
                    src, tmp_path / "signed.mcap", plot=False, quiet=True, out=lambda _line: None)
    finally:
        th.join(5)
        real.close()
        spoof.close()
    rc = main(["replay", str(tmp_path / "signed.mcap"), "--log", str(tmp_path / "replay.mcap"), "--quiet",
               "--no-plot"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--vehicle-key" in err[0]
    assert not (tmp_path / "replay.mcap").exists()
    for batch in ("1", "10"):  # tick by tick, and pipelined (the decoder in a forked child)
        rc = main(["replay", str(tmp_path / "signed.mcap"), "--log", str(tmp_path / f"replay{batch}.mcap"), "--quiet",
                   "--no-plot", "--vehicle-passphrase", "vehicle-passphrase", "--batch", batch])
        assert rc == 0

    def counters(path):
        last = [m.data for m in read_log(path, topics=["/cu/stats"])][-1]
        last = last.get("counters", last)
        return {k: v for k, v in last.items() if k.startswith("decoder_")}

    def tracks(path):
        return [m.data["tracks"] for m in read_log(path, topics=["/tracks"])]

    live = counters(tmp_path / "signed.mcap")
    assert live["decoder_vehicle_unsigned"] > 10 and live["decoder_vehicle_verified"] > 10
    for batch in ("1", "10"):
        assert counters(tmp_path / f"replay{batch}.mcap") == live
        assert tracks(tmp_path / f"replay{batch}.mcap") == tracks(tmp_path / "signed.mcap")


@pytest.mark.parametrize("argv,message", [
    (["run", "--vehicle-key", "{d}/none.key"], "signing key file '{d}/none.key' does not exist"),
    (["run", "--vehicle-key", "{d}/short.key"], "expected 32 raw bytes or 64 hex digits"),
    (["run", "--vehicle-key", "{d}/short.key", "--vehicle-passphrase", "p"], "not allowed with argument"),
    (["sim", "--key", "{d}/none.key", "--duration", "1"], "signing key file '{d}/none.key' does not exist"),
])
def test_bad_vehicle_keys_are_one_line_before_anything_runs(argv, message, tmp_path, capsys):
    (tmp_path / "short.key").write_bytes(b"x" * 31)
    argv = [a.format(d=tmp_path) for a in argv]
    if argv[0] == "run":
        argv += ["--log", str(tmp_path / "x.mcap")]
    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code
    cap = capsys.readouterr()
    err = cap.err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and message.format(d=tmp_path) in err[0], cap.err
    assert not (tmp_path / "x.mcap").exists()


def test_unsigned_frames_from_our_own_encoder_are_refused_too():
    """Our encoder's unsigned frames (what `covert sim` sends without a key) count as unsigned."""
    dec = Decoder(Origin())
    dec.require_signed(KEY)
    f = encode_global_position_int(1, 0, np.array([1.0, 2, 3]), np.zeros(3), Origin())
    assert dec.feed(f, time.time_ns(), "a") == [] and dec.stats["vehicle_unsigned"] == 1
    assert dec.stats["positions"] == 0
