"""Simulated detections: the paper's "noisy ground truth" protocol.

* 2D: the true joints projected into the camera, plus Gaussian pixel noise on each coordinate.
* Lift: the true pose relative to the pelvis, in the camera frame (x right, y down, z forward),
  plus Gaussian noise on each coordinate of each non-pelvis joint (the pelvis entry stays 0:
  the lift is pelvis-relative by definition).
* Joints behind the camera or projecting outside the image get zero 2D confidence (their
  pixel values stay finite); all lift confidences are 1.
* With a scene (:class:`core.scene.Scene`), so do the joints whose line of sight from the camera
  centre a cylinder or a box cuts (occluded: a tree or a wall in front of them).

Noise means and stds are scalars or per-joint (15,) arrays. A real detector's error does not
average out from frame to frame, so the noise may be correlated in time: each coordinate's noise
is then a stationary AR(1) process, ``e_t = rho e_{t-1} + sqrt(1 - rho^2) sigma w_t`` with
``rho = exp(-dt / correlation_s)`` (``ObservationNoise.correlation_s``, config
``observation.noise_correlation_s``; 0 = white), so every frame keeps the same spread sigma.
Everything random comes from the ``numpy.random.Generator`` passed in (or the
:class:`NoiseProcess` that carries the correlation from call to call), so a seed reproduces the
observations exactly; white noise draws exactly what it drew before correlation existed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.camera import CameraPose, Intrinsics, in_front, in_image, project, world_to_camera
from core.observation import InputError, Observation, checked_array
from core.observation_model import DEFAULT_MODEL_FILE, MIRROR, ObservationModel, load_observation_model
from core.scene import Scene
from core.skeleton import NUM_JOINTS, PELVIS


OBSERVATION_MODELS = ("gaussian", "learned")
"""``observation.model``: the Gaussian (AR(1)) noise of the ``noise_*`` keys, or the learned view table."""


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
    lift coordinate, metres (camera frame). Stored as (15,) arrays. ``correlation_s``: the AR(1)
    correlation time of the noise, seconds (0 = white; module docstring).
    """

    mean_2d_px: np.ndarray | float = 0.0
    std_2d_px: np.ndarray | float = 3.0
    mean_3d_m: np.ndarray | float = 0.0
    std_3d_m: np.ndarray | float = 0.05
    correlation_s: float = 0.0
    model: ObservationModel | None = None
    """The learned view table (``observation.model = "learned"``): when set, the 2D and lift spreads, the
    missed frames and joints, the confidences and the left/right swaps come from it by view, and the four
    Gaussian fields above are not used (module docstring)."""

    def __post_init__(self) -> None:
        if self.model is not None and not isinstance(self.model, ObservationModel):
            raise InputError(f"model: expected an ObservationModel or None, got {type(self.model).__name__}")
        for name in ("mean_2d_px", "std_2d_px", "mean_3d_m", "std_3d_m"):
            arr = _per_joint(name, getattr(self, name))
            if name.startswith("std") and np.any(arr < 0):
                raise InputError(f"{name}: must be >= 0")
            object.__setattr__(self, name, arr)
        if not np.isfinite(self.correlation_s) or self.correlation_s < 0:
            raise InputError(f"correlation_s: must be finite and >= 0, got {self.correlation_s!r}")

    @classmethod
    def from_config(cls, section: dict) -> "ObservationNoise":
        """From the ``[observation]`` table; a non-empty ``*_per_joint`` list (15 values) overrides its scalar.
        ``model = "learned"`` loads ``model_file`` (its correlation time replaces ``noise_correlation_s``)."""

        def pick(key: str):
            per_joint = section.get(f"{key}_per_joint", [])
            return per_joint if len(per_joint) else section[key]

        kind = section.get("model", "gaussian")
        if kind not in OBSERVATION_MODELS:
            raise InputError(f"observation.model: {kind!r} is not one of {', '.join(OBSERVATION_MODELS)}")
        model = load_observation_model(section.get("model_file", DEFAULT_MODEL_FILE)) if kind == "learned" else None
        return cls(
            mean_2d_px=pick("noise_2d_mean_px"),
            std_2d_px=pick("noise_2d_std_px"),
            mean_3d_m=pick("noise_3d_mean_m"),
            std_3d_m=pick("noise_3d_std_m"),
            correlation_s=model.correlation_s if model is not None else float(section.get("noise_correlation_s", 0.0)),
            model=model,
        )


