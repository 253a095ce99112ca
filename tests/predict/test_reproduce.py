"""`covert reproduce predictors` and `covert train` end to end on tiny budgets."""
import json

import pytest

from covert.cu.cli import main


def test_reproduce_predictors_writes_table_json_and_plots(tmp_path, capsys):
    out = tmp_path / "t4.json"
    rc = main(["reproduce", "predictors", "--uavs", "4,2", "--runs", "12", "--seed", "3", "--methods", "cv,ct,oracle,gkae",
               "--json", str(out), "--plots", str(tmp_path / "figs")])
    assert rc == 0
    res = json.loads(out.read_text())
    m = res["methods"]
    assert {"cv", "ct", "oracle"} <= set(m)
    for s in m.values():
        assert {"eps_mean_m2", "ci95_m2", "eps_mean_norm", "eps_by_dt_m2", "params", "epochs"} <= set(s)
        assert len(s["eps_by_dt_m2"]) == 10
        assert s["eps_mean_norm"] == pytest.approx(s["eps_mean_m2"] / 500**2)
    assert m["oracle"]["eps_mean_m2"] < m["cv"]["eps_mean_m2"]
    assert res["test_seeds"][0] == 2_000_000 + 3 * 100_000
    assert set(res["by_uavs"]) == {"4", "2"}
    for f in ("fig4b_error_vs_dt.png", "fig4c_error_vs_L.png", "trajectories_3d.png"):
        assert (tmp_path / "figs" / f).stat().st_size > 1000
    text = capsys.readouterr().out
    assert "Table IV" in text and "gkae" in res["by_uavs"]["2"]  # the any-L GKAE serves L = 2


def test_reproduce_rejects_bad_uavs():
    assert main(["reproduce", "predictors", "--uavs", "four"]) == 2


def test_covert_train_cli_writes_a_loadable_checkpoint(tmp_path):
    from predict.registry import get_predictor
    out = tmp_path / "gru.pt"
    rc = main(["train", "--method", "gru", "--dims", "2", "--uavs", "3", "--minutes", "0.2", "--epochs", "2",
               "--train-runs", "24", "--windows-per-run", "2", "--val-runs", "8", "--out", str(out)])
    assert rc == 0
    g = get_predictor("gru", n_uavs=3, dims=2, checkpoint=out)
    assert g.epochs == 2 and g.dims == 2
    with pytest.raises(ValueError, match="dims=2"):
        get_predictor("gru", n_uavs=3, dims=3, checkpoint=out)


def test_reproduce_speed_sweep_writes_csv_json_and_figure(tmp_path):
    out = tmp_path / "s.json"
    rc = main(["reproduce", "predictors", "--uavs", "3", "--runs", "3", "--methods", "cv,oracle", "--speeds", "10,30",
               "--sweep-uavs", "2,3", "--sweep-runs", "3", "--json", str(out), "--plots", str(tmp_path / "f")])
    assert rc == 0
    sw = json.loads(out.read_text())["speed_sweep"]
    assert set(sw) == {"10", "30"} and all(set(r) == {"2", "3"} for r in sw.values())
    for v in sw.values():
        assert set(v["3"]) == {"cv", "oracle"}  # gkae was not asked for
        assert v["3"]["oracle"]["eps_mean_m2"] < v["3"]["cv"]["eps_mean_m2"]  # the oracle knows this V_max
    assert sw["30"]["3"]["cv"]["eps_mean_m2"] > sw["10"]["3"]["cv"]["eps_mean_m2"]  # faster is harder
    rows = (tmp_path / "f" / "speed_sweep.csv").read_text().splitlines()
    assert rows[0].startswith("v_max_m_s,n_uavs,method") and len(rows) == 1 + 2 * 2 * 2
    assert (tmp_path / "f" / "fig6b_error_vs_L_speed.png").stat().st_size > 1000
    assert main(["reproduce", "predictors", "--uavs", "3", "--runs", "3", "--speeds", "fast"]) == 2
