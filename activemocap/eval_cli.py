"""``activemocap eval ...``: the paper's experiments. This module owns the ``eval`` group and ``eval teleport``.

Other modules add their own experiment to the same group from their ``register(subparsers)``::

    from activemocap.eval_cli import add_eval_command
    parser = add_eval_command(subparsers, "flight", help="...")
    parser.add_argument(...)
    parser.set_defaults(func=handler)

:func:`eval_group` creates the ``eval`` parser on first use and returns the shared sub-parser
group on every call, so the registration order of the modules does not matter.
"""

from __future__ import annotations

import argparse
from pathlib import Path

_GROUP_ATTR = "_activemocap_eval_group"


def eval_group(subparsers) -> argparse._SubParsersAction:
    """The shared sub-parser group of ``activemocap eval`` (created on the first call)."""
    group = getattr(subparsers, _GROUP_ATTR, None)
    existing = subparsers.choices.get("eval") if group is None else None
    if existing is not None:  # another module created ``eval`` first: join its group
        group = next((a for a in existing._actions if isinstance(a, argparse._SubParsersAction)), None)
        group = group or existing.add_subparsers(dest="experiment", metavar="EXPERIMENT")
        setattr(subparsers, _GROUP_ATTR, group)
    if group is None:
        parser = subparsers.add_parser("eval", help="run an evaluation experiment of the paper (teleport, flight)")
        group = parser.add_subparsers(dest="experiment", metavar="EXPERIMENT")

        def no_experiment(args) -> int:
            parser.print_help()
            return 2

        parser.set_defaults(func=no_experiment)
        setattr(subparsers, _GROUP_ATTR, group)
    return group


def add_eval_command(subparsers, name: str, **kwargs) -> argparse.ArgumentParser:
    """Add ``activemocap eval NAME`` (kwargs go to ``add_parser``) and return its parser."""
    return eval_group(subparsers).add_parser(name, **kwargs)


def register(subparsers) -> None:
    p = add_eval_command(
        subparsers, "teleport",
        help="the teleportation experiment (paper Table 1): policies on an 18-view ring",
        description="Run the teleportation experiment on motions and write results.json, tables.md and plots to --out.",
    )
    p.add_argument("--motion", nargs="+", default=None, metavar="NAME|PATH",
                   help="procedural motions (walk, run_circle, dance, stand) or CMU .amc/.bvh files (default: walk)")
    p.add_argument("--policies", default=None, help="comma-separated: active,random,rotation,angle,oracle,oracle-expected (default: [teleport] policies)")
    p.add_argument("--seeds", type=int, default=None, help="number of seeds 0..N-1 (default: teleport.seeds)")
    p.add_argument("--frames", type=int, default=None, help="frames per episode (default: teleport.frames)")
    p.add_argument("--block", default=None, help="covariance block: window, first_future, middle (default: planning.block)")
    p.add_argument("--score", default=None, help="score: trace, max_eigenvalue, logdet (default: planning.score)")
    p.add_argument("--jobs", type=int, default=1, help="episodes run in parallel processes (default 1)")
    p.add_argument("--config", default=None, help="a TOML config file over the defaults")
    p.add_argument("--out", required=True, help="output folder (created)")
    p.add_argument("--record", metavar="DIR", default=None,
                   help="record every episode as MCAP (DIR/{motion}_{policy}_seed{N}.mcap) to open in Foxglove or `activemocap view`")
    p.set_defaults(func=_teleport)


