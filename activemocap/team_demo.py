"""``activemocap demo --drones N``: N vehicles, one bridge, one Zenoh router, N daemons in their own processes.

The loopback child runs N emulators and the bridge that films the subject from each
(:meth:`~activemocap.loopback.SimSpec.team`); the per-drone daemon configs are the ones
``activemocap sim --write-configs`` writes (sim_bridge/daemon_configs.py), and each daemon flies in
its own process (:mod:`activemocap.member_process`), as ``activemocap run --config droneK.toml``
would. Each drone's fused poses are scored against the ground truth of that drone (its own frame).
Until the daemons' team wiring lands they fly as independent single drones under their own
prefixes: two daemons, two vehicles, one router, and no message of one reaching the other's keys.
"""

from __future__ import annotations

import time
import tomllib
from pathlib import Path


STOP_WAIT_S = 90.0
"""After a Ctrl-C, how long each member's daemon may take to land and write its result, seconds."""


def team_spec(n: int, cfg, settings, *, mavlink_ports, zenoh_port: int, external_mavlink=None, still_s: float = 20.0):
    """The loopback's spec for ``n`` drones (their ports, prefixes under ``zenoh.key_prefix``'s root, homes on the circle)."""
    from activemocap.loopback import MemberSpec, SimSpec
    from sim_bridge.team import team_members

    members = team_members(n, settings.zenoh.key_prefix, cfg.get_key("sim.subject_position_m"))
    links = list(external_mavlink or [None] * n)
    specs = [MemberSpec(port, m.prefix, m.home_ned_m, external_mavlink=link, system_id=m.system_id)
             for m, port, link in zip(members, mavlink_ports, links)]
    return members, SimSpec.team(specs, zenoh_port, motion=cfg.get_key("sim.motion"), still_s=still_s,
                                 still=cfg.get_key("sim.still"), seed=int(cfg.get_key("sim.seed")),
                                 rate_hz=settings.loop.frame_rate_hz, gimbal_pitch_rad=settings.gimbal_pitch_rad)


class TeamWatch:
    """Each member's mission state and frames captured, from its ``{prefix}/mission`` and ``{prefix}/health``
    messages on the loopback's router (the daemons fly in other processes); :meth:`report` gives them to a
    :class:`~core.progress.Progress`."""

    def __init__(self, zenoh_endpoint: str, members, progress, frames_each: int | None = None):
        import threading

        from core.messages import Keys
        from core.zenoh_io import open_session

        self.progress = progress
        self.of = f"/{frames_each}" if frames_each else ""
        self._lock = threading.Lock()
        self.status = {m.id: ["starting", 0] for m in members}
        self.session = open_session(connect=[zenoh_endpoint], mode="client")
        self._subscribers = []
        for m in members:
            keys = Keys(m.prefix)
            self._subscribers.append(self.session.declare_subscriber(keys.mission, self._on(m.id, "mission")))
            self._subscribers.append(self.session.declare_subscriber(keys.health, self._on(m.id, "health")))

    def _on(self, drone: str, kind: str):
        from core.messages import HealthMsg, MissionMsg

        def callback(sample) -> None:
            try:  # a Zenoh callback must not raise; a bad message only leaves the progress as it was
                payload = sample.payload.to_bytes()
                if kind == "mission":
                    state = MissionMsg.from_sample(payload).state
                    with self._lock:
                        self.status[drone][0] = state
                else:
                    frames = HealthMsg.from_sample(payload).counters.get("frames.captured")
                    if frames is not None:
                        with self._lock:
                            self.status[drone][1] = int(frames)
            except Exception:  # noqa: BLE001
                pass

        return callback

    def report(self) -> None:
        with self._lock:
            status = {k: tuple(v) for k, v in self.status.items()}
        self.progress.update(sum(f for _, f in status.values()),
                             ", ".join(f"{drone} {state} {frames}{self.of}" for drone, (state, frames) in status.items()))

    def close(self) -> None:
        from core.zenoh_io import close_quietly

        for sub in self._subscribers:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001
                pass
        close_quietly(self.session)
        self.progress.close()


