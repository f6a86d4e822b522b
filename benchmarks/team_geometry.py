"""The information floor of multi-view fusion by camera geometry: middle-frame MPJPE of N cameras at fixed separations; prints JSON.

What is measured: how low the daemon's fusion error can go with N cameras (N = 1, 2, 3) that film
the subject from ideal, rigidly kept bearings, as a function of the angle d between them (N = 3:
bearings 0, d, 2d), with no flight, no planning and no calibration error. It tells whether a
policy that places two drones better than a fixed 90-degree formation can gain anything at all.

How, per (motion, seed, N, separation):

* the motion placed in the world as the flight experiment places it
  (:func:`activemocap.experiments.flight.load_episode_clip` at ``mission.subject_position_m``,
  ``sim.subject_heading_rad``); the motion plays from its first frame at frame 0;
* camera i at bearing ``mission.start_bearing_rad + i d`` (+ ``--orbit-deg-s`` x t, clockwise seen
  from above, the formation's direction) round the subject's *true* pelvis, ``--radius-m`` away
  horizontally, at the drones' start altitude (``mission.start_altitude_m`` above the ground) with
  the fixed camera pitch the flight experiment films with (``camera.gimbal_pitch_rad``), yaw
  facing the pelvis;
* every frame on a sample of the camera rate's grid (``--motion-phase-frames 0``), or that fraction of a
  frame off it. Worlds load the clip at 60 Hz (:func:`sim_bridge.motion.sampling_rate`), so the
  phase no longer matters; before they did, a flight's frames fell between the clip's 5 Hz samples
  where it is linearly interpolated, a smoother motion, which lowered the error by up to about 13 %
  (walk, two cameras 90 degrees apart: 0.0425 m on the samples, 0.037 m half a frame off);
* observations from :class:`sim_bridge.world.World` exactly as the (team) flight experiment makes
  them: one world seeded with the seed, the fixed-pitch camera, the config's observation noise,
  each frame captured camera by camera in member order;
* fusion as the daemon does it: :class:`service.fusion.fuser.PoseFuser` with the episode config's
  fuser settings (:func:`activemocap.experiments.flight.episode_config`,
  :func:`service.daemon.runner.pipeline_settings`; k = 6 + M = 3 at 5 Hz), the subject's true
  bones and ankle height (the experiment's "true" calibration), the other cameras' observations
  given with ``add_views`` before the first camera's ``update`` of the same frame, true cameras;
* the metric of the flight experiment (:func:`activemocap.experiments.flight.middle_frame_errors`):
  the MPJPE of each full window's middle frame, averaged over the episode. Also reported, not the
  metric: the same after subtracting the pelvis (shape only) and the pelvis error alone.

Output: per motion, N and separation the mean and std (population) over seeds and each seed's
value, and for each (motion, N) the best separation. Errors in metres.

    python benchmarks/team_geometry.py [--motions walk,dance,...] [--seeds 0,1,2] [--cameras 1,2,3]
        [--separations-deg 30,45,60,90,120,150,180] [--radius-m R] [--orbit-deg-s W] [--frames 120]
        [--motion-phase-frames P] [--config FILE] > team_geometry.json
"""

from __future__ import annotations

import os

if __name__ == "__main__":  # one thread for the numeric libraries, set before numpy loads (not when a test imports this)
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS"):
        os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from types import SimpleNamespace  # noqa: E402

import numpy as np  # noqa: E402

DEFAULT_MOTIONS = "walk,dance,run_circle,../shared/data/cmu/07_05.amc,../shared/data/cmu/131_04.amc"
DEFAULT_SEPARATIONS_DEG = "30,45,60,90,120,150,180"


def episode_setup(motion: str, cfg, frames: int, rate_hz: float | None = None) -> dict:
    """The placed clip, the fuser settings and the camera geometry of the flight experiment for ``motion``."""
    from activemocap.experiments.flight import FlightExperimentSettings, episode_config, load_episode_clip, motion_label
    from service.daemon.runner import pipeline_settings
    from service.daemon.settings import DaemonSettings

    exp = FlightExperimentSettings.from_config(cfg, frames=int(frames), rate_hz=rate_hz)
    clip = load_episode_clip(motion, num_frames=int(exp.frames) + 2 * (exp.past_frames + exp.future_frames) + 10,
                             rate_hz=exp.rate_hz, subject_position_m=tuple(cfg.get_key("mission.subject_position_m")),
                             heading_rad=float(cfg.get_key("sim.subject_heading_rad")))
    # The experiment's "true" calibration: the fuser gets the true bones (run_case) and the clip's own ankle height.
    ecfg = episode_config(cfg, exp, "rotation-cw", 0, "")
    ecfg = ecfg.with_overrides({"fusion.ground.ankle_height_m": min(clip.ankle_contact_height_m, 0.5)}, source="team geometry")
    settings = DaemonSettings.from_config(ecfg)
    fuser = pipeline_settings(ecfg, settings).fuser
    return {"label": motion_label(motion), "clip": clip, "exp": exp, "cfg": ecfg, "settings": settings, "fuser": fuser}


