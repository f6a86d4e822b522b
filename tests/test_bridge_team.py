"""One bridge filming several vehicles: the homes, each drone's local frame, one frame clock, one router."""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

import config
from core.camera import project
from core.messages import GroundTruthMsg, Keys, ObservationMsg
from core.zenoh_io import close_quietly, open_session, subscribe_messages
from sim_bridge.bridge import Bridge, run_bridges
from sim_bridge.daemon_configs import to_toml, write_member_configs
from sim_bridge.lockstep import HoverVehicle
from sim_bridge.observe import ObservationNoise
from sim_bridge.team import member_homes, member_seed, member_world, team_members
from sim_bridge.world import VehiclePose, World, WorldError, load_clip
from tests.support.bridge import small_world

from sim_bridge.emulator.mavlink_server import MavlinkServer  # noqa: E402  (sets MAVLINK20 on import)
from sim_bridge.emulator.vehicle import Vehicle  # noqa: E402
from sim_bridge.px4_sitl import MavlinkClient  # noqa: E402

SUBJECT = np.array([7.0, 0.0])


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_homes_lie_on_the_circle_around_the_subject_drone1_at_the_origin(n):
    homes = np.array(member_homes(n, SUBJECT))
    assert homes.shape == (n, 3) and np.allclose(homes[0], 0.0) and np.allclose(homes[:, 2], 0.0)
    assert np.allclose(np.linalg.norm(homes[:, :2] - SUBJECT, axis=1), 7.0)
    if n > 1:
        gaps = [np.linalg.norm(a - b) for i, a in enumerate(homes) for b in homes[i + 1:]]
        assert min(gaps) > 3.0  # team.min_separation_m on the ground already


def test_members_keep_the_prefix_alone_and_are_drone_k_in_a_team():
    assert [m.prefix for m in team_members(1, "test/two")] == ["test/two"]
    team = team_members(3, "activemocap/drone1")
    assert [m.prefix for m in team] == ["activemocap/drone1", "activemocap/drone2", "activemocap/drone3"]
    assert [m.id for m in team] == ["drone1", "drone2", "drone3"] and [m.system_id for m in team] == [1, 2, 3]
    with pytest.raises(WorldError, match="--drones"):
        team_members(0)


def test_a_members_world_is_the_world_seen_from_its_local_frame():
    world = small_world(still_s=0.5)
    home = np.array([14.0, 0.0, 0.0])
    local = member_world(world, home, seed=world.seed)
    pose = VehiclePose(0.0, np.array([-4.0, 1.0, -3.0]), math.pi, np.zeros(3))
    seen = local.capture(0, 1.0, pose)
    truth = world.capture(0, 1.0, VehiclePose(0.0, pose.position_m + home, pose.yaw_rad, np.zeros(3)))
    assert np.allclose(seen.joints_m + home, truth.joints_m)
    assert np.allclose(seen.camera.position_m + home, truth.camera.position_m)
    assert np.allclose(seen.observation.keypoints_px, truth.observation.keypoints_px)
    assert member_world(world, (0.0, 0.0, 0.0), seed=world.seed).clip is world.clip
    assert member_seed(3, 1) == 3 and member_seed(3, 2) != 3


