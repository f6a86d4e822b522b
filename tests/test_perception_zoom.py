"""perception/zoom.py: the zoomed second look around the last detection, with stand-in backends (no mediapipe)."""

from __future__ import annotations

import numpy as np
import pytest

from perception.backend import PoseEstimate
from perception.crop import Box, box_from_keypoints
from perception.zoom import ZoomFallback, search_windows, zoom_window, zoomed_image

W, H = 320, 240


class Scripted:
    """A backend that finds the person at ``keypoints_px`` in the frames its ``found`` list says (in order)."""

    name = "scripted"

    def __init__(self, found, keypoints_px):
        self.found = list(found)
        self.keypoints_px = np.asarray(keypoints_px, dtype=float)
        self.images = []

    def estimate(self, image_bgr):
        self.images.append(image_bgr)
        if self.found.pop(0):
            return PoseEstimate(self.keypoints_px, np.full(15, 0.9))
        return PoseEstimate.nothing(image_bgr.shape[1], image_bgr.shape[0])

    def close(self):
        pass


def _person(center=(100.0, 80.0), half=(10.0, 20.0)):
    rng = np.random.default_rng(0)
    return np.asarray(center) + rng.uniform(-1.0, 1.0, (15, 2)) * np.asarray(half)


def test_the_window_maps_enlarged_pixels_back_to_the_frame():
    window = zoom_window(Box((100.0, 80.0), (20.0, 40.0)), W, H, 2.0)
    assert window.scale == 2.0 and window.size_px == (160.0, 120.0)
    assert window.origin_px == (20.0, 20.0)
    np.testing.assert_allclose(window.to_frame([[0.0, 0.0], [320.0, 240.0]]), [[20.0, 20.0], [180.0, 140.0]])


def test_the_window_stays_inside_the_frame_and_holds_a_large_box():
    edge = zoom_window(Box((5.0, 230.0), (10.0, 10.0)), W, H, 2.0)
    assert edge.origin_px == (0.0, 120.0)
    big = zoom_window(Box((160.0, 120.0), (300.0, 100.0)), W, H, 4.0)
    assert big.size_px[0] >= 300.0 and big.scale == pytest.approx(320.0 / 300.0)


def test_the_enlarged_image_keeps_pixel_centres_in_register():
    image = np.zeros((H, W, 3), dtype=np.uint8)
    image[60, 90] = 255  # pixel centre (90.5, 60.5)
    window = zoom_window(Box((100.0, 80.0), (20.0, 40.0)), W, H, 2.0)
    zoomed = zoomed_image(image, window)
    v, u = np.unravel_index(np.argmax(zoomed[..., 0]), zoomed.shape[:2])
    np.testing.assert_allclose(window.to_frame([[u + 0.5, v + 0.5]])[0], [90.5, 60.5], atol=0.5)


def test_a_lost_person_is_found_again_in_the_zoomed_window_and_placed_in_frame_pixels():
    person = _person()
    window = zoom_window(box_from_keypoints(person, np.full(15, 0.9), W, H), W, H, 2.0)
    enlarged = (person - window.origin_px) * window.scale  # where the fallback sees them
    main = Scripted([True, False, False], person)
    fallback = Scripted([True, False], enlarged)
    zoom = ZoomFallback(main, fallback, zoom=2.0, max_age_frames=5)
    image = np.zeros((H, W, 3), dtype=np.uint8)
    zoom.estimate(image)
    second = zoom.estimate(image)
    assert second.found and len(fallback.images) == 1
    np.testing.assert_allclose(second.keypoints_px, person, atol=1e-9)
    assert not zoom.estimate(image).found  # the fallback missed too: nothing is made up
    assert zoom.counters == {"frame.zoom_tried": 2, "frame.zoom_found": 1, "frame.zoom_hinted": 0}


def test_no_zoomed_look_without_a_recent_detection():
    main = Scripted([False, True, False, False, False], _person())
    fallback = Scripted([False] * 5, _person())
    zoom = ZoomFallback(main, fallback, zoom=2.0, max_age_frames=2, search=False)
    image = np.zeros((H, W, 3), dtype=np.uint8)
    for _ in range(5):
        zoom.estimate(image)
    assert zoom.counters["frame.zoom_tried"] == 2  # never before the first detection, nor 2 frames after the last


