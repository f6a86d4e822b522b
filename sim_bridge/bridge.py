"""The simulation bridge: films the world from the vehicle's pose at the frame rate and publishes over Zenoh.

Per frame it publishes, under the drone's :class:`~core.messages.Keys`:

* ``{prefix}/observation``: the :class:`~core.messages.ObservationMsg` (noisy ground truth);
* ``{prefix}/ground_truth``: the :class:`~core.messages.GroundTruthMsg` (evaluation only);
* ``{prefix}/frame``: with ``render``, a JPEG :class:`~core.messages.FrameMsg` of the scene;

and once a second ``{prefix}/health`` (:class:`~core.messages.HealthMsg`, source "sim_bridge").

With ``score`` it also listens to the daemon's ``{prefix}/window`` and ``{prefix}/fused_pose`` and
scores them against the ground truth it published (:class:`AccuracyListener`,
:mod:`core.accuracy`): the sim is the one process that knows both.

With ``follow_mission`` the subject stands still (the clip's first pose) until the daemon's
``{prefix}/mission`` message says ``capturing``, as a person does when told to, and moves from
then on: the calibration and the capture then see the same subject whatever the speed of the
take-off and the orbit. Otherwise the world's own still phase runs from the bridge's start.

The vehicle is any :class:`~sim_bridge.world.PoseSource`: the UDP emulator running in this
process, or an external PX4 read over MAVLink (:mod:`sim_bridge.external`). A frame is skipped
(and counted) while the source has no pose or only one older than ``max_pose_age_s``.
:meth:`Bridge.publish_capture` also serves the lockstep driver, which makes captures itself.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

from core.messages import FrameMsg, FusedPoseMsg, GroundTruthMsg, HealthMsg, Keys, MissionMsg, ObservationMsg, WindowMsg
from core.zenoh_io import IntakeCounts, Publisher, close_quietly, message_decoder, to_received, undeclare_quietly
from core.accuracy import PoseAccuracy
from sim_bridge.lockstep import Clock, RealClock
from sim_bridge.world import Capture, PoseSource, VehiclePose, World, WorldError

log = logging.getLogger(__name__)

MAX_EXTRAPOLATION_S = 0.2
"""The vehicle's pose is extrapolated with its velocity to the frame's instant by at most this, seconds."""


@dataclass
class BridgeCounters:
    """What the bridge did, for its health message and the CLI's exit line."""

    frames: int = 0
    observations: int = 0
    ground_truths: int = 0
    rendered: int = 0
    skipped_no_pose: int = 0
    skipped_stale_pose: int = 0
    render_errors: int = 0
    late_frames: int = 0
    extra: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, int]:
        out = {
            "frame.published": self.frames,
            "observation.published": self.observations,
            "ground_truth.published": self.ground_truths,
            "frame.rendered": self.rendered,
            "frame.skipped_no_pose": self.skipped_no_pose,
            "frame.skipped_stale_pose": self.skipped_stale_pose,
            "frame.render_errors": self.render_errors,
            "frame.late": self.late_frames,
        }
        out.update(self.extra)
        return out


CAPTURING_STATE = "capturing"
"""The daemon's mission state (service.daemon.mission.State.CAPTURING) at which the subject starts moving."""


class MissionFollower:
    """Listens to ``{prefix}/mission`` and remembers whether the daemon's capture has started, and the state it last
    said (thread-safe)."""

    def __init__(self, session, keys: Keys) -> None:
        self.key = keys.mission
        self.intake = IntakeCounts(self.key)
        self._decode = message_decoder(MissionMsg)
        self._capturing = threading.Event()
        self._state: str | None = None
        self._subscriber = session.declare_subscriber(self.key, self._on_sample)

    def _on_sample(self, sample) -> None:
        try:
            item = to_received(sample)
            self.intake.arrived()
            try:
                msg = self._decode(item)
            except ValueError as exc:
                self.intake.reject(item.source, str(exc))
                return
            self._state = msg.state
            if msg.state == CAPTURING_STATE and not self._capturing.is_set():
                log.info("sim bridge: the daemon's mission says %s (%s): the subject starts moving", msg.state, msg.reason)
                self._capturing.set()
        except Exception:  # noqa: BLE001 - a Zenoh callback must not raise
            log.exception("sim bridge: mission handler failed")

    @property
    def capturing(self) -> bool:
        return self._capturing.is_set()

    @property
    def state(self) -> str | None:
        """The mission state the daemon last said (None: nothing heard yet)."""
        return self._state

    def close(self) -> None:
        undeclare_quietly(self._subscriber)
        self._subscriber = None


