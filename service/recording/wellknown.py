"""Foxglove well-known messages derived from ours, so Foxglove's 3D, Image and Plot panels show a flight as is.

:func:`derived` maps one message on key ``{prefix}/<kind>`` to ``(topic, foxglove message)`` pairs
(protobuf, from ``foxglove-sdk``; the MCAP schema is the SDK's own descriptor):

* vehicle -> ``foxglove.FrameTransform`` ned -> drone (yaw about down) and ``foxglove.PoseInFrame``;
* observation / frame with a camera pose -> FrameTransform ned -> camera (the optical frame: x right,
  y down, z forward, as Foxglove's cameras); ground truth -> ned -> camera_true and the true skeleton;
* frame -> ``foxglove.CompressedImage`` (the frame key's own channel, written by the recorder) and
  ``foxglove.CameraCalibration``; observation -> ``foxglove.ImageAnnotations`` (the 2D joints);
* fused pose, ground truth -> ``foxglove.SceneUpdate`` skeletons; plan -> the candidates' predicted
  paths coloured by uncertainty, the chosen one marked; window -> the forecast frames' skeletons;
* scene -> the obstacles (cylinders, boxes, no-fly walls) as a SceneUpdate;
* what needs an earlier message (:class:`Known`: the scene, the camera's intrinsics, the latest plan):
  ground truth -> the joints an obstacle hid from the camera (a SceneUpdate with their blocked lines of
  sight, and ImageAnnotations on the image); window -> the chosen candidate's camera as a frustum at the
  end of its path, aimed at the forecast pelvis (:mod:`service.recording.views`).

:func:`static_transforms` gives the ENU display frame above NED (Foxglove draws z up).
"""

from __future__ import annotations

import math

import numpy as np
from foxglove import messages as fm

from core.camera import CameraPose
from core.messages import (FrameMsg, FusedPoseMsg, GroundTruthMsg, ObservationMsg, PlanMsg, SceneMsg, VehicleMsg,
                              WindowMsg)
from core.scene import Scene
from service.recording import style, views
from core.skeleton import BONES

WORLD_FRAME = "ned"
"""The world frame's id: NED metres, the project's world (docs/conventions.md)."""
DISPLAY_FRAME = "enu"
"""A z-up frame above ``ned`` for Foxglove's 3D panel (pick it as the display frame)."""
CAMERA_FRAME = "camera"
TRUE_CAMERA_FRAME = "camera_true"
DRONE_FRAME = "drone"
_LIFETIME_S = 1.0
_IDENTITY = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
_BONE_INDICES = [int(i) for pair in BONES for i in pair]


def stamp(time_s: float) -> fm.Timestamp:
    """A Foxglove timestamp of ``time_s`` seconds (clamped at 0: MCAP times are unsigned)."""
    ns = max(0, int(round(time_s * 1e9)))
    return fm.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def quaternion(rotation: np.ndarray) -> fm.Quaternion:
    """The unit quaternion of a 3x3 rotation matrix (Shepperd's method)."""
    r = np.asarray(rotation, dtype=float)
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        w, x, y, z = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        w, x, y, z = (r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        w, x, y, z = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        w, x, y, z = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return fm.Quaternion(x=x / n, y=y / n, z=z / n, w=w / n)


def _vector(v) -> fm.Vector3:
    return fm.Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _point(v) -> fm.Point3:
    return fm.Point3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _colour(rgba) -> fm.Color:
    return fm.Color(r=float(rgba[0]), g=float(rgba[1]), b=float(rgba[2]), a=float(rgba[3]))


def _yaw_rotation(yaw_rad: float) -> np.ndarray:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def static_transforms(time_s: float) -> list[fm.FrameTransform]:
    """enu -> ned: the rotation that maps NED coordinates to ENU ones (x <-> y, z flipped)."""
    half = math.sqrt(0.5)
    return [fm.FrameTransform(timestamp=stamp(time_s), parent_frame_id=DISPLAY_FRAME, child_frame_id=WORLD_FRAME,
                              translation=_vector((0.0, 0.0, 0.0)), rotation=fm.Quaternion(x=half, y=half, z=0.0, w=0.0))]


def _transform(time_s: float, child: str, position_m, rotation) -> fm.FrameTransform:
    return fm.FrameTransform(timestamp=stamp(time_s), parent_frame_id=WORLD_FRAME, child_frame_id=child,
                             translation=_vector(position_m), rotation=quaternion(rotation))


def _pose(time_s: float, position_m, rotation) -> fm.PoseInFrame:
    return fm.PoseInFrame(timestamp=stamp(time_s), frame_id=WORLD_FRAME,
                          pose=fm.Pose(position=_vector(position_m), orientation=quaternion(rotation)))


def skeleton_entity(time_s: float, entity_id: str, joints_m: np.ndarray, rgba, lifetime_s: float = _LIFETIME_S) -> fm.SceneEntity:
    """One skeleton: a sphere per joint and a line list of the bones, in the world frame."""
    joints = np.asarray(joints_m, dtype=float).tolist()
    size = _vector((2 * style.JOINT_RADIUS_M,) * 3)
    colour = _colour(rgba)
    spheres = [fm.SpherePrimitive(pose=fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=_IDENTITY), size=size,
                                  color=colour) for x, y, z in joints]
    bones = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=style.BONE_WIDTH_M,
                             points=[fm.Point3(x=x, y=y, z=z) for x, y, z in joints], indices=_BONE_INDICES, color=colour)
    return fm.SceneEntity(timestamp=stamp(time_s), frame_id=WORLD_FRAME, id=entity_id,
                          lifetime=fm.Duration(sec=int(lifetime_s), nsec=int((lifetime_s % 1) * 1e9)),
                          spheres=spheres, lines=[bones])