def run_case(setup: dict, seed: int, bearings_rad, radius_m: float, orbit_rad_s: float = 0.0, phase_s: float = 0.0) -> dict:
    """One episode: cameras at ``bearings_rad`` (N,) round the true pelvis; errors of the first camera's fuser.

    ``phase_s``: frame ``f`` (stamped ``f / rate``) films the motion at ``f / rate + phase_s`` (the clip
    linearly interpolated between its samples, as the flight experiment's subject that starts moving
    between two frames)."""
    from activemocap.experiments.flight import middle_frame_errors
    from core.camera import Intrinsics
    from core.skeleton import PELVIS
    from service.fusion.fuser import PoseFuser
    from sim_bridge.observe import ObservationNoise
    from sim_bridge.world import VehiclePose, World

    clip, exp, cfg, settings = setup["clip"], setup["exp"], setup["cfg"], setup["settings"]
    world = World(clip, still_s=0.0, intrinsics=Intrinsics.from_config(cfg.section("camera")),
                  noise=ObservationNoise.from_config(cfg.section("observation")), gimbal="fixed",
                  fixed_pitch_rad=settings.gimbal_pitch_rad, camera_offset_body_m=settings.camera_offset_body_m,
                  seed=int(seed), source="team_geometry")
    altitude_m = float(settings.mission.start_altitude_m)
    bearings = np.asarray(bearings_rad, dtype=float)
    fuser = PoseFuser(clip.bone_lengths_m, setup["fuser"])
    truth: dict[int, np.ndarray] = {}
    decisions = []
    views_in_window = []
    t0 = time.perf_counter()
    for frame in range(int(exp.frames)):
        t = frame / float(exp.rate_hz)
        pelvis = world.subject_at(t + phase_s)[PELVIS]
        captures = []
        for b in bearings + orbit_rad_s * t:
            position = np.array([pelvis[0] + radius_m * math.cos(b), pelvis[1] + radius_m * math.sin(b), -altitude_m])
            yaw = math.atan2(pelvis[1] - position[1], pelvis[0] - position[0])
            captures.append(world.capture(frame, t + phase_s, VehiclePose(t, position, yaw), timestamp_s=t))
        truth[frame] = np.asarray(captures[0].joints_m)
        if len(captures) > 1:
            fuser.add_views([c.observation for c in captures[1:]])
        fused = fuser.update(captures[0].observation)
        views = fused.window.extra_views
        views_in_window.append(0 if views is None else len(views.slot))
        decisions.append(SimpleNamespace(fused=fused))
    wall_s = time.perf_counter() - t0
    errors = middle_frame_errors(decisions, truth, exp.rate_hz, exp.past_frames)
    # Not the metric: the middle frame's shape error (pelvis subtracted) and its pelvis error.
    shape, pelvis_err = [], []
    for d in decisions:
        f = d.fused
        m = f.middle_index
        if f.current_index + 1 < exp.past_frames or m > f.current_index:
            continue
        true = truth[int(round(float(f.times_s[m]) * exp.rate_hz))]
        est = f.poses_m[m]
        shape.append(float(np.mean(np.linalg.norm((est - est[PELVIS]) - (true - true[PELVIS]), axis=-1))))
        pelvis_err.append(float(np.linalg.norm(est[PELVIS] - true[PELVIS])))
    return {"mean_error_m": float(errors.mean()), "frames_evaluated": int(errors.size),
            "pelvis_aligned_m": float(np.mean(shape)), "pelvis_error_m": float(np.mean(pelvis_err)),
            "mean_views_per_window": float(np.mean(views_in_window)), "wall_s": wall_s}


