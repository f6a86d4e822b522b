"""The ``activemocap`` command: one sub-command per feature, registered by its own module.

Each module in ``COMMAND_MODULES`` exposes ``register(subparsers)``, which adds its
parser(s) and sets ``func`` to a handler ``(args) -> int``. Handlers import their heavy
dependencies themselves so that ``activemocap --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import sys

from activemocap import __version__

COMMAND_MODULES = (
    "service.fuse_cli",
    "service.eval_cli",
    "service.eval_flight_cli",
    "flightmodel.cli",
    "sim_bridge.cli",
    "service.daemon.cli",
    "perception.cli",
    "activemocap.record_cli",
    "activemocap.view_cli",
)


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


# Checks of the arguments a command writes to or seeds with, run before any work starts: a mistake
# must not cost a whole mission or experiment and then lose its result.


def check_seed(option: str, seed: int | None) -> None:
    """A random seed must be a non-negative integer (numpy's generators refuse others)."""
    if seed is not None and seed < 0:
        raise CliError(f"{option} {seed}: a seed must be >= 0")


def check_output_file(option: str, path) -> None:
    """A file written at the end of the work: its folder exists and is writable, and it is not a folder."""
    import os
    from pathlib import Path

    if path is None or str(path) == "-":
        return
    p = Path(path)
    if p.is_dir():
        raise CliError(f"{option} {p}: is a folder; name a file to write")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise CliError(f"{option} {p}: folder does not exist: {parent}")
    if not os.access(parent, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise CliError(f"{option} {p}: not writable")


def check_output_dir(option: str, path) -> None:
    """A folder the work creates or fills: not an existing file, and creatable (its nearest existing ancestor writable)."""
    import os
    from pathlib import Path

    p = Path(path)
    if p.exists() and not p.is_dir():
        raise CliError(f"{option} {p}: exists and is not a folder")
    ancestor = p
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise CliError(f"{option} {p}: {ancestor} is not a folder")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise CliError(f"{option} {p}: {ancestor} is not writable")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="activemocap",
        description="Active human motion capture: fuse 3D poses and fly a PX4 drone to the best viewpoints.",
    )
    parser.add_argument("--version", action="version", version=f"activemocap {__version__}")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                        help="log level of the structured log lines on stderr (default INFO)")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        if importlib.util.find_spec(name.rpartition(".")[0]) is None:
            continue
        if importlib.util.find_spec(name) is None:
            continue
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    logging.basicConfig(
        level=getattr(logging, args.log_level),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    from service.threads import limit_numeric_threads

    limit_numeric_threads(1)  # small-matrix numerics only lose from threads (service/threads.py)
    try:
        return int(args.func(args) or 0)
    except CliError as exc:
        print(f"activemocap {args.command}: error: {exc}", file=sys.stderr)
        return 2
