"""A second look, zoomed in, where the backend lost a person it had: a crop around the last detection.

MediaPipe's video mode tracks a person from frame to frame; once it loses them it runs its person
detector on the whole frame shrunk to 224x224, where a body 7 m away is some 25 px tall and often
missed (docs/rendering.md). :class:`ZoomFallback` keeps the box of the last frame with a person,
and when the backend finds nobody within ``max_age_frames`` of it, runs a second backend (static
image mode: no tracking state to disturb) on the image cut around that box and enlarged ``zoom``
times, and maps the keypoints back to the frame's pixels. With no recent detection (at the start,
or a person lost for longer) it searches instead: each missed frame looks at the next window of a
grid of overlapping windows of the same size (:func:`search_windows`, the middle ones first), so a
small person anywhere in the frame is found within a few frames. Pure numpy and OpenCV, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.backend import PoseBackend, PoseEstimate
from perception.crop import Box, box_from_keypoints


@dataclass(frozen=True)
class ZoomWindow:
    """The part of the frame a zoomed look sees: top-left corner ``origin_px`` (u, v) and ``size_px`` (w, h), pixels;
    enlarged by ``scale`` into an image of the frame's size."""

    origin_px: tuple[float, float]
    size_px: tuple[float, float]
    scale: float

    def to_frame(self, points_px: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) of the enlarged image -> the frame's pixels."""
        return np.asarray(points_px, dtype=float) / self.scale + np.asarray(self.origin_px)


def zoom_window(box: Box, width_px: int, height_px: int, zoom: float) -> ZoomWindow:
    """The window 1/``zoom`` of the frame's size centred on ``box`` (kept inside the frame), grown to hold the box."""
    if not zoom >= 1.0:
        raise ValueError(f"detector.zoom: must be >= 1, got {zoom}")
    scale = min(float(zoom), width_px / max(box.size_px[0], 1.0), height_px / max(box.size_px[1], 1.0))
    scale = max(scale, 1.0)
    w, h = width_px / scale, height_px / scale
    u0 = float(np.clip(box.center_px[0] - w / 2.0, 0.0, width_px - w))
    v0 = float(np.clip(box.center_px[1] - h / 2.0, 0.0, height_px - h))
    return ZoomWindow((u0, v0), (w, h), scale)


def zoomed_image(image: np.ndarray, window: ZoomWindow) -> np.ndarray:
    """The ``window`` of ``image`` (H, W, 3) enlarged to (H, W, 3) (bilinear), pixel centres kept in register."""
    import cv2

    h, w = image.shape[:2]
    s = window.scale
    u0, v0 = window.origin_px
    # Pixel centres at half-integers (core.camera): x_out + 0.5 = s * (x_in + 0.5 - u0).
    matrix = np.array([[s, 0.0, s * (0.5 - u0) - 0.5], [0.0, s, s * (0.5 - v0) - 0.5]])
    return cv2.warpAffine(image, matrix, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def search_windows(width_px: int, height_px: int, zoom: float) -> list[ZoomWindow]:
    """The windows 1/``zoom`` of the frame that together cover it with half a window of overlap, nearest to the
    centre first: ``ceil(2 zoom - 1)`` per side (3 x 3 at zoom 2)."""
    n = max(1, int(np.ceil(2.0 * zoom - 1.0 - 1e-9)))
    w, h = width_px / zoom, height_px / zoom
    us, vs = np.linspace(w / 2.0, width_px - w / 2.0, n), np.linspace(h / 2.0, height_px - h / 2.0, n)
    centres = sorted(((u, v) for v in vs for u in us),
                     key=lambda c: (abs(c[1] - height_px / 2.0) / height_px + abs(c[0] - width_px / 2.0) / width_px, c[1], c[0]))
    return [zoom_window(Box((float(u), float(v)), (w, h)), width_px, height_px, zoom) for u, v in centres]


class ZoomFallback:
    """``backend`` on the frame; where it finds nobody, ``fallback`` on the zoomed window around the last person.

    ``search``: with no detection in the last ``max_age_frames`` frames, look at the :func:`search_windows` in turn
    (or, given a ``hint`` box, around it). ``counters``: ``frame.zoom_tried`` (zoomed looks), ``frame.zoom_found``
    (those that found the person), ``frame.zoom_hinted`` (looks around a hint).
    """

    takes_hint = True
    """:meth:`estimate` takes a ``hint`` box (the :class:`~perception.detector.Detector` passes one where it has it)."""

    def __init__(self, backend: PoseBackend, fallback: PoseBackend, *, zoom: float = 2.0, max_age_frames: int = 10,
                 min_confidence: float = 0.3, search: bool = True) -> None:
        if not zoom >= 1.0:
            raise ValueError(f"detector.zoom: must be >= 1, got {zoom}")
        if max_age_frames < 1:
            raise ValueError(f"detector.zoom_max_age_frames: must be >= 1, got {max_age_frames}")
        self.backend = backend
        self.fallback = fallback
        self.name = backend.name
        self.zoom = float(zoom)
        self.max_age_frames = int(max_age_frames)
        self.min_confidence = float(min_confidence)
        self._box: Box | None = None
        self._age = 0
        self.search = bool(search)
        self._searched = 0
        self.counters = {"frame.zoom_tried": 0, "frame.zoom_found": 0, "frame.zoom_hinted": 0}

    def estimate(self, image_bgr: np.ndarray, hint: Box | None = None) -> PoseEstimate:
        """The backend's estimate; where it finds nobody, the zoomed look around the last person, else around
        ``hint`` (a box where the person is expected, pixels), else at the next search window."""
        h, w = image_bgr.shape[:2]
        estimate = self.backend.estimate(image_bgr)
        if not estimate.found:
            if self._box is not None and self._age < self.max_age_frames:
                estimate = self._zoomed(image_bgr, zoom_window(self._box, w, h, self.zoom))
            elif hint is not None:
                self.counters["frame.zoom_hinted"] += 1
                estimate = self._zoomed(image_bgr, zoom_window(hint, w, h, self.zoom))
            elif self.search:
                windows = search_windows(w, h, self.zoom)
                estimate = self._zoomed(image_bgr, windows[self._searched % len(windows)])
                self._searched += 1
        self._remember(estimate, w, h)
        return estimate

    def _zoomed(self, image_bgr: np.ndarray, window: ZoomWindow) -> PoseEstimate:
        self.counters["frame.zoom_tried"] += 1
        found = self.fallback.estimate(zoomed_image(image_bgr, window))
        if not found.found:
            return found
        self.counters["frame.zoom_found"] += 1
        return PoseEstimate(window.to_frame(found.keypoints_px), found.confidence, found.lift_m, found.lift_confidence)

    def _remember(self, estimate: PoseEstimate, w: int, h: int) -> None:
        box = box_from_keypoints(estimate.keypoints_px, estimate.confidence, w, h, min_confidence=self.min_confidence)
        if estimate.found and box.size_px != (float(w), float(h)):
            self._box, self._age = box, 0
        else:
            self._age += 1

    def close(self) -> None:
        for backend in (self.backend, self.fallback):
            backend.close()
