"""The detector node: frames from Zenoh, the backend on a worker thread, observations back to Zenoh.

Frames arrive in a newest-only mailbox (:mod:`core.zenoh_io`): while the backend works on
one frame, later frames replace each other and only the newest is processed next; the ones
replaced are counted as ``frame.dropped``. Observations go out on ``{prefix}/observation``, the
key the simulation bridge uses, so the daemon cannot tell detector from simulator; the health
counters go out on ``{prefix}/health`` every ``health_period_s`` with source "detector".
With a :class:`~perception.subject_hint.SubjectHint` the node also listens to the daemon's fused
pose (``{prefix}/fused_pose``) and gives the detector its box in each frame, where the zoomed look
searches when the person is lost (``frame.hinted`` counts the frames that had one).

Frame sources: :class:`ZenohFrameSource` (the project's FrameMsg on ``{prefix}/frame``) and
:class:`Ros2FrameSource` (CDR sensor_msgs/CompressedImage from rmw_zenoh or zenoh-bridge-ros2dds).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Protocol

from perception.detector import Detector
from perception.ros2 import RosMessageError, frame_from_cdr, require_rosbags
from core.camera import Intrinsics
from core.messages import FrameMsg, FusedPoseMsg, HealthMsg, Keys
from core.zenoh_io import MailboxClosed, Publisher, close_quietly, subscribe, subscribe_messages

log = logging.getLogger(__name__)

POLL_S = 0.2
"""How often a waiting node checks its stop event, seconds."""


class FrameSource(Protocol):
    """Newest-only frames: ``get(timeout_s)`` (TimeoutError, MailboxClosed), ``counters()``, ``close()``."""

    async def get(self, timeout_s: float | None = None) -> FrameMsg: ...

    def counters(self) -> dict[str, int]: ...

    def close(self) -> None: ...


class ZenohFrameSource:
    """FrameMsg samples (image payload, JSON metadata attachment) on ``keys.frame``."""

    def __init__(self, session, keys: Keys) -> None:
        self.key = keys.frame
        self._sub = subscribe_messages(session, keys.frame, FrameMsg)

    async def get(self, timeout_s: float | None = None) -> FrameMsg:
        return await self._sub.get(timeout_s)

    def counters(self) -> dict[str, int]:
        return self._sub.counters("frame")

    def close(self) -> None:
        self._sub.close()


class Ros2FrameSource:
    """CDR sensor_msgs/msg/CompressedImage samples on ``key`` (see :mod:`perception.ros2` for key names).

    Frame ids count the samples received on the key, from 0, so gaps show the dropped ones.
    """

    def __init__(self, session, key: str, intrinsics: Intrinsics) -> None:
        require_rosbags()
        self.key = key
        self.intrinsics = intrinsics
        self._sub = subscribe(session, key)
        self.malformed = 0

    async def get(self, timeout_s: float | None = None) -> FrameMsg:
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            item = await self._sub.get(left)
            frame_id = self._sub.received - 1
            try:
                return frame_from_cdr(item.payload, frame_id, self.intrinsics)
            except RosMessageError as exc:
                self.malformed += 1
                (log.warning if self.malformed == 1 else log.debug)("ros2 %s: dropped a sample: %s", self.key, exc)

    def counters(self) -> dict[str, int]:
        return {"frame.received": self._sub.received, "frame.dropped": self._sub.dropped, "frame.malformed": self.malformed}

    def close(self) -> None:
        self._sub.close()


class DetectorNode:
    """Runs ``detector`` on the frames of ``source`` and publishes observations and health under ``keys``.

    ``processing_ms`` keeps the last ``history`` per-frame wall times (image decode + backend + publish), ms.
    ``subject_hint``: the daemon's fused pose, a box for each frame (None: the node finds the person alone).
    """

    def __init__(self, session, detector: Detector, keys: Keys, source: FrameSource, *,
                 health_period_s: float = 1.0, history: int = 1000, subject_hint=None) -> None:
        if not health_period_s > 0:
            raise ValueError(f"detector.health_period_s: must be positive, got {health_period_s}")
        self.detector = detector
        self.keys = keys
        self.source = source
        self.health_period_s = float(health_period_s)
        self._observations = Publisher(session, keys.observation)
        self._health = Publisher(session, keys.health)
        self.published = 0
        self.processing_ms: collections.deque[float] = collections.deque(maxlen=history)
        self.subject_hint = subject_hint
        self._fused = subscribe_messages(session, keys.fused_pose, FusedPoseMsg) if subject_hint is not None else None

    def counters(self) -> dict[str, int]:
        out = dict(self.source.counters())
        out.update(self.detector.counters)
        out["observation.published"] = self.published
        if self.subject_hint is not None:
            out["frame.hinted"] = self.subject_hint.used
        return out

    def _hint_for(self, frame: FrameMsg):
        """The box of the daemon's latest fused pose in ``frame`` (None without a hint or a recent pose)."""
        if self._fused is None:
            return None
        msg = self._fused.get_nowait()
        if msg is not None:
            self.subject_hint.update(msg)
        return self.subject_hint.box_for(frame)

    def publish_health(self) -> None:
        self._health.publish(HealthMsg(timestamp_s=time.time(), source="detector", counters=self.counters()))

    async def _health_loop(self) -> None:
        while True:
            await asyncio.sleep(self.health_period_s)
            self.publish_health()

    async def run(self, stop: asyncio.Event | None = None) -> None:
        """Process frames until ``stop`` is set, the source closes, or the task is cancelled."""
        stop = stop or asyncio.Event()
        loop = asyncio.get_running_loop()
        executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="detector-backend")
        health = asyncio.create_task(self._health_loop())
        try:
            while not stop.is_set():
                try:
                    frame = await self.source.get(POLL_S)
                except (TimeoutError, asyncio.TimeoutError):
                    continue
                except MailboxClosed:
                    break
                start = time.perf_counter()
                observation = await loop.run_in_executor(executor, self.detector.detect, frame, self._hint_for(frame))
                self._observations.publish(observation)
                self.published += 1
                self.processing_ms.append((time.perf_counter() - start) * 1e3)
        finally:
            health.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await health
            executor.shutdown(wait=True)
            try:
                self.publish_health()
            except Exception:  # noqa: BLE001 - the session may be closing under us
                log.debug("detector: final health message not sent", exc_info=True)

    def close(self) -> None:
        close_quietly(self.source, self._fused, self._observations, self._health)
