"""Run the daemon's own loop in lockstep: simulated time, an in-process vehicle, no sockets.

The daemon has several tasks that each sleep on the clock. ``sim_bridge.lockstep.LockstepClock``
advances the simulation inside every ``sleep_until``, which suits a single driving loop; with
several tasks the first sleeper would drag time forward for all. :class:`EventClock` is a
discrete-event clock over the same :class:`~sim_bridge.lockstep.LockstepSim`: ``sleep_until``
only registers a wake-up; once every task is waiting (the event loop has nothing ready), the
driver advances the simulation to the earliest wake-up and releases it. Frames the simulation
captures on the way go to the daemon's in-memory input (newest only, as over Zenoh).

The daemon code is the real-time daemon's, unchanged: :class:`~service.daemon.app.Daemon` with
``planner_in_thread=False`` (time must not move while the planner thinks).
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import math
from dataclasses import dataclass, field


class EventClock:
    """Discrete-event :class:`~service.daemon.clock.Clock` over a ``LockstepSim``; :meth:`drive` runs it."""

    def __init__(self, sim) -> None:
        self.sim = sim
        self._waiters: list[tuple[float, int, asyncio.Future]] = []
        self._count = itertools.count()
        self.deliveries: list = []
        """Zero-argument callables run one at a time once the loop is idle after a step, the loop settling
        after each: a team's frames reach its members in the team's order, each member done with its
        frame (its plan published) before the next one gets its own, whatever the tasks' scheduling."""

    def now_s(self) -> float:
        return self.sim.now_s

    async def sleep_until(self, t_s: float) -> None:
        if not math.isfinite(t_s):
            raise ValueError(f"lockstep clock: sleep_until needs a finite time, got {t_s!r}")
        if t_s <= self.sim.now_s:
            await asyncio.sleep(0)
            return
        fut = asyncio.get_running_loop().create_future()
        heapq.heappush(self._waiters, (float(t_s), next(self._count), fut))
        await fut

    async def _settle(self, max_rounds: int = 200) -> None:
        loop = asyncio.get_running_loop()
        for _ in range(max_rounds):
            await asyncio.sleep(0)
            ready = getattr(loop, "_ready", None)
            if ready is not None and len(ready) == 0:
                return

    async def drive(self, until, max_time_s: float) -> None:
        """Advance time wake-up by wake-up until ``until()`` is true or the simulation reaches ``max_time_s``."""
        while not until() and self.sim.now_s < max_time_s:
            await self._settle()
            while self._waiters and self._waiters[0][2].done():
                heapq.heappop(self._waiters)
            if not self._waiters:
                await asyncio.sleep(0)
                continue
            t_s, _, fut = heapq.heappop(self._waiters)
            self.sim.advance_to(t_s)
            if not fut.done():
                fut.set_result(None)
            while self._waiters and self._waiters[0][0] <= self.sim.now_s:
                _, _, other = heapq.heappop(self._waiters)
                if not other.done():
                    other.set_result(None)
            if self.deliveries:
                await self._settle()
                while self.deliveries:
                    self.deliveries.pop(0)()
                    await self._settle()


@dataclass
class Episode:
    """A lockstep episode's handles: the daemon, the simulation, the in-process vehicle link, and the truth
    ``{frame_id: (timestamp_s, joints (15, 3))}``."""

    daemon: object
    sim: object
    link: object
    clock: EventClock
    truth: dict = field(default_factory=dict)
    feed: dict = field(default_factory=lambda: {"on": True})
    """``feed["on"] = False`` stops the observations reaching the daemon (the camera link drops)."""


