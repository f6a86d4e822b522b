"""``activemocap demo``: the loopback, a whole active capture in one command.

The vehicle emulator and the simulation bridge run in a child process on loopback ports
(:class:`~activemocap.loopback.SimProcess`); the real daemon (:func:`service.daemon.runner.run_async`)
flies against them in this process over real MAVSDK and real Zenoh; the fused poses are scored against
the bridge's ground truth.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import tempfile
from pathlib import Path

import numpy as np

from config import Config
from service.daemon.runner import envelope_violations, mean_joint_error, run_async
from service.daemon.settings import DaemonSettings


def register(subparsers) -> None:
    demo = subparsers.add_parser(
        "demo", help="fly a 120-frame active capture in the SITL loopback (emulator + bridge + daemon)",
        description="Start the vehicle emulator and the simulation bridge on loopback ports, run the daemon "
                    "against them (real MAVSDK, real Zenoh), capture frames of the default procedural motion "
                    "actively, land, and print the mean per-joint error against the bridge's ground truth, "
                    "the frames captured and the mission outcome.")
    demo.add_argument("--config", metavar="FILE", help="TOML config file over the built-in defaults")
    demo.add_argument("--motion", default=None, help="procedural motion or .amc/.bvh file (default sim.motion)")
    demo.add_argument("--frames", type=int, default=None, help="frames to capture (default mission.capture_frames)")
    demo.add_argument("--calibration-s", type=float, default=None, help="calibration orbit, seconds (default mission.calibration_duration_s)")
    demo.add_argument("--seed", type=int, default=None, help="seed of the motion and the noise (default sim.seed)")
    demo.add_argument("--scene", metavar="NAME|FILE", default=None,
                      help="fly among obstacles: a procedural place (park, street, grove, hedge) or a JSON/GeoJSON scene file "
                           "(config [scene], docs/scene.md); the simulator films and the daemon avoids the same ones")
    demo.add_argument("--observations", choices=("simulated", "detector"), default="simulated",
                      help="simulated: the bridge's simulated detections (the default); detector: the bridge renders the "
                           "human and the real detector node (its own environment, `make setup-detect`) makes the "
                           "daemon's observations from those frames")
    demo.add_argument("--drones", type=int, default=1, metavar="N",
                      help="N drones: N emulators, one bridge, one Zenoh router, N daemons in their own processes "
                           "(default 1: the one-drone demo)")
    demo.add_argument("--out", metavar="DIR",
                      help="folder for the flight's outputs: its flight log (and, with --drones N, each daemon's config, "
                           "log and result; with a bare --record, the recording) "
                           f"(default: a new {DEFAULT_OUT_ROOT}/<UTC time>/ in the current folder)")
    demo.add_argument("--json", metavar="FILE", help="also write the result as JSON ('-' for stdout)")
    demo.add_argument("--record", metavar="FILE.mcap", nargs="?", const="",
                      help="also record the flight (every Zenoh key, rendered frames) as MCAP for Foxglove or "
                           "`activemocap view`: into FILE.mcap, or without it into recording.mcap in the --out folder")
    demo.set_defaults(func=_demo)


DEFAULT_OUT_ROOT = "activemocap-demo"
"""Where ``demo`` puts a flight's outputs without ``--out``: a new ``<UTC time>`` folder under this, in the current folder."""


def default_out_dir(root: str | Path = DEFAULT_OUT_ROOT) -> Path:
    """A new folder name under ``root``: the UTC time to the second (``20261224T105946Z``), ``-2``, ``-3`` ... when taken."""
    from datetime import datetime, timezone

    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    path, k = Path(root) / stamp, 1
    while path.exists():
        k += 1
        path = Path(root) / f"{stamp}-{k}"
    return path


@contextlib.contextmanager
def output_folder(out):
    """The folder a flight writes into: ``out`` (created with its missing parents; those left empty by a flight that
    wrote nothing are removed again), or with ``out=None`` a temporary one, removed with everything in it."""
    if out is None:
        with tempfile.TemporaryDirectory(prefix="activemocap-demo-") as tmp:
            yield Path(tmp)
        return
    path = Path(out)
    created = [p for p in (path, *path.parents) if not p.exists()]
    path.mkdir(parents=True, exist_ok=True)
    try:
        yield path
    finally:
        for p in created:  # deepest first; stops at the first folder that holds something
            try:
                p.rmdir()
            except OSError:
                break


