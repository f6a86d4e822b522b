"""The flight experiment with a team: N drones film one subject, each flown by its own real daemon, in lockstep.

One world and one subject; N in-process PX4 emulators, each in its own local NED frame with its
home at its start viewpoint's foot (member 0's home is the single drone's: the geometry of
member 0 is today's experiment); N :class:`~service.daemon.app.Daemon`s on one lockstep clock
(:func:`activemocap.lockstep.make_team_episode`), their ports joined by an in-memory bus keyed as
over Zenoh. The subject stands until every member is capturing, then moves.

Team policies (:data:`TEAM_POLICIES`), each member's ``daemon.policy`` and ``team.mode``:

* ``formation-opposite``: the members spread evenly round the subject (two: opposite each other),
  each orbiting clockwise at constant speed (``rotation-cw``); team fusion (``team.mode = "fusion"``).
* ``formation-90``: the same, 90 degrees apart.
* ``independent``: spread evenly, each member the single-drone active policy with no team
  information in fusion or planning (``team.mode = "independent"``: only the separation).
* ``coordinated``: spread evenly, team fusion and coordinated planning (``team.mode = "coordinated"``).

Separation: ``min_separation_m`` is the smallest true distance between two members both in the
air with both daemons running at any frame of the capture (what the envelope keeps),
``min_distance_m`` the smallest at any frame, a member whose daemon finished (holding in the air
or landed: it has dropped out of the others' view) counted.

Metric: each member's middle-frame MPJPE of its own fused windows (the single drone's metric,
:func:`activemocap.experiments.flight.middle_frame_errors`), and the team's error is the mean over
the members of each member's episode mean.
"""

from __future__ import annotations

import asyncio
import math
import tempfile
import time

import numpy as np

from core.skeleton import PELVIS

TEAM_POLICIES = ("formation-opposite", "formation-90", "independent", "coordinated")
"""The team policies of ``eval flight --drones N`` (N >= 2)."""

_LAYOUT = {
    "formation-opposite": ("rotation-cw", "fusion", None),
    "formation-90": ("rotation-cw", "fusion", math.pi / 2),
    "independent": ("active", "independent", None),
    "coordinated": ("active", "coordinated", None),
}
"""Team policy -> (each member's daemon.policy, team.mode, bearing step between members: None = evenly spread)."""


def member_ids(drones: int) -> tuple[str, ...]:
    return tuple(f"drone{i + 1}" for i in range(int(drones)))


def start_bearings_rad(policy: str, drones: int, first_rad: float) -> np.ndarray:
    """(N,) bearings subject -> each member's start viewpoint, in [-pi, pi): member 0 at ``first_rad`` (the single drone's)."""
    step = _LAYOUT[policy][2]
    step = 2.0 * math.pi / drones if step is None else step
    return np.mod(float(first_rad) + step * np.arange(int(drones)) + math.pi, 2.0 * math.pi) - math.pi


class _MemberOutputs:
    """A member's in-memory output port on the team bus that also reports when the member starts capturing."""

    def __init__(self, i: int, bus, keys, on_capturing) -> None:
        from service.daemon.io import MemoryOutputs

        self._out = MemoryOutputs(keep=10, bus=bus, keys=keys)
        self._i = i
        self._on_capturing = on_capturing

    def publish(self, kind: str, msg) -> None:
        if kind == "mission" and getattr(msg, "state", "") == "capturing":
            self._on_capturing(self._i)
        self._out.publish(kind, msg)

    def counters(self) -> dict[str, int]:
        return self._out.counters()

    def close(self) -> None:
        self._out.close()


def check_no_scene(cfg) -> None:
    """FlightExperimentError when ``cfg`` has obstacles: a team's world films and crashes in an open field only
    (each member's scene would have to move into its own local frame; docs/scene.md)."""
    from activemocap.experiments.flight import FlightExperimentError
    from core.scene import scene_from_config

    if not scene_from_config(cfg).empty:
        raise FlightExperimentError("--scene / [scene]: team episodes among obstacles are not supported yet; "
                                    "fly the scene with single drones (--drones 1)")


def run_team_episode(motion: str, policy_name: str, seed: int, drones: int, exp, cfg=None):
    """One team episode (``drones`` >= 2 members, ``policy_name`` in :data:`TEAM_POLICIES`) -> an EpisodeResult."""
    import config as config_mod

    cfg = cfg if cfg is not None else config_mod.load()
    check_no_scene(cfg)
    return asyncio.run(_run_team_episode(motion, policy_name, int(seed), int(drones), exp, cfg))