def make_episode(cfg, settings, *, motion: str = "walk", still_s: float = 20.0, seed: int = 0, policy=None,
                 dt_s: float = 0.01, flight_log_path=None, vehicle_config=None, record_frames: bool = False,
                 inputs=None, world_scene=None) -> Episode:
    """The daemon's loop over a lockstep world: emulator ``Vehicle`` in-process, frames straight into the daemon.

    The world's camera keeps the daemon's fixed pitch (``camera.gimbal_pitch_rad``), as with a
    vehicle without a gimbal. ``inputs``: the daemon's input port, whose ``put(msg)`` receives each
    captured frame (default an in-memory :class:`~service.daemon.io.MemoryInputs`). Drive it with
    :func:`run_episode`. When the daemon records its flight (``daemon.record_mcap``), the
    simulation's ground truth goes into the recording too, and with ``record_frames`` a rendered
    JPEG of every frame (as the bridge's ``--render``). ``world_scene``: the obstacles of the world (default the
    daemon's own, ``settings.scene``): they hide joints, and the episode ends as crashed when the vehicle hits one.
    """
    from sim_bridge.emulator.vehicle import Vehicle, VehicleConfig
    from sim_bridge.lockstep import LockstepSim
    from sim_bridge.observe import ObservationNoise
    from sim_bridge.world import World, load_clip

    from core.camera import Intrinsics
    from activemocap.inprocess import InProcessVehicle
    from service.daemon.io import MemoryInputs, MemoryOutputs
    from service.daemon.runner import build_daemon
    from core.messages import Keys, ObservationMsg

    clip = load_clip(motion, rate_hz=settings.loop.frame_rate_hz, still_s=still_s, seed=seed,
                     subject_position_m=cfg.get_key("sim.subject_position_m"),
                     subject_heading_rad=cfg.get_key("sim.subject_heading_rad"))
    world = World(clip, still_s=still_s, intrinsics=Intrinsics.from_config(cfg.section("camera")),
                  noise=ObservationNoise.from_config(cfg.section("observation")), gimbal="fixed",
                  fixed_pitch_rad=settings.gimbal_pitch_rad, camera_offset_body_m=settings.camera_offset_body_m, seed=seed,
                  scene=settings.scene if world_scene is None else world_scene)
    vehicle = Vehicle(vehicle_config or VehicleConfig())
    sim = LockstepSim(world, vehicle, rate_hz=settings.loop.frame_rate_hz, dt_s=dt_s,
                      body_radius_m=float(cfg.get_key("scene.body_radius_m")))
    clock = EventClock(sim)
    inputs, outputs = inputs if inputs is not None else MemoryInputs(), MemoryOutputs()
    episode_truth: dict = {}

    keys = Keys(settings.zenoh.key_prefix)

    def on_capture(capture) -> None:
        episode_truth[capture.frame_id] = (float(capture.observation.timestamp_s), capture.joints_m)
        if daemon.recorder is not None:
            record_capture(daemon.recorder, keys, capture, world, render=record_frames)
        if feed["on"]:
            inputs.put(ObservationMsg.from_observation(capture.observation, include_camera=False))

    feed = {"on": True}
    sim.on_capture(on_capture)
    link = InProcessVehicle(vehicle, clock, settings.vehicle.history_s)
    daemon = build_daemon(cfg, settings, link, clock, inputs, outputs, lockstep=True, policy=policy,
                          flight_log_path=flight_log_path, keep_decisions=True)
    return Episode(daemon, sim, link, clock, episode_truth, feed)


def record_capture(recorder, keys, capture, world, *, render: bool = False) -> None:
    """Record a simulated capture's ground truth (and with ``render`` its rendered JPEG) into a flight recording."""
    recorder.write(keys.ground_truth, capture.ground_truth)
    if render:
        from core.messages import FrameMsg
        from sim_bridge.render import encode_jpeg, render_frame

        k = world.intrinsics
        image = encode_jpeg(render_frame(capture.joints_m, capture.camera, k, obstacles=world.scene))
        recorder.write(keys.frame, FrameMsg(frame_id=capture.frame_id, timestamp_s=capture.observation.timestamp_s,
                                            encoding="jpeg", width_px=k.width_px, height_px=k.height_px, image=image,
                                            intrinsics=k, camera=capture.camera, source=world.source))


