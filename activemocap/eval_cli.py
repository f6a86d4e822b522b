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



MOTION_HELP = ("procedural motions (walk, run_circle, dance, stand) or CMU .amc/.bvh files: comma-separated, space-separated "
               "or --motion repeated (default walk)")


def add_sweep_arguments(p: argparse.ArgumentParser, *, out_files: str) -> None:
    """The flags both evals share, spelt and parsed the same way: --motion, --jobs, --executor, --ray-address, --out,
    --resume, --config, --no-plots, --no-progress."""
    p.add_argument("--motion", action="extend", nargs="+", default=None, metavar="NAME|PATH", help=MOTION_HELP)
    p.add_argument("--jobs", type=int, default=1,
                   help="episodes run at once, one worker process each (default 1); with --executor ray and no "
                        "--ray-address, the CPUs of the local Ray it starts")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="where the episodes run: local worker processes (default), or Ray tasks (the [cluster] "
                        "extra; docs/flight_experiment.md \"Long sweeps\"); the same results either way")
    p.add_argument("--ray-address", metavar="ADDR", default=None,
                   help="with --executor ray: a running Ray cluster (auto, HOST:6379, ray://HOST:10001); "
                        "default: start a local Ray for this run and shut it down at the end")
    p.add_argument("--out", required=True, metavar="DIR", help=f"output folder (created): {out_files}")
    p.add_argument("--resume", action="store_true",
                   help="keep the episodes whose results already sit in --out/results.json (same clip content, policy, "
                        "seed and effective config) and run only the others")
    p.add_argument("--config", default=None, metavar="FILE", help="a TOML config file over the built-in defaults")
    p.add_argument("--no-plots", action="store_true", help="skip the trajectory PNGs")
    p.add_argument("--no-progress", action="store_true", help="no progress bar or progress log lines")


def make_executor(args, *, processes: bool = True, files=()):
    """The executor of ``--executor`` (``--jobs``, ``--ray-address``); ``files``: the motion specs the jobs name,
    whose clip files a Ray cluster's workers get shipped."""
    from core.arguments import CliError
    from activemocap.experiments.sweep import LocalExecutor

    if args.jobs < 1:
        raise CliError(f"--jobs: must be >= 1, got {args.jobs}")
    if args.executor == "local":
        if args.ray_address is not None:
            raise CliError("--ray-address: only with --executor ray")
        return LocalExecutor(args.jobs, processes=processes)
    from activemocap.experiments.ray_executor import RayExecutor

    try:
        import ray  # noqa: F401 - the check only
    except ImportError:
        raise CliError("--executor ray: Ray is not installed; pip install -e '.[cluster]'") from None
    return RayExecutor(args.ray_address, num_cpus=args.jobs if args.ray_address is None else None, files=list(files))


def motion_names(values) -> list[str]:
    """The motions of ``--motion`` (None: walk): each value split at commas, blanks dropped; one parser for both evals."""
    from core.arguments import CliError

    names = [m.strip() for v in (values or ["walk"]) for m in str(v).split(",") if m.strip()]
    if not names:
        raise CliError("--motion: name at least one motion")
    return names


RENAMED_POLICIES = {"rotation": ("rotation-cw", "rotation-ccw")}
"""Old names refused with what to write instead: teleport's "rotation" is "rotation-cw" or "rotation-ccw" in both evals."""


def policy_names(text, known) -> list[str]:
    """The policies of ``--policies`` (a comma-separated string, or a config list) checked against ``known``: an
    unknown or old name is a one-line error saying what was meant."""
    import difflib

    from core.arguments import CliError

    names = [str(p).strip() for p in (text.split(",") if isinstance(text, str) else list(text)) if str(p).strip()]
    if not names:
        raise CliError(f"--policies: name at least one of {', '.join(known)}")
    for name in names:
        if name in known:
            continue
        if name in RENAMED_POLICIES:
            raise CliError(f"--policies {name}: the policy is now named {' or '.join(RENAMED_POLICIES[name])} (by its "
                           f"direction, in both evals)")
        close = difflib.get_close_matches(name, known, n=1)
        hint = f" (did you mean {close[0]}?)" if close else ""
        raise CliError(f"--policies: unknown {name}{hint}; choose from {', '.join(known)}")
    return names


