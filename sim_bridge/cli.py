"""``activemocap sim``: the SITL loopback world, i.e. the vehicle emulator (or an external PX4 link) and the Zenoh bridge.

Runs until SIGINT or SIGTERM (or ``--frames`` frames), showing its progress (:mod:`core.progress`: the
frames published, whether the subject moves, what each daemon's mission says), then stops everything and prints what it
published and how accurate the daemon's published poses were against the ground truth (the
demo's metric, :mod:`core.accuracy`; ``--json FILE`` for scripts). Heavy imports happen in
the handler so ``activemocap --help`` stays fast.
"""

from __future__ import annotations

import argparse
import logging

log = logging.getLogger(__name__)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sim",
        help="run the vehicle emulator (or read an external PX4) and publish the simulated camera over Zenoh",
        description=(
            "Simulate the world for the daemon: a PX4-dialect vehicle emulator on MAVLink/UDP (or the pose of an "
            "external PX4 SITL/HIL read from its ground-station stream) and a bridge that films the animated subject "
            "from the vehicle and publishes observations, ground truth and optionally JPEG frames over Zenoh. "
            "Defaults come from the [sim], [zenoh], [camera] and [observation] config tables."
        ),
    )
    p.add_argument("--config", metavar="FILE", help="TOML config file over the built-in defaults")
    p.add_argument("--motion", metavar="NAME|PATH", help="procedural motion (walk, run_circle, dance, stand) or .amc/.bvh file")
    p.add_argument("--vehicle", choices=("emulator", "external"), help="emulated vehicle, or an external PX4 (default sim.vehicle)")
    p.add_argument("--drones", type=int, default=1, metavar="N",
                   help="N vehicles filmed by one bridge on one Zenoh router, homes on a circle around the subject, "
                        "drone K under {root}/droneK with MAVLink system id K (default 1: one drone, as before)")
    p.add_argument("--mavlink", metavar="URL", action="append",
                   help="emulator: where it sends MAVLink (udpout://HOST:PORT, default sim.mavlink); "
                        "external: where the bridge listens for PX4's ground-station stream (default sim.external_mavlink). "
                        "With --drones N: once per drone, or once for all (emulators: ports PORT..PORT+N-1; "
                        "external: one link carrying every autopilot, told apart by --system-id)")
    p.add_argument("--system-id", type=int, action="append", metavar="ID",
                   help="external with --drones N on one link: the autopilots' MAVLink system ids, drone 1 first "
                        "(default 1..N: px4-sih instances 0..N-1)")
    p.add_argument("--write-configs", metavar="DIR",
                   help="also write one daemon config per drone (DIR/droneK.toml) for `activemocap run --config`")
    p.add_argument("--zenoh", metavar="ENDPOINT", action="append",
                   help="Zenoh endpoint the bridge listens on, e.g. tcp/127.0.0.1:7447 (repeatable; default sim.zenoh_listen)")
    p.add_argument("--key-prefix", metavar="PREFIX", help="Zenoh key prefix of this drone (default zenoh.key_prefix)")
    p.add_argument("--rate-hz", type=float, metavar="HZ", help="camera frame rate (default sim.rate_hz)")
    p.add_argument("--still", choices=("until-capture", "fixed"),
                   help="until-capture: the subject stands still until the daemon's mission message says capturing; "
                        "fixed: for --still-s seconds from the start (default sim.still; --still-s alone means fixed)")
    p.add_argument("--still-s", type=float, metavar="S", help="with --still fixed: still phase before the motion starts (default sim.still_s)")
    p.add_argument("--seed", type=int, help="seed of the motion and the observation noise (default sim.seed)")
    p.add_argument("--scene", metavar="NAME|FILE",
                   help="film among obstacles: a procedural place (park, street, grove, hedge) or a JSON/GeoJSON scene file (config "
                        "[scene], docs/scene.md); they hide joints, and a vehicle that hits one is filmed no more. Give "
                        "the daemon the same [scene] to keep its margin from them")
    p.add_argument("--gimbal", choices=("aim", "fixed", "vehicle"),
                   help="aim the camera pitch at the subject, keep it fixed, or give the emulator a gimbal the daemon aims")
    p.add_argument("--render", nargs="?", const="", default=None, metavar="STYLE",
                   help="also publish rendered JPEG frames: 'capsule' (a shaded stick figure, for viewing) or 'human' "
                        "(a skinned human mesh a detector finds, docs/rendering.md); bare --render: sim.render_style")
    p.add_argument("--no-observations", dest="observations", action="store_false", default=None,
                   help="do not publish the simulated detections (a detector node makes them from the rendered frames)")
    p.add_argument("--observations", choices=OBSERVATION_SOURCES, default=None, dest="observation_source",
                   help="simulated: publish the simulated detections (the default); detector: publish only the rendered "
                        "human's frames, for a detector node (activemocap detect) to make the daemon's observations")
    p.add_argument("--frames", type=int, default=0, metavar="N", help="stop after N frames (default 0: until stopped)")
    p.add_argument("--json", metavar="FILE",
                   help="at exit, write what was published and the accuracy of the daemon's published poses against "
                        "the ground truth as JSON to FILE (atomically; '-': standard output)")
    p.set_defaults(func=run_sim)


