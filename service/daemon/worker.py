"""Where the numerical work runs: inline (lockstep) or in a worker process (real time).

The event loop must stream setpoints every 50 ms. Fusion, scoring, calibration and the casadi
refit are long numpy / C++ calls that hold the GIL, so in a thread they would stall the loop;
:class:`ProcessPlanner` runs them in one worker process instead (its state, the fuser and the
policy, lives there). :class:`InlinePlanner` runs the very same functions in the caller's
thread, for lockstep experiments where time only moves in the clock's sleeps.

The worker is one spawned process behind a pipe (not a ``ProcessPoolExecutor``): a request is
pickled straight into the pipe and the event loop wakes on the pipe's file descriptor
(``loop.add_reader``) when the answer is there. The executor's extra hops (a queue feeder thread
and a result-management thread in the daemon's process, each needing the GIL the event loop
holds) cost 3 ms per frame at the median and 10-25 ms in the tail on the shared 2-core machine.

Both offer the same async methods: ``start`` (spawn and warm up), ``calibration_fuse``,
``calibrate``, ``start_capture``, ``step``, ``refit``, and ``close``. Both pin BLAS and torch to
one thread in the process that computes (small factorisations only lose from threading, and on
a busy machine they lose by an order of magnitude).
"""

from __future__ import annotations

import asyncio
import dataclasses
import multiprocessing as mp

import numpy as np

from service.daemon.capture import CapturePipeline, Decision, Kinematics, PipelineSettings, TeamStep, warm_up
from core.skeleton import AVERAGE_BONE_LENGTHS_M, PELVIS
from service.threads import limit_numeric_threads

_STATE: dict = {}

WORKER_NICENESS = 0
"""Default niceness of the worker process (config ``daemon.worker_niceness``). The planner is the
frame-to-setpoint latency path; a nicer worker lost the CPU to every other busy process on a shared
machine (pipeline p99 2.5-4x its median at niceness 5). The event loop needs little CPU and, waking
from its sleeps, is scheduled promptly anyway."""


def _init(policy, flight_params, settings: PipelineSettings, do_warm_up: bool, niceness: int = 0) -> float:
    from service.fusion.fuser import PoseFuser

    if niceness:
        import os

        os.nice(niceness)  # the worker yields the CPU to the event loop that streams the setpoints
    threads = _STATE.get("threads") or limit_numeric_threads(1)  # service/threads.py: one thread is faster here
    _STATE.clear()
    _STATE["threads"] = threads
    _STATE.update(policy=policy, flight_params=flight_params, settings=settings, pipeline=None,
                  calib_fuser=PoseFuser(AVERAGE_BONE_LENGTHS_M, settings.fuser), calib_poses=[])
    if do_warm_up:
        return warm_up(CapturePipeline(AVERAGE_BONE_LENGTHS_M, policy, flight_params, settings))
    return 0.0


def _calibration_fuse(obs) -> np.ndarray | None:
    """Fuse one calibration frame; its fused pose is kept for the stillness check. Returns the pelvis (3,)."""
    fuser = _STATE["calib_fuser"]
    try:
        pose = np.array(fuser.update(obs).current_pose_m)
    except Exception:
        fuser.reset()
        raise
    _STATE["calib_poses"].append(pose)
    return pose[PELVIS]


def _calibrate(observations, checks=None):
    """Fit the calibration frames; with ``checks``, ``(calibration, report)`` judged on the fused poses of
    (at most) the latest ``len(observations)`` frames since the last call, which starts the next attempt afresh."""
    from service.fusion.calibration import calibrate, check_calibration

    fused, _STATE["calib_poses"] = _STATE.get("calib_poses", [])[-len(observations):], []
    calibration = calibrate(observations)
    if checks is None:
        return calibration
    return calibration, check_calibration(calibration, observations, checks, fused_poses_m=fused or None)


