"""The lockstep driver: frames on the frame clock, the vehicle stepped exactly to each frame, determinism, speed-up."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from tests.support.bridge import small_world
from core.camera import project
from sim_bridge.lockstep import HoverVehicle, LockstepClock, LockstepSim, RealClock, lockstep_from_config, lockstep_vehicle
from sim_bridge.world import WorldError


def _emulated_vehicle():
    return lockstep_vehicle(start_position_ned_m=(0.0, 0.0, 0.0))


def test_frames_fall_on_the_frame_clock_and_the_vehicle_keeps_time():
    sim = LockstepSim(small_world(still_s=1.0), HoverVehicle(), rate_hz=5.0, dt_s=0.03)
    caps = sim.advance_to(1.0)
    assert [c.frame_id for c in caps] == [0, 1, 2, 3, 4, 5]
    assert [c.episode_time_s for c in caps] == pytest.approx([0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    assert sim.vehicle.time_s == pytest.approx(1.0)
    assert sim.advance_to(1.1) == [] and sim.now_s == pytest.approx(1.1)
    assert sim.advance_to(0.5) == [] and sim.now_s == pytest.approx(1.1)  # never backwards
    assert sim.step_frame().frame_id == 6
    assert [c.frame_id for c in sim.pop_captures()] == [0, 1, 2, 3, 4, 5, 6] and sim.pop_captures() == []
    for c in caps:
        assert c.observation.timestamp_s == c.ground_truth.timestamp_s == c.episode_time_s
        assert c.ground_truth.motion_time_s == pytest.approx(c.episode_time_s - 1.0)
    # During the still phase the subject does not move; afterwards it walks.
    assert np.allclose(caps[0].joints_m, caps[5].joints_m, atol=1e-12)
    later = sim.advance_to(3.0)[-1]
    assert np.linalg.norm(later.joints_m[14] - caps[0].joints_m[14]) > 0.5
    with pytest.raises(WorldError):
        LockstepSim(small_world(), HoverVehicle(), rate_hz=0.0)


def test_lockstep_is_deterministic_for_a_seed():
    def episode(seed):
        sim = LockstepSim(small_world(seed=seed), HoverVehicle(), rate_hz=5.0)
        return np.stack([c.observation.keypoints_px for c in sim.run(10)])

    assert np.array_equal(episode(3), episode(3))
    assert not np.array_equal(episode(3), episode(4))


def test_captured_camera_follows_the_emulated_vehicle():
    vehicle = _emulated_vehicle()
    sim = LockstepSim(small_world(still_s=2.0, motion="stand"), vehicle, rate_hz=5.0, dt_s=0.02)
    sim.advance_to(1.5)  # pre-arm checks pass after boot
    assert vehicle.arm().accepted and vehicle.takeoff(3.0).accepted
    caps = sim.run(60)
    final = caps[-1]
    assert final.vehicle.position_m[2] < -1.5  # airborne
    snap = vehicle.snapshot()
    assert np.allclose(final.vehicle.position_m, snap.position_ned_m)
    assert np.allclose(final.camera.position_m, final.vehicle.position_m)
    seen = final.observation.confidence > 0
    err = np.abs(final.observation.keypoints_px - project(final.joints_m, final.camera, final.observation.intrinsics))
    assert seen.sum() > 0 and np.all(err[seen] < 20.0)


def test_clock_protocol():
    sim = LockstepSim(small_world(still_s=0.0), HoverVehicle(), rate_hz=5.0)
    clock = LockstepClock(sim)
    got = []
    sim.on_capture(got.append)

    async def loop():
        t = clock.now_s()
        for _ in range(5):
            t += 0.1
            await clock.sleep_until(t)

    asyncio.run(loop())
    assert clock.now_s() == pytest.approx(0.5)
    assert [c.frame_id for c in got] == [0, 1, 2]
    real = RealClock()
    assert abs(real.now_s() - time.time()) < 1.0

    async def no_wait():
        await real.sleep_until(real.now_s() - 1.0)

    asyncio.run(no_wait())


def test_lockstep_speed_up_of_a_120_frame_episode():
    """Prints the speed-up over real time (the target is 10x); asserts nothing about wall-clock time."""
    import config

    sim = lockstep_from_config(config.load(), still_s=20.0)
    vehicle = sim.vehicle
    sim.advance_to(1.5)
    vehicle.arm()
    vehicle.takeoff(3.0)
    start, start_cpu = time.perf_counter(), time.process_time()
    caps = sim.run(120)
    wall_s, cpu_s = time.perf_counter() - start, time.process_time() - start_cpu
    simulated_s = caps[-1].episode_time_s - caps[0].episode_time_s + 0.2
    print(f"lockstep: 120 frames, {simulated_s:.1f} s simulated in {wall_s:.2f} s wall ({cpu_s:.2f} s CPU): "
          f"{simulated_s / wall_s:.1f}x real time ({simulated_s / cpu_s:.1f}x per CPU second)")
    assert len(caps) == 120 and caps[-1].frame_id - caps[0].frame_id == 119
