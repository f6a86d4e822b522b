"""The flight experiment: a tiny run through the CLI (plumbing, outputs, plausible numbers), the tables, the settings."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import config
from activemocap.cli import main
from activemocap.experiments import flight


def _result(motion, policy, seed, error):
    return flight.EpisodeResult(
        motion=motion, policy=policy, seed=seed, mean_error_m=error, errors_m=np.array([error]), frames_captured=1,
        frames_evaluated=1, outcome="completed", drone_m=np.zeros((2, 3)), pelvis_m=np.ones((2, 3)), chosen=("right",),
        sim_time_s=1.0, wall_time_s=1.0)


def test_tiny_experiment_through_the_daemon_writes_results_tables_and_plots(tmp_path, capsys):
    out = tmp_path / "flight"
    # The paper's settings: their fixed sphere keeps the rotation's sideways steps valid (the defaults' framing
    # rule may take them away, and the rotation then steps down).
    rc = main(["eval", "flight", "--motion", "walk", "--policies", "active,rotation-cw", "--seeds", "1",
               "--config", str(config.DEFAULT_PATH.with_name("paper.toml")),
               "--frames", "20", "--out", str(out), "--no-progress", "--record", str(tmp_path / "rec")])
    assert rc == 0
    printed = capsys.readouterr().out
    doc = json.loads((out / "results.json").read_text())
    assert doc["settings"]["frames"] == 20 and doc["settings"]["past_frames"] == 6 and doc["settings"]["future_frames"] == 3
    assert doc["settings"]["radius_m"] == 7.0 and doc["settings"]["top_speed_m_s"] == 4.0 and doc["settings"]["code_version"]
    episodes = {e["policy"]: e for e in doc["episodes"]}
    assert set(episodes) == {"active", "rotation-cw"}
    for e in episodes.values():
        assert e["motion"] == "walk" and e["seed"] == 0
        assert e["frames_captured"] == 20
        # every frame from the k-th on has a full window (k = 6)
        assert e["frames_evaluated"] == 20 - 6 + 1 == len(e["errors_m"])
        assert all(math.isfinite(x) and 0.0 < x < 1.5 for x in e["errors_m"])
        assert 0.0 < e["mean_error_m"] < 0.6
        assert sum(e["chosen_counts"].values()) == 20
        assert 0.0 <= e["camera_position_error_m"] < 0.3  # the daemon's camera for each frame (from telemetry) vs the world's
        drone = np.array(e["trajectory"]["drone_m"])
        pelvis = np.array(e["trajectory"]["pelvis_m"])
        assert drone.shape == pelvis.shape == (20, 3)
        distance = np.linalg.norm(drone - pelvis, axis=1)
        assert np.all((distance > 3.0) & (distance < 12.0))  # inside the daemon's safety shell around the subject
    # the constant rotation keeps turning one way around the subject
    rot = np.array(episodes["rotation-cw"]["trajectory"]["drone_m"]) - np.array(episodes["rotation-cw"]["trajectory"]["pelvis_m"])
    bearing = np.unwrap(np.arctan2(rot[:, 1], rot[:, 0]))
    assert abs(bearing[-1] - bearing[0]) > 0.3
    # ... at its height (sideways candidates keep the elevation; great-circle steps sank ~0.6 m in 20 frames)
    # and at the target radius around the walking subject (the candidates move relative to it)
    rot_pelvis = np.array(episodes["rotation-cw"]["trajectory"]["pelvis_m"])
    start_height_m = 2.0 + rot_pelvis[0, 2]  # the start viewpoint's 2 m altitude above the pelvis (NED down < 0)
    assert np.all(np.abs(-rot[:, 2] - start_height_m) < 0.3)
    assert abs(np.linalg.norm(rot, axis=1).mean() - 7.0) < 0.4
    tables = (out / "tables.md").read_text()
    assert "Ours (Active)" in tables and "Constant rotation (CW)" in tables and "| walk |" in tables
    png = out / "trajectories_walk.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # --record: one MCAP per episode, the daemon's messages and the simulation's truth, announced.
    from mcap.reader import make_reader

    for policy in ("active", "rotation-cw"):
        path = tmp_path / "rec" / f"walk_{policy}_seed0.mcap"
        assert f"wrote {path}" in printed
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        counts = {c.topic: summary.statistics.channel_message_counts[i] for i, c in summary.channels.items()}
        assert counts["activemocap/drone1/fused_pose"] == 20
        assert counts["activemocap/drone1/ground_truth"] >= 20
    assert "Ours (Active)" in printed
    assert not list(out.glob("*.tmp*"))
    again = flight.results_from_json(doc)
    assert [(r.policy, r.mean_error_m) for r in again] == [(e["policy"], e["mean_error_m"]) for e in doc["episodes"]]


def test_unknown_policy_and_bad_motion_are_one_line_errors(tmp_path, capsys):
    assert main(["eval", "flight", "--motion", "walk", "--policies", "active,teleport", "--out", str(tmp_path)]) == 2
    assert "--policies" in capsys.readouterr().err
    assert main(["eval", "flight", "--motion", str(tmp_path / "missing.bvh"), "--out", str(tmp_path)]) == 2
    assert "--motion" in capsys.readouterr().err
    assert not (tmp_path / "results.json").exists()


def test_settings_precedence_argument_over_config_over_default(tmp_path):
    cfg = config.load()
    assert flight.FlightExperimentSettings.from_config(cfg) == flight.FlightExperimentSettings()
    path = tmp_path / "c.toml"
    path.write_text("[flight_experiment]\nframes = 40\nradius_m = 6.0\n")
    user = config.load(path)
    s = flight.FlightExperimentSettings.from_config(user, frames=30)
    assert (s.frames, s.radius_m, s.top_speed_m_s) == (30, 6.0, 4.0)
    with pytest.raises(config.ConfigError, match="flight_experiment.radius_m"):
        flight.FlightExperimentSettings.from_config(user, radius_m=1000.0)
    with pytest.raises(flight.FlightExperimentError, match="frames"):
        flight.FlightExperimentSettings(frames=0)
    with pytest.raises(config.ConfigError, match="flight_experiment.calibration"):
        flight.FlightExperimentSettings.from_config(cfg, calibration="guess")


def _row(text, label):
    return next(line for line in text.splitlines() if line.startswith(f"| {label} |"))


def test_tables_pool_both_rotation_directions_and_total_is_over_motions_and_seeds():
    results = [_result("walk", "active", 0, 0.2), _result("walk", "active", 1, 0.4),
               _result("run", "active", 0, 0.6), _result("run", "active", 1, 0.8),
               _result("walk", "rotation-cw", 0, 0.1), _result("walk", "rotation-ccw", 0, 0.3)]
    summary = flight.summarise(results)
    assert summary["active"]["walk"].mean_m == pytest.approx(0.3) and summary["active"]["walk"].std_m == pytest.approx(0.1)
    assert summary["rotation"]["walk"].mean_m == pytest.approx(0.2) and summary["rotation"]["walk"].n == 2
    text = flight.markdown_table(summary, ["walk", "run"], ["active", "rotation", "random"], "t")
    # Total: the mean over the motions (0.3, 0.7), ± the std over seeds of each seed's mean over them (0.4, 0.6)
    assert _row(text, "Ours (Active)") == "| Ours (Active) | 0.300 ± 0.100 | 0.700 ± 0.100 | 0.500 ± 0.100 |"
    assert "Total: the mean over the 2 motions" in text
    assert "Random" not in text  # no data, no row
    # one seed of two directions, no run: its cell is "–" and it has no Total (a motion missing)
    assert _row(text, "Constant rotation (CW + CCW)") == "| Constant rotation (CW + CCW) | 0.200 ± 0.100 | – | – |"


def test_tables_show_only_the_rows_columns_and_tables_that_ran():
    results = [_result("walk", "active", 0, 0.2), _result("walk", "rotation-cw", 0, 0.1)]
    text = flight.tables_markdown(results, {"frames": 20})
    assert "CW + CCW" not in text and _row(text, "Constant rotation (CW)") == "| Constant rotation (CW) | 0.100 |"
    assert "by direction" not in text and "Ablation" not in text
    assert "Total" not in text and "± 0.000" not in text  # one motion, one seed: no spread nobody measured
    assert "Incomplete" not in text
    both = results + [_result("walk", "rotation-ccw", 0, 0.3), _result("walk", "active-uniform", 0, 0.5)]
    text = flight.tables_markdown(both, {"frames": 20})
    assert "Constant rotation (CW + CCW)" in text and "by direction" in text
    assert _row(text, "Active w/o flight model (uniform)") == "| Active w/o flight model (uniform) | 0.500 |"
    cut = flight.tables_markdown(results, {"episodes_finished": 2, "episodes_planned": 5, "episodes_failed": 1})
    assert "**Incomplete: 2 of 5 episodes** (1 failed; 2 not run: the run was stopped)" in cut


def test_middle_frame_error_skips_partial_windows_and_uses_the_truth_at_the_middle_frame():
    from types import SimpleNamespace

    truth = {i: np.full((15, 3), float(i)) for i in range(20)}

    def decision(n_obs, offset):
        times = np.arange(n_obs + 3) * 0.2 + 0.2 * (10 - n_obs)
        poses = np.stack([truth[int(round(t * 5))] for t in times]) + offset
        fused = SimpleNamespace(current_index=n_obs - 1, middle_index=(n_obs + 3 - 1) // 2, times_s=times, poses_m=poses)
        return SimpleNamespace(fused=fused)

    offset = np.zeros((15, 3))
    offset[:, 0] = 0.1
    errors = flight.middle_frame_errors([decision(3, offset), decision(6, offset)], truth, 5.0, 6)
    assert errors == pytest.approx([0.1])


@pytest.mark.slow
def test_orbit_calibration_episode_flies_the_daemons_calibration_and_captures():
    exp = flight.FlightExperimentSettings(frames=8, calibration="orbit", calibration_s=2.0)
    r = flight.run_episode("walk", "active", 1, exp)
    assert r.outcome == "completed" and r.frames_captured == 8 and r.frames_evaluated == 3
    assert np.all(np.isfinite(r.errors_m)) and 0.0 < r.mean_error_m < 1.0
    assert r.camera_errors.shape == (8, 2) and np.all(r.camera_errors[:, 0] < 0.5)


@pytest.mark.parametrize("args, says", [
    (["--drones", "0"], "--drones"),
    (["--drones", "two"], "--drones"),
    (["--drones", "2", "--policies", "active"], "no policy fits"),
    (["--drones", "1", "--policies", "coordinated"], "no policy fits"),
])
def test_team_sizes_and_policies_that_do_not_fit_are_one_line_errors(tmp_path, capsys, args, says):
    assert main(["eval", "flight", "--motion", "walk", "--out", str(tmp_path), *args]) == 2
    assert says in capsys.readouterr().err


@pytest.mark.slow
def test_a_tiny_team_experiment_reports_the_team_and_its_members(tmp_path, capsys):
    rc = main(["eval", "flight", "--motion", "walk", "--drones", "1,2", "--policies", "active,coordinated",
               "--frames", "12", "--out", str(tmp_path), "--no-plots", "--no-progress"])
    assert rc == 0
    doc = json.loads((tmp_path / "results.json").read_text())
    single, team = doc["episodes"]
    assert "drones" not in single and team["drones"] == 2 and team["policy"] == "coordinated"
    assert team["mean_error_m"] == pytest.approx(np.mean(team["member_errors_m"]))
    assert team["min_separation_m"] >= 3.0 - 0.05 and team["outcome"] == "completed"
    assert set(doc["team_summary"]) == {"active x1", "coordinated x2"} and "team_metric" in doc["settings"]
    assert "Teams: N drones" in (tmp_path / "tables.md").read_text()
    assert [r.drones for r in flight.results_from_json(doc)] == [1, 2]


@pytest.mark.parametrize("drones", [2, 3, 5])
def test_team_start_bearings_are_spread_and_inside_the_config_bounds(drones):
    """Every member's start bearing is a valid ``mission.start_bearing_rad`` (a team of 3 once reached 7.33 rad)."""
    from activemocap.experiments.team_flight import start_bearings_rad

    first = config.load().get_key("mission.start_bearing_rad")
    for policy in ("formation-opposite", "coordinated", "formation-90"):
        b = start_bearings_rad(policy, drones, first)
        assert b[0] == pytest.approx(first) and np.all((b >= -math.pi) & (b < math.pi))
        gaps = np.mod(np.diff(b), 2 * math.pi)
        assert gaps == pytest.approx(math.pi / 2 if policy == "formation-90" else 2 * math.pi / drones)