def _start_capture(bone_lengths_m, still_pose_m=None) -> str:
    """Build the capture pipeline; with a calibration's still pose, its ground contact too. The sentence saying so."""
    settings, note = _STATE["settings"], ""
    if still_pose_m is not None:
        settings, note = settings.with_calibrated_ground(still_pose_m)
    _STATE["pipeline"] = CapturePipeline(bone_lengths_m, _STATE["policy"], _STATE["flight_params"], settings)
    return note


def _step(obs, kin: Kinematics, flight_params, team: TeamStep | None = None) -> Decision:
    pipeline: CapturePipeline = _STATE["pipeline"]
    pipeline.set_flight_params(flight_params)
    try:
        return pipeline.step(obs, kin) if team is None else pipeline.step(obs, kin, team=team)
    except Exception:
        pipeline.reset()  # a failed window is no warm start for the next frame, its plan no plan for it
        raise


def _refit(params, steps, window_steps: int, holdout_steps: int):
    from flightmodel.online import refit_online

    return refit_online(params, steps, window_steps, holdout_steps)


class InlinePlanner:
    """Runs the worker functions in the calling thread (lockstep: time must not move while it thinks).

    Each one keeps its own state (the fuser, the policy), bound as the worker functions' state for the
    length of each call, so the N daemons of a lockstep team can plan in one process."""

    def __init__(self, policy, flight_params, settings: PipelineSettings, warm_up: bool = False):
        self._state: dict = {}
        self.warm_up_s = self._run(_init, policy, flight_params, settings, warm_up)

    def _run(self, fn, *args):
        global _STATE
        saved, _STATE = _STATE, self._state
        try:
            return fn(*args)
        finally:
            _STATE = saved

    async def start(self) -> None:
        """Nothing to start: the state lives in this process."""

    def aim_pitch_at_subject(self) -> None:
        """The camera has a gimbal aimed at the pelvis: score each candidate with its aimed pitch, not the fixed one."""
        self._state["settings"] = dataclasses.replace(self._state["settings"], fixed_pitch_rad=None)

    async def calibration_fuse(self, obs):
        return self._run(_calibration_fuse, obs)

    async def calibrate(self, observations, checks=None):
        return self._run(_calibrate, observations, checks)

    async def start_capture(self, bone_lengths_m, still_pose_m=None) -> str:
        return self._run(_start_capture, bone_lengths_m, still_pose_m)

    async def step(self, obs, kin, flight_params, team: TeamStep | None = None) -> Decision:
        return self._run(_step, obs, kin, flight_params, team)

    async def refit(self, params, steps, window_steps, holdout_steps):
        return self._run(_refit, params, steps, window_steps, holdout_steps)

    def close(self) -> None:
        """Forget the state and give BLAS and torch their thread counts back."""
        threads = self._state.pop("threads", None)
        if threads is not None:
            threads.restore()
        self._state.clear()


class WorkerDied(RuntimeError):
    """The planner worker process exited or its pipe broke; the message says how."""


def _serve(conn) -> None:
    """The worker process: answer ``(request_id, function, args)`` with ``(request_id, ok, result)`` until ``None``."""
    import gc
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the daemon stops, then closes us
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        request_id, fn, args = request
        try:
            reply = (request_id, True, fn(*args))
        except BaseException as exc:  # noqa: BLE001 - every failure goes back to the caller
            reply = (request_id, False, exc)
        try:
            conn.send(reply)
        except (EOFError, OSError):
            return
        except Exception as exc:  # noqa: BLE001 - an unpicklable result or exception
            conn.send((request_id, False, RuntimeError(f"planner worker: cannot send the result back: {exc!r}")))
        if fn is _init:
            gc.freeze()  # the warmed-up state (torch, caches) is never garbage: keep it out of every later collection


