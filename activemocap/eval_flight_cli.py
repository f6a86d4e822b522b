"""``activemocap eval flight``: the paper's flight experiment (Table 2) through the daemon's loop in lockstep.

Registers ``flight`` under the ``eval`` command (:func:`activemocap.eval_cli.add_eval_command`), with the flags
both evals share (:func:`activemocap.eval_cli.add_sweep_arguments`). Heavy imports happen in the handler.
"""

from __future__ import annotations

import contextlib
import logging

DEFAULT_POLICIES = "active,rotation-cw,rotation-ccw,random,angle"


def register(subparsers) -> None:
    from activemocap.eval_cli import add_eval_command, add_sweep_arguments

    p = add_eval_command(
        subparsers, "flight", help="the flight experiment (paper Table 2): policies flown through the daemon in lockstep",
        description="For each motion, policy and seed, fly a full episode through the daemon's own loop in lockstep "
                    "(in-process PX4 emulator, noisy ground-truth observations) and report the middle-frame MPJPE.")
    add_sweep_arguments(p, out_files="results.json, tables.md, trajectories_*.png")
    p.add_argument("--policies", default=DEFAULT_POLICIES,
                   help=f"comma-separated: active, rotation-cw, rotation-ccw, random, angle, active-uniform; with --drones >= 2 "
                        f"also formation-opposite, formation-90, independent, coordinated (default {DEFAULT_POLICIES})")
    p.add_argument("--drones", default="1", metavar="N[,N...]",
                   help="team sizes (default 1): the single-drone policies fly alone, the team policies "
                        "(formation-opposite, formation-90, independent, coordinated) with each size >= 2")
    p.add_argument("--seeds", type=int, default=1, metavar="N", help="N seeds per motion and policy (default 1)")
    p.add_argument("--first-seed", type=int, default=0, metavar="S", help="the seeds are S..S+N-1 (default 0)")
    p.add_argument("--frames", type=int, default=None, help="captured frames per episode (config flight_experiment.frames, 120)")
    p.add_argument("--radius-m", type=float, default=None, help="target distance to the subject, m (flight_experiment.radius_m, 7)")
    p.add_argument("--top-speed-m-s", type=float, default=None, help="candidates' speed, m/s (flight_experiment.top_speed_m_s, 4)")
    p.add_argument("--past-frames", type=int, default=None, help="window k (flight_experiment.past_frames, 6)")
    p.add_argument("--future-frames", type=int, default=None, help="window M (flight_experiment.future_frames, 3)")
    p.add_argument("--calibration", choices=("true", "orbit"), default=None,
                   help="true: the daemon loads the subject's true bone lengths (the paper's pre-calibrated subject); "
                        "orbit: the daemon's calibration orbit (flight_experiment.calibration, true)")
    p.add_argument("--observations", choices=("simulated", "detector"), default=None,
                   help="the daemon's input: simulated noisy ground truth, or the rendered human through the detector node "
                        "in venv-detect (make setup-detect; docs/perception.md) (flight_experiment.observations, simulated)")
    p.add_argument("--scene", metavar="NAME|FILE", default=None,
                   help="fly among obstacles: a procedural place (park, street, grove, hedge) or a JSON/GeoJSON scene file "
                        "(config [scene]; docs/scene.md); default the config's scene, an open field")
    p.add_argument("--gimbal", action="store_const", const=True, default=None,
                   help="the vehicle carries a pitch gimbal that the daemon aims at the subject within "
                        "camera.gimbal_pitch_limits_rad (flight_experiment.gimbal, false: the fixed camera.gimbal_pitch_rad)")
    p.add_argument("--record", metavar="DIR", default=None,
                   help="record every episode as MCAP (DIR/{motion}_{policy}_seed{N}.mcap, its flight log beside it) "
                        "to open in Foxglove or `activemocap view`")
    p.set_defaults(func=handler)


QUIET_LOGGERS = ("activemocap.daemon", "activemocap.setpoints", "activemocap.io", "activemocap.flightmodel")
"""The daemon's loggers an eval quiets to warnings (hundreds of episodes' INFO lines), for its run only."""


@contextlib.contextmanager
def logger_levels_kept(names):
    """Restore the levels of the loggers ``names`` on exit: a run called in-process (a test, a notebook) leaves the
    process's logging as it found it."""
    saved = {name: logging.getLogger(name).level for name in names}
    try:
        yield
    finally:
        for name, level in saved.items():
            logging.getLogger(name).setLevel(level)


def handler(args) -> int:
    from activemocap.experiments.sweep import SweepStopped, stop_on_signals

    with stop_on_signals(), logger_levels_kept(QUIET_LOGGERS):
        run = _Run()
        try:
            return run(args)
        except SweepStopped as stop:
            from activemocap.eval_cli import stopped

            return stopped(stop, run.stopped(stop), run.written)