ACCURACY_REPORT_PERIOD_S = 5.0
"""The running accuracy is logged at most this often, seconds (and only when new frames were scored)."""


class AccuracyListener:
    """Scores the daemon's published poses against the bridge's ground truth (thread-safe).

    Subscribes to ``{prefix}/window`` (:class:`~core.messages.WindowMsg`, one per planned decision: its
    middle frame is the demo's metric) and ``{prefix}/fused_pose`` (:class:`~core.messages.FusedPoseMsg`,
    one per captured frame: the newest frame); :meth:`add_truth` takes each ground truth the bridge
    publishes. The figures: :attr:`accuracy` (:class:`~core.accuracy.PoseAccuracy`), :meth:`summary`.
    """

    def __init__(self, session, keys: Keys, report_period_s: float = ACCURACY_REPORT_PERIOD_S) -> None:
        self.keys = keys
        self.accuracy = PoseAccuracy()
        self.report_period_s = float(report_period_s)
        self.windows = IntakeCounts(keys.window)
        self.fused_poses = IntakeCounts(keys.fused_pose)
        self._lock = threading.Lock()
        self._decode_window = message_decoder(WindowMsg)
        self._decode_fused = message_decoder(FusedPoseMsg)
        self._last_report_s = -math.inf
        self._reported_frames = 0
        self._subscribers = [session.declare_subscriber(keys.window, self._on_window),
                             session.declare_subscriber(keys.fused_pose, self._on_fused)]

    def add_truth(self, truth: GroundTruthMsg) -> None:
        with self._lock:
            self.accuracy.add_truth(truth.frame_id, truth.timestamp_s, truth.joints_m)

    def _receive(self, sample, intake: IntakeCounts, decode):
        item = to_received(sample)
        intake.arrived()
        try:
            return decode(item)
        except ValueError as exc:
            intake.reject(item.source, str(exc))
            return None

    def _on_window(self, sample) -> None:
        try:
            msg = self._receive(sample, self.windows, self._decode_window)
            if msg is not None:
                with self._lock:
                    self.accuracy.add_window(msg.frame_id, msg.times_s, msg.joints_m, msg.current_index)
        except Exception:  # noqa: BLE001 - a Zenoh callback must not raise
            log.exception("sim bridge: window handler failed")

    def _on_fused(self, sample) -> None:
        try:
            msg = self._receive(sample, self.fused_poses, self._decode_fused)
            if msg is not None:
                with self._lock:
                    self.accuracy.add_current(msg.frame_id, msg.timestamp_s, msg.joints_m)
        except Exception:  # noqa: BLE001 - a Zenoh callback must not raise
            log.exception("sim bridge: fused pose handler failed")

    def summary(self) -> dict:
        """:meth:`PoseAccuracy.summary` with what arrived on the two keys (``*_received``, ``*_malformed``)."""
        with self._lock:
            out = self.accuracy.summary()
        out.update(windows_received=self.windows.received, windows_malformed=self.windows.malformed,
                   fused_poses_received=self.fused_poses.received, fused_poses_malformed=self.fused_poses.malformed)
        return out

    def report(self, now_s: float) -> None:
        """Log the running figure, at most once per ``report_period_s`` and only when frames were scored since."""
        if now_s - self._last_report_s < self.report_period_s:
            return
        with self._lock:
            frames, mean = self.accuracy.middle.frames, self.accuracy.middle.mean_m
            current = self.accuracy.current.mean_m
        if frames == self._reported_frames:
            return
        self._last_report_s, self._reported_frames = now_s, frames
        log.info("sim bridge %s: %s", self.keys.prefix, describe_accuracy(frames, mean, current))

    def close(self) -> None:
        for subscriber in self._subscribers:
            undeclare_quietly(subscriber)
        self._subscribers = []


def describe_accuracy(frames: int, mean_m: float | None, current_m: float | None) -> str:
    """One line: the running mean per-joint error at the middle frame over ``frames`` decisions (and at the newest)."""
    if not frames or mean_m is None:
        return "no decision of the daemon scored against the ground truth yet"
    newest = "" if current_m is None else f", {current_m:.3f} m at the newest frame"
    return (f"{frames} decision{'' if frames == 1 else 's'} scored: mean per-joint error {mean_m:.3f} m "
            f"at the window's middle frame{newest}")


def extrapolate(pose: VehiclePose, t_s: float) -> VehiclePose:
    """The pose moved along its velocity to ``t_s`` (by at most :data:`MAX_EXTRAPOLATION_S`; never backwards)."""
    dt = min(max(t_s - pose.time_s, 0.0), MAX_EXTRAPOLATION_S)
    if dt == 0.0:
        return pose
    return replace(pose, time_s=pose.time_s + dt, position_m=pose.position_m + dt * pose.velocity_m_s)