class ProcessPlanner:
    """Runs the worker functions in one spawned worker process (real time: the loop keeps the GIL).

    Calls are serialised (one at a time, like a one-worker pool); a call cancelled while the
    worker computes leaves its answer in the pipe, where the next call recognises it by its
    request id and discards it.
    """

    def __init__(self, policy, flight_params, settings: PipelineSettings, warm_up: bool = True,
                 niceness: int = WORKER_NICENESS):
        self._args = (policy, flight_params, settings, warm_up, int(niceness))
        self._process = None
        self._conn = None
        self._lock: asyncio.Lock | None = None
        self._next_id = 0
        self.warm_up_s = 0.0

    def aim_pitch_at_subject(self) -> None:
        """The camera has a gimbal aimed at the pelvis: score each candidate with its aimed pitch, not the
        fixed one. Call before :meth:`start` (the settings travel to the worker with its start)."""
        if self._process is not None:
            raise RuntimeError("planner worker: aim_pitch_at_subject must be called before start")
        policy, flight_params, settings, warm, niceness = self._args
        self._args = (policy, flight_params, dataclasses.replace(settings, fixed_pitch_rad=None), warm, niceness)

    async def start(self) -> None:
        """Spawn the worker and warm it up (seconds; the event loop keeps running meanwhile)."""
        if self._process is None:
            ctx = mp.get_context("spawn")
            parent, child = ctx.Pipe(duplex=True)
            self._process = ctx.Process(target=_serve, args=(child,), name="activemocap-planner", daemon=True)
            self._process.start()
            child.close()
            self._conn = parent
            self._lock = asyncio.Lock()
            self.warm_up_s = await self._call(_init, *self._args)

    async def _call(self, fn, *args):
        if self._conn is None:
            raise WorkerDied("planner worker: not started or already closed")
        async with self._lock:
            self._next_id += 1
            request_id = self._next_id
            try:
                self._conn.send((request_id, fn, args))
            except (OSError, EOFError) as exc:
                raise WorkerDied(f"planner worker: cannot send the request: {exc}") from None
            while True:
                await self._readable()
                try:
                    reply_id, ok, result = self._conn.recv()
                except (OSError, EOFError):
                    code = self._process.exitcode if self._process is not None else None
                    raise WorkerDied(f"planner worker exited (exit code {code})") from None
                if reply_id == request_id:
                    break  # older ids: answers to cancelled calls
        if not ok:
            raise result
        return result

    async def _readable(self) -> None:
        """Wait until the pipe has data (or hung up) without a thread: the loop watches its file descriptor."""
        if self._conn.poll():
            return
        loop = asyncio.get_running_loop()
        ready = loop.create_future()
        fd = self._conn.fileno()
        loop.add_reader(fd, lambda: ready.done() or ready.set_result(None))
        try:
            await ready
        finally:
            loop.remove_reader(fd)

    async def calibration_fuse(self, obs):
        return await self._call(_calibration_fuse, obs)

    async def calibrate(self, observations, checks=None):
        return await self._call(_calibrate, observations, checks)

    async def start_capture(self, bone_lengths_m, still_pose_m=None) -> str:
        """Build the capture pipeline on the bones (and a calibration's still pose: its ground contact); what it noted."""
        return await self._call(_start_capture, bone_lengths_m, still_pose_m)

    async def step(self, obs, kin, flight_params, team: TeamStep | None = None) -> Decision:
        """One capture step; ``team``: the team's inputs of this step (:class:`~service.daemon.capture.TeamStep`), pickled with it."""
        return await self._call(_step, obs, kin, flight_params, team)

    async def refit(self, params, steps, window_steps, holdout_steps):
        return await self._call(_refit, params, steps, window_steps, holdout_steps)

    def close(self, timeout_s: float = 5.0) -> None:
        """Ask the worker to exit (it finishes the call in progress first), then make sure it did."""
        conn, process = self._conn, self._process
        self._conn = self._process = None
        if conn is not None:
            try:
                conn.send(None)
            except (OSError, EOFError):
                pass
        if process is not None:
            process.join(timeout_s)
            if process.is_alive():
                process.terminate()
                process.join(1.0)
        if conn is not None:
            conn.close()
