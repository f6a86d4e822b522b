"""A tiny teleport run: plumbing, outputs, the shared ``eval`` group. (The full experiment is not a test.)"""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from activemocap.eval_cli import add_eval_command, eval_group, register
from activemocap.experiments.teleport import run_episode, spearman
from sim_bridge.motion import load_motion


def test_spearman():
    assert spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert spearman([1, 1, 2, 3], [1, 2, 3, 4]) == pytest.approx(np.corrcoef([0.5, 0.5, 2, 3], [0, 1, 2, 3])[0, 1])
    assert spearman([1, 1, 1], [1, 2, 3]) is None


def test_episode_is_deterministic_and_shaped():
    clip = load_motion("walk", rate_hz=5.0, num_frames=6)
    a = run_episode(clip, "rotation-cw", 1)
    b = run_episode(clip, "rotation-cw", 1)
    assert np.array_equal(a.frame_errors_m, b.frame_errors_m)
    assert a.frame_errors_m.shape == (4,) and np.all(np.isfinite(a.frame_errors_m))
    assert np.array_equal(a.evaluated_frames, [1, 2, 3, 4])
    assert np.all(np.diff(a.chosen) % 18 == 1)  # constant clockwise rotation


def test_oracle_is_best_per_decision():
    clip = load_motion("walk", rate_hz=5.0, num_frames=4)
    e = run_episode(clip, "oracle", 0, snapshot_decision=1)
    assert e.candidate_errors_m.shape == (2, 18)
    assert np.allclose(e.frame_errors_m, np.nanmin(e.candidate_errors_m, axis=1))
    assert e.snapshot is not None and len(e.snapshot["uncertainty"]) == 18
    assert e.rank_correlations.size == 2 and np.all(np.abs(e.rank_correlations) <= 1.0)


def test_expected_error_oracle_is_observed_with_the_real_draw():
    clip = load_motion("walk", rate_hz=5.0, num_frames=4)
    real = run_episode(clip, "oracle", 0)
    expected = run_episode(clip, "oracle-expected", 0)
    assert expected.candidate_errors_m.shape == (2, 18)
    # from the same first state it picks by other draws, so it can do no better than the oracle that sees the real one
    assert expected.frame_errors_m[0] >= real.frame_errors_m[0] - 1e-12
    assert not np.allclose(expected.candidate_errors_m, real.candidate_errors_m, equal_nan=True)


def test_cli_tiny_run_writes_outputs(tmp_path):
    from activemocap.cli import main

    out = tmp_path / "tp"
    rc = main(["eval", "teleport", "--motion", "walk", "--frames", "5", "--seeds", "1",
               "--policies", "active,random", "--out", str(out), "--record", str(tmp_path / "rec")])
    assert rc == 0
    doc = json.loads((out / "results.json").read_text())
    assert {e["policy"] for e in doc["episodes"]} == {"active", "random"}
    assert all(len(e["frame_errors_m"]) == 3 for e in doc["episodes"])
    assert doc["settings"]["past_frames"] == 2 and doc["settings"]["num_candidates"] == 18
    table = (out / "tables.md").read_text()
    assert "Ours (Active)" in table and "Random" in table
    assert (out / "trajectories_walk.png").stat().st_size > 1000
    assert not list(out.glob(".*.tmp"))
    # --record: one MCAP per episode that reads back as the episode's messages.
    from service.recording.reader import read_messages

    for policy in ("active", "random"):
        kinds = {}
        for key, msg in read_messages(tmp_path / "rec" / f"walk_{policy}_seed0.mcap"):
            kinds[key.rpartition("/")[2]] = kinds.get(key.rpartition("/")[2], 0) + 1
        assert kinds["observation"] == kinds["ground_truth"] == kinds["fused_pose"] == kinds["vehicle"] == 5
        assert kinds["plan"] == kinds["window"] == 3


def test_cli_rejects_bad_policy(tmp_path, capsys):
    from activemocap.cli import main

    assert main(["eval", "teleport", "--policies", "active,greedy", "--out", str(tmp_path)]) == 2
    assert "--policies" in capsys.readouterr().err


def test_eval_group_is_shared_between_modules():
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    register(sub)
    flight = add_eval_command(sub, "flight", help="stand-in for another module's experiment")
    flight.set_defaults(func=lambda args: 7)
    assert eval_group(sub) is eval_group(sub)
    args = parser.parse_args(["eval", "flight"])
    assert args.func(args) == 7
    args = parser.parse_args(["eval", "teleport", "--out", "x"])
    assert args.experiment == "teleport"


def test_eval_group_joins_an_eval_parser_created_elsewhere():
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    other = sub.add_parser("eval").add_subparsers(dest="eval_command")
    other.add_parser("flight").set_defaults(func=lambda args: 5)
    register(sub)
    assert eval_group(sub) is other
    assert parser.parse_args(["eval", "teleport", "--out", "x"]).func.__name__ == "_teleport"