RENDER_STYLES = ("capsule", "human")
"""``--render STYLE`` / ``sim.render_style``: the capsule figure (for viewing) or the skinned human (docs/rendering.md)."""
OBSERVATION_SOURCES = ("simulated", "detector")
"""``--observations``: the bridge's simulated detections, or a detector node's from the rendered human's frames."""


def observation_settings(source: str | None, render_arg: str | None, observations_arg: bool | None):
    """(render argument, publish-observations argument) for ``--observations``: "detector" renders the human and
    publishes no simulated detection, so the daemon gets the detector node's only; CliError on a contradiction."""
    if source != "detector":
        return render_arg, observations_arg
    from core.arguments import CliError

    if render_arg not in (None, "", "human"):
        raise CliError(f"--observations detector: the detector needs --render human, not --render {render_arg}")
    return "human", False


def run_sim(args: argparse.Namespace) -> int:
    if args.render not in (None, "", *RENDER_STYLES):
        from core.arguments import CliError

        raise CliError(f"--render {args.render}: must be one of {', '.join(RENDER_STYLES)} (or bare --render)")
    import asyncio
    import signal
    import time

    import config
    from core.arguments import CliError, check_output_dir, check_output_file, check_seed
    from core.messages import Keys
    from core.progress import Progress
    from core.zenoh_io import ZenohError, close_quietly, open_session
    from sim_bridge.bridge import Bridge, run_bridges
    from sim_bridge.team import member_seed, member_world, team_members
    from sim_bridge.world import world_from_config

    args.render, args.observations = observation_settings(args.observation_source, args.render, args.observations)
    check_seed("--seed", args.seed)
    if args.still == "until-capture" and args.still_s is not None:
        raise CliError("--still-s: a fixed still time needs --still fixed (until-capture waits for the daemon's capture)")
    if args.frames < 0:
        raise CliError(f"--frames {args.frames}: must be >= 0")
    if args.write_configs:
        check_output_dir("--write-configs", args.write_configs)  # before the emulators and the bridge start
    check_output_file("--json", args.json)  # written at exit: refused now, before anything starts
    try:
        cfg = config.load(args.config)
        if args.scene is not None:
            from core.scene import scene_option

            cfg = cfg.with_overrides(scene_option(args.scene), source="--scene")
        vehicle_kind = cfg.resolve("sim.vehicle", args.vehicle)
        rate_hz = float(cfg.resolve("sim.rate_hz", args.rate_hz))
        listen = cfg.resolve("sim.zenoh_listen", args.zenoh)
        prefix = cfg.resolve("zenoh.key_prefix", args.key_prefix)
        render = bool(cfg.resolve("sim.render", None if args.render is None else True))
        render_style = cfg.resolve("sim.render_style", args.render or None)
        publish_observations = bool(cfg.resolve("sim.observations", args.observations))
        members = team_members(args.drones, prefix, cfg.get_key("sim.subject_position_m"))
        mavlink_urls = _mavlink_urls(args, cfg.get_key("sim.mavlink" if vehicle_kind == "emulator" else "sim.external_mavlink"),
                                     vehicle_kind, len(members))
        still = cfg.resolve("sim.still", "fixed" if args.still is None and args.still_s is not None else args.still)
        follow_mission = still == "until-capture"
        world = world_from_config(cfg, motion=args.motion, rate_hz=rate_hz, still_s=0.0 if follow_mission else args.still_s,
                                  seed=args.seed, gimbal=args.gimbal)
        worlds = [world] + [member_world(world, m.home_ned_m, member_seed(world.seed, m.index)) for m in members[1:]]
    except ValueError as exc:  # ConfigError, MotionError, WorldError: all name the key or file
        raise CliError(str(exc)) from None
    single = len(members) == 1

    zenoh_file = cfg.get_key("sim.zenoh_config_file")
    try:
        session = open_session(listen=listen, mode=cfg.get_key("sim.zenoh_mode"), gossip=cfg.get_key("zenoh.gossip"),
                               config_file=zenoh_file)
    except ZenohError as exc:
        raise CliError(str(exc).replace("zenoh.config_file", "sim.zenoh_config_file")) from None

    scene = None
    if render and render_style == "human":
        from sim_bridge.render_human import scene_for_world

        try:
            # One subject for every drone: the first world's clip and seed.
            scene = scene_for_world(world, exposure_s=cfg.get_key("sim.render_exposure_s"),
                                    noise_std=cfg.get_key("sim.render_noise_std"))
        except ValueError as exc:  # BodyAssetError, RetargetError: name the file or the clip
            close_quietly(session)
            raise CliError(f"--render human: {exc}") from None

    servers, links, bridges = [], [], []
    try:
        if vehicle_kind == "emulator":
            pose_sources, client_urls = _start_emulators(members, mavlink_urls, world, servers, single)
        else:
            pose_sources, client_urls = _start_external(members, mavlink_urls, args.system_id, links, single)
        for member, w in zip(members, worlds):
            bridges.append(Bridge(session, Keys(member.prefix), w, render=render, scene=scene, jpeg_quality=cfg.get_key("sim.jpeg_quality"),
                                  publish_observations=publish_observations, follow_mission=follow_mission,
                                  score=True))
        keys = bridges[0].keys
        if single:
            still_text = f"still until {keys.mission} says capturing" if follow_mission else f"still {world.still_s:g} s"
        else:
            still_text = ("still until every drone's {prefix}/mission says capturing" if follow_mission
                          else f"still {world.still_s:g} s")
        frames = f", {keys.frame} ({render_style})" if render else ""
        published = (f"{keys.observation + ', ' if publish_observations else ''}{keys.ground_truth}"
                     f"{frames} and {keys.health}")
        if not single:
            published = (f"{'observation, ' if publish_observations else ''}ground_truth{', frame' if render else ''} "
                         f"and health under {', '.join(m.prefix for m in members)}")
        print(
            f"activemocap sim: Zenoh {'config ' + zenoh_file if zenoh_file else cfg.get_key('sim.zenoh_mode') + ' on ' + ', '.join(listen)}; publishing "
            f"{published} at {rate_hz:g} Hz (motion {world.clip.name!r}, {still_text})",
            flush=True,
        )
        if args.write_configs:
            from sim_bridge.daemon_configs import write_member_configs

            endpoint = listen[0] if listen else "tcp/127.0.0.1:7447"
            try:
                paths = write_member_configs(args.write_configs, members, mavlink_urls=client_urls, zenoh_endpoint=endpoint,
                                             subject_position_m=cfg.get_key("sim.subject_position_m"), scene=world.scene,
                                             body_radius_m=cfg.get_key("scene.body_radius_m"))
            except (ValueError, OSError) as exc:
                raise CliError(str(exc) if isinstance(exc, ValueError) else f"--write-configs {args.write_configs}: {exc}") from None
            print(f"activemocap sim: wrote {', '.join(str(p) for p in paths)} (activemocap run --config FILE, one per drone)",
                  flush=True)

        async def main() -> None:
            stop = asyncio.Event()
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, stop.set)
            progress = Progress(args.frames * len(bridges), counted="frames published")
            watcher = asyncio.create_task(_watch(bridges, [m.id for m in members], progress), name="progress")
            try:
                await run_bridges(list(zip(bridges, pose_sources)), rate_hz=rate_hz, stop=stop, max_frames=args.frames or None,
                                  max_pose_age_s=cfg.get_key("sim.external_timeout_s"))
            finally:
                watcher.cancel()
                progress.close()
                for sig in (signal.SIGINT, signal.SIGTERM):
                    loop.remove_signal_handler(sig)

        started = time.monotonic()
        try:
            asyncio.run(main())
        except KeyboardInterrupt:  # Ctrl-C before the signal handlers were installed
            pass
        elapsed_s = time.monotonic() - started
        for server in servers:  # no more commands: the counts below are final
            server.stop()
        reports = []
        for member, bridge, server in zip(members, bridges, servers or [None] * len(members)):
            c = bridge.counters
            name = "" if single else member.id + " "
            print(
                f"activemocap sim: {name}stopped after {elapsed_s:.1f} s: "
                f"{c.frames} frames published, "
                f"{c.skipped_no_pose + c.skipped_stale_pose} skipped without a fresh vehicle pose, {c.late_frames} late",
                flush=True,
            )
            report = _member_report(member, bridge, server, elapsed_s)
            print(f"activemocap sim: {name}accuracy of the daemon's poses on {bridge.keys.window}: "
                  f"{_accuracy_line(report)}", flush=True)
            for answer in report["emulator_unsupported_commands"]:
                print(f"activemocap sim: {name}emulator answered command {answer['command']} UNSUPPORTED "
                      f"({answer['reason']}) {answer['times']} time{'' if answer['times'] == 1 else 's'} (logged once)",
                      flush=True)
            reports.append(report)
        if args.json:
            _write_json(args.json, reports[0] if single else {"drones": reports})
    finally:
        close_quietly(*bridges)
        for server in servers:
            server.stop()
        for link in links:
            link.stop()
        close_quietly(session)
    return 0


