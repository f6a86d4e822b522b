"""``activemocap tune``: a seeded search on two motions, its best.toml taken by ``config.load``, a held-out figure;
bad keys and ranges named."""

from __future__ import annotations

import json

import pytest

from activemocap.experiments import tune


def test_tune_teleport_writes_a_config_and_a_held_out_figure(tmp_path, capsys):
    pytest.importorskip("optuna", reason="the [cluster] extra (optuna) is not installed")
    import config
    from activemocap.cli import main

    out = tmp_path / "tune"
    argv = ["tune", "teleport", "--train", "walk,dance", "--test", "run_circle", "--trials", "3", "--frames", "8",
            "--param", "fusion.reconstruction_weights.projection_huber_px=1:50:log", "--out", str(out)]
    assert main(argv) == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["complete"] is True and [t["number"] for t in doc["trials"]] == [0, 1, 2]
    searched = [p["key"] for p in doc["space"]]
    assert searched == list(tune.DEFAULT_SPACE) + ["fusion.reconstruction_weights.projection_huber_px"]
    given = config.load()
    assert doc["trials"][0]["values"] == {k: given.get_key(k) for k in searched}  # trial 0: the config as given
    assert len({json.dumps(t["values"], sort_keys=True) for t in doc["trials"]}) == 3  # the sampler moved
    best = min(doc["trials"], key=lambda t: t["train_error_m"])
    assert doc["best"]["train_error_m"] == best["train_error_m"] <= doc["given"]["train_error_m"]
    assert doc["held_out"]["given_error_m"] > 0 and doc["held_out"]["best_error_m"] > 0
    tuned = config.load(out / "best.toml")  # --config takes it, and it holds exactly the searched keys
    for key in searched:
        assert tuned.get_key(key) == pytest.approx(doc["best"]["values"][key], rel=0, abs=0)
    assert (out / "search.png").stat().st_size > 1000
    assert "held out (run_circle)" in capsys.readouterr().out

    again = tmp_path / "again"  # seeded TPE: the same command, the same trials
    assert main(argv[:-1] + [str(again)]) == 0
    assert json.loads((again / "results.json").read_text())["trials"] == doc["trials"]


@pytest.mark.parametrize("param, says", [
    ("fusion.weights.ground=0.05:1.0:log", "--param fusion.weights.ground: no such key in config/default.toml"),
    ("fusion.reconstruction_weights.ground=0.05:2e6", "outside its bounds [0, 1e+06] (config/bounds.py)"),
    ("fusion.reconstruction_weights.ground=0:1:log", "a log range needs LOW > 0"),
    ("fusion.reconstruction_weights.ground=1:0.5", "LOW < HIGH"),
    ("fusion.linear_solver=1:2", "--param fusion.linear_solver: not a number"),
    ("fusion.reconstruction_weights.ground", "expected KEY=LOW:HIGH[:log]"),
])
def test_a_bad_param_is_named(param, says):
    with pytest.raises(tune.TuneError, match=None) as err:
        tune.parse_param(param)
    assert says in str(err.value)


def test_best_toml_holds_ints_and_floats_by_table():
    space = [tune.Param("fusion.max_iterations", 5, 50, integer=True), tune.Param("fusion.reconstruction_weights.bone", 0.1, 10)]
    text = tune.best_toml(space, {"fusion.max_iterations": 12.4, "fusion.reconstruction_weights.bone": 0.5}, "a note")
    assert text == "# a note\n[fusion]\nmax_iterations = 12\n\n[fusion.reconstruction_weights]\nbone = 0.5\n"
