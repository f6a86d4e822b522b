"""Milliseconds per window update of the pose fuser on one CPU thread; prints JSON.

Scenario: the procedural walk seen from a camera circling the pelvis at 7 m (0.7 rad/s, 1.5 m
above it), default observation noise and the config's fusion settings, with the window sizes of
the paper at 5 Hz: k = 6 past + M = 3 future frames (drone flight) and k = 2 + 1 (teleport), and
the same 1.2 s + 0.6 s flight window at 15 Hz (k = 18 + M = 9).
Each case warms the window up (k + M + 4 updates, not timed), then times ``--updates`` calls of
``PoseFuser.update`` (window build + warm start + Levenberg-Marquardt to convergence).

Reported per case: wall-clock median / p90 / mean ms, the median CPU time of this process per
update (less inflated than wall time when others share the core), iterations per update, and the
load average before and after (the machine may be shared). Threads: the numeric libraries are
pinned to one thread before numpy is imported, and ``torch.set_num_threads(1)``.
Usage: ``python benchmarks/fusion.py [--updates 60] [--seed 0] [--config FILE]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

CASES = ((5.0, 6, 3), (5.0, 2, 1), (15.0, 18, 9))
"""(rate_hz, k, M) of each case."""


def run_case(rate_hz: float, past: int, future: int, updates: int, seed: int, config_path: str | None = None) -> dict:
    import dataclasses

    import config
    from core.camera import Intrinsics
    from service.fusion.fuser import FuserSettings, PoseFuser
    from core.skeleton import PELVIS, bone_lengths
    from sim_bridge.motion import load_motion
    from sim_bridge.observe import ObservationNoise, orbit_cameras, simulate_observations

    warmup = past + future + 4
    clip = load_motion("walk", rate_hz=rate_hz, num_frames=warmup + updates, seed=seed)
    cams = orbit_cameras(clip.joints_m[:, PELVIS], clip.times_s, 7.0, 1.5, 0.7)
    obs = simulate_observations(clip.joints_m, cams, Intrinsics(), ObservationNoise(), np.random.default_rng(seed), clip.times_s)
    settings = dataclasses.replace(FuserSettings.from_config(config.load(config_path)), past_frames=past, future_frames=future)
    fuser = PoseFuser(bone_lengths(clip.joints_m[0]), settings)
    for o in obs[:warmup]:
        fuser.update(o)
    wall, cpu, iterations, converged = [], [], [], 0
    for o in obs[warmup:]:
        c0, w0 = time.process_time(), time.perf_counter()
        result = fuser.update(o)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
        iterations.append(result.iterations)
        converged += result.converged
    wall_ms = 1000.0 * np.array(wall)
    return {
        "rate_hz": rate_hz,
        "past_frames": past,
        "future_frames": future,
        "updates": updates,
        "median_ms": round(float(np.median(wall_ms)), 3),
        "p90_ms": round(float(np.percentile(wall_ms, 90)), 3),
        "mean_ms": round(float(np.mean(wall_ms)), 3),
        "median_cpu_ms": round(1000.0 * float(np.median(cpu)), 3),
        "mean_iterations": round(float(np.mean(iterations)), 2),
        "converged_fraction": round(converged / updates, 3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=60, help="timed updates per case (default 60)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--config", default=None, help="config file over the built-in defaults (to time other solver settings)")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    load_before = os.getloadavg()
    cases = [run_case(rate, k, m, args.updates, args.seed, args.config) for rate, k, m in CASES]
    print(json.dumps({
        "benchmark": "fusion_window_update",
        "target_ms": 5.0,
        "threads": 1,
        "cpu_count": os.cpu_count(),
        "load_average_before": [round(v, 2) for v in load_before],
        "load_average_after": [round(v, 2) for v in os.getloadavg()],
        "cases": cases,
    }, indent=2))


if __name__ == "__main__":
    main()