def test_with_nobody_seen_yet_the_search_covers_the_frame_middle_first():
    windows = search_windows(W, H, 2.0)
    assert len(windows) == 9
    assert windows[0].origin_px == (80.0, 60.0)  # the centre window first
    assert {w.origin_px for w in windows} == {(u, v) for u in (0.0, 80.0, 160.0) for v in (0.0, 60.0, 120.0)}
    person = _person(center=(280.0, 200.0))
    fallback_hits = [w.origin_px == (160.0, 120.0) for w in windows]
    main = Scripted([False] * 9, person)
    fallback = Scripted(fallback_hits, (person - (160.0, 120.0)) * 2.0)
    zoom = ZoomFallback(main, fallback, zoom=2.0)
    image = np.zeros((H, W, 3), dtype=np.uint8)
    results = [zoom.estimate(image) for _ in range(9)]
    first = next(i for i, r in enumerate(results) if r.found)
    assert first == fallback_hits.index(True)
    np.testing.assert_allclose(results[first].keypoints_px, person, atol=1e-9)


def test_bad_settings_are_named():
    with pytest.raises(ValueError, match="detector.zoom"):
        ZoomFallback(Scripted([], _person()), Scripted([], _person()), zoom=0.5)
    with pytest.raises(ValueError, match="zoom_max_age_frames"):
        ZoomFallback(Scripted([], _person()), Scripted([], _person()), max_age_frames=0)


def test_a_hint_is_searched_before_the_grid_and_only_where_the_own_box_is_stale():
    person = _person(center=(280.0, 200.0))
    hint = box_from_keypoints(person, np.full(15, 0.9), W, H)
    window = zoom_window(hint, W, H, 2.0)
    main = Scripted([False, False], person)
    fallback = Scripted([True, False], (person - window.origin_px) * window.scale)
    zoom = ZoomFallback(main, fallback, zoom=2.0)
    image = np.zeros((H, W, 3), dtype=np.uint8)
    found = zoom.estimate(image, hint=hint)
    assert found.found and zoom.counters["frame.zoom_hinted"] == 1  # the grid's centre window would have missed it
    np.testing.assert_allclose(found.keypoints_px, person, atol=1e-9)
    zoom.estimate(image, hint=Box((10.0, 10.0), (20.0, 20.0)))  # lost again: its own fresh box wins over a hint
    assert zoom.counters["frame.zoom_hinted"] == 1 and zoom.counters["frame.zoom_tried"] == 2


def test_the_detector_hands_the_hint_to_a_backend_that_takes_one_only():
    from core.camera import Intrinsics
    from core.messages import FrameMsg
    from perception.detector import Detector

    class Plain(Scripted):
        def estimate(self, image_bgr):  # no hint argument: it must never get one
            return super().estimate(image_bgr)

    import cv2

    jpeg = cv2.imencode(".jpg", np.zeros((H, W, 3), dtype=np.uint8))[1].tobytes()
    frame = FrameMsg(frame_id=1, timestamp_s=0.0, encoding="jpeg", width_px=W, height_px=H, image=jpeg,
                     intrinsics=Intrinsics(width_px=W, height_px=H, focal_px=200.0))
    plain = Detector(Plain([False], _person()))
    plain.detect(frame, hint=Box((100.0, 80.0), (20.0, 40.0)))
    assert plain.counters["frame.backend_error"] == 0
    person = _person(center=(280.0, 200.0))
    hint = box_from_keypoints(person, np.full(15, 0.9), W, H)
    window = zoom_window(hint, W, H, 2.0)
    zoom = ZoomFallback(Scripted([False], person), Scripted([True], (person - window.origin_px) * window.scale))
    observation = Detector(zoom).detect(frame, hint=hint)
    assert np.count_nonzero(observation.confidence) > 0 and zoom.counters["frame.zoom_hinted"] == 1
