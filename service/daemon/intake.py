"""Observation intake: each observation gets its camera pose from the vehicle's telemetry at the frame's
timestamp, counts as "subject seen" when enough joints are confident, and the newest goes to the planner.

The intake never blocks on the planner: a one-slot mailbox keeps only the newest posed observation,
and one that a busy planner never took is counted (``observation.skipped_by_planner``).
"""

from __future__ import annotations

import asyncio

from core.camera import camera_pose_from_drone

FRAMES_REMEMBERED = 10000
"""Arrival times kept for the latency figures, frames (the oldest are forgotten first)."""


class ObservationIntake:
    """``vehicle``: the :class:`~service.daemon.vehicle.VehicleLink` (its pose history); ``warn(kind, message,
    *args)``: the daemon's once-per-kind warning; ``counters``: the daemon's counters."""

    def __init__(self, settings, vehicle, clock, counters, warn, on_posed=None):
        self.s = settings
        self.on_posed = on_posed
        """A team: called with each posed observation that sees the subject (the daemon shares it with the others)."""
        self.vehicle = vehicle
        self.clock = clock
        self.counters = counters
        self._warn = warn
        self.gimbal_pitch_rad = settings.gimbal_pitch_rad
        """The camera's pitch for the next frames: fixed, or where the gimbal was last aimed."""
        self.last_seen_s: float | None = None
        self.frame_received_s: dict[int, float] = {}
        """Per posed frame: when it arrived, seconds (the start of the frame-to-setpoint latency)."""
        self.mailbox = None

    def camera_for(self, timestamp_s: float):
        """The camera pose at ``timestamp_s`` from the vehicle's pose history, or None across a telemetry gap."""
        position, yaw, gap = self.vehicle.history.at(timestamp_s)
        if gap > self.s.vehicle.max_pose_gap_s:
            return None
        return camera_pose_from_drone(position, yaw, self.gimbal_pitch_rad, self.s.camera_offset_body_m)

    def pose(self, msg):
        """The observation with the camera pose from telemetry at its timestamp, or None (counted) if unusable."""
        try:
            camera = self.camera_for(msg.timestamp_s)
        except LookupError:
            camera = None
        if camera is None:
            self._warn("observation.no_pose", "frame %d at %.3f s has no vehicle pose near it", msg.frame_id, msg.timestamp_s)
            return None
        obs = msg.to_observation(camera)
        if int((obs.confidence > 0).sum()) < self.s.mission.min_confident_joints:
            self.counters["observation.subject_not_seen"] += 1
            return None
        self.last_seen_s = self.clock.now_s()
        if self.on_posed is not None:
            try:
                self.on_posed(obs)
            except Exception as exc:  # noqa: BLE001 - sharing a frame never costs the frame
                self._warn("team.observation.publish_failed", "cannot share frame %d with the team: %s", obs.frame_id, exc)
        self.frame_received_s[obs.frame_id] = self.last_seen_s
        if len(self.frame_received_s) > FRAMES_REMEMBERED:
            self.frame_received_s.pop(next(iter(self.frame_received_s)))
        return obs

    async def run(self, inputs, handle) -> None:
        """Receive from ``inputs`` forever; ``handle(obs)`` (awaited) gets the newest posed observation."""
        from core.zenoh_io import NewestMailbox

        self.mailbox = NewestMailbox()
        consumer = asyncio.create_task(self._hand_on(handle), name="planner")
        try:
            while True:
                msg = await inputs.next_observation(0.25)
                if msg is None:
                    continue
                try:
                    obs = self.pose(msg)
                except Exception as exc:  # noqa: BLE001 - the loop never dies on one frame
                    self._warn("observation.failed", "observation %s failed: %s", getattr(msg, "frame_id", "?"), exc)
                    continue
                if obs is not None:
                    self.mailbox.put(obs)
        finally:
            consumer.cancel()
            try:
                await consumer
            except (asyncio.CancelledError, Exception):  # noqa: BLE001
                pass

    async def _hand_on(self, handle) -> None:
        while True:
            obs = await self.mailbox.get()
            try:
                await handle(obs)
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # noqa: BLE001 - the loop never dies on one frame
                self._warn("observation.failed", "observation %s failed: %s", obs.frame_id, exc)

    def skipped(self) -> int | None:
        """Posed observations the planner never took (a newer one replaced them), or None before :meth:`run`."""
        return None if self.mailbox is None else self.mailbox.dropped
