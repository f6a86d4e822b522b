"""One frame in, one observation out: image decoding, the backend, the lift, the message.

This is the node's synchronous core, with no I/O: :class:`Detector` turns a
:class:`core.messages.FrameMsg` into the :class:`core.messages.ObservationMsg` the daemon
consumes, with the frame's id, timestamp, intrinsics and camera pose. A frame whose image does
not decode, has another size than its metadata says, or in which the backend finds no person
still gets an observation, with zero confidences, and is counted; a backend that raises on a
frame, or whose estimate the observation message refuses, is counted too. Joints placed outside
the image get zero confidence. Nothing here raises for bad image data.
"""

from __future__ import annotations

import logging
from collections import Counter

import numpy as np

from perception.backend import PoseBackend, PoseEstimate
from perception.lift import Lifter, observation_lift
from core.camera import in_image
from core.joint_offsets import JointOffsets
from core.messages import FrameMsg, MessageError, ObservationMsg
from core.skeleton import NUM_JOINTS

log = logging.getLogger(__name__)


COUNTERS = ("frame.processed", "frame.bad_image", "frame.no_person", "frame.backend_error", "frame.lift_error")


class FrameError(ValueError):
    """A frame's image cannot be used; the message says why."""


def decode_image(frame: FrameMsg) -> np.ndarray:
    """The frame's image as (H, W, 3) uint8 BGR; FrameError when it does not decode or its size is not the metadata's."""
    import cv2

    buffer = np.frombuffer(frame.image, dtype=np.uint8)
    image = cv2.imdecode(buffer, cv2.IMREAD_COLOR) if buffer.size else None
    if image is None:
        raise FrameError(f"frame {frame.frame_id}: {frame.encoding} image does not decode ({buffer.size} bytes)")
    if image.shape[:2] != (frame.height_px, frame.width_px):
        raise FrameError(
            f"frame {frame.frame_id}: image is {image.shape[1]}x{image.shape[0]}, metadata says {frame.width_px}x{frame.height_px}"
        )
    return image


class Detector:
    """A backend wrapped into FrameMsg -> ObservationMsg, with counters.

    The lift is the ``lifter``'s when given, else the backend's own (``backend_lift``), else none.
    ``offsets``: where the backend's joints sit on the body against the project's
    (:class:`core.joint_offsets.JointOffsets`, ``detector.joint_offsets_file``), taken off each detection.
    ``counters`` (name -> count): ``frame.processed`` (observations made), ``frame.bad_image``
    (did not decode or wrong size), ``frame.no_person`` (backend found nobody),
    ``frame.backend_error`` (backend raised), ``frame.lift_error`` (lifter raised).
    """

    def __init__(self, backend: PoseBackend, source: str | None = None, *, lifter: Lifter | None = None,
                 backend_lift: bool = True, offsets: JointOffsets | None = None) -> None:
        self.backend = backend
        self.offsets = offsets
        self.source = source or backend.name
        self.lifter = lifter
        self.backend_lift = backend_lift
        # Every counter exists from the start: the health message has a stable set, and the loop
        # thread can read the dict while the worker thread increments it (no change of size).
        self.counters: Counter[str] = Counter({name: 0 for name in COUNTERS})

    def detect(self, frame: FrameMsg, hint=None) -> ObservationMsg:
        """The observation of ``frame``. ``hint``: a :class:`~perception.crop.Box` where the person is expected
        (the daemon's fused pose in this frame), for a backend that searches (``takes_hint``); else unused."""
        estimate = self._estimate(frame, hint)
        try:
            observation = self._observation(frame, estimate)
        except MessageError as exc:  # e.g. a lift of kilometres: treat as a failed backend
            self._count("frame.backend_error", "frame %d: backend %s gave an unusable estimate: %s",
                        frame.frame_id, self.backend.name, exc)
            observation = self._observation(frame, PoseEstimate.nothing(frame.width_px, frame.height_px))
        self.counters["frame.processed"] += 1
        return observation

    def _observation(self, frame: FrameMsg, estimate: PoseEstimate) -> ObservationMsg:
        # A joint the backend placed outside the image (a padded crop reaches past the border) is not seen.
        confidence = np.where(in_image(estimate.keypoints_px, frame.intrinsics), estimate.confidence, 0.0)
        lift, lift_confidence = self._lift(frame, estimate, confidence)
        keypoints = estimate.keypoints_px
        if self.offsets is not None and np.any(confidence > 0):
            keypoints, lift = self.offsets.correct(keypoints, confidence, lift, lift_confidence)
        return ObservationMsg(
            frame_id=frame.frame_id,
            timestamp_s=frame.timestamp_s,
            keypoints_px=keypoints,
            confidence=confidence,
            lift_m=lift,
            lift_confidence=lift_confidence,
            intrinsics=frame.intrinsics,
            camera=frame.camera,
            source=self.source,
        )

    def _lift(self, frame: FrameMsg, estimate: PoseEstimate, confidence: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        nothing = (np.zeros((NUM_JOINTS, 3)), np.zeros(NUM_JOINTS))
        if self.lifter is None:
            return observation_lift(estimate) if self.backend_lift else nothing
        if not np.any(confidence > 0):
            return nothing
        try:
            return self.lifter.lift(estimate.keypoints_px, confidence, frame.intrinsics)
        except Exception as exc:  # a lifter failing on one frame must not stop the stream
            self._count("frame.lift_error", "frame %d: lifter %s failed: %s", frame.frame_id, self.lifter.name, exc)
            return nothing

    def _estimate(self, frame: FrameMsg, hint=None) -> PoseEstimate:
        nothing = PoseEstimate.nothing(frame.width_px, frame.height_px)
        try:
            image = decode_image(frame)
        except FrameError as exc:
            self._count("frame.bad_image", "%s", exc)
            return nothing
        try:
            if hint is not None and getattr(self.backend, "takes_hint", False):
                estimate = self.backend.estimate(image, hint=hint)
            else:
                estimate = self.backend.estimate(image)
        except Exception as exc:  # a backend failing on one frame must not stop the stream
            self._count("frame.backend_error", "frame %d: backend %s failed: %s", frame.frame_id, self.backend.name, exc)
            return nothing
        if not estimate.found:
            self.counters["frame.no_person"] += 1
        return estimate

    def _count(self, counter: str, message: str, *args) -> None:
        """Count a bad frame; log the first of each kind as a warning, later ones at debug level (no log floods)."""
        self.counters[counter] += 1
        (log.warning if self.counters[counter] == 1 else log.debug)(message, *args)
