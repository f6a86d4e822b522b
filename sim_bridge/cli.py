"""``activemocap sim``: the SITL loopback world, i.e. the vehicle emulator (or an external PX4 link) and the Zenoh bridge.

Runs until SIGINT or SIGTERM (or ``--frames`` frames), then stops everything and prints what it
published. Heavy imports happen in the handler so ``activemocap --help`` stays fast.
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
    p.add_argument("--mavlink", metavar="URL",
                   help="emulator: where it sends MAVLink (udpout://HOST:PORT, default sim.mavlink); "
                        "external: where the bridge listens for PX4's ground-station stream (default sim.external_mavlink)")
    p.add_argument("--zenoh", metavar="ENDPOINT", action="append",
                   help="Zenoh endpoint the bridge listens on, e.g. tcp/127.0.0.1:7447 (repeatable; default sim.zenoh_listen)")
    p.add_argument("--key-prefix", metavar="PREFIX", help="Zenoh key prefix of this drone (default zenoh.key_prefix)")
    p.add_argument("--rate-hz", type=float, metavar="HZ", help="camera frame rate (default sim.rate_hz)")
    p.add_argument("--still", choices=("until-capture", "fixed"),
                   help="until-capture: the subject stands still until the daemon's mission message says capturing; "
                        "fixed: for --still-s seconds from the start (default sim.still; --still-s alone means fixed)")
    p.add_argument("--still-s", type=float, metavar="S", help="with --still fixed: still phase before the motion starts (default sim.still_s)")
    p.add_argument("--seed", type=int, help="seed of the motion and the observation noise (default sim.seed)")
    p.add_argument("--gimbal", choices=("aim", "fixed", "vehicle"),
                   help="aim the camera pitch at the subject, keep it fixed, or give the emulator a gimbal the daemon aims")
    p.add_argument("--render", action="store_true", default=None, help="also publish rendered JPEG frames")
    p.add_argument("--no-observations", dest="observations", action="store_false", default=None,
                   help="do not publish the simulated detections (a detector node makes them from the rendered frames)")
    p.add_argument("--frames", type=int, default=0, metavar="N", help="stop after N frames (default 0: until stopped)")
    p.set_defaults(func=run_sim)


def run_sim(args: argparse.Namespace) -> int:
    import asyncio
    import signal
    import time

    import config
    from core.arguments import CliError, check_seed
    from core.messages import Keys
    from core.zenoh_io import ZenohError, close_quietly, open_session
    from sim_bridge.bridge import Bridge
    from sim_bridge.world import world_from_config

    check_seed("--seed", args.seed)
    if args.still == "until-capture" and args.still_s is not None:
        raise CliError("--still-s: a fixed still time needs --still fixed (until-capture waits for the daemon's capture)")
    if args.frames < 0:
        raise CliError(f"--frames {args.frames}: must be >= 0")
    try:
        cfg = config.load(args.config)
        vehicle_kind = cfg.resolve("sim.vehicle", args.vehicle)
        rate_hz = float(cfg.resolve("sim.rate_hz", args.rate_hz))
        listen = cfg.resolve("sim.zenoh_listen", args.zenoh)
        prefix = cfg.resolve("zenoh.key_prefix", args.key_prefix)
        render = bool(cfg.resolve("sim.render", args.render))
        publish_observations = bool(cfg.resolve("sim.observations", args.observations))
        mavlink_url = cfg.resolve("sim.mavlink" if vehicle_kind == "emulator" else "sim.external_mavlink", args.mavlink)
        keys = Keys(prefix)
        still = cfg.resolve("sim.still", "fixed" if args.still is None and args.still_s is not None else args.still)
        follow_mission = still == "until-capture"
        world = world_from_config(cfg, motion=args.motion, rate_hz=rate_hz, still_s=0.0 if follow_mission else args.still_s,
                                  seed=args.seed, gimbal=args.gimbal)
    except ValueError as exc:  # ConfigError, MotionError, WorldError: all name the key or file
        raise CliError(str(exc)) from None

    zenoh_file = cfg.get_key("sim.zenoh_config_file")
    try:
        session = open_session(listen=listen, mode=cfg.get_key("sim.zenoh_mode"), gossip=cfg.get_key("zenoh.gossip"),
                               config_file=zenoh_file)
    except ZenohError as exc:
        raise CliError(str(exc).replace("zenoh.config_file", "sim.zenoh_config_file")) from None

    server = external = None
    try:
        if vehicle_kind == "emulator":
            from sim_bridge.emulator.mavlink_server import MavlinkServer
            from sim_bridge.emulator.vehicle import Vehicle

            from sim_bridge.emulator.gimbal import GimbalModel

            gimbal = GimbalModel(pitch_rad=world.fixed_pitch_rad) if world.gimbal == "vehicle" else None
            try:
                server = MavlinkServer(Vehicle(), mavlink_url, gimbal=gimbal).start()
            except (ValueError, OSError) as exc:
                raise CliError(f"--mavlink {mavlink_url}: {exc}") from None
            pose_source = EmulatorPoses(server)
            client_url = _client_url(mavlink_url)
            print(f"activemocap sim: vehicle emulator sending MAVLink to {mavlink_url} (connect with {client_url})", flush=True)
        else:
            from sim_bridge.external import ExternalVehicle, ExternalVehicleError

            try:
                external = ExternalVehicle(mavlink_url).start()
            except ExternalVehicleError as exc:
                raise CliError(str(exc)) from None
            pose_source = external
            print(f"activemocap sim: reading the external vehicle's pose from {mavlink_url}", flush=True)
        bridge = Bridge(session, keys, world, render=render, jpeg_quality=cfg.get_key("sim.jpeg_quality"),
                        publish_observations=publish_observations, follow_mission=follow_mission)
        still_text = f"still until {keys.mission} says capturing" if follow_mission else f"still {world.still_s:g} s"
        print(
            f"activemocap sim: Zenoh {'config ' + zenoh_file if zenoh_file else cfg.get_key('sim.zenoh_mode') + ' on ' + ', '.join(listen)}; publishing "
            f"{keys.observation + ', ' if publish_observations else ''}{keys.ground_truth}"
            f"{', ' + keys.frame if render else ''} and {keys.health} "
            f"at {rate_hz:g} Hz (motion {world.clip.name!r}, {still_text})",
            flush=True,
        )

        async def main() -> None:
            stop = asyncio.Event()
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, stop.set)
            try:
                await bridge.run(pose_source, rate_hz=rate_hz, stop=stop, max_frames=args.frames or None,
                                 max_pose_age_s=cfg.get_key("sim.external_timeout_s"))
            finally:
                for sig in (signal.SIGINT, signal.SIGTERM):
                    loop.remove_signal_handler(sig)

        started = time.monotonic()
        try:
            asyncio.run(main())
        except KeyboardInterrupt:  # Ctrl-C before the signal handlers were installed
            pass
        c = bridge.counters
        print(
            f"activemocap sim: stopped after {time.monotonic() - started:.1f} s: {c.frames} frames published, "
            f"{c.skipped_no_pose + c.skipped_stale_pose} skipped without a fresh vehicle pose, {c.late_frames} late",
            flush=True,
        )
        bridge.close()
    finally:
        if server is not None:
            server.stop()
        if external is not None:
            external.stop()
        close_quietly(session)
    return 0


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
