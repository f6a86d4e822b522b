"""Render what the simulated camera sees: sky, a ground grid and the subject as a shaded capsule figure.

For viewing and recording only (the observations come from :mod:`sim_bridge.observe`, not from
these pixels). Uses OpenCV; every drawing is clipped to the image and bones behind the camera
are skipped, so any camera pose renders without error.
"""

from __future__ import annotations

import numpy as np

from core.camera import CameraPose, Intrinsics, project, world_to_camera
from core.skeleton import BONES, HEAD, NUM_JOINTS

_SKY_TOP = np.array([235, 206, 170], dtype=float)  # BGR
_SKY_HORIZON = np.array([250, 240, 225], dtype=float)
_GROUND = np.array([96, 128, 104], dtype=float)
_GRID = (70, 96, 76)
_LEFT = (60, 90, 220)  # BGR: red-ish for the left side (as in most pose viewers)
_RIGHT = (220, 140, 50)
_CENTRE = (90, 200, 240)
SUN_NED = np.array([-0.35, 0.45, -0.82]) / np.linalg.norm([-0.35, 0.45, -0.82])
"""Unit vector towards the sun (NED: from the south-east, 55 degrees up): the human's and the obstacles' light."""
AMBIENT = 0.38
DIFFUSE = 0.62
_MIN_DEPTH_M = 0.2
_GRID_HALF_M = 40.0
_GRID_STEP_M = 2.0


def _bone_colour(a: int, b: int) -> tuple[int, int, int]:
    left = {5, 6, 7, 11, 12, 13}
    right = {2, 3, 4, 8, 9, 10}
    if a in left or b in left:
        return _LEFT
    if a in right or b in right:
        return _RIGHT
    return _CENTRE


def background(camera: CameraPose, intrinsics: Intrinsics) -> np.ndarray:
    """Sky above the horizon, ground below. The gimbal is stabilised (no roll), so it varies by row only."""
    h, w = intrinsics.height_px, intrinsics.width_px
    v = np.arange(h, dtype=float)
    u_mid = np.full(h, intrinsics.cx_px)
    rays_cam = np.stack([(u_mid - intrinsics.cx_px) / intrinsics.focal_px, (v - intrinsics.cy_px) / intrinsics.focal_px,
                         np.ones(h)], -1)
    down = rays_cam @ camera.rotation[2]  # NED down component of each row's central ray
    elevation = -down / np.linalg.norm(rays_cam, axis=-1)  # sin of the angle above the horizon
    sky_w = np.clip(elevation * 3.0, 0.0, 1.0)[:, None]
    sky = _SKY_HORIZON * (1 - sky_w) + _SKY_TOP * sky_w
    ground = _GROUND * np.clip(0.75 + 0.5 * (-elevation), 0.75, 1.0)[:, None]
    rows = np.where((elevation > 0)[:, None], sky, ground).astype(np.uint8)  # (H, 3)
    return np.ascontiguousarray(np.broadcast_to(rows[:, None, :], (h, w, 3)))


def draw_grid(img: np.ndarray, camera: CameraPose, intrinsics: Intrinsics, centre_ne) -> None:
    import cv2

    c_n = round(float(centre_ne[0]) / _GRID_STEP_M) * _GRID_STEP_M
    c_e = round(float(centre_ne[1]) / _GRID_STEP_M) * _GRID_STEP_M
    ticks = np.arange(-_GRID_HALF_M, _GRID_HALF_M + 1e-9, _GRID_STEP_M)
    samples = np.linspace(-_GRID_HALF_M, _GRID_HALF_M, 41)
    lines = []
    for t in ticks:
        lines.append(np.stack([c_n + t + 0 * samples, c_e + samples, 0 * samples], -1))
        lines.append(np.stack([c_n + samples, c_e + t + 0 * samples, 0 * samples], -1))
    pts = np.stack(lines)  # (L, S, 3)
    depth = world_to_camera(pts, camera)[..., 2]
    px = project(pts, camera, intrinsics)
    ok = (depth[:, :-1] > _MIN_DEPTH_M) & (depth[:, 1:] > _MIN_DEPTH_M)
    limit = 4.0 * max(intrinsics.width_px, intrinsics.height_px)
    seg = np.stack([px[:, :-1], px[:, 1:]], axis=2)  # (L, S-1, 2, 2)
    ok &= np.all(np.abs(seg) < limit, axis=(2, 3))
    segments = np.round(seg[ok]).astype(np.int32)
    if len(segments):
        cv2.polylines(img, list(segments), False, _GRID, 1, cv2.LINE_AA)


