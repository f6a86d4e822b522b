"""Decoding a top-down pose network's raw outputs into keypoints in its input crop's pixels.

Two output kinds are common:

* SimCC (RTMPose): for each of K joints a 1D score over ``W * split_ratio`` horizontal bins and
  one over ``H * split_ratio`` vertical bins; the joint sits at the best bin / split_ratio.
* Heatmaps (SimpleBaseline, HRNet, ViTPose): one (h, w) map per joint, usually at a quarter of
  the input resolution; the joint sits at the peak, refined a quarter pixel towards the higher
  neighbour (the usual sub-pixel step), and scaled to the input size.

Confidences are the peak scores clipped to [0, 1] (for SimCC the lower of the two axes' peaks,
as MMPose does); a joint with no positive peak gets 0. Everything is pure numpy and vectorised
over joints; non-finite outputs are treated as "no evidence" rather than propagated.
"""

from __future__ import annotations

import numpy as np


class DecodingError(ValueError):
    """The network's output does not have the shape the decoder was configured for."""


def _finite(scores: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(scores), scores, -np.inf)


def decode_simcc(simcc_x: np.ndarray, simcc_y: np.ndarray, split_ratio: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints (K, 2) in input pixels and confidences (K,) from SimCC scores (K, Wx) and (K, Hy).

    A leading batch axis of size 1 is accepted and dropped.
    """
    x = np.asarray(simcc_x, dtype=float)
    y = np.asarray(simcc_y, dtype=float)
    if x.ndim == 3 and x.shape[0] == 1:
        x = x[0]
    if y.ndim == 3 and y.shape[0] == 1:
        y = y[0]
    if x.ndim != 2 or y.ndim != 2 or x.shape[0] != y.shape[0] or x.shape[1] < 1 or y.shape[1] < 1:
        raise DecodingError(f"simcc: expected (K, Wx) and (K, Hy) outputs, got {x.shape} and {y.shape}")
    if not split_ratio > 0:
        raise DecodingError(f"simcc: split_ratio must be positive, got {split_ratio}")
    x, y = _finite(x), _finite(y)
    ix, iy = np.argmax(x, axis=1), np.argmax(y, axis=1)
    rows = np.arange(x.shape[0])
    score = np.minimum(x[rows, ix], y[rows, iy])
    keypoints = np.stack([ix, iy], axis=-1) / float(split_ratio)
    confidence = np.where(score > 0, np.clip(score, 0.0, 1.0), 0.0)
    return keypoints, confidence


def decode_heatmaps(heatmaps: np.ndarray, input_size_wh: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints (K, 2) in input pixels and confidences (K,) from heatmaps (K, h, w).

    A heatmap pixel (i, j) maps to input pixel (j * W / w, i * H / h), the convention of
    MMPose's MSRA codec. A leading batch axis of size 1 is accepted and dropped.
    """
    maps = np.asarray(heatmaps, dtype=float)
    if maps.ndim == 4 and maps.shape[0] == 1:
        maps = maps[0]
    if maps.ndim != 3 or maps.shape[1] < 1 or maps.shape[2] < 1:
        raise DecodingError(f"heatmaps: expected (K, h, w) output, got {maps.shape}")
    k, h, w = maps.shape
    maps = _finite(maps)
    flat = maps.reshape(k, -1)
    best = np.argmax(flat, axis=1)
    score = flat[np.arange(k), best]
    iy, ix = np.divmod(best, w)
    # Quarter-pixel refinement towards the higher neighbour (inside the map only).
    rows = np.arange(k)
    left = maps[rows, iy, np.maximum(ix - 1, 0)]
    right = maps[rows, iy, np.minimum(ix + 1, w - 1)]
    up = maps[rows, np.maximum(iy - 1, 0), ix]
    down = maps[rows, np.minimum(iy + 1, h - 1), ix]
    with np.errstate(invalid="ignore"):
        dx = np.where((ix > 0) & (ix < w - 1), np.sign(np.nan_to_num(right - left, posinf=1.0, neginf=-1.0)), 0.0)
        dy = np.where((iy > 0) & (iy < h - 1), np.sign(np.nan_to_num(down - up, posinf=1.0, neginf=-1.0)), 0.0)
    u = (ix + 0.25 * dx) * (input_size_wh[0] / w)
    v = (iy + 0.25 * dy) * (input_size_wh[1] / h)
    confidence = np.where(score > 0, np.clip(score, 0.0, 1.0), 0.0)
    return np.stack([u, v], axis=-1), confidence
