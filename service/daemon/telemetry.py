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
    """The last ``span_s`` seconds of (time, NED position, NED velocity, yaw), interpolated linearly at any time.

    Yaw is interpolated along the short way round. A time just after the newest sample (a frame
    stamped before the next telemetry sample arrived) is extrapolated, for at most
    ``MAX_EXTRAPOLATION_S``, along the newest *reported* velocity and a yaw rate taken over at
    least ``MIN_YAW_RATE_BASELINE_S``; beyond that, and before the oldest sample, the pose is held.
    The returned ``gap_s`` says how far the request lay from the nearest sample (outside the
    history, or inside a hole in it: a pose interpolated across a second without telemetry is not
    known), so the caller can reject a frame whose pose is unknown.

    Why not the last two samples' finite difference: telemetry is stamped on arrival, and after a
    stall of the event loop queued samples arrive in a burst, microseconds apart. Their difference
    over that stamp interval reads as hundreds of m/s, and a frame 0.03 s later was put tens of
    metres away (seen as a 49 m fused error and a 12 m calibration spread in CI).
    """

    MAX_EXTRAPOLATION_S = 0.1
    MIN_YAW_RATE_BASELINE_S = 0.05

    def __init__(self, span_s: float = 5.0, max_samples: int = 2000):
        self.span_s = float(span_s)
        self._t: deque[float] = deque(maxlen=max_samples)
        self._p: deque[np.ndarray] = deque(maxlen=max_samples)
        self._v: deque[np.ndarray] = deque(maxlen=max_samples)
        self._yaw: deque[float] = deque(maxlen=max_samples)

    def __len__(self) -> int:
        return len(self._t)

    def add(self, time_s: float, position_m, yaw_rad: float, velocity_m_s=(0.0, 0.0, 0.0)) -> None:
        """One sample: ``position_m`` (3,) NED m, ``yaw_rad``, ``velocity_m_s`` (3,) NED m/s as the vehicle
        reports it (it only steers extrapolation). Non-finite or out-of-order samples are ignored."""
        p = np.asarray(position_m, dtype=float).reshape(3)
        v = np.asarray(velocity_m_s, dtype=float).reshape(3)
        if not (np.isfinite(time_s) and np.all(np.isfinite(p)) and np.all(np.isfinite(v)) and np.isfinite(yaw_rad)):
            return
        if self._t and time_s < self._t[-1]:
            return
        if self._t and time_s == self._t[-1]:
            self._p[-1], self._v[-1], self._yaw[-1] = p, v, float(yaw_rad)
            return
        self._t.append(float(time_s))
        self._p.append(p)
        self._v.append(v)
        self._yaw.append(float(yaw_rad))
        while len(self._t) > 2 and self._t[-1] - self._t[1] > self.span_s:
            self._t.popleft()
            self._p.popleft()
            self._v.popleft()
            self._yaw.popleft()

    def yaw_rate_rad_s(self) -> float:
        """The newest yaw rate, rad/s: over the newest sample and the latest one at least
        ``MIN_YAW_RATE_BASELINE_S`` older (0 when the history is shorter than that)."""
        t_new = self._t[-1]
        for i in range(len(self._t) - 2, -1, -1):
            base = t_new - self._t[i]
            if base >= self.MIN_YAW_RATE_BASELINE_S:
                return _wrapped(self._yaw[-1] - self._yaw[i]) / base
        return 0.0

    def at(self, time_s: float) -> tuple[np.ndarray, float, float]:
        """(position (3,) NED m, yaw rad, gap_s) at ``time_s``; gap_s: seconds to the nearest sample. Raises LookupError when empty."""
        if not self._t:
            raise LookupError("pose history: no vehicle telemetry yet")
        t = np.fromiter(self._t, float, len(self._t))
        if time_s <= t[0]:
            return self._p[0].copy(), self._yaw[0], float(t[0] - time_s)
        if time_s >= t[-1]:
            gap = float(time_s - t[-1])
            ahead_s = min(gap, self.MAX_EXTRAPOLATION_S)
            p = self._p[-1] + ahead_s * self._v[-1]
            yaw = _wrapped(self._yaw[-1] + ahead_s * self.yaw_rate_rad_s())
            return p, float(yaw), gap
        i = int(np.searchsorted(t, time_s, side="right"))
        t0, t1 = t[i - 1], t[i]
        w = (time_s - t0) / (t1 - t0)
        p = (1 - w) * self._p[i - 1] + w * self._p[i]
        y0, y1 = self._yaw[i - 1], self._yaw[i]
        yaw = _wrapped(y0 + w * _wrapped(y1 - y0))
        return p, float(yaw), float(min(time_s - t0, t1 - time_s))


def _wrapped(angle_rad: float) -> float:
    """``angle_rad`` in [-pi, pi)."""
    return (angle_rad + np.pi) % (2 * np.pi) - np.pi
