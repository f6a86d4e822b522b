"""Assemble and run the daemon: from a config to a :class:`~service.daemon.app.Daemon` in real time.

* :func:`pipeline_settings` / :func:`make_policy` / :func:`flight_params`: the capture pipeline's
  pieces from the config (``[fusion]``, ``[planning]``, ``[candidates]``, ``[daemon]``), each
  section's own defaults where it is absent.
* :func:`run_daemon`: ``activemocap run``: MAVSDK + Zenoh, SIGINT/SIGTERM -> stop into Hold or land.
* :func:`envelope_violations` / :func:`mean_joint_error`: how a finished flight did (the demo, the
  experiments and the tests score with them). The loopback demo is :mod:`activemocap.demo`.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import signal

import numpy as np

from config import Config, ConfigError
from service.daemon.app import Daemon, DaemonResult, StartupError
from service.daemon.capture import PipelineSettings
from service.daemon.clock import RealClock
from service.daemon.settings import DaemonSettings
from service.daemon.worker import InlinePlanner, ProcessPlanner

log = logging.getLogger("activemocap.daemon")


def _section(cfg: Config, name: str) -> dict | None:
    try:
        return cfg.section(name)
    except ConfigError:
        return None


def pipeline_settings(cfg: Config, settings: DaemonSettings) -> PipelineSettings:
    """Fusion, forecast, uncertainty and candidate settings from the config; the candidates kept inside the envelope."""
    from flightmodel.candidates import CandidateSettings
    from service.fusion.fuser import FuserSettings
    from service.planning.forecast import ForecastSettings
    from service.planning.uncertainty import DECISION_WEIGHTS, UncertaintySettings

    fuser = FuserSettings.from_config(cfg, settings.loop.frame_rate_hz) if _section(cfg, "fusion") else FuserSettings()
    if settings.team.shares_views:  # the other members' views fall into the window's slots within the team's tolerance
        fuser = dataclasses.replace(fuser, max_slot_offset_s=settings.team.max_slot_offset_s)
    planning = _section(cfg, "planning")
    weights = DECISION_WEIGHTS
    fusion = _section(cfg, "fusion")
    if fusion and "decision_weights" in fusion:
        from service.fusion.energy import EnergyWeights

        order = int(planning.get("decision_smoothness_order", DECISION_WEIGHTS.smoothness_order)) if planning else DECISION_WEIGHTS.smoothness_order
        weights = EnergyWeights.from_config(fusion["decision_weights"], fusion.get("normalisation", "mean"), order)
    contact_d_m = fuser.ground.ankle_d_m if fuser.ground.enabled else None
    uncertainty = (UncertaintySettings.from_config(planning, weights, contact_d_m) if planning
                   else UncertaintySettings(weights=weights, contact_d_m=contact_d_m))
    forecast = ForecastSettings.from_config(planning["forecast"]) if planning and "forecast" in planning else ForecastSettings()
    cand_section = _section(cfg, "candidates")
    cands = CandidateSettings.from_config(cand_section) if cand_section else CandidateSettings()
    s = settings.safety
    cands = dataclasses.replace(
        cands,
        radius_m=settings.mission.start_radius_m,
        min_altitude_m=max(cands.min_altitude_m, s.min_altitude_m),
        max_altitude_m=min(cands.max_altitude_m, s.ceiling_m),
        geofence_radius_m=min(cands.geofence_radius_m, s.geofence_radius_m),
        min_radius_m=min(max(cands.min_radius_m, s.min_subject_distance_m), cands.max_radius_m),
        max_radius_m=min(cands.max_radius_m, s.max_subject_distance_m),
        geofence_max_altitude_m=min(cands.geofence_max_altitude_m, s.geofence_ceiling_m),
    )
    if not settings.scene.empty and (planning or {}).get("occlusion_aware", True):
        uncertainty = dataclasses.replace(uncertainty, occluders=settings.scene)
    if (planning or {}).get("view_weights", False):
        from core.observation_model import DEFAULT_MODEL_FILE, load_observation_model

        model_file = (_section(cfg, "observation") or {}).get("model_file", DEFAULT_MODEL_FILE)
        uncertainty = dataclasses.replace(uncertainty, view_model=load_observation_model(model_file))
    return PipelineSettings(fuser=fuser, forecast=forecast, uncertainty=uncertainty, candidates=cands,
                            offset_body_m=settings.camera_offset_body_m, fixed_pitch_rad=settings.gimbal_pitch_rad,
                            gimbal_pitch_limits_rad=settings.gimbal_pitch_limits_rad,
                            clearance_horizon_s=float((planning or {}).get("clearance_horizon_s", 0.0)),
                            min_separation_m=settings.team.min_separation_m,
                            scene=None if settings.scene.empty else settings.scene,
                            obstacle_margin_m=settings.safety.obstacle_margin_m)


def make_policy(name: str, seed: int = 0, *, top_speed_m_s: float = 4.0, dt_s: float = 0.2, radius_m: float = 7.0):
    """The flight policy ``name``: active, random, rotation-cw, rotation-ccw or angle (:mod:`service.planning.policy`).

    Constant rotation steps by the bearing the drone covers at top speed in one control step.
    """
    from service.planning import policy as policies

    if name in ("rotation-cw", "rotation-ccw"):
        return policies.ConstantRotationPolicy(name.rpartition("-")[2], step_rad=top_speed_m_s * dt_s / radius_m)
    return policies.make_policy(name, seed=seed)


def flight_params(settings: DaemonSettings):
    from flightmodel.params import FlightModelParams, load_params

    path = settings.loop.flightmodel_params
    params = load_params(path) if path else FlightModelParams()
    if params.top_speed_m_s != settings.mission.top_speed_m_s:
        params = params.with_values(top_speed_m_s=settings.mission.top_speed_m_s)
    # The envelope clips every command before it leaves, so predict with the vertical limits it enforces
    # (a "down" candidate predicted at PX4's 1.5 m/s would really descend at the envelope's 1 m/s).
    s = settings.safety
    climb, descent = min(params.max_climb_m_s, s.max_climb_speed_m_s), min(params.max_descent_m_s, s.max_descent_speed_m_s)
    if (climb, descent) != (params.max_climb_m_s, params.max_descent_m_s):
        params = params.with_values(max_climb_m_s=climb, max_descent_m_s=descent)
    return params


def build_daemon(cfg: Config, settings: DaemonSettings, vehicle, clock, inputs, outputs, *, lockstep: bool = False,
                 policy=None, **kwargs) -> Daemon:
    """A daemon for this config over the given vehicle, clock and ports.

    ``lockstep``: the planner runs inline (time moves only in the clock's sleeps); otherwise in a
    worker process, warmed up while the vehicle arms and takes off. ``policy``: a policy object instead of ``daemon.policy``.
    """
    params = flight_params(settings)
    if policy is None:  # the policy decides once per control step of the flight model (capture.py, "Rates")
        policy = make_policy(settings.loop.policy, settings.loop.seed, top_speed_m_s=settings.mission.top_speed_m_s,
                             dt_s=params.dt_s, radius_m=settings.mission.start_radius_m)
    pipe = pipeline_settings(cfg, settings)
    if lockstep:
        planner = InlinePlanner(policy, params, pipe)
    else:
        planner = ProcessPlanner(policy, params, pipe, warm_up=True, niceness=settings.loop.worker_niceness)
    return Daemon(settings, vehicle, clock, inputs, outputs, planner=planner, flight_params=params, **kwargs)


async def run_async(cfg: Config, settings: DaemonSettings, *, flight_log_path=None, keep_decisions: bool = False,
                    install_signals: bool = True, on_daemon=None, policy=None, progress: bool = False) -> DaemonResult:
    """Run one flight in real time over MAVSDK and Zenoh until DONE (or a signal); StartupError on a failed start.

    ``progress``: report the mission state and the frames captured while it flies (:mod:`service.daemon.progress`:
    a bar where stderr is a terminal, else a log line every 10 s)."""
    from service.daemon.io import ZenohPorts
    from service.daemon.vehicle import MavsdkVehicle
    from core.zenoh_io import ZenohError

    clock = RealClock()
    v = settings.vehicle
    vehicle = MavsdkVehicle(v.connection_url, clock.now_s, v.history_s, v.command_timeout_s)
    team_keys = ()
    if settings.team.enabled:
        from service.daemon.teamlink import TeamLink

        team_keys = TeamLink(settings).keys
    try:
        ports = ZenohPorts.open(settings.zenoh, settings.loop.frames_dir, team_keys)
    except ZenohError as exc:
        raise StartupError(str(exc)) from None
    try:
        daemon = build_daemon(cfg, settings, vehicle, clock, ports, ports, flight_log_path=flight_log_path,
                              keep_decisions=keep_decisions, policy=policy, freeze_heap=True)
    except BaseException:
        ports.close()
        raise
    if on_daemon is not None:
        on_daemon(daemon)
    loop = asyncio.get_running_loop()
    installed = []
    if install_signals:
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, daemon.request_stop, f"signal {sig.name}")
                installed.append(sig)
            except (NotImplementedError, RuntimeError):
                pass
    ports.start()
    reporter = watcher = None
    if progress:
        from core.progress import Progress
        from service.daemon.progress import watch

        reporter = Progress(settings.mission.capture_frames)
        watcher = asyncio.create_task(watch(daemon, reporter), name="progress")
    try:
        return await daemon.run()
    finally:
        if watcher is not None:
            watcher.cancel()
            reporter.close()
        for sig in installed:
            loop.remove_signal_handler(sig)
        ports.close()
        await vehicle.close()
        daemon.planner.close()


def run_daemon(cfg: Config, settings: DaemonSettings, flight_log_path=None) -> DaemonResult:
    """``activemocap run``: returns the result; logs and returns an 'aborted' result on a failed start."""
    log.info("activemocap daemon starting (config %s, vehicle %s, zenoh %s)", settings.source,
             settings.vehicle.connection_url, ", ".join(settings.zenoh.connect) or "-")
    try:
        result = asyncio.run(run_async(cfg, settings, flight_log_path=flight_log_path, progress=True))
    except StartupError as exc:
        log.error("cannot start: %s", exc)
        return DaemonResult("aborted", 0, [], {}, error=str(exc))
    log.info("daemon stopped: outcome %s, %d frames captured", result.outcome, result.frames_captured)
    return result


def envelope_violations(daemon: Daemon, tolerance: float = 1e-6) -> int:
    """How many recorded setpoints break the envelope: speed limits, or leaving it within one horizon from inside."""
    env, lim = daemon.envelope, daemon.envelope.limits
    # The home the envelope used in flight: the vehicle link moves its home to where the vehicle
    # landed once it disarms, which would put a flight that ended far away outside its own geofence.
    home = daemon.takeoff_home_m
    if home is None and daemon.vehicle.state() is not None:
        home = daemon.vehicle.state().home_m
    bad = 0
    for sent in daemon.streamer.sent:
        v = sent.setpoint.velocity_ned_m_s
        if np.hypot(v[0], v[1]) > lim.max_horizontal_speed_m_s + tolerance or not (
                -lim.max_climb_speed_m_s - tolerance <= v[2] <= lim.max_descent_speed_m_s + tolerance):
            bad += 1
            continue
        st_home = sent.home_m if sent.home_m is not None else home  # the home the envelope used for this setpoint
        if st_home is None:
            continue
        if env.contains(sent.position_m, st_home, sent.subject_m) and not env.contains(
                sent.position_m + v * lim.horizon_s, st_home, sent.subject_m, tolerance_m=tolerance):
            bad += 1
    return bad


def mean_joint_error(decisions, truth: dict, frame: str = "middle") -> tuple[float | None, int]:
    """Mean per-joint position error (m) of the fused poses against the ground truth, and the frames counted.

    ``truth``: {frame_id: (timestamp_s, joints (15, 3))}. ``frame="middle"``: the paper's protocol, the
    middle frame of each decision's window (when it is an observed frame; else the current one);
    ``"current"``: the newest fused frame, the estimate the planner flies on. The frame, the
    match to the truth by time and the error are :mod:`core.accuracy`'s, with which ``activemocap sim``
    scores the daemon's published poses. ``decisions`` need only their ``fused`` window (``times_s``,
    ``poses_m``, ``current_index``)."""
    from core.accuracy import joint_error_m, middle_index, time_key

    if frame not in ("middle", "current"):
        raise ValueError(f"mean_joint_error: frame must be 'middle' or 'current', got {frame!r}")
    by_time = {time_key(t): joints for t, joints in truth.values()}  # every frame: no accumulator's capacity
    errors = []
    for d in decisions:
        fused = d.fused
        index = middle_index(len(fused.times_s), fused.current_index) if frame == "middle" else fused.current_index
        joints = by_time.get(time_key(fused.times_s[index]))
        if joints is not None:
            errors.append(joint_error_m(np.asarray(fused.poses_m)[index], joints))
    return (float(np.mean(errors)) if errors else None), len(errors)
