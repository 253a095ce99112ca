"""`/uav/<sysid>/fix` messages against the foxglove.LocationFix JSON schema carried in tests/data."""
from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from link.foxglove import LOCATION_FIX_SCHEMA, LOCATION_FIX_SCHEMA_NAME, fix_topic, location_fix
from link.geodesy import Origin, enu_to_geodetic
from link.mcap_io import McapRecorder, read_log
from link.types import PositionReport

SCHEMA_FILE = Path(__file__).resolve().parents[1] / "data" / "foxglove_LocationFix.json"


def _report(sysid=3, hdg=90.0, t_ns=1_700_000_000_123_456_789):
    origin = Origin()
    p = np.array([120.0, 340.0, 80.0])
    lat, lon, alt = enu_to_geodetic(p, origin)
    return PositionReport(sysid=sysid, compid=1, t_ns=t_ns, time_boot_ms=12_345, lat_deg=float(lat), lon_deg=float(lon),
                          alt_m=float(alt), relative_alt_m=80.0, p_enu_m=p, v_enu_m_s=np.array([20.0, 0.0, 0.0]),
                          hdg_deg=hdg)


def test_embedded_schema_is_the_published_one():
    published = json.loads(SCHEMA_FILE.read_text())
    assert published["title"] == LOCATION_FIX_SCHEMA_NAME
    assert LOCATION_FIX_SCHEMA == published


@pytest.mark.parametrize("hdg,sigma", [(90.0, None), (None, 5.0)])
def test_fix_validates_against_the_schema(hdg, sigma):
    schema = json.loads(SCHEMA_FILE.read_text())
    rec = location_fix(_report(hdg=hdg), sigma_m=sigma)
    jsonschema.validate(rec.to_json(), schema)
    d = rec.to_json()
    assert rec.topic == "/uav/3/fix" == fix_topic(3)
    assert d["timestamp"] == {"sec": 1_700_000_000, "nsec": 123_456_789}
    assert ("heading" in d) == (hdg is not None)
    if hdg is not None:
        assert d["heading"] == pytest.approx(np.pi / 2)
    assert d["position_covariance_type"] == (0 if sigma is None else 1)


def test_a_broken_fix_fails_validation():
    schema = json.loads(SCHEMA_FILE.read_text())
    d = location_fix(_report()).to_json()
    d["position_covariance"] = [0.0] * 4
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(d, schema)


def test_fix_in_mcap_has_the_schema_foxglove_draws(tmp_path):
    path = tmp_path / "fix.mcap"
    with McapRecorder(path) as rec:
        rec.write(location_fix(_report()))
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    (schema,) = summary.schemas.values()
    assert schema.name == "foxglove.LocationFix" and schema.encoding == "jsonschema"
    assert json.loads(schema.data) == json.loads(SCHEMA_FILE.read_text())
    (msg,) = list(read_log(path))
    jsonschema.validate(msg.data, json.loads(SCHEMA_FILE.read_text()))
