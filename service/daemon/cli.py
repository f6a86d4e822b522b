"""``activemocap run --config FILE``: the daemon beside PX4 (the loopback demo is :mod:`activemocap.demo`)."""

from __future__ import annotations

import argparse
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


class _StdoutLogHandler(logging.StreamHandler):
    """Log lines on stdout; when their reader has gone (``activemocap run | head``) the daemon flies on and
    the later lines go to /dev/null (the flight log still records), instead of a traceback per line."""

    def handleError(self, record: logging.LogRecord) -> None:
        from core.arguments import stdout_closed, stdout_to_devnull

        if isinstance(sys.exc_info()[1], BrokenPipeError) and stdout_closed():
            stdout_to_devnull()
            return
        super().handleError(record)


def _configure_stdout_logging() -> None:
    """The log lines (:data:`core.logs.LOG_FORMAT`, every command's) on stdout, as a daemon under systemd wants."""
    from core import logs

    logs.replace_handlers(_StdoutLogHandler(sys.stdout))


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


def main(argv=None) -> int:  # pragma: no cover - convenience for python -m
    parser = argparse.ArgumentParser(prog="activemocap")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)
