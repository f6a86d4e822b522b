"""The subject's bone lengths for the capture: fitted on an orbit, loaded from a file, or the average adult's.

An orbit's fit must pass its checks (``[calibration]``: human bone ranges, left/right symmetry, the
fit's reprojection residual, stillness; docs/fusion.md); a refused fit is warned with the check that
failed and by how much, and the orbit repeats up to ``mission.calibration_attempts`` times before the
average bone lengths are used. A passed fit is saved to ``mission.calibration_file`` when one is set.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from core.skeleton import AVERAGE_BONE_LENGTHS_M

log = logging.getLogger("activemocap.daemon")


class BoneCalibration:
    """``mission``: the ``[mission]`` settings; ``checks``: the ``[calibration]`` checks; ``planner``: the worker
    backend (its ``calibrate`` fits off the event loop); ``counters``: the daemon's counters."""

    def __init__(self, mission, checks, planner, counters):
        self.m = mission
        self.checks = checks
        self.planner = planner
        self.counters = counters
        self.still_pose_m: np.ndarray | None = None
        """(15, 3) NED m: the still pose of the last accepted orbit (None without one): where the subject stands."""

    async def by_orbit(self, orbit, frames: list) -> np.ndarray:
        """Fly ``await orbit()`` (which fills ``frames`` with the calibration observations) and fit, until a
        fit passes or the attempts are spent; the bone lengths (14,) m to capture with."""
        attempts = max(1, self.m.calibration_attempts)
        for attempt in range(1, attempts + 1):
            frames.clear()
            await orbit()
            bones, calibration, why = await self.fit(list(frames))
            self.counters["calibration.attempts"] += 1
            if bones is not None:
                log.info("calibration: bone lengths from %d frames: %s m", calibration.num_frames,
                         np.array2string(bones, precision=3, max_line_width=10**6))
                if self.m.calibration_file:
                    self.save(Path(self.m.calibration_file), calibration)
                self.still_pose_m = np.asarray(calibration.pose_m, dtype=float)
                return bones
            self.counters["calibration.refused"] += 1
            if attempt < attempts:
                log.warning("calibration attempt %d of %d refused: %s; orbiting again", attempt, attempts, why)
            else:
                log.warning("calibration attempt %d of %d refused: %s; using the average bone lengths", attempt,
                            attempts, why)
        return AVERAGE_BONE_LENGTHS_M.copy()

    async def fit(self, obs: list):
        """``(bones, calibration, "")`` for a fit that passed its checks, else ``(None, None, why)``."""
        m = self.m
        if len(obs) < m.calibration_min_frames:
            return None, None, f"{len(obs)} usable frames, fewer than mission.calibration_min_frames = {m.calibration_min_frames}"
        try:
            calibration, report = await self.planner.calibrate(obs, self.checks)
        except Exception as exc:  # noqa: BLE001 - a failed calibration must not crash the flight
            return None, None, f"the fit failed ({exc})"
        bones = np.asarray(calibration.bone_lengths_m, dtype=float)
        if bones.shape != AVERAGE_BONE_LENGTHS_M.shape or not np.all(np.isfinite(bones)):
            return None, None, f"the fit returned unusable bone lengths {bones!r}"
        spread = "n/a" if report.spread_m is None else f"{report.spread_m:.2f} m"
        log.info("calibration checks over %d frames: reprojection residual %.1f px, left/right asymmetry %.0f%%, "
                 "stillness spread %s%s", len(obs), report.residual_px, 100 * report.asymmetry, spread,
                 "" if calibration.converged else f"; the fit did not converge ({calibration.reason})")
        if not report.ok:
            return None, None, report.summary()
        return bones, calibration, ""

    def save(self, path: Path, calibration) -> None:
        try:
            from service.fusion.calibration import save_calibration

            save_calibration(path, calibration)
            log.info("calibration saved to %s", path)
        except Exception as exc:  # noqa: BLE001
            log.warning("cannot save the calibration to %s: %s", path, exc)

    def without_orbit(self) -> np.ndarray:
        """``mission.calibration = "load"``: the file's bone lengths; ``"skip"``: the average adult's."""
        if self.m.calibration == "load":
            from service.fusion.calibration import load_calibration

            bones = np.asarray(load_calibration(Path(self.m.calibration_file)).bone_lengths_m, dtype=float)
            log.info("calibration loaded from %s", self.m.calibration_file)
            return bones
        log.info("calibration skipped: average bone lengths")
        return AVERAGE_BONE_LENGTHS_M.copy()
