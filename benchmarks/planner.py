"""Milliseconds per planning decision, fast vs reference scorer, on one CPU thread. Prints JSON.

Wall-clock (``decision_ms_*``) and process CPU time (``cpu_ms_*``, less sensitive to other load on
a shared machine) are both reported. A decision = forecast of the M future poses + scoring every candidate camera (the exact
Hessian's trace over the whole window, the default), timed the same way for the fast and the
reference scorer; building the candidate cameras (the flight model's job, shared by both) is
timed apart (``candidate_cameras_ms_median``), and the fast path's split into forecast and
scoring is given. One warm-up decision (first calls into torch/LAPACK) is not counted. The
reference runs on every (decisions / reference-decisions)-th state, spread over the run, so that
both medians sample the same spells of a machine whose speed drifts; the defaults (120 and 20,
about 20 s in all) make the run long enough for that: with 30 and 5 the teleport ratio of
consecutive runs of the same code spread over 90-130x on a shared 2-core VM, with 120 and 20
over 98-114x (sixteen runs; 73-125x in a spell when the VM's speed swung by half between runs).
``decision_ms`` excludes the MAP solve; ``fast_with_map`` adds the fuser's window update (the
MAP solve) that precedes it. ``speedup_median`` compares whole decisions (the forecast, the same
code in both, included); ``scoring_speedup_median`` compares the two scorers alone.

Settings: flight (k=6 observed frames, M=3 forecast, 9 candidates, each a camera per future
frame along a straight 3-step path) and teleport (k=2, M=1, 18 candidates on the 7 m ring).
The states come from a procedural walk seen by a camera circling at 7 m with the paper's noise.

    python benchmarks/planner.py [--decisions 120] [--reference-decisions 20]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from core.camera import CameraPose, Intrinsics, camera_looking_at  # noqa: E402
from service.fusion.energy import EnergyWeights  # noqa: E402
from service.fusion.fuser import FuserSettings, PoseFuser  # noqa: E402
from service.planning.planner import PlannerSettings, forecast_window, score_decision  # noqa: E402
from core.skeleton import PELVIS, bone_lengths  # noqa: E402
from activemocap.experiments.teleport import ring_candidates  # noqa: E402
from sim_bridge.motion import load_motion  # noqa: E402
from sim_bridge.observe import ObservationNoise, simulate_observation  # noqa: E402


def flight_cameras(drone_m: np.ndarray, subject_m: np.ndarray, steps: int, step_m: float = 0.8) -> CameraPose:
    """9 candidates: 8 directions in the plane facing the subject + hover, ``steps`` positions each, looking at the subject."""
    to_subject = subject_m - drone_m
    forward = to_subject / np.linalg.norm(to_subject)
    right = np.cross(np.array([0.0, 0.0, 1.0]), forward)
    right /= np.linalg.norm(right)
    up = np.cross(forward, right)
    angles = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    dirs = np.concatenate([np.cos(angles)[:, None] * right + np.sin(angles)[:, None] * up, np.zeros((1, 3))])
    k = np.arange(1, steps + 1)[None, :, None]
    positions = drone_m + dirs[:, None, :] * step_m * k
    return camera_looking_at(positions, np.broadcast_to(subject_m, positions.shape))


def states(k: int, m: int, decisions: int, seed: int = 0):
    """Yield (fuser window after update, update milliseconds) along a walk seen from an orbiting camera."""
    clip = load_motion("walk", rate_hz=5.0, num_frames=decisions + k + 2, seed=seed)
    fuser = PoseFuser(bone_lengths(clip.joints_m[0]), FuserSettings(past_frames=k, future_frames=0, weights=EnergyWeights(1e-4, 0.1, 0.1, 3.0)))
    rng = np.random.default_rng(seed)
    intr, noise = Intrinsics(), ObservationNoise()
    for t in range(clip.num_frames):
        pelvis = clip.joints_m[t, PELVIS]
        a = 0.35 * t
        cam = camera_looking_at(pelvis + 7.0 * np.array([np.cos(a), np.sin(a), -0.2]), pelvis)
        obs = simulate_observation(clip.joints_m[t], cam, intr, noise, rng, float(clip.times_s[t]), t)
        t0 = time.perf_counter()
        result = fuser.update(obs)
        map_ms = (time.perf_counter() - t0) * 1e3
        if t >= k:
            yield result, map_ms, cam.position_m


def bench(name: str, k: int, m: int, n_candidates: int, decisions: int, reference_decisions: int) -> dict:
    settings = PlannerSettings(past_frames=k, future_frames=m)
    fast_ms, ref_ms, map_ms_all, agree, fast_cpu_ms, ref_cpu_ms = [], [], [], [], [], []
    forecast_ms, score_ms, cameras_ms, ref_score_ms = [], [], [], []
    max_rel = 0.0
    spacing = max(decisions // max(reference_decisions, 1), 1)  # reference decisions spread over the run, not bunched at its start
    for i, (result, map_ms, drone) in enumerate(states(k, m, decisions + 1)):
        if i > decisions:
            break
        t0, c0 = time.perf_counter(), time.process_time()
        window = forecast_window(result.window, result.poses_m, settings)
        t1, c1 = time.perf_counter(), time.process_time()
        subject = window.poses_m[window.num_past, PELVIS]
        if name == "teleport":
            cams = ring_candidates(subject, 7.0, n_candidates).cameras
        else:
            cams = flight_cameras(drone, subject, m)
        t2, c2 = time.perf_counter(), time.process_time()
        fast = score_decision(window, cams, settings)
        t3, c3 = time.perf_counter(), time.process_time()
        if i == 0:
            continue  # warm-up (first calls into torch/LAPACK), not counted
        fast_ms.append(((t1 - t0) + (t3 - t2)) * 1e3)
        fast_cpu_ms.append(((c1 - c0) + (c3 - c2)) * 1e3)
        forecast_ms.append((t1 - t0) * 1e3)
        score_ms.append((t3 - t2) * 1e3)
        cameras_ms.append((t2 - t1) * 1e3)
        map_ms_all.append(map_ms)
        if len(ref_ms) < reference_decisions and (i - 1) % spacing == 0:
            t0, c0 = time.perf_counter(), time.process_time()
            window_r = forecast_window(result.window, result.poses_m, settings)
            t1 = time.perf_counter()
            ref = score_decision(window_r, cams, settings, reference=True)
            ref_ms.append((time.perf_counter() - t0) * 1e3)
            ref_score_ms.append((time.perf_counter() - t1) * 1e3)
            ref_cpu_ms.append((time.process_time() - c0) * 1e3)
            max_rel = max(max_rel, float(np.max(np.abs(fast.scores - ref.scores) / np.abs(ref.scores))))
            agree.append(int(np.argmin(fast.scores)) == int(np.argmin(ref.scores)))
    fast_a, ref_a, map_a = np.array(fast_ms), np.array(ref_ms), np.array(map_ms_all)
    fast_c, ref_c = np.array(fast_cpu_ms), np.array(ref_cpu_ms)
    with_map = fast_a + map_a
    return {
        "past_frames": k, "future_frames": m, "candidates": n_candidates,
        "fast": {"decision_ms_median": float(np.median(fast_a)), "decision_ms_p99": float(np.percentile(fast_a, 99)),
                 "cpu_ms_median": float(np.median(fast_c)), "cpu_ms_p99": float(np.percentile(fast_c, 99)),
                 "forecast_ms_median": float(np.median(forecast_ms)), "score_ms_median": float(np.median(score_ms)),
                 "samples": int(fast_a.size)},
        "candidate_cameras_ms_median": float(np.median(cameras_ms)),
        "fast_with_map": {"decision_ms_median": float(np.median(with_map)), "decision_ms_p99": float(np.percentile(with_map, 99)),
                          "map_solve_ms_median": float(np.median(map_a))},
        "reference": {"decision_ms_median": float(np.median(ref_a)), "decision_ms_p99": float(np.percentile(ref_a, 99)),
                      "cpu_ms_median": float(np.median(ref_c)), "score_ms_median": float(np.median(ref_score_ms)),
                      "samples": int(ref_a.size)},
        "speedup_median": float(np.median(ref_a) / np.median(fast_a)),
        "speedup_cpu_median": float(np.median(ref_c) / np.median(fast_c)),
        "scoring_speedup_median": float(np.median(ref_score_ms) / np.median(score_ms)),
        "max_relative_score_difference": max_rel,
        "same_choice": all(agree),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--decisions", type=int, default=120)
    parser.add_argument("--reference-decisions", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = {
        "benchmark": "planner decision (forecast + score all candidates; trace of the whole-window covariance)",
        "threads": 1,
        "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "flight": bench("flight", 6, 3, 9, args.decisions, args.reference_decisions),
        "teleport": bench("teleport", 2, 1, 18, args.decisions, args.reference_decisions),
        "targets_ms": {"flight": 10.0, "teleport": 5.0, "speedup": 100.0},
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
