"""A long command's progress for the person who started it: a count (frames captured, frames published) and a state.

Where stderr is a terminal, a tqdm bar on stderr (the count of its total, the state as its
description; log lines are written above it, not through it); otherwise, for a log file, a pipe or
systemd's journal, a log line every :data:`LOG_INTERVAL_S` (every :data:`QUIET_INTERVAL_S` while
nothing changes, so a daemon waiting hours to arm does not flood its journal)::

    ... level=INFO logger=activemocap.progress msg=progress: capturing, 45 of 120 frames captured, 61 s in

``run`` and ``demo`` report their one daemon (:func:`service.daemon.progress.watch`); ``demo --drones N``
reports every member's daemon from the parent (activemocap/team_demo.py); ``sim`` the frames it
published and what the daemon is doing (sim_bridge/cli.py).
"""

from __future__ import annotations

import logging
import sys
import time

log = logging.getLogger("activemocap.progress")

LOG_INTERVAL_S = 10.0
"""Without a terminal: a progress line this often while the state or the frames change, seconds."""
QUIET_INTERVAL_S = 60.0
"""... and this often while nothing changes, seconds."""


class Progress:
    """``total``: the count to reach (None or 0: until stopped); ``counted``: what is counted, as the log line says it
    ("frames captured"), ``unit`` what the bar counts in ("frame"). ``bar``: a tqdm bar on ``file`` (default: when
    stderr is a terminal), else log lines. ``now``: the clock (monotonic seconds)."""

    def __init__(self, total: int | None, *, counted: str = "frames captured", unit: str = "frame", bar: bool | None = None,
                 file=None, now=time.monotonic, interval_s: float = LOG_INTERVAL_S, quiet_interval_s: float = QUIET_INTERVAL_S):
        self.total = total or None
        self.counted = counted
        self.file = file if file is not None else sys.stderr
        if bar is None:
            isatty = getattr(self.file, "isatty", None)
            bar = bool(isatty and isatty())
        self.now = now
        self.interval_s = interval_s
        self.quiet_interval_s = quiet_interval_s
        self.start_s = now()
        self._last_log_s = self.start_s
        self._last: tuple[int, str] | None = None
        self._bar = None
        self._wrapped: list = []
        if bar:
            from tqdm import tqdm

            self._bar = tqdm(total=self.total, desc="starting", unit=unit, file=self.file, dynamic_ncols=True, leave=False,
                             bar_format=f"{{desc}}: {{n_fmt}}/{{total_fmt}} {unit}s |{{bar}}| {{elapsed}}" if self.total else None)
            self._route_logs_around_the_bar()

    @property
    def bar(self) -> bool:
        return self._bar is not None

    def update(self, done: int, status: str) -> None:
        """``done`` counted so far, ``status`` the state (the mission's, or each drone's)."""
        if self._bar is not None:
            self._bar.set_description_str(status, refresh=False)
            self._bar.n = int(done)
            self._bar.refresh()
            return
        now = self.now()
        changed = self._last != (done, status)
        if now - self._last_log_s >= (self.interval_s if changed else self.quiet_interval_s):
            of = f" of {self.total}" if self.total else ""
            log.info("progress: %s, %d%s %s, %.0f s in", status, done, of, self.counted, now - self.start_s)
            self._last_log_s, self._last = now, (done, status)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        for handler, _ in self._wrapped:
            vars(handler).pop("emit", None)  # the class's own emit again
        self._wrapped = []

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _route_logs_around_the_bar(self) -> None:
        """Each log line on a terminal stream clears the bar, is written, and the bar is drawn again below it
        (tqdm's ``external_write_mode``), so the lines stay whole and the bar stays last."""
        from tqdm import tqdm

        for handler in logging.getLogger().handlers:
            stream = getattr(handler, "stream", None)
            if stream is None or "emit" in vars(handler):
                continue
            emit = handler.emit

            def around(record, emit=emit, stream=stream):
                with tqdm.external_write_mode(file=stream):
                    emit(record)

            handler.emit = around
            self._wrapped.append((handler, emit))

