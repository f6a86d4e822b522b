"""The daemon's settings as frozen dataclasses, read once from the ``[daemon]``, ``[vehicle]``, ``[mission]``,
``[safety]``, ``[failsafe]``, ``[team]`` (and ``[camera]``, ``[zenoh]``) config tables. Units are in the names."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from config import Config, ConfigError
from core.camera import Intrinsics
from core.messages import Keys, member_id_problem
from core.scene import Scene, SceneError, scene_from_config
from service.daemon.envelope import EnvelopeLimits
from service.daemon.failsafe import FailsafeLimits
from service.fusion.calibration import CalibrationChecks


@dataclass(frozen=True)
class VehicleSettings:
    connection_url: str = "udpin://0.0.0.0:14540"
    connect_timeout_s: float = 10.0
    armable_timeout_s: float = 30.0
    command_timeout_s: float = 10.0
    reconnect_interval_s: float = 1.0
    history_s: float = 5.0
    max_pose_gap_s: float = 0.3
    gimbal: str = "auto"


@dataclass(frozen=True)
class MissionSettings:
    takeoff_altitude_m: float = 2.0
    takeoff_timeout_s: float = 30.0
    subject_position_m: tuple[float, float] = (7.0, 0.0)
    start_radius_m: float = 7.0
    start_bearing_rad: float = 3.14159
    start_altitude_m: float = 2.0
    start_tolerance_m: float = 0.7
    start_timeout_s: float = 30.0
    approach_speed_m_s: float = 1.5
    calibration: str = "orbit"
    calibration_file: str = ""
    calibration_duration_s: float = 20.0
    calibration_speed_m_s: float = 1.5
    calibration_min_frames: int = 8
    calibration_attempts: int = 2
    capture_frames: int = 120
    top_speed_m_s: float = 4.0
    finish_action: str = "land"
    min_confident_joints: int = 6


@dataclass(frozen=True)
class LoopSettings:
    frame_rate_hz: float = 5.0
    setpoint_rate_hz: float = 20.0
    plan_hover_s: float = 1.0
    plan_action_s: float = 5.0
    offboard_loss_fraction: float = 0.25
    policy: str = "active"
    detector: str = "none"
    flight_log_dir: str = "flightlogs"
    frames_dir: str = ""
    flightmodel_params: str = ""
    online_refit: bool = True
    refit_interval_s: float = 5.0
    refit_window_steps: int = 100
    refit_holdout_steps: int = 15
    health_interval_s: float = 1.0
    seed: int = 0
    worker_niceness: int = 0
    record_mcap: bool = False


@dataclass(frozen=True)
class ZenohSettings:
    key_prefix: str = "activemocap/drone1"
    mode: str = "peer"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    listen: tuple[str, ...] = ()
    gossip: bool = True
    config_file: str = ""


MAX_TEAM_MEMBERS = 16
"""Most drones in one team (5 is the largest team the issue asks to work; the decision cost grows with each)."""


TEAM_MODES = ("coordinated", "fusion", "independent")
"""What a member uses the others' messages for, besides keeping the separation (always): "coordinated" their
observations in its fusion and their plans in its decision; "fusion" their observations only (a fixed
formation); "independent" neither (each one the single-drone daemon)."""


@dataclass(frozen=True)
class TeamSettings:
    """Config ``[team]``: the drones filming one subject together. ``members`` empty: a single drone, as before.

    ``members`` (the team's drone ids, this one's ``id`` among them), ``subject_id``, ``min_separation_m``
    (m, from every other member), ``plan_stale_s`` (s: an older plan means the member holds its position),
    ``member_timeout_s`` (s: nothing heard for this, the member has dropped out), ``max_slot_offset_s``
    (s: an observation further from its frame slot is rejected by the multi-view fusion), ``home_ned_m``
    (3,) m: this drone's home, the origin of its PX4 local NED frame, in the team's shared NED frame;
    ``mode``: what the others' messages are used for besides the separation (:data:`TEAM_MODES`).
    """

    members: tuple[str, ...] = ()
    id: str = "drone1"
    subject_id: str = "subject1"
    min_separation_m: float = 3.0
    plan_stale_s: float = 1.0
    member_timeout_s: float = 3.0
    max_slot_offset_s: float = 0.05
    home_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mode: str = "coordinated"

    def __post_init__(self) -> None:
        home = self.home_ned_m
        if isinstance(home, (str, bytes)) or not isinstance(home, (list, tuple)) or len(home) != 3 or any(
                isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in home):
            raise ValueError(f"team.home_ned_m: expected [north, east, down] finite metres, got {home!r}")
        object.__setattr__(self, "home_ned_m", tuple(float(x) for x in home))
        if self.mode not in TEAM_MODES:
            raise ValueError(f"team.mode: {self.mode!r} is not one of {', '.join(TEAM_MODES)}")
        if isinstance(self.members, str) or not isinstance(self.members, (list, tuple)):
            raise ValueError(f"team.members: expected a list of drone ids, got {type(self.members).__name__}")
        members = tuple(self.members)
        for i, name in enumerate(members):
            problem = member_id_problem(name)
            if problem:
                raise ValueError(f"team.members[{i}]: {problem}")
        seen = set()
        for name in members:
            if name in seen:
                raise ValueError(f"team.members: duplicate id {name!r}")
            seen.add(name)
        if len(members) > MAX_TEAM_MEMBERS:
            raise ValueError(f"team.members: {len(members)} drones, at most {MAX_TEAM_MEMBERS}")
        for key in ("id", "subject_id"):
            problem = member_id_problem(getattr(self, key))
            if problem:
                raise ValueError(f"team.{key}: {problem}")
        if members and self.id not in members:
            raise ValueError(f"team.id: {self.id!r} is not one of team.members {list(members)}")
        for key in ("min_separation_m", "plan_stale_s", "member_timeout_s", "max_slot_offset_s"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"team.{key}: must be a positive number, got {value!r}")
            object.__setattr__(self, key, float(value))
        if self.member_timeout_s < self.plan_stale_s:
            raise ValueError(f"team.member_timeout_s = {self.member_timeout_s} must be at least team.plan_stale_s = "
                             f"{self.plan_stale_s} (a plan goes stale before its member drops out)")
        object.__setattr__(self, "members", members)

    @classmethod
    def from_config(cls, section: dict) -> "TeamSettings":
        """From the ``[team]`` table (the argument > config > default precedence is the loader's: config.load overrides)."""
        out = {**section, "members": tuple(section["members"])}
        if "home_ned_m" in section:
            out["home_ned_m"] = tuple(section["home_ned_m"])
        return cls(**out)

    @property
    def shares_views(self) -> bool:
        """The others' observations go into this drone's fusion."""
        return self.enabled and self.mode in ("coordinated", "fusion")

    @property
    def plans_together(self) -> bool:
        """The others' plans go into this drone's decision (sequential best response)."""
        return self.enabled and self.mode == "coordinated"

    @property
    def enabled(self) -> bool:
        """A team is configured (else the daemon is the single drone it always was)."""
        return bool(self.members)

    @property
    def others(self) -> tuple[str, ...]:
        """The other members' ids, in the team's order."""
        return tuple(m for m in self.members if m != self.id)

    def member_keys(self, own: Keys) -> dict[str, Keys]:
        """Each other member's keys, under the root of this drone's own prefix (``activemocap/<id>``)."""
        return {m: own.member(m) for m in self.others}


_NETWORK_SCHEMES = ("udpin", "udpout", "udp", "tcpin", "tcpout", "tcp")
_SERIAL_SCHEMES = ("serial", "serial_flowcontrol")


def connection_url_problem(url: str) -> str:
    """What is wrong with a MAVSDK connection URL ("" when nothing): checked at start, before MAVSDK
    spends its connect timeout on an address it can never use."""
    scheme, sep, rest = url.partition("://")
    if not sep or scheme not in _NETWORK_SCHEMES + _SERIAL_SCHEMES:
        return (f"expected SCHEME://ADDRESS with SCHEME one of {', '.join(_NETWORK_SCHEMES + _SERIAL_SCHEMES)} "
                "(e.g. udpin://0.0.0.0:14540, serial:///dev/ttyACM0:921600)")
    host, colon, port = rest.rpartition(":")
    if scheme in _SERIAL_SCHEMES:
        device = host if colon and port.isdigit() else rest
        return "" if device.startswith("/") else "expected a device path such as serial:///dev/ttyACM0:921600"
    if not colon or not host or not port.isdigit() or not 0 < int(port) < 65536:
        return f"expected {scheme}://HOST:PORT with PORT in 1-65535 (e.g. {scheme}://127.0.0.1:14540)"
    return ""


def _default_calibration_checks() -> CalibrationChecks:
    from config import defaults

    return CalibrationChecks.from_config(defaults()["calibration"])


@dataclass(frozen=True)
class DaemonSettings:
    """Everything the daemon reads from the config, checked for consistency across sections."""

    loop: LoopSettings = field(default_factory=LoopSettings)
    vehicle: VehicleSettings = field(default_factory=VehicleSettings)
    mission: MissionSettings = field(default_factory=MissionSettings)
    safety: EnvelopeLimits = field(default_factory=EnvelopeLimits)
    failsafe: FailsafeLimits = field(default_factory=FailsafeLimits)
    stop_action: str = "land"
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    intrinsics: Intrinsics = field(default_factory=Intrinsics)
    gimbal_pitch_rad: float = -0.1
    gimbal_pitch_limits_rad: tuple[float, float] = (-1.5708, 0.5236)
    """The gimbal's pitch range (config ``camera.gimbal_pitch_limits_rad``), radians: min, max."""
    camera_offset_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    calibration_checks: CalibrationChecks = field(default_factory=_default_calibration_checks)
    team: TeamSettings = field(default_factory=TeamSettings)
    scene: Scene = field(default_factory=Scene)
    """The obstacles of the place (config ``[scene]``): the envelope and the candidates keep ``safety.obstacle_margin_m`` from them."""
    source: str = "<defaults>"

    @classmethod
    def from_config(cls, cfg: Config) -> "DaemonSettings":
        """From a loaded :class:`config.Config`; ConfigError naming the keys when sections disagree."""
        d, v, m, s, f = (cfg.section(name) for name in ("daemon", "vehicle", "mission", "safety", "failsafe"))
        z = cfg.section("zenoh")
        cam = cfg.section("camera")
        stop_action = f.pop("stop_action")
        try:
            scene = scene_from_config(cfg)
        except SceneError as exc:
            raise ConfigError(str(exc)) from None
        body_m = float(cfg.get_key("scene.body_radius_m")) if "scene" in cfg else 0.0
        if not scene.empty and not float(s["obstacle_margin_m"]) > body_m:
            raise ConfigError(f"{cfg.source}: config key 'safety.obstacle_margin_m' = {s['obstacle_margin_m']} must exceed "
                              f"scene.body_radius_m = {body_m} with obstacles in [scene] (the vehicle would touch them)")
        try:
            team = TeamSettings.from_config(cfg.section("team"))
            out = cls(
                loop=LoopSettings(**d),
                vehicle=VehicleSettings(**v),
                mission=MissionSettings(**{**m, "subject_position_m": tuple(m["subject_position_m"])}),
                safety=EnvelopeLimits(**{k: float(x) for k, x in s.items()}, min_separation_m=team.min_separation_m),
                failsafe=FailsafeLimits(plan_hover_s=d["plan_hover_s"], plan_action_s=d["plan_action_s"], **f),
                stop_action=stop_action,
                zenoh=ZenohSettings(key_prefix=z["key_prefix"], mode=z["mode"], connect=tuple(z["connect"]),
                                    listen=tuple(z["listen"]), gossip=bool(z["gossip"]),
                                    config_file=z["config_file"]),
                intrinsics=Intrinsics.from_config(cam),
                gimbal_pitch_rad=float(cam["gimbal_pitch_rad"]),
                gimbal_pitch_limits_rad=tuple(float(x) for x in cam["gimbal_pitch_limits_rad"]),
                camera_offset_body_m=tuple(float(x) for x in cam["offset_body_m"]),
                calibration_checks=CalibrationChecks.from_config(cfg.section("calibration")),
                team=team,
                scene=scene,
                source=cfg.source,
            )
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{cfg.source}: {exc}") from None
        out._check()
        return out

    def _check(self) -> None:
        src, m, s, loop = self.source, self.mission, self.safety, self.loop
        if self.zenoh.config_file:
            from core.zenoh_io import ZenohError, load_config_file

            try:
                load_config_file(self.zenoh.config_file)
            except ZenohError as exc:
                raise ConfigError(f"{src}: {exc}") from None
        problem = connection_url_problem(self.vehicle.connection_url)
        if problem:
            raise ConfigError(f"{src}: config key 'vehicle.connection_url' = {self.vehicle.connection_url!r}: {problem}")
        if len(m.subject_position_m) != 2:
            raise ConfigError(f"{src}: config key 'mission.subject_position_m' must be [north, east]")
        if len(self.camera_offset_body_m) != 3:
            raise ConfigError(f"{src}: config key 'camera.offset_body_m' must have 3 values")
        limits = self.gimbal_pitch_limits_rad
        if len(limits) != 2 or not all(math.isfinite(x) for x in limits) or not limits[0] < limits[1]:
            raise ConfigError(f"{src}: config key 'camera.gimbal_pitch_limits_rad' = {list(limits)} must be "
                              f"[min, max] radians with min < max")
        for key, alt in (("mission.takeoff_altitude_m", m.takeoff_altitude_m), ("mission.start_altitude_m", m.start_altitude_m)):
            if not s.min_altitude_m <= alt <= s.ceiling_m:
                raise ConfigError(f"{src}: config key '{key}' = {alt} lies outside the safety altitude band "
                                  f"[{s.min_altitude_m}, {s.ceiling_m}] (safety.min_altitude_m / max_altitude_m)")
        if not s.min_subject_distance_m < m.start_radius_m < s.max_subject_distance_m:
            raise ConfigError(f"{src}: config key 'mission.start_radius_m' = {m.start_radius_m} must lie between "
                              f"safety.min_subject_distance_m = {s.min_subject_distance_m} and "
                              f"safety.max_subject_distance_m = {s.max_subject_distance_m}")
        if m.top_speed_m_s > s.max_horizontal_speed_m_s + 1e-9:
            raise ConfigError(f"{src}: config key 'mission.top_speed_m_s' = {m.top_speed_m_s} exceeds "
                              f"safety.max_horizontal_speed_m_s = {s.max_horizontal_speed_m_s}")
        if loop.plan_hover_s <= 1.0 / loop.frame_rate_hz:
            raise ConfigError(f"{src}: config key 'daemon.plan_hover_s' = {loop.plan_hover_s} must exceed one frame "
                              f"period (1 / daemon.frame_rate_hz = {1.0 / loop.frame_rate_hz:.3f} s)")
        self._check_team()
        if loop.refit_holdout_steps >= loop.refit_window_steps:
            raise ConfigError(f"{src}: config key 'daemon.refit_holdout_steps' must be below daemon.refit_window_steps")
        if m.calibration == "load" and not m.calibration_file:
            raise ConfigError(f"{src}: config key 'mission.calibration_file' is required when mission.calibration = 'load'")
        if m.calibration == "load" and not Path(m.calibration_file).is_file():
            raise ConfigError(f"{src}: config key 'mission.calibration_file': {m.calibration_file} not found")
        if loop.flightmodel_params and not Path(loop.flightmodel_params).is_file():
            raise ConfigError(f"{src}: config key 'daemon.flightmodel_params': {loop.flightmodel_params} not found")
        if loop.flightmodel_params:
            from flightmodel.params import FlightModelParamsError, check_params_file

            try:
                check_params_file(loop.flightmodel_params)
            except FlightModelParamsError as exc:
                raise ConfigError(f"{src}: config key 'daemon.flightmodel_params': {exc}") from None

    @property
    def team_keys(self) -> dict[str, Keys]:
        """The other team members' keys (empty for a single drone)."""
        return self.team.member_keys(Keys(self.zenoh.key_prefix))

    def _check_team(self) -> None:
        src, team, loop = self.source, self.team, self.loop
        if not team.enabled:
            return
        own = Keys(self.zenoh.key_prefix)
        if own.prefix.rpartition("/")[2] != team.id:
            raise ConfigError(f"{src}: config key 'team.id' = {team.id!r} must be the last chunk of zenoh.key_prefix = "
                              f"{own.prefix!r} (each member publishes under its own {{root}}/{{id}})")
        if team.plan_stale_s <= 1.0 / loop.frame_rate_hz:
            raise ConfigError(f"{src}: config key 'team.plan_stale_s' = {team.plan_stale_s} must exceed one frame period "
                              f"(1 / daemon.frame_rate_hz = {1.0 / loop.frame_rate_hz:.3f} s): members plan at most once a frame")
        if team.member_timeout_s <= loop.health_interval_s:
            raise ConfigError(f"{src}: config key 'team.member_timeout_s' = {team.member_timeout_s} must exceed "
                              f"daemon.health_interval_s = {loop.health_interval_s} (a member's vehicle state comes that often)")