def stopped(stop, state, written) -> int:
    """A signal stopped the sweep: one line (who, the episodes kept of those planned, where), its exit status."""
    from activemocap.experiments.sweep import stopped_line

    print(stopped_line(stop, state, written), flush=True)
    return stop.exit_status


def register(subparsers) -> None:
    from activemocap.experiments.teleport import POLICIES

    p = add_eval_command(
        subparsers, "teleport",
        help="the teleportation experiment (paper Table 1): policies on an 18-view ring",
        description="Run the teleportation experiment on motions and write results.json, tables.md and plots to --out.",
    )
    add_sweep_arguments(p, out_files="results.json, tables.md, trajectories_*.png, uncertainty_*.png")
    p.add_argument("--policies", default=None, help=f"comma-separated: {','.join(POLICIES)} (default: teleport.policies)")
    p.add_argument("--seeds", type=int, default=None, help="number of seeds 0..N-1 (default: teleport.seeds)")
    p.add_argument("--frames", type=int, default=None, help="frames per episode (default: teleport.frames)")
    p.add_argument("--block", default=None, help="covariance block: window, first_future, middle (default: planning.block)")
    p.add_argument("--score", default=None, help="score: trace, max_eigenvalue, logdet (default: planning.score)")
    p.add_argument("--record", metavar="DIR", default=None,
                   help="record every episode as MCAP (DIR/{motion}_{policy}_seed{N}.mcap) to open in Foxglove or `activemocap view`")
    p.add_argument("--observations", choices=("simulated", "detector"), default=None,
                   help="simulated: the noisy ground truth; detector: each filmed view rendered and seen by the real "
                        "detector node in venv-detect (make setup-detect; the oracles need simulated) "
                        "(teleport.observations, simulated)")
    p.set_defaults(func=_teleport)


def check_detector_environment() -> None:
    """``--observations detector``: CliError naming the missing detector environment and how to make it."""
    from activemocap.detector_link import PYTHON_VARIABLE, detector_python
    from core.arguments import CliError

    if not detector_python().is_file():
        raise CliError(f"--observations detector: no detector environment at {detector_python()} "
                       f"(run `make setup-detect`, or set {PYTHON_VARIABLE} to its python)")