def test_one_bridge_films_each_vehicle_under_its_prefix_at_shared_instants(tcp_port):
    """Three hovering vehicles at their homes: each prefix gets observations whose camera is that vehicle's
    pose (in its local frame), all three frames of a slot share one timestamp, and each sees the one subject."""
    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    router = open_session(listen=[endpoint], mode="router")
    client = open_session(connect=[endpoint], mode="client")
    members = team_members(3, "test/drone1", SUBJECT)
    world = small_world(still_s=0.5, rate_hz=10.0)
    worlds = [member_world(world, m.home_ned_m, member_seed(0, m.index)) for m in members]
    locals_m = [(1.0, 0.5, -3.0), (-1.0, 2.0, -4.0), (0.5, -1.5, -2.5)]
    vehicles = [HoverVehicle(p, yaw_rad=math.atan2(SUBJECT[1] - m.home_ned_m[1] - p[1], SUBJECT[0] - m.home_ned_m[0] - p[0]))
                for m, p in zip(members, locals_m)]
    bridges = [Bridge(router, Keys(m.prefix), w) for m, w in zip(members, worlds)]
    frames = 8

    async def main():
        got = {m.prefix: ([], []) for m in members}
        subs = []
        for m in members:
            k = Keys(m.prefix)
            subs += [(subscribe_messages(client, k.observation, ObservationMsg), got[m.prefix][0]),
                     (subscribe_messages(client, k.ground_truth, GroundTruthMsg), got[m.prefix][1])]

        async def collect(sub, out):
            async for msg in sub:
                out.append(msg)

        tasks = [asyncio.create_task(collect(s, out)) for s, out in subs]
        for _ in range(1000):
            if all(b.has_subscribers() for b in bridges):
                break
            await asyncio.sleep(0.01)
        counters = await run_bridges(list(zip(bridges, vehicles)), rate_hz=10.0, max_frames=frames)
        await asyncio.sleep(0.5)
        for t in tasks:
            t.cancel()
        for s, _ in subs:
            s.close()
        return got, counters

    try:
        got, counters = asyncio.run(main())
    finally:
        close_quietly(*bridges, client, router)
    assert [c.frames for c in counters] == [frames] * 3
    stamps = []
    for m, p, vehicle in zip(members, locals_m, vehicles):
        observations, truths = got[m.prefix]
        assert len(observations) >= frames - 1 and len(truths) >= frames - 1, m.prefix
        for obs in observations:
            assert np.allclose(obs.camera.position_m, p, atol=1e-6), (m.prefix, obs.camera.position_m)
        for gt in truths:
            assert np.allclose(gt.vehicle_position_m, p) and np.allclose(gt.camera.position_m, p, atol=1e-6)
            # The one subject: its world position is the same from every drone.
            assert np.allclose(gt.joints_m[:, :2].mean(axis=0) + np.asarray(m.home_ned_m)[:2], SUBJECT, atol=1.0)
            pixels = project(gt.joints_m, gt.camera, world.intrinsics)
            assert np.all(np.isfinite(pixels))
        stamps.append({t.frame_id: t.timestamp_s for t in truths})
    common = set(stamps[0]) & set(stamps[1]) & set(stamps[2])
    assert len(common) >= frames - 1 and all(stamps[0][f] == stamps[1][f] == stamps[2][f] for f in common)
    world_joints = {m.prefix: {t.frame_id: t.joints_m + np.asarray(m.home_ned_m) for t in got[m.prefix][1]} for m in members}
    for f in common:
        assert np.allclose(world_joints[members[0].prefix][f], world_joints[members[2].prefix][f])


def test_the_subject_moves_only_once_every_drone_is_capturing():
    clip = load_clip("walk", rate_hz=20.0, still_s=0.0, subject_position_m=(7.0, 0.0), subject_heading_rad=math.pi)

    class Follower:
        capturing = False

    class StubBridge(Bridge):
        def __init__(self, world):
            self.world = world
            self.keys = Keys("test/stub")
            self.mission = Follower()
            self.captures = []
            from sim_bridge.bridge import BridgeCounters

            self.counters = BridgeCounters()
            self.motion_started_s = None

        def publish_capture(self, capture):
            self.captures.append(capture)

        def publish_health(self, now_s, force=False):
            pass

    bridges = [StubBridge(World(clip, noise=ObservationNoise(), gimbal="fixed")) for _ in range(2)]
    vehicles = [HoverVehicle((0.0, 0.0, -3.0)), HoverVehicle((14.0, 0.0, -3.0), yaw_rad=math.pi)]

    async def main():
        run = asyncio.create_task(run_bridges(list(zip(bridges, vehicles)), rate_hz=20.0, max_frames=30))
        await asyncio.sleep(0.3)
        bridges[0].mission.capturing = True
        await asyncio.sleep(0.3)
        assert bridges[0].motion_started_s is None
        bridges[1].mission.capturing = True
        await run

    asyncio.run(main())
    for b in bridges:
        episodes = [c.episode_time_s for c in b.captures]
        assert episodes[0] == 0.0 and episodes[-1] > 0.0
        assert sum(1 for t in episodes if t == 0.0) >= 8  # still while only one drone captured
        assert b.motion_started_s == bridges[0].motion_started_s


def test_each_emulator_speaks_as_its_own_system_id(udp_port):
    with MavlinkServer(Vehicle(), f"udpout://127.0.0.1:{udp_port}", system_id=3):
        with MavlinkClient(udp_port) as client:
            for _ in range(300):
                if client.target_system is not None:
                    break
                time.sleep(0.01)
            assert client.target_system == 3
    with pytest.raises(ValueError, match="system_id"):
        MavlinkServer(Vehicle(), "udpout://127.0.0.1:1", system_id=0)


