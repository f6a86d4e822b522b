"""``activemocap sim`` end to end: a subprocess with the emulator and the bridge, observed over real Zenoh, stopped by SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from tests.support.env import free_tcp_port, free_udp_port
from core.messages import GroundTruthMsg, Keys, ObservationMsg
from core.zenoh_io import BlockingSubscription, close_quietly, open_session

pytestmark = pytest.mark.network

# Imported at collection: pymavlink writes MAVLINK_DIALECT into os.environ on first import.
mavutil = pytest.importorskip("pymavlink.mavutil")


def test_sim_command_serves_zenoh_until_sigterm():
    zenoh_port, mavlink_port = free_tcp_port(), free_udp_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    cmd = [sys.executable, "-m", "activemocap", "sim", "--motion", "stand", "--still-s", "1",
           "--rate-hz", "10", "--zenoh", endpoint, "--mavlink", f"udpout://127.0.0.1:{mavlink_port}",
           "--key-prefix", "test/cli"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ))
    session = None
    try:
        session = open_session(connect=[endpoint])  # a peer keeps retrying until the router listens
        keys = Keys("test/cli")
        with BlockingSubscription(session, keys.observation, ObservationMsg) as obs_sub, \
                BlockingSubscription(session, keys.ground_truth, GroundTruthMsg) as gt_sub:
            observations = [obs_sub.get(timeout_s=20.0) for _ in range(5)]
            truth = gt_sub.get(timeout_s=5.0)
        ids = [m.frame_id for m in observations]
        assert ids == sorted(ids) and len(set(ids)) == 5
        assert all(m.source == "sim_bridge" and m.camera is not None for m in observations)
        # The emulated vehicle sits on the ground at home; the camera is where it is.
        assert np.allclose(truth.vehicle_position_m, [0.0, 0.0, 0.0], atol=0.05)
        assert np.allclose(truth.camera.position_m, truth.vehicle_position_m)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20.0)
    finally:
        close_quietly(session)
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert f"udpout://127.0.0.1:{mavlink_port}" in out and f"udpin://0.0.0.0:{mavlink_port}" in out
    assert endpoint in out and "test/cli/observation" in out
    assert "stopped after" in out


def test_sim_command_rejects_bad_input(capsys):
    from activemocap.cli import main

    assert main(["sim", "--motion", "no_such_motion", "--frames", "1"]) == 2
    assert "no_such_motion" in capsys.readouterr().err
    assert main(["sim", "--rate-hz", "0", "--frames", "1"]) == 2
    assert "sim.rate_hz" in capsys.readouterr().err


def test_sim_command_with_an_external_vehicle(capsys, tcp_port, udp_port):
    """``--vehicle external``: the bridge films from poses a (pymavlink) autopilot sends to its ground-station port."""
    import threading

    from activemocap.cli import main

    stop = threading.Event()

    def autopilot():
        link = mavutil.mavlink_connection(f"udpout:127.0.0.1:{udp_port}", source_system=1, source_component=1)
        k = 0
        while not stop.is_set():
            link.mav.local_position_ned_send(k * 50, 1.0, 2.0, -4.0, 0.0, 0.0, 0.0)
            link.mav.attitude_send(k * 50, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0)
            k += 1
            stop.wait(0.05)
        link.close()

    sender = threading.Thread(target=autopilot)
    sender.start()
    try:
        rc = main(["sim", "--vehicle", "external", "--mavlink", f"udpin://127.0.0.1:{udp_port}", "--motion", "stand",
                   "--still-s", "0", "--rate-hz", "20", "--frames", "3", "--zenoh", f"tcp/127.0.0.1:{tcp_port}"])
    finally:
        stop.set()
        sender.join()
    out = capsys.readouterr().out
    assert rc == 0
    assert f"reading the external vehicle's pose from udpin://127.0.0.1:{udp_port}" in out
    assert "3 frames published" in out
