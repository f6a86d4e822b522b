"""The flight model on real PX4 SITL flights, and the ``activemocap flightmodel`` commands."""

from __future__ import annotations

import json
import tomllib

import pytest

from activemocap.cli import main
from tests.support.env import PX4_SIH_DIR
from tests.support.flightmodel import write_synthetic_log
from flightmodel.fit import evaluate, fit_logs, train_test_horizons
from flightmodel.logs import read_log
from flightmodel.params import load_params

LOGS = ("px4_sih_random_seed1", "px4_sih_orbit_cw")


@pytest.fixture(scope="module")
def px4_ulogs(shared_data_dir):
    """Both flights read once from their ULogs."""
    return [read_log(PX4_SIH_DIR / f"{name}.ulg") for name in LOGS]


@pytest.mark.shared_data
def test_fitted_model_beats_constant_velocity_on_held_out_px4_blocks(px4_ulogs):
    result = fit_logs(px4_ulogs, kind="auto")
    rmse = result.rmse_m
    for step in ("1_step", "2_step", "3_step"):
        assert rmse["joint"][step] < rmse["constant_velocity"][step], step
    assert rmse["joint"]["3_step"] < 0.75 * rmse["constant_velocity"]["3_step"]
    # the joint fit is at least as good as the paper's two-stage one over all horizons it minimises
    assert rmse["joint"]["3_step"] <= rmse["two_stage"]["3_step"] * 1.02
    assert result.params.kind == "gain"  # the velocity-error input predicts better than a fixed magnitude
    assert result.by_kind["gain"]["test_mse_m2"] < result.by_kind["magnitude"]["test_mse_m2"]


@pytest.mark.shared_data
def test_default_parameters_are_the_px4_fit(px4_ulogs):
    from flightmodel.params import FlightModelParams

    _, test = train_test_horizons(px4_ulogs)
    assert evaluate(FlightModelParams(), test)["3_step"]["rmse_m"] < 0.75 * evaluate(None, test)["3_step"]["rmse_m"]


def test_cli_fit_eval_round_trip(tmp_path, capsys):
    logs = [write_synthetic_log(tmp_path / f"flight{i}.csv", n_steps=250, seed=i) for i in range(2)]
    out, js, png = tmp_path / "fm.toml", tmp_path / "fit.json", tmp_path / "fit.png"
    assert main(["flightmodel", "fit", *map(str, logs), "--out", str(out), "--json", str(js), "--plot", str(png)]) == 0
    printed = capsys.readouterr().out
    assert "constant_velocity" in printed and "3 steps" in printed
    params = load_params(out)
    report = json.loads(js.read_text())
    assert report["params"]["alpha_xy"] == pytest.approx(params.alpha_xy)
    assert set(report["rmse_m"]) >= {"joint", "two_stage", "constant_velocity"}
    assert set(report["rmse_m"]["joint"]) == {"1_step", "2_step", "3_step"}
    assert report["rmse_m"]["joint"]["3_step"] < report["rmse_m"]["constant_velocity"]["3_step"]
    assert png.stat().st_size > 10_000
    with out.open("rb") as fh:
        assert "two_stage" in tomllib.load(fh)["fit"]
    js2 = tmp_path / "eval.json"
    assert main(["flightmodel", "eval", "--params", str(out), str(logs[0]), "--json", str(js2)]) == 0
    ev = json.loads(js2.read_text())
    assert ev["params"] == report["params"] and "two_stage" in ev["rmse_m"]
    assert ev["rmse_m"]["joint"]["3_step"] < ev["rmse_m"]["constant_velocity"]["3_step"]


def test_cli_errors_are_one_line_and_write_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,phase\n0.0,hold\n")
    out, js = tmp_path / "fm.toml", tmp_path / "fit.json"
    assert main(["flightmodel", "fit", str(bad), "--out", str(out), "--json", str(js)]) == 2
    err = capsys.readouterr().err
    assert "bad.csv: missing column" in err and err.count("\n") == 1
    assert not out.exists() and not js.exists()
    assert main(["flightmodel", "eval", "--params", str(tmp_path / "none.toml"), str(bad)]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["flightmodel", "fit", str(bad), "--out", str(tmp_path / "no" / "dir.toml")]) == 2
    assert "folder does not exist" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv"]
