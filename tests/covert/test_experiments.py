"""`covert reproduce covert`: the JSON, CSV and PNG outputs on a few held-out runs."""
from __future__ import annotations

import csv
import json

import pytest

from covert.cu.cli import main
from predict.registry import default_checkpoint


def test_headline_outputs(tmp_path):
    out = tmp_path / "covert.json"
    rc = main(["reproduce", "covert", "--runs", "40", "--val-runs", "90", "--figures", "headline",
               "--predictors", "cv,ct,oracle,gkae,lstm_ae", "--json", str(out), "--plots", str(tmp_path / "p"),
               "--no-progress"])
    assert rc == 0
    d = json.loads(out.read_text())
    for name in ("cv", "ct", "oracle"):
        f, a = d["fixed"][name], d["adaptive"][name]
        assert f["lambda"] == 0.6 and 0 <= f["pdet"] <= 1 and f["pdet_ci95"][0] <= f["pdet"] <= f["pdet_ci95"][1]
        assert f["runs"] == 40 and f["pdet_0p1s"] >= f["pdet"]  # the finer grid sees at least as much
        assert 0.5 < f["power_fraction"] < 0.7 and f["rate_mbps"] > 0
        assert a["target"] == 0.01 and 0 <= a["pdet"] <= 1 and 0 < a["power_fraction"] <= 1
        assert d["fixed_calibrated"][name]["lambda"] < 0.6
        assert d["adaptive"][name]["v_max_m_s"] == 20.0 and d["adaptive_margin_only"][name]["v_max_m_s"] is None
    assert d["fixed"]["oracle"]["pdet"] < d["fixed"]["cv"]["pdet"]
    # learned predictors are either evaluated or listed as missing, never silently dropped
    for name in ("gkae", "lstm_ae"):
        assert (name in d["fixed"]) != (name in d["missing"])
    assert d["reference"]["rate_mbps_pmax"] > d["reference"]["rate_mbps_truly_safe"] > 0
    rows = list(csv.DictReader((tmp_path / "p" / "headline.csv").open()))
    assert {r["predictor"] for r in rows} >= {"cv", "ct", "oracle"}
    front = list(csv.DictReader((tmp_path / "p" / "frontier.csv").open()))
    assert {r["allocator"] for r in front} == {"fixed", "adaptive", "adaptive_margin_only"}
    assert (tmp_path / "p" / "frontier.png").stat().st_size > 10_000


def test_all_figures(tmp_path):
    """`--figures l4` (headline, Figs. 5 and 6a) and `--figures fig6b` together make what `all` makes."""
    rc = main(["reproduce", "covert", "--runs", "6", "--val-runs", "12", "--figures", "l4", "--predictors",
               "cv,oracle", "--json", str(tmp_path / "c.json"), "--plots", str(tmp_path), "--no-progress"])
    assert rc == 0
    assert not (tmp_path / "fig6b_pdet_vs_uavs.csv").exists()
    assert main(["reproduce", "covert", "--runs", "3", "--figures", "fig6b", "--json", str(tmp_path / "b.json"),
                 "--plots", str(tmp_path), "--no-progress"]) == 0
    for stem in ("fig5_pdet_vs_nodes", "fig6a_pdet_vs_horizon", "fig6b_pdet_vs_uavs", "frontier"):
        assert (tmp_path / f"{stem}.png").stat().st_size > 10_000
        assert len(list(csv.DictReader((tmp_path / f"{stem}.csv").open()))) > 0
    d = json.loads((tmp_path / "c.json").read_text())
    f5 = d["figures"]["fig5"]
    assert {r[1] for r in f5} == {5, 10, 25, 50, 100} and d["figures"]["fig6b"] is None
    f6b = json.loads((tmp_path / "b.json").read_text())["figures"]["fig6b"]
    cells = {(L, v) for L in range(2, 8) for v in (10.0, 20.0, 30.0)}
    assert {(r[0], r[1]) for r in f6b} == cells
    assert {(r[0], r[1]) for r in f6b if r[2] == "oracle"} == cells
    if default_checkpoint("gkae", 4, 3).is_file():  # the any-L GKAE serves every L and speed
        assert {(r[0], r[1]) for r in f6b if r[2] == "gkae"} == cells


@pytest.mark.parametrize("argv, msg", [
    (["--lambda", "1.5"], "lambda"),
    (["--lambda", "0"], "lambda"),
    (["--target", "-0.1"], "target"),
    (["--predictors", "cv,nope"], "unknown predictor"),
    (["--runs", "0"], "runs"),
])
def test_bad_arguments_refused(argv, msg, capsys):
    assert main(["reproduce", "covert", "--no-progress", *argv]) == 2
    assert msg in capsys.readouterr().err