def _demo(args) -> int:
    from core.arguments import CliError, check_output_dir, check_output_file, check_seed

    check_seed("--seed", args.seed)
    check_output_file("--json", args.json)
    if args.out is not None:
        check_output_dir("--out", args.out)
    if args.record:
        check_output_file("--record", args.record)
    if args.frames is not None and args.frames < 1:
        raise CliError(f"--frames {args.frames}: must be >= 1")
    if args.scene is not None:
        from core.scene import SceneError, scene_option

        if args.drones != 1:
            raise CliError("--scene: a team demo among obstacles is not supported yet; fly one drone (--drones 1)")
        try:
            scene_option(args.scene)
        except SceneError as exc:
            raise CliError(str(exc)) from None
    if args.observations == "detector":
        from activemocap.eval_cli import check_detector_environment

        if args.drones != 1:
            raise CliError("--observations detector: the detector films one drone; fly one (--drones 1)")
        check_detector_environment()
    if args.calibration_s is not None and not args.calibration_s >= 0:
        raise CliError(f"--calibration-s {args.calibration_s}: must be >= 0")
    if args.motion is not None:
        from sim_bridge.world import load_clip

        try:
            load_clip(args.motion, rate_hz=5.0, still_s=0.0, num_frames=2)
        except ValueError as exc:
            raise CliError(f"--motion {args.motion}: {exc}") from None
    out_dir = Path(args.out) if args.out is not None else default_out_dir()
    if args.out is None:
        check_output_dir("--out", out_dir)  # the default's folder: the current one must be writable
    if args.drones != 1:
        return _team_demo(args, out_dir)
    record = args.record
    if record == "":
        record = out_dir / "recording.mcap"
    try:
        out = run_demo(config_path=args.config, motion=args.motion, frames=args.frames, calibration_s=args.calibration_s,
                       seed=args.seed, record_path=record, out=out_dir, progress=True, scene=args.scene,
                       observations=args.observations)
    except (ValueError, RuntimeError) as exc:
        raise CliError(str(exc)) from None
    except KeyboardInterrupt:  # Ctrl-C outside the flight (the daemon handles it in flight): nothing flew
        return _interrupted(out_dir)
    stopped = stop_status(out)
    if stopped is not None:
        code, by = stopped
        line = f"stopped by {by} after {out['frames_captured']} frames"
        if out.get("flight_log"):
            line += f"; wrote flight log to {out['flight_log']}"
        print(line)
        if args.json:
            _write_json(args.json, out)
        return code
    print(f"mission outcome: {out['outcome']}")
    print(f"frames captured: {out['frames_captured']}")
    err = out["mean_joint_error_m"]
    now = out["mean_joint_error_current_frame_m"]
    print(f"mean per-joint error: {'n/a' if err is None else f'{err:.3f} m'} at the window's middle frame, "
          f"{'n/a' if now is None else f'{now:.3f} m'} at the newest frame, over {out['frames_evaluated']} frames")
    print(f"setpoints: {out['setpoints_sent']} sent, largest gap {out['max_setpoint_gap_s'] * 1e3:.0f} ms, "
          f"{out['setpoints_outside_envelope']} outside the envelope")
    if out.get("detector"):
        print(out["detector"])
    if out.get("flight_log"):
        print(f"wrote flight log to {out['flight_log']}")
    if out.get("recording"):
        print(f"wrote recording to {out['recording']}")
    if args.json:
        _write_json(args.json, out)
    return 0 if out["outcome"] == "completed" else 1


EXIT_STOPPED = {"SIGINT": (130, "the user"), "SIGTERM": (143, "SIGTERM")}
"""A flight stopped by a signal: the exit status (128 + the signal, as the shell reports it) and who stopped it."""


def stop_status(out: dict) -> tuple[int, str] | None:
    """(exit status, "the user" or the signal) of a flight a signal stopped (outcome "stopped", stop reason
    "signal SIGINT"/"signal SIGTERM"), or None."""
    if out.get("outcome") != "stopped":
        return None
    reason = str(out.get("stop_reason", ""))
    return EXIT_STOPPED.get(reason.removeprefix("signal "), (1, reason or "a stop request"))