class NoiseProcess:
    """Unit-variance noise of the 2D joints (15, 2) and the lift (15, 3) of successive frames, AR(1) in time.

    ``draw(times_s)`` continues the process from the last frame it drew (the first frame ever is
    a fresh draw); with ``correlation_s = 0`` every frame is independent and the draws are
    ``rng.standard_normal((n, 15, 2))`` then ``rng.standard_normal((n, 15, 3))``, as before.
    """

    def __init__(self, rng: np.random.Generator, correlation_s: float = 0.0):
        if not np.isfinite(correlation_s) or correlation_s < 0:
            raise InputError(f"correlation_s: must be finite and >= 0, got {correlation_s!r}")
        self.rng = rng
        self.correlation_s = float(correlation_s)
        self._last: tuple[float, np.ndarray, np.ndarray] | None = None

    def draw(self, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit-variance draws ``(z_2d (n, 15, 2), z_3d (n, 15, 3))`` for frames at ``times_s`` (n,), seconds."""
        n = len(times_s)
        z2 = self.rng.standard_normal((n, NUM_JOINTS, 2))
        z3 = self.rng.standard_normal((n, NUM_JOINTS, 3))
        if self.correlation_s > 0:
            last = self._last
            for i, t in enumerate(np.asarray(times_s, dtype=float)):
                if last is not None:
                    rho = float(np.exp(-max(t - last[0], 0.0) / self.correlation_s))
                    keep = np.sqrt(1.0 - rho * rho)
                    z2[i] = rho * last[1] + keep * z2[i]
                    z3[i] = rho * last[2] + keep * z3[i]
                last = (float(t), z2[i], z3[i])
            self._last = last
        return z2, z3


def simulate_observations(
    joints_m,
    cameras: CameraPose,
    intrinsics: Intrinsics,
    noise: ObservationNoise,
    rng: np.random.Generator | NoiseProcess,
    times_s,
    first_frame_id: int = 0,
    scene: Scene | None = None,
) -> list[Observation]:
    """Noisy observations of true poses ``joints_m`` (T, 15, 3) NED seen from ``cameras`` (batch (T,)) at ``times_s`` (T,).

    Vectorised over frames; draws the 2D noise (T, 15, 2) then the lift noise (T, 15, 3). ``rng``:
    a Generator (the T frames are one sequence, correlated by ``noise.correlation_s``) or a
    :class:`NoiseProcess` that continues across calls (its own correlation time). ``scene``: its obstacles
    hide the joints behind them (zero 2D confidence; None or empty: nothing hides).
    """
    joints = checked_array("joints_m", joints_m, (None, NUM_JOINTS, 3))
    n = joints.shape[0]
    times = checked_array("times_s", times_s, (n,))
    if cameras.batch_shape != (n,):
        raise InputError(f"cameras: expected batch shape ({n},), got {cameras.batch_shape}")
    true_px = project(joints, cameras, intrinsics)
    visible = in_front(joints, cameras) & in_image(true_px, intrinsics)
    if scene is not None and not scene.empty:
        visible &= ~scene.sight_blocked(cameras.position_m[:, None, :], joints)
    process = rng if isinstance(rng, NoiseProcess) else NoiseProcess(rng, noise.correlation_s)
    z2, z3 = process.draw(times)
    relative = joints - joints[:, PELVIS : PELVIS + 1, :]
    lift = world_to_camera(relative, CameraPose(np.zeros((n, 3)), cameras.rotation))
    if noise.model is not None:
        px, confidence, lift, lift_confidence = _learned(noise.model, joints, cameras, true_px, visible, lift, z2, z3,
                                                         process.rng)
    else:
        px = true_px + noise.mean_2d_px[:, None] + noise.std_2d_px[:, None] * z2
        lift_noise = noise.mean_3d_m[:, None] + noise.std_3d_m[:, None] * z3
        lift_noise[:, PELVIS] = 0.0
        lift = lift + lift_noise
        confidence, lift_confidence = visible.astype(float), np.ones((n, NUM_JOINTS))
    return [
        Observation(
            timestamp_s=float(times[i]),
            keypoints_px=px[i],
            confidence=confidence[i],
            lift_m=lift[i],
            camera=cameras[i],
            intrinsics=intrinsics,
            lift_confidence=lift_confidence[i],
            frame_id=first_frame_id + i,
        )
        for i in range(n)
    ]


def _learned(model: ObservationModel, joints, cameras: CameraPose, true_px, visible, lift, z2, z3, rng: np.random.Generator):
    """2D joints, confidences, lift and lift confidences (T frames) drawn from the learned view table: the unit
    draws ``z2``/``z3`` scaled by the view's spreads, then (T, 17) uniforms (one for the frame's miss, one for its
    swap, one per joint for its miss) from ``rng``. A swapped frame has every sided joint's 2D point, confidence
    and lift exchanged with its other side's; a missed frame has zero confidences throughout."""
    view = model.lookup(cameras.position_m, joints)
    u = rng.random((joints.shape[0], 2 + NUM_JOINTS))
    found = u[:, 0] >= view.frame_miss
    swap = found & (u[:, 1] < view.swap)
    seen = found[:, None] & (u[:, 2:] >= view.joint_miss)
    px = true_px + view.std_2d_px[..., None] * z2
    lift_noise = view.std_3d_m[..., None] * z3
    lift_noise[:, PELVIS] = 0.0
    lift = lift + lift_noise
    confidence = np.where(seen & visible, view.confidence, 0.0)
    px[swap] = px[swap][:, MIRROR]
    lift[swap] = lift[swap][:, MIRROR]
    confidence[swap] = confidence[swap][:, MIRROR]
    lift_confidence = np.where(found[:, None], 1.0, 0.0) * np.ones(NUM_JOINTS)
    return px, confidence, lift, lift_confidence


