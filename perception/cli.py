"""``activemocap detect``: run the detector node against a Zenoh network until stopped.

In the detector's own environment (scripts/setup-detect-env.sh), run it as
``venv-detect/bin/python -m perception detect ...``, which imports nothing but this package.
"""

from __future__ import annotations

import argparse
import logging

log = logging.getLogger(__name__)

CONNECT_WAIT_S = 30.0
"""How long a client node retries its router (the sim bridge may start after it), seconds."""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "detect",
        help="detector node: camera frames on Zenoh in, 15-joint observations out",
        description="Subscribe to camera frames ({prefix}/frame, or a ROS 2 CompressedImage key), run a pose "
        "backend on the newest one, and publish observations on {prefix}/observation and health counters on "
        "{prefix}/health. Settings: the [detector] config table; arguments override it.",
    )
    p.add_argument("--zenoh", metavar="ENDPOINT", action="append",
                   help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; default: zenoh.connect)")
    p.add_argument("--listen", metavar="ENDPOINT", action="append", help="Zenoh endpoint to listen on (repeatable)")
    p.add_argument("--mode", choices=["peer", "client"],
                   help="Zenoh session mode (default: detector.zenoh_mode, client: a router such as the sim bridge's "
                        "forwards a client's observations to the daemon, not a peer's)")
    p.add_argument("--backend", choices=["mediapipe", "onnx"], help="pose backend (default: detector.backend)")
    p.add_argument("--model", metavar="PATH", help="ONNX model file for --backend onnx (detector.onnx.model_path)")
    p.add_argument("--lift", choices=["backend", "onnx", "none"], help="3D lift source (default: detector.lift)")
    p.add_argument("--lift-model", metavar="PATH", help="ONNX lifting model for --lift onnx (detector.lift_onnx.model_path)")
    p.add_argument("--source", choices=["frame", "ros2"], help="frame source (default: detector.source)")
    p.add_argument("--ros2-key", metavar="KEYEXPR", help="Zenoh key of the ROS 2 CompressedImage topic (detector.ros2_key)")
    p.add_argument("--key-prefix", metavar="PREFIX", help="key prefix of this drone (default: zenoh.key_prefix)")
    p.add_argument("--config", metavar="FILE", help="TOML config file over the built-in defaults")
    p.set_defaults(func=_handler)


def backend_options(cfg, backend: str, model: str | None = None) -> dict:
    """The keyword options of ``backend`` from its ``[detector.<backend>]`` table, ``model`` over model_path."""
    options = cfg.section(f"detector.{backend}")
    if backend == "onnx":
        options["model_path"] = cfg.resolve("detector.onnx.model_path", model)
        if not options["model_path"]:
            from core.arguments import CliError

            raise CliError("backend onnx needs a model file: --model PATH or detector.onnx.model_path (no weights ship with activemocap)")
        options["input_size_wh"] = tuple(options["input_size_wh"])
    return options


def build_detector(cfg, backend_name: str | None = None, model: str | None = None, lift: str | None = None,
                   lift_model: str | None = None):
    """The :class:`perception.detector.Detector` the config and arguments describe (argument > config > default)."""
    from core.arguments import CliError
    from perception.backend import BackendError, create_backend
    from perception.detector import Detector
    from perception.lift import OnnxLifter

    backend_name = cfg.resolve("detector.backend", backend_name)
    lift = cfg.resolve("detector.lift", lift)
    options = backend_options(cfg, backend_name, model)
    lifter = None
    if lift == "onnx":
        path = cfg.resolve("detector.lift_onnx.model_path", lift_model)
        if not path:
            raise CliError("lift onnx needs a model file: --lift-model PATH or detector.lift_onnx.model_path (none ships)")
        try:
            lifter = OnnxLifter(path, normalisation=cfg.get_key("detector.lift_onnx.normalisation"),
                                threads=cfg.get_key("detector.lift_onnx.threads"))
        except BackendError as exc:
            raise CliError(str(exc)) from None
    zoom = float(cfg.get_key("detector.zoom"))
    try:
        backend = create_backend(backend_name, options)
        if zoom > 1.0 and backend_name == "mediapipe":
            from perception.zoom import ZoomFallback

            fallback = create_backend(backend_name, {**options, "static_image_mode": True})
            backend = ZoomFallback(backend, fallback, zoom=zoom, max_age_frames=cfg.get_key("detector.zoom_max_age_frames"))
    except BackendError as exc:
        raise CliError(str(exc)) from None
    offsets = None
    if cfg.get_key("detector.joint_offsets_file"):
        from core.joint_offsets import load_joint_offsets
        from core.observation import InputError

        try:
            offsets = load_joint_offsets(cfg.get_key("detector.joint_offsets_file"))
        except InputError as exc:
            raise CliError(f"detector.joint_offsets_file: {exc}") from None
    return Detector(backend, lifter=lifter, backend_lift=lift == "backend", offsets=offsets)