def candidates_entity(msg: PlanMsg) -> fm.SceneEntity:
    """Each candidate's predicted path coloured by uncertainty; the chosen one thicker with a red end marker."""
    colours = style.candidate_colours(msg.uncertainty, msg.valid)
    lines, spheres, texts = [], [], []
    identity = _IDENTITY
    for c, path in enumerate(np.asarray(msg.positions_m)):
        if path.shape[0] == 0:
            continue
        chosen = c == msg.chosen_index
        lines.append(fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.08 if chosen else 0.03,
                                      points=[_point(p) for p in path], color=_colour(colours[c])))
        end = path[-1]
        spheres.append(fm.SpherePrimitive(pose=fm.Pose(position=_vector(end), orientation=identity),
                                          size=_vector((0.3 if chosen else 0.15,) * 3),
                                          color=_colour(style.CHOSEN_RGBA if chosen else colours[c])))
        texts.append(fm.TextPrimitive(pose=fm.Pose(position=_vector(end - np.array([0.0, 0.0, 0.3])), orientation=identity),
                                      billboard=True, font_size=12.0, scale_invariant=True, color=_colour((1, 1, 1, 1)),
                                      text=f"{msg.candidate_names[c]} {msg.uncertainty[c]:.3g}" + (" (chosen)" if chosen else "")))
    return fm.SceneEntity(timestamp=stamp(msg.timestamp_s), frame_id=WORLD_FRAME, id="candidates",
                          lifetime=fm.Duration(sec=int(_LIFETIME_S), nsec=0), lines=lines, spheres=spheres, texts=texts)


def _image_points(msg: ObservationMsg) -> fm.ImageAnnotations:
    seen = np.asarray(msg.confidence) > 0
    kp = np.asarray(msg.keypoints_px)
    colour = _colour(style.OBSERVED_2D_RGBA)
    points = fm.PointsAnnotation(timestamp=stamp(msg.timestamp_s), type=fm.PointsAnnotationType.Points,
                                 points=[fm.Point2(x=float(u), y=float(v)) for (u, v), s in zip(kp, seen) if s],
                                 outline_color=colour, fill_color=colour, thickness=6.0)
    pairs = [(a, b) for a, b in BONES if seen[a] and seen[b]]
    bones = fm.PointsAnnotation(timestamp=stamp(msg.timestamp_s), type=fm.PointsAnnotationType.LineList,
                                points=[fm.Point2(x=float(kp[i, 0]), y=float(kp[i, 1])) for pair in pairs for i in pair],
                                outline_color=colour, thickness=2.0)
    return fm.ImageAnnotations(points=[points, bones])


def _calibration(msg: FrameMsg) -> fm.CameraCalibration:
    k = msg.intrinsics
    return fm.CameraCalibration(timestamp=stamp(msg.timestamp_s), frame_id=CAMERA_FRAME, width=k.width_px,
                                height=k.height_px, distortion_model="plumb_bob", D=[0.0] * 5,
                                K=[k.focal_px, 0.0, k.cx_px, 0.0, k.focal_px, k.cy_px, 0.0, 0.0, 1.0],
                                R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                                P=[k.focal_px, 0.0, k.cx_px, 0.0, 0.0, k.focal_px, k.cy_px, 0.0, 0.0, 0.0, 1.0, 0.0])