PROGRESS_POLL_S = 0.5
"""How often the sim's progress reads its bridges, seconds."""


def progress_status(bridges, member_ids: list[str]) -> str:
    """The sim's state in words: is the subject still or moving, and what did each daemon's mission last say."""
    moving = any(b.motion_started_s is not None for b in bridges)
    subject = "subject moving" if moving else "subject still"
    said = [(i, b.mission.state or "not heard yet") for i, b in zip(member_ids, bridges) if b.mission is not None]
    if not said:
        return subject
    if len(bridges) == 1:
        return f"{subject}, daemon {said[0][1]}"
    return f"{subject}; " + ", ".join(f"{i} {state}" for i, state in said)


async def _watch(bridges, member_ids: list[str], progress, poll_s: float = PROGRESS_POLL_S) -> None:
    """Report the frames the bridges published and :func:`progress_status` every ``poll_s`` until cancelled."""
    import asyncio

    while True:
        progress.update(sum(b.counters.frames for b in bridges), progress_status(bridges, member_ids))
        await asyncio.sleep(poll_s)


def _member_report(member, bridge, server, elapsed_s: float) -> dict:
    """One drone's ``--json`` object: what the bridge published and the accuracy of its daemon's poses."""
    c = bridge.counters
    out = {
        "key_prefix": bridge.keys.prefix,
        "duration_s": round(elapsed_s, 3),
        "frames_published": c.frames,
        "frames_skipped": c.skipped_no_pose + c.skipped_stale_pose,
        "frames_late": c.late_frames,
    }
    out.update(bridge.scorer.summary())
    out["emulator_unsupported_commands"] = [] if server is None else [
        {"command": command, "reason": reason, "times": n} for command, reason, n in server.unsupported_answers()]
    return out


