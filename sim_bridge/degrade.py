"""Optional camera-image degradations of rendered frames: motion blur over the exposure and sensor noise.

Both default off (``sim.render_exposure_s = 0``, ``sim.render_noise_std = 0``); JPEG compression
is the third (``sim.jpeg_quality``). The blur is one linear kernel over the whole image along
the image motion of the subject's pelvis during the exposure (the drone's and the subject's
speed together): right for the subject, which a detector looks at, an approximation for the
background. The noise is Gaussian per pixel and channel, drawn from a seed and the frame id, so
the same episode renders the same frames.
"""

from __future__ import annotations

import numpy as np

MAX_BLUR_PX = 64.0
"""A blur streak is cut to this length, pixels (a frame of a fast fly-by is a smear anyway)."""


def motion_blur(image: np.ndarray, streak_px: np.ndarray) -> np.ndarray:
    """``image`` (H, W, 3) uint8 averaged along the streak (2,) pixels (u, v) centred on each pixel."""
    import cv2

    streak = np.asarray(streak_px, dtype=float)
    if streak.shape != (2,) or not np.all(np.isfinite(streak)):
        raise ValueError(f"motion_blur: streak_px must be finite (2,), got {streak!r}")
    length = float(np.hypot(*streak))
    if length < 1.0:
        return image
    if length > MAX_BLUR_PX:
        streak *= MAX_BLUR_PX / length
        length = MAX_BLUR_PX
    size = int(np.ceil(length)) | 1
    kernel = np.zeros((size, size), dtype=np.float32)
    c = size // 2
    for s in np.linspace(-0.5, 0.5, 4 * size):
        kernel[int(round(c + s * streak[1])), int(round(c + s * streak[0]))] += 1.0
    return cv2.filter2D(image, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REPLICATE)


def sensor_noise(image: np.ndarray, std: float, seed: int, frame_id: int) -> np.ndarray:
    """``image`` (H, W, 3) uint8 plus Gaussian noise of ``std`` grey levels, drawn from (seed, frame_id)."""
    if not (np.isfinite(std) and std >= 0.0):
        raise ValueError(f"sim.render_noise_std: must be >= 0, got {std}")
    if std == 0.0:
        return image
    rng = np.random.default_rng([int(seed), int(frame_id), 0x4E01])
    noisy = image.astype(np.float32) + rng.normal(0.0, std, image.shape).astype(np.float32)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
