"""The [detector] config: choices and bounds, and argument > config > default for the backend options."""

from __future__ import annotations

import pytest

import config
from activemocap.cli import CliError
from perception.cli import backend_options, build_detector


def test_defaults_describe_the_offline_mediapipe_backend():
    cfg = config.load()
    assert cfg.get_key("detector.backend") == "mediapipe" and cfg.get_key("detector.lift") == "backend"
    assert backend_options(cfg, "mediapipe") == {
        "model_complexity": 1, "static_image_mode": False, "smooth_landmarks": True,
        "min_detection_confidence": 0.5, "min_tracking_confidence": 0.5, "threads": 1,
    }


@pytest.mark.parametrize("key, value", [
    ("detector.mediapipe.model_complexity", 2),
    ("detector.backend", "openpose"),
    ("detector.onnx.output", "regression"),
    ("detector.onnx.box_padding", 0.5),
    ("detector.mediapipe.min_detection_confidence", 1.5),
    ("detector.mediapipe.threads", 0),
    ("detector.lift", "magic"),
])
def test_bad_values_are_refused_with_the_key_named(key, value):
    with pytest.raises(config.ConfigError, match=key.replace(".", r"\.")):
        config.load(overrides={key: value})


def test_model_path_argument_over_config_file(tmp_path):
    path = tmp_path / "user.toml"
    path.write_text('[detector.onnx]\nmodel_path = "from-config.onnx"\ninput_size_wh = [288, 384]\n')
    cfg = config.load(path)
    assert backend_options(cfg, "onnx")["model_path"] == "from-config.onnx"
    options = backend_options(cfg, "onnx", "from-argument.onnx")
    assert options["model_path"] == "from-argument.onnx" and options["input_size_wh"] == (288, 384)
    with pytest.raises(CliError, match="no weights ship"):
        backend_options(config.load(), "onnx")


def test_lift_onnx_needs_a_model():
    with pytest.raises(CliError, match="--lift-model"):
        build_detector(config.load(), "onnx", "model.onnx", lift="onnx")
