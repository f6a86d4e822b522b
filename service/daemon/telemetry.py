"""The vehicle's state as plain data, and a pose history that interpolates to a frame's timestamp (pure)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VehicleState:
    """The newest telemetry, on the daemon's clock.

    * ``time_s``: when the newest position arrived; ``position_m`` (3,) NED m; ``velocity_m_s`` (3,) NED m/s;
      ``yaw_rad`` (0 = north, clockwise); ``home_m`` (3,) NED m of the take-off point (the ground).
    * ``flight_mode``: PX4's mode as MAVSDK names it ("OFFBOARD", "HOLD", "RETURN_TO_LAUNCH", "LAND", ...).
    * ``armed``, ``in_air``, ``armable``, ``connected``.
    """

    time_s: float
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    yaw_rad: float
    home_m: np.ndarray
    flight_mode: str = "UNKNOWN"
    armed: bool = False
    in_air: bool = False
    armable: bool = False
    connected: bool = True

    @property
    def altitude_m(self) -> float:
        """Height above home, metres, positive up."""
        return float(-(self.position_m[2] - self.home_m[2]))


@dataclass(frozen=True)
class PoseSample:
    time_s: float
    position_m: np.ndarray
    yaw_rad: float


class PoseHistory:
    """The last ``span_s`` seconds of (time, NED position, yaw), interpolated linearly at any time.

    Yaw is interpolated along the short way round. A time just after the newest sample (a frame
    stamped before the next telemetry sample arrived) is extrapolated at the last sample-to-sample
    velocity and yaw rate, for at most ``MAX_EXTRAPOLATION_S``; beyond that, and before the oldest
    sample, the pose is held. The returned ``gap_s`` says how far the request lay outside the
    history, so the caller can reject a frame whose pose is unknown.
    """

    MAX_EXTRAPOLATION_S = 0.1

    def __init__(self, span_s: float = 5.0, max_samples: int = 2000):
        self.span_s = float(span_s)
        self._t: deque[float] = deque(maxlen=max_samples)
        self._p: deque[np.ndarray] = deque(maxlen=max_samples)
        self._yaw: deque[float] = deque(maxlen=max_samples)

    def __len__(self) -> int:
        return len(self._t)

    def add(self, time_s: float, position_m, yaw_rad: float) -> None:
        p = np.asarray(position_m, dtype=float).reshape(3)
        if not (np.isfinite(time_s) and np.all(np.isfinite(p)) and np.isfinite(yaw_rad)):
            return
        if self._t and time_s < self._t[-1]:
            return
        if self._t and time_s == self._t[-1]:
            self._p[-1], self._yaw[-1] = p, float(yaw_rad)
            return
        self._t.append(float(time_s))
        self._p.append(p)
        self._yaw.append(float(yaw_rad))
        while len(self._t) > 2 and self._t[-1] - self._t[1] > self.span_s:
            self._t.popleft()
            self._p.popleft()
            self._yaw.popleft()

    def at(self, time_s: float) -> tuple[np.ndarray, float, float]:
        """(position (3,) NED m, yaw rad, gap_s) at ``time_s``; gap_s = 0 inside the history. Raises LookupError when empty."""
        if not self._t:
            raise LookupError("pose history: no vehicle telemetry yet")
        t = np.fromiter(self._t, float, len(self._t))
        if time_s <= t[0]:
            return self._p[0].copy(), self._yaw[0], float(t[0] - time_s)
        if time_s >= t[-1]:
            gap = float(time_s - t[-1])
            if len(t) < 2:
                return self._p[-1].copy(), self._yaw[-1], gap
            ahead = min(gap, self.MAX_EXTRAPOLATION_S) / (t[-1] - t[-2])
            p = self._p[-1] + ahead * (self._p[-1] - self._p[-2])
            dy = (self._yaw[-1] - self._yaw[-2] + np.pi) % (2 * np.pi) - np.pi
            yaw = (self._yaw[-1] + ahead * dy + np.pi) % (2 * np.pi) - np.pi
            return p, float(yaw), gap
        i = int(np.searchsorted(t, time_s, side="right"))
        t0, t1 = t[i - 1], t[i]
        w = (time_s - t0) / (t1 - t0)
        p = (1 - w) * self._p[i - 1] + w * self._p[i]
        y0, y1 = self._yaw[i - 1], self._yaw[i]
        dy = (y1 - y0 + np.pi) % (2 * np.pi) - np.pi
        yaw = (y0 + w * dy + np.pi) % (2 * np.pi) - np.pi
        return p, float(yaw), 0.0
