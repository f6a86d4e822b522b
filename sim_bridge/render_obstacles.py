"""Draw the scene's obstacles into a rendered frame: the cylinders (trees, posts) and boxes (buildings, walls) of
:class:`core.scene.Scene` that the simulated camera loses joints behind, exactly those solids, flat-shaded.

Each pixel's ray (through its centre, as :func:`core.camera.project` counts pixels) is cast against each
obstacle within the obstacle's image bounds: exact ray-cylinder (side and top) and ray-box (slab) hits, the
nearest kept, so the layer has a depth per pixel (the camera-frame z, metres). :func:`draw_obstacles` paints
the obstacle wherever it is nearer than what is already drawn there (a depth image the renderers of the
subject fill), so a trunk in front of the person hides them and one behind does not. No-fly polygons are
airspace, never drawn. The sun and its shading are the human renderer's (:mod:`sim_bridge.render`).
"""

from __future__ import annotations

import numpy as np

from core.camera import CameraPose, Intrinsics, world_to_camera
from core.scene import Scene
from sim_bridge.render import AMBIENT, DIFFUSE, SUN_NED

MIN_DEPTH_M = 0.05
"""Hits nearer the camera than this are ignored (the camera is never inside an obstacle: it would have crashed)."""
TREE_BGR = np.array([48, 78, 112], dtype=float)
"""Cylinders at least :data:`POST_RADIUS_M` thick: bark."""
POST_BGR = np.array([125, 122, 118], dtype=float)
"""Thinner cylinders (lamp posts): grey metal."""
BUILDING_BGR = np.array([165, 185, 200], dtype=float)
"""Boxes: a light render."""
POST_RADIUS_M = 0.15


def _pixel_rays(intrinsics: Intrinsics, u0: int, u1: int, v0: int, v1: int) -> np.ndarray:
    """(h, w, 3) camera-frame rays (z = 1) through the centres of the pixels [u0, u1) x [v0, v1)."""
    u = (np.arange(u0, u1) + 0.5 - intrinsics.cx_px) / intrinsics.focal_px
    v = (np.arange(v0, v1) + 0.5 - intrinsics.cy_px) / intrinsics.focal_px
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv, np.ones_like(uu)], axis=-1)


_SUBPIXEL_BITS = 4
_PAIRS = np.array([(i, j) for i in range(8) for j in range(i + 1, 8)])
"""Every pair of a prism's 8 corners: their segments span its hull, edges included."""


def _bounds(corners_m: np.ndarray, camera: CameraPose, intrinsics: Intrinsics):
    """``((u0, u1, v0, v1), hull_px)``: the pixel box [u0, u1) x [v0, v1) holding the projection of the convex hull of
    ``corners_m`` (8, 3) NED, its part in front of the camera (the corners there and where the segments between
    corners cross the near plane), and those points projected (N, 2) px; None when it all lies behind or the box
    misses the image."""
    pc = world_to_camera(corners_m, camera)
    w, h = intrinsics.width_px, intrinsics.height_px
    if np.all(pc[:, 2] < MIN_DEPTH_M):
        return None
    a, b = pc[_PAIRS[:, 0]], pc[_PAIRS[:, 1]]
    crossing = (a[:, 2] - MIN_DEPTH_M) * (b[:, 2] - MIN_DEPTH_M) < 0
    f = (MIN_DEPTH_M - a[crossing, 2]) / (b[crossing, 2] - a[crossing, 2])
    pc = np.concatenate([pc[pc[:, 2] >= MIN_DEPTH_M], a[crossing] + f[:, None] * (b[crossing] - a[crossing])])
    u = intrinsics.focal_px * pc[:, 0] / pc[:, 2] + intrinsics.cx_px
    v = intrinsics.focal_px * pc[:, 1] / pc[:, 2] + intrinsics.cy_px
    u0, u1 = max(int(np.floor(u.min())), 0), min(int(np.ceil(u.max())) + 1, w)
    v0, v1 = max(int(np.floor(v.min())), 0), min(int(np.ceil(v.max())) + 1, h)
    return None if u0 >= u1 or v0 >= v1 else ((u0, u1, v0, v1), np.column_stack([u, v]))