def _teleport(args) -> int:
    import config as config_mod
    from core.arguments import CliError, check_output_dir
    from activemocap.experiments import report, teleport
    from activemocap.experiments.ray_executor import RayUnavailable
    from activemocap.experiments.sweep import SweepProgress, SweepStopped, finished_episodes, run_sweep, stop_on_signals

    state, written, write = None, [], None
    with stop_on_signals():
        try:
            try:
                cfg = config_mod.load(args.config)
                frames = int(cfg.resolve("teleport.frames", args.frames))
                n_seeds = int(cfg.resolve("teleport.seeds", args.seeds))
                block = cfg.resolve("planning.block", args.block)
                score = cfg.resolve("planning.score", args.score)
                observations = cfg.resolve("teleport.observations", args.observations)
            except (config_mod.ConfigError, ValueError) as exc:
                raise CliError(str(exc)) from None
            policies = policy_names(args.policies if args.policies else cfg.get_key("teleport.policies"), teleport.POLICIES)
            if observations == "detector":
                check_detector_environment()
                oracles = [p for p in policies if p.startswith("oracle")]
                if oracles:
                    raise CliError(f"--observations detector: {', '.join(oracles)} film every candidate of a frame and need "
                                   f"the simulated observations; leave them out (--policies)")
            make_executor(args)  # a wrong --jobs, --executor or --ray-address fails before anything is written
            check_output_dir("--out", args.out)
            cfg = cfg.with_overrides({"planning.block": block, "planning.score": score, "teleport.observations": observations})
            settings = teleport_settings(cfg)
            clips = [_load_clip(spec, cfg, frames) for spec in motion_names(args.motion)]
            seeds = list(range(n_seeds))
            try:
                resume = finished_episodes(args.out) if args.resume else {}
            except ValueError as exc:
                raise CliError(str(exc)) from None
            planned = teleport.plan_episodes(clips, policies, seeds, settings, int(cfg.get_key("teleport.snapshot_decision")),
                                             cfg, args.record)
            described = {
                "motions": [c.name for c in clips], "policies": policies, "seeds": seeds, "frames": frames,
                "rate_hz": float(cfg.get_key("teleport.rate_hz")), "radius_m": settings.radius_m,
                "num_candidates": settings.num_candidates, "past_frames": settings.planner.past_frames,
                "future_frames": settings.planner.future_frames, "block": block, "score": score,
                "ring_centre": settings.ring_centre, "anchor_frames": settings.anchor_frames,
                "observations": settings.observations,
                "decision_weights": settings.planner.uncertainty.weights.__dict__,
                "reconstruction_weights": settings.reconstruction_weights.__dict__,
            }

            def result_of(s) -> "teleport.ExperimentResult":
                return teleport.ExperimentResult(tuple(s.finished()), tuple(c.name for c in clips), tuple(policies), tuple(seeds))

            def write(s, plots: bool = False) -> list:
                return report.write_outputs(result_of(s), Path(args.out), described, plots=plots, docs=s.finished_docs(),
                                            completeness=s.completeness(), failures=s.failure_docs())

            def on_change(s) -> None:  # results.json and tables.md after every episode: a stopped run keeps what it has
                nonlocal state, written
                state, written = s, write(s)

            executor = make_executor(args, processes=args.jobs > 1)
            try:
                state = run_sweep(planned, teleport.episode_job, executor, to_doc=report.episode_document,
                                  from_doc=report.episode_from_document, on_change=on_change, resume=resume,
                                  progress=SweepProgress("teleport", enabled=not args.no_progress))
            except RayUnavailable as exc:
                raise CliError(str(exc)) from None
            written = write(state, plots=not args.no_plots)
            print(report.markdown_table(result_of(state), state.completeness()))
            for path in written:
                print(f"wrote {path}")
            for i, p in enumerate(planned):
                if p.job[-1] is not None and state.results[i] is not None and i not in state.resumed:
                    print(f"wrote {p.job[-1]}")
            for f in state.failure_docs():
                print(f"failed: {f['episode']}: {f['error']}")
            return 1 if state.failures else 0
        except SweepStopped as stop:
            state = getattr(stop, "state", state)
            if state is not None and write is not None:
                written = write(state)
            return stopped(stop, state, written)


def teleport_settings(cfg):
    """TeleportSettings from a :class:`config.Config` (``[teleport]``, ``[planning]``, ``[fusion]``, ``[observation]``, ``[camera]``)."""
    from core.camera import Intrinsics
    from service.fusion.energy import EnergyWeights
    from service.fusion.ground import GroundSettings
    from service.fusion.solver import SolverOptions
    from service.planning.planner import PlannerSettings
    from activemocap.detector_loop import DetectorLoopSettings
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
        ring_centre=str(tp["ring_centre"]),
        anchor_frames=int(tp["anchor_frames"]),
        ground=GroundSettings.from_config(fusion["ground"]),
        observations=str(tp["observations"]),
        detector=DetectorLoopSettings.from_config(cfg),
    )


def _load_clip(spec: str, cfg, frames: int):
    from core.arguments import CliError
    from sim_bridge.motion import MotionError, load_motion

    try:
        return load_motion(spec, rate_hz=float(cfg.get_key("teleport.rate_hz")), num_frames=frames,
                           extend="loop" if Path(spec).suffix.lower() in (".amc", ".bvh") else "error")
    except (MotionError, OSError) as exc:
        raise CliError(f"--motion {spec}: {exc}") from None
