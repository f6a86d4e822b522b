"""The online flight-model refit: every ``daemon.refit_interval_s`` while capturing, refit the flight model
on the latest control steps and fly on the new parameters only when they predict the held-out latest
steps better than the current ones (docs/flightmodel.md "Online refit")."""

from __future__ import annotations

import logging

from service.daemon.clock import Clock, sleep

log = logging.getLogger("activemocap.daemon")


class OnlineRefit:
    """``planner``: the worker backend (its ``refit`` runs the fit off the event loop); ``warn(kind, message,
    *args)``: the daemon's once-per-kind warning. ``attempts`` and ``adopted`` count the refits."""

    def __init__(self, loop, planner, warn):
        self.loop = loop
        self.planner = planner
        self._warn = warn
        self.attempts = 0
        self.adopted = 0

    def due(self, steps) -> bool:
        """Enough control steps in ``steps`` (a StepBuffer, or None before the flight log opened) for a refit."""
        return steps is not None and len(steps) >= self.loop.refit_window_steps

    async def attempt(self, current, steps):
        """One refit of ``current`` on ``steps``; returns the parameters to fly on (``current`` unless adopted)."""
        try:
            new, stats = await self.planner.refit(current, steps.steps(), self.loop.refit_window_steps,
                                                  self.loop.refit_holdout_steps)
        except Exception as exc:  # noqa: BLE001
            self._warn("flightmodel.refit_failed", "online refit failed: %s", exc)
            return current
        self.attempts += 1
        if not (stats.success and stats.improved):
            log.debug("flight model refit not adopted (%s)", stats.reason or "no better on the held-out steps")
            return current
        self.adopted += 1
        log.info("flight model refit adopted: held-out RMSE %.3f -> %.3f m (alpha_xy %.3f, alpha_z %.3f, "
                 "input_xy %.3f, input_z %.3f)", stats.rmse_current_m, stats.rmse_new_m, new.alpha_xy, new.alpha_z,
                 new.input_xy, new.input_z)
        return new

    async def run(self, clock: Clock, ready, steps, get_params, set_params) -> None:
        """The refit task: ``ready()`` (the capture pipeline is built), ``steps()`` (the step buffer),
        ``get_params()`` / ``set_params(p)`` (the parameters the planner flies on)."""
        while True:
            await sleep(clock, self.loop.refit_interval_s)
            buffer = steps()
            if not ready() or not self.due(buffer):
                continue
            current = get_params()
            new = await self.attempt(current, buffer)
            if new is not current:
                set_params(new)
