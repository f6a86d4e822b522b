"""The README's two-process set-up: ``activemocap sim`` and ``activemocap run`` side by side, default still mode.

The subject stands until the daemon's mission says capturing (``sim.still = "until-capture"``), so
however long the take-off, the approach and the calibration orbit take on this machine, the
calibration sees a still subject: the bones must come out human-sized and the capture complete.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys

import numpy as np
import pytest

import config
from core.skeleton import AVERAGE_BONE_LENGTHS_M
from tests.support.env import free_tcp_port, free_udp_port

pytestmark = [pytest.mark.slow, pytest.mark.network]

CAPTURE_FRAMES = 20


def test_sim_and_run_as_two_processes_calibrate_a_still_subject_and_capture(tmp_path):
    zenoh_port, mavlink_port = free_tcp_port(), free_udp_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    run_config = tmp_path / "daemon.toml"
    run_config.write_text(
        f'[zenoh]\nkey_prefix = "test/two"\nconnect = ["{endpoint}"]\n'
        f'[daemon]\nflight_log_dir = "{tmp_path}"\nonline_refit = false\n'
        f'[vehicle]\nconnect_timeout_s = 30.0\n'
        f'[mission]\ncalibration_duration_s = 5.0\ncapture_frames = {CAPTURE_FRAMES}\n')
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    sim = subprocess.Popen([sys.executable, "-m", "activemocap", "sim", "--zenoh", endpoint, "--key-prefix", "test/two",
                            "--mavlink", f"udpout://127.0.0.1:{mavlink_port}"],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        run = subprocess.run([sys.executable, "-m", "activemocap", "run", "--config", str(run_config),
                              "--vehicle", f"udpin://127.0.0.1:{mavlink_port}"],
                             capture_output=True, text=True, env=env, timeout=240)
    finally:
        sim.send_signal(signal.SIGTERM)
        sim_out, _ = sim.communicate(timeout=30)
    log = run.stdout + run.stderr
    assert run.returncode == 0, log[-3000:]
    assert "until test/two/mission says capturing" in sim_out
    assert re.search(rf"mission capturing -> finishing: captured {CAPTURE_FRAMES} frames", log), log[-3000:]
    found = re.search(r"calibration: bone lengths from (\d+) frames: \[([^\]]+)\] m", log)
    assert found, log[-3000:]
    bones = np.array(found.group(2).split(), dtype=float)
    checks = config.load().section("calibration")
    assert bones.shape == (14,) and np.all(bones >= checks["bone_min_m"]) and np.all(bones <= checks["bone_max_m"])
    assert np.abs(bones - AVERAGE_BONE_LENGTHS_M).max() < 0.1  # the stand pose is an average adult's
    assert "refused" not in log
