"""The README's two-process set-up: ``activemocap sim`` and ``activemocap run`` side by side, default still mode.

The subject stands until the daemon's mission says capturing (``sim.still = "until-capture"``), so
however long the take-off, the approach and the calibration orbit take on this machine, the
calibration sees a still subject: the bones must come out human-sized and the capture complete.
The sim, the one process that knows the truth, scores what the daemon publishes: its figure must be
the demo's metric (``service.daemon.runner.mean_joint_error``) computed here from the same flight's
truth and windows, heard by a third Zenoh session. One flight serves every test of the module.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

import config
from core.messages import FusedPoseMsg, GroundTruthMsg, Keys, WindowMsg
from core.skeleton import AVERAGE_BONE_LENGTHS_M
from core.zenoh_io import close_quietly, open_session, undeclare_quietly
from tests.support.daemon import mean_joint_error_by_hand
from tests.support.env import free_tcp_port, free_udp_port

pytestmark = [pytest.mark.slow, pytest.mark.network]

CAPTURE_FRAMES = 20
PREFIX = "test/two"
GIMBAL_PROBE = "command 512 -> UNSUPPORTED (message 280 not available)"


class _Heard:
    """A third Zenoh session on the sim's router: every ground truth, window and fused pose, as published."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session(connect=[endpoint], mode="client")
        keys = Keys(PREFIX)
        self.samples: dict[type, list[bytes]] = {GroundTruthMsg: [], WindowMsg: [], FusedPoseMsg: []}
        self._lock = threading.Lock()
        self._subscribers = [self.session.declare_subscriber(key, self._keep(cls)) for key, cls in
                             ((keys.ground_truth, GroundTruthMsg), (keys.window, WindowMsg), (keys.fused_pose, FusedPoseMsg))]

    def _keep(self, cls):
        def on_sample(sample) -> None:
            payload = sample.payload.to_bytes()
            with self._lock:
                self.samples[cls].append(payload)
        return on_sample

    def close(self) -> dict[type, list]:
        for sub in self._subscribers:
            undeclare_quietly(sub)
        close_quietly(self.session)
        with self._lock:
            return {cls: [cls.decode(p) for p in payloads] for cls, payloads in self.samples.items()}


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """One sim + run session: the daemon's log, the sim's output and --json, and what a third session heard."""
    tmp_path = tmp_path_factory.mktemp("sim_run")
    zenoh_port, mavlink_port = free_tcp_port(), free_udp_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    run_config = tmp_path / "daemon.toml"
    run_config.write_text(
        f'[zenoh]\nkey_prefix = "{PREFIX}"\nconnect = ["{endpoint}"]\n'
        f'[daemon]\nflight_log_dir = "{tmp_path}"\nonline_refit = false\n'
        f'[vehicle]\nconnect_timeout_s = 30.0\n'
        f'[mission]\ncalibration_duration_s = 5.0\ncapture_frames = {CAPTURE_FRAMES}\n')
    sim_json = tmp_path / "sim.json"
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    sim = subprocess.Popen([sys.executable, "-m", "activemocap", "sim", "--zenoh", endpoint, "--key-prefix", PREFIX,
                            "--mavlink", f"udpout://127.0.0.1:{mavlink_port}", "--json", str(sim_json)],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    heard, lines = None, []
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:  # the router is up once the sim says what it publishes
            line = sim.stdout.readline()
            lines.append(line)
            if not line or "publishing" in line:
                break
        assert lines and "publishing" in lines[-1], "".join(lines)
        heard = _Heard(endpoint)
        run = subprocess.run([sys.executable, "-m", "activemocap", "run", "--config", str(run_config),
                              "--vehicle", f"udpin://127.0.0.1:{mavlink_port}"],
                             capture_output=True, text=True, env=env, timeout=240)
    finally:
        sim.send_signal(signal.SIGTERM)
        rest, _ = sim.communicate(timeout=30)
        messages = heard.close() if heard is not None else {}
    return SimpleNamespace(run=run, log=run.stdout + run.stderr, sim_out="".join(lines) + rest, sim_status=sim.returncode,
                           sim_json=json.loads(sim_json.read_text()) if sim_json.exists() else None, heard=messages)


def test_sim_and_run_as_two_processes_calibrate_a_still_subject_and_capture(flight):
    log = flight.log
    assert flight.run.returncode == 0, log[-3000:]
    assert f"until {PREFIX}/mission says capturing" in flight.sim_out
    assert re.search(rf"mission capturing -> finishing: captured {CAPTURE_FRAMES} frames", log), log[-3000:]
    found = re.search(r"calibration: bone lengths from (\d+) frames: \[([^\]]+)\] m", log)
    assert found, log[-3000:]
    bones = np.array(found.group(2).split(), dtype=float)
    checks = config.load().section("calibration")
    assert bones.shape == (14,) and np.all(bones >= checks["bone_min_m"]) and np.all(bones <= checks["bone_max_m"])
    assert np.abs(bones - AVERAGE_BONE_LENGTHS_M).max() < 0.1  # the stand pose is an average adult's
    assert "refused" not in log


def test_the_sim_reports_the_demos_error_of_what_the_daemon_published(flight):
    """The sim's exit line and --json: a finite middle-frame error over the frames the daemon captured,
    equal to the demo's metric written out by hand over the same flight's truth and windows as a third
    session heard them (``mean_joint_error`` itself is scored by the sim's own code, ``core.accuracy``)."""
    assert flight.run.returncode == 0 and flight.sim_status == 0, flight.sim_out[-3000:]
    report = flight.sim_json
    assert report is not None, flight.sim_out[-3000:]
    assert report["key_prefix"] == PREFIX and report["frames_published"] > CAPTURE_FRAMES
    err, n = report["mean_joint_error_m"], report["frames_evaluated"]
    assert err is not None and math.isfinite(err) and 0.0 < err < 0.15, report  # a 20-frame capture: 0.08 m here
    # Every captured frame's fused pose was scored; a window (one per planned decision) for each of them.
    assert report["frames_evaluated_current_frame"] == CAPTURE_FRAMES, report
    assert CAPTURE_FRAMES - 2 <= n <= CAPTURE_FRAMES and n == report["windows_received"], report
    assert report["windows_without_truth"] == 0 and report["fused_poses_without_truth"] == 0
    assert report["windows_malformed"] == 0 and report["fused_poses_malformed"] == 0
    line = re.search(r"accuracy of the daemon's poses on test/two/window: mean per-joint error ([0-9.]+) m "
                     r"at the window's middle frame over (\d+) decisions", flight.sim_out)
    assert line, flight.sim_out[-3000:]
    assert float(line.group(1)) == pytest.approx(err, abs=5e-4) and int(line.group(2)) == n
    assert re.search(r"test/two: \d+ decisions? scored: mean per-joint error", flight.sim_out)  # the running figure

    truths, windows = flight.heard[GroundTruthMsg], flight.heard[WindowMsg]
    truth = {t.frame_id: (t.timestamp_s, t.joints_m) for t in truths}
    expected, counted = mean_joint_error_by_hand([(w.times_s, w.joints_m, w.current_index) for w in windows], truth)
    assert counted == n and err == pytest.approx(expected, abs=1e-9)
    fused = [([f.timestamp_s], [f.joints_m], 0) for f in flight.heard[FusedPoseMsg]]
    expected_now, counted_now = mean_joint_error_by_hand(fused, truth, frame="current")
    assert counted_now == CAPTURE_FRAMES
    assert report["mean_joint_error_current_frame_m"] == pytest.approx(expected_now, abs=1e-9)


def test_the_emulators_gimbal_probing_is_logged_once_and_counted(flight):
    """Without a gimbal MAVSDK asks for message 280 again and again: one log line, and the count at exit."""
    assert flight.sim_out.count(GIMBAL_PROBE) == 1, [line for line in flight.sim_out.splitlines() if "command 512" in line]
    found = re.search(r"emulator answered command 512 UNSUPPORTED \(message 280 not available\) (\d+) times \(logged once\)",
                      flight.sim_out)
    assert found and int(found.group(1)) > 1, flight.sim_out[-3000:]
    probes = [a for a in flight.sim_json["emulator_unsupported_commands"] if a["command"] == 512]
    assert probes == [{"command": 512, "reason": "message 280 not available", "times": int(found.group(1))}]
