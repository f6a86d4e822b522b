"""The real PX4 SITL (../shared/px4_sitl: PX4 with its SIH quadrotor) for tests.

The ``px4_factory`` / ``px4`` fixtures start ``px4-sih`` on free ports with an instance number
from :data:`PX4_INSTANCES` (1-6: the others belong to other users of this machine) and stop
every PX4 they started whatever happens. Tests that need it are marked ``px4`` and skip with a
one-line reason where ../shared/px4_sitl is missing.
"""

from __future__ import annotations

import pytest

from sim_bridge.px4_sitl import Px4Sitl, Px4SitlError, start_px4
from tests.support.env import SHARED_DIR, free_udp_port

PX4_SITL_DIR = SHARED_DIR / "px4_sitl"
PX4_SIH = PX4_SITL_DIR / "px4-sih"
PX4_INSTANCES = range(1, 7)
"""Instance numbers these tests may use (PX4 binds UDP 14580+i, 18570+i, ... and /tmp/px4_lock-i)."""


def start_test_px4(run_dir, params: dict | None = None) -> Px4Sitl:
    """PX4 on the first instance of :data:`PX4_INSTANCES` that starts, sending to two free UDP ports."""
    if not PX4_SIH.is_file():
        pytest.skip(f"PX4 SITL not found at {PX4_SIH}")
    errors = []
    for instance in PX4_INSTANCES:
        api = free_udp_port()
        gcs = free_udp_port()
        while gcs == api:
            gcs = free_udp_port()
        try:
            return start_px4(PX4_SIH, instance, api, gcs, run_dir / f"px4-{instance}", params)
        except Px4SitlError as exc:
            errors.append(str(exc))
    raise Px4SitlError("no PX4 instance of 1-6 could start:\n" + "\n".join(errors))


@pytest.fixture
def px4_factory(tmp_path):
    """``start(params=None) -> Px4Sitl``; every PX4 started is stopped at teardown, whatever happened."""
    started: list[Px4Sitl] = []

    def start(params: dict | None = None) -> Px4Sitl:
        sitl = start_test_px4(tmp_path / f"run{len(started)}", params)
        started.append(sitl)
        return sitl

    try:
        yield start
    finally:
        for sitl in started:
            sitl.stop()


@pytest.fixture
def px4(px4_factory) -> Px4Sitl:
    """A PX4 SITL with the launcher's test parameters (COM_RC_IN_MODE 4, NAV_DLL_ACT 0)."""
    return px4_factory()
