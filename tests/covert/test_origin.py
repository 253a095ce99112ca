"""The site origin (issue 12): with no --origin it comes from the vehicle, the console says so, the
log records it (metadata and /origin) and a replay reproduces it; an explicit origin far from the
first fix warns loudly; ground nodes given in lat/lon (CSV or GeoJSON) are placed about it.
Real synthetic tlogs (8-byte time stamp + MAVLink2 frame), run through `covert run` in-process."""
from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from covert.cu.cli import main
from covert.cu.commands.replay import replay
from covert.cu.geonodes import GeoNodes, load_nodes_file
from covert.types import Nodes
from link.codec import encode_global_position_int_fields, encode_heartbeat, encode_home_position
from link.geodesy import Origin, enu_to_geodetic, geodetic_to_enu
from link.mcap_io import read_log, read_metadata

HOME = (47.397742, 8.545594, 488.0)  # a flight near Zurich, ~16 000 km from the default SITL site
T0_US = 1_760_000_000_000_000


def _flight_tlog(path, home=HOME, send_home=True, n=100):
    """3 vehicles circling 100 m around HOME for n/10 s at 10 Hz; 10 pre-fix frames (lat = lon = 0)
    first; HOME_POSITION once a second when send_home."""
    h = Origin(*home)
    with open(path, "wb") as f:
        def put(k, frame):
            f.write(struct.pack(">Q", T0_US + k * 100_000) + frame)

        for k in range(10):  # before the GPS fix
            for s in (1, 2, 3):
                put(k, encode_global_position_int_fields(s, k * 100, 0, 0, 0))
        for k in range(10, 10 + n):
            for s in (1, 2, 3):
                if k % 10 == 0:
                    put(k, encode_heartbeat(s))
                    if send_home:
                        put(k, encode_home_position(s, round(home[0] * 1e7), round(home[1] * 1e7),
                                                    round(home[2] * 1e3)))
                a = 0.2 * k * 0.1 + 2 * s
                p = np.array([100 * np.cos(a) * s, 100 * np.sin(a) * s, 40.0 + 10 * s])
                lat, lon, alt = enu_to_geodetic(p, h)
                put(k, encode_global_position_int_fields(s, k * 100, round(float(lat) * 1e7), round(float(lon) * 1e7),
                                                         round(float(alt) * 1e3), round(p[2] * 1e3)))
    return path


def _run(argv, capsys):
    rc = main(["run", "--quiet", "--no-plot", "--predictor", "cv", *argv])
    return rc, capsys.readouterr()


def test_origin_from_the_vehicle_is_said_recorded_and_replayed(tmp_path, capsys):
    tlog = _flight_tlog(tmp_path / "flight.tlog")
    log = tmp_path / "run.mcap"
    rc, cap = _run(["--source", str(tlog), "--log", str(log)], capsys)
    assert rc == 0, cap.err
    (line,) = [ln for ln in cap.out.splitlines() if ln.startswith("covert: origin ")]
    assert "HOME_POSITION" in line
    meta = read_metadata(log)
    (orec,) = [m.data for m in read_log(log, topics=["/origin"])]
    o = Origin.parse(meta["origin"])
    assert meta["origin"] == orec["origin"] == meta["cu"]["origin"] and orec["source"] == meta["origin_source"]
    assert orec["source"] == "home_position" and str(o) in line
    # the home is the centre of the area: the origin lies 250 m west and south of it
    assert np.allclose(geodetic_to_enu(*HOME, o), [250.0, 250.0, 0.0], atol=0.05)
    tracks = [m.data for m in read_log(log, topics=["/tracks"])]
    last = np.array([t["p_enu_m"] for t in tracks[-1]["tracks"]])
    assert len(last) == 3 and np.all(np.linalg.norm(last[:, :2] - 250.0, axis=1) < 400)  # at the flight
    s = replay(log, tmp_path / "replay.mcap", plot=False, printer=lambda *a: None, batch=1)
    assert s["ticks"] == len(tracks)
    assert read_metadata(tmp_path / "replay.mcap")["origin"] == meta["origin"]
    again = [m.data for m in read_log(tmp_path / "replay.mcap", topics=["/tracks"])]
    assert np.allclose([t["p_enu_m"] for t in again[-1]["tracks"]], last, atol=1e-6)


def test_without_a_home_the_first_valid_fix_gives_the_origin(tmp_path, capsys):
    tlog = _flight_tlog(tmp_path / "nohome.tlog", send_home=False, n=30)
    rc, cap = _run(["--source", str(tlog), "--log", str(tmp_path / "r.mcap")], capsys)
    assert rc == 0 and "from the first valid fix" in cap.out
    (orec,) = [m.data for m in read_log(tmp_path / "r.mcap", topics=["/origin"])]
    assert orec["source"] == "first_fix"


