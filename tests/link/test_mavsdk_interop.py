"""MAVSDK (a MAVLink peer no one here wrote) as a ground station sees every simulated vehicle and
reads its positions within 1 m of the simulation's truth. Real UDP loopback, `covert sim` as a
separate process."""
from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time

import numpy as np
from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk  # the test extra
from mavsdk.plugins.telemetry import Telemetry

from link.geodesy import Origin, geodetic_to_enu
from tests.conftest import free_udp_port

N_UAVS = 4


def test_mavsdk_ground_station_sees_each_vehicle_at_the_true_position():
    port = free_udp_port()
    truth_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    truth_sock.bind(("127.0.0.1", 0))
    truth_sock.settimeout(0.2)
    gcs = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    assert gcs.add_any_connection(f"udpin://127.0.0.1:{port}") == ConnectionResult.SUCCESS
    fixes: dict[int, list] = {}
    telemetry: dict[int, Telemetry] = {}
    lock = threading.Lock()

    def on_new_system(*_):
        with lock:
            for system in gcs.get_systems():
                sid = system.get_system_id()
                if sid in telemetry:
                    continue
                tel = Telemetry(system)
                telemetry[sid] = tel
                tel.subscribe_position(lambda p, _ud, sid=sid: fixes.setdefault(sid, []).append(
                    (p.latitude_deg, p.longitude_deg, p.absolute_altitude_m, p.relative_altitude_m)))

    handle = gcs.subscribe_on_new_system(on_new_system)
    sim = subprocess.Popen(
        [sys.executable, "-m", "covert.cu.cli", "sim", "--out", f"udpout:127.0.0.1:{port}", "--uavs", str(N_UAVS),
         "--duration", "6", "--speedup", "2", "--seed", "11", "--truth-out", f"127.0.0.1:{truth_sock.getsockname()[1]}"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    truth = []
    try:
        t_end = time.monotonic() + 25
        while time.monotonic() < t_end:
            try:
                msg = json.loads(truth_sock.recv(65535))
            except socket.timeout:
                continue
            if msg.get("done"):
                break
            truth.append(msg)
        assert sim.wait(timeout=10) == 0, sim.stdout.read().decode()
        time.sleep(0.3)
    finally:
        if sim.poll() is None:
            sim.kill()
        gcs.unsubscribe_on_new_system(handle)
        truth_sock.close()

    systems = {s.get_system_id(): s for s in gcs.get_systems()}
    assert sorted(systems) == list(range(1, N_UAVS + 1))
    assert all(s.has_autopilot() for s in systems.values())
    assert len(truth) == 60
    origin = Origin()
    for sid in range(1, N_UAVS + 1):
        got = np.array(fixes.get(sid, []), dtype=float)
        assert len(got) >= 0.8 * len(truth), f"sysid {sid}: MAVSDK saw {len(got)} of {len(truth)} positions"
        p_true = np.array([m["p_enu_m"][sid - 1] for m in truth])  # (T, 3)
        p_seen = geodetic_to_enu(got[:, 0], got[:, 1], got[:, 2], origin)  # (N, 3)
        err = np.min(np.linalg.norm(p_seen[:, None, :] - p_true[None, :, :], axis=-1), axis=1)
        assert np.max(err) < 1.0
        assert np.max(np.abs(np.min(np.abs(got[:, 3][:, None] - p_true[None, :, 2]), axis=1))) < 1.0
    for tel in telemetry.values():
        tel.destroy()
    gcs.destroy()
