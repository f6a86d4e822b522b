"""Observation intake: each observation gets its camera pose from the vehicle's telemetry at the frame's
timestamp, counts as "subject seen" when enough joints are confident, and the newest goes to the planner.

The intake never blocks on the planner: a one-slot mailbox keeps only the newest posed observation,
and one that a busy planner never took is counted (``observation.skipped_by_planner``).
"""

from __future__ import annotations

import asyncio
import math
from collections import deque

import numpy as np

from core.camera import camera_pose_from_drone

FRAMES_REMEMBERED = 10000
"""Arrival times kept for the latency figures, frames (the oldest are forgotten first)."""

SENDER_PITCH_FRAMES = 25
"""Frames over which a sender's camera pitch is compared with the daemon's (5 s at 5 Hz: a gimbal's slew passes)."""

SENDER_PITCH_TOLERANCE_RAD = math.radians(1.0)
"""A sender's camera pitch further than this from the daemon's, as the median over :data:`SENDER_PITCH_FRAMES`,
is warned about: 1 degree is 9 px at f = 512 px."""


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
        self._pitch_offsets: deque[float] = deque(maxlen=SENDER_PITCH_FRAMES)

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
        if msg.camera is not None:
            self._compare_pitch(msg, camera)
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

    def _compare_pitch(self, msg, camera) -> None:
        """A sender that says which camera it filmed with (the simulation bridge does) but whose pitch stays off the
        one the daemon computes (its gimbal's, or ``camera.gimbal_pitch_rad``): counted and warned once. The fusion
        keeps the daemon's camera; a pitch the daemon does not know puts the subject off by the angle times the
        distance (a bridge aiming at the pelvis: 1-6 degrees, a calibration refused at 14-15 px against PX4)."""
        self._pitch_offsets.append(_pitch_rad(msg.camera) - _pitch_rad(camera))
        if len(self._pitch_offsets) < SENDER_PITCH_FRAMES:
            return
        off = float(np.median(self._pitch_offsets))
        if abs(off) > SENDER_PITCH_TOLERANCE_RAD:
            self._warn("observation.camera_pitch_differs",
                       "frame %d: its sender filmed with a camera pitch %.1f deg off the daemon's %.1f deg (median over "
                       "%d frames); the daemon fuses with its own (its gimbal's, or camera.gimbal_pitch_rad), so the "
                       "poses will be off: film with the pitch the daemon assumes (activemocap sim --gimbal fixed)",
                       msg.frame_id, math.degrees(off), math.degrees(_pitch_rad(camera)), SENDER_PITCH_FRAMES)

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


def _pitch_rad(camera) -> float:
    """The camera's pitch, radians, positive up (NED: the optical axis' down component is negative)."""
    return float(math.asin(float(np.clip(-camera.optical_axis[2], -1.0, 1.0))))
