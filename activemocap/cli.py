"""The ``activemocap`` command: one sub-command per feature, registered by its own module.

Each module in ``COMMAND_MODULES`` exposes ``register(subparsers)``, which adds its
parser(s) and sets ``func`` to a handler ``(args) -> int``. Handlers import their heavy
dependencies themselves so that ``activemocap --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

from activemocap import __version__
from core.arguments import CliError, check_output_dir, check_output_file, check_seed  # noqa: F401 (re-exported)
from core.arguments import EXIT_STDOUT_CLOSED, stdout_closed, stdout_to_devnull

COMMAND_MODULES = (
    "activemocap.fuse_cli",
    "activemocap.eval_cli",
    "activemocap.eval_flight_cli",
    "activemocap.tune_cli",
    "flightmodel.cli",
    "sim_bridge.cli",
    "service.daemon.cli",
    "activemocap.demo",
    "perception.cli",
    "activemocap.record_cli",
    "activemocap.view_cli",
    "activemocap.fit_cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="activemocap",
        description="Active human motion capture: fuse 3D poses and fly a PX4 drone to the best viewpoints.",
    )
    parser.add_argument("--version", action="version", version=f"activemocap {__version__}")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                        help="log level of the log lines (time level=... logger=... msg=...; on stderr, for run "
                             "on stdout) (default INFO)")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        if importlib.util.find_spec(name.rpartition(".")[0]) is None:
            continue
        if importlib.util.find_spec(name) is None:
            continue
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one command; its exit status. A reader that closes the output early (``| head``) ends it quietly
    with :data:`~core.arguments.EXIT_STDOUT_CLOSED`, its ``finally`` clean-ups run, no traceback."""
    try:
        try:
            return _main(argv)
        finally:
            sys.stdout.flush()  # here, not at exit: a closed pipe raises inside this try
    except BrokenPipeError:
        if not stdout_closed():
            raise  # a socket's, not the output's
        stdout_to_devnull()
        return EXIT_STDOUT_CLOSED


def _main(argv: list[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from core import logs

    logs.configure(sys.stderr, args.log_level)  # run puts them on stdout instead, in the same format
    from service.threads import limit_numeric_threads

    limit_numeric_threads(1)  # small-matrix numerics only lose from threads (service/threads.py)
    try:
        return int(args.func(args) or 0)
    except CliError as exc:
        print(f"activemocap {args.command}: error: {exc}", file=sys.stderr)
        return 2