class Bridge:
    """Publishes a :class:`World` seen from a vehicle over an open Zenoh ``session``."""

    def __init__(
        self,
        session,
        keys: Keys,
        world: World,
        *,
        render: bool = False,
        scene=None,
        jpeg_quality: int = 85,
        health_period_s: float = 1.0,
        publish_observations: bool = True,
        follow_mission: bool = False,
        score: bool = False,
    ) -> None:
        if not 1 <= int(jpeg_quality) <= 100:
            raise WorldError(f"sim.jpeg_quality: must be in [1, 100], got {jpeg_quality}")
        self.keys = keys
        self.world = world
        self.render = bool(render)
        self.scene = scene
        """With ``render``: a :class:`~sim_bridge.render_human.HumanScene` draws the frames (None: the capsule figure)."""
        self.jpeg_quality = int(jpeg_quality)
        self.health_period_s = float(health_period_s)
        self.counters = BridgeCounters()
        self._observation = Publisher(session, keys.observation) if publish_observations else None
        self._ground_truth = Publisher(session, keys.ground_truth)
        self._frame = Publisher(session, keys.frame) if self.render else None
        self._health = Publisher(session, keys.health)
        self._last_health_s = -math.inf
        self.mission = MissionFollower(session, keys) if follow_mission else None
        self.scorer = AccuracyListener(session, keys) if score else None
        """With ``score``: the daemon's published poses against this bridge's ground truth."""
        self.motion_started_s: float | None = None
        """Clock time at which the subject started moving (None: still standing)."""

    def has_subscribers(self) -> bool:
        """Whether someone subscribes to the observation, ground-truth (and, rendering, frame) keys (for tests and start-up)."""
        frames = self._frame is None or self._frame.has_subscribers
        observations = self._observation is None or self._observation.has_subscribers
        return observations and self._ground_truth.has_subscribers and frames

    def publish_capture(self, capture: Capture) -> None:
        """Publish one capture's observation (unless a detector node makes them), ground truth and (with ``render``) its JPEG."""
        if self._observation is not None:
            self._observation.publish(ObservationMsg.from_observation(capture.observation, source=self.world.source))
            self.counters.observations += 1
        if self.scorer is not None:  # before the daemon can have a decision on it
            self.scorer.add_truth(capture.ground_truth)
        self._ground_truth.publish(capture.ground_truth)
        self.counters.ground_truths += 1
        if self._frame is not None:
            try:
                from sim_bridge.render import encode_jpeg, render_frame

                if self.scene is None:
                    frame = render_frame(capture.joints_m, capture.camera, self.world.intrinsics, obstacles=self.world.scene)
                else:
                    frame = self.scene.render_capture(capture, self.world)
                image = encode_jpeg(frame, self.jpeg_quality)
                k = self.world.intrinsics
                self._frame.publish(FrameMsg(
                    frame_id=capture.frame_id, timestamp_s=capture.observation.timestamp_s, encoding="jpeg",
                    width_px=k.width_px, height_px=k.height_px, image=image, intrinsics=k, camera=capture.camera,
                    source=self.world.source,
                ))
                self.counters.rendered += 1
            except Exception:  # noqa: BLE001 - a rendering problem must not stop the observations
                self.counters.render_errors += 1
                log.exception("sim bridge: rendering frame %d failed", capture.frame_id)
        self.counters.frames += 1

    def publish_health(self, now_s: float, force: bool = False) -> None:
        """Publish the health message once per ``health_period_s`` (or now, with ``force``); with ``score``,
        log the running accuracy when due (:meth:`AccuracyListener.report`)."""
        if self.scorer is not None:
            self.scorer.report(now_s)
        if force or now_s - self._last_health_s >= self.health_period_s:
            if self.mission is not None:
                self.counters.extra.update(self.mission.intake.counters("mission"))
                self.counters.extra["subject.moving"] = int(self.motion_started_s is not None)
            self._health.publish(HealthMsg(now_s, "sim_bridge", self.counters.as_dict()))
            self._last_health_s = now_s

    async def run(
        self,
        vehicle: PoseSource,
        *,
        rate_hz: float = 5.0,
        clock: Clock | None = None,
        stop: asyncio.Event | None = None,
        max_frames: int | None = None,
        max_pose_age_s: float = 1.0,
    ) -> BridgeCounters:
        """Capture and publish at ``rate_hz`` until ``stop`` is set or ``max_frames`` frames were published.

        Frame ``k`` is due at ``start + k / rate_hz`` on ``clock`` (default :class:`RealClock`); its
        episode time is the clock time since the start (with ``follow_mission``: 0 until the daemon's
        capture starts, then the time since), and its timestamp the clock time. A frame whose slot
        passed while the bridge was busy is not made up for (counted as late).
        """
        return (await run_bridges([(self, vehicle)], rate_hz=rate_hz, clock=clock, stop=stop, max_frames=max_frames,
                                  max_pose_age_s=max_pose_age_s))[0]

    def close(self) -> None:
        close_quietly(self.mission, self.scorer, self._observation, self._ground_truth, self._frame, self._health)


