"""``activemocap run --config FILE`` (the daemon beside PX4) and ``activemocap demo [--json FILE]`` (the SITL loopback)."""

from __future__ import annotations

import argparse
import json
import logging
import sys


def register(subparsers) -> None:
    run = subparsers.add_parser(
        "run", help="run the flight daemon beside a PX4 autopilot",
        description="Run the flight daemon: observations over Zenoh in, MAVSDK offboard velocity + yaw out, "
                    "through the safety envelope; structured log lines on stdout. Exit 0 after a clean stop "
                    "(SIGINT/SIGTERM: offboard stopped into Hold or a landing), 1 when the vehicle cannot be "
                    "reached or the mission aborts, 2 on a bad config.")
    run.add_argument("--config", metavar="FILE", help="TOML config file over the built-in defaults (docs/daemon.md)")
    run.add_argument("--vehicle", metavar="URL", help="MAVSDK connection URL (default vehicle.connection_url)")
    run.add_argument("--zenoh", metavar="ENDPOINT", action="append", help="Zenoh endpoint to connect to (repeatable; default zenoh.connect)")
    run.add_argument("--flight-log", metavar="FILE", help="flight log path (default: a new file in daemon.flight_log_dir)")
    run.set_defaults(func=_run)

    demo = subparsers.add_parser(
        "demo", help="fly a 120-frame active capture in the SITL loopback (emulator + bridge + daemon)",
        description="Start the vehicle emulator and the simulation bridge on loopback ports, run the daemon "
                    "against them (real MAVSDK, real Zenoh), capture frames of the default procedural motion "
                    "actively, land, and print the mean per-joint error against the bridge's ground truth, "
                    "the frames captured and the mission outcome.")
    demo.add_argument("--config", metavar="FILE", help="TOML config file over the built-in defaults")
    demo.add_argument("--motion", default=None, help="procedural motion or .amc/.bvh file (default sim.motion)")
    demo.add_argument("--frames", type=int, default=None, help="frames to capture (default mission.capture_frames)")
    demo.add_argument("--calibration-s", type=float, default=None, help="calibration orbit, seconds (default mission.calibration_duration_s)")
    demo.add_argument("--seed", type=int, default=None, help="seed of the motion and the noise (default sim.seed)")
    demo.add_argument("--json", metavar="FILE", help="also write the result as JSON ('-' for stdout)")
    demo.add_argument("--record", metavar="FILE.mcap",
                      help="also record the flight (every Zenoh key, rendered frames) as MCAP for Foxglove or `activemocap view`")
    demo.set_defaults(func=_demo)


def _configure_stdout_logging() -> None:
    """Structured log lines (time, level, logger, message) on stdout, as a daemon under systemd wants."""
    root = logging.getLogger()
    level = root.level if root.handlers else logging.INFO
    for handler in list(root.handlers):
        root.removeHandler(handler)
    handler = logging.StreamHandler(sys.stdout)
    handler.setFormatter(logging.Formatter("%(asctime)s level=%(levelname)s logger=%(name)s msg=%(message)s"))
    root.addHandler(handler)
    root.setLevel(level)


def _load_settings(path, overrides=None):
    from core.arguments import CliError
    import config
    from service.daemon.settings import DaemonSettings

    try:
        cfg = config.load(path, overrides=overrides)
        return cfg, DaemonSettings.from_config(cfg)
    except config.ConfigError as exc:
        raise CliError(str(exc)) from None


def _run(args) -> int:
    from core.arguments import CliError, check_output_file
    from service.daemon.settings import connection_url_problem

    if args.vehicle and connection_url_problem(args.vehicle):
        raise CliError(f"--vehicle {args.vehicle}: {connection_url_problem(args.vehicle)}")
    check_output_file("--flight-log", args.flight_log)
    _configure_stdout_logging()
    overrides = {}
    if args.vehicle:
        overrides["vehicle.connection_url"] = args.vehicle
    if args.zenoh:
        overrides["zenoh.connect"] = list(args.zenoh)
    cfg, settings = _load_settings(args.config, overrides or None)
    from service.daemon.runner import run_daemon

    result = run_daemon(cfg, settings, flight_log_path=args.flight_log)
    return 0 if result.outcome not in ("aborted",) else 1


def _demo(args) -> int:
    from core.arguments import CliError, check_output_file, check_seed
    from service.daemon.runner import run_demo

    check_seed("--seed", args.seed)
    check_output_file("--json", args.json)
    if args.frames is not None and args.frames < 1:
        raise CliError(f"--frames {args.frames}: must be >= 1")
    if args.calibration_s is not None and not args.calibration_s >= 0:
        raise CliError(f"--calibration-s {args.calibration_s}: must be >= 0")
    if args.motion is not None:
        from sim_bridge.world import load_clip

        try:
            load_clip(args.motion, rate_hz=5.0, still_s=0.0, num_frames=2)
        except ValueError as exc:
            raise CliError(f"--motion {args.motion}: {exc}") from None
    try:
        out = run_demo(config_path=args.config, motion=args.motion, frames=args.frames, calibration_s=args.calibration_s,
                       seed=args.seed, record_path=args.record)
    except (ValueError, RuntimeError) as exc:
        raise CliError(str(exc)) from None
    print(f"mission outcome: {out['outcome']}")
    print(f"frames captured: {out['frames_captured']}")
    err = out["mean_joint_error_m"]
    now = out["mean_joint_error_current_frame_m"]
    print(f"mean per-joint error: {'n/a' if err is None else f'{err:.3f} m'} at the window's middle frame, "
          f"{'n/a' if now is None else f'{now:.3f} m'} at the newest frame, over {out['frames_evaluated']} frames")
    print(f"setpoints: {out['setpoints_sent']} sent, largest gap {out['max_setpoint_gap_s'] * 1e3:.0f} ms, "
          f"{out['setpoints_outside_envelope']} outside the envelope")
    if args.json:
        text = json.dumps(out, indent=2)
        if args.json == "-":
            print(text)
        else:
            from flightmodel.params import atomic_write_text

            atomic_write_text(args.json, text + "\n")
            print(f"wrote {args.json}")
    if out.get("recording"):
        print(f"wrote {out['recording']}")
    return 0 if out["outcome"] == "completed" else 1


def main(argv=None) -> int:  # pragma: no cover - convenience for python -m
    parser = argparse.ArgumentParser(prog="activemocap")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)
