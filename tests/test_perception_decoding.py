"""SimCC and heatmap decoding, and the top-down crop geometry."""

from __future__ import annotations

import numpy as np
import pytest

from perception.crop import Box, box_from_keypoints, crop_matrix, crop_to_image, fit_aspect, full_frame_box
from perception.decoding import DecodingError, decode_heatmaps, decode_simcc


def test_simcc_peak_bins_divided_by_the_split_ratio():
    x = np.zeros((3, 384))
    y = np.zeros((3, 512))
    x[[0, 1, 2], [10, 101, 383]] = [0.9, 0.4, 0.7]
    y[[0, 1, 2], [0, 257, 20]] = [0.8, 0.6, 0.7]
    kp, conf = decode_simcc(x[None], y[None], split_ratio=2.0)
    np.testing.assert_allclose(kp, [[5.0, 0.0], [50.5, 128.5], [191.5, 10.0]])
    np.testing.assert_allclose(conf, [0.8, 0.4, 0.7])  # the weaker axis, as MMPose


def test_simcc_non_positive_and_non_finite_scores_give_zero_confidence():
    x = np.full((2, 8), -1.0)
    y = np.full((2, 8), -1.0)
    x[1] = np.nan
    y[1, 3] = 5.0
    kp, conf = decode_simcc(x, y)
    assert np.all(np.isfinite(kp))
    np.testing.assert_array_equal(conf, [0.0, 0.0])


def test_simcc_scores_above_one_are_clipped():
    x = np.zeros((1, 8)); x[0, 2] = 7.0
    y = np.zeros((1, 8)); y[0, 4] = 3.0
    _, conf = decode_simcc(x, y)
    assert conf[0] == 1.0


def test_heatmap_peak_with_quarter_pixel_refinement_scaled_to_the_input():
    maps = np.zeros((2, 64, 48))
    maps[0, 10, 20] = 0.9
    maps[0, 10, 21] = 0.5   # right neighbour higher than left: +0.25 in x
    maps[0, 11, 20] = 0.3   # lower neighbour higher than upper: +0.25 in y
    maps[1, 0, 47] = 0.6    # on the border: no refinement
    kp, conf = decode_heatmaps(maps[None], input_size_wh=(192, 256))
    np.testing.assert_allclose(kp[0], [(20.25) * 4, (10.25) * 4])
    np.testing.assert_allclose(kp[1], [47 * 4, 0.0])
    np.testing.assert_allclose(conf, [0.9, 0.6])


def test_heatmap_gaussian_recovered_within_a_quarter_cell():
    v, u = np.mgrid[0:64, 0:48]
    centre = (30.3, 17.8)  # (u, v) in heatmap cells
    maps = np.exp(-((u - centre[0]) ** 2 + (v - centre[1]) ** 2) / 8.0)[None]
    kp, _ = decode_heatmaps(maps, input_size_wh=(48, 64))
    assert np.max(np.abs(kp[0] - centre)) <= 0.25 + 1e-9


def test_decoders_refuse_wrong_shapes():
    with pytest.raises(DecodingError, match="simcc"):
        decode_simcc(np.zeros((17, 10)), np.zeros((16, 10)))
    with pytest.raises(DecodingError, match="split_ratio"):
        decode_simcc(np.zeros((17, 10)), np.zeros((17, 10)), split_ratio=0.0)
    with pytest.raises(DecodingError, match="heatmaps"):
        decode_heatmaps(np.zeros((17, 10)), (10, 10))


def test_crop_matrix_maps_the_box_onto_the_crop_and_back():
    box = Box((300.0, 200.0), (120.0, 160.0))
    m = crop_matrix(box, (192, 256))
    corners = np.array([[240.0, 120.0], [360.0, 280.0], [300.0, 200.0]])
    crop = corners @ m[:, :2].T + m[:, 2]
    np.testing.assert_allclose(crop, [[0, 0], [192, 256], [96, 128]])
    np.testing.assert_allclose(crop_to_image(crop, m), corners)


def test_fit_aspect_grows_the_short_side_only():
    box = fit_aspect(Box((10.0, 20.0), (100.0, 100.0)), 0.75)
    assert box.center_px == (10.0, 20.0) and box.size_px == pytest.approx((100.0, 133.333333))
    box = fit_aspect(Box((0.0, 0.0), (30.0, 100.0)), 0.75)
    assert box.size_px == pytest.approx((75.0, 100.0))


def test_box_from_keypoints_pads_and_falls_back_to_the_full_frame():
    kp = np.array([[100.0, 100.0], [200.0, 300.0], [150.0, 200.0], [120.0, 250.0], [900.0, 900.0]])
    conf = np.array([0.9, 0.9, 0.9, 0.9, 0.1])   # the far point is not confident: ignored
    box = box_from_keypoints(kp, conf, 640, 480, padding=1.5)
    assert box.center_px == (150.0, 200.0) and box.size_px == (150.0, 300.0)
    assert box_from_keypoints(kp, np.zeros(5), 640, 480) == full_frame_box(640, 480)
    same = np.tile([[50.0, 50.0]], (5, 1))
    assert box_from_keypoints(same, np.ones(5), 640, 480) == full_frame_box(640, 480)


def test_a_singular_crop_matrix_is_refused():
    with pytest.raises(ValueError, match="not invertible"):
        crop_to_image(np.zeros((1, 2)), np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]))
