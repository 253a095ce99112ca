"""Bad command-line input (issue 13's table, the run/demo/replay/train/sim rows) is one clear line
on stderr and exit 2 before any work starts; signing keys: `--key` is a file (a missing one is an
error, never a passphrase), `--passphrase` / $COVERT_PASSPHRASE, a key file others can read warns,
`replay --publish` signs with the key given (verified on real received frames)."""
from __future__ import annotations

import os
import socket
import struct
import subprocess
import sys
import time

import pytest

from covert.cu.cli import main
from link.codec import encode_global_position_int_batch, encode_heartbeat
from link.geodesy import Origin
from link.signing import PASSPHRASE_ENV, SigningVerifier, key_from_passphrase
from link.swarm import Swarm, SwarmConfig


def _tlog(path, n=30):
    sw = Swarm(SwarmConfig(n_uavs=2), seed=1)
    with open(path, "wb") as f:
        for k in range(n):
            frames = encode_global_position_int_batch([1, 2], k * 100, sw.p_m, sw.v_m_s, Origin(), [k] * 2)
            if k % 10 == 0:
                frames += [encode_heartbeat(s) for s in (1, 2)]
            for fr in frames:
                f.write(struct.pack(">Q", 1_750_000_000_000_000 + k * 100_000) + fr)
            sw.step()
    return path


@pytest.fixture
def files(tmp_path):
    (tmp_path / "n500.csv").write_text("id,e_m,n_m\n1,10,10\n500,20,20\n")
    (tmp_path / "fast.toml").write_text('[cu]\nrate_hz = "fast"\n')
    (tmp_path / "yes.toml").write_text('[cu]\nfailsafe = "yes"\n')
    (tmp_path / "three.toml").write_text('[cu]\nexpect_uavs = "3"\n')
    (tmp_path / "short.key").write_bytes(b"x" * 31)
    (tmp_path / "afile").write_text("")
    return tmp_path


BAD = [  # (argv, what the one line must say); {d} is the test's folder
    (["run", "--rate", "inf"], "rate_hz must be a finite number, got inf"),
    (["run", "--config", "{d}/fast.toml"], "rate_hz must be a number, got 'fast'"),
    (["run", "--config", "{d}/yes.toml"], "failsafe must be true or false, got 'yes'"),
    (["run", "--config", "{d}/three.toml"], "expect_uavs must be an integer, got '3'"),
    (["run", "--nodes-file", "{d}/n500.csv", "--publish", "udpout:127.0.0.1:9", "--passphrase", "p"],
     "node ids [500] cannot be published to"),
    (["run", "--publish", "udpout:127.0.0.1:9", "--key", "my-secret-passphrase"],
     "signing key file 'my-secret-passphrase' does not exist"),
    (["run", "--publish", "udpout:127.0.0.1:9", "--key", "{d}/short.key"], "expected 32 raw bytes or 64 hex digits"),
    (["run", "--key", "{d}/short.key", "--passphrase", "p"], "not allowed with argument --key"),
    (["run", "--origin", "-35.36,149.16,584"], "write --origin=LAT,LON,ALT, with '='"),
    (["run", "--origin", "here"], "--origin=LAT,LON,ALT (with '=') when LAT is negative"),
    (["run", "--duration", "inf"], "--duration must be > 0 seconds (finite"),
    (["run", "--predictor", "transformer"], "unknown predictor 'transformer'"),
    (["run", "--foxglove", "port"], "expected [HOST:]PORT"),
    (["run", "--truth-in", "nowhere"], "--truth-in: bad address 'nowhere'"),
    (["run", "--margin", "{d}/none.json", "--allocator", "adaptive"], "--margin '{d}/none.json': No such file"),
    (["run", "--node-seed", "-1"], "nodes seed must be >= 0"),
    (["demo", "--duration", "inf"], "--duration must be a finite number > 0"),
    (["demo", "--seed", "-2"], "--seed must be >= 0"),
    (["replay", "{d}/afile"], "is not an MCAP log"),
    (["train", "--method", "gkae", "--out", "{d}/afile/x.pt"], "cannot write the checkpoint there"),
    (["train", "--method", "gkae", "--out", "/proc/nope/x.pt"], "cannot write the checkpoint there"),
    (["train", "--method", "gkae", "--out", "{d}/x.pt", "--seed", "12"], "--seed must be a seed block 0..9"),
    (["reproduce", "predictors", "--runs", "2", "--json", "/proc/nope/x.json"], "--json '/proc/nope/x.json': cannot write"),
    (["reproduce", "covert", "--runs", "2", "--plots", "{d}/afile"], "cannot write figures there (is a file"),
    (["reproduce", "covert", "--runs", "2", "--sigma", "nan"], "--sigma must be a finite number >= 0"),
    (["sim", "--seed", "-1"], "expected an integer >= 0"),
    (["sim", "--origin", "-35,149,584"], "write --origin=LAT,LON,ALT"),
]