def test_daemon_configs_load_and_put_each_drone_in_its_own_frame(tmp_path):
    from service.daemon.settings import DaemonSettings

    members = team_members(2, "activemocap/drone1", SUBJECT)
    urls = ["udpin://127.0.0.1:24601", "udpin://127.0.0.1:24602"]
    paths = write_member_configs(tmp_path / "cfg", members, mavlink_urls=urls, zenoh_endpoint="tcp/127.0.0.1:27447",
                                 subject_position_m=SUBJECT)
    assert [p.name for p in paths] == ["drone1.toml", "drone2.toml"]
    for member, url, path in zip(members, urls, paths):
        cfg = config.load(path)
        settings = DaemonSettings.from_config(cfg)
        assert settings.vehicle.connection_url == url
        assert settings.zenoh.key_prefix == member.prefix and list(settings.zenoh.connect) == ["tcp/127.0.0.1:27447"]
        assert settings.team.members == ("drone1", "drone2") and settings.team.id == member.id
        subject_world = np.asarray(settings.mission.subject_position_m) + np.asarray(member.home_ned_m)[:2]
        assert np.allclose(subject_world, SUBJECT)
    single = write_member_configs(tmp_path / "one", team_members(1), mavlink_urls=urls[:1], zenoh_endpoint="tcp/127.0.0.1:1",
                                  subject_position_m=SUBJECT)
    assert "[team]" not in single[0].read_text()
    with pytest.raises(ValueError, match="x.y"):
        to_toml({"x": {"y": float("nan")}})


def test_sim_command_checks_the_drones_and_their_addresses(capsys):
    from activemocap.cli import main

    assert main(["sim", "--drones", "0"]) == 2
    assert "--drones" in capsys.readouterr().err
    assert main(["sim", "--drones", "3", "--mavlink", "udpout://127.0.0.1:24600", "--mavlink", "udpout://127.0.0.1:24601"]) == 2
    assert "--mavlink: given 2 times for 3 drones" in capsys.readouterr().err
    assert main(["sim", "--drones", "2", "--system-id", "2"]) == 2
    assert "--system-id" in capsys.readouterr().err


def test_daemon_configs_carry_the_scene_into_each_drones_frame(tmp_path):
    from core.scene import Scene, scene_from_config

    world_scene = Scene(cylinders=[[9.0, 3.0, 0.3, 8.0]], boxes=[[0.0, 20.0, 10.0, 4.0, 0.3, 6.0]],
                        no_fly=([[-10.0, -10.0], [-6.0, -10.0], [-8.0, -6.0]],))
    members = team_members(2, "activemocap/drone1", SUBJECT)
    urls = ["udpin://127.0.0.1:24601", "udpin://127.0.0.1:24602"]
    paths = write_member_configs(tmp_path / "cfg", members, mavlink_urls=urls, zenoh_endpoint="tcp/127.0.0.1:27447",
                                 subject_position_m=SUBJECT, scene=world_scene, body_radius_m=0.4)
    probes = np.array([[9.0, 3.3, -2.0], [0.0, 17.0, -1.0], [-8.0, -8.0, -3.0], [4.0, 4.0, -2.0]])
    for member, path in zip(members, paths):
        cfg = config.load(path)
        local = scene_from_config(cfg)
        home = np.asarray(member.home_ned_m)
        assert cfg.get_key("scene.body_radius_m") == 0.4
        assert local.num_obstacles == 3
        assert np.allclose(local.obstacle_distances(probes - home), world_scene.obstacle_distances(probes))
    bare = write_member_configs(tmp_path / "bare", members[:1], mavlink_urls=urls[:1], zenoh_endpoint="tcp/127.0.0.1:1",
                                subject_position_m=SUBJECT)
    assert "[scene]" not in bare[0].read_text()


def test_a_members_world_films_among_the_same_obstacles():
    from core.scene import Scene

    scene = Scene(cylinders=[[9.0, 3.0, 0.3, 8.0]])
    world = small_world()
    world = World(world.clip, still_s=world.still_s, scene=scene, body_radius_m=0.5)
    home = np.array([14.0, 0.0, 0.0])
    local = member_world(world, home, seed=1)
    assert local.body_radius_m == 0.5
    assert local.collides(np.array([9.0, 3.4, -2.0]) - home) and not local.collides(np.array([9.0, 4.0, -2.0]) - home)