def compressed_image(msg: FrameMsg) -> fm.CompressedImage:
    """The frame as Foxglove's CompressedImage (the image bytes unchanged) in the camera frame."""
    return fm.CompressedImage(timestamp=stamp(msg.timestamp_s), frame_id=CAMERA_FRAME, data=msg.image, format=msg.encoding)


def _camera_records(key: str, time_s: float, camera: CameraPose | None, child: str) -> list[tuple[str, object]]:
    if camera is None:
        return []
    return [(f"{key}/tf", _transform(time_s, child, camera.position_m, camera.rotation)),
            (f"{key}/camera_pose", _pose(time_s, camera.position_m, camera.rotation))]


class Known:
    """What the derivations of later messages need from earlier ones: the latest scene, camera intrinsics and plan."""

    def __init__(self) -> None:
        self.scene: Scene | None = None
        self.intrinsics = None
        self.plan: PlanMsg | None = None

    def update(self, msg) -> None:
        if isinstance(msg, SceneMsg):
            self.scene = msg.to_scene()
        elif isinstance(msg, (ObservationMsg, FrameMsg)):
            self.intrinsics = msg.intrinsics
        elif isinstance(msg, PlanMsg):
            self.plan = msg


_FOREVER = fm.Duration(sec=0, nsec=0)
"""A SceneEntity lifetime of zero: until replaced."""


def obstacles_entity(msg: SceneMsg) -> fm.SceneEntity:
    """The scene's cylinders and boxes standing on its ground, and each no-fly polygon's walls (outlines at the
    ground and :data:`style.NO_FLY_DRAWN_HEIGHT_M` up, and the vertical edges), in the world frame (NED)."""
    ground = msg.ground_d_m
    cylinders = [fm.CylinderPrimitive(pose=fm.Pose(position=_vector((n, e, ground - 0.5 * h)), orientation=_IDENTITY),
                                      size=_vector((2 * r, 2 * r, h)), bottom_scale=1.0, top_scale=1.0,
                                      color=_colour(style.TREE_RGBA)) for n, e, r, h in msg.cylinders]
    cubes = [fm.CubePrimitive(pose=fm.Pose(position=_vector((n, e, ground - 0.5 * h)), orientation=quaternion(_yaw_rotation(yaw))),
                              size=_vector((length, width, h)), color=_colour(style.BUILDING_RGBA))
             for n, e, length, width, yaw, h in msg.boxes]
    lines = []
    top = ground - style.NO_FLY_DRAWN_HEIGHT_M
    for poly in msg.to_scene().no_fly:
        points, indices = [], []
        for i, (n, e) in enumerate(poly):
            points += [_point((n, e, ground)), _point((n, e, top))]
            j = (i + 1) % len(poly)
            indices += [2 * i, 2 * j, 2 * i + 1, 2 * j + 1, 2 * i, 2 * i + 1]
        lines.append(fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=0.05, points=points,
                                      indices=indices, color=_colour(style.NO_FLY_RGBA)))
    return fm.SceneEntity(timestamp=stamp(msg.timestamp_s), frame_id=WORLD_FRAME, id="obstacles", lifetime=_FOREVER,
                          cylinders=cylinders, cubes=cubes, lines=lines)