def test_an_explicit_origin_far_from_the_flight_warns_loudly(tmp_path, capsys):
    tlog = _flight_tlog(tmp_path / "flight.tlog", n=30)
    rc, cap = _run(["--source", str(tlog), "--log", str(tmp_path / "far.mcap"), f"--origin={Origin()}"], capsys)
    assert rc == 0
    (warning,) = [ln for ln in cap.err.splitlines() if "WARNING" in ln]
    assert "--origin" in warning and "KM FROM THE FIRST VALID FIX" in warning and "47.39" in warning
    assert "(--origin, the south-west corner of the area)" in cap.out
    assert read_metadata(tmp_path / "far.mcap")["origin"] == str(Origin())
    near = Origin(HOME[0] - 0.01, HOME[1], HOME[2])  # ~1 km: no warning
    rc, cap = _run(["--source", str(tlog), "--log", str(tmp_path / "near.mcap"), f"--origin={near}"], capsys)
    assert rc == 0 and "WARNING" not in cap.err


@pytest.mark.parametrize("kind", ["csv", "geojson"])
def test_ground_nodes_in_lat_lon_are_placed_about_the_discovered_origin(kind, tmp_path, capsys):
    pts = [(7, HOME[0], HOME[1], None), (9, HOME[0] + 0.001, HOME[1] - 0.001, 500.0)]
    if kind == "csv":
        nf = tmp_path / "nodes.csv"
        nf.write_text("id,lat,lon,alt\n" + "".join(f"{i},{la},{lo},{'' if al is None else al}\n"
                                                   for i, la, lo, al in pts))
    else:
        nf = tmp_path / "nodes.geojson"
        nf.write_text(json.dumps({"type": "FeatureCollection", "features": [
            {"type": "Feature", "id": i, "properties": {},
             "geometry": {"type": "Point", "coordinates": [lo, la] + ([] if al is None else [al])}}
            for i, la, lo, al in pts]}))
    loaded = load_nodes_file(nf)
    assert isinstance(loaded, GeoNodes) and loaded.ids == (7, 9)
    log = tmp_path / "nodes.mcap"
    rc, cap = _run(["--source", str(_flight_tlog(tmp_path / "f.tlog", n=30)), "--log", str(log),
                    "--nodes-file", str(nf)], capsys)
    assert rc == 0, cap.err
    assert "2 ground nodes given in lat/lon placed about the origin" in cap.out
    (nodes,) = [m.data for m in read_log(log, topics=["/nodes"])]
    o = Origin.parse(read_metadata(log)["origin"])
    assert nodes["node"] == [7, 9]
    want = [geodetic_to_enu(la, lo, o.alt_m if al is None else al, o) for _, la, lo, al in pts]
    assert np.allclose(nodes["p_enu_m"], want, atol=1e-3)
    assert np.allclose(nodes["p_enu_m"][0], [250.0, 250.0, 0.0], atol=0.05)  # the node at home: the centre
    plans = [m.data for m in read_log(log, topics=["/power"])]
    assert plans and all(p["node"] == [7, 9] for p in plans)


def test_nodes_files_enu_and_bad_ones(tmp_path):
    enu = tmp_path / "enu.csv"
    enu.write_text("id,e_m,n_m\n1,10,20\n2,30,40\n")
    n = load_nodes_file(enu)
    assert isinstance(n, Nodes) and n.ids == (1, 2)
    noid = tmp_path / "noid.csv"
    noid.write_text("latitude,longitude\n47.1,8.5\n47.2,8.6\n")
    g = load_nodes_file(noid)
    assert isinstance(g, GeoNodes) and g.ids == (1, 2) and np.isnan(g.alt_m).all()
    bad = [("line.geojson", json.dumps({"type": "Feature", "geometry": {"type": "LineString", "coordinates": []}}),
            "is not a Point"),
           ("far.csv", "lat,lon\n95,8\n", "outside WGS84"),
           ("word.csv", "lat,lon\nnorth,8\n", "bad latitude 'north'"),
           ("junk.geojson", "{not json", "not valid GeoJSON")]
    for name, text, msg in bad:
        (tmp_path / name).write_text(text)
        with pytest.raises(ValueError, match=msg):
            load_nodes_file(tmp_path / name)
    with pytest.raises(FileNotFoundError, match="no nodes file"):
        load_nodes_file(tmp_path / "missing.csv")
