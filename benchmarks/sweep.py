"""``eval flight`` episodes per minute through each executor, side by side in one run; prints JSON.

``python benchmarks/sweep.py [--frames 60] [--seeds 3] [--policies active,random] [--motion walk]``: the same
planned episodes (motions x policies x seeds) through :func:`activemocap.experiments.flight.run_experiment` on

* ``local_1``: :class:`~activemocap.experiments.sweep.LocalExecutor` with 1 worker process;
* ``local_2``: the same with 2;
* ``ray_2``: :class:`~activemocap.experiments.ray_executor.RayExecutor`, a local Ray of 2 CPUs on loopback
  (skipped with a reason where the ``[cluster]`` extra is not installed). Its ``startup_s`` (``ray.init``) is
  timed apart; ``episodes_per_min`` counts from the first episode handed out, ``episodes_per_min_with_startup``
  from before ``ray.init``, and the shutdown is not counted.

Each reports its wall seconds and episodes per minute; ``same_results`` says whether every executor's
results.json episodes (less ``wall_time_s``) equal the first's. Every worker starts a fresh interpreter (imports
torch), which a short episode does not hide; ``loadavg`` before and after says how shared the machine was.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _episodes(state) -> list[dict]:
    return [{k: v for k, v in d.items() if k != "wall_time_s"} for d in state.finished_docs()]


def run(executor, motions, policies, seeds, frames: int) -> tuple[float, list]:
    import config
    from activemocap.experiments import flight

    cfg = config.load()
    exp = flight.FlightExperimentSettings.from_config(cfg, frames=frames)
    t0 = time.perf_counter()
    state = flight.run_experiment(motions, policies, seeds, exp, cfg, progress=False, executor=executor)
    wall_s = time.perf_counter() - t0
    if not state.complete:
        raise RuntimeError(f"episodes failed: {state.failure_docs()}")
    return wall_s, _episodes(state)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60, help="captured frames per episode (default 60)")
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 (default 3)")
    parser.add_argument("--policies", default="active,random", help="comma-separated (default active,random)")
    parser.add_argument("--motion", default="walk", help="comma-separated motions (default walk)")
    args = parser.parse_args(argv)

    from activemocap.experiments.sweep import LocalExecutor

    motions, policies = args.motion.split(","), args.policies.split(",")
    seeds = list(range(args.seeds))
    episodes = len(motions) * len(policies) * len(seeds)
    out = {"episodes": episodes, "motions": motions, "policies": policies, "seeds": seeds, "frames": args.frames,
           "cpus": os.cpu_count(), "loadavg_before": list(os.getloadavg()), "executors": {}}
    reference = None

    def record(name: str, wall_s: float, docs: list, extra: dict | None = None) -> None:
        nonlocal reference
        reference = docs if reference is None else reference
        out["executors"][name] = {"wall_s": round(wall_s, 2), "episodes_per_min": round(60.0 * episodes / wall_s, 2),
                                  "same_results": docs == reference, **(extra or {})}

    for jobs in (1, 2):
        wall_s, docs = run(LocalExecutor(jobs), motions, policies, seeds, args.frames)
        record(f"local_{jobs}", wall_s, docs)
    try:
        import ray  # noqa: F401 - the [cluster] extra
    except ImportError:
        out["executors"]["ray_2"] = {"skipped": "ray is not installed (pip install -e '.[cluster]')"}
    else:
        from activemocap.experiments.flight import BLAS_THREAD_VARIABLES
        from activemocap.experiments.ray_executor import RayExecutor

        for k in BLAS_THREAD_VARIABLES:  # as run_experiment sets them for the workers, before the Ray starts
            os.environ.setdefault(k, "1")
        executor = RayExecutor(num_cpus=2)
        t0 = time.perf_counter()
        executor._connect()
        startup_s = time.perf_counter() - t0
        try:
            wall_s, docs = run(executor, motions, policies, seeds, args.frames)
        finally:
            executor.close()
        record("ray_2", wall_s, docs, {"startup_s": round(startup_s, 2),
                                       "episodes_per_min_with_startup": round(60.0 * episodes / (wall_s + startup_s), 2)})
    out["loadavg_after"] = list(os.getloadavg())
    out["same_results"] = all(e.get("same_results", True) for e in out["executors"].values())
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
