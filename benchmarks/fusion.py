"""Milliseconds per window update of the pose fuser on one CPU thread; prints JSON.

Scenario: the procedural walk seen from a camera circling the pelvis at 7 m (0.7 rad/s, 1.5 m
above it), default observation noise and the config's fusion settings, with the full 1.2 s + 0.6 s
window at 5, 15 and 30 Hz (k + M = 6 + 3, 18 + 9, 36 + 18 frames) and the teleport window k = 2 + 1
at 5 Hz. Each case warms the window up (k + M + 4 updates, not timed), then times ``--updates``
calls of ``PoseFuser.update`` (window build + warm start + Levenberg-Marquardt to convergence),
once per linear solver (``fusion.linear_solver``: "banded", the default, and "reference", the
hub-and-chain solver before it) on the same observations: side by side, the speed-up, and the
largest difference between the two fusers' poses over the run (the same iterates: rounding).
Targets (issue 29): a 30 Hz update at most 8 ms median CPU, a 5 Hz one at most 2 ms.

Reported per case: wall-clock median / p90 / mean ms, the median CPU time of this process per
update (less inflated than wall time when others share the core), iterations per update, and the
load average before and after (the machine may be shared). Threads: the numeric libraries are
pinned to one thread before numpy is imported, and ``torch.set_num_threads(1)``.
``lapack_banded`` says whether scipy's LAPACK banded Cholesky was there (without it the banded
solver falls back to a block LDL^T in torch, about three times slower at 54 frames).
Usage: ``python benchmarks/fusion.py [--updates 40] [--seed 0] [--config FILE]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

CASES = ((5.0, 6, 3), (5.0, 2, 1), (15.0, 18, 9), (30.0, 36, 18))
"""(rate_hz, k, M) of each case."""

TARGET_CPU_MS = {5.0: 2.0, 30.0: 8.0}
"""Median CPU ms per update that issue 29 asks for at the full window, by rate."""


def run_case(rate_hz: float, past: int, future: int, updates: int, seed: int, config_path: str | None = None,
             linear_solver: str | None = None) -> dict:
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
    if linear_solver is not None:
        settings = dataclasses.replace(settings, solver=dataclasses.replace(settings.solver, linear_solver=linear_solver))
    fuser = PoseFuser(bone_lengths(clip.joints_m[0]), settings)
    for o in obs[:warmup]:
        fuser.update(o)
    wall, cpu, iterations, converged, poses = [], [], [], 0, []
    for o in obs[warmup:]:
        c0, w0 = time.process_time(), time.perf_counter()
        result = fuser.update(o)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
        iterations.append(result.iterations)
        converged += result.converged
        poses.append(result.poses_m)
    wall_ms = 1000.0 * np.array(wall)
    return {
        "rate_hz": rate_hz,
        "past_frames": past,
        "future_frames": future,
        "linear_solver": settings.solver.linear_solver,
        "updates": updates,
        "median_ms": round(float(np.median(wall_ms)), 3),
        "p90_ms": round(float(np.percentile(wall_ms, 90)), 3),
        "mean_ms": round(float(np.mean(wall_ms)), 3),
        "median_cpu_ms": round(1000.0 * float(np.median(cpu)), 3),
        "mean_iterations": round(float(np.mean(iterations)), 2),
        "converged_fraction": round(converged / updates, 3),
        "_poses": np.array(poses),
    }


def compare_case(rate_hz: float, past: int, future: int, updates: int, seed: int, config_path: str | None) -> dict:
    """Both linear solvers on the same case: their figures, the speed-up and their largest pose difference."""
    banded = run_case(rate_hz, past, future, updates, seed, config_path, "banded")
    reference = run_case(rate_hz, past, future, updates, seed, config_path, "reference")
    difference = float(np.max(np.abs(banded.pop("_poses") - reference.pop("_poses"))))
    target = TARGET_CPU_MS.get(rate_hz) if past + future == round(1.8 * rate_hz) else None
    return {
        "rate_hz": rate_hz,
        "frames": past + future,
        "banded": banded,
        "reference": reference,
        "speedup_cpu": round(reference["median_cpu_ms"] / max(banded["median_cpu_ms"], 1e-9), 1),
        "max_pose_difference_m": difference,
        "target_cpu_ms": target,
        "meets_target": None if target is None else banded["median_cpu_ms"] <= target,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=40, help="timed updates per case and solver (default 40)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--config", default=None, help="config file over the built-in defaults (to time other solver settings)")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    load_before = os.getloadavg()
    from service.fusion.banded import HAVE_LAPACK_BANDED

    cases = [compare_case(rate, k, m, args.updates, args.seed, args.config) for rate, k, m in CASES]
    print(json.dumps({
        "benchmark": "fusion_window_update",
        "targets_cpu_ms": {f"{rate:g}_hz": ms for rate, ms in TARGET_CPU_MS.items()},
        "lapack_banded": HAVE_LAPACK_BANDED,
        "threads": 1,
        "cpu_count": os.cpu_count(),
        "load_average_before": [round(v, 2) for v in load_before],
        "load_average_after": [round(v, 2) for v in os.getloadavg()],
        "cases": cases,
    }, indent=2))


if __name__ == "__main__":
    main()
