"""The daemon's clock: one protocol so the real-time daemon and a lockstep experiment run the same code.

The protocol is the one of :mod:`sim_bridge.lockstep` (``now_s()`` in seconds, the time base of
the observations' timestamps; awaitable ``sleep_until(t_s)``), so its ``LockstepClock`` drives
the daemon unchanged: there time advances inside ``sleep_until``. :class:`RealClock` is Unix
time with asyncio sleeps, so a bridge or detector on the same host stamps frames in the same base.
"""

from __future__ import annotations

import asyncio
import time
from typing import Protocol


class Clock(Protocol):
    def now_s(self) -> float: ...
    async def sleep_until(self, t_s: float) -> None: ...


class RealClock:
    """Wall-clock time (``time.time()``, seconds) and ``asyncio.sleep``."""

    def now_s(self) -> float:
        return time.time()

    async def sleep_until(self, t_s: float) -> None:
        delay = t_s - time.time()
        await asyncio.sleep(delay if delay > 0 else 0)


async def sleep(clock: Clock, dt_s: float) -> None:
    """Sleep ``dt_s`` seconds on ``clock``."""
    await clock.sleep_until(clock.now_s() + max(0.0, dt_s))
