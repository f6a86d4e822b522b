"""Several vehicles filming one subject: their homes in one world frame, their key prefixes, their worlds.

The world frame is drone 1's today: NED with the origin at drone 1's home, the subject at
``sim.subject_position_m`` from it. Drone k's home is on the circle around the subject through
drone 1's home, the N homes evenly spaced (drone 1 where it always was), so N = 1 is exactly
the single-drone world. Each vehicle reports its position in its own local NED frame with the
origin at its home, as a PX4 does (its EKF origin is where it started); the bridge films it from
``home + local`` and publishes drone k's messages in drone k's local frame, which is what a
detector on that drone would know and what its daemon flies in: its ``World`` is the one world
with the subject shifted by ``-home``. The team frame is the local frame plus the home offset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from core.messages import Keys
from sim_bridge.world import World, WorldError

MAX_DRONES = 9
"""At most this many vehicles in one simulation (PX4's px4-sih instances 0-9 bound it at 10)."""


@dataclass(frozen=True)
class Member:
    """One simulated drone: its number ``index`` (1-based), key ``prefix`` and ``home_ned_m`` (3,) in the world frame, m."""

    index: int
    prefix: str
    home_ned_m: tuple[float, float, float]

    @property
    def id(self) -> str:
        """The drone's team id, the last chunk of its prefix (``drone2``)."""
        return self.prefix.rpartition("/")[2]

    @property
    def system_id(self) -> int:
        """Its MAVLink system id (PX4's multi-instance scheme: instance k - 1, system id k)."""
        return self.index


def check_drones(n) -> int:
    """``n`` as a number of drones, or WorldError naming ``--drones``."""
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_DRONES:
        raise WorldError(f"--drones: must be an integer in [1, {MAX_DRONES}], got {n!r}")
    return n


def member_homes(n: int, subject_position_m=(7.0, 0.0)) -> list[tuple[float, float, float]]:
    """N homes (NED m, on the ground) evenly on the circle around the subject through the world origin, drone 1 at the origin."""
    check_drones(n)
    sn, se = (float(v) for v in subject_position_m)
    radius = math.hypot(sn, se)
    if n > 1 and radius < 1.0:
        raise WorldError(f"sim.subject_position_m: {n} drones need the subject at least 1 m from home, got {radius:.2f} m")
    first = math.atan2(-se, -sn)
    homes = [(0.0, 0.0, 0.0)]
    for k in range(1, n):
        a = first + 2.0 * math.pi * k / n
        homes.append((round(sn + radius * math.cos(a), 6), round(se + radius * math.sin(a), 6), 0.0))
    return homes


def team_members(n: int, prefix: str = "activemocap/drone1", subject_position_m=(7.0, 0.0)) -> list[Member]:
    """The N drones: with one, ``prefix`` as it is; with more, ``{root}/drone1`` ... ``{root}/droneN`` under its root."""
    homes = member_homes(n, subject_position_m)
    if n == 1:
        return [Member(1, Keys(prefix).prefix, homes[0])]
    return [Member(k + 1, Keys(prefix).member(f"drone{k + 1}").prefix, homes[k]) for k in range(n)]


def member_world(world: World, home_ned_m, seed: int) -> World:
    """``world`` as seen in the local frame of a vehicle whose home is ``home_ned_m``: the subject and the obstacles
    shifted by ``-home``; its own observation noise drawn from ``seed`` (each camera's noise is its own)."""
    home = np.asarray(home_ned_m, dtype=float)
    if home.shape != (3,) or not np.all(np.isfinite(home)):
        raise WorldError(f"home_ned_m: must be 3 finite numbers, got {home_ned_m!r}")
    clip = world.clip if not np.any(home) else replace(world.clip, joints_m=world.clip.joints_m - home)
    return World(clip, still_s=world.still_s, intrinsics=world.intrinsics, noise=world.noise, gimbal=world.gimbal,
                 fixed_pitch_rad=world.fixed_pitch_rad, camera_offset_body_m=world.camera_offset_body_m, seed=seed,
                 source=world.source, scene=None if world.scene is None else world.scene.shifted(-home),
                 body_radius_m=world.body_radius_m)


def member_vehicle_config(home_ned_m, base=None):
    """The emulator's :class:`~sim_bridge.emulator.vehicle.VehicleConfig` for a vehicle booting at ``home_ned_m``
    of the world: its local origin there (as PX4's EKF origin), its geodetic origin that point of the world,
    so all the vehicles' GPS positions agree."""
    from sim_bridge.emulator.vehicle import VehicleConfig

    base = base or VehicleConfig()
    n, e, d = (float(v) for v in home_ned_m)
    if not (n or e or d):
        return base
    earth_m = 6_378_137.0
    lat = base.origin_lat_deg + math.degrees(n / earth_m)
    lon = base.origin_lon_deg + math.degrees(e / (earth_m * math.cos(math.radians(base.origin_lat_deg))))
    return replace(base, origin_lat_deg=lat, origin_lon_deg=lon, origin_alt_m=base.origin_alt_m - d)


def member_seed(seed: int, index: int) -> int:
    """Drone ``index``'s noise seed: drone 1 keeps ``seed`` (the single-drone world), the others their own."""
    return int(seed) + 1000 * (int(index) - 1)


__all__ = ["MAX_DRONES", "Member", "check_drones", "member_homes", "team_members", "member_world", "member_vehicle_config", "member_seed"]
