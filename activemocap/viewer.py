"""The Rerun view of one flight: every message of a recording (or of a live drone) logged as Rerun entities.

Entity paths (NED world, z down; timelines ``frame`` = the camera frame id and ``flight_time`` =
seconds since the first message):

* ``world/fused/{joints,bones}``: the fused skeleton (orange); ``world/truth/{joints,bones}``: the
  simulation's true one (blue); ``world/forecast/{joints,bones}``: the window's forecast frames (violet).
* ``world/drone`` and ``world/drone/trail``: the vehicle and the path it flew (black).
* ``world/candidates``: each candidate's predicted path, viridis by predicted uncertainty within the
  plan (dark = lowest), grey when invalid; ``world/candidates/chosen``: the chosen one's end (red).
* ``world/camera``: the camera pose; ``world/camera/image``: a pinhole with the frame's image,
  ``.../observed`` (green) and ``.../reprojected`` (the fused pose projected, orange) 2D joints.
* ``world/scene/{cylinders,boxes,no_fly}``: the obstacles of the scene message (static).
* ``world/occluded`` (and ``.../sight``, the blocked lines of sight): the joints an obstacle hid from the
  camera, magenta, and ``world/camera/image/occluded`` the same on the image; from the truth and its camera
  in simulation, else from the fused pose and the frame's camera. ``plots/hidden_joints/{occluded,out_of_frame}``
  count them per frame (:mod:`service.recording.views`).
* ``world/chosen_view``: the chosen candidate's camera (a red pinhole frustum) at the end of its path, aimed
  at the window's forecast pelvis; ``world/chosen_views``: the ends of every chosen path so far.
* ``plots/error_m`` (mean per-joint error against the truth, when there is one),
  ``plots/uncertainty`` (the chosen candidate's), ``plots/setpoint_speed_m_s``, ``plots/mission_state``
  (the state's index in :class:`~service.daemon.mission.State`) and ``mission`` (a text log).

:class:`FlightView` does the logging (pure over a Rerun recording stream); ``activemocap view`` feeds it.
"""

from __future__ import annotations

import numpy as np

from core.camera import project
from service.daemon.mission import State
from core.messages import (FrameMsg, FusedPoseMsg, GroundTruthMsg, MissionMsg, ObservationMsg, PlanMsg, SceneMsg,
                              VehicleMsg, WindowMsg)
from service.recording import style, views
from core.skeleton import BONES

STATE_INDEX = {s.value: i for i, s in enumerate(State)}
FRAME_TIMELINE = "frame"
TIME_TIMELINE = "flight_time"
TRAIL_POINTS = 1000
"""The trail keeps the last this many vehicle positions (about 17 minutes at the default 1 Hz): each
update logs the whole strip, so a longer one would make a long flight's .rrd grow quadratically."""
KEEP_FRAMES = 200
"""Per-frame state (fused pose, truth, camera) is kept for the latest this many frames: enough to pair
messages of one frame that arrive apart, bounded for a live view that runs for hours."""


def _remember(table: dict, frame_id: int, value) -> None:
    table[frame_id] = value
    while len(table) > KEEP_FRAMES:
        table.pop(next(iter(table)))


