"""The one log-line format of every command: ``time level=LEVEL logger=NAME msg=MESSAGE``.

``run`` writes these lines on stdout (a daemon under systemd), every other command (``demo``, ``sim``,
the detector, the loopback's child, a team member's daemon) on stderr, all in this format, so one
grep or log parser reads them all (README, "Usage"; docs/daemon.md).
"""

from __future__ import annotations

import logging

LOG_FORMAT = "%(asctime)s level=%(levelname)s logger=%(name)s msg=%(message)s"
"""The structured line: time, level, logger, message."""


def formatter() -> logging.Formatter:
    return logging.Formatter(LOG_FORMAT)


def configure(stream, level: int | str = logging.INFO) -> None:
    """Log lines in :data:`LOG_FORMAT` on ``stream`` at ``level`` (as :func:`logging.basicConfig`: nothing when
    the root logger has a handler already)."""
    if isinstance(level, str):
        level = getattr(logging, level)
    logging.basicConfig(level=level, format=LOG_FORMAT, stream=stream)


def replace_handlers(handler: logging.Handler) -> None:
    """The root logger's only handler is ``handler``, in :data:`LOG_FORMAT`; the level stays (INFO when unset)."""
    root = logging.getLogger()
    level = root.level if root.handlers else logging.INFO
    for old in list(root.handlers):
        root.removeHandler(old)
    handler.setFormatter(formatter())
    root.addHandler(handler)
    root.setLevel(level)
