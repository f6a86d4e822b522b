"""``python -m perception detect ...``: the detector command alone, for the detector's own environment.

The full ``activemocap`` command imports every feature's CLI module, some of which need torch or
casadi; the detector's venv has neither, so it runs this entry instead.
"""

from __future__ import annotations

import argparse
import sys

from core.arguments import CliError
from perception import cli


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m perception", description="The activemocap detector node.")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    cli.register(parser.add_subparsers(dest="command", metavar="COMMAND"))
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from core import logs

    logs.configure(sys.stderr, args.log_level)
    try:
        return int(args.func(args) or 0)
    except CliError as exc:
        print(f"python -m perception {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