@pytest.mark.parametrize("argv,message", BAD, ids=[" ".join(a[:3]) for a, _ in BAD])
def test_bad_input_is_one_line_and_exit_2_before_any_work(argv, message, files, capsys, monkeypatch):
    monkeypatch.delenv(PASSPHRASE_ENV, raising=False)
    argv = [a.format(d=files) for a in argv]
    if argv[0] in ("run", "demo"):
        argv += ["--log", str(files / "x.mcap")]
    t = time.perf_counter()
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own refusals exit from parse_args
        rc = e.code
    assert rc == 2
    cap = capsys.readouterr()
    err = cap.err.strip().splitlines()
    assert len(err) == 1 and message.format(d=files) in err[0], cap.err
    assert cap.out == "" and not (files / "x.mcap").exists() and not (files / "x.pt").exists()  # nothing started
    assert time.perf_counter() - t < 30  # e.g. train refuses before training, not after


def _udp_listener():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.2)
    return rx


def _received(rx) -> list[bytes]:
    got = []
    while True:
        try:
            got.append(rx.recv(4096))
        except TimeoutError:
            return got


def test_key_file_readable_by_others_warns_and_signs(tmp_path, capsys):
    key = bytes(range(32))
    kf = tmp_path / "cu.key"
    kf.write_bytes(key)
    os.chmod(kf, 0o644)
    rx = _udp_listener()
    try:
        rc = main(["run", "--source", str(_tlog(tmp_path / "f.tlog")), "--log", str(tmp_path / "r.mcap"), "--quiet",
                   "--no-plot", "--predictor", "cv", "--nodes", "3", "--publish",
                   f"udpout:127.0.0.1:{rx.getsockname()[1]}", "--key", str(kf), f"--origin={Origin()}"])
        got = _received(rx)
    finally:
        rx.close()
    assert rc == 0
    warnings = [ln for ln in capsys.readouterr().err.splitlines() if "WARNING" in ln]
    assert len(warnings) == 1 and "cu.key" in warnings[0]
    assert got and all(SigningVerifier(key).signature_ok(f) for f in got)
    os.chmod(kf, 0o600)
    assert main(["run", "--source", str(tmp_path / "f.tlog"), "--log", str(tmp_path / "r2.mcap"), "--quiet",
                 "--no-plot", "--predictor", "cv", "--key", str(kf)]) == 0
    assert "WARNING" not in capsys.readouterr().err


def test_passphrase_from_the_environment_and_replay_publish_with_a_key(tmp_path):
    """`covert run` in its own process with $COVERT_PASSPHRASE (kept out of the process list) signs
    with sha256 of it; `replay --publish --passphrase` of that log signs with the key given."""
    tlog = _tlog(tmp_path / "f.tlog")
    log = tmp_path / "run.mcap"
    rx = _udp_listener()
    env = {**os.environ, PASSPHRASE_ENV: "from the environment"}
    try:
        p = subprocess.run([sys.executable, "-m", "covert.cu.cli", "run", "--source", str(tlog), "--log", str(log),
                            "--quiet", "--no-plot", "--predictor", "cv", "--nodes", "3", "--publish",
                            f"udpout:127.0.0.1:{rx.getsockname()[1]}"], env=env, capture_output=True, text=True,
                           timeout=120)
        got = _received(rx)
        assert p.returncode == 0, p.stdout + p.stderr
        assert "from the environment" not in p.stdout + p.stderr
        assert got and all(SigningVerifier(key_from_passphrase("from the environment")).signature_ok(f) for f in got)
        assert main(["replay", str(log), "--log", str(tmp_path / "rep.mcap"), "--quiet", "--no-plot", "--batch", "1",
                     "--publish", f"udpout:127.0.0.1:{rx.getsockname()[1]}", "--passphrase", "replayed"]) == 0
        again = _received(rx)
    finally:
        rx.close()
    assert len(again) == len(got)
    assert all(SigningVerifier(key_from_passphrase("replayed")).signature_ok(f) for f in again)
    assert not any(SigningVerifier(key_from_passphrase("from the environment")).signature_ok(f) for f in again)
