"""The detector in the loop: its time per frame and the lockstep episodes per minute with it; prints JSON.

Run in the project's environment (``.venv``) with the detector's beside it (``make setup-detect``;
``ACTIVEMOCAP_DETECT_PYTHON`` names another interpreter):
``python benchmarks/detect_loop.py [--frames 30] [--episodes 2]``.

* ``frame``: an orbit of ``--orbit-frames`` frames (5 Hz, one turn, 7 m out and 3 m up) around the
  walking subject at the config's camera (1024x576, f = 512 px): ``render_ms`` (the skinned human,
  :class:`sim_bridge.render_human.HumanScene`, plus the JPEG), ``detector_ms`` (one
  :meth:`activemocap.detector_link.DetectorLink.observe`: the frame over Zenoh to the node, its
  decode, MediaPipe in video mode, the observation back), median and 90th percentile, and the
  frames in which the person was found.
* ``episodes``: ``eval flight`` episodes (walk, active, ``--frames`` captured frames, seeds 0..N-1)
  with ``observations`` "detector" and "simulated": wall seconds each and episodes per minute
  (the detector's include starting its node, about 2 s).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def frame_timings(orbit_frames: int) -> dict:
    import config
    from activemocap.detector_link import DetectorLink
    from core.camera import Intrinsics, camera_pose_from_drone
    from core.messages import FrameMsg
    from core.skeleton import PELVIS
    from sim_bridge.motion import load_motion
    from sim_bridge.render import encode_jpeg
    from sim_bridge.render_human import HumanScene

    cfg = config.load()
    k = Intrinsics.from_config(cfg.section("camera"))
    clip = load_motion("walk", rate_hz=5.0, position_m=(0.0, 0.0), heading_rad=0.0, seed=1, num_frames=orbit_frames,
                       extend="loop")
    scene = HumanScene(clip.joints_m, 0, name="walk")
    render_ms, detect_ms, found = [], [], 0
    with DetectorLink(detector_table=cfg.section("detector")) as link:
        for i in range(orbit_frames):
            joints = np.asarray(clip.joints_m[i])
            bearing = 2.0 * math.pi * i / orbit_frames
            pelvis = joints[PELVIS]
            drone = pelvis + np.array([7.0 * math.cos(bearing), 7.0 * math.sin(bearing), 0.0])
            drone[2] = pelvis[2] - 3.0
            yaw = math.atan2(pelvis[1] - drone[1], pelvis[0] - drone[0])
            pitch = -math.atan2(3.0, 7.0)
            camera = camera_pose_from_drone(drone, yaw, pitch, (0.0, 0.0, 0.0))
            t0 = time.perf_counter()
            image = encode_jpeg(scene.render(joints, camera, k), int(cfg.get_key("sim.jpeg_quality")))
            t1 = time.perf_counter()
            msg = link.observe(FrameMsg(frame_id=i, timestamp_s=i / 5.0, encoding="jpeg", width_px=k.width_px,
                                        height_px=k.height_px, image=image, intrinsics=k, camera=camera, source="benchmark"))
            t2 = time.perf_counter()
            render_ms.append((t1 - t0) * 1e3)
            detect_ms.append((t2 - t1) * 1e3)
            found += int(np.any(msg.confidence > 0))
    warm = detect_ms[1:]  # the first frame also runs the person detector and warms the graph
    return {"frames": orbit_frames, "found": found, "image_wh": [k.width_px, k.height_px],
            "render_ms_median": round(float(np.median(render_ms)), 1),
            "detector_ms_median": round(float(np.median(warm)), 1),
            "detector_ms_p90": round(float(np.percentile(warm, 90)), 1),
            "detector_first_frame_ms": round(detect_ms[0], 1)}


def episode_rates(frames: int, episodes: int) -> dict:
    import config
    from activemocap.experiments import flight

    cfg = config.load()
    out = {}
    for source in ("detector", "simulated"):
        exp = flight.FlightExperimentSettings(frames=frames, observations=source)
        walls = []
        for seed in range(episodes):
            t0 = time.perf_counter()
            flight.run_episode("walk", "active", seed, exp, cfg)
            walls.append(time.perf_counter() - t0)
        out[source] = {"wall_s": [round(w, 1) for w in walls], "episodes_per_minute": round(60.0 * len(walls) / sum(walls), 2)}
    return out


def main(argv=None) -> int:
    from activemocap.detector_link import detector_python

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--orbit-frames", type=int, default=40)
    parser.add_argument("--frames", type=int, default=30, help="captured frames per episode (default 30)")
    parser.add_argument("--episodes", type=int, default=2, help="episodes per observation source (default 2)")
    args = parser.parse_args(argv)
    if not detector_python().is_file():
        print(json.dumps({"skipped": f"no detector environment at {detector_python()} (make setup-detect)"}))
        return 0
    result = {"frame": frame_timings(args.orbit_frames), "episodes": episode_rates(args.frames, args.episodes),
              "episode": {"motion": "walk", "policy": "active", "frames": args.frames, "rate_hz": 5.0}}
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
