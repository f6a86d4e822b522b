"""Helpers for the daemon's loopback tests: the SITL loopback process and one real-time flight against it."""

from __future__ import annotations

import asyncio

import mavsdk.asyncio  # noqa: F401  (sets LD_LIBRARY_PATH on import: import it before any test runs)
import numpy as np
import pytest

import config
import sim_bridge.emulator.mavlink_server  # noqa: F401  (sets MAVLINK20 on import)
from activemocap.lockstep import with_side_task
from activemocap.loopback import SimProcess, SimSpec
from service.daemon.runner import run_async
from service.daemon.settings import DaemonSettings


def free_ports() -> tuple[int, int]:
    from tests.support.env import free_tcp_port, free_udp_port

    return free_udp_port(), free_tcp_port()


@pytest.fixture
def loopback():
    """The emulator + bridge child process on free loopback ports (stopped at teardown)."""
    mav, zen = free_ports()
    sim = SimProcess(SimSpec(mavlink_port=mav, zenoh_port=zen, still_s=30.0)).start()
    try:
        yield sim
    finally:
        sim.stop()


def loopback_settings(tmp_path, **overrides):
    """The config and settings of the loopback flights (5 s calibration, no online refit), without the links."""
    base = {"daemon.flight_log_dir": str(tmp_path), "mission.calibration_duration_s": 5.0, "daemon.online_refit": False}
    base.update(overrides)
    cfg = config.load(overrides=base)
    return cfg, DaemonSettings.from_config(cfg)


def loopback_config(sim: SimProcess, tmp_path, **overrides):
    links = {"vehicle.connection_url": sim.mavlink_url, "vehicle.connect_timeout_s": 20.0,
             "zenoh.connect": [sim.zenoh_endpoint], "zenoh.mode": "peer"}
    return loopback_settings(tmp_path, **{**links, **overrides})


class LoopLag:
    """The worst scheduling delay the flight's event loop suffered, seconds: how late a 10 ms sleeper woke.

    A real-time assertion (a setpoint gap, a failsafe's reaction time) is made against its bound plus
    this: a machine that starved the whole process for 300 ms delays everything by 300 ms, which is the
    machine's doing; a stream that stalls on its own, with the loop free, still fails.
    """

    PERIOD_S = 0.01

    def __init__(self) -> None:
        self.max_s = 0.0

    async def watch(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            t = loop.time()
            await asyncio.sleep(self.PERIOD_S)
            self.max_s = max(self.max_s, loop.time() - t - self.PERIOD_S)


def fly(sim: SimProcess, tmp_path, during=None, timeout_s: float = 150.0, lag: LoopLag | None = None, **overrides):
    """One real-time flight (real MAVSDK, real Zenoh); ``during(daemon)`` runs alongside, and ``lag``
    (a :class:`LoopLag`) measures the event loop's stalls. Returns (result, daemon)."""
    cfg, settings = loopback_config(sim, tmp_path, **overrides)
    return fly_settings(cfg, settings, during=during, timeout_s=timeout_s, lag=lag)


def fly_settings(cfg, settings, during=None, timeout_s: float = 150.0, lag: LoopLag | None = None):
    """:func:`fly` with a config already made (e.g. loaded from a user's TOML file, as ``activemocap run`` does)."""
    holder = {}

    async def main():
        watcher = asyncio.create_task(lag.watch()) if lag is not None else None
        run = asyncio.create_task(run_async(cfg, settings, keep_decisions=True, install_signals=False,
                                            on_daemon=lambda d: holder.setdefault("d", d)))
        while "d" not in holder and not run.done():
            await asyncio.sleep(0.01)
        extra = asyncio.create_task(during(holder["d"])) if during is not None and "d" in holder else None

        async def run_to_end():
            done, _ = await asyncio.wait({run}, timeout=timeout_s)
            if not done:
                holder["d"].request_stop("test timeout")
                await asyncio.wait_for(run, 60.0)
            return await run

        try:
            return await with_side_task(run_to_end, extra)
        finally:
            if watcher is not None:
                watcher.cancel()

    result = asyncio.run(main())
    return result, holder["d"]


async def wait_until(predicate, timeout_s: float, what: str, period_s: float = 0.05) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not predicate():
        if loop.time() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(period_s)


def mean_joint_error_by_hand(windows, truth: dict, frame: str = "middle") -> tuple[float | None, int]:
    """The demo's metric written out without :mod:`core.accuracy`, to check it and the sim against:
    ``windows``: (times_s (F,), joints_m (F, 15, 3), current_index) per decision; ``truth``:
    {frame_id: (timestamp_s, joints (15, 3))}. The middle window frame (or the current one while the
    middle is a forecast) matched to the truth by its time to the microsecond; mean over the joints of
    the distance, mean over the decisions; with ``frame="current"`` the current frame."""
    by_time = {round(float(t), 6): np.asarray(j, dtype=float) for t, j in truth.values()}
    errors = []
    for times, joints, current in windows:
        middle = (len(times) - 1) // 2
        index = current if frame == "current" or middle > current else middle
        true = by_time.get(round(float(times[index]), 6))
        if true is not None:
            errors.append(float(np.mean(np.linalg.norm(np.asarray(joints, dtype=float)[index] - true, axis=-1))))
    return (float(np.mean(errors)) if errors else None), len(errors)
