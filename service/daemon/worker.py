"""Where the numerical work runs: inline (lockstep) or in a worker process (real time).

The event loop must stream setpoints every 50 ms. Fusion, scoring, calibration and the casadi
refit are long numpy / C++ calls that hold the GIL, so in a thread they would stall the loop;
:class:`ProcessPlanner` runs them in one worker process instead (its state, the fuser and the
policy, lives there). :class:`InlinePlanner` runs the very same functions in the caller's
thread, for lockstep experiments where time only moves in the clock's sleeps.

Both offer the same async methods: ``start`` (spawn and warm up), ``calibration_fuse``,
``calibrate``, ``start_capture``, ``step``, ``refit``, and ``close``. Both pin BLAS and torch to
one thread in the process that computes (small factorisations only lose from threading, and on
a busy machine they lose by an order of magnitude).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import multiprocessing as mp

import numpy as np
from threadpoolctl import threadpool_limits

from service.daemon.capture import CapturePipeline, Decision, Kinematics, PipelineSettings, warm_up
from service.skeleton import AVERAGE_BONE_LENGTHS_M, PELVIS

_STATE: dict = {}

WORKER_NICENESS = 5
"""The worker process runs this much nicer than the daemon, so a busy CPU delays planning, not setpoints."""


def _single_thread_blas():
    """Limit BLAS (numpy) to one thread; returns the limiter (its ``restore_original_limits()`` undoes it)."""
    return threadpool_limits(limits=1)


def _single_thread_torch() -> int | None:
    """Pin torch to one intra-op thread (the scorer's small factorisations only lose from threading,
    and badly so on a busy machine); returns the previous count, or None when torch is absent."""
    try:
        import torch
    except ImportError:
        return None
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    return previous


def _init(policy, flight_params, settings: PipelineSettings, do_warm_up: bool, niceness: int = 0) -> float:
    from service.fusion.fuser import PoseFuser

    if niceness:
        import os

        os.nice(niceness)  # the worker yields the CPU to the event loop that streams the setpoints
    _single_thread_torch()
    if "blas" not in _STATE:
        _STATE["blas"] = _single_thread_blas()
    blas = _STATE.get("blas")
    _STATE.clear()
    if blas is not None:
        _STATE["blas"] = blas
    _STATE.update(policy=policy, flight_params=flight_params, settings=settings, pipeline=None,
                  calib_fuser=PoseFuser(AVERAGE_BONE_LENGTHS_M, settings.fuser))
    if do_warm_up:
        return warm_up(CapturePipeline(AVERAGE_BONE_LENGTHS_M, policy, flight_params, settings))
    return 0.0


def _calibration_fuse(obs) -> np.ndarray | None:
    fuser = _STATE["calib_fuser"]
    try:
        return np.array(fuser.update(obs).current_pose_m[PELVIS])
    except Exception:
        fuser.reset()
        raise


def _calibrate(observations):
    from service.fusion.calibration import calibrate

    return calibrate(observations)


def _start_capture(bone_lengths_m) -> None:
    _STATE["pipeline"] = CapturePipeline(bone_lengths_m, _STATE["policy"], _STATE["flight_params"], _STATE["settings"])


def _step(obs, kin: Kinematics, flight_params) -> Decision:
    pipeline: CapturePipeline = _STATE["pipeline"]
    pipeline.set_flight_params(flight_params)
    try:
        return pipeline.step(obs, kin)
    except Exception:
        pipeline.fuser.reset()  # a failed window is no warm start for the next frame
        raise


def _refit(params, steps, window_steps: int, holdout_steps: int):
    from flightmodel.online import refit_online

    return refit_online(params, steps, window_steps, holdout_steps)


class InlinePlanner:
    """Runs the worker functions in the calling thread (lockstep: time must not move while it thinks)."""

    def __init__(self, policy, flight_params, settings: PipelineSettings, warm_up: bool = False):
        self._torch_threads = _single_thread_torch()
        self.warm_up_s = _init(policy, flight_params, settings, warm_up)

    async def start(self) -> None:
        """Nothing to start: the state lives in this process."""

    async def calibration_fuse(self, obs):
        return _calibration_fuse(obs)

    async def calibrate(self, observations):
        return _calibrate(observations)

    async def start_capture(self, bone_lengths_m) -> None:
        _start_capture(bone_lengths_m)

    async def step(self, obs, kin, flight_params) -> Decision:
        return _step(obs, kin, flight_params)

    async def refit(self, params, steps, window_steps, holdout_steps):
        return _refit(params, steps, window_steps, holdout_steps)

    def close(self) -> None:
        """Forget the state and give torch its thread count back."""
        blas = _STATE.pop("blas", None)
        if blas is not None:
            blas.restore_original_limits()
        _STATE.clear()
        if self._torch_threads is not None:
            import torch

            torch.set_num_threads(self._torch_threads)
            self._torch_threads = None


class ProcessPlanner:
    """Runs the worker functions in one spawned worker process (real time: the loop keeps the GIL)."""

    def __init__(self, policy, flight_params, settings: PipelineSettings, warm_up: bool = True):
        self._args = (policy, flight_params, settings, warm_up, WORKER_NICENESS)
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        self.warm_up_s = 0.0

    async def start(self) -> None:
        """Spawn the worker and warm it up (seconds; the event loop keeps running meanwhile)."""
        if self._pool is None:
            self._pool = concurrent.futures.ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"))
            self.warm_up_s = await self._call(_init, *self._args)

    async def _call(self, fn, *args):
        return await asyncio.get_running_loop().run_in_executor(self._pool, fn, *args)

    async def calibration_fuse(self, obs):
        return await self._call(_calibration_fuse, obs)

    async def calibrate(self, observations):
        return await self._call(_calibrate, observations)

    async def start_capture(self, bone_lengths_m) -> None:
        await self._call(_start_capture, bone_lengths_m)

    async def step(self, obs, kin, flight_params) -> Decision:
        return await self._call(_step, obs, kin, flight_params)

    async def refit(self, params, steps, window_steps, holdout_steps):
        return await self._call(_refit, params, steps, window_steps, holdout_steps)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
