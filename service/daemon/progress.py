"""``run`` and ``demo``: the daemon's mission state and frames captured, reported to a :class:`core.progress.Progress`."""

from __future__ import annotations

import asyncio

from core.progress import Progress

POLL_S = 0.5
"""How often :func:`watch` reads the daemon, seconds."""


async def watch(daemon, progress: Progress, poll_s: float = POLL_S) -> None:
    """Report ``daemon``'s mission state and frames captured to ``progress`` every ``poll_s`` (real time) until cancelled."""
    while True:
        progress.update(daemon.frames_captured, daemon.mission.state.value)
        await asyncio.sleep(poll_s)
