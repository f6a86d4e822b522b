"""The suite's fixtures and hooks: ../shared, free loopback ports, and a guard on global state.

The helpers the tests import live in :mod:`tests.support`."""

from __future__ import annotations

import importlib
import os
import threading
from pathlib import Path

import numpy as np
import pytest

# Some libraries edit os.environ on their first import (OpenCV 5 sets LD_LIBRARY_PATH; the MAVLink
# server sets MAVLINK20 for pymavlink; threadpoolctl sets KMP_DUPLICATE_LIB_OK): import them before the global-state guard takes its snapshots.
for _module in ("cv2", "sim_bridge.emulator.mavlink_server", "threadpoolctl"):
    try:
        importlib.import_module(_module)
    except ImportError:
        pass

from service.threads import limit_numeric_threads  # noqa: E402

limit_numeric_threads(1)  # as every entry point does (service/threads.py); also before the snapshots

from tests.support.env import SHARED_DATA, free_tcp_port, free_udp_port  # noqa: E402


def pytest_collection_modifyitems(config, items):
    """Tests marked ``shared_data`` skip with a reason where ../shared/data is absent."""
    if SHARED_DATA.is_dir():
        return
    skip = pytest.mark.skip(reason=f"shared data not found at {SHARED_DATA}")
    for item in items:
        if "shared_data" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def shared_data_dir() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def cmu_dir(shared_data_dir) -> Path:
    return shared_data_dir / "cmu"


@pytest.fixture(scope="session")
def px4_sih_dir(shared_data_dir) -> Path:
    return shared_data_dir / "px4_sih"


@pytest.fixture
def udp_port() -> int:
    return free_udp_port()


@pytest.fixture
def tcp_port() -> int:
    return free_tcp_port()


@pytest.fixture(autouse=True)
def _global_state_unchanged():
    """Tests leave numpy's global RNG, the working directory, the environment and threads as they found them."""
    rng_state = np.random.get_state()
    cwd = os.getcwd()
    env = dict(os.environ)
    threads_before = {t.ident for t in threading.enumerate()}
    yield
    assert os.getcwd() == cwd, "test changed the working directory"
    after = np.random.get_state()
    assert after[0] == rng_state[0] and np.array_equal(after[1], rng_state[1]) and after[2:] == rng_state[2:], (
        "test used numpy's global random state; pass a seeded Generator instead"
    )
    changed = {
        k for k in set(env) | set(os.environ)
        if env.get(k) != os.environ.get(k) and k != "PYTEST_CURRENT_TEST"
    }
    assert not changed, f"test changed environment variables: {sorted(changed)}"
    leftover = [
        t for t in threading.enumerate()
        if t.ident not in threads_before and t.is_alive() and not t.daemon
    ]
    for t in leftover:
        t.join(timeout=2.0)
    still = [t.name for t in leftover if t.is_alive()]
    assert not still, f"test left non-daemon threads running: {still}"
