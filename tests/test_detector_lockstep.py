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