async def with_side_task(run_to_end, side: asyncio.Task | None):
    """``await run_to_end()`` (the daemon's run, to its result) while ``side`` runs alongside.

    A side task that failed by then has its exception raised (a test's ``during`` assertion must
    not be lost); it is cancelled and awaited either way.
    """
    try:
        result = await run_to_end()
        if side is not None and side.done() and not side.cancelled() and side.exception() is not None:
            raise side.exception()
        return result
    finally:
        if side is not None:
            side.cancel()
            try:
                await side
            except (asyncio.CancelledError, Exception):  # noqa: BLE001
                pass


async def run_episode(episode: Episode, max_time_s: float = 600.0, during=None):
    """Run the daemon to DONE (or ``max_time_s`` of simulated time, or a crash: ``episode.sim.collision``, then the
    daemon is stopped); ``during(episode)`` is awaited alongside."""
    task = asyncio.create_task(episode.daemon.run(), name="daemon")
    extra = asyncio.create_task(during(episode)) if during is not None else None

    async def run_to_end():
        await episode.clock.drive(lambda: task.done() or episode.sim.collision is not None, max_time_s)
        if not task.done():
            episode.daemon.request_stop("lockstep time limit" if episode.sim.collision is None else "crashed into an obstacle")
            await episode.clock.drive(task.done, max_time_s + 120.0)
        return await task

    try:
        return await with_side_task(run_to_end, extra)
    finally:
        episode.daemon.planner.close()


# --- a team: N daemons on one lockstep clock --------------------------------------------------

@dataclass
class TeamEpisode:
    """A lockstep team: one world, N in-process vehicles (each with its home offset), N real daemons on one
    :class:`EventClock`, their ports joined by a :class:`~service.daemon.io.MemoryBus`.

    ``truth``: ``{frame_id: (timestamp_s, joints (15, 3))}`` (one subject, the same for every member);
    ``feeds[i] = False`` stops member i's camera reaching its daemon; ``stopped[i]``: member i's daemon
    was stopped (:func:`stop_member`)."""

    member_ids: tuple[str, ...]
    daemons: list
    sim: object
    links: list
    clock: EventClock
    bus: object
    inputs: list
    outputs: list
    truth: dict = field(default_factory=dict)
    feeds: list = field(default_factory=list)
    tasks: list = field(default_factory=list)


def team_member_config(cfg, members, index: int, *, home_ned_m, start_bearing_rad: float, subject_ne_m,
                       mode: str = "coordinated", root: str = "activemocap"):
    """Member ``index``'s config: its id and key prefix, its home in the team frame, its start bearing and the
    subject's expected position (``subject_ne_m``, team frame) relative to its own home."""
    home = [float(x) for x in home_ned_m]
    member = members[index]
    return cfg.with_overrides({
        "team.members": list(members), "team.id": member, "zenoh.key_prefix": f"{root}/{member}",
        "team.home_ned_m": home, "team.mode": mode, "mission.start_bearing_rad": float(start_bearing_rad),
        "mission.subject_position_m": [float(subject_ne_m[0]) - home[0], float(subject_ne_m[1]) - home[1]],
    }, source=f"team member {member}")


