"""The detector in the loop: ``eval flight --observations detector`` and its :class:`DetectorLink`.

The lockstep tests start the detector node from the detector's own environment
(``venv-detect/bin/python``, made by ``make setup-detect``; ``ACTIVEMOCAP_DETECT_PYTHON`` names
another) as a child process over Zenoh on loopback; they skip with one line where it is absent.
"""

from __future__ import annotations

import numpy as np
import pytest

import config
from activemocap.detector_link import DetectorLink, DetectorLinkError, detector_python, detector_toml
from activemocap.experiments import flight

HAVE_DETECTOR = detector_python().is_file()
needs_detector = pytest.mark.skipif(not HAVE_DETECTOR, reason=f"no detector environment at {detector_python()} (make setup-detect)")


def test_the_node_config_holds_the_detector_table_and_loads(tmp_path):
    cfg = config.load().with_overrides({"detector.mediapipe.min_tracking_confidence": 0.3, "detector.lift": "none"})
    path = tmp_path / "detector.toml"
    path.write_text(detector_toml(cfg.section("detector")))
    back = config.load(path)
    assert back.section("detector") == cfg.section("detector")
    assert back.get_key("detector.mediapipe.min_tracking_confidence") == 0.3


def test_a_missing_detector_environment_is_named(tmp_path):
    missing = tmp_path / "no-venv" / "bin" / "python"
    with pytest.raises(DetectorLinkError, match="no interpreter at .*no-venv"):
        DetectorLink(missing)


def test_the_observation_source_is_checked():
    assert flight.FlightExperimentSettings().observations == "simulated"
    with pytest.raises(flight.FlightExperimentError, match="flight_experiment.observations"):
        flight.FlightExperimentSettings(observations="camera")
    with pytest.raises(config.ConfigError, match="flight_experiment.observations"):
        config.load().with_overrides({"flight_experiment.observations": "camera"})


def test_eval_flight_refuses_the_detector_without_its_environment(monkeypatch, tmp_path, capsys):
    from activemocap.cli import main

    monkeypatch.setenv("ACTIVEMOCAP_DETECT_PYTHON", str(tmp_path / "none" / "python"))
    code = main(["eval", "flight", "--observations", "detector", "--frames", "3", "--policies", "active",
                 "--out", str(tmp_path / "out"), "--no-progress"])
    assert code == 2
    assert "no detector environment" in capsys.readouterr().err


def _episode(seed: int):
    exp = flight.FlightExperimentSettings(frames=8, observations="detector")
    return flight.run_episode("walk", "active", seed, exp, config.load())


@pytest.mark.optional
@pytest.mark.slow
@needs_detector
def test_the_detector_in_the_loop_is_reproducible_bit_for_bit():
    first, second = _episode(3), _episode(3)
    assert first.counters["detector.frames"] > 0
    assert first.counters["detector.found"] >= first.frames_captured  # it sees the subject while capturing
    assert first.errors_m.size > 0 and np.all(np.isfinite(first.errors_m))
    np.testing.assert_array_equal(first.errors_m, second.errors_m)
    np.testing.assert_array_equal(first.drone_m, second.drone_m)
    assert first.chosen == second.chosen
    assert first.counters == second.counters


def test_sim_observations_detector_renders_the_human_and_publishes_no_simulated_detection():
    from core.arguments import CliError
    from sim_bridge.cli import observation_settings

    assert observation_settings("detector", None, None) == ("human", False)
    assert observation_settings("detector", "", True) == ("human", False)
    assert observation_settings("simulated", "capsule", None) == ("capsule", None)
    assert observation_settings(None, None, False) == (None, False)
    with pytest.raises(CliError, match="--render human"):
        observation_settings("detector", "capsule", None)


