"""A command's user-facing errors and the checks of its arguments, shared by every sub-command.

They live in the core so that a package's own command (``sim``, ``detect``, ``flightmodel``, ``run``)
raises the same :class:`CliError` as the ``activemocap`` command without importing the application layer.
"""

from __future__ import annotations


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


EXIT_STDOUT_CLOSED = 141
"""Exit status of a command whose standard output was closed before it had written it all
(``activemocap fuse | head -3``): 128 + SIGPIPE, as the shell reports a tool the closed pipe ended."""


def stdout_closed() -> bool:
    """Standard output is a pipe whose reader has gone (poll says POLLERR/POLLHUP), or cannot be polled."""
    import select
    import sys

    try:
        poller = select.poll()
        poller.register(sys.stdout.fileno(), select.POLLOUT)
        return any(events & (select.POLLERR | select.POLLHUP) for _, events in poller.poll(0))
    except (AttributeError, OSError, ValueError):
        return True


def stdout_to_devnull() -> None:
    """No more output: point the standard output's file descriptor at /dev/null, so that the writes still
    buffered and the flush at exit do not raise BrokenPipeError again (Python's docs, "Note on SIGPIPE")."""
    import os
    import sys

    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, sys.stdout.fileno())
    finally:
        os.close(devnull)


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
        if parent.exists():
            raise CliError(f"{option} {p}: {parent} is not a folder")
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