def make_team_episode(cfgs, world, *, rate_hz: float, physics_dt_s: float, seed: int = 0, outputs=None,
                      flight_log_dir=None, on_capture=None) -> TeamEpisode:
    """N daemons (one per config in ``cfgs``, each a team member: :func:`team_member_config`) over ``world``.

    ``outputs(i, bus, keys)``: member i's output port (default :class:`~service.daemon.io.MemoryOutputs` on the
    bus); ``on_capture(i, capture)``: called for each frame before it reaches member i's daemon.
    Member i's vehicle has seed ``seed + i``. Drive it with :func:`run_team_episode`.
    """
    from activemocap.inprocess import InProcessVehicle
    from core.messages import Keys, ObservationMsg
    from service.daemon.io import MemoryBus, MemoryInputs, MemoryOutputs
    from service.daemon.runner import build_daemon
    from service.daemon.settings import DaemonSettings
    from service.daemon.teamlink import TeamLink
    from sim_bridge.lockstep import TeamLockstepSim, lockstep_vehicle

    settings = [DaemonSettings.from_config(c) for c in cfgs]
    ids = tuple(s.team.id for s in settings)
    if not all(s.team.enabled for s in settings) or len(set(ids)) != len(ids):
        raise ValueError(f"team episode: every config must be a team member with its own team.id, got {ids}")
    vehicles = [lockstep_vehicle(physics_dt_s, start_position_ned_m=(0.0, 0.0, 0.0), seed=int(seed) + i)
                for i in range(len(cfgs))]
    sim = TeamLockstepSim(world, vehicles, [s.team.home_ned_m for s in settings], rate_hz=rate_hz, dt_s=physics_dt_s)
    clock = EventClock(sim)
    bus = MemoryBus(clock)
    episode = TeamEpisode(ids, [], sim, [], clock, bus, [], [], feeds=[True] * len(cfgs))
    for i, (cfg, s) in enumerate(zip(cfgs, settings)):
        keys = Keys(s.zenoh.key_prefix)
        inputs = MemoryInputs()
        out = outputs(i, bus, keys) if outputs is not None else MemoryOutputs(bus=bus, keys=keys)
        bus.subscribe(TeamLink(s).keys, inputs)
        link = InProcessVehicle(vehicles[i], clock, s.vehicle.history_s)
        log_path = None if flight_log_dir is None else f"{flight_log_dir}/{s.team.id}.csv"
        daemon = build_daemon(cfg, s, link, clock, inputs, out, lockstep=True, flight_log_path=log_path, keep_decisions=True)
        episode.inputs.append(inputs)
        episode.outputs.append(out)
        episode.links.append(link)
        episode.daemons.append(daemon)

    def deliver(i: int, capture) -> None:
        episode.truth.setdefault(capture.frame_id, (float(capture.observation.timestamp_s), capture.joints_m))
        if on_capture is not None:
            on_capture(i, capture)
        if episode.feeds[i]:
            msg = ObservationMsg.from_observation(capture.observation, include_camera=False)
            clock.deliveries.append(lambda: episode.inputs[i].put(msg))  # member by member (EventClock.deliveries)

    sim.on_capture(deliver)
    return episode


def stop_member(episode: TeamEpisode, i: int, reason: str = "member stopped") -> None:
    """Member i disappears: its daemon stops, its link to the team goes silent and its camera stops."""
    episode.daemons[i].request_stop(reason)
    episode.bus.down.add(episode.daemons[i].s.zenoh.key_prefix)
    episode.feeds[i] = False


async def run_team_episode(episode: TeamEpisode, max_time_s: float = 600.0, during=None) -> list:
    """Run every member's daemon to DONE (or ``max_time_s`` of simulated time); their results in the team's order.
    ``during(episode)`` is awaited alongside."""
    episode.tasks = [asyncio.create_task(d.run(), name=f"daemon-{m}") for d, m in zip(episode.daemons, episode.member_ids)]
    extra = asyncio.create_task(during(episode)) if during is not None else None

    def all_done() -> bool:
        return all(t.done() for t in episode.tasks)

    async def run_to_end():
        await episode.clock.drive(all_done, max_time_s)
        if not all_done():
            for d, t in zip(episode.daemons, episode.tasks):
                if not t.done():
                    d.request_stop("lockstep time limit")
            await episode.clock.drive(all_done, max_time_s + 120.0)
        return [await t for t in episode.tasks]

    try:
        return await with_side_task(run_to_end, extra)
    finally:
        for d in reversed(episode.daemons):
            d.planner.close()
