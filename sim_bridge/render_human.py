"""Render what the simulated camera sees with a human in it: sky, a ground grid, a shadow and the skinned body mesh.

The camera image a detector can be given (``sim --render human``): the body of
:mod:`sim_bridge.body` posed on the frame's 15 joints, seen through ``core.camera``'s pinhole
model from the camera pose of the frame. Triangles are culled when they face away, sorted far
to near and filled one by one with OpenCV (a painter's algorithm: at the sizes a drone sees a
person, the triangles are a pixel or two across, so sorting by their mean depth gives the same
picture as a depth buffer), each flat-shaded by a sun and a little ambient light. Pixel centres
are at half-integer image coordinates, as ``core.camera.project`` and the detectors count
them: the pixel (column i, row j) spans [i, i + 1) x [j, j + 1).
"""

from __future__ import annotations

import numpy as np

from core.camera import CameraPose, Intrinsics, project, world_to_camera
from core.skeleton import NUM_JOINTS, PELVIS
from sim_bridge.body import FittedBody, fit_body, load_body_asset
from sim_bridge.body.lod import coarse_mesh
from sim_bridge.body.appearance import Appearance, choose_appearance, face_colours
from sim_bridge.degrade import motion_blur, sensor_noise
from sim_bridge.render import AMBIENT, DIFFUSE, SUN_NED, background, draw_grid
from sim_bridge.render_obstacles import draw_obstacles

MIN_DEPTH_M = 0.05
LOD_CELL_M = 0.015
"""Grid of the render mesh's vertex clustering, metres (:mod:`sim_bridge.body.lod`): 2-4 px at 2-4 m with f = 500 px."""
_SUBPIXEL_BITS = 4
_SHADOW_BGR = np.array([62, 86, 70], dtype=float)


class HumanScene:
    """One episode's subject fitted to its clip, with its appearance; :meth:`render` draws a frame.

    ``clip_joints_m`` (T, 15, 3) NED: the clip the subject performs (its joint conventions are
    fitted once, :func:`sim_bridge.body.fit_body`); ``seed`` picks the body shape and colours.
    ``lod_cell_m``: the render mesh's clustering grid (0: the full mesh). ``exposure_s`` and
    ``noise_std``: the degradations :meth:`render_capture` applies (:mod:`sim_bridge.degrade`).
    """

    def __init__(self, clip_joints_m: np.ndarray, seed: int, *, name: str = "clip", appearance: Appearance | None = None,
                 grid: bool = True, lod_cell_m: float = LOD_CELL_M, exposure_s: float = 0.0, noise_std: float = 0.0) -> None:
        if not (np.isfinite(exposure_s) and exposure_s >= 0.0):
            raise ValueError(f"sim.render_exposure_s: must be >= 0, got {exposure_s}")
        if not (np.isfinite(noise_std) and noise_std >= 0.0):
            raise ValueError(f"sim.render_noise_std: must be >= 0, got {noise_std}")
        self.seed = int(seed)
        self.exposure_s = float(exposure_s)
        self.noise_std = float(noise_std)
        asset = load_body_asset()
        self.appearance = appearance if appearance is not None else choose_appearance(asset, seed)
        self.body: FittedBody = fit_body(asset, self.appearance.shape, clip_joints_m, name)
        self.mesh = coarse_mesh(self.body.rest_vertices_m, asset.faces, lod_cell_m)
        self.face_bgr = face_colours(asset, self.appearance)[self.mesh.face_index]
        self.grid = grid

    def render(self, joints_m: np.ndarray, camera: CameraPose, intrinsics: Intrinsics, obstacles=None) -> np.ndarray:
        """The camera's view (H, W, 3) uint8 BGR of the subject posed on ``joints_m`` (15, 3) NED (camera batch ()),
        among ``obstacles`` (:class:`core.scene.Scene`; None: an open field)."""
        return self.render_posed(joints_m, camera, intrinsics, obstacles)[0]

    def render_capture(self, capture, world) -> np.ndarray:
        """The frame of a :class:`~sim_bridge.world.Capture` of ``world``, with the degradations configured:
        motion blur over ``exposure_s`` (the vehicle's velocity and the subject's motion; the camera's
        turn during the exposure is left out), then sensor noise."""
        image = self.render(capture.joints_m, capture.camera, world.intrinsics, getattr(world, "scene", None))
        if self.exposure_s > 0.0:
            earlier = world.subject_at(capture.episode_time_s - self.exposure_s)[PELVIS]
            moved = capture.camera.position_m - self.exposure_s * np.asarray(capture.vehicle.velocity_m_s)
            camera_then = CameraPose(moved, capture.camera.rotation)
            now = project(capture.joints_m[PELVIS][None], capture.camera, world.intrinsics)[0]
            then = project(earlier[None], camera_then, world.intrinsics)[0]
            image = motion_blur(image, now - then)
        return sensor_noise(image, self.noise_std, self.seed, capture.frame_id)

    def render_posed(self, joints_m: np.ndarray, camera: CameraPose, intrinsics: Intrinsics, obstacles=None):
        """(image, posed body): the frame and the :class:`~sim_bridge.body.PosedBody` drawn in it; ``obstacles``
        drawn where nearer than the body (its depth per pixel: each triangle's mean depth, nearest kept)."""
        joints = np.asarray(joints_m, dtype=float)
        if joints.shape != (NUM_JOINTS, 3) or not np.all(np.isfinite(joints)):
            raise ValueError(f"render_human: joints_m must be finite with shape (15, 3), got {joints.shape}")
        posed = self.body.pose(joints, self.mesh.vertex_index)
        img = background(camera, intrinsics)
        if self.grid:
            draw_grid(img, camera, intrinsics, joints[PELVIS, :2])
        draw_shadow(img, posed.vertices_m, camera, intrinsics)
        body_depth = None if obstacles is None or obstacles.empty else np.full(img.shape[:2], np.inf, dtype=np.float32)
        draw_mesh(img, posed.vertices_m, self.mesh.faces, self.face_bgr, camera, intrinsics, body_depth)
        draw_obstacles(img, obstacles, camera, intrinsics, body_depth)
        return img, posed


