"""Simulated detections: the paper's "noisy ground truth" protocol.

* 2D: the true joints projected into the camera, plus Gaussian pixel noise on each coordinate.
* Lift: the true pose relative to the pelvis, in the camera frame (x right, y down, z forward),
  plus Gaussian noise on each coordinate of each non-pelvis joint (the pelvis entry stays 0:
  the lift is pelvis-relative by definition).
* Joints behind the camera or projecting outside the image get zero 2D confidence (their
  pixel values stay finite); all lift confidences are 1.

Noise means and stds are scalars or per-joint (15,) arrays. Everything random comes from the
``numpy.random.Generator`` passed in, so a seed reproduces the observations exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.camera import CameraPose, Intrinsics, in_front, in_image, project, world_to_camera
from service.observation import InputError, Observation, checked_array
from service.skeleton import NUM_JOINTS, PELVIS


def _per_joint(name: str, value) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(NUM_JOINTS, float(arr))
    arr = checked_array(name, arr, (NUM_JOINTS,))
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class ObservationNoise:
    """Gaussian noise of the simulated detections; each field a scalar or a per-joint (15,) array.

    ``mean_2d_px``/``std_2d_px``: on each pixel coordinate; ``mean_3d_m``/``std_3d_m``: on each
    lift coordinate, metres (camera frame). Stored as (15,) arrays.
    """

    mean_2d_px: np.ndarray | float = 0.0
    std_2d_px: np.ndarray | float = 3.0
    mean_3d_m: np.ndarray | float = 0.0
    std_3d_m: np.ndarray | float = 0.05

    def __post_init__(self) -> None:
        for name in ("mean_2d_px", "std_2d_px", "mean_3d_m", "std_3d_m"):
            arr = _per_joint(name, getattr(self, name))
            if name.startswith("std") and np.any(arr < 0):
                raise InputError(f"{name}: must be >= 0")
            object.__setattr__(self, name, arr)

    @classmethod
    def from_config(cls, section: dict) -> "ObservationNoise":
        """From the ``[observation]`` table; a non-empty ``*_per_joint`` list (15 values) overrides its scalar."""

        def pick(key: str):
            per_joint = section.get(f"{key}_per_joint", [])
            return per_joint if len(per_joint) else section[key]

        return cls(
            mean_2d_px=pick("noise_2d_mean_px"),
            std_2d_px=pick("noise_2d_std_px"),
            mean_3d_m=pick("noise_3d_mean_m"),
            std_3d_m=pick("noise_3d_std_m"),
        )


def simulate_observations(
    joints_m,
    cameras: CameraPose,
    intrinsics: Intrinsics,
    noise: ObservationNoise,
    rng: np.random.Generator,
    times_s,
    first_frame_id: int = 0,
) -> list[Observation]:
    """Noisy observations of true poses ``joints_m`` (T, 15, 3) NED seen from ``cameras`` (batch (T,)) at ``times_s`` (T,).

    Vectorised over frames; draws the 2D noise (T, 15, 2) then the lift noise (T, 15, 3) from ``rng``.
    """
    joints = checked_array("joints_m", joints_m, (None, NUM_JOINTS, 3))
    n = joints.shape[0]
    times = checked_array("times_s", times_s, (n,))
    if cameras.batch_shape != (n,):
        raise InputError(f"cameras: expected batch shape ({n},), got {cameras.batch_shape}")
    true_px = project(joints, cameras, intrinsics)
    visible = in_front(joints, cameras) & in_image(true_px, intrinsics)
    px = true_px + noise.mean_2d_px[:, None] + noise.std_2d_px[:, None] * rng.standard_normal((n, NUM_JOINTS, 2))
    relative = joints - joints[:, PELVIS : PELVIS + 1, :]
    lift = world_to_camera(relative, CameraPose(np.zeros((n, 3)), cameras.rotation))
    lift_noise = noise.mean_3d_m[:, None] + noise.std_3d_m[:, None] * rng.standard_normal((n, NUM_JOINTS, 3))
    lift_noise[:, PELVIS] = 0.0
    lift = lift + lift_noise
    return [
        Observation(
            timestamp_s=float(times[i]),
            keypoints_px=px[i],
            confidence=visible[i].astype(float),
            lift_m=lift[i],
            camera=cameras[i],
            intrinsics=intrinsics,
            lift_confidence=np.ones(NUM_JOINTS),
            frame_id=first_frame_id + i,
        )
        for i in range(n)
    ]


def simulate_observation(
    joints_m,
    camera: CameraPose,
    intrinsics: Intrinsics,
    noise: ObservationNoise,
    rng: np.random.Generator,
    time_s: float,
    frame_id: int = 0,
) -> Observation:
    """One noisy observation of a true pose (15, 3) from one camera (batch ())."""
    joints = checked_array("joints_m", joints_m, (NUM_JOINTS, 3))
    if camera.batch_shape != ():
        raise InputError(f"camera: expected a single camera pose, got batch shape {camera.batch_shape}")
    cams = CameraPose(camera.position_m[None], camera.rotation[None])
    return simulate_observations(joints[None], cams, intrinsics, noise, rng, [time_s], frame_id)[0]


def orbit_cameras(
    targets_m, times_s, radius_m: float, height_m: float, rate_rad_s: float = 0.0, phase_rad: float = 0.0
) -> CameraPose:
    """Cameras (batch (T,)) circling moving targets (T, 3) NED: at ``radius_m`` horizontally, ``height_m`` above, looking at them.

    The bearing from the target is ``phase_rad + rate_rad_s * (t - t0)`` (NED yaw convention);
    ``rate_rad_s = 0`` keeps a constant bearing (a camera that follows without circling).
    """
    from service.camera import camera_looking_at

    targets = checked_array("targets_m", targets_m, (None, 3))
    times = checked_array("times_s", times_s, (targets.shape[0],))
    bearing = phase_rad + rate_rad_s * (times - times[0])
    offset = np.stack([radius_m * np.cos(bearing), radius_m * np.sin(bearing), np.full_like(bearing, -height_m)], axis=-1)
    return camera_looking_at(targets + offset, targets)


def ring_cameras(target_m, num_views: int, radius_m: float, height_m: float, phase_rad: float = 0.0) -> CameraPose:
    """``num_views`` cameras (batch (V,)) evenly spaced on a circle around a static target (3,), looking at it."""
    from service.camera import camera_looking_at

    target = checked_array("target_m", target_m, (3,))
    bearing = phase_rad + 2.0 * np.pi * np.arange(num_views) / num_views
    offset = np.stack([radius_m * np.cos(bearing), radius_m * np.sin(bearing), np.full_like(bearing, -height_m)], axis=-1)
    return camera_looking_at(target + offset, np.broadcast_to(target, offset.shape))
