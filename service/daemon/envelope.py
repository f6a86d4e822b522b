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

With a scene (:class:`core.scene.Scene`, config ``[scene]``), every obstacle within reach is one more boundary,
``obstacle_margin_m`` from it (its normal the way into the obstacle at the nearest point): the velocity towards it
is braked, from inside a margin the setpoint leads out of it, and the whole straight path ``p + v t`` for t in
[0, horizon_s], not only its end, keeps the margin (segment-to-cylinder, -box and -polygon distance): a request
whose path would enter a margin is slowed to the fastest of 3/4, 1/2 and 1/4 of it whose path does not, else
refused (hover), as a predicted position outside the geofence is. A hover, the failsafe's included, therefore never
holds inside a margin. Given the vehicle's stopping distances (``stopping_m``: the flight model's, from
:func:`flightmodel.braking.stopping_distances`), that path goes on beyond the horizon by the distance the vehicle
needs to stop from the request's speed: a vehicle lags its commands and stops with a long tail (from 2.2 m/s
about 1.8 m), more than a constant deceleration says, and a dense grove of trunks left no room for the difference.
An empty scene changes nothing.

The envelope is the intersection of: an altitude band above the ground (home's down
coordinate is the ground), a geofence around home (vertical cylinder: radius + ceiling
above home), and a shell around the subject's pelvis (minimum and maximum 3D distance).
The subject shell is skipped while the subject is unknown.

In a team, the other members' current and predicted positions over the horizon may be given
(``others_m``; absent: all of the above exactly as for one drone). Each member then carries a
sphere of ``min_separation_m`` around its path, and the setpoint

* slows the velocity component towards a member to what the braking distance allows on the
  *relative* velocity (``(v_out - v_member) . n <= sqrt(2 * braking_decel * gap)``): a member
  that comes closer makes the drone back off;
* flown for one control horizon, ``p + v t`` for t in [0, horizon_s], keeps the separation from
  every member's path (straight between its given positions, :mod:`service.planning.separation`)
  whenever holding still would keep it: when the braked request does not, the nearest of a few
  slower and evasive setpoints that does, all within the limits above, is sent (``"separation"``);
  when even hovering does not (a member flying at the drone), the admissible one that keeps the
  most distance;
* from inside a member's sphere, commands outwards, away from it at ``return_speed_m_s`` plus
  the member's approach speed (still within the speed limits, and braked before the other
  boundaries, which come first).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.scene import Scene
from service.planning.separation import path_min_distance

