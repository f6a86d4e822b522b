"""``activemocap fuse``: calibration, then sliding-window fusion of a simulated capture, with errors.

1. Calibration: the subject holds the motion's first pose while the camera visits
   ``calibration.views`` viewpoints on a circle (``calibration.radius_m``, ``calibration.height_m``
   above the pelvis); the static-pose fit gives the bone lengths.
2. Capture: the motion at 5 Hz seen from a camera ``fusion.demo_orbit_radius_m`` from the pelvis and
   ``fusion.demo_camera_height_m`` above it, looking at the pelvis: ``--views orbit`` circles at
   ``fusion.demo_orbit_rate_rad_s``, ``--views fixed`` stays where it started (and only turns).
   Observations follow the noisy-ground-truth protocol of ``[observation]``.
3. Fusion with :class:`service.fusion.fuser.PoseFuser` and the calibrated bones.

Errors are mean per-joint position errors (MPJPE, metres) against the true joints:

* ``fused``: the middle frame of each window (the paper's protocol; ``fused_current``: the latest frame);
* ``lift``: the single-frame lift scaled to the calibrated bones, rotated to NED and placed at the
  pelvis of the back-projection (:func:`service.fusion.initialise.lift_pose`);
* ``backprojection``: the 2D joints back-projected to the depth matching an average human;
* ``*_pelvis_aligned``: the same after subtracting each pose's pelvis (shape only).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

MOTION_RATE_HZ = 5.0
DEFAULT_FRAMES = 40


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fuse",
        help="calibrate, then fuse a simulated capture and print the 3D pose errors",
        description="Calibrate the subject's bone lengths from a circling camera, then fuse the 3D pose of a motion "
        "seen from a simulated camera (sliding-window MAP) and print the mean per-joint position error (metres) of "
        "the fused poses, the single-frame lift and the back-projection.",
    )
    p.add_argument("--motion", default="walk", metavar="NAME|PATH",
                   help="procedural motion (walk, run_circle, dance, stand; options as 'run_circle:radius_m=5') or a "
                   ".amc/.bvh file (default: walk)")
    p.add_argument("--views", choices=("fixed", "orbit"), default="orbit", help="camera path during the capture (default: orbit)")
    p.add_argument("--frames", type=int, default=None, help=f"captured frames (default: {DEFAULT_FRAMES}, "
                   "or the whole file if shorter)")
    p.add_argument("--rate-hz", type=float, default=MOTION_RATE_HZ, help=f"camera frame rate of the capture, Hz (default: {MOTION_RATE_HZ:g}); "
                   "the window is fusion.past_window_s + future_window_s seconds")
    p.add_argument("--seed", type=int, default=0, help="seed of the observation noise and the procedural motion (default: 0)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the results as JSON to FILE (atomically)")
    p.add_argument("--config", type=Path, default=None, metavar="FILE", help="config file over the built-in defaults")
    p.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    import config
    from core.arguments import CliError, check_output_file, check_seed
    from core.observation import InputError
    from sim_bridge.motion import MotionError

    if args.frames is not None and args.frames < 1:
        raise CliError(f"--frames must be a positive integer, got {args.frames}")
    if not 0.5 <= args.rate_hz <= 60.0:
        raise CliError(f"--rate-hz must be between 0.5 and 60 Hz, got {args.rate_hz:g}")
    check_seed("--seed", args.seed)
    check_output_file("--json", args.json)
    try:
        cfg = config.load(args.config)
        results = run_fuse(cfg, args.motion, args.views, args.frames, args.seed, progress=True, rate_hz=args.rate_hz)
    except (config.ConfigError, MotionError, InputError) as exc:
        raise CliError(str(exc)) from None
    print(format_results(results))
    if args.json is not None:
        from service.fusion.calibration import write_json_atomic

        try:
            write_json_atomic(args.json, results)
        except OSError as exc:
            raise CliError(f"--json {args.json}: {exc}") from None
        print(f"wrote {args.json}")
    return 0


def run_fuse(cfg, motion: str, views: str, frames: int | None, seed: int, progress: bool = False,
             rate_hz: float = MOTION_RATE_HZ) -> dict:
    """The whole demo on config ``cfg`` with the camera at ``rate_hz``; returns the JSON-ready results (errors in metres)."""
    import numpy as np
    from tqdm import tqdm

    from core.camera import Intrinsics
    from service.fusion.calibration import CalibrationWeights, calibrate
    from service.fusion.fuser import FuserSettings, PoseFuser
    from service.fusion.initialise import backproject_pose, lift_pose
    from core.skeleton import PELVIS, bone_lengths
    from sim_bridge.motion import MotionError, load_motion
    from sim_bridge.observe import ObservationNoise, orbit_cameras, ring_cameras, simulate_observations

    intrinsics = Intrinsics.from_config(cfg.section("camera"))
    noise = ObservationNoise.from_config(cfg.section("observation"))
    fusion = cfg.section("fusion")
    calib = cfg.section("calibration")
    rng = np.random.default_rng(seed)

    try:
        clip = load_motion(motion, rate_hz=rate_hz, num_frames=frames or DEFAULT_FRAMES, seed=seed,
                           extend="loop" if frames is not None else "error")
    except MotionError:
        if frames is not None:
            raise
        clip = load_motion(motion, rate_hz=rate_hz, seed=seed)
    joints, times = clip.joints_m, clip.times_s

    still = joints[0]
    cal_cams = ring_cameras(still[PELVIS], int(calib["views"]), float(calib["radius_m"]), float(calib["height_m"]))
    n_views = cal_cams.batch_shape[0]
    cal_obs = simulate_observations(
        np.broadcast_to(still, (n_views,) + still.shape), cal_cams, intrinsics, noise, rng, np.arange(n_views) / MOTION_RATE_HZ
    )
    normalisation = fusion["normalisation"]
    calibration = calibrate(cal_obs, CalibrationWeights.from_config(calib, normalisation), int(calib["max_iterations"]))
    true_bones = bone_lengths(still)

    rate = float(fusion["demo_orbit_rate_rad_s"]) if views == "orbit" else 0.0
    pelvis = joints[:, PELVIS]
    cams = orbit_cameras(pelvis, times, float(fusion["demo_orbit_radius_m"]), float(fusion["demo_camera_height_m"]), rate)
    if views == "fixed":
        from core.camera import camera_looking_at

        cams = camera_looking_at(np.broadcast_to(cams.position_m[0], pelvis.shape), pelvis)
    observations = simulate_observations(joints, cams, intrinsics, noise, rng, times)

    settings = FuserSettings.from_config(cfg, rate_hz)
    fuser = PoseFuser(calibration.bone_lengths_m, settings)
    middle, current = {}, []
    not_converged = 0
    iterations = []
    for i, obs in enumerate(tqdm(observations, desc="fuse", unit="frame", file=sys.stderr, disable=None if progress else True)):
        result = fuser.update(obs)
        not_converged += not result.converged
        iterations.append(result.iterations)
        current.append(result.current_pose_m)
        m = min(result.middle_index, result.current_index)
        middle[i - result.current_index + m] = result.poses_m[m]
    frames_mid = np.array(sorted(middle))
    fused_mid = np.stack([middle[f] for f in frames_mid])
    lift = np.stack([lift_pose(o, calibration.bone_lengths_m, lift_noise_std_m=settings.lift_noise_std_m) for o in observations])
    back = np.stack([backproject_pose(o) for o in observations])

    def mpjpe(est, true) -> float:
        return float(np.mean(np.linalg.norm(est - true, axis=-1)))

    def aligned(est, true) -> float:
        return mpjpe(est - est[:, PELVIS : PELVIS + 1], true - true[:, PELVIS : PELVIS + 1])

    return {
        "motion": clip.name,
        "views": views,
        "frames": int(joints.shape[0]),
        "rate_hz": float(rate_hz),
        "seed": int(seed),
        "calibration": {
            "views": n_views,
            "converged": bool(calibration.converged),
            "bone_length_error_mean_m": float(np.mean(np.abs(calibration.bone_lengths_m - true_bones))),
            "bone_length_error_max_m": float(np.max(np.abs(calibration.bone_lengths_m - true_bones))),
        },
        "errors_m": {
            "fused": mpjpe(fused_mid, joints[frames_mid]),
            "fused_current": mpjpe(np.stack(current), joints),
            "lift": mpjpe(lift, joints),
            "backprojection": mpjpe(back, joints),
            "fused_pelvis_aligned": aligned(fused_mid, joints[frames_mid]),
            "lift_pelvis_aligned": aligned(lift, joints),
            "backprojection_pelvis_aligned": aligned(back, joints),
        },
        "fusion": {
            "past_frames": settings.past_frames,
            "future_frames": settings.future_frames,
            "mean_iterations": float(np.mean(iterations)),
            "updates_not_converged": int(not_converged),
        },
    }


def format_results(results: dict) -> str:
    e = results["errors_m"]
    c = results["calibration"]
    lines = [
        f"motion {results['motion']}, {results['frames']} frames, views {results['views']}, seed {results['seed']}",
        f"calibration: {c['views']} views, bone-length error mean {c['bone_length_error_mean_m']:.4f} m, "
        f"max {c['bone_length_error_max_m']:.4f} m",
        "mean per-joint position error (m):       absolute   pelvis-aligned",
        f"  fused (window middle frame)            {e['fused']:8.4f}   {e['fused_pelvis_aligned']:8.4f}",
        f"  fused (current frame)                  {e['fused_current']:8.4f}",
        f"  single-frame lift                      {e['lift']:8.4f}   {e['lift_pelvis_aligned']:8.4f}",
        f"  back-projection (average human depth)  {e['backprojection']:8.4f}   {e['backprojection_pelvis_aligned']:8.4f}",
        f"fusion: k={results['fusion']['past_frames']} + M={results['fusion']['future_frames']}, "
        f"{results['fusion']['mean_iterations']:.1f} iterations per update, "
        f"{results['fusion']['updates_not_converged']} updates not converged",
    ]
    return "\n".join(lines)