def _interrupted(out_dir: Path) -> int:
    """A Ctrl-C outside the daemon's flight (the loopback's start, or after the landing)."""
    line = "stopped by the user outside the flight"
    if out_dir.is_dir():
        line += f"; its outputs are in {out_dir}"
    print(line)
    return EXIT_STOPPED["SIGINT"][0]


def _write_json(target: str, out: dict) -> None:
    """``--json FILE``: the result as JSON on standard output ("-") or written atomically to FILE."""
    text = json.dumps(out, indent=2)
    if target == "-":
        print(text)
    else:
        from flightmodel.params import atomic_write_text

        atomic_write_text(target, text + "\n")
        print(f"wrote {target}")


def _team_demo(args, out_dir: Path) -> int:
    """``--drones N``: per-drone outcome and error, then the team's outcome."""
    from core.arguments import CliError
    from sim_bridge.team import check_drones

    try:
        check_drones(args.drones)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if args.record:
        raise CliError("--record: records one drone; with --drones N record each prefix with `activemocap record`")
    from activemocap.team_demo import run_team_demo

    try:
        out = run_team_demo(args.drones, config_path=args.config, motion=args.motion, frames=args.frames,
                            calibration_s=args.calibration_s, seed=args.seed, out=out_dir, progress=True)
    except (ValueError, RuntimeError) as exc:
        raise CliError(str(exc)) from None
    except KeyboardInterrupt:  # a second Ctrl-C while the daemons landed, or one outside the flight
        return _interrupted(out_dir)
    if out["outcome"] == "stopped":
        frames = ", ".join(f"{d['drone']} {d.get('frames_captured', 0)}" for d in out["drones"])
        line = f"stopped by the user after {frames} frames"
        if out.get("work_dir"):
            line += f"; wrote flight logs, daemon configs and logs to {out['work_dir']}"
        print(line)
        if args.json:
            _write_json(args.json, out)
        return EXIT_STOPPED["SIGINT"][0]
    for d in out["drones"]:
        err, now = d.get("mean_joint_error_m"), d.get("mean_joint_error_current_frame_m")
        line = f"{d['drone']}: mission outcome {d['outcome']}"
        if "frames_captured" in d:
            line += (f", {d['frames_captured']} frames captured, mean per-joint error "
                     f"{'n/a' if err is None else f'{err:.3f} m'} at the window's middle frame, "
                     f"{'n/a' if now is None else f'{now:.3f} m'} at the newest, over {d['frames_evaluated']} frames; "
                     f"setpoints {d['setpoints_sent']} sent, largest gap {d['max_setpoint_gap_s'] * 1e3:.0f} ms, "
                     f"{d['setpoints_outside_envelope']} outside the envelope")
        print(line)
        if "log_tail" in d:
            print(d["log_tail"])
    print(f"team outcome: {out['outcome']} ({len(out['drones'])} drones)")
    if out.get("work_dir"):
        print(f"wrote flight logs, daemon configs and logs to {out['work_dir']}")
    if args.json:
        _write_json(args.json, out)
    return 0 if out["outcome"] == "completed" else 1


def _free_port(kind: int) -> int:
    import socket

    while True:
        with socket.socket(socket.AF_INET, kind) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in (14540, 14550, 7447):
            return port


def demo_config(config_path=None, *, motion=None, frames=None, calibration_s=None, seed=None,
                mavlink_port: int, zenoh_port: int, flight_log_dir: str, scene=None) -> tuple[Config, DaemonSettings]:
    """The demo's config: the user's file (if any) with the loopback's ports and the demo's choices over it
    (``scene``: the ``--scene NAME|FILE``)."""
    import config
    from core.scene import scene_option

    overrides = {
        "vehicle.connection_url": f"udpin://127.0.0.1:{mavlink_port}",
        "zenoh.connect": [f"tcp/127.0.0.1:{zenoh_port}"],
        "zenoh.mode": "peer",
        "daemon.flight_log_dir": flight_log_dir,
    }
    if frames is not None:
        overrides["mission.capture_frames"] = int(frames)
    if calibration_s is not None:
        overrides["mission.calibration_duration_s"] = float(calibration_s)
    if motion is not None:
        overrides["sim.motion"] = motion
    if seed is not None:
        overrides["sim.seed"] = int(seed)
    if scene is not None:
        overrides.update(scene_option(scene))
    cfg = config.load(config_path, overrides=overrides)
    return cfg, DaemonSettings.from_config(cfg)