def _teleport(args) -> int:
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    import config as config_mod
    from core.arguments import CliError, check_output_dir
    from service.planning.policy import POLICY_NAMES
    from activemocap.experiments.report import write_outputs
    from activemocap.experiments.teleport import ExperimentResult, run_episode

    try:
        cfg = config_mod.load(args.config)
        frames = int(cfg.resolve("teleport.frames", args.frames))
        n_seeds = int(cfg.resolve("teleport.seeds", args.seeds))
        block = cfg.resolve("planning.block", args.block)
        score = cfg.resolve("planning.score", args.score)
    except (config_mod.ConfigError, ValueError) as exc:
        raise CliError(str(exc)) from None
    policies = [p.strip() for p in args.policies.split(",")] if args.policies else list(cfg.get_key("teleport.policies"))
    unknown = [p for p in policies if p not in POLICY_NAMES]
    if unknown or not policies:
        raise CliError(f"--policies: unknown {', '.join(unknown) or '(empty)'}; choose from {', '.join(POLICY_NAMES)}")
    if args.jobs < 1:
        raise CliError("--jobs: must be >= 1")
    check_output_dir("--out", args.out)
    cfg = cfg.with_overrides({"planning.block": block, "planning.score": score})
    settings = teleport_settings(cfg)
    clips = [_load_clip(spec, cfg, frames) for spec in (args.motion or ["walk"])]
    seeds = list(range(n_seeds))
    snapshot = int(cfg.get_key("teleport.snapshot_decision"))
    def record_path(clip, policy, seed):
        return None if args.record is None else str(Path(args.record) / f"{clip.name}_{policy}_seed{seed}.mcap")

    jobs = [(clip, policy, seed, snapshot if (seed == 0 and policy == "oracle") else None, record_path(clip, policy, seed))
            for clip in clips for policy in policies for seed in seeds]
    episodes = []
    with tqdm(total=len(jobs), desc="teleport episodes", unit="episode") as bar:
        if args.jobs == 1:
            for clip, policy, seed, snap, rec in jobs:
                episodes.append(run_episode(clip, policy, seed, settings, snap, rec))
                bar.update()
        else:
            with ProcessPoolExecutor(max_workers=args.jobs) as pool:
                futures = [pool.submit(run_episode, clip, policy, seed, settings, snap, rec) for clip, policy, seed, snap, rec in jobs]
                for fut in futures:
                    episodes.append(fut.result())
                    bar.update()
    result = ExperimentResult(tuple(episodes), tuple(c.name for c in clips), tuple(policies), tuple(seeds))
    described = {
        "motions": [c.name for c in clips], "policies": policies, "seeds": seeds, "frames": frames,
        "rate_hz": float(cfg.get_key("teleport.rate_hz")), "radius_m": settings.radius_m,
        "num_candidates": settings.num_candidates, "past_frames": settings.planner.past_frames,
        "future_frames": settings.planner.future_frames, "block": block, "score": score,
        "ring_centre": settings.ring_centre, "anchor_frames": settings.anchor_frames,
        "decision_weights": settings.planner.uncertainty.weights.__dict__,
        "reconstruction_weights": settings.reconstruction_weights.__dict__,
    }
    written = write_outputs(result, Path(args.out), described)
    from activemocap.experiments.report import markdown_table

    print(markdown_table(result))
    for path in written:
        print(f"wrote {path}")
    for _, _, _, _, rec in jobs:
        if rec is not None:
            print(f"wrote {rec}")
    return 0


def teleport_settings(cfg):
    """TeleportSettings from a :class:`config.Config` (``[teleport]``, ``[planning]``, ``[fusion]``, ``[observation]``, ``[camera]``)."""
    from core.camera import Intrinsics
    from service.fusion.energy import EnergyWeights
    from service.fusion.ground import GroundSettings
    from service.fusion.solver import SolverOptions
    from service.planning.planner import PlannerSettings
    from activemocap.experiments.teleport import TeleportSettings
    from sim_bridge.observe import ObservationNoise

    tp = cfg.section("teleport")
    fusion = cfg.section("fusion")
    return TeleportSettings(
        radius_m=float(tp["radius_m"]),
        num_candidates=int(tp["num_candidates"]),
        planner=PlannerSettings.from_config(cfg, int(tp["past_frames"]), int(tp["future_frames"])),
        reconstruction_weights=EnergyWeights.from_config(fusion["reconstruction_weights"], fusion["normalisation"], fusion["smoothness_order"]),
        solver=SolverOptions.from_config(fusion),
        lift_noise_std_m=float(fusion["lift_noise_std_m"]),
        noise=ObservationNoise.from_config(cfg.section("observation")),
        intrinsics=Intrinsics.from_config(cfg.section("camera")),
        rotation_direction=str(tp["rotation_direction"]),
        ring_centre=str(tp["ring_centre"]),
        anchor_frames=int(tp["anchor_frames"]),
        ground=GroundSettings.from_config(fusion["ground"]),
    )


def _load_clip(spec: str, cfg, frames: int):
    from core.arguments import CliError
    from sim_bridge.motion import MotionError, load_motion

    try:
        return load_motion(spec, rate_hz=float(cfg.get_key("teleport.rate_hz")), num_frames=frames,
                           extend="loop" if Path(spec).suffix.lower() in (".amc", ".bvh") else "error")
    except (MotionError, OSError) as exc:
        raise CliError(f"--motion {spec}: {exc}") from None