def _accuracy_line(report: dict) -> str:
    """The exit line's figure: the mean middle-frame error over the decisions scored, or why there is none."""
    err, n = report["mean_joint_error_m"], report["frames_evaluated"]
    missing = report["windows_without_truth"]
    skipped = f"; {missing} without ground truth" if missing else ""
    if err is None:
        heard = report["windows_received"]
        return (f"no decision scored ({heard} window message{'' if heard == 1 else 's'} heard{skipped})")
    now = report["mean_joint_error_current_frame_m"]
    newest = "" if now is None else f", {now:.3f} m at the newest frame over {report['frames_evaluated_current_frame']}"
    return f"mean per-joint error {err:.3f} m at the window's middle frame over {n} decisions{newest}{skipped}"


def _write_json(target: str, out: dict) -> None:
    """``--json FILE``: ``out`` as JSON on standard output ("-") or written atomically to FILE."""
    import json

    from core.files import atomic_write_text

    text = json.dumps(out, indent=2)
    if target == "-":
        print(text, flush=True)
        return
    try:
        atomic_write_text(target, text + "\n")
    except OSError as exc:
        from core.arguments import CliError

        raise CliError(f"--json {target}: cannot write: {exc}") from None
    print(f"activemocap sim: wrote {target}", flush=True)


def _mavlink_urls(args, default: str, vehicle_kind: str, n: int) -> list[str]:
    """One MAVLink address per drone: as given (once per drone), or from one (emulators: its port plus K - 1;
    external: the one link all the autopilots share)."""
    from core.arguments import CliError

    given = list(args.mavlink or [])
    if len(given) not in (0, 1, n):
        raise CliError(f"--mavlink: given {len(given)} times for {n} drone{'s' if n > 1 else ''} (once, or once per drone)")
    if args.system_id and (vehicle_kind != "external" or len(given) == n > 1 or n == 1):
        raise CliError("--system-id: only for external vehicles sharing one --mavlink link (--drones N > 1)")
    if len(given) == n:
        return given
    base = given[0] if given else default
    if n == 1 or vehicle_kind == "external":
        return [base] * n
    scheme, _, rest = base.partition("://")
    host, _, port = rest.rpartition(":")
    if not port.isdigit() or int(port) + n - 1 > 65535:
        raise CliError(f"--mavlink {base}: needs a port with {n - 1} free ports above it for {n} drones")
    return [f"{scheme}://{host}:{int(port) + k}" for k in range(n)]