async def _run_team_episode(motion: str, policy_name: str, seed: int, drones: int, exp, user_cfg):
    from activemocap.experiments.flight import (
        EpisodeResult, FlightExperimentError, _DeferredClip, episode_clip_and_config, middle_frame_errors,
        motion_label)
    from activemocap.lockstep import make_team_episode, run_team_episode as drive, team_member_config
    from core.camera import Intrinsics
    from service.daemon.settings import DaemonSettings
    from sim_bridge.observe import ObservationNoise
    from sim_bridge.world import World

    wall0 = time.perf_counter()
    if policy_name not in TEAM_POLICIES:
        raise FlightExperimentError(f"--policies: {policy_name!r} is not a team policy ({', '.join(TEAM_POLICIES)})")
    if drones < 2:
        raise FlightExperimentError(f"--drones: a team policy needs at least 2 drones, got {drones}")
    member_policy, mode, _ = _LAYOUT[policy_name]
    ids = member_ids(drones)
    with tempfile.TemporaryDirectory(prefix="activemocap-team-flight-") as tmp:
        subject_ne = np.array(user_cfg.get_key("mission.subject_position_m"), dtype=float)
        clip, base = episode_clip_and_config(motion, user_cfg, exp, member_policy, seed, tmp)
        first_settings = DaemonSettings.from_config(base)
        bearings = start_bearings_rad(policy_name, drones, first_settings.mission.start_bearing_rad)
        radius = first_settings.mission.start_radius_m
        homes = [(subject_ne[0] + radius * math.cos(b), subject_ne[1] + radius * math.sin(b), 0.0) for b in bearings]
        homes[0] = (0.0, 0.0, 0.0) if np.allclose(homes[0][:2], 0.0, atol=1e-3) else homes[0]
        cfgs = [team_member_config(base, ids, i, home_ned_m=homes[i], start_bearing_rad=float(bearings[i]),
                                   subject_ne_m=subject_ne, mode=mode).with_overrides({"daemon.seed": seed + 1000 * i},
                                                                                       source="team member seed")
                for i in range(drones)]
        settings = DaemonSettings.from_config(cfgs[0])
        deferred = _DeferredClip(clip)
        world = World(deferred, still_s=0.0, intrinsics=Intrinsics.from_config(base.section("camera")),
                      noise=ObservationNoise.from_config(base.section("observation")), gimbal="fixed",
                      fixed_pitch_rad=settings.gimbal_pitch_rad, camera_offset_body_m=settings.camera_offset_body_m,
                      seed=seed, source="flight_experiment")
        capturing: set[int] = set()
        tracks: list[list[np.ndarray]] = [[] for _ in range(drones)]
        pelvis_track: list[np.ndarray] = []
        gaps: list[float] = []
        gaps_any: list[float] = []
        holder: dict = {}

        def on_capturing(i: int) -> None:
            capturing.add(i)
            if len(capturing) == drones:
                deferred.start(holder["episode"].clock.now_s())

        def on_capture(i: int, capture) -> None:
            if deferred.started_at_s is None:
                return
            tracks[i].append(np.asarray(capture.vehicle.position_m, dtype=float))
            if i == 0:
                pelvis_track.append(np.asarray(capture.joints_m[PELVIS], dtype=float))
            if i == drones - 1:
                sim = holder["episode"].sim
                at = np.array([sim.world_position_m(j) for j in range(drones)])
                flying = np.array([int(v.snapshot().landed_state) in (2, 3, 4) for v in sim.vehicles])
                pairs = np.triu_indices(drones, 1)
                d = np.linalg.norm(at[:, None] - at[None], axis=-1)[pairs]
                running = np.array([not d.mission.finished for d in holder["episode"].daemons])
                both = flying[pairs[0]] & flying[pairs[1]] & running[pairs[0]] & running[pairs[1]]
                gaps.append(float(d[both].min()) if both.any() else math.inf)
                gaps_any.append(float(d.min()))

        physics_dt_s = float(base.get_key("sim.lockstep_physics_dt_s"))
        episode = make_team_episode(
            cfgs, world, rate_hz=exp.rate_hz, physics_dt_s=physics_dt_s, seed=seed, on_capture=on_capture, flight_log_dir=tmp,
            outputs=lambda i, bus, keys: _MemberOutputs(i, bus, keys, on_capturing))
        holder["episode"] = episode
        try:
            results = await drive(episode, exp.max_episode_s)
        except Exception as exc:  # noqa: BLE001 - name the episode
            raise FlightExperimentError(f"episode {motion}/{policy_name}/{drones} drones/seed {seed}: {exc}") from exc
        finally:
            for inputs in episode.inputs:
                inputs.close()

    # Each member fuses in its own local frame: its truth is the world's shifted by its home.
    member_errors = [middle_frame_errors(d.decisions, {k: j - np.asarray(h) for k, (_, j) in episode.truth.items()},
                                         exp.rate_hz, exp.past_frames) for d, h in zip(episode.daemons, homes)]
    if any(e.size == 0 for e in member_errors):
        raise FlightExperimentError(
            f"episode {motion_label(motion)}/{policy_name}/{drones} drones/seed {seed}: a member evaluated no full window "
            f"(outcomes {[r.outcome for r in results]})")
    means = [float(e.mean()) for e in member_errors]
    lead = episode.daemons[0]
    chosen = tuple(d.candidate_names[d.chosen_index] if d.chosen_index >= 0 else "" for d in lead.decisions)
    counters = {f"{m}.{k}": v for m, r in zip(ids, results) for k, v in r.counters.items() if k.startswith(("team.", "frames."))}
    outcome = ",".join(sorted({str(r.outcome) for r in results}))
    return EpisodeResult(
        motion=motion_label(motion), policy=policy_name, seed=seed, mean_error_m=float(np.mean(means)),
        errors_m=np.concatenate(member_errors), frames_captured=int(min(r.frames_captured for r in results)),
        frames_evaluated=int(sum(e.size for e in member_errors)), outcome=outcome,
        drone_m=np.array(tracks[0]).reshape(-1, 3), pelvis_m=np.array(pelvis_track).reshape(-1, 3), chosen=chosen,
        sim_time_s=float(episode.sim.now_s), wall_time_s=time.perf_counter() - wall0, counters=counters,
        drones=drones, member_errors_m=tuple(means), min_separation_m=float(min(gaps)) if gaps else math.inf,
        min_distance_m=float(min(gaps_any)) if gaps_any else math.inf,
    )


__all__ = ["TEAM_POLICIES", "member_ids", "run_team_episode", "start_bearings_rad"]