def _stats(values) -> dict:
    v = np.asarray(values, dtype=float)
    return {"mean_m": float(v.mean()), "std_m": float(v.std())}


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--motions", default=DEFAULT_MOTIONS, help=f"comma-separated motion specs (default {DEFAULT_MOTIONS})")
    parser.add_argument("--seeds", default="0,1,2", help="observation-noise seeds (default 0,1,2)")
    parser.add_argument("--cameras", default="1,2,3", help="team sizes N (default 1,2,3)")
    parser.add_argument("--separations-deg", default=DEFAULT_SEPARATIONS_DEG,
                        help=f"bearing step between neighbouring cameras, degrees (default {DEFAULT_SEPARATIONS_DEG})")
    parser.add_argument("--radius-m", type=float, default=None, help="horizontal camera distance from the pelvis (default candidates.radius_m)")
    parser.add_argument("--orbit-deg-s", type=float, default=0.0,
                        help="the whole formation orbits clockwise at this rate, deg/s (default 0: fixed bearings; "
                        "the formation policies' nominal rate is top speed / radius = 4 / 7 rad/s = 32.7 deg/s)")
    parser.add_argument("--frames", type=int, default=120, help="frames per episode (default 120)")
    parser.add_argument("--motion-phase-frames", type=float, default=0.0,
                        help="the motion runs this fraction of a frame ahead of the camera clock, the clip linearly "
                        "interpolated (default 0: every frame on a clip sample; a flight's subject starts between frames)")
    parser.add_argument("--config", default=None, help="config file over the built-in defaults")
    args = parser.parse_args()
    import torch

    import config
    from activemocap.experiments.flight import code_version

    torch.set_num_threads(1)
    wall0 = time.perf_counter()
    load_before = os.getloadavg()
    cfg = config.load(args.config)
    radius_m = float(cfg.get_key("candidates.radius_m") if args.radius_m is None else args.radius_m)
    orbit_rad_s = math.radians(args.orbit_deg_s)
    if not 0.0 <= args.motion_phase_frames < 1.0:
        parser.error(f"--motion-phase-frames: must be in [0, 1), got {args.motion_phase_frames}")
    seeds, sizes, separations = _ints(args.seeds), _ints(args.cameras), _floats(args.separations_deg)
    errors: dict = {}
    best: dict = {}
    case_walls = []
    settings_record = None
    for motion in [m for m in args.motions.split(",") if m.strip()]:
        setup = episode_setup(motion, cfg, args.frames)
        s = setup["settings"]
        if settings_record is None:
            exp = setup["exp"]
            settings_record = {
                "frames": int(exp.frames), "rate_hz": float(exp.rate_hz), "past_frames": setup["fuser"].past_frames,
                "future_frames": setup["fuser"].future_frames, "radius_m": radius_m,
                "altitude_m": float(s.mission.start_altitude_m), "camera_pitch_rad": float(s.gimbal_pitch_rad),
                "first_bearing_rad": float(s.mission.start_bearing_rad), "orbit_deg_s": float(args.orbit_deg_s),
                "motion_phase_frames": float(args.motion_phase_frames),
                "reconstruction_weights": {k: float(getattr(setup["fuser"].weights, k)) for k in
                                           ("projection", "lift", "smoothness", "bone", "ground")},
                "config": args.config or "built-in defaults", "code_version": code_version(), "seeds": seeds, "cameras": sizes, "separations_deg": separations,
            }
        label = setup["label"]
        errors[label], best[label] = {}, {}
        for n in sizes:
            cases = {"single": 0.0} if n == 1 else {f"{d:g}": math.radians(d) for d in separations}
            row = {}
            for key, step in cases.items():
                runs = []
                for seed in seeds:
                    bearings = s.mission.start_bearing_rad + step * np.arange(n)
                    r = run_case(setup, seed, bearings, radius_m, orbit_rad_s, args.motion_phase_frames / setup["exp"].rate_hz)
                    case_walls.append(r["wall_s"])
                    runs.append(r)
                    print(f"{label} N={n} sep={key} seed={seed}: {r['mean_error_m']:.4f} m ({r['wall_s']:.1f} s)", file=sys.stderr)
                row[key] = {**_stats([r["mean_error_m"] for r in runs]),
                            "per_seed_m": [r["mean_error_m"] for r in runs],
                            "pelvis_aligned_mean_m": float(np.mean([r["pelvis_aligned_m"] for r in runs])),
                            "pelvis_error_mean_m": float(np.mean([r["pelvis_error_m"] for r in runs])),
                            "frames_evaluated": runs[0]["frames_evaluated"],
                            "mean_views_per_window": runs[0]["mean_views_per_window"]}
            errors[label][str(n)] = row
            key = min(row, key=lambda k: row[k]["mean_m"])
            best[label][str(n)] = {"separation_deg": None if key == "single" else float(key), "mean_m": row[key]["mean_m"],
                                   "std_m": row[key]["std_m"]}
    print(json.dumps({
        "benchmark": "team_geometry",
        "metric": "middle-frame MPJPE (m) of each full fusion window, averaged over the episode (the flight experiment's); "
                  "mean and population std over seeds",
        "settings": settings_record,
        "errors_m": errors,
        "best": best,
        "wall_time_s": round(time.perf_counter() - wall0, 1),
        "case_wall_s": {"median": float(np.median(case_walls)), "max": float(np.max(case_walls)), "n": len(case_walls)},
        "cpu_count": os.cpu_count(),
        "load_average_before": [round(v, 2) for v in load_before],
        "load_average_after": [round(v, 2) for v in os.getloadavg()],
    }, indent=1))


if __name__ == "__main__":
    main()