def _start_emulators(members, urls, world, servers: list, single: bool):
    """An emulator per drone (system id K, booting at its home); their pose sources and the daemons' addresses."""
    from core.arguments import CliError
    from sim_bridge.emulator.gimbal import GimbalModel
    from sim_bridge.emulator.mavlink_server import MavlinkServer
    from sim_bridge.emulator.vehicle import Vehicle
    from sim_bridge.team import member_vehicle_config

    sources, clients = [], []
    for member, url in zip(members, urls):
        gimbal = GimbalModel(pitch_rad=world.fixed_pitch_rad) if world.gimbal == "vehicle" else None
        option = "--mavlink" if single else f"--mavlink ({member.id})"
        try:
            server = MavlinkServer(Vehicle(member_vehicle_config(member.home_ned_m)), url, gimbal=gimbal,
                                   system_id=member.system_id).start()
        except (ValueError, OSError) as exc:
            raise CliError(f"{option} {url}: {exc}") from None
        servers.append(server)
        sources.append(EmulatorPoses(server))
        clients.append(_client_url(url))
        if single:
            print(f"activemocap sim: vehicle emulator sending MAVLink to {url} (connect with {clients[-1]})", flush=True)
        else:
            n, e, _ = member.home_ned_m
            print(f"activemocap sim: {member.id}: vehicle emulator (system id {member.system_id}, home {n:g} m N {e:g} m E) "
                  f"sending MAVLink to {url} (connect with {clients[-1]})", flush=True)
    return sources, clients


def _start_external(members, urls, system_ids, links: list, single: bool):
    """The external autopilots' pose readers: one link per drone, or one shared link told apart by system id.
    The daemons' addresses: PX4's API links by px4-sih's default ports (14540 + instance)."""
    from core.arguments import CliError
    from sim_bridge.external import ExternalLink, ExternalVehicle, ExternalVehicleError

    shared = not single and len(set(urls)) == 1
    try:
        if shared:
            ids = list(system_ids or [m.system_id for m in members])
            if len(ids) != len(members):
                raise CliError(f"--system-id: given {len(ids)} times for {len(members)} drones")
            link = ExternalLink(urls[0], ids).start()
            links.append(link)
            sources = list(link.vehicles)
        else:
            sources = []
            for url in urls:
                vehicle = ExternalVehicle(url).start()
                links.append(vehicle)
                sources.append(vehicle)
    except ExternalVehicleError as exc:
        raise CliError(str(exc)) from None
    if single:
        print(f"activemocap sim: reading the external vehicle's pose from {urls[0]}", flush=True)
    else:
        for member, url, source in zip(members, urls, sources):
            n, e, _ = member.home_ned_m
            which = f"system id {source.system_id}" if shared else "the first system heard"
            print(f"activemocap sim: {member.id}: reading the external vehicle's pose ({which}, home {n:g} m N {e:g} m E) "
                  f"from {url}", flush=True)
    api_ids = [s.system_id for s in sources] if shared else [m.system_id for m in members]
    return sources, [f"udpin://0.0.0.0:{14539 + k}" for k in api_ids]


def _client_url(url: str) -> str:
    """The address a client listens on for an emulator sending to ``url`` (udpout://H:P -> udpin://0.0.0.0:P)."""
    scheme, _, rest = url.partition("://")
    port = rest.rpartition(":")[2]
    if scheme == "udpout":
        return f"udpin://0.0.0.0:{port}"
    return f"udpout://{rest}"


class EmulatorPoses:
    """:class:`~sim_bridge.world.PoseSource` over a running ``MavlinkServer``: its vehicle's pose, stamped now."""

    def __init__(self, server) -> None:
        self.server = server

    def latest_pose(self):
        import time

        from sim_bridge.lockstep import pose_from_snapshot

        if not self.server.running:
            return None
        return pose_from_snapshot(self.server.snapshot(), time_s=time.time(), gimbal_pitch_rad=self.server.gimbal_pitch_rad())
