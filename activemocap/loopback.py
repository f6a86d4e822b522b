"""The SITL loopback on one machine: the vehicle emulator (MAVLink/UDP) and the bridge (Zenoh) in a child process.

The daemon talks to it exactly as to PX4 SITL and a detector: MAVSDK listens on
``udpin://127.0.0.1:PORT`` for the emulator's ``udpout`` stream, and the daemon's Zenoh peer
connects to the bridge's router on ``tcp/127.0.0.1:ZPORT``. The child process keeps the
emulator's physics and the bridge's rendering off the daemon's CPU and GIL.

:class:`SimProcess` is the parent's handle: ``start()``, ``stop()``, and a control pipe for the
tests' fault injection (``pause_vehicle`` / ``resume_vehicle``: the emulator's link disappears
and comes back with the vehicle where it was; ``pause_bridge`` / ``resume_bridge``: the
observation stream stops and resumes; ``set_mode`` HOLD|LAND|RTL: a mode change as a pilot or
PX4 would make it; ``snapshot``: the emulated vehicle's state; ``ground_truth``: the true
joints of every frame published, by frame id).

With ``SimSpec.external_mavlink`` (PX4's ground-station link, e.g. a PX4 SITL's) the child runs no
emulator: the bridge films from that vehicle's pose (``activemocap sim --vehicle external``),
``set_mode`` is a pilot's MAV_CMD_DO_SET_MODE sent on that link, and ``snapshot`` reports the
vehicle's heartbeat (mode, armed; ``landed_state`` is None) and its position.

With ``SimSpec.members`` (:meth:`SimSpec.team`) the child runs several vehicles (an emulator per
member, each on its own MAVLink port with its own system id and home, or an external link per
member) and one bridge that films them all at the same frame instants, each member's messages under
its own prefix, all on the one router (sim_bridge/team.py: the world frame and each member's local
frame). A command goes to one vehicle: ``command(..., drone=K)``, K its index (default 0, drone 1).
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import threading
from dataclasses import asdict, dataclass, field


@dataclass(frozen=True)
class MemberSpec:
    """One vehicle of a several-drone loopback: where its emulator sends MAVLink (or, with ``external_mavlink``,
    the external autopilot's ground-station link the bridge reads instead), its key prefix, its home in the
    world frame (NED m; the emulator's local origin, as a PX4's EKF origin) and its MAVLink system id."""

    mavlink_port: int
    key_prefix: str
    home_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    external_mavlink: str | None = None
    system_id: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "home_ned_m", tuple(float(v) for v in self.home_ned_m))

    @property
    def mavlink_url(self) -> str:
        """Where this vehicle's daemon listens for its emulator (MAVSDK URL)."""
        return f"udpin://127.0.0.1:{self.mavlink_port}"


OBSERVATION_SOURCES = ("simulated", "detector")


@dataclass(frozen=True)
class SimSpec:
    """What the child runs: ports, motion, still phase, seed, camera pitch (fixed, as the daemon assumes),
    and whether the emulator carries a pitch gimbal (``gimbal``: the camera then takes its pitch,
    which the daemon aims through MAVSDK, starting from ``gimbal_pitch_rad``). ``still``:
    "until-capture" (the subject stands until the daemon's mission says capturing, whatever the
    machine's speed) or "fixed" (``still_s`` from the child's start)."""

    mavlink_port: int
    zenoh_port: int
    motion: str = "walk"
    still_s: float = 20.0
    still: str = "until-capture"
    seed: int = 0
    rate_hz: float = 5.0
    gimbal_pitch_rad: float = -0.1
    gimbal: bool = False
    key_prefix: str = "activemocap/drone1"
    overrides: dict = field(default_factory=dict)
    render: bool = False
    """Also publish rendered JPEG frames (``{prefix}/frame``), e.g. for a recording of the demo."""
    observations: str = "simulated"
    """"simulated": the bridge publishes its simulated detections; "detector": it publishes the rendered
    human's frames and no detection, for a detector node on the router to make the daemon's observations."""
    external_mavlink: str | None = None
    members: tuple[MemberSpec, ...] = ()
    """Several vehicles (:meth:`team`), one bridge filming all, one Zenoh router; empty: the one vehicle
    of ``mavlink_port``, ``key_prefix`` and ``external_mavlink``, at the world's origin (today's loopback)."""

    def __post_init__(self) -> None:
        members = tuple(m if isinstance(m, MemberSpec) else MemberSpec(**m) for m in self.members)
        object.__setattr__(self, "members", members)
        if self.observations not in OBSERVATION_SOURCES:
            raise ValueError(f"SimSpec.observations: {self.observations!r} is not one of {', '.join(OBSERVATION_SOURCES)}")
        if self.observations == "detector" and len(self.vehicles) > 1:
            raise ValueError("SimSpec.observations: the detector films one drone only")

    @classmethod
    def team(cls, members, zenoh_port: int, **kwargs) -> "SimSpec":
        """A loopback of several vehicles: drone 1's port, prefix and link are ``members[0]``'s."""
        members = tuple(members)
        if not members:
            raise ValueError("SimSpec.team: needs at least one member")
        first = members[0]
        return cls(mavlink_port=first.mavlink_port, zenoh_port=zenoh_port, key_prefix=first.key_prefix,
                   external_mavlink=first.external_mavlink, members=members, **kwargs)

    @property
    def vehicles(self) -> tuple[MemberSpec, ...]:
        """The vehicles the child runs, drone 1 first."""
        return self.members or (MemberSpec(self.mavlink_port, self.key_prefix, external_mavlink=self.external_mavlink),)


def _child(spec: SimSpec) -> None:
    import asyncio
    import logging
    import signal
    import time

    # A Ctrl-C reaches the whole process group: the parent's daemon then lands the vehicle, which must
    # still be here, and the parent stops this process through its control pipe (or its end of stdin).
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    import config
    from core.camera import Intrinsics
    from core.scene import scene_from_config
    from core.messages import Keys
    from core.zenoh_io import close_quietly, open_session
    from sim_bridge.bridge import Bridge, run_bridges
    from sim_bridge.emulator.gimbal import GimbalModel
    from sim_bridge.emulator.mavlink_server import MavlinkServer
    from sim_bridge.emulator.vehicle import HOLD, LAND, POSCTL, RTL, FlightMode, Vehicle
    from sim_bridge.external import ExternalVehicle
    from sim_bridge.lockstep import pose_from_snapshot
    from sim_bridge.observe import ObservationNoise
    from sim_bridge.team import member_seed, member_vehicle_config, member_world
    from sim_bridge.world import World, load_clip

    from core import logs

    logs.configure(sys.stderr, logging.WARNING)
    out = sys.stdout

    def send(obj) -> None:
        out.write(json.dumps(obj) + "\n")
        out.flush()

    cfg = config.load(overrides=spec.overrides or None)
    publishing = {"on": True}

    class RecordingBridge(Bridge):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.truth: dict[int, tuple] = {}

        def publish_capture(self, capture):
            if not publishing["on"]:
                return
            self.truth[int(capture.frame_id)] = (float(capture.observation.timestamp_s), capture.joints_m.tolist())
            super().publish_capture(capture)

    class Drone:
        """One vehicle of the loopback: its emulator (or external link), its pose source and its bridge."""

        def __init__(self, member: MemberSpec, world: World):
            self.member = member
            self.vehicle = Vehicle(member_vehicle_config(member.home_ned_m))
            self.gimbal = GimbalModel(pitch_rad=spec.gimbal_pitch_rad) if spec.gimbal else None
            self.address = f"udpout://127.0.0.1:{member.mavlink_port}"
            self.external = ExternalVehicle(member.external_mavlink).start() if member.external_mavlink else None
            self.server = None if self.external else self.serve()
            self.bridge = RecordingBridge(session, Keys(member.key_prefix), world, render=spec.render or detector,
                                          scene=human, publish_observations=not detector,
                                          jpeg_quality=cfg.get_key("sim.jpeg_quality"), follow_mission=follow_mission)

        def serve(self):
            return MavlinkServer(self.vehicle, self.address, gimbal=self.gimbal, system_id=self.member.system_id).start()

        def latest_pose(self):
            if self.external is not None:
                return self.external.latest_pose()
            s = self.server
            if s is None or not s.running:
                return None
            return pose_from_snapshot(s.snapshot(), time_s=time.time(), gimbal_pitch_rad=s.gimbal_pitch_rad())

        def external_snapshot(self) -> dict:
            beat, pose = self.external.heartbeat(), self.external.latest_pose()
            return {"position_ned_m": None if pose is None else [float(x) for x in pose.position_m],
                    "mode": None if beat is None else FlightMode.from_custom_mode(beat[0]).name,
                    "armed": None if beat is None else beat[1], "landed_state": None,
                    "heartbeat_age_s": None if beat is None else time.time() - beat[2]}

        def close(self) -> None:
            self.bridge.close()
            if self.server is not None:
                self.server.stop()
            if self.external is not None:
                self.external.stop()

    session = open_session(listen=[f"tcp/127.0.0.1:{spec.zenoh_port}"], mode="router")
    follow_mission = spec.still == "until-capture"
    still_s = 0.0 if follow_mission else spec.still_s
    clip = load_clip(spec.motion, rate_hz=spec.rate_hz, still_s=still_s, seed=spec.seed,
                     subject_position_m=cfg.get_key("sim.subject_position_m"),
                     subject_heading_rad=cfg.get_key("sim.subject_heading_rad"))
    world = World(clip, still_s=still_s, intrinsics=Intrinsics.from_config(cfg.section("camera")),
                  noise=ObservationNoise.from_config(cfg.section("observation")),
                  gimbal="vehicle" if spec.gimbal else "fixed", fixed_pitch_rad=spec.gimbal_pitch_rad, seed=spec.seed,
                  scene=scene_from_config(cfg), body_radius_m=float(cfg.get_key("scene.body_radius_m")))
    detector = spec.observations == "detector"
    human = None
    if detector:
        from sim_bridge.render_human import scene_for_world

        human = scene_for_world(world, exposure_s=cfg.get_key("sim.render_exposure_s"),
                                noise_std=cfg.get_key("sim.render_noise_std"))
    drones: list[Drone] = []
    modes = {"HOLD": HOLD, "POSCTL": POSCTL, "LAND": LAND, "RTL": RTL}

    def handle(drone: Drone, name: str, item: tuple):
        if name == "pause_vehicle":
            drone.server.stop()
            drone.server = None
            return "paused"
        if name == "resume_vehicle":
            drone.server = drone.serve()
            return "resumed"
        if name == "pause_bridge":
            publishing["on"] = False
            return "bridge paused"
        if name == "resume_bridge":
            publishing["on"] = True
            return "bridge resumed"
        if name == "set_mode" and drone.external is not None:
            mode = modes[item[1]]
            drone.external.send_command(176, 1.0, float(mode.main), float(mode.sub))  # MAV_CMD_DO_SET_MODE
            return "SENT"
        if name == "snapshot" and drone.external is not None:
            return drone.external_snapshot()
        if name == "set_mode":
            result = drone.server.call(lambda v: v.set_mode(modes[item[1]]))
            return f"{result.result.name} {result.reason}".strip()
        if name == "snapshot":
            s = drone.server
            snap = s.snapshot() if s is not None else drone.vehicle.snapshot()
            return {"position_ned_m": list(snap.position_ned_m), "mode": snap.mode.name, "armed": bool(snap.armed),
                    "landed_state": int(snap.landed_state), "time_s": float(snap.time_s),
                    "gimbal_pitch_rad": None if drone.gimbal is None else float(drone.gimbal.pitch_rad),
                    "gimbal_commands": None if drone.gimbal is None else int(drone.gimbal.commands)}
        if name == "ground_truth":
            return {str(k): v for k, v in drone.bridge.truth.items()}
        return f"unknown command {name!r}"

    async def main() -> None:
        stop = asyncio.Event()
        commands: queue.Queue = queue.Queue()

        def reader() -> None:
            for line in sys.stdin:
                try:
                    item = tuple(json.loads(line))
                except ValueError:
                    continue
                commands.put(item)
                if item and item[0] == "stop":
                    return
            commands.put(("stop",))

        threading.Thread(target=reader, daemon=True).start()
        task = asyncio.create_task(run_bridges([(d.bridge, d) for d in drones], rate_hz=spec.rate_hz, stop=stop,
                                               max_pose_age_s=0.5))
        send("ready")
        while True:
            try:
                item = commands.get_nowait()
            except queue.Empty:
                await asyncio.sleep(0.02)
                continue
            index = 0
            if item and isinstance(item[0], int) and not isinstance(item[0], bool):
                index, item = item[0], item[1:]
            if not item:
                continue
            name = item[0]
            if name == "stop":
                break
            try:
                reply = handle(drones[index], name, item) if 0 <= index < len(drones) else f"no drone {index}"
            except Exception as exc:  # noqa: BLE001 - report, never die on a control command
                reply = f"error: {exc}"
            send(reply)
        stop.set()
        try:
            await asyncio.wait_for(task, 2.0)
        except (asyncio.TimeoutError, Exception):  # noqa: BLE001
            task.cancel()

    try:
        for member in spec.vehicles:
            drones.append(Drone(member, member_world(world, member.home_ned_m, member_seed(spec.seed, member.system_id))))
        asyncio.run(main())
    finally:
        for drone in drones:
            drone.close()
        close_quietly(session)


class SimProcess:
    """The loopback's child process (``python -m activemocap.loopback SPEC_JSON``) and its control pipe.

    ``with SimProcess(spec) as sim: ...`` starts it (waiting for "ready") and stops it.
    """

    def __init__(self, spec: SimSpec, start_timeout_s: float = 60.0):
        self.spec = spec
        self.start_timeout_s = start_timeout_s
        self._proc: subprocess.Popen | None = None
        self._lock = threading.Lock()
        self._replies: queue.Queue = queue.Queue()

    @property
    def mavlink_url(self) -> str:
        """Where the daemon listens for the emulator (MAVSDK URL)."""
        return f"udpin://127.0.0.1:{self.spec.mavlink_port}"

    @property
    def mavlink_urls(self) -> list[str]:
        """Where each vehicle's daemon listens for its emulator, drone 1 first."""
        return [m.mavlink_url for m in self.spec.vehicles]

    @property
    def zenoh_endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.spec.zenoh_port}"

    def start(self) -> "SimProcess":
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
        self._proc = subprocess.Popen([sys.executable, "-m", "activemocap.loopback", json.dumps(asdict(self.spec))],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
        threading.Thread(target=self._read, daemon=True, name="sim-replies").start()
        try:
            first = self._replies.get(timeout=self.start_timeout_s)
        except queue.Empty:
            first = None
        except BaseException:  # a Ctrl-C while it starts: no child left behind
            self.stop()
            raise
        if first != "ready":
            code = self._proc.poll() if first is None else None
            if code is None and first is None:
                try:
                    code = self._proc.wait(5.0)
                except subprocess.TimeoutExpired:
                    code = None
            self.stop()
            if code is not None:
                raise RuntimeError(f"loopback: the simulation process exited with status {code} before it was ready "
                                   "(its error is on stderr above)")
            raise RuntimeError(f"loopback: the simulation process did not start within {self.start_timeout_s:.0f} s")
        return self

    def _read(self) -> None:
        assert self._proc is not None and self._proc.stdout is not None
        for line in self._proc.stdout:
            try:
                self._replies.put(json.loads(line))
            except ValueError:
                continue
        self._replies.put(None)

    def command(self, *item, timeout_s: float = 10.0, drone: int | None = None):
        """Send a control command and wait for its reply (see the module docstring for the commands);
        ``drone``: to the vehicle of that index in :attr:`SimSpec.vehicles` (default: the first)."""
        if drone is not None:
            item = (int(drone), *item)
        with self._lock:
            if self._proc is None or self._proc.poll() is not None:
                raise RuntimeError("loopback: the simulation process is not running")
            self._proc.stdin.write(json.dumps(list(item)) + "\n")
            self._proc.stdin.flush()
            try:
                return self._replies.get(timeout=timeout_s)
            except queue.Empty:
                raise TimeoutError(f"loopback: no answer to {item[0]!r} within {timeout_s} s") from None

    def ground_truth(self, drone: int = 0) -> dict[int, tuple[float, list]]:
        """{frame_id: (timestamp_s, joints (15, 3) as lists)} of every frame the bridge published for
        vehicle ``drone``, in that vehicle's local frame (its daemon's)."""
        return {int(k): (float(v[0]), v[1]) for k, v in self.command("ground_truth", drone=drone).items()}

    def stop(self) -> None:
        if self._proc is None:
            return
        if self._proc.poll() is None:
            try:
                self._proc.stdin.write(json.dumps(["stop"]) + "\n")
                self._proc.stdin.flush()
            except (OSError, ValueError):
                pass
            try:
                self._proc.wait(10.0)
            except subprocess.TimeoutExpired:
                self._proc.terminate()
                try:
                    self._proc.wait(5.0)
                except subprocess.TimeoutExpired:
                    self._proc.kill()
                    self._proc.wait()
        for stream in (self._proc.stdin, self._proc.stdout):
            try:
                stream.close()
            except (OSError, ValueError):
                pass
        self._proc = None

    def __enter__(self) -> "SimProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


if __name__ == "__main__":
    _child(SimSpec(**json.loads(sys.argv[1])))
