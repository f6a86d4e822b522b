"""End to end over real loopback sockets: emulator (MAVLink/UDP) + bridge (Zenoh) + the daemon (real MAVSDK, real Zenoh).

While it flies, a hostile peer publishes malformed and oversized samples on the daemon's input keys.
"""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest

from service.daemon.mission import State
from service.daemon.runner import envelope_violations, mean_joint_error
from tests.support.daemon import LoopLag, fly, loopback  # noqa: F401  (fixture)

pytestmark = [pytest.mark.slow, pytest.mark.network]

# Bound on the mean per-joint error at the window's middle frame (the paper's protocol) over the
# capture. The paper's flights (AirSim, the same noise model) measured 0.26-0.44 m for the active
# policy and 0.44-0.81 m for a random one; here the subject walks straight at and past the drone,
# the calibration orbit lasts 5 s, and camera poses come from telemetry interpolated to the frame
# stamps. 0.6 m (inside the paper's random-policy range) is what a working loop must beat; a broken
# camera pose or time base, a lost subject or a diverged window gives metres.
ERROR_BOUND_M = 0.6


def _fuzz_payloads(rng: np.random.Generator) -> list[bytes]:
    from core.messages import MAX_JSON_BYTES

    good = {"schema": "activemocap.observation", "version": 1, "frame_id": 1, "timestamp_s": 1.0}
    return [
        b"",
        b"\xff\xfe not json",
        b"{" * 5000,
        json.dumps({"schema": "activemocap.observation", "version": 99}).encode(),
        json.dumps(dict(good, keypoints_px=[[float("nan")] * 2] * 15), allow_nan=True).encode(),
        json.dumps(dict(good, keypoints_px="x" * 100)).encode(),
        b"[" + b"1," * (MAX_JSON_BYTES // 2) + b"1]",  # oversized
        bytes(rng.integers(0, 256, 2000, dtype=np.uint8)),
    ]


def test_active_capture_end_to_end(loopback, tmp_path):
    from flightmodel.logs import read_log
    from core.zenoh_io import Publisher, close_quietly, open_session

    rng = np.random.default_rng(0)
    payloads = _fuzz_payloads(rng)
    fuzz = {"sent": 0}

    async def hostile(daemon):
        session = open_session(connect=[loopback.zenoh_endpoint], mode="client")
        keys = daemon.inputs.keys
        pubs = [Publisher(session, keys.observation), Publisher(session, keys.frame)]
        try:
            while True:
                await asyncio.sleep(1.0)
                if daemon.mission.state is State.CAPTURING:
                    pubs[fuzz["sent"] % 2].put(payloads[fuzz["sent"] % len(payloads)])
                    fuzz["sent"] += 1
        finally:
            close_quietly(*pubs, session)

    lag = LoopLag()
    result, daemon = fly(loopback, tmp_path, during=hostile, lag=lag, **{"mission.capture_frames": 60})
    assert result.outcome == "completed", "\n".join(f"{t.target.value}: {t.reason}" for t in result.transitions)
    states = [t.target for t in result.transitions]
    for s in (State.ARMING, State.TAKING_OFF, State.CALIBRATING, State.CAPTURING, State.FINISHING, State.DONE):
        assert s in states
    assert result.frames_captured >= 60
    err, n = mean_joint_error(result.decisions, loopback.ground_truth())
    assert n >= 60 and err < ERROR_BOUND_M, f"mean per-joint error {err:.3f} m over {n} frames"
    assert envelope_violations(daemon) == 0
    gaps = daemon.streamer.gaps_s()
    # 150 ms on an idle machine; a loaded one that stalled the whole process adds its stall.
    assert gaps.size > 200 and gaps.max() < 0.150 + lag.max_s, \
        f"largest setpoint gap {gaps.max() * 1e3:.0f} ms, largest loop stall {lag.max_s * 1e3:.0f} ms"
    snap = loopback.command("snapshot")
    assert not snap["armed"] and snap["landed_state"] == 1
    assert fuzz["sent"] >= 3
    counters = result.counters
    # Garbage on the frame key is decoded at once (counted malformed); on the observation key a newer
    # good frame may replace it first (counted dropped). Either way it is counted and never flown on.
    assert counters["frame.malformed"] >= fuzz["sent"] // 2 - 1
    assert counters["observation.malformed"] + counters["observation.dropped"] >= 1
    steps = read_log(daemon.flight_log_path, min_steps=5)
    assert len(steps) >= 30


def test_output_folder_removes_the_folders_it_made_when_nothing_was_written(tmp_path):
    from activemocap.demo import default_out_dir, output_folder

    with output_folder(tmp_path / "a" / "b") as folder:
        assert folder.is_dir()
    assert list(tmp_path.iterdir()) == []  # a flight that wrote nothing (no vehicle) leaves no empty folders
    with output_folder(tmp_path / "a" / "b") as folder:
        (folder / "flight.csv").write_text("x\n")
    assert (tmp_path / "a" / "b" / "flight.csv").is_file()
    first = default_out_dir(tmp_path / "root")
    first.mkdir(parents=True)
    second = default_out_dir(tmp_path / "root")
    assert second != first and second.parent == first.parent and not second.exists()
