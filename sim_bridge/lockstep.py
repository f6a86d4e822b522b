"""Clocks, and the lockstep driver that advances the world and an in-process vehicle by fixed steps.

Two clocks share one small protocol, so the daemon's loop runs unchanged on either:

* :class:`RealClock`: UNIX time (``time.time()``, so processes on one machine agree);
  ``sleep_until`` really sleeps. The bridge and the daemon use it against the UDP emulator or PX4.
* :class:`LockstepClock`: the simulated time of a :class:`LockstepSim`; ``sleep_until(t)``
  steps the vehicle dynamics and the world to ``t`` at once, with no sockets, so an episode runs
  as fast as the CPU allows. It is meant for one driving loop (the flight experiment's): each
  ``sleep_until`` moves time forward, never back.

:class:`LockstepSim` owns the episode time (0 at its start, the start of the still phase) and
captures a frame whenever the time reaches a multiple of ``1 / rate_hz``: the vehicle is stepped
exactly to the frame's instant, then :meth:`sim_bridge.world.World.capture` runs. Captures go to
a queue (:meth:`LockstepSim.pop_captures`) and to any callback registered with ``on_capture``.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import Callable
from typing import Protocol

import numpy as np

from sim_bridge.world import Capture, VehiclePose, World, WorldError


class Clock(Protocol):
    """Time for the loops that must run in real time or in lockstep: seconds, monotone."""

    def now_s(self) -> float:
        """The current time, seconds."""

    async def sleep_until(self, t_s: float) -> None:
        """Return once ``now_s() >= t_s`` (at once if it already is)."""


class RealClock:
    """Wall-clock time: ``now_s`` is ``time.time()`` (UNIX seconds); sleeping is real."""

    def now_s(self) -> float:
        return time.time()

    async def sleep_until(self, t_s: float) -> None:
        # Always yields, even when late, so other tasks (Zenoh consumers) run between frames.
        await asyncio.sleep(max(0.0, t_s - time.time()))

    def wait_until(self, t_s: float, stop=None) -> bool:
        """Blocking variant for threads; returns False early if ``stop`` (a threading.Event) is set."""
        delay = t_s - time.time()
        if delay <= 0:
            return True
        if stop is None:
            time.sleep(delay)
            return True
        return not stop.wait(delay)


class SteppableVehicle(Protocol):
    """An in-process vehicle (``sim_bridge.emulator.vehicle.Vehicle`` fits): time moves only in ``step``."""

    def step(self, dt_s: float) -> None:
        """Advance the vehicle by ``dt_s`` seconds."""

    def snapshot(self):
        """Its state: ``position_ned_m`` (3,), ``velocity_ned_m_s`` (3,), ``yaw_rad``, ``time_s``."""


def pose_from_snapshot(snapshot, time_s: float | None = None, gimbal_pitch_rad: float | None = None) -> VehiclePose:
    """A :class:`VehiclePose` from a vehicle snapshot (``position_ned_m``, ``velocity_ned_m_s``, ``yaw_rad``)
    and, where the vehicle has a gimbal, its pitch."""
    return VehiclePose(
        time_s=float(snapshot.time_s if time_s is None else time_s),
        position_m=np.asarray(snapshot.position_ned_m, dtype=float),
        yaw_rad=float(snapshot.yaw_rad),
        velocity_m_s=np.asarray(snapshot.velocity_ned_m_s, dtype=float),
        gimbal_pitch_rad=gimbal_pitch_rad,
    )


class HoverVehicle:
    """A vehicle that holds one pose (tests, and bridges that need no dynamics)."""

    class _Snapshot:
        def __init__(self, time_s, position, yaw):
            self.time_s = time_s
            self.position_ned_m = tuple(position)
            self.velocity_ned_m_s = (0.0, 0.0, 0.0)
            self.yaw_rad = yaw

    def __init__(self, position_ned_m=(0.0, 0.0, -3.0), yaw_rad: float = 0.0) -> None:
        self.position_ned_m = tuple(float(x) for x in position_ned_m)
        self.yaw_rad = float(yaw_rad)
        self.time_s = 0.0

    def step(self, dt_s: float) -> None:
        if not (math.isfinite(dt_s) and dt_s >= 0):
            raise ValueError(f"dt_s must be finite and >= 0, got {dt_s!r}")
        self.time_s += dt_s

    def snapshot(self):
        return HoverVehicle._Snapshot(self.time_s, self.position_ned_m, self.yaw_rad)

    def latest_pose(self) -> VehiclePose:
        """PoseSource view: the held pose stamped with the wall clock."""
        return VehiclePose(time.time(), self.position_ned_m, self.yaw_rad)


class LockstepSim:
    """The world and an in-process vehicle, advanced together in steps of at most ``dt_s``.

    ``rate_hz``: frame rate; frame ``k`` is captured at episode time ``k / rate_hz`` (frame 0 at
    0), its observation and ground truth stamped with that episode time. With obstacles in the
    world's scene, every step checks the vehicle against them: within ``body_radius_m`` of one it
    has crashed (:attr:`collision`), and whoever drives the episode ends it there. ``gimbal``: the vehicle's
    pitch gimbal (:class:`~sim_bridge.emulator.gimbal.GimbalModel`, stepped with it; its pitch goes into
    every :class:`VehiclePose`, which a world with ``gimbal="vehicle"`` films with); None: no gimbal.
    """

    def __init__(self, world: World, vehicle: SteppableVehicle, *, rate_hz: float = 5.0, dt_s: float = 0.01,
                 body_radius_m: float = 0.3, gimbal=None) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise WorldError(f"sim.rate_hz: must be > 0, got {rate_hz!r}")
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise WorldError(f"sim.lockstep_dt_s: must be > 0, got {dt_s!r}")
        self.world = world
        self.vehicle = vehicle
        self.gimbal = gimbal
        self.rate_hz = float(rate_hz)
        self.dt_s = float(dt_s)
        self._now_s = 0.0
        self._next_frame = 0
        self._captures: deque[Capture] = deque()
        self._callbacks: list[Callable[[Capture], None]] = []
        self.steps = 0
        self.body_radius_m = float(body_radius_m)
        self.collision: tuple[float, np.ndarray] | None = None
        """The first crash: (episode time s, the vehicle's NED position (3,) m); None while it has hit nothing."""

    @property
    def now_s(self) -> float:
        """Episode time, seconds."""
        return self._now_s

    @property
    def frames_captured(self) -> int:
        return self._next_frame

    def frame_time_s(self, frame_id: int) -> float:
        return frame_id / self.rate_hz

    @property
    def next_frame_time_s(self) -> float:
        return self.frame_time_s(self._next_frame)

    def on_capture(self, callback: Callable[[Capture], None]) -> None:
        """Call ``callback(capture)`` for every frame captured from now on."""
        self._callbacks.append(callback)

    def vehicle_pose(self) -> VehiclePose:
        pitch = None if self.gimbal is None else float(self.gimbal.pitch_rad)
        return pose_from_snapshot(self.vehicle.snapshot(), self._now_s, gimbal_pitch_rad=pitch)

    def _step_vehicle_to(self, t_s: float) -> None:
        while self._now_s < t_s - 1e-12:
            h = min(self.dt_s, t_s - self._now_s)
            self.vehicle.step(h)
            if self.gimbal is not None:
                self.gimbal.step(h)
            self._now_s += h
            self.steps += 1
            self._check_collision()
        self._now_s = max(self._now_s, t_s)

    def _check_collision(self) -> None:
        scene = getattr(self.world, "scene", None)
        if scene is None or self.collision is not None:
            return
        position = np.asarray(self.vehicle.snapshot().position_ned_m, dtype=float)
        if float(scene.signed_distance(position)) < self.body_radius_m:
            self.collision = (self._now_s, position.copy())

    def _capture(self) -> Capture:
        frame_id = self._next_frame
        capture = self.world.capture(frame_id, self._now_s, self.vehicle_pose(), timestamp_s=self._now_s)
        self._next_frame += 1
        self._captures.append(capture)
        for callback in self._callbacks:
            callback(capture)
        return capture

    def advance_to(self, t_s: float) -> list[Capture]:
        """Step to episode time ``t_s`` (no-op if already past), capturing every frame due on the way."""
        if not math.isfinite(t_s):
            raise WorldError(f"lockstep: advance_to needs a finite time, got {t_s!r}")
        out = []
        while self.next_frame_time_s <= t_s + 1e-9:
            self._step_vehicle_to(self.next_frame_time_s)
            out.append(self._capture())
        self._step_vehicle_to(t_s)
        return out

    def step_frame(self) -> Capture:
        """Advance to the next frame's time and return its capture."""
        return self.advance_to(self.next_frame_time_s)[-1]

    def pop_captures(self) -> list[Capture]:
        """The captures not yet popped, oldest first."""
        out = list(self._captures)
        self._captures.clear()
        return out

    def run(self, num_frames: int, before_frame: Callable[["LockstepSim"], None] | None = None) -> list[Capture]:
        """Capture ``num_frames`` more frames; ``before_frame(sim)`` runs before each (e.g. to command the vehicle)."""
        out = []
        for _ in range(num_frames):
            if before_frame is not None:
                before_frame(self)
            out.append(self.step_frame())
        self._captures.clear()
        return out


class TeamLockstepSim:
    """One world and N in-process vehicles (a team), advanced together in steps of at most ``dt_s``.

    Each vehicle flies in its own local NED frame, whose origin (its home) lies at ``homes_m[i]``
    (N, 3) NED m in the world's frame: the world films vehicle i from its local position plus that
    offset. At every frame time ``k / rate_hz`` every vehicle still ``active`` takes frame ``k``,
    in the team's order (the world's noise generator is shared, so the order is part of the seed).
    ``on_capture(callback)``: ``callback(i, capture)`` for vehicle i's frame.
    """

    def __init__(self, world: World, vehicles, homes_m, *, rate_hz: float = 5.0, dt_s: float = 0.01) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise WorldError(f"sim.rate_hz: must be > 0, got {rate_hz!r}")
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise WorldError(f"sim.lockstep_dt_s: must be > 0, got {dt_s!r}")
        self.vehicles = list(vehicles)
        homes = np.asarray(homes_m, dtype=float)
        if homes.shape != (len(self.vehicles), 3) or not np.all(np.isfinite(homes)):
            raise WorldError(f"homes_m: expected ({len(self.vehicles)}, 3) finite metres, got shape {homes.shape}")
        self.world = world
        self.homes_m = homes
        self.rate_hz = float(rate_hz)
        self.dt_s = float(dt_s)
        self.active = [True] * len(self.vehicles)
        """False: vehicle i takes no more frames (its camera or its daemon is gone); it still flies."""
        self._now_s = 0.0
        self._next_frame = 0
        self._callbacks: list[Callable[[int, Capture], None]] = []
        self.steps = 0

    @property
    def now_s(self) -> float:
        return self._now_s

    @property
    def next_frame_time_s(self) -> float:
        return self._next_frame / self.rate_hz

    def on_capture(self, callback: Callable[[int, Capture], None]) -> None:
        self._callbacks.append(callback)

    def world_position_m(self, i: int) -> np.ndarray:
        """Vehicle i's position (3,) NED m in the world's frame."""
        return np.asarray(self.vehicles[i].snapshot().position_ned_m, dtype=float) + self.homes_m[i]

    def vehicle_pose(self, i: int) -> VehiclePose:
        pose = pose_from_snapshot(self.vehicles[i].snapshot(), self._now_s)
        return VehiclePose(pose.time_s, pose.position_m + self.homes_m[i], pose.yaw_rad, pose.velocity_m_s)

    def _step_vehicles_to(self, t_s: float) -> None:
        while self._now_s < t_s - 1e-12:
            h = min(self.dt_s, t_s - self._now_s)
            for vehicle in self.vehicles:
                vehicle.step(h)
            self._now_s += h
            self.steps += 1
        self._now_s = max(self._now_s, t_s)

    def _capture(self) -> None:
        frame_id = self._next_frame
        self._next_frame += 1
        for i in range(len(self.vehicles)):
            if not self.active[i]:
                continue
            capture = self.world.capture(frame_id, self._now_s, self.vehicle_pose(i), timestamp_s=self._now_s)
            for callback in self._callbacks:
                callback(i, capture)

    def advance_to(self, t_s: float) -> None:
        """Step to time ``t_s`` (no-op if already past), every vehicle taking each frame due on the way."""
        if not math.isfinite(t_s):
            raise WorldError(f"lockstep: advance_to needs a finite time, got {t_s!r}")
        while self.next_frame_time_s <= t_s + 1e-9:
            self._step_vehicles_to(self.next_frame_time_s)
            self._capture()
        self._step_vehicles_to(t_s)


LOCKSTEP_PHYSICS_DT_S = 0.02
"""Default physics step of the in-process vehicle in lockstep, seconds. The UDP emulator steps at
0.004 s; at 0.02 s a 22 s take-off and offboard flight ends within 2.2 cm of it (0.01 s: 0.8 cm)
and runs 4-5 times faster, which is what makes lockstep episodes well over 10x real time."""


def lockstep_vehicle(physics_dt_s: float = LOCKSTEP_PHYSICS_DT_S, **config):
    """The emulator's in-process :class:`~sim_bridge.emulator.vehicle.Vehicle` with physics step ``physics_dt_s``.

    ``config``: other :class:`~sim_bridge.emulator.vehicle.VehicleConfig` fields (start position, seed, ...).
    """
    from sim_bridge.emulator.vehicle import Vehicle, VehicleConfig

    return Vehicle(VehicleConfig(physics_dt_s=float(physics_dt_s), **config))


def lockstep_from_config(cfg, *, vehicle: SteppableVehicle | None = None, **world_overrides) -> LockstepSim:
    """A :class:`LockstepSim` from the ``[sim]`` (and camera/observation) config, on ``vehicle``
    (default: :func:`lockstep_vehicle` with ``sim.lockstep_physics_dt_s``). ``world_overrides`` go to
    :func:`~sim_bridge.world.world_from_config` (motion, rate_hz, still_s, seed, gimbal, num_frames)."""
    from sim_bridge.world import world_from_config

    physics_dt_s = float(cfg.get_key("sim.lockstep_physics_dt_s"))
    world = world_from_config(cfg, **world_overrides)
    rate_hz = float(cfg.resolve("sim.rate_hz", world_overrides.get("rate_hz")))
    if vehicle is None:
        vehicle = lockstep_vehicle(physics_dt_s)
    return LockstepSim(world, vehicle, rate_hz=rate_hz, dt_s=physics_dt_s)


class LockstepClock:
    """The :class:`Clock` of a :class:`LockstepSim`: ``sleep_until`` advances the simulation instead of waiting."""

    def __init__(self, sim: LockstepSim) -> None:
        self.sim = sim

    def now_s(self) -> float:
        return self.sim.now_s

    async def sleep_until(self, t_s: float) -> None:
        self.sim.advance_to(t_s)
        await asyncio.sleep(0)

    def wait_until(self, t_s: float, stop=None) -> bool:
        self.sim.advance_to(t_s)
        return True