def blueprint():
    """The view's layout: the 3D world left; the camera image, the time series and the mission log right."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/world", name="world (NED)"),
            rrb.Vertical(
                rrb.Spatial2DView(origin="/world/camera/image", name="camera"),
                rrb.Horizontal(rrb.TimeSeriesView(origin="/plots/error_m", name="error (m)"),
                               rrb.TimeSeriesView(origin="/plots/uncertainty", name="uncertainty")),
                rrb.Horizontal(rrb.TimeSeriesView(origin="/plots/setpoint_speed_m_s", name="setpoint speed (m/s)"),
                               rrb.TimeSeriesView(origin="/plots/hidden_joints", name="joints hidden"),
                               rrb.TimeSeriesView(origin="/plots/mission_state", name="mission state")),
                rrb.TextLogView(origin="/mission", name="mission"),
                row_shares=[3, 2, 2, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=False,
    )


def _rgba8(rgba) -> list[int]:
    return [int(round(255 * c)) for c in rgba]


class FlightView:
    """Logs messages into the Rerun recording ``rec`` (a ``rerun.RecordingStream``)."""

    def __init__(self, rec) -> None:
        import rerun as rr

        self.rr = rr
        self.rec = rec
        self._t0: float | None = None
        self._trail: list[np.ndarray] = []
        self._fused: dict[int, np.ndarray] = {}
        self._truth: dict[int, np.ndarray] = {}
        self._camera: dict[int, tuple] = {}
        self._reprojected: dict[int, bool] = {}
        self._intrinsics = None
        self._scene = None
        self._scene_seen: tuple | None = None
        self._plan_msg: PlanMsg | None = None
        self._chosen_ends: list[np.ndarray] = []
        self.frames: set[int] = set()
        self.logged = 0
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True)
        for path, name in (("plots/error_m", "mean per-joint error, m"), ("plots/uncertainty", "chosen candidate's uncertainty"),
                           ("plots/setpoint_speed_m_s", "setpoint speed, m/s"), ("plots/mission_state", "mission state index"),
                           ("plots/hidden_joints/occluded", "occluded by an obstacle"),
                           ("plots/hidden_joints/out_of_frame", "out of frame")):
            rec.log(path, rr.SeriesLines(names=name), static=True)

    # --- time ------------------------------------------------------------------------------
    def _time(self, time_s: float, frame_id: int | None = None) -> None:
        if self._t0 is None:
            self._t0 = time_s
        self.rec.reset_time()
        self.rec.set_time(TIME_TIMELINE, duration=max(0.0, time_s - self._t0))
        if frame_id is not None:
            self.rec.set_time(FRAME_TIMELINE, sequence=frame_id)
            self.frames.add(frame_id)

    # --- pieces ----------------------------------------------------------------------------
    def _skeleton(self, path: str, joints_m: np.ndarray, rgba) -> None:
        rr = self.rr
        joints = np.asarray(joints_m, dtype=float).reshape(-1, 15, 3)
        colour = _rgba8(rgba)
        self.rec.log(f"{path}/joints", rr.Points3D(joints.reshape(-1, 3), radii=style.JOINT_RADIUS_M, colors=colour))
        strips = [pose[list(pair)] for pose in joints for pair in BONES]
        self.rec.log(f"{path}/bones", rr.LineStrips3D(strips, radii=style.BONE_WIDTH_M / 2, colors=colour))

    def _log_camera(self, frame_id: int, camera, intrinsics) -> None:
        rr = self.rr
        _remember(self._camera, frame_id, (camera, intrinsics))
        self.rec.log("world/camera", rr.Transform3D(translation=camera.position_m, mat3x3=camera.rotation))
        self.rec.log("world/camera/image", rr.Pinhole(focal_length=intrinsics.focal_px, principal_point=[intrinsics.cx_px, intrinsics.cy_px],
                                                     resolution=[intrinsics.width_px, intrinsics.height_px],
                                                     camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=1.0))
        self._maybe_reproject(frame_id)

    def _maybe_reproject(self, frame_id: int) -> None:
        if frame_id in self._reprojected or frame_id not in self._fused or frame_id not in self._camera:
            return
        camera, intrinsics = self._camera[frame_id]
        pixels = project(self._fused[frame_id], camera, intrinsics)
        self.rec.log("world/camera/image/reprojected", self.rr.Points2D(pixels, radii=4.0, colors=_rgba8(style.REPROJECTED_2D_RGBA)))
        _remember(self._reprojected, frame_id, True)

    def _error(self, frame_id: int) -> None:
        if frame_id in self._fused and frame_id in self._truth:
            err = float(np.mean(np.linalg.norm(self._fused[frame_id] - self._truth[frame_id], axis=-1)))
            self.rec.log("plots/error_m", self.rr.Scalars(err))

    # --- messages --------------------------------------------------------------------------
    def log(self, key: str, msg) -> None:
        """Log one message received on ``key`` (its kind is the message's type)."""
        rr = self.rr
        frame_id = getattr(msg, "frame_id", None)
        self._time(float(msg.timestamp_s), frame_id)
        self.logged += 1
        if isinstance(msg, FusedPoseMsg):
            _remember(self._fused, frame_id, np.asarray(msg.joints_m))
            self._skeleton("world/fused", msg.joints_m, style.FUSED_RGBA)
            self._error(frame_id)
            self._maybe_reproject(frame_id)
            if not self._truth and frame_id in self._camera:  # no simulation: the estimate's occlusion
                self._hidden(msg.joints_m, *self._camera[frame_id])
        elif isinstance(msg, GroundTruthMsg):
            _remember(self._truth, frame_id, np.asarray(msg.joints_m))
            self._skeleton("world/truth", msg.joints_m, style.TRUE_RGBA)
            self._error(frame_id)
            if frame_id not in self._camera and self._intrinsics is not None:
                # No frame or observation carried this frame's camera pose: the simulation's true one.
                self._log_camera(frame_id, msg.camera, self._intrinsics)
            self._hidden(msg.joints_m, msg.camera, self._intrinsics)
        elif isinstance(msg, WindowMsg):
            future = np.asarray(msg.joints_m)[msg.current_index + 1:]
            if future.size:
                self._skeleton("world/forecast", future, style.FORECAST_RGBA)
            else:
                self.rec.log("world/forecast", rr.Clear(recursive=True))
            self.rec.log("plots/setpoint_speed_m_s", rr.Scalars(float(np.linalg.norm(msg.velocity_m_s))))
            self._chosen_view(msg)
        elif isinstance(msg, PlanMsg):
            self._plan(msg)
        elif isinstance(msg, SceneMsg):
            self._log_scene(msg)
        elif isinstance(msg, VehicleMsg):
            p = np.asarray(msg.position_m, dtype=float)
            self._trail.append(p)
            del self._trail[:-TRAIL_POINTS]
            self.rec.log("world/drone", rr.Points3D([p], radii=0.15, colors=_rgba8(style.DRONE_RGBA), labels=[msg.flight_mode]))
            if len(self._trail) >= 2:
                self.rec.log("world/drone/trail", rr.LineStrips3D([np.array(self._trail)], radii=0.02, colors=_rgba8(style.DRONE_RGBA)))
        elif isinstance(msg, MissionMsg):
            self.rec.log("plots/mission_state", rr.Scalars(float(STATE_INDEX.get(msg.state, -1))))
            self.rec.log("mission", rr.TextLog(f"{msg.previous_state or '-'} -> {msg.state}: {msg.reason}", level="INFO"))
        elif isinstance(msg, FrameMsg):
            self._intrinsics = msg.intrinsics
            self.rec.log("world/camera/image", rr.EncodedImage(contents=msg.image, media_type=f"image/{msg.encoding}"))
            if msg.camera is not None and frame_id not in self._camera:
                self._log_camera(frame_id, msg.camera, msg.intrinsics)
        elif isinstance(msg, ObservationMsg):
            self._intrinsics = msg.intrinsics
            seen = np.asarray(msg.confidence) > 0
            kp = np.asarray(msg.keypoints_px)
            colour = _rgba8(style.OBSERVED_2D_RGBA)
            self.rec.log("world/camera/image/observed", rr.Points2D(kp[seen], radii=4.0, colors=colour))
            camera = msg.camera
            if camera is not None and frame_id not in self._camera:
                self._log_camera(frame_id, camera, msg.intrinsics)

    def _log_scene(self, msg: SceneMsg) -> None:
        """The obstacles, static (the daemon repeats its scene with its health: logged again only when it changes)."""
        rr = self.rr
        same = (msg.cylinders.tobytes(), msg.boxes.tobytes(), msg.no_fly_vertices_ne_m.tobytes(), msg.no_fly_sizes,
                msg.ground_d_m)
        if same == self._scene_seen:
            return
        self._scene_seen = same
        self._scene = msg.to_scene()
        ground = msg.ground_d_m
        cyl, box = np.asarray(msg.cylinders), np.asarray(msg.boxes)
        if len(cyl):
            self.rec.log("world/scene/cylinders", rr.Cylinders3D(
                lengths=cyl[:, 3], radii=cyl[:, 2], centers=np.column_stack([cyl[:, :2], ground - 0.5 * cyl[:, 3]]),
                colors=_rgba8(style.TREE_RGBA), fill_mode=rr.components.FillMode.Solid), static=True)
        else:
            self.rec.log("world/scene/cylinders", rr.Clear(recursive=False), static=True)
        if len(box):
            self.rec.log("world/scene/boxes", rr.Boxes3D(
                sizes=box[:, [2, 3, 5]], centers=np.column_stack([box[:, :2], ground - 0.5 * box[:, 5]]),
                rotation_axis_angles=[rr.RotationAxisAngle(axis=(0.0, 0.0, 1.0), radians=float(y)) for y in box[:, 4]],
                colors=_rgba8(style.BUILDING_RGBA), fill_mode=rr.components.FillMode.Solid), static=True)
        else:
            self.rec.log("world/scene/boxes", rr.Clear(recursive=False), static=True)
        walls = []
        top = ground - style.NO_FLY_DRAWN_HEIGHT_M
        for poly in self._scene.no_fly:
            ring = np.vstack([poly, poly[:1]])
            walls += [np.column_stack([ring, np.full(len(ring), ground)]), np.column_stack([ring, np.full(len(ring), top)])]
            walls += [np.array([[n, e, ground], [n, e, top]]) for n, e in poly]
        if walls:
            self.rec.log("world/scene/no_fly", rr.LineStrips3D(walls, radii=0.03, colors=_rgba8(style.NO_FLY_RGBA)), static=True)
        else:
            self.rec.log("world/scene/no_fly", rr.Clear(recursive=False), static=True)

    def _hidden(self, joints_m, camera, intrinsics) -> None:
        """The count of the joints an obstacle hid from ``camera`` and of those out of frame; with a scene, the hidden
        ones (magenta, with their lines of sight)."""
        rr = self.rr
        hidden = views.hidden_joints(self._scene, joints_m, camera, intrinsics)
        self.rec.log("plots/hidden_joints/occluded", rr.Scalars(float(hidden.occluded.sum())))
        self.rec.log("plots/hidden_joints/out_of_frame", rr.Scalars(float(hidden.out_of_frame.sum())))
        if self._scene is None:  # an open field: nothing to draw
            return
        joints = np.asarray(joints_m, dtype=float)[hidden.occluded]
        colour = _rgba8(style.OCCLUDED_RGBA)
        self.rec.log("world/occluded", rr.Points3D(joints, radii=1.5 * style.JOINT_RADIUS_M, colors=colour))
        origin = np.asarray(camera.position_m, dtype=float)
        self.rec.log("world/occluded/sight", rr.LineStrips3D([np.array([origin, p]) for p in joints], radii=0.005,
                                                              colors=colour))
        if intrinsics is not None:
            shown = hidden.occluded & ~hidden.out_of_frame
            self.rec.log("world/camera/image/occluded", rr.Points2D(hidden.pixels_px[shown], radii=6.0, colors=colour))

    def _chosen_view(self, window: WindowMsg) -> None:
        """The chosen candidate's camera of the plan of this window's frame (the plan comes just before it)."""
        rr = self.rr
        plan = self._plan_msg
        if plan is None or plan.frame_id != window.frame_id or self._intrinsics is None:
            return
        camera = views.chosen_view(plan.positions_m, plan.chosen_index, views.forecast_pelvis(window.joints_m))
        if camera is None:
            self.rec.log("world/chosen_view", rr.Clear(recursive=True))
            return
        k = self._intrinsics
        self.rec.log("world/chosen_view", rr.Transform3D(translation=camera.position_m, mat3x3=camera.rotation))
        self.rec.log("world/chosen_view", rr.Pinhole(focal_length=k.focal_px, principal_point=[k.cx_px, k.cy_px],
                                                     resolution=[k.width_px, k.height_px], camera_xyz=rr.ViewCoordinates.RDF,
                                                     image_plane_distance=style.CHOSEN_VIEW_DEPTH_M,
                                                     color=_rgba8(style.CHOSEN_VIEW_RGBA)))
        self._chosen_ends.append(np.asarray(camera.position_m, dtype=float))
        del self._chosen_ends[:-TRAIL_POINTS]
        self.rec.log("world/chosen_views", rr.Points3D(np.array(self._chosen_ends), radii=0.05,
                                                      colors=_rgba8(style.CHOSEN_VIEW_RGBA)))

    def _plan(self, msg: PlanMsg) -> None:
        rr = self.rr
        self._plan_msg = msg
        paths = np.asarray(msg.positions_m)
        if paths.shape[0] == 0 or paths.shape[1] == 0:
            self.rec.log("world/candidates", rr.Clear(recursive=True))
            return
        colours = style.candidate_colours(msg.uncertainty, msg.valid)
        labels = [f"{n} {u:.3g}" for n, u in zip(msg.candidate_names, msg.uncertainty)]
        radii = [0.06 if c == msg.chosen_index else 0.02 for c in range(paths.shape[0])]
        self.rec.log("world/candidates", rr.LineStrips3D(list(paths), radii=radii, colors=(colours * 255).astype(np.uint8),
                                                          labels=labels))
        if msg.chosen_index >= 0:
            self.rec.log("world/candidates/chosen", rr.Points3D([paths[msg.chosen_index, -1]], radii=0.2,
                                                                colors=_rgba8(style.CHOSEN_RGBA),
                                                                labels=[f"chosen: {msg.candidate_names[msg.chosen_index]}"]))
            self.rec.log("plots/uncertainty", rr.Scalars(float(msg.uncertainty[msg.chosen_index])))
        else:
            self.rec.log("world/candidates/chosen", rr.Clear(recursive=False))
