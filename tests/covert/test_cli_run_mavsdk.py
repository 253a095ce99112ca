"""A MAVLink stream from a stack no one here wrote: MAVSDK (PyPI) as four vehicles
(ComponentType.AUTOPILOT, TelemetryServer.publish_position) over UDP to `covert run` in its own
process. The CU tracks and predicts every vehicle; `covert evaluate` scores the log without truth
(against its later tracks) and agrees with the live summary."""
from __future__ import annotations

import math
import subprocess
import sys
import time

import numpy as np
import pytest

from covert.cu.commands.evaluate import differences, evaluate_log
from link.geodesy import Origin, enu_to_geodetic
from link.mcap_io import read_log
from tests.conftest import free_udp_port

mavsdk = pytest.importorskip("mavsdk", reason="mavsdk is in the test extra: pip install -e '.[test]'")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.telemetry_server import Heading, Position, TelemetryServer, VelocityNed  # noqa: E402

R_M, V_M_S = 80.0, 20.0  # each vehicle flies a circle of 80 m radius at 20 m/s (14.3 deg/s)
CENTRES = {1: (150.0, 150.0, 80.0), 2: (350.0, 150.0, 100.0), 3: (150.0, 350.0, 120.0), 4: (350.0, 350.0, 140.0)}


def _state(sid: int, t_s: float):
    cx, cy, z = CENTRES[sid]
    w = V_M_S / R_M * (1 if sid % 2 else -1)
    a = w * t_s + sid
    p = np.array([cx + R_M * math.cos(a), cy + R_M * math.sin(a), z])
    v = np.array([-R_M * w * math.sin(a), R_M * w * math.cos(a), 0.0])
    return p, v


def test_mavsdk_vehicles_are_tracked_and_predicted(tmp_path):
    port = free_udp_port()
    log = tmp_path / "mavsdk.mcap"
    speedup = 4.0
    cu = subprocess.Popen([sys.executable, "-m", "covert.cu.cli", "run", "--source", f"udpin:127.0.0.1:{port}",
                           "--duration", "20", "--speedup", str(speedup), "--log", str(log), "--quiet",
                           "--no-plot", "--horizon-steps", "30", f"--origin={Origin()}"],  # the site of CENTRES stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True)
    origin = Origin()
    vehicles = []
    for sid in CENTRES:
        cfg = Configuration.create_with_component_type(ComponentType.AUTOPILOT)
        cfg.system_id = sid
        m = Mavsdk(cfg)
        m.add_any_connection(f"udpout://127.0.0.1:{port}")
        vehicles.append((sid, m, TelemetryServer(m.server_component())))
    try:
        t0 = time.monotonic()
        k = 0
        while cu.poll() is None and time.monotonic() - t0 < 40:
            # vehicle time follows the wall clock (x speedup), so a late publish is late, not slow
            t_s = (time.monotonic() - t0) * speedup
            for sid, _, tel in vehicles:
                p, v = _state(sid, t_s)
                lat, lon, alt = enu_to_geodetic(p, origin)
                tel.publish_position(Position(float(lat), float(lon), float(alt), float(p[2])),
                                     VelocityNed(float(v[1]), float(v[0]), 0.0),
                                     Heading(math.degrees(math.atan2(v[0], v[1])) % 360))
            k += 1
            time.sleep(max(0.0, t0 + k * 0.1 / speedup - time.monotonic()))
        out, _ = cu.communicate(timeout=30)
    finally:
        if cu.poll() is None:
            cu.kill()
            cu.wait()
        for _, m, _ in vehicles:
            m.destroy()
    assert cu.returncode == 0, out
    tracks = [m.data for m in read_log(log, topics=["/tracks"])]
    forecasts = [m.data for m in read_log(log, topics=["/forecast"])]
    assert len(tracks) == len(forecasts) > 100
    last = tracks[-1]["tracks"]
    assert [t["uav"] for t in last] == [1, 2, 3, 4]
    for t in last:  # each track lies on its vehicle's circle (radar sigma 5 m) at its altitude
        cx, cy, z = CENTRES[t["uav"]]
        assert abs(math.hypot(t["p_enu_m"][0] - cx, t["p_enu_m"][1] - cy) - R_M) < 10.0
        assert abs(t["p_enu_m"][2] - z) < 10.0
        assert abs(math.hypot(*t["v_enu_m_s"][:2]) - V_M_S) < 4.0
    # 1 s ahead, each vehicle still on its circle. The GKAE learned the swarm's rule, which these
    # vehicles do not follow (circles 200 m apart): its correction to constant velocity costs up to
    # ~25 m here at times, so the check is on the last 50 forecasts together (a forecast of the
    # wrong vehicle or of a frozen track would be off by 100 m or more).
    off = []
    for fc in forecasts[-50:]:
        assert fc["uav"] == [1, 2, 3, 4]
        p = np.asarray(fc["p_enu_m"]).reshape(4, -1, 3)
        for i, sid in enumerate(fc["uav"]):
            cx, cy, _ = CENTRES[sid]
            off.append(abs(math.hypot(p[i, 9, 0] - cx, p[i, 9, 1] - cy) - R_M))
    assert np.median(off) < 12.0 and max(off) < 40.0, (np.median(off), max(off))
    res, live, _ = evaluate_log(log)
    assert res["reference"] == "reports" and res["forecast_ticks"] > 50
    assert differences(res, live) == []
    assert live["rejected"] == 0 and live["uav_ids"] == [1, 2, 3, 4]