def simulate_observation(
    joints_m,
    camera: CameraPose,
    intrinsics: Intrinsics,
    noise: ObservationNoise,
    rng: np.random.Generator | NoiseProcess,
    time_s: float,
    frame_id: int = 0,
    scene: Scene | None = None,
) -> Observation:
    """One noisy observation of a true pose (15, 3) from one camera (batch ()); pass a
    :class:`NoiseProcess` to keep the noise correlated from one call to the next."""
    joints = checked_array("joints_m", joints_m, (NUM_JOINTS, 3))
    if camera.batch_shape != ():
        raise InputError(f"camera: expected a single camera pose, got batch shape {camera.batch_shape}")
    cams = CameraPose(camera.position_m[None], camera.rotation[None])
    return simulate_observations(joints[None], cams, intrinsics, noise, rng, [time_s], frame_id, scene)[0]


def orbit_cameras(
    targets_m, times_s, radius_m: float, height_m: float, rate_rad_s: float = 0.0, phase_rad: float = 0.0
) -> CameraPose:
    """Cameras (batch (T,)) circling moving targets (T, 3) NED: at ``radius_m`` horizontally, ``height_m`` above, looking at them.

    The bearing from the target is ``phase_rad + rate_rad_s * (t - t0)`` (NED yaw convention);
    ``rate_rad_s = 0`` keeps a constant bearing (a camera that follows without circling).
    """
    from core.camera import camera_looking_at

    targets = checked_array("targets_m", targets_m, (None, 3))
    times = checked_array("times_s", times_s, (targets.shape[0],))
    bearing = phase_rad + rate_rad_s * (times - times[0])
    offset = np.stack([radius_m * np.cos(bearing), radius_m * np.sin(bearing), np.full_like(bearing, -height_m)], axis=-1)
    return camera_looking_at(targets + offset, targets)


def ring_cameras(target_m, num_views: int, radius_m: float, height_m: float, phase_rad: float = 0.0) -> CameraPose:
    """``num_views`` cameras (batch (V,)) evenly spaced on a circle around a static target (3,), looking at it."""
    from core.camera import camera_looking_at

    target = checked_array("target_m", target_m, (3,))
    bearing = phase_rad + 2.0 * np.pi * np.arange(num_views) / num_views
    offset = np.stack([radius_m * np.cos(bearing), radius_m * np.sin(bearing), np.full_like(bearing, -height_m)], axis=-1)
    return camera_looking_at(target + offset, np.broadcast_to(target, offset.shape))
