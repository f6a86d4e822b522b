"""Milliseconds per 640x480 frame through the detector node, per available backend; prints JSON.

The node runs in this process, pinned to one CPU core; a feeder subprocess (pinned to another core
where there is one) runs the Zenoh hub (a router on a free loopback port), publishes one JPEG frame
at a time (the next once the previous observation is back, so nothing is dropped) and times the
round trips. Reported per backend:

* ``node_ms``: the node's wall time per frame, image decode + backend + observation publish
  (``DetectorNode.processing_ms``): p50 / p99 / mean, and the frame rate 1000 / mean;
* ``round_trip_ms``: from the feeder's publish of a frame to its receipt of the observation;
* ``node_cpu_ms_per_frame``: the node process's CPU time (all its threads, MediaPipe's own graph
  threads and Zenoh's included) divided by the frames it processed, warm-up included. Other users
  of a shared core inflate wall times but hardly CPU times: ``1000 / node_cpu_ms_per_frame`` is the
  frame rate one free core would give.

The frame is scikit-image's astronaut photograph (a real person), scaled to 480 px high and padded
to 640x480. Backends: mediapipe (in the detector's venv: ``venv-detect/bin/python
benchmarks/detect.py``) and onnx when ``--onnx-model`` names a model file (none ships).
Usage: ``python benchmarks/detect.py [--frames 200] [--warmup 10] [--onnx-model FILE] [--cpu N]``.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import json
import os
import socket
import subprocess
import sys
import threading
import time

import numpy as np

KEY_PREFIX = "activemocap/bench_detect"
FRAME_TIMEOUT_S = 30.0


def _test_frame_jpeg() -> bytes:
    import cv2
    from skimage import data

    person = cv2.resize(data.astronaut()[..., ::-1], (480, 480), interpolation=cv2.INTER_AREA)
    frame = np.full((480, 640, 3), 127, dtype=np.uint8)
    frame[:, 80:560] = person
    return cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stats(values_ms: list[float]) -> dict:
    arr = np.asarray(values_ms, dtype=float)
    return {
        "p50": round(float(np.percentile(arr, 50)), 2),
        "p99": round(float(np.percentile(arr, 99)), 2),
        "mean": round(float(arr.mean()), 2),
        "fps": round(1000.0 / float(arr.mean()), 1),
    }


def feeder(endpoint: str, frames: int, warmup: int) -> int:
    """The hub and the frame source: prints "ready", feeds frames in lockstep, prints the round trips as JSON."""
    from service.camera import Intrinsics
    from service.messages import FrameMsg, Keys, ObservationMsg
    from service.zenoh_io import Publisher, open_session

    keys = Keys(KEY_PREFIX)
    jpeg = _test_frame_jpeg()
    intrinsics = Intrinsics(640, 480, 500.0)
    arrived: dict[int, float] = {}
    found: dict[int, bool] = {}
    cond = threading.Condition()

    def on_observation(sample) -> None:
        obs = ObservationMsg.from_sample(sample.payload.to_bytes())
        with cond:
            arrived[obs.frame_id] = time.perf_counter()
            found[obs.frame_id] = bool(np.any(obs.confidence > 0))
            cond.notify_all()

    hub = open_session(listen=[endpoint], mode="router")
    sub = hub.declare_subscriber(keys.observation, on_observation)
    publisher = Publisher(hub, keys.frame)
    print("ready", flush=True)
    try:
        deadline = time.monotonic() + FRAME_TIMEOUT_S
        with cond:  # until the node's subscription has reached the hub
            while not arrived:
                if time.monotonic() > deadline:
                    raise TimeoutError("the detector node never answered")
                publisher.publish(FrameMsg(0, 0.0, "jpeg", 640, 480, jpeg, intrinsics))
                cond.wait(0.2)
        round_trip = []
        for i in range(1, warmup + frames + 1):
            sent = time.perf_counter()
            publisher.publish(FrameMsg(i, i / 30.0, "jpeg", 640, 480, jpeg, intrinsics))
            with cond:
                if not cond.wait_for(lambda: i in arrived, FRAME_TIMEOUT_S):
                    raise TimeoutError(f"no observation for frame {i}")
            if i > warmup:
                round_trip.append((arrived[i] - sent) * 1e3)
    finally:
        sub.undeclare()
        publisher.close()
        hub.close()
    timed = range(warmup + 1, warmup + frames + 1)
    print(json.dumps({"round_trip_ms": round_trip, "person_found_fraction": float(np.mean([found[i] for i in timed]))}))
    return 0


def bench_backend(name: str, options: dict, frames: int, warmup: int, feeder_cpu: int) -> dict:
    from perception.backend import create_backend
    from perception.detector import Detector
    from perception.node import DetectorNode, ZenohFrameSource
    from service.messages import Keys
    from service.zenoh_io import open_session

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    proc = subprocess.Popen(
        ["taskset", "-c", str(feeder_cpu), sys.executable, os.path.abspath(__file__), "--feeder", endpoint,
         "--frames", str(frames), "--warmup", str(warmup)],
        stdout=subprocess.PIPE, text=True,
    )
    try:
        if proc.stdout.readline().strip() != "ready":
            raise RuntimeError("the feeder did not start")
        backend = create_backend(name, options)
        session = open_session(connect=[endpoint])
        keys = Keys(KEY_PREFIX)

        async def run() -> tuple[list[float], int, float]:
            node = DetectorNode(session, Detector(backend), keys, ZenohFrameSource(session, keys))
            stop = asyncio.Event()
            cpu_start = time.process_time()
            task = asyncio.create_task(node.run(stop))
            try:
                while proc.poll() is None:
                    await asyncio.sleep(0.1)
            finally:
                stop.set()
                await task
                node.close()
            return list(node.processing_ms)[-frames:], node.published, time.process_time() - cpu_start

        try:
            node_ms, processed, cpu_s = asyncio.run(run())
        finally:
            backend.close()
            session.close()
        out, _ = proc.communicate(timeout=FRAME_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"the feeder failed with status {proc.returncode}")
    fed = json.loads(out.strip().splitlines()[-1])
    return {
        "frames": frames,
        "person_found_fraction": round(fed["person_found_fraction"], 3),
        "node_ms": _stats(node_ms),
        "round_trip_ms": _stats(fed["round_trip_ms"]),
        "node_cpu_ms_per_frame": round(cpu_s / processed * 1e3, 2),
        "node_cpu_fps": round(processed / cpu_s, 1),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200, help="frames timed per backend (default 200)")
    parser.add_argument("--warmup", type=int, default=10, help="frames run before timing (default 10)")
    parser.add_argument("--onnx-model", help="ONNX top-down model file for the onnx backend (none ships)")
    parser.add_argument("--onnx-output", default="simcc", choices=["simcc", "heatmap"])
    parser.add_argument("--cpu", type=int, default=None, help="pin the node to this CPU core (default: the first allowed one)")
    parser.add_argument("--feeder", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.feeder:
        return feeder(args.feeder, args.frames, args.warmup)

    allowed = sorted(os.sched_getaffinity(0))
    cpu = allowed[0] if args.cpu is None else args.cpu
    feeder_cpu = next((c for c in allowed if c != cpu), cpu)
    os.sched_setaffinity(0, {cpu})
    import cv2

    cv2.setNumThreads(1)
    result: dict = {
        "benchmark": "detect",
        "frame": "640x480 JPEG, quality 90 (skimage astronaut, scaled and padded)",
        "jpeg_bytes": len(_test_frame_jpeg()),
        "node_cpu_core": cpu,
        "feeder_cpu_core": feeder_cpu,
        "python": sys.executable,
        "backends": {},
    }
    if importlib.util.find_spec("mediapipe") is not None:
        result["backends"]["mediapipe"] = bench_backend(
            "mediapipe", {"static_image_mode": False}, args.frames, args.warmup, feeder_cpu)
    else:
        result["backends"]["mediapipe"] = {"skipped": "mediapipe not installed here (use venv-detect/bin/python)"}
    if args.onnx_model and importlib.util.find_spec("onnxruntime") is not None:
        options = {"model_path": args.onnx_model, "output": args.onnx_output, "threads": 1}
        result["backends"]["onnx"] = {"model": args.onnx_model,
                                      **bench_backend("onnx", options, args.frames, args.warmup, feeder_cpu)}
    else:
        result["backends"]["onnx"] = {"skipped": "needs --onnx-model FILE and onnxruntime (no weights ship with activemocap)"}
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
