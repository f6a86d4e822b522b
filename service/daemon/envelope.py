"""The safety envelope: the last word on every velocity + yaw setpoint before it leaves the daemon.

Pure and stateless. :meth:`SafetyEnvelope.apply` takes the vehicle's state (NED position,
home, subject pelvis if known) and the velocity + yaw a planner asked for, and returns a
setpoint that

* never exceeds the horizontal speed limit nor the climb / descent limits;
* from a position inside the envelope, keeps the predicted position after one control
  horizon, ``p + v * horizon_s``, inside it, and slows every velocity component that
  points at a boundary to what a braking distance allows
  (``v_out <= sqrt(2 * braking_decel * distance)``);
* from a position outside the envelope, commands back inwards along the violated
  boundaries' inward normals at ``return_speed_m_s`` (and still within the speed limits);
* turns a NaN or infinite request into a hover (zero velocity, keep the current yaw).

The envelope is the intersection of: an altitude band above the ground (home's down
coordinate is the ground), a geofence around home (vertical cylinder: radius + ceiling
above home), and a shell around the subject's pelvis (minimum and maximum 3D distance).
The subject shell is skipped while the subject is unknown.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_EPS = 1e-9


@dataclass(frozen=True)
class EnvelopeLimits:
    """Limits in SI units; altitudes are metres above home (the ground), positive up."""

    max_horizontal_speed_m_s: float = 4.0
    max_climb_speed_m_s: float = 2.0
    max_descent_speed_m_s: float = 1.0
    min_altitude_m: float = 0.25
    max_altitude_m: float = 3.5
    min_subject_distance_m: float = 3.0
    max_subject_distance_m: float = 12.0
    geofence_radius_m: float = 30.0
    geofence_ceiling_m: float = 10.0
    braking_decel_m_s2: float = 1.5
    horizon_s: float = 0.5
    return_speed_m_s: float = 0.5

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not np.isfinite(value):
                raise ValueError(f"safety: {name} must be finite, got {value}")
        positive = ("max_horizontal_speed_m_s", "max_climb_speed_m_s", "max_descent_speed_m_s",
                    "geofence_radius_m", "braking_decel_m_s2", "horizon_s", "return_speed_m_s")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"safety: {name} must be positive, got {getattr(self, name)}")
        if not 0 <= self.min_altitude_m < min(self.max_altitude_m, self.geofence_ceiling_m):
            raise ValueError("safety: need 0 <= min_altitude_m < min(max_altitude_m, geofence_ceiling_m)")
        if not 0 <= self.min_subject_distance_m < self.max_subject_distance_m:
            raise ValueError("safety: need 0 <= min_subject_distance_m < max_subject_distance_m")

    @property
    def ceiling_m(self) -> float:
        """The lower of the altitude band's top and the geofence ceiling, metres above home."""
        return min(self.max_altitude_m, self.geofence_ceiling_m)


@dataclass(frozen=True)
class Setpoint:
    """A velocity + yaw setpoint: ``velocity_ned_m_s`` (3,) NED m/s, ``yaw_rad`` (0 = north, clockwise).

    ``limited_by`` names the envelope rules that changed the request (empty when it passed unchanged).
    """

    velocity_ned_m_s: np.ndarray
    yaw_rad: float
    limited_by: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        v = np.array(self.velocity_ned_m_s, dtype=float).reshape(3)
        if not (np.all(np.isfinite(v)) and np.isfinite(self.yaw_rad)):
            raise ValueError("setpoint: velocity_ned_m_s and yaw_rad must be finite")
        v.setflags(write=False)
        object.__setattr__(self, "velocity_ned_m_s", v)
        object.__setattr__(self, "yaw_rad", float(self.yaw_rad))

    @staticmethod
    def hover(yaw_rad: float) -> "Setpoint":
        return Setpoint(np.zeros(3), yaw_rad if np.isfinite(yaw_rad) else 0.0, ("hover",))


def wrap_angle(angle_rad: float) -> float:
    """``angle_rad`` wrapped to [-pi, pi)."""
    return float((angle_rad + np.pi) % (2 * np.pi) - np.pi)