def fly_team(sim, members, work_dir, *, mavlink_urls, subject_position_m, base_tables: dict | None = None,
             timeout_s: float = 300.0, on_wait=None, stop_wait_s: float = 30.0) -> list[dict]:
    """Write each member's config into ``work_dir``, fly every daemon in its own process until all end
    (or ``timeout_s``: then each is stopped with SIGTERM), and return each one's result with its error.
    ``on_wait()``: called every half second while they fly (the progress). Whatever ends it (an exception
    too), every daemon still running then gets SIGTERM, and SIGKILL ``stop_wait_s`` later."""
    from activemocap.member_process import MemberProcess, member_error
    from sim_bridge.daemon_configs import member_config, to_toml

    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    processes = []
    for m, url in zip(members, mavlink_urls):
        base = {name: dict(values) for name, values in (base_tables or {}).items()}
        base.setdefault("daemon", {})["flight_log_dir"] = str(work / m.id)
        tables = member_config(m, mavlink_url=url, zenoh_endpoint=sim.zenoh_endpoint, members=members,
                               subject_position_m=subject_position_m, base=base)
        path = work / f"{m.id}.toml"
        path.write_text(to_toml(tables, f"{m.id} of {len(members)}: the loopback's daemon config"))
        processes.append(MemberProcess(path, work / f"{m.id}.result.json", work / f"{m.id}.log"))
    try:
        for proc in processes:
            proc.start()
        deadline = time.monotonic() + timeout_s
        try:
            codes = _wait_all(processes, deadline, on_wait)
        except KeyboardInterrupt:  # Ctrl-C: every daemon stops and lands (or holds), as `run` does; wait for that
            for proc in processes:
                proc.interrupt()
            codes = [proc.wait(STOP_WAIT_S) for proc in processes]
    finally:
        for proc in processes:  # all at once: each one's wait runs alongside the others'
            proc.terminate()
        deadline = time.monotonic() + stop_wait_s
        for proc in processes:
            proc.stop(max(0.0, deadline - time.monotonic()))
    out = []
    for k, (m, proc, code) in enumerate(zip(members, processes, codes)):
        result = proc.result()
        if result is None:
            out.append({"drone": m.id, "prefix": m.prefix, "outcome": "no result" if code is not None else "timed out",
                        "exit_status": code, "log_tail": proc.log_tail()})
            continue
        truth = sim.ground_truth(drone=k)
        err, n = member_error(result, truth)
        err_now, _ = member_error(result, truth, frame="current")
        result.pop("estimates", None)
        out.append({"drone": m.id, "home_ned_m": list(m.home_ned_m), "exit_status": code, **result,
                    "frames_evaluated": n, "mean_joint_error_m": err, "mean_joint_error_current_frame_m": err_now,
                    "config": str(proc.config_path), "log": str(proc.log_path)})
    return out


def _wait_all(processes, deadline: float, on_wait=None, poll_s: float = 0.5) -> list[int | None]:
    """Each process's exit status once all have ended, None for those still running at ``deadline``."""
    codes: list[int | None] = [None] * len(processes)
    while True:
        for k, proc in enumerate(processes):
            if codes[k] is None:
                codes[k] = proc.wait(0.0)
        if all(code is not None for code in codes) or time.monotonic() >= deadline:
            return codes
        if on_wait is not None:
            on_wait()
        time.sleep(poll_s)


def run_team_demo(n: int, config_path=None, *, motion=None, frames=None, calibration_s=None, seed=None, out=None,
                  progress: bool = False) -> dict:
    """The N-drone loopback demo; returns {"outcome", "drones": [per-drone result], "work_dir"} as JSON-ready data.

    ``out``: the folder of each daemon's config, log, result and flight log (``droneK/``); None: a temporary
    one, removed before this returns ("work_dir" None). ``progress``: report each drone's mission state and
    frames captured while they fly (:class:`TeamWatch`).
    """
    from activemocap.demo import _free_port, output_folder

    ports = []
    while len(ports) < n:
        port = _free_port(2)
        if port not in ports:
            ports.append(port)
    z_port = _free_port(1)
    with output_folder(out) as work:
        result = _fly_team_demo(n, config_path, ports, z_port, work, motion=motion, frames=frames,
                                calibration_s=calibration_s, seed=seed, progress=progress)
        result["work_dir"] = None if out is None else str(work)
    return result


def _fly_team_demo(n: int, config_path, ports, z_port: int, work: Path, *, motion, frames, calibration_s, seed,
                   progress: bool) -> dict:
    from activemocap.demo import demo_config
    from activemocap.loopback import SimProcess

    cfg, settings = demo_config(config_path, motion=motion, frames=frames, calibration_s=calibration_s, seed=seed,
                                mavlink_port=ports[0], zenoh_port=z_port, flight_log_dir=str(work))
    base = {}
    if config_path is not None:
        with open(config_path, "rb") as fh:
            base = tomllib.load(fh)
    for dotted, value in (("mission.capture_frames", frames), ("mission.calibration_duration_s", calibration_s),
                          ("sim.motion", motion), ("sim.seed", seed)):
        if value is not None:
            table, key = dotted.split(".")
            base.setdefault(table, {})[key] = value
    members, spec = team_spec(n, cfg, settings, mavlink_ports=ports, zenoh_port=z_port,
                              still_s=settings.mission.calibration_duration_s + 25.0)
    with SimProcess(spec) as sim:
        watch = None
        if progress:
            from core.progress import Progress

            frames_each = settings.mission.capture_frames
            watch = TeamWatch(sim.zenoh_endpoint, members, Progress(n * frames_each), frames_each)
        try:
            drones = fly_team(sim, members, work, mavlink_urls=sim.mavlink_urls, base_tables=base,
                              subject_position_m=cfg.get_key("sim.subject_position_m"),
                              on_wait=watch.report if watch is not None else None)
        finally:
            if watch is not None:
                watch.close()
    outcomes = [d.get("outcome") for d in drones]
    outcome = ("completed" if all(o == "completed" for o in outcomes)
               else "stopped" if "stopped" in outcomes else "failed")
    return {"outcome": outcome, "drones": drones, "motion": spec.motion, "seed": spec.seed}