def run_demo(config_path=None, *, motion=None, frames=None, calibration_s=None, seed=None, policy=None,
             record_path=None, watch=None, keep: dict | None = None, out=None, progress: bool = False, scene=None,
             observations: str = "simulated") -> dict:
    """The loopback demo; returns the result as a JSON-ready dict.

    ``out``: the folder the flight log goes to (created; see :func:`output_folder`); None: a temporary
    folder, removed before this returns (for a caller that reads only the result: the benchmarks), and the
    result's ``flight_log`` is then None.

    ``watch(cfg, settings)``: a context manager entered while the daemon flies (a tool that listens
    on the loopback's Zenoh router beside it). ``keep``: filled with the flight's ``cfg``,
    ``settings``, ``daemon``, ``result`` (:class:`~service.daemon.runner.DaemonResult`) and ``truth``
    for a caller that needs more than the summary.

    ``record_path``: also record every key of the drone over Zenoh into this MCAP file (the bridge
    then renders frames too), as ``activemocap record`` would. ``progress``: report the mission state and
    the frames captured while it flies (``demo`` does; :mod:`service.daemon.progress`). ``observations``:
    "detector" has the bridge render the human and publish no detection, and a detector node
    (:class:`~activemocap.detector_link.DetectorProcess`, a client of the loopback's router) makes the
    daemon's observations from those frames; the result's ``detector`` is its closing counts.
    """
    from sim_bridge.world import load_clip

    mav_port, z_port = _free_port(2), _free_port(1)
    cfg, settings = demo_config(config_path, motion=motion, frames=frames, calibration_s=calibration_s, seed=seed,
                                mavlink_port=mav_port, zenoh_port=z_port, flight_log_dir="", scene=scene)
    # The child would fail on a motion it cannot load: say so here, in one line, before anything starts.
    load_clip(cfg.get_key("sim.motion"), rate_hz=settings.loop.frame_rate_hz, still_s=0.0, num_frames=2,
              seed=int(cfg.get_key("sim.seed")))
    with output_folder(out) as log_dir:
        cfg, settings = demo_config(config_path, motion=motion, frames=frames, calibration_s=calibration_s, seed=seed,
                                    mavlink_port=mav_port, zenoh_port=z_port, flight_log_dir=str(log_dir), scene=scene)
        summary = _fly(cfg, settings, mav_port, z_port, policy=policy, record_path=record_path, watch=watch, keep=keep,
                       progress=progress, observations=observations)
        if out is None:
            summary["flight_log"] = None  # removed with the temporary folder
        summary["out_dir"] = None if out is None else str(log_dir)
    return summary


def _scene_overrides(cfg) -> dict:
    """The config overrides that give the loopback's child the daemon's scene (none for an open field)."""
    from pathlib import Path

    scene = cfg.section("scene")
    if not (scene["cylinders"] or scene["boxes"] or scene["no_fly"] or scene["file"] or scene["procedural"]):
        return {}
    out = {f"scene.{key}": value for key, value in scene.items()}
    if scene["file"]:
        out["scene.file"] = str(Path(scene["file"]).resolve())
    out["mission.subject_position_m"] = cfg.get_key("mission.subject_position_m")
    out["sim.subject_heading_rad"] = cfg.get_key("sim.subject_heading_rad")
    return out