@pytest.mark.optional
@pytest.mark.slow
@pytest.mark.network
@needs_detector
def test_sim_frames_reach_the_daemon_key_only_through_the_detector_node():
    import os
    import signal
    import subprocess
    import sys

    from activemocap.detector_link import REPO_ROOT, free_tcp_port
    from core.messages import Keys, ObservationMsg
    from core.zenoh_io import BlockingSubscription, close_quietly, open_session

    endpoint, keys = f"tcp/127.0.0.1:{free_tcp_port()}", Keys("test/simdetect")
    sim = subprocess.Popen([sys.executable, "-m", "activemocap", "sim", "--observations", "detector", "--motion", "stand",
                            "--still", "fixed", "--rate-hz", "5", "--zenoh", endpoint, "--mavlink", f"udpout://127.0.0.1:{free_tcp_port()}",
                            "--key-prefix", keys.prefix], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    node = subprocess.Popen([str(detector_python()), "-m", "perception", "detect", "--zenoh", endpoint, "--key-prefix", keys.prefix],
                            cwd=REPO_ROOT, env=dict(os.environ, PYTHONPATH=str(REPO_ROOT)),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    session = None
    try:
        session = open_session(connect=[endpoint], gossip=False)
        with BlockingSubscription(session, keys.observation, ObservationMsg) as sub:
            got = [sub.get(timeout_s=60.0) for _ in range(3)]
    finally:
        close_quietly(session)
        for proc in (node, sim):
            proc.send_signal(signal.SIGTERM)
        for proc in (node, sim):
            try:
                proc.communicate(timeout=20.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
    assert {m.source for m in got} == {"mediapipe"}  # none of the bridge's own
    assert all(m.camera is not None and m.intrinsics is not None for m in got)
    assert [m.frame_id for m in got] == sorted(m.frame_id for m in got)


def test_the_loop_benchmark_says_when_it_has_no_detector(monkeypatch, tmp_path, capsys):
    import json

    from tests.support.benchmarks import load_benchmark

    monkeypatch.setenv("ACTIVEMOCAP_DETECT_PYTHON", str(tmp_path / "none" / "python"))
    assert load_benchmark("detect_loop").main([]) == 0
    assert "no detector environment" in json.loads(capsys.readouterr().out)["skipped"]


def test_eval_teleport_with_the_detector_refuses_the_oracles_and_a_missing_environment(monkeypatch, tmp_path, capsys):
    from activemocap.cli import main

    out = tmp_path / "out"
    if HAVE_DETECTOR:
        assert main(["eval", "teleport", "--observations", "detector", "--policies", "active,oracle", "--frames", "6",
                     "--seeds", "1", "--out", str(out), "--no-progress", "--no-plots"]) == 2
        assert "oracle film every candidate" in capsys.readouterr().err
    monkeypatch.setenv("ACTIVEMOCAP_DETECT_PYTHON", str(tmp_path / "none" / "python"))
    assert main(["eval", "teleport", "--observations", "detector", "--policies", "active", "--frames", "6",
                 "--out", str(out), "--no-progress"]) == 2
    assert "no detector environment" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(ValueError, match="teleport.observations"):
        from activemocap.experiments.teleport import TeleportSettings

        TeleportSettings(observations="camera")


@pytest.mark.optional
@pytest.mark.slow
@needs_detector
def test_the_teleport_experiment_films_with_the_detector_reproducibly():
    from activemocap.eval_cli import teleport_settings
    from activemocap.experiments import teleport
    from sim_bridge.motion import load_motion

    cfg = config.load().with_overrides({"teleport.observations": "detector"})
    settings = teleport_settings(cfg)
    clip = load_motion("walk", rate_hz=5.0, num_frames=8)
    first, second = (teleport.run_episode(clip, "active", 1, settings) for _ in range(2))
    simulated = teleport.run_episode(clip, "active", 1, teleport_settings(config.load()))
    assert first.frame_errors_m.size > 0 and np.all(np.isfinite(first.frame_errors_m))
    np.testing.assert_array_equal(first.frame_errors_m, second.frame_errors_m)
    np.testing.assert_array_equal(first.chosen, second.chosen)
    assert not np.array_equal(first.frame_errors_m, simulated.frame_errors_m)  # the detector's, not the simulation's
    assert first.frame_errors_m.mean() < 0.5  # it found the person: a lost one would be metres off