def _occlusion_records(key: str, msg: GroundTruthMsg, known: Known) -> list[tuple[str, object]]:
    """The true joints an obstacle hid from the true camera: magenta spheres and their blocked lines of sight in 3D,
    magenta circles on the image (when the intrinsics are known)."""
    t = float(msg.timestamp_s)
    hidden = views.hidden_joints(known.scene, msg.joints_m, msg.camera, known.intrinsics)
    joints = np.asarray(msg.joints_m)[hidden.occluded]
    colour = _colour(style.OCCLUDED_RGBA)
    size = _vector((3 * style.JOINT_RADIUS_M,) * 3)
    spheres = [fm.SpherePrimitive(pose=fm.Pose(position=_vector(p), orientation=_IDENTITY), size=size, color=colour)
               for p in joints]
    origin = _point(msg.camera.position_m)
    sight = [fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=0.01, color=colour,
                              points=[q for p in joints for q in (origin, _point(p))])] if len(joints) else []
    out = [(f"{key}/occluded", fm.SceneUpdate(entities=[fm.SceneEntity(
        timestamp=stamp(t), frame_id=WORLD_FRAME, id="occluded", lifetime=fm.Duration(sec=int(_LIFETIME_S), nsec=0),
        spheres=spheres, lines=sight)]))]
    if known.intrinsics is not None:
        shown = hidden.occluded & ~hidden.out_of_frame
        out.append((f"{key}/occluded_annotations", fm.ImageAnnotations(points=[fm.PointsAnnotation(
            timestamp=stamp(t), type=fm.PointsAnnotationType.Points, thickness=10.0, outline_color=colour,
            fill_color=_colour((0.0, 0.0, 0.0, 0.0)),
            points=[fm.Point2(x=float(u), y=float(v)) for u, v in hidden.pixels_px[shown]])])))
    return out


def _chosen_view_records(key: str, msg: WindowMsg, known: Known) -> list[tuple[str, object]]:
    """The chosen candidate's camera of the plan of this window's frame: a red frustum at its path's end."""
    plan = known.plan
    if plan is None or plan.frame_id != msg.frame_id or known.intrinsics is None:
        return []
    camera = views.chosen_view(plan.positions_m, plan.chosen_index, views.forecast_pelvis(msg.joints_m))
    if camera is None:
        return []
    segments = views.frustum_lines(camera, known.intrinsics, style.CHOSEN_VIEW_DEPTH_M)
    line = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=0.03, color=_colour(style.CHOSEN_VIEW_RGBA),
                            points=[_point(p) for seg in segments for p in seg])
    return [(f"{key}/chosen_view", fm.SceneUpdate(entities=[fm.SceneEntity(
        timestamp=stamp(msg.timestamp_s), frame_id=WORLD_FRAME, id="chosen_view",
        lifetime=fm.Duration(sec=int(_LIFETIME_S), nsec=0), lines=[line])]))]


def derived(key: str, msg, known: Known | None = None) -> list[tuple[str, object]]:
    """The Foxglove messages derived from ``msg`` received on ``key``: ``(topic, message)`` pairs, topics under ``key``.
    ``known``: what earlier messages told (update it with each message first); without it, what needs it is left out."""
    t = float(msg.timestamp_s)
    if isinstance(msg, SceneMsg):
        return [(f"{key}/obstacles", fm.SceneUpdate(entities=[obstacles_entity(msg)]))]
    if isinstance(msg, VehicleMsg):
        rot = _yaw_rotation(msg.yaw_rad)
        return [(f"{key}/tf", _transform(t, DRONE_FRAME, msg.position_m, rot)), (f"{key}/pose", _pose(t, msg.position_m, rot))]
    if isinstance(msg, FusedPoseMsg):
        return [(f"{key}/scene", fm.SceneUpdate(entities=[skeleton_entity(t, "fused", msg.joints_m, style.FUSED_RGBA)]))]
    if isinstance(msg, GroundTruthMsg):
        occluded = _occlusion_records(key, msg, known) if known is not None and known.scene is not None else []
        return [(f"{key}/scene", fm.SceneUpdate(entities=[skeleton_entity(t, "true", msg.joints_m, style.TRUE_RGBA)])),
                *_camera_records(key, t, msg.camera, TRUE_CAMERA_FRAME), *occluded]
    if isinstance(msg, PlanMsg):
        return [(f"{key}/scene", fm.SceneUpdate(entities=[candidates_entity(msg)]))]
    if isinstance(msg, WindowMsg):
        future = range(msg.current_index + 1, msg.times_s.size)
        chosen = _chosen_view_records(key, msg, known) if known is not None else []
        return [(f"{key}/scene", fm.SceneUpdate(entities=[
            skeleton_entity(t, f"forecast/{i - msg.current_index}", msg.joints_m[i], style.FORECAST_RGBA) for i in future])),
            *chosen]
    if isinstance(msg, ObservationMsg):
        return [(f"{key}/annotations", _image_points(msg)), *_camera_records(key, t, msg.camera, CAMERA_FRAME)]
    if isinstance(msg, FrameMsg):
        return [(f"{key}/calibration", _calibration(msg)), *_camera_records(key, t, msg.camera, CAMERA_FRAME)]
    return []