_EPS = 1e-9
_SEPARATION_TOLERANCE_M = 1e-9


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
    min_separation_m: float = 3.0
    """From every other team member (config ``team.min_separation_m``); used only when members are given."""
    obstacle_margin_m: float = 1.0
    """From every obstacle of the scene (config ``safety.obstacle_margin_m``); used only with a non-empty scene."""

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
        if self.obstacle_margin_m < 0:
            raise ValueError(f"safety: obstacle_margin_m must be >= 0, got {self.obstacle_margin_m}")
        if self.min_separation_m < 0:
            raise ValueError(f"team: min_separation_m must be >= 0, got {self.min_separation_m}")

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

    def __init__(self, limits: EnvelopeLimits, scene: Scene | None = None, stopping_m=None):
        """``stopping_m``: ``(speeds_m_s (K,), distances_m (K,))``, increasing speeds from 0, the distance the vehicle
        travels to a stop from each (used near obstacles only); None: the path ends at the horizon."""
        self.limits = limits
        self.scene = scene if scene is not None and not scene.empty else None
        self._stopping = None
        if stopping_m is not None:
            speeds, distances = (np.asarray(x, dtype=float).reshape(-1) for x in stopping_m)
            if (speeds.shape != distances.shape or len(speeds) < 2 or speeds[0] != 0.0 or np.any(np.diff(speeds) <= 0)
                    or not np.all(np.isfinite(distances)) or np.any(distances < 0)):
                raise ValueError("envelope: stopping_m must be increasing speeds from 0 and their finite distances >= 0")
            self._stopping = (speeds, distances)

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
        if self.scene is not None:
            gaps = self.scene.obstacle_distances(position_m) - lim.obstacle_margin_m
            near = np.flatnonzero(gaps < self._obstacle_reach_m())
            if near.size:
                normals = self.scene.obstacle_normals(position_m)
                out.extend(("obstacle", float(gaps[i]), -normals[i]) for i in near)
        return out

    def _obstacle_reach_m(self) -> float:
        """Obstacles further than this beyond their margin cannot bind within one horizon at the top speed, metres."""
        lim = self.limits
        top = float(np.hypot(lim.max_horizontal_speed_m_s, max(lim.max_climb_speed_m_s, lim.max_descent_speed_m_s)))
        return top * lim.horizon_s + 1.0

    def _path_clear(self, p, u, moving=None) -> bool:
        """The straight path ``p + u t``, t in [0, horizon_s], keeps the obstacle margin (always, without a scene)."""
        if self.scene is None:
            return True
        end = p + u * self.limits.horizon_s
        speed = float(np.linalg.norm(u))
        if self._stopping is not None and speed > _EPS:
            ahead = u / speed
            if moving is not None:  # the vehicle lags its commands: stop from the faster of the two
                speed = max(speed, float(moving @ ahead))
            end = end + ahead * self._stopping_distance(speed)
        return float(self.scene.segment_distance(p, end)) >= self.limits.obstacle_margin_m - 1e-9

    @staticmethod
    def _finite_velocity(velocity_m_s) -> np.ndarray | None:
        if velocity_m_s is None:
            return None
        v = np.asarray(velocity_m_s, dtype=float).reshape(-1)
        return v if v.shape == (3,) and np.all(np.isfinite(v)) else None

    def _braked(self, p, h, s, sp: Setpoint, moving) -> Setpoint:
        """``sp``, or where the vehicle's own stopping path from its velocity now would enter an obstacle's margin,
        ``sp`` with its component along that velocity turned against it (at the return speed at most), or else set to
        zero, whichever first keeps every boundary over the horizon as ``sp`` does: a hover alone lets the vehicle
        coast on into the margin."""
        v = moving
        if self._stopping is None or self.scene is None or v is None:
            return sp
        speed = float(np.linalg.norm(v))
        if speed < _EPS:
            return sp
        ahead = v / speed
        end = p + ahead * self._stopping_distance(speed)
        if float(self.scene.segment_distance(p, end)) >= self.limits.obstacle_margin_m - 1e-9:
            return sp
        request = np.asarray(sp.velocity_ned_m_s, dtype=float)
        across = request - float(request @ ahead) * ahead
        for against in (min(speed, self.limits.return_speed_m_s), 0.0):  # turned against the motion, else stopped along it
            u = across - against * ahead
            self._clip_speed(u)
            future = p + u * self.limits.horizon_s
            if all(dist >= -1e-9 for _, dist, _ in self._constraints(future, h, s)) and self._path_clear(p, u):
                return Setpoint(u, sp.yaw_rad, tuple(sp.limited_by) + ("braking",))
        return sp

    def _stopping_distance(self, speed_m_s: float) -> float:
        """The vehicle's stopping distance from ``speed_m_s``, m: the table's, straight on beyond its last speed."""
        speeds, distances = self._stopping
        if speed_m_s <= speeds[-1]:
            return float(np.interp(speed_m_s, speeds, distances))
        slope = (distances[-1] - distances[-2]) / (speeds[-1] - speeds[-2])
        return float(distances[-1] + max(slope, 0.0) * (speed_m_s - speeds[-1]))

    def violations(self, position_m, home_m, subject_m=None, tolerance_m: float = 0.0) -> tuple[str, ...]:
        """Names of the boundaries ``position_m`` (3,) lies beyond by more than ``tolerance_m``."""
        p, h, s = self._inputs(position_m, home_m, subject_m)
        return tuple(name for name, dist, _ in self._constraints(p, h, s) if dist < -tolerance_m)

    def contains(self, position_m, home_m, subject_m=None, tolerance_m: float = 0.0) -> bool:
        return not self.violations(position_m, home_m, subject_m, tolerance_m)

    # --- the rule -------------------------------------------------------------------------
    def apply(self, position_m, home_m, subject_m, velocity_request_m_s, yaw_request_rad, current_yaw_rad=0.0,
              others_m=None, others_times_s=None, velocity_m_s=None) -> Setpoint:
        """The setpoint to send for a planner's request; see the module docstring.

        ``position_m``, ``home_m`` (3,) NED m; ``subject_m`` (3,) NED m of the pelvis or None;
        ``velocity_request_m_s`` (3,) NED m/s; yaws in radians. ``others_m``: the other team members,
        (K, T, 3) NED m at ``others_times_s`` (T,) s from now (increasing, the first 0: where they are
        now; e.g. :meth:`service.planning.separation.MemberTracks.horizon`), or (K, 3) where they hold;
        None (or K = 0): no team. Non-finite or misshapen members give a hover. ``velocity_m_s`` (3,) NED m/s:
        the vehicle's velocity now, for the stopping distances near obstacles (None: the request's speed only).
        """
        keep_yaw = float(current_yaw_rad) if np.isfinite(current_yaw_rad) else 0.0
        try:
            p, h, s = self._inputs(position_m, home_m, subject_m)
        except ValueError:
            return Setpoint.hover(keep_yaw)
        u = np.asarray(velocity_request_m_s, dtype=float).reshape(-1)
        if u.shape != (3,) or not np.all(np.isfinite(u)) or not np.isfinite(yaw_request_rad):
            return Setpoint.hover(keep_yaw)
        try:
            others = self._others(others_m, others_times_s)
        except ValueError:
            return Setpoint(np.zeros(3), keep_yaw, ("others_invalid", "hover"))
        yaw = wrap_angle(float(yaw_request_rad))
        constraints = self._constraints(p, h, s)
        outside = [(name, dist, n) for name, dist, n in constraints if dist < 0]
        gaps = self._gaps(p, others) if others is not None else []
        crowded = [g for g in gaps if g[1] < 0]
        if outside:
            return self._return_inwards(outside, yaw, crowded)
        lim = self.limits
        bounds = [(name, min(np.sqrt(2.0 * lim.braking_decel_m_s2 * dist), dist / lim.horizon_s), n)
                  for name, dist, n in constraints]
        if crowded:
            return self._leave_separation(crowded, bounds, yaw)
        limited: list[str] = []
        u = u.copy()
        if self._clip_speed(u):
            limited.append("speed")
        # Towards a member, the braking distance bounds the closing speed, relative to its velocity.
        separation = [("separation", min(np.sqrt(2.0 * lim.braking_decel_m_s2 * gap), gap / lim.horizon_s) + receding, n)
                      for _, gap, n, receding in gaps]
        self._brake(u, bounds + separation, limited)
        if others is None:
            moving = self._finite_velocity(velocity_m_s)
            if not self._predicted_inside(p, h, s, u, moving):
                slower = self._slower_clear(p, h, s, u, moving)
                if slower is not None:
                    rule = "obstacle" if not self._path_clear(p, u, moving) else "slowed"
                    return self._braked(p, h, s, Setpoint(slower, yaw, tuple(limited) + (() if rule in limited else (rule,))),
                                        moving)
                return self._braked(p, h, s, Setpoint(np.zeros(3), yaw, tuple(limited) + ("hover",)), moving)
            return self._braked(p, h, s, Setpoint(u, yaw, tuple(limited)), moving)
        return self._keep_separation(p, h, s, u, yaw, limited, bounds, others)

    def _brake(self, u: np.ndarray, bounds, limited: list[str]) -> None:
        """Slow ``u`` (3,) in place so that ``u . n <= allowed`` at each bound; a few passes settle coupled ones."""
        for _ in range(3):
            changed = False
            for name, allowed, n in bounds:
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
        if self.scene is not None:
            # Coupled obstacle boundaries may not settle in a few passes: scale down to the tightest (each allowed >= 0).
            outward = np.array([float(u @ n) for _, _, n in bounds])
            allowed = np.array([a for _, a, _ in bounds])
            over = outward > allowed + 1e-12
            if over.any():
                u *= float(np.min(np.maximum(allowed[over], 0.0) / outward[over]))
                limited.extend(dict.fromkeys(b[0] for b, o in zip(bounds, over) if o and b[0] not in limited))

    def _return_inwards(self, outside, yaw: float, crowded=()) -> Setpoint:
        direction = -sum(n for _, _, n in outside) - sum(n for _, _, n, _ in crowded)
        norm = float(np.linalg.norm(direction))
        if norm < _EPS:
            return Setpoint(np.zeros(3), yaw, ("outside", "hover"))
        approach = max([0.0] + [-receding for _, _, _, receding in crowded])
        u = direction / norm * (self.limits.return_speed_m_s + approach)
        self._clip_speed(u)
        return Setpoint(u, yaw, ("outside",) + tuple(name for name, _, _ in outside) + (("separation",) if crowded else ()))

    # --- separation from the other team members ------------------------------------------------
    @staticmethod
    def _at(others, at_s) -> np.ndarray:
        """(K, S, 3): the members at offsets ``at_s`` (S,) s, straight between their common times, held outside."""
        q, t = others
        x = np.asarray(at_s, dtype=float)
        if t.size == 1:
            return np.broadcast_to(q, (q.shape[0], x.size, 3))
        idx = np.clip(np.searchsorted(t, x, side="right") - 1, 0, t.size - 2)
        w = np.clip((x - t[idx]) / (t[idx + 1] - t[idx]), 0.0, 1.0)[None, :, None]
        return (1.0 - w) * q[:, idx] + w * q[:, idx + 1]

    @staticmethod
    def _others(others_m, others_times_s):
        """(positions (K, T, 3) NED m, offsets (T,) s) or None for no members; ValueError when malformed."""
        if others_m is None:
            return None
        q = np.asarray(others_m, dtype=float)
        if q.ndim == 2:
            q = q[:, None, :]
        t = np.zeros(1) if others_times_s is None else np.asarray(others_times_s, dtype=float).reshape(-1)
        if q.ndim != 3 or q.shape[2] != 3 or q.shape[1] != t.size or t.size < 1:
            raise ValueError("envelope: others_m must be (K, T, 3) with others_times_s (T,)")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))) or np.any(np.diff(t) <= 0) or t[0] < 0:
            raise ValueError("envelope: others must be finite, their times increasing from >= 0")
        return None if q.shape[0] == 0 else (q, t)

    def _gaps(self, p, others):
        """Per member: (name, gap beyond min_separation_m now (m), unit normal towards it (3,),
        its velocity along that normal (m/s, positive: moving away from the drone))."""
        t = others[1]
        now = self._at(others, [0.0])[:, 0]
        span = min(float(t[-1]), self.limits.horizon_s)
        # The members' mean velocity over the horizon (zero for a member that holds).
        velocity = (self._at(others, [span])[:, 0] - now) / span if span > 0 else np.zeros_like(now)
        out = []
        for j in range(now.shape[0]):
            rel = now[j] - p
            d = float(np.linalg.norm(rel))
            n = rel / d if d > _EPS else np.array([1.0, 0.0, 0.0])
            out.append(("separation", d - self.limits.min_separation_m, n, float(velocity[j] @ n)))
        return out

    def _separation_margin(self, p, velocities, others) -> np.ndarray:
        """(V,) smallest distance minus min_separation_m over the horizon and the members, for each of
        ``velocities`` (V, 3) flown from ``p`` (the members straight between their given positions)."""
        t = others[1]
        lim = self.limits
        knots = np.unique(np.concatenate([[0.0, lim.horizon_s], t[(t > 0) & (t < lim.horizon_s)]]))
        members = self._at(others, knots)  # (K, S, 3)
        own = p + velocities[:, None, :] * knots[None, :, None]  # (V, S, 3)
        relative = own[:, None] - members[None]  # (V, K, S, 3)
        return path_min_distance(relative).min(axis=1) - lim.min_separation_m

    def _admissible(self, p, h, s, u, bounds) -> bool:
        """Within the speed limits, braked at every boundary of the envelope, and inside it after the horizon."""
        lim = self.limits
        speed_ok = (float(np.hypot(u[0], u[1])) <= lim.max_horizontal_speed_m_s + 1e-9
                    and -lim.max_climb_speed_m_s - 1e-9 <= u[2] <= lim.max_descent_speed_m_s + 1e-9)
        return (speed_ok and all(float(u @ n) <= allowed + 1e-9 for _, allowed, n in bounds)
                and self._predicted_inside(p, h, s, u))

    def _keep_separation(self, p, h, s, u, yaw, limited, bounds, others) -> Setpoint:
        """``u`` if it keeps every limit and the separation over the horizon; else the nearest admissible
        setpoint of a few slower and evasive ones that does; else the admissible one that keeps the most."""
        if not self._predicted_inside(p, h, s, u):  # as for one drone
            u, limited = np.zeros(3), limited + ["hover"]
        options = [u] + [a * u for a in (0.75, 0.5, 0.25)] + [np.zeros(3)]
        margin = float(self._separation_margin(p, u[None], others)[0])
        # Unchanged by the members, the setpoint is the single drone's; braked for them, it must still be admissible.
        if margin >= -_SEPARATION_TOLERANCE_M and ("separation" not in limited or self._admissible(p, h, s, u, bounds)):
            return Setpoint(u, yaw, tuple(limited))
        limited = [name for name in limited if name != "hover"]
        lim = self.limits
        now, far = self._at(others, [0.0, lim.horizon_s]).transpose(1, 0, 2)
        away = []
        for point in (now, far):
            rel = p - point  # (K, 3)
            norm = np.linalg.norm(rel, axis=1, keepdims=True)
            unit = np.where(norm > _EPS, rel / np.maximum(norm, _EPS), 0.0)
            away += list(unit) + [unit.sum(axis=0)]
        for direction in list(away):
            away.append(direction * np.array([1.0, 1.0, 0.0]))
        for direction in away:
            norm = float(np.linalg.norm(direction))
            if norm < _EPS:
                continue
            for speed in (lim.return_speed_m_s, 0.5 * lim.max_horizontal_speed_m_s, lim.max_horizontal_speed_m_s):
                v = direction / norm * speed
                self._clip_speed(v)
                self._brake(v, bounds, [])
                options.append(v)
        velocities = np.array(options)
        margins = self._separation_margin(p, velocities, others)
        admissible = np.array([self._admissible(p, h, s, v, bounds) for v in velocities])
        safe = admissible & (margins >= -_SEPARATION_TOLERANCE_M)
        if safe.any():
            pick = int(np.argmin(np.where(safe, np.linalg.norm(velocities - u, axis=1), np.inf)))
        else:  # hovering is always admissible from inside: the most distance among the admissible
            pick = int(np.argmax(np.where(admissible, margins, -np.inf)))
        v = velocities[pick]
        names = tuple(limited) + (() if "separation" in limited else ("separation",)) + (("hover",) if not np.any(v) else ())
        return Setpoint(v, yaw, names)

    def _leave_separation(self, crowded, bounds, yaw: float) -> Setpoint:
        """From inside members' spheres (and inside the envelope): away from them, braked before the boundaries."""
        direction = -sum(n for _, _, n, _ in crowded)
        norm = float(np.linalg.norm(direction))
        if norm < _EPS:
            return Setpoint(np.zeros(3), yaw, ("separation", "hover"))
        approach = max([0.0] + [-receding for _, _, _, receding in crowded])
        u = direction / norm * (self.limits.return_speed_m_s + approach)
        limited = ["separation"]
        self._clip_speed(u)
        self._brake(u, bounds, limited)
        return Setpoint(u, yaw, tuple(limited))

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

    def _predicted_inside(self, p, h, s, u, moving=None) -> bool:
        future = p + u * self.limits.horizon_s
        return all(dist >= -1e-9 for _, dist, _ in self._constraints(future, h, s)) and self._path_clear(p, u, moving)

    def _slower_clear(self, p, h, s, u, moving=None):
        """With a scene, the fastest of 3/4, 1/2 and 1/4 of ``u`` that stays inside with a clear path; else None."""
        if self.scene is None:
            return None
        for a in (0.75, 0.5, 0.25):
            if self._predicted_inside(p, h, s, a * u, moving):
                return a * u
        return None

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