def _fly(cfg, settings, mav_port: int, z_port: int, *, policy, record_path, watch, keep, progress,
         observations: str = "simulated") -> dict:
    """The loopback's flight: the child, the detector node (with ``observations="detector"``), the daemon against
    them, the recording; the summary."""
    from activemocap.loopback import SimProcess, SimSpec

    still_s = settings.mission.calibration_duration_s + 25.0  # sim.still = "fixed": take-off, approach and orbit
    spec = SimSpec(mavlink_port=mav_port, zenoh_port=z_port, motion=cfg.get_key("sim.motion"), still_s=still_s,
                   still=cfg.get_key("sim.still"),
                   seed=int(cfg.get_key("sim.seed")), rate_hz=settings.loop.frame_rate_hz,
                   gimbal_pitch_rad=settings.gimbal_pitch_rad, key_prefix=settings.zenoh.key_prefix,
                   render=record_path is not None, overrides=_scene_overrides(cfg), observations=observations)
    holder = {}
    detector_line = None
    with SimProcess(spec) as sim, _detector_node(observations, cfg, z_port, settings) as node:
        recording = _start_recording(record_path, z_port, settings) if record_path is not None else None
        try:
            with watch(cfg, settings) if watch is not None else contextlib.nullcontext():
                result = asyncio.run(run_async(cfg, settings, keep_decisions=True, progress=progress,
                                               on_daemon=lambda d: holder.setdefault("d", d), policy=policy))
        finally:
            recorded = _stop_recording(recording)
        truth = sim.ground_truth()
        if node is not None:
            detector_line = node.stop() or "detector: stopped without its counts"
    daemon = holder["d"]
    if keep is not None:
        keep.update(cfg=cfg, settings=settings, daemon=daemon, result=result, truth=truth)
    err, n = mean_joint_error(result.decisions, truth)
    err_now, _ = mean_joint_error(result.decisions, truth, frame="current")
    gaps = daemon.streamer.gaps_s()
    return {
        "outcome": result.outcome,
        "stop_reason": result.stop_reason,
        "frames_captured": result.frames_captured,
        "frames_evaluated": n,
        "mean_joint_error_m": err,
        "mean_joint_error_current_frame_m": err_now,
        "setpoints_sent": len(daemon.streamer.sent),
        "max_setpoint_gap_s": float(gaps.max()) if gaps.size else 0.0,
        "setpoints_outside_envelope": envelope_violations(daemon),
        "planner_ms_median": _median_ms(result.decisions),
        "transitions": [{"time_s": t.time_s, "from": t.source.value, "to": t.target.value, "reason": t.reason}
                        for t in result.transitions],
        "counters": result.counters,
        "flight_log": str(daemon.flight_log_path) if daemon.flight_log_path else None,
        "motion": spec.motion,
        "seed": spec.seed,
        "recording": recorded,
        "observations": observations,
        "detector": detector_line,
    }


DETECTOR_START_S = 90.0
"""How long the demo waits for the detector node to start (its imports and MediaPipe's model load)."""


@contextlib.contextmanager
def _detector_node(observations: str, cfg, zenoh_port: int, settings: DaemonSettings):
    """With ``observations="detector"``, the detector node as a client of the loopback's router on the drone's keys,
    with the config's ``[detector]`` table; stopped at exit. None otherwise."""
    if observations != "detector":
        yield None
        return
    from activemocap.detector_link import DetectorProcess, detector_toml

    with tempfile.TemporaryDirectory(prefix="activemocap-detector-") as tmp:
        config_file = Path(tmp) / "detector.toml"
        config_file.write_text(detector_toml(cfg.section("detector")))
        node = DetectorProcess(None, endpoint=f"tcp/127.0.0.1:{zenoh_port}", mode="client",
                               key_prefix=settings.zenoh.key_prefix, config_file=config_file)
        try:
            node.wait_ready(DETECTOR_START_S)
            yield node
        finally:
            node.stop()


def _start_recording(path, zenoh_port: int, settings: DaemonSettings):
    """A Zenoh session on the loopback router and a recorder of ``{prefix}/**`` into ``path``."""
    from core.messages import Keys
    from service.recording.process import ProcessRecorder
    from service.recording.zenoh_recorder import ZenohRecorder
    from core.zenoh_io import open_session

    # A client: the router forwards the daemon's samples to it (a second peer behind the router would not get them).
    session = open_session(connect=[f"tcp/127.0.0.1:{zenoh_port}"], mode="client")
    keys = Keys(settings.zenoh.key_prefix)
    return session, ZenohRecorder(session, keys, ProcessRecorder(path, keys.prefix))  # frames decode off the daemon's process


def _stop_recording(recording) -> str | None:
    if recording is None:
        return None
    from core.zenoh_io import close_quietly

    session, recorder = recording
    try:
        path = recorder.close()
    finally:
        close_quietly(session)
    return None if path is None else str(path)


def _median_ms(decisions) -> dict[str, float]:
    """Median milliseconds per pipeline stage over the decisions."""
    if not decisions:
        return {}
    keys = decisions[0].timings_ms.keys()
    return {k: float(np.median([d.timings_ms[k] for d in decisions])) for k in keys}