class SafetyEnvelope:
    """Applies :class:`EnvelopeLimits` to setpoints; see the module docstring for the guarantees."""

    def __init__(self, limits: EnvelopeLimits):
        self.limits = limits

    # --- geometry -------------------------------------------------------------------------
    def _constraints(self, position_m: np.ndarray, home_m: np.ndarray, subject_m: np.ndarray | None):
        """Per boundary: (name, signed distance to it, positive inside, in m; unit outward normal (3,))."""
        lim = self.limits
        altitude = -(position_m[2] - home_m[2])
        down = np.array([0.0, 0.0, 1.0])
        out = [
            ("min_altitude", altitude - lim.min_altitude_m, down),
            ("ceiling", lim.ceiling_m - altitude, -down),
        ]
        radial = position_m[:2] - home_m[:2]
        r = float(np.hypot(*radial))
        n = np.array([*(radial / r), 0.0]) if r > _EPS else np.array([1.0, 0.0, 0.0])
        out.append(("geofence_radius", lim.geofence_radius_m - r, n))
        if subject_m is not None:
            rel = position_m - subject_m
            d = float(np.linalg.norm(rel))
            away = rel / d if d > _EPS else np.array([1.0, 0.0, 0.0])
            out.append(("min_subject_distance", d - lim.min_subject_distance_m, -away))
            out.append(("max_subject_distance", lim.max_subject_distance_m - d, away))
        return out

    def violations(self, position_m, home_m, subject_m=None, tolerance_m: float = 0.0) -> tuple[str, ...]:
        """Names of the boundaries ``position_m`` (3,) lies beyond by more than ``tolerance_m``."""
        p, h, s = self._inputs(position_m, home_m, subject_m)
        return tuple(name for name, dist, _ in self._constraints(p, h, s) if dist < -tolerance_m)

    def contains(self, position_m, home_m, subject_m=None, tolerance_m: float = 0.0) -> bool:
        return not self.violations(position_m, home_m, subject_m, tolerance_m)

    # --- the rule -------------------------------------------------------------------------
    def apply(self, position_m, home_m, subject_m, velocity_request_m_s, yaw_request_rad, current_yaw_rad=0.0) -> Setpoint:
        """The setpoint to send for a planner's request; see the module docstring.

        ``position_m``, ``home_m`` (3,) NED m; ``subject_m`` (3,) NED m of the pelvis or None;
        ``velocity_request_m_s`` (3,) NED m/s; yaws in radians.
        """
        keep_yaw = float(current_yaw_rad) if np.isfinite(current_yaw_rad) else 0.0
        try:
            p, h, s = self._inputs(position_m, home_m, subject_m)
        except ValueError:
            return Setpoint.hover(keep_yaw)
        u = np.asarray(velocity_request_m_s, dtype=float).reshape(-1)
        if u.shape != (3,) or not np.all(np.isfinite(u)) or not np.isfinite(yaw_request_rad):
            return Setpoint.hover(keep_yaw)
        yaw = wrap_angle(float(yaw_request_rad))
        constraints = self._constraints(p, h, s)
        outside = [(name, dist, n) for name, dist, n in constraints if dist < 0]
        if outside:
            return self._return_inwards(outside, yaw)
        limited: list[str] = []
        u = u.copy()
        if self._clip_speed(u):
            limited.append("speed")
        lim = self.limits
        # Slow the outward component at each boundary; a few passes settle coupled boundaries.
        for _ in range(3):
            changed = False
            for name, dist, n in constraints:
                allowed = min(np.sqrt(2.0 * lim.braking_decel_m_s2 * dist), dist / lim.horizon_s)
                outward = float(u @ n)
                if outward > allowed + 1e-12:
                    u -= (outward - allowed) * n
                    changed = True
                    if name not in limited:
                        limited.append(name)
            if self._clip_speed(u):
                changed = True
            if not changed:
                break
        if not self._predicted_inside(p, h, s, u):
            return Setpoint(np.zeros(3), yaw, tuple(limited) + ("hover",))
        return Setpoint(u, yaw, tuple(limited))

    def _return_inwards(self, outside, yaw: float) -> Setpoint:
        direction = -sum(n for _, _, n in outside)
        norm = float(np.linalg.norm(direction))
        if norm < _EPS:
            return Setpoint(np.zeros(3), yaw, ("outside", "hover"))
        u = direction / norm * self.limits.return_speed_m_s
        self._clip_speed(u)
        return Setpoint(u, yaw, ("outside",) + tuple(name for name, _, _ in outside))

    def _clip_speed(self, u: np.ndarray) -> bool:
        """Clip ``u`` (3,) in place to the speed limits; True if it changed."""
        lim = self.limits
        changed = False
        h = float(np.hypot(u[0], u[1]))
        if h > lim.max_horizontal_speed_m_s:
            u[:2] *= lim.max_horizontal_speed_m_s / h
            changed = True
        # NED: negative down-velocity climbs.
        lo, hi = -lim.max_climb_speed_m_s, lim.max_descent_speed_m_s
        if not lo <= u[2] <= hi:
            u[2] = min(max(u[2], lo), hi)
            changed = True
        return changed

    def _predicted_inside(self, p, h, s, u) -> bool:
        future = p + u * self.limits.horizon_s
        return all(dist >= -1e-9 for _, dist, _ in self._constraints(future, h, s))

    @staticmethod
    def _inputs(position_m, home_m, subject_m):
        p = np.asarray(position_m, dtype=float).reshape(-1)
        h = np.asarray(home_m, dtype=float).reshape(-1)
        if p.shape != (3,) or h.shape != (3,) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(h))):
            raise ValueError("envelope: position_m and home_m must be finite (3,) arrays")
        s = None
        if subject_m is not None:
            s = np.asarray(subject_m, dtype=float).reshape(-1)
            if s.shape != (3,) or not np.all(np.isfinite(s)):
                s = None
        return p, h, s