def _handler(args: argparse.Namespace) -> int:
    import asyncio
    import signal
    import time

    import config
    from core.arguments import CliError
    from perception.node import DetectorNode, Ros2FrameSource, ZenohFrameSource
    from perception.ros2 import require_rosbags
    from core.camera import Intrinsics
    from core.messages import Keys
    from core.progress import Progress
    from core.zenoh_io import ZenohError, open_session_from_config

    try:
        cfg = config.load(args.config)
        source_name = cfg.resolve("detector.source", args.source)
        ros2_key = cfg.resolve("detector.ros2_key", args.ros2_key)
        keys = Keys(cfg.resolve("zenoh.key_prefix", args.key_prefix))
        intrinsics = Intrinsics.from_config(cfg.section("camera"))
        if source_name == "ros2":
            require_rosbags()
        detector = build_detector(cfg, args.backend, args.model, args.lift, args.lift_model)
    except (config.ConfigError, ValueError) as exc:
        raise CliError(str(exc)) from None

    async def run() -> None:
        mode = cfg.resolve("detector.zenoh_mode", args.mode)
        deadline = time.monotonic() + CONNECT_WAIT_S
        while True:
            try:
                session = open_session_from_config(cfg, listen=args.listen, connect=args.zenoh, mode=mode)
                break
            except ZenohError as exc:  # a client does not wait for its router as a peer does: retry a while
                if mode != "client" or time.monotonic() > deadline:
                    raise CliError(str(exc)) from None
                await asyncio.sleep(1.0)
        node = None
        try:
            if source_name == "ros2":
                source = Ros2FrameSource(session, ros2_key, intrinsics)
            else:
                source = ZenohFrameSource(session, keys)
            hint = None
            if cfg.get_key("detector.subject_hint"):
                from perception.subject_hint import SubjectHint

                hint = SubjectHint(cfg.get_key("detector.subject_hint_max_age_s"))
            node = DetectorNode(session, detector, keys, source,
                                health_period_s=cfg.get_key("detector.health_period_s"), subject_hint=hint)
            stop = asyncio.Event()
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, stop.set)
            lift = detector.lifter.name if detector.lifter else ("backend" if detector.backend_lift else "none")
            print(f"detector: backend {detector.backend.name}, lift {lift}, frames from {source.key}, "
                  f"observations on {keys.observation}, health on {keys.health}", flush=True)
            progress = Progress(0, counted="observations published")
            watcher = asyncio.create_task(_watch(node, progress), name="progress")
            try:
                await node.run(stop)
            finally:
                watcher.cancel()
                progress.close()
            print(f"detector: stopped: {describe_counts(node.counters())}", flush=True)
        finally:
            if node is not None:
                node.close()
            session.close()

    try:
        asyncio.run(run())
    finally:
        detector.backend.close()
        if detector.lifter is not None:
            detector.lifter.close()
    log.info("detector stopped")
    return 0


PROGRESS_POLL_S = 0.5
"""How often the detector's progress reads its node, seconds."""


def describe_counts(counters: dict[str, int]) -> str:
    """The node's work in words: frames received and processed, the person found, observations published."""
    processed = counters.get("frame.processed", 0)
    found = processed - counters.get("frame.no_person", 0)
    return (f"{counters.get('frame.received', 0)} frames received, {processed} processed, a person found in {found}, "
            f"{counters.get('observation.published', 0)} observations published")


async def _watch(node, progress, poll_s: float = PROGRESS_POLL_S) -> None:
    """Report the observations published and :func:`describe_counts` every ``poll_s`` until cancelled."""
    import asyncio

    while True:
        counters = node.counters()
        processed = counters.get("frame.processed", 0)
        progress.update(counters.get("observation.published", 0),
                        f"{counters.get('frame.received', 0)} frames received, "
                        f"a person in {processed - counters.get('frame.no_person', 0)} of {processed}")
        await asyncio.sleep(poll_s)