def _hull_mask(hull_px: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
    """(h, w) bool over the pixel box: the pixels the projected hull touches, one pixel wider all round (so that
    no pixel whose centre it covers is missed)."""
    import cv2

    u0, u1, v0, v1 = box
    mask = np.zeros((v1 - v0, u1 - u0), dtype=np.uint8)
    local = np.clip(hull_px - (u0 + 0.5, v0 + 0.5), -1e6, 1e6)  # to OpenCV's integer pixel centres
    points = cv2.convexHull(np.round(local * (1 << _SUBPIXEL_BITS)).astype(np.int32))
    cv2.fillConvexPoly(mask, points, 1, cv2.LINE_8, _SUBPIXEL_BITS)
    cv2.polylines(mask, [points], True, 1, 3, cv2.LINE_8, _SUBPIXEL_BITS)
    return mask.astype(bool)


def _cylinder_hit(o: np.ndarray, d: np.ndarray, cyl: np.ndarray, ground_d_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(t (...,), normal (..., 3)) of rays ``o + t d`` (d (..., 3) NED) first entering the cylinder (side or top); t = inf
    where they miss."""
    cn, ce, r, height = cyl
    top_d = ground_d_m - height
    on, oe = o[0] - cn, o[1] - ce
    qa = d[..., 0] ** 2 + d[..., 1] ** 2
    qb = 2.0 * (on * d[..., 0] + oe * d[..., 1])
    qc = on * on + oe * oe - r * r
    disc = qb * qb - 4.0 * qa * qc
    ok = (disc >= 0.0) & (qa > 1e-18) & (qc > 0.0)
    t_side = np.where(ok, (-qb - np.sqrt(np.maximum(disc, 0.0))) / np.where(ok, 2.0 * qa, 1.0), np.inf)
    down = o[2] + t_side * d[..., 2]
    t_side = np.where((t_side > MIN_DEPTH_M) & (down >= top_d) & (down <= ground_d_m), t_side, np.inf)
    steep = np.abs(d[..., 2]) > 1e-12
    t_top = np.where(steep, (top_d - o[2]) / np.where(steep, d[..., 2], 1.0), np.inf)
    across = (o[0] + t_top * d[..., 0] - cn) ** 2 + (o[1] + t_top * d[..., 1] - ce) ** 2
    t_top = np.where((t_top > MIN_DEPTH_M) & (across <= r * r), t_top, np.inf)
    t = np.minimum(t_side, t_top)
    side = t_side <= t_top
    radial = np.stack([(o[0] + t_side * d[..., 0] - cn) / r, (o[1] + t_side * d[..., 1] - ce) / r,
                       np.zeros_like(t)], axis=-1)
    normal = np.where(side[..., None], np.nan_to_num(radial, nan=0.0, posinf=0.0, neginf=0.0), np.array([0.0, 0.0, -1.0]))
    return t, normal


def _box_hit(o: np.ndarray, d: np.ndarray, box: np.ndarray, ground_d_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(t (...,), normal (..., 3)) of rays ``o + t d`` first entering the box (slab test); t = inf where they miss."""
    bn, be, length, width, yaw, height = box
    axes = np.array([[np.cos(yaw), np.sin(yaw), 0.0], [-np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, -1.0]])
    rel = o - np.array([bn, be, ground_d_m])
    origin = axes @ rel  # along, across, altitude
    direction = d @ axes.T
    lo = np.array([-0.5 * length, -0.5 * width, 0.0])
    hi = np.array([0.5 * length, 0.5 * width, height])
    still = np.abs(direction) < 1e-15
    safe = np.where(still, 1.0, direction)
    ta, tb = (lo - origin) / safe, (hi - origin) / safe
    inside = (origin >= lo) & (origin <= hi)
    t_near = np.where(still, np.where(inside, -np.inf, np.inf), np.minimum(ta, tb))
    t_far = np.where(still, np.where(inside, np.inf, -np.inf), np.maximum(ta, tb))
    enter, leave = t_near.max(axis=-1), t_far.min(axis=-1)
    t = np.where((enter <= leave) & (enter > MIN_DEPTH_M), enter, np.inf)
    face = t_near.argmax(axis=-1)
    sign = -np.sign(np.take_along_axis(direction, face[..., None], axis=-1))
    return t, axes[face] * sign


def obstacle_layer(scene: Scene, camera: CameraPose, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """(colour (H, W, 3) uint8 BGR, depth (H, W) float camera-frame z in metres, inf where no obstacle) of the
    scene's cylinders and boxes seen from ``camera`` (batch ())."""
    h, w = intrinsics.height_px, intrinsics.width_px
    colour = np.zeros((h, w, 3), dtype=np.uint8)
    depth = np.full((h, w), np.inf)
    o = np.asarray(camera.position_m, dtype=float)
    rot = np.asarray(camera.rotation, dtype=float)
    ground = scene.ground_d_m
    square = np.array([[sn, se] for sn in (-1.0, 1.0) for se in (-1.0, 1.0)])
    solids = []
    for kind, shape in [("cylinder", c) for c in scene.cylinders] + [("box", b) for b in scene.boxes]:
        if kind == "cylinder":
            foot = shape[:2] + shape[2] * square
            height = shape[3]
        else:
            c, s = np.cos(shape[4]), np.sin(shape[4])
            foot = shape[:2] + (square * 0.5 * shape[2:4]) @ np.array([[c, s], [-s, c]])
            height = shape[5]
        corners = np.concatenate([np.column_stack([foot, np.full(4, ground)]),
                                  np.column_stack([foot, np.full(4, ground - height)])])
        bounds = _bounds(corners, camera, intrinsics)
        if bounds is not None:
            solids.append((float(world_to_camera(corners, camera)[:, 2].min()), kind, shape, *bounds))
    # Nearest first, so that a pixel an obstacle already covers nearer than another could reach is not cast again.
    solids.sort(key=lambda item: item[0])
    with np.errstate(invalid="ignore", over="ignore"):  # the rays that miss carry inf until masked
        for nearest_m, kind, shape, box, hull_px in solids:
            _cast(kind, shape, box, hull_px, nearest_m, o, rot, ground, intrinsics, colour, depth)
    return colour, depth


def _cast(kind: str, shape: np.ndarray, box: tuple[int, int, int, int], hull_px: np.ndarray, nearest_m: float,
          o: np.ndarray, rot: np.ndarray, ground: float, intrinsics: Intrinsics, colour: np.ndarray,
          depth: np.ndarray) -> None:
    """Cast the pixels of one obstacle's projected hull that nothing covers nearer than ``nearest_m`` (its nearest
    corner's depth) against it; keep its hits nearer than ``depth`` (in place)."""
    u0, u1, v0, v1 = box
    window = depth[v0:v1, u0:u1]
    open_ = (window > nearest_m) & _hull_mask(hull_px, box)
    if not open_.any():
        return
    rays = _pixel_rays(intrinsics, u0, u1, v0, v1)[open_] @ rot.T  # NED directions; t is the camera-frame depth
    t, normal = (_cylinder_hit if kind == "cylinder" else _box_hit)(o, rays, shape, ground)
    near = t < window[open_]
    if not near.any():
        return
    if kind == "cylinder":
        base = POST_BGR if shape[2] < POST_RADIUS_M else TREE_BGR
    else:
        base = BUILDING_BGR
    shade = AMBIENT + DIFFUSE * np.clip(normal[near] @ SUN_NED, 0.0, None)
    rows, cols = np.nonzero(open_)
    rows, cols = rows[near] + v0, cols[near] + u0
    depth[rows, cols] = t[near]
    colour[rows, cols] = np.clip(base * shade[:, None], 0, 255).astype(np.uint8)


def draw_obstacles(img: np.ndarray, scene: Scene | None, camera: CameraPose, intrinsics: Intrinsics,
                   drawn_depth: np.ndarray | None = None) -> int:
    """Paint the obstacles into ``img`` (H, W, 3) where they are nearer than ``drawn_depth`` (H, W) (the subject's
    camera-frame depth, inf where nothing; None: over everything); returns the pixels painted."""
    if scene is None or scene.empty:
        return 0
    colour, depth = obstacle_layer(scene, camera, intrinsics)
    front = depth < (np.inf if drawn_depth is None else drawn_depth)
    img[front] = colour[front]
    return int(front.sum())
