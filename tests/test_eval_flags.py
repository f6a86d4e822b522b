"""Both evals take the same flags the same way: --motion, --policies (one set of names), --no-plots, --no-progress, --resume."""

from __future__ import annotations

import pytest

from activemocap.cli import build_parser, main
from activemocap.eval_cli import motion_names


@pytest.mark.parametrize("experiment", ["teleport", "flight"])
def test_motion_takes_commas_spaces_and_repeats_in_both_evals(experiment):
    args = build_parser().parse_args(["eval", experiment, "--motion", "walk,dance", "run_circle", "--motion", "stand",
                                      "--out", "x", "--no-plots", "--no-progress", "--resume"])
    assert motion_names(args.motion) == ["walk", "dance", "run_circle", "stand"]
    assert args.no_plots and args.no_progress and args.resume
    assert motion_names(build_parser().parse_args(["eval", experiment, "--out", "x"]).motion) == ["walk"]


@pytest.mark.parametrize("experiment", ["teleport", "flight"])
def test_the_old_rotation_name_is_refused_with_the_new_ones_in_both_evals(experiment, tmp_path, capsys):
    assert main(["eval", experiment, "--policies", "active,rotation", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "--policies rotation: the policy is now named rotation-cw or rotation-ccw" in err
    assert main(["eval", experiment, "--policies", "actve", "--out", str(tmp_path / "o")]) == 2
    assert "unknown actve (did you mean active?)" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_the_teleport_config_names_are_the_flight_ones(tmp_path, capsys):
    import config
    from activemocap.experiments import flight, teleport

    assert set(config.load().get_key("teleport.policies")) <= set(teleport.POLICIES)
    assert {"active", "random", "rotation-cw", "rotation-ccw", "angle"} <= set(teleport.POLICIES) & set(flight.POLICIES)
    path = tmp_path / "old.toml"
    path.write_text('[teleport]\npolicies = ["rotation"]\n')
    assert main(["eval", "teleport", "--config", str(path), "--out", str(tmp_path / "o")]) == 2
    assert "now named rotation-cw or rotation-ccw" in capsys.readouterr().err