class _Run:
    """One ``eval flight``: what it has written so far, so that a stop keeps it."""

    def __init__(self) -> None:
        self.state = None
        self.written: list = []
        self.write = None

    def stopped(self, stop):
        state = getattr(stop, "state", self.state)
        if state is not None and self.write is not None:
            self.written = self.write(state)
        return state

    def __call__(self, args) -> int:
        from pathlib import Path

        import config
        from core.arguments import CliError, check_output_dir
        from activemocap.eval_cli import make_executor, motion_names, policy_names
        from activemocap.experiments.ray_executor import RayUnavailable
        from activemocap.experiments import flight
        from activemocap.experiments.sweep import finished_episodes
        from activemocap.experiments import team_flight
        from activemocap.experiments.team_flight import TEAM_POLICIES

        motions = motion_names(args.motion)
        policies = policy_names(args.policies, flight.POLICIES + TEAM_POLICIES)
        try:
            drones = [int(n) for n in args.drones.split(",") if n.strip()]
        except ValueError:
            raise CliError(f"--drones: expected comma-separated team sizes, got {args.drones!r}") from None
        if not drones or any(not 1 <= n <= 5 for n in drones):
            raise CliError(f"--drones: every team size must be 1 to 5, got {args.drones!r}")
        if not flight.team_combinations(policies, drones):
            raise CliError(f"--policies {args.policies} and --drones {args.drones}: no policy fits a team size "
                           f"(single-drone policies fly with 1 drone, {', '.join(TEAM_POLICIES)} with 2 or more)")
        if args.record and any(n > 1 for n in drones):
            raise CliError("--record: recording team episodes is not supported yet; record single-drone runs (--drones 1)")
        executor = make_executor(args, files=motions)
        if args.seeds < 1:
            raise CliError(f"--seeds: must be >= 1, got {args.seeds}")
        check_output_dir("--out", args.out)
        try:
            cfg = config.load(args.config)
            if args.scene is not None:
                from core.scene import SceneError, scene_from_config, scene_option

                try:
                    cfg = cfg.with_overrides(scene_option(args.scene), source="--scene")
                    scene_from_config(cfg)
                except SceneError as exc:
                    raise CliError(f"--scene {args.scene}: {exc}" if not str(exc).startswith("--scene") else str(exc)) from None
            exp = flight.FlightExperimentSettings.from_config(
                cfg, frames=args.frames, radius_m=args.radius_m, top_speed_m_s=args.top_speed_m_s,
                past_frames=args.past_frames, future_frames=args.future_frames,
                calibration=args.calibration, observations=args.observations, gimbal=args.gimbal)
        except (config.ConfigError, flight.FlightExperimentError) as exc:
            raise CliError(str(exc)) from None
        if exp.observations == "detector":
            _check_detector(drones)
        if exp.gimbal and any(n > 1 for n in drones):
            raise CliError("--gimbal: team episodes fly the fixed camera; fly single drones (--drones 1)")
        if any(n > 1 for n in drones):
            try:
                team_flight.check_no_scene(cfg)
            except flight.FlightExperimentError as exc:
                raise CliError(str(exc)) from None
        for m in motions:  # fail before the first episode on a motion that cannot load
            try:
                flight.load_episode_clip(m, num_frames=2, rate_hz=exp.rate_hz, subject_position_m=(7.0, 0.0), heading_rad=0.0)
            except flight.FlightExperimentError as exc:
                raise CliError(str(exc)) from None
        if args.first_seed < 0:
            raise CliError(f"--first-seed: must be >= 0, got {args.first_seed}")
        try:
            resume = finished_episodes(args.out) if args.resume else {}
        except ValueError as exc:
            raise CliError(str(exc)) from None
        seeds = list(range(args.first_seed, args.first_seed + args.seeds))
        record = flight.settings_record(exp, motions, policies, seeds, cfg.source, drones)
        for name in QUIET_LOGGERS:
            logging.getLogger(name).setLevel(max(logging.WARNING, logging.getLogger(name).getEffectiveLevel()))

        def write(state, plots: bool = False) -> list:
            paths = flight.write_outputs(args.out, state.finished(), record, plots=plots, docs=state.finished_docs(),
                                         completeness=state.completeness(), failures=state.failure_docs())
            return list(paths.values())

        def on_change(state) -> None:  # results.json and the tables after every episode: a stopped run keeps what it has
            self.state, self.written = state, write(state)

        self.write = write
        try:
            state = flight.run_experiment(motions, policies, seeds, exp, cfg, progress=not args.no_progress,
                                          on_change=on_change, jobs=args.jobs, record_dir=args.record, drones=drones,
                                          resume=resume, executor=executor)
        except (flight.FlightExperimentError, RayUnavailable) as exc:
            raise CliError(str(exc)) from None
        self.state = state
        self.written = write(state, plots=not args.no_plots)
        print(flight.tables_markdown(state.finished(), {**record, **state.completeness()}))
        for path in self.written:
            print(f"wrote {path}")
        if args.record:
            for i, r in enumerate(state.results):
                if r is None or r.drones > 1 or i in state.resumed:
                    continue
                print(f"wrote {Path(args.record) / (flight.recording_name(r.motion, r.policy, r.seed) + '.mcap')}")
        for f in state.failure_docs():
            print(f"failed: {f['episode']}: {f['error']}")
        return 1 if state.failures else 0


def _check_detector(drones) -> None:
    """``--observations detector`` needs the detector's environment and flies single drones only."""
    from activemocap.eval_cli import check_detector_environment
    from core.arguments import CliError

    if any(n > 1 for n in drones):
        raise CliError("--observations detector: team episodes are not supported; fly single drones (--drones 1)")
    check_detector_environment()
