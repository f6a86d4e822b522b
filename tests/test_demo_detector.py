"""``demo --observations detector``: the loopback renders the human for a detector node on its router.

The node runs from the detector's own environment (``venv-detect``, ``make setup-detect``;
``ACTIVEMOCAP_DETECT_PYTHON`` names another); the test that needs it skips with one line where it is
absent. The whole demo flight (a minute of real time) is the README's ``make demo-detector``.
"""

from __future__ import annotations

import numpy as np
import pytest

from activemocap.detector_link import DetectorProcess, detector_python
from activemocap.loopback import SimProcess, SimSpec
from core.messages import Keys, ObservationMsg
from core.zenoh_io import BlockingSubscription, close_quietly, open_session
from tests.support.env import free_tcp_port, free_udp_port

needs_detector = pytest.mark.skipif(not detector_python().is_file(),
                                    reason=f"no detector environment at {detector_python()} (make setup-detect)")


def test_the_detector_source_is_checked():
    with pytest.raises(ValueError, match="SimSpec.observations: 'camera'"):
        SimSpec(mavlink_port=1, zenoh_port=2, observations="camera")


def test_demo_refuses_the_detector_without_its_environment(monkeypatch, tmp_path, capsys):
    from activemocap.cli import main

    monkeypatch.setenv("ACTIVEMOCAP_DETECT_PYTHON", str(tmp_path / "none" / "python"))
    assert main(["demo", "--observations", "detector", "--out", str(tmp_path / "out")]) == 2
    assert "no detector environment" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.optional
@pytest.mark.slow
@pytest.mark.network
@needs_detector
def test_the_loopback_films_the_human_for_a_detector_node_and_publishes_no_detection_itself():
    spec = SimSpec(mavlink_port=free_udp_port(), zenoh_port=free_tcp_port(), observations="detector",
                   still="fixed", still_s=60.0)
    keys = Keys(spec.key_prefix)
    with SimProcess(spec):
        session = open_session(connect=[f"tcp/127.0.0.1:{spec.zenoh_port}"], mode="client")
        observations = BlockingSubscription(session, keys.observation, ObservationMsg)
        try:
            with pytest.raises(TimeoutError):
                observations.get(1.5)  # frames only: without a detector nobody observes
            node = DetectorProcess(None, endpoint=f"tcp/127.0.0.1:{spec.zenoh_port}", mode="client",
                                   key_prefix=spec.key_prefix)
            try:
                node.wait_ready(90.0)
                got = [observations.get(20.0) for _ in range(4)]
            finally:
                line = node.stop()
        finally:
            close_quietly(observations, session)
    assert {m.source for m in got} == {"mediapipe"}
    assert [m.frame_id for m in got] == sorted({m.frame_id for m in got})
    seen = [m for m in got if np.count_nonzero(m.confidence) >= 10]
    assert seen, "the detector found the rendered human standing 7 m in front of the parked drone in no frame"
    assert line.startswith("detector: stopped:") and "a person found in" in line