async def run_bridges(
    members: Sequence[tuple[Bridge, PoseSource]],
    *,
    rate_hz: float = 5.0,
    clock: Clock | None = None,
    stop: asyncio.Event | None = None,
    max_frames: int | None = None,
    max_pose_age_s: float = 1.0,
) -> list[BridgeCounters]:
    """Film every (bridge, vehicle) pair at the same frame instants: one frame clock for all the cameras,
    so the drones' frames of one slot share their timestamp (what a multi-view fusion pairs).

    Each bridge numbers its own published frames and counts its own skips; ``max_frames`` is per
    bridge (a bridge that reached it stops publishing; the run ends when all have). The subject
    starts moving when every bridge that follows a mission has heard its daemon say capturing
    (one subject: it waits for the last drone's calibration), episode time 0 then. A vehicle that comes
    within ``world.body_radius_m`` of an obstacle of its world's scene has crashed: an error line says
    where, its counters get ``vehicle.crashed``, and its camera films no more (its episode ends there).
    """
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise WorldError(f"sim.rate_hz: must be > 0, got {rate_hz!r}")
    if not members:
        raise WorldError("sim bridge: no vehicle to film")
    clock = clock or RealClock()
    period = 1.0 / rate_hz
    start = clock.now_s()
    following = [b for b, _ in members if b.mission is not None]
    moving_since = None if following else start
    for b, _ in members:
        b.motion_started_s = moving_since
    slot = 0
    frame_ids = [0] * len(members)

    crashed: set[int] = set()

    def wanted(i: int) -> bool:
        return i not in crashed and (max_frames is None or frame_ids[i] < max_frames)

    while (stop is None or not stop.is_set()) and any(wanted(i) for i in range(len(members))):
        due = start + slot * period
        await clock.sleep_until(due)
        if stop is not None and stop.is_set():
            break
        now = clock.now_s()
        for i, (bridge, vehicle) in enumerate(members):
            if not wanted(i):
                continue
            pose = vehicle.latest_pose()
            if pose is None:
                bridge.counters.skipped_no_pose += 1
            elif now - pose.time_s > max_pose_age_s:
                bridge.counters.skipped_stale_pose += 1
                if bridge.counters.skipped_stale_pose == 1:
                    log.warning("sim bridge %s: vehicle pose is %.2f s old; skipping frames until it is fresh",
                                bridge.keys.prefix, now - pose.time_s)
            elif bridge.world.collides(pose.position_m):
                crashed.add(i)
                bridge.counters.extra["vehicle.crashed"] = 1
                log.error("sim bridge %s: the vehicle crashed into an obstacle at NED (%.2f, %.2f, %.2f) m; "
                          "no more frames from it", bridge.keys.prefix, *pose.position_m)
            else:
                if moving_since is None and all(b.mission.capturing for b in following):
                    moving_since = now
                    for b, _ in members:
                        b.motion_started_s = now
                        b.world.restart_noise()
                episode_s = 0.0 if moving_since is None else now - moving_since
                capture = bridge.world.capture(frame_ids[i], episode_s, extrapolate(pose, now), timestamp_s=now)
                bridge.publish_capture(capture)
                frame_ids[i] += 1
            bridge.publish_health(now)
        next_slot = slot + 1
        behind = int((clock.now_s() - start) // period) + 1
        if behind > next_slot:
            for bridge, _ in members:
                bridge.counters.late_frames += behind - next_slot
            next_slot = behind
        slot = next_slot
    for bridge, _ in members:
        bridge.publish_health(clock.now_s(), force=True)
    return [bridge.counters for bridge, _ in members]


__all__ = ["Bridge", "run_bridges", "BridgeCounters", "MissionFollower", "AccuracyListener", "describe_accuracy", "CAPTURING_STATE", "extrapolate", "MAX_EXTRAPOLATION_S"]
