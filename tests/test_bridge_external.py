"""The external-vehicle pose reader against a pymavlink sender on loopback."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from sim_bridge.external import ExternalVehicle, ExternalVehicleError, pymavlink_address

pytestmark = pytest.mark.network

# Imported at collection: pymavlink writes MAVLINK_DIALECT into os.environ on first import.
mavutil = pytest.importorskip("pymavlink.mavutil")


def test_address_forms():
    assert pymavlink_address("udpin://0.0.0.0:14550") == "udpin:0.0.0.0:14550"
    assert pymavlink_address("udpin:127.0.0.1:9000") == "udpin:127.0.0.1:9000"
    assert pymavlink_address("udp://127.0.0.1:9000") == "udpin:127.0.0.1:9000"
    for bad in ("serial:/dev/ttyACM0", "udpin://host", "udpin://h:99999", "", None):
        with pytest.raises(ExternalVehicleError, match="external_mavlink"):
            pymavlink_address(bad)


def _wait(pred, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def test_reads_local_position_and_attitude(udp_port):
    with ExternalVehicle(f"udpin://127.0.0.1:{udp_port}") as reader:
        sender = mavutil.mavlink_connection(f"udpout:127.0.0.1:{udp_port}", source_system=1, source_component=1)
        other = mavutil.mavlink_connection(f"udpout:127.0.0.1:{udp_port}", source_system=7, source_component=1)
        try:
            assert reader.latest_pose() is None
            sender.mav.local_position_ned_send(1000, 1.0, 2.0, -3.0, 0.5, 0.0, -0.1)
            assert _wait(lambda: reader.received["LOCAL_POSITION_NED"] == 1)
            assert reader.latest_pose() is None  # no attitude yet
            sender.mav.attitude_send(1000, 0.01, -0.02, 1.25, 0.0, 0.0, 0.0)
            assert _wait(lambda: reader.latest_pose() is not None)
            pose = reader.latest_pose()
            assert np.allclose(pose.position_m, [1.0, 2.0, -3.0]) and np.allclose(pose.velocity_m_s, [0.5, 0.0, -0.1], atol=1e-6)
            assert pose.yaw_rad == pytest.approx(1.25, abs=1e-6)
            assert abs(pose.time_s - time.time()) < 5.0
            # Another system and non-finite values are ignored; later messages replace the pose.
            other.mav.local_position_ned_send(1100, 50.0, 50.0, -50.0, 0.0, 0.0, 0.0)
            sender.mav.local_position_ned_send(1100, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0)
            sender.mav.local_position_ned_send(1200, 4.0, 5.0, -6.0, 0.0, 0.0, 0.0)
            assert _wait(lambda: reader.received["LOCAL_POSITION_NED"] == 2)
            assert _wait(lambda: reader.rejected == 1)
            assert np.allclose(reader.latest_pose().position_m, [4.0, 5.0, -6.0])
            assert reader.last_boot_ms == 1200
        finally:
            sender.close()
            other.close()
    assert reader._thread is None
