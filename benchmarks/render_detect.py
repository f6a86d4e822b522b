"""Does MediaPipe find the rendered human? Detection rate and pixel error on ``sim --render human`` frames; prints JSON.

Run it in the detector's environment (``make setup-detect``):
``venv-detect/bin/python benchmarks/render_detect.py``. Two sets of 640x480 frames (f = 500 px)
of the subject rendered by :class:`sim_bridge.render_human.HumanScene`, each scored against the
15 joints read back from the same posed body, projected with ``core.camera.project``:

* ``static``: 4 poses (walk at two phases, dance, run_circle) x 4 bearings around the subject
  (0, 90, 180, 270 degrees from its front) x 4 m and 7 m range x 1.5 m and 3 m above the pelvis,
  64 views, MediaPipe in static-image mode (a person detector in every frame);
* ``static_crop2x``: the same views, MediaPipe given a 2x crop centred on the true pelvis (an oracle
  for the crop around the tracked subject that issue 27 asks of the detector in the loop);
* ``video``: an orbit of 60 frames (5 Hz, one turn) at 5 m range and 2 m up around the walking
  subject, MediaPipe in video (tracking) mode.

Per set: ``detected`` (frames where MediaPipe reports a pose) of ``frames``, and by range;
``median_error_px`` and ``p90_error_px`` over the detected frames' joints of the 12 limb joints
and the pelvis (head and neck are the ears' and shoulders' midpoints on both sides as well, but
CMU-style clips place them elsewhere); ``left_right_swapped`` frames (the joints fit better
with left and right exchanged); ``median_height_px`` of the subject (head to ankles). Appearance:
seed 0-3, one per pose.
Usage: ``python benchmarks/render_detect.py``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

SCORED = (2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14)
SWAP = (0, 1, 5, 6, 7, 2, 3, 4, 11, 12, 13, 8, 9, 10, 14)
K_ARGS = (640, 480, 500.0)


def views_static():
    from sim_bridge.motion import load_motion

    poses = [("walk", 3), ("walk", 9), ("dance", 6), ("run_circle", 4)]
    for seed, (motion, frame) in enumerate(poses):
        clip = load_motion(motion, rate_hz=5.0, position_m=(0.0, 0.0), heading_rad=0.0, seed=1)
        for bearing_deg in (0, 90, 180, 270):
            for range_m in (4.0, 7.0):
                for height_m in (1.5, 3.0):
                    yield clip, frame, math.radians(bearing_deg), range_m, height_m, seed


def views_video(frames: int = 60):
    from sim_bridge.motion import load_motion

    clip = load_motion("walk", rate_hz=5.0, position_m=(0.0, 0.0), heading_rad=0.0, seed=1, num_frames=frames,
                       extend="loop")
    for k in range(frames):
        yield clip, k, 2.0 * math.pi * k / frames, 5.0, 2.0, 0


def score(view_iter, static: bool, crop: float = 1.0) -> dict:
    """Detection and error over the views; ``crop`` > 1: MediaPipe sees the window 1/crop of the image's size
    centred on the true pelvis, scaled back to 640x480 (an oracle for a crop around the tracked subject)."""
    import cv2

    from core.camera import Intrinsics, camera_looking_at, project
    from perception.mediapipe_backend import MediaPipeBackend
    from sim_bridge.render_human import HumanScene

    intrinsics = Intrinsics(*K_ARGS)
    backend = MediaPipeBackend(static_image_mode=static)
    scenes: dict = {}
    errors, heights, n, swapped = [], [], 0, 0
    detected: dict[str, list[int]] = {}
    for clip, frame, bearing, range_m, height_m, seed in view_iter:
        key = (clip.name, seed)
        if key not in scenes:
            scenes[key] = HumanScene(clip.joints_m, seed=seed, name=clip.name)
        joints = clip.joints_m[frame]
        pelvis = joints[14]
        a = _facing(joints) + bearing  # bearing 0: in front of the subject
        camera = camera_looking_at(pelvis + np.array([range_m * math.cos(a), range_m * math.sin(a), -height_m]), pelvis)
        image, posed = scenes[key].render_posed(joints, camera, intrinsics)
        truth = project(posed.joints_m, camera, intrinsics)
        heights.append(float(np.ptp(truth[:, 1])))
        offset, scale = np.zeros(2), 1.0
        if crop > 1.0:
            w, h = intrinsics.width_px / crop, intrinsics.height_px / crop
            x0 = float(np.clip(truth[14, 0] - w / 2, 0, intrinsics.width_px - w))
            y0 = float(np.clip(truth[14, 1] - h / 2, 0, intrinsics.height_px - h))
            image = cv2.resize(image[int(y0):int(y0 + h), int(x0):int(x0 + w)], (intrinsics.width_px, intrinsics.height_px))
            offset, scale = np.array([int(x0), int(y0)], dtype=float), 1.0 / crop
        est = backend.estimate(image)
        n += 1
        found = bool(np.any(est.confidence > 0))
        tally = detected.setdefault(f"{range_m:g}", [0, 0])
        tally[0] += found
        tally[1] += 1
        if not found:
            continue
        keypoints = est.keypoints_px * scale + offset
        err = np.linalg.norm(keypoints - truth, axis=1)[list(SCORED)]
        err_swapped = np.linalg.norm(keypoints[list(SWAP)] - truth, axis=1)[list(SCORED)]
        if np.median(err_swapped) < 0.5 * np.median(err):
            swapped += 1
        errors.extend(err.tolist())
    backend.close()
    e = np.array(errors) if errors else np.array([np.nan])
    return {"frames": n, "detected": sum(d[0] for d in detected.values()),
            "detected_by_range_m": {k: f"{d[0]} of {d[1]}" for k, d in detected.items()},
            "median_error_px": round(float(np.median(e)), 2), "p90_error_px": round(float(np.percentile(e, 90)), 2),
            "left_right_swapped": swapped, "median_height_px": round(float(np.median(heights)), 1)}


def _facing(joints: np.ndarray) -> float:
    right = (joints[8] - joints[11]) + (joints[2] - joints[5])
    return float(np.arctan2(right[1], right[0]) - np.pi / 2.0)


def main() -> int:
    argparse.ArgumentParser(description="MediaPipe on rendered human frames").parse_args()
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        out = {"image_px": list(K_ARGS[:2]), "focal_px": K_ARGS[2],
               "static": score(views_static(), True), "static_crop2x": score(views_static(), True, crop=2.0),
               "video": score(views_video(), False)}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
