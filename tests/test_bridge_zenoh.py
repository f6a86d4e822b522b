"""The bridge over real Zenoh: observations and ground truth arrive at the frame rate, consistent with each other."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from tests.support.bridge import small_world
from core.camera import project
from core.messages import FrameMsg, GroundTruthMsg, HealthMsg, Keys, ObservationMsg
from core.zenoh_io import close_quietly, open_session, subscribe_messages
from sim_bridge.bridge import Bridge
from sim_bridge.lockstep import HoverVehicle

pytestmark = pytest.mark.network

cv2 = pytest.importorskip("cv2")
# Imported at collection: the MAVLink server sets MAVLINK20 in os.environ on import (pymavlink's switch).
from sim_bridge.cli import EmulatorPoses  # noqa: E402
from sim_bridge.emulator.mavlink_server import MavlinkServer  # noqa: E402
from sim_bridge.emulator.vehicle import Vehicle, VehicleConfig  # noqa: E402  # imported here: its first import edits LD_LIBRARY_PATH, which the global-state guard forbids in a test


@pytest.fixture
def sessions(tcp_port):
    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    bridge_session = open_session(listen=[endpoint], mode="router")
    client = open_session(connect=[endpoint], mode="peer")
    yield bridge_session, client
    close_quietly(client, bridge_session)


async def _until_subscribed(bridge, timeout_s: float = 10.0) -> None:
    for _ in range(int(timeout_s / 0.01)):
        if bridge.has_subscribers():
            return
        await asyncio.sleep(0.01)
    raise AssertionError("the subscriptions never reached the bridge")


def test_bridge_publishes_observation_and_ground_truth_at_the_frame_rate(sessions):
    bridge_session, client = sessions
    keys = Keys("test/bridge")
    rate_hz, num_frames = 10.0, 12
    vehicle = HoverVehicle((0.0, 0.0, -3.0), yaw_rad=0.0)
    bridge = Bridge(bridge_session, keys, small_world(still_s=0.5, rate_hz=rate_hz), render=True, jpeg_quality=70)

    async def main():
        observations, truths, frames = [], [], []
        subs = [subscribe_messages(client, keys.observation, ObservationMsg),
                subscribe_messages(client, keys.ground_truth, GroundTruthMsg),
                subscribe_messages(client, keys.frame, FrameMsg)]
        health = subscribe_messages(client, keys.health, HealthMsg)

        async def collect(sub, out):
            async for msg in sub:
                out.append(msg)

        tasks = [asyncio.create_task(collect(s, o)) for s, o in zip(subs, (observations, truths, frames))]
        await _until_subscribed(bridge)
        counters = await bridge.run(vehicle, rate_hz=rate_hz, max_frames=num_frames)
        await asyncio.sleep(0.5)
        last_health = health.get_nowait()
        for s in subs + [health]:
            s.close()
        await asyncio.gather(*tasks)
        return observations, truths, frames, counters, subs, last_health

    observations, truths, frames, counters, subs, last_health = asyncio.run(main())
    bridge.close()
    assert counters.frames == num_frames and counters.skipped_no_pose == 0
    # The consumers keep up at 10 Hz: every frame arrives, in order; the newest-only mailbox may only
    # overwrite one when the shared CPU stalls a consumer, and then it says so in its dropped count.
    for sub, got in zip(subs, (observations, truths, frames)):
        ids = [m.frame_id for m in got]
        assert ids == sorted(set(ids)) and set(ids) <= set(range(num_frames))
        assert len(ids) + sub.dropped == num_frames and sub.dropped <= 2, (ids, sub.dropped)
        assert sub.malformed == 0
    by_id = [{m.frame_id: m for m in got} for got in (observations, truths, frames)]
    common = sorted(set(by_id[0]) & set(by_id[1]) & set(by_id[2]))
    assert len(common) >= num_frames - 4
    ids = np.array([m.frame_id for m in observations])
    stamps = np.array([m.timestamp_s for m in observations])
    gaps = np.diff(stamps) / np.diff(ids)
    period = 1.0 / rate_hz
    # Never ahead of the frame clock: a frame may be late (a loaded CPU) and the next one then on time,
    # so single gaps may be short; over the run no frame comes earlier than its slot (20 ms for the first's lateness).
    assert np.all(stamps - stamps[0] >= (ids - ids[0]) * period - 0.02), gaps
    assert np.median(gaps) < 1.5 * period, gaps  # and at the frame rate, allowing a loaded CPU
    for k in common:
        obs, truth, frame = (d[k] for d in by_id)
        assert obs.timestamp_s == truth.timestamp_s == frame.timestamp_s
        assert np.array_equal(obs.camera.position_m, truth.camera.position_m)
        assert np.array_equal(obs.camera.rotation, truth.camera.rotation)
        assert np.allclose(truth.camera.position_m, [0.0, 0.0, -3.0])
        assert np.allclose(truth.vehicle_position_m, [0.0, 0.0, -3.0]) and truth.vehicle_yaw_rad == 0.0
        axis = truth.camera.rotation[:, 2]
        assert abs(np.arctan2(axis[1], axis[0])) < 1e-9  # camera heading = vehicle yaw (north)
        assert truth.gimbal_pitch_rad < 0  # aimed down at the subject
        seen = obs.confidence > 0
        assert seen.sum() == 15
        err = np.abs(obs.keypoints_px - project(truth.joints_m, truth.camera, obs.intrinsics))
        assert np.all(err[seen] < 20.0)  # 3 px noise: the observation is of this ground truth
        assert frame.image[:3] == b"\xff\xd8\xff" and frame.width_px == 1024
    # Motion time runs with the timestamps and starts 0.5 s (the still phase) before the motion.
    motion_t = {t.frame_id: t.motion_time_s for t in truths}
    first = min(motion_t)
    if first == 0:
        assert motion_t[0] == pytest.approx(-0.5, abs=0.05)
    for k in motion_t:
        assert motion_t[k] - motion_t[first] == pytest.approx(by_id[1][k].timestamp_s - by_id[1][first].timestamp_s, abs=1e-9)
    assert last_health is not None and last_health.counters["frame.published"] == num_frames


def test_bridge_skips_frames_without_a_pose(sessions):
    bridge_session, _ = sessions

    class NoPose:
        def latest_pose(self):
            return None

    bridge = Bridge(bridge_session, Keys("test/nopose"), small_world(still_s=0.0, rate_hz=50.0))

    async def main():
        stop = asyncio.Event()
        task = asyncio.create_task(bridge.run(NoPose(), rate_hz=50.0, stop=stop, max_frames=1))
        await asyncio.sleep(0.2)
        stop.set()
        await asyncio.wait_for(task, 5.0)  # the stop event ends the loop

    asyncio.run(main())
    bridge.close()
    assert bridge.counters.frames == 0 and bridge.counters.skipped_no_pose >= 3


def test_bridge_films_from_the_udp_emulators_moving_vehicle(sessions, udp_port):
    """The emulator (MAVLink server thread, real time) takes off; the published camera climbs with it."""
    bridge_session, client = sessions
    keys = Keys("test/emulator")
    rate_hz, num_frames = 10.0, 15
    server = MavlinkServer(Vehicle(VehicleConfig(ready_after_s=0.0)), f"udpout://127.0.0.1:{udp_port}").start()
    bridge = Bridge(bridge_session, keys, small_world(still_s=1.0, rate_hz=rate_hz, motion="stand"))
    try:
        server.call(lambda v: v.step(0.01))
        assert server.call(lambda v: v.arm()).accepted
        assert server.call(lambda v: v.takeoff(15.0)).accepted
        server.call(lambda v: v.step(8.0))  # skip the emulated spool-up on the ground: the vehicle is climbing now
        assert -server.snapshot().position_ned_m[2] > 0.2

        async def main():
            obs_sub = subscribe_messages(client, keys.observation, ObservationMsg)
            gt_sub = subscribe_messages(client, keys.ground_truth, GroundTruthMsg)
            observations, truths = [], []

            async def collect(sub, out):
                async for msg in sub:
                    out.append(msg)

            tasks = [asyncio.create_task(collect(obs_sub, observations)), asyncio.create_task(collect(gt_sub, truths))]
            await _until_subscribed(bridge)
            await bridge.run(EmulatorPoses(server), rate_hz=rate_hz, max_frames=num_frames)
            await asyncio.sleep(0.5)
            gt_sub.close()
            obs_sub.close()
            await asyncio.gather(*tasks)
            return observations, truths

        observations, truths = asyncio.run(main())
    finally:
        bridge.close()
        server.stop()
    obs_by_id = {m.frame_id: m for m in observations}
    got = [(obs_by_id[t.frame_id], t) for t in truths if t.frame_id in obs_by_id]
    assert len(got) >= num_frames - 4  # newest-only: a frame or two may be overwritten on a busy CPU
    for obs, truth in got:
        assert obs.timestamp_s == truth.timestamp_s
        assert np.array_equal(obs.camera.position_m, truth.camera.position_m)
        assert np.allclose(truth.camera.position_m, truth.vehicle_position_m)
    altitude = np.array([-t.vehicle_position_m[2] for _, t in got])
    assert altitude[-1] > altitude[0] + 0.1 and np.all(np.diff(altitude) > -0.02)  # climbing


def test_bridge_leaves_the_observation_key_to_a_detector_when_asked(sessions):
    bridge_session, client = sessions
    keys = Keys("test/nodetections")
    bridge = Bridge(bridge_session, keys, small_world(still_s=0.0, rate_hz=20.0), render=True, jpeg_quality=60,
                    publish_observations=False)

    async def main():
        observations = subscribe_messages(client, keys.observation, ObservationMsg)
        frames = subscribe_messages(client, keys.frame, FrameMsg)
        truths = subscribe_messages(client, keys.ground_truth, GroundTruthMsg)
        await _until_subscribed(bridge)
        await bridge.run(HoverVehicle((0.0, 0.0, -3.0), yaw_rad=0.0), rate_hz=20.0, max_frames=4)
        frame = await frames.get(timeout_s=5.0)
        await asyncio.sleep(0.3)
        got = observations.get_nowait()
        truth = truths.get_nowait()
        close_quietly(observations, frames, truths)
        assert truth is not None
        return frame, got

    frame, observation = asyncio.run(main())
    bridge.close()
    assert frame.image[:3] == b"\xff\xd8\xff"
    assert observation is None and bridge.counters.observations == 0 and bridge.counters.frames == 4


def test_with_follow_mission_the_subject_stands_until_the_daemon_captures(sessions):
    """The subject holds the clip's first pose whatever the time, until {prefix}/mission says capturing
    (a malformed mission sample is counted, not obeyed); from then on the motion runs from its start."""
    from core.messages import MissionMsg
    from core.zenoh_io import Publisher

    bridge_session, client = sessions
    keys = Keys("test/follow")
    rate_hz = 20.0
    bridge = Bridge(bridge_session, keys, small_world(still_s=0.0, rate_hz=rate_hz, motion="walk"), follow_mission=True)
    mission = Publisher(client, keys.mission)

    async def main():
        gt_sub = subscribe_messages(client, keys.ground_truth, GroundTruthMsg)
        obs_sub = subscribe_messages(client, keys.observation, ObservationMsg)
        truths = []

        async def collect():
            async for msg in gt_sub:
                truths.append(msg)

        async def direct():
            while len(truths) < 10:
                await asyncio.sleep(0.01)
            mission.publish(MissionMsg(1.0, "calibrating", "to_start", "orbiting"))
            mission.put(b"{not a mission")
            await asyncio.sleep(0.3)
            mission.publish(MissionMsg(2.0, "capturing", "calibrating", "active capture"))

        task = asyncio.create_task(collect())
        await _until_subscribed(bridge)
        while not mission.has_subscribers:
            await asyncio.sleep(0.01)
        director = asyncio.create_task(direct())
        await bridge.run(HoverVehicle((0.0, 0.0, -3.0), yaw_rad=0.0), rate_hz=rate_hz, max_frames=40)
        await director
        await asyncio.sleep(0.3)
        close_quietly(gt_sub, obs_sub)
        await task
        return truths

    try:
        truths = asyncio.run(main())
    finally:
        close_quietly(mission)
        bridge.close()
    standing = [t for t in truths if t.motion_time_s == 0.0]
    moving = [t for t in truths if t.motion_time_s > 0.0]
    assert len(standing) >= 15 and len(moving) >= 5
    assert max(t.frame_id for t in standing) < min(t.frame_id for t in moving)
    assert all(np.array_equal(t.joints_m, standing[0].joints_m) for t in standing)
    assert np.abs(moving[-1].joints_m - standing[0].joints_m).max() > 0.05
    assert bridge.motion_started_s is not None and bridge.mission.intake.malformed == 1


def test_with_score_the_bridge_scores_the_daemons_published_poses_against_its_truth(sessions):
    """A stand-in daemon answers the truths with windows and fused poses a known distance off: the bridge's
    scorer hears them on {prefix}/window and {prefix}/fused_pose and finds that distance; a window whose
    middle frame the bridge never filmed and a malformed sample are counted, not scored."""
    from core.messages import FusedPoseMsg, WindowMsg
    from core.zenoh_io import Publisher

    bridge_session, client = sessions
    keys = Keys("test/score")
    bridge = Bridge(bridge_session, keys, small_world(still_s=0.0, rate_hz=20.0), score=True)
    windows, fused = Publisher(client, keys.window), Publisher(client, keys.fused_pose)
    offset = np.array([0.0, 0.0, 0.25])  # every joint 0.25 m low

    def window(frame_id, times, joints, current):
        return WindowMsg(frame_id=frame_id, timestamp_s=float(times[current]), times_s=np.asarray(times),
                         joints_m=np.asarray(joints), current_index=current, velocity_m_s=np.zeros(3), yaw_rad=0.0)

    async def main():
        gt_sub = subscribe_messages(client, keys.ground_truth, GroundTruthMsg)
        obs_sub = subscribe_messages(client, keys.observation, ObservationMsg)
        truths = []

        async def collect():
            async for msg in gt_sub:
                truths.append(msg)

        task = asyncio.create_task(collect())
        await _until_subscribed(bridge)
        while not (windows.has_subscribers and fused.has_subscribers):
            await asyncio.sleep(0.01)
        await bridge.run(HoverVehicle((0.0, 0.0, -3.0), yaw_rad=0.0), rate_hz=20.0, max_frames=8)
        await asyncio.sleep(0.3)
        close_quietly(gt_sub, obs_sub)
        await task
        for a, b, c in zip(truths, truths[1:], truths[2:]):  # windows of 3 observed frames + 1 forecast: middle = b
            joints = np.stack([a.joints_m, b.joints_m + offset, c.joints_m, c.joints_m])
            windows.publish(window(c.frame_id, [a.timestamp_s, b.timestamp_s, c.timestamp_s, c.timestamp_s + 0.05], joints, 2))
            fused.publish(FusedPoseMsg(frame_id=c.frame_id, timestamp_s=c.timestamp_s, joints_m=c.joints_m + 2 * offset))
        windows.publish(window(999, [1.0, 2.0, 3.0], np.zeros((3, 15, 3)), 2))
        windows.put(b"{not a window")
        for _ in range(300):
            heard = bridge.scorer.summary()
            if heard["windows_received"] >= len(truths) and heard["fused_poses_received"] >= len(truths) - 2:
                break
            await asyncio.sleep(0.01)
        return truths

    try:
        truths = asyncio.run(main())
        summary = bridge.scorer.summary()
    finally:
        close_quietly(windows, fused)
        bridge.close()
    scored = len(truths) - 2
    assert scored >= 3  # the newest-only mailbox may drop a truth on a stalled machine: then fewer windows
    assert summary["frames_evaluated"] == scored and summary["mean_joint_error_m"] == pytest.approx(0.25)
    assert summary["frames_evaluated_current_frame"] == scored
    assert summary["mean_joint_error_current_frame_m"] == pytest.approx(0.5)
    assert summary["windows_without_truth"] == 1 and summary["windows_malformed"] == 1
    assert summary["windows_received"] == scored + 2 and summary["fused_poses_received"] == scored