def render_frame(joints_m: np.ndarray, camera: CameraPose, intrinsics: Intrinsics, *, bone_radius_m: float = 0.06,
                 grid: bool = True, obstacles=None) -> np.ndarray:
    """The camera's view (H, W, 3) uint8 BGR of the subject's joints (15, 3) NED from ``camera`` (batch ()).
    ``obstacles`` (:class:`core.scene.Scene`, None: none): drawn where nearer than the figure (each bone at its
    mean depth)."""
    import cv2

    joints = np.asarray(joints_m, dtype=float)
    if joints.shape != (NUM_JOINTS, 3) or not np.all(np.isfinite(joints)):
        raise ValueError(f"render_frame: joints_m must be finite with shape (15, 3), got {joints.shape}")
    img = background(camera, intrinsics)
    if grid:
        draw_grid(img, camera, intrinsics, joints[-1, :2])
    pc = world_to_camera(joints, camera)
    depth = pc[:, 2]
    px = project(joints, camera, intrinsics)
    f = intrinsics.focal_px
    limit = 4.0 * max(intrinsics.width_px, intrinsics.height_px)
    # Far bones first so near ones cover them; each capsule is a dark rim, a body and a highlight.
    order = np.argsort(-(depth[BONES[:, 0]] + depth[BONES[:, 1]]))
    figure = None if obstacles is None or obstacles.empty else np.full(img.shape[:2], np.inf)
    for bi in order:
        a, b = BONES[bi]
        if depth[a] < _MIN_DEPTH_M or depth[b] < _MIN_DEPTH_M:
            continue
        p0, p1 = px[a], px[b]
        if not np.all(np.abs(np.concatenate([p0, p1])) < limit):
            continue
        radius_px = max(1, int(round(f * bone_radius_m / (0.5 * (depth[a] + depth[b])))))
        colour = np.array(_bone_colour(int(a), int(b)), dtype=float)
        q0, q1 = tuple(np.round(p0).astype(int)), tuple(np.round(p1).astype(int))
        cv2.line(img, q0, q1, tuple(int(c) for c in colour * 0.45), 2 * radius_px + 2, cv2.LINE_AA)
        if figure is not None:  # far to near, so each pixel keeps its nearest bone's depth
            cv2.line(figure, q0, q1, float(0.5 * (depth[a] + depth[b])), 2 * radius_px + 2, cv2.LINE_8)
        cv2.line(img, q0, q1, tuple(int(c) for c in colour), 2 * radius_px, cv2.LINE_AA)
        offset = np.array([-0.35, -0.35]) * radius_px
        h0, h1 = tuple(np.round(p0 + offset).astype(int)), tuple(np.round(p1 + offset).astype(int))
        cv2.line(img, h0, h1, tuple(int(min(255, c * 0.5 + 128)) for c in colour), max(1, radius_px // 2), cv2.LINE_AA)
    if depth[HEAD] > _MIN_DEPTH_M and np.all(np.abs(px[HEAD]) < limit):
        r = max(2, int(round(f * 0.11 / depth[HEAD])))
        centre = tuple(np.round(px[HEAD]).astype(int))
        cv2.circle(img, centre, r + 1, (40, 60, 80), -1, cv2.LINE_AA)
        cv2.circle(img, centre, r, (150, 185, 225), -1, cv2.LINE_AA)
        cv2.circle(img, (centre[0] - r // 3, centre[1] - r // 3), max(1, r // 3), (200, 225, 250), -1, cv2.LINE_AA)
        if figure is not None:
            cv2.circle(figure, centre, r + 1, float(depth[HEAD]), -1, cv2.LINE_8)
    if figure is not None:
        from sim_bridge.render_obstacles import draw_obstacles

        draw_obstacles(img, obstacles, camera, intrinsics, figure)
    return img


def encode_jpeg(image_bgr: np.ndarray, quality: int = 85) -> bytes:
    """JPEG file bytes of a (H, W, 3) uint8 BGR image."""
    import cv2

    if not 1 <= int(quality) <= 100:
        raise ValueError(f"sim.jpeg_quality: must be in [1, 100], got {quality}")
    ok, buf = cv2.imencode(".jpg", image_bgr, [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:
        raise RuntimeError("render: OpenCV failed to encode the JPEG")
    return buf.tobytes()