def draw_mesh(img: np.ndarray, vertices_m: np.ndarray, faces: np.ndarray, face_bgr: np.ndarray, camera: CameraPose,
              intrinsics: Intrinsics, depth_out: np.ndarray | None = None) -> int:
    """Paint the mesh (vertices (V, 3) NED, faces (F, 3), base colours (F, 3) BGR) into ``img``; returns the triangles drawn.
    ``depth_out`` (H, W) float32: also fill each triangle's mean camera depth there, in the same order (nearest kept)."""
    import cv2

    pc = world_to_camera(vertices_m, camera)  # (V, 3) camera frame
    tri = pc[faces]  # (F, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    depth = tri[..., 2]
    keep = (np.einsum("fi,fi->f", normal, tri[:, 0]) < 0.0) & np.all(depth > MIN_DEPTH_M, axis=1)
    if not np.any(keep):
        return 0
    uv = project(vertices_m, camera, intrinsics) - 0.5  # to OpenCV's integer pixel centres
    limit = 4.0 * max(intrinsics.width_px, intrinsics.height_px)
    tri_uv = uv[faces]
    keep &= np.all(np.abs(tri_uv) < limit, axis=(1, 2))
    idx = np.flatnonzero(keep)
    n = normal[idx]
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    sun_cam = camera.rotation.T @ SUN_NED
    shade = AMBIENT + DIFFUSE * np.clip(n @ sun_cam, 0.0, None)
    colour = np.clip(face_bgr[idx] * shade[:, None], 0, 255).astype(np.uint8)
    order = np.argsort(-depth[idx].sum(axis=1), kind="stable")
    points = np.round(tri_uv[idx[order]] * (1 << _SUBPIXEL_BITS)).astype(np.int32)
    fill = cv2.fillConvexPoly
    for p, c in zip(points, colour[order].tolist()):
        fill(img, p, c, cv2.LINE_8, _SUBPIXEL_BITS)
    if depth_out is not None:
        for p, z in zip(points, (depth[idx[order]].mean(axis=1)).tolist()):
            fill(depth_out, p, z, cv2.LINE_8, _SUBPIXEL_BITS)
    return int(idx.size)


def draw_shadow(img: np.ndarray, vertices_m: np.ndarray, camera: CameraPose, intrinsics: Intrinsics) -> None:
    """A soft dark ellipse on the ground (d = 0) under the body, where the camera sees it."""
    import cv2

    lo, hi = vertices_m[:, :2].min(axis=0), vertices_m[:, :2].max(axis=0)
    centre, half = 0.5 * (lo + hi), np.maximum(0.5 * (hi - lo), 0.15) + 0.05
    a = np.linspace(0.0, 2.0 * np.pi, 24, endpoint=False)
    ring = np.stack([centre[0] + half[0] * np.cos(a), centre[1] + half[1] * np.sin(a), np.zeros_like(a)], axis=-1)
    if np.any(world_to_camera(ring, camera)[:, 2] < MIN_DEPTH_M):
        return
    uv = project(ring, camera, intrinsics) - 0.5
    if np.any(np.abs(uv) > 4.0 * max(intrinsics.width_px, intrinsics.height_px)):
        return
    x0, y0 = np.floor(uv.min(axis=0)).astype(int) - 1
    x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 2
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, img.shape[1]), min(y1, img.shape[0])
    if x1 <= x0 or y1 <= y0:
        return
    mask = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
    cv2.fillConvexPoly(mask, np.round((uv - (x0, y0)) * (1 << _SUBPIXEL_BITS)).astype(np.int32), 255, cv2.LINE_AA,
                       _SUBPIXEL_BITS)
    alpha = (mask.astype(float) * (0.45 / 255.0))[..., None]
    patch = img[y0:y1, x0:x1].astype(float)
    img[y0:y1, x0:x1] = (patch * (1.0 - alpha) + _SHADOW_BGR * 0.6 * alpha).astype(np.uint8)


def scene_for_world(world, *, exposure_s: float = 0.0, noise_std: float = 0.0) -> HumanScene:
    """The :class:`HumanScene` of a :class:`~sim_bridge.world.World`: its clip, its seed (and the degradations)."""
    return HumanScene(world.clip.joints_m, world.seed, name=world.clip.name, exposure_s=exposure_s, noise_std=noise_std)


def frame_message(scene: HumanScene, capture, world, jpeg_quality: int = 85):
    """The :class:`~core.messages.FrameMsg` of a capture as the bridge publishes it: :meth:`HumanScene.render_capture`
    as a JPEG, with the frame's id, time, the world's intrinsics and the capture's camera pose."""
    from core.messages import FrameMsg
    from sim_bridge.render import encode_jpeg

    k = world.intrinsics
    return FrameMsg(frame_id=capture.frame_id, timestamp_s=capture.observation.timestamp_s, encoding="jpeg",
                    width_px=k.width_px, height_px=k.height_px, image=encode_jpeg(scene.render_capture(capture, world), jpeg_quality),
                    intrinsics=k, camera=capture.camera, source=world.source)
