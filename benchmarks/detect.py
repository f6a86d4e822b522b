"""Milliseconds per 640x480 frame through the detector node, per available backend; prints JSON.

Run it on one core: ``taskset -c 0 venv-detect/bin/python benchmarks/detect.py`` (the MediaPipe
backend needs the detector's venv). The node runs in this process; a feeder subprocess runs the
Zenoh hub (a router on a free loopback port), publishes one JPEG frame at a time (the next once
the previous observation is back, so nothing is dropped) and times the round trips. The node is
pinned to the first allowed core and the feeder to another where there is one; under
``taskset -c 0`` both share core 0. ``cores`` in the output says which cores each could use and
which each of the node's threads last ran on; ``ran_on_one_core`` is true when the node and the
feeder, every thread of them, were confined to that one core.

The frames: scikit-image's astronaut photograph (a real person, upper body) scaled to about 440 px
high on a 640x480 grey canvas, moving as a person in front of a hovering drone does: a 3-second
cycle (90 frames at 30 fps) of a sideways sway of +-40 px, a bob of +-8 px, a lean of +-4 degrees
and a scale change of +-4 %, each frame a separate JPEG (quality 90). MediaPipe runs in video
(tracking) mode, so the landmark model follows the person from frame to frame and its person
detector runs only at the start: the per-frame path a real stream takes.

Reported per backend:

* ``node_ms``: the node's wall time per frame, image decode + backend + observation publish
  (``DetectorNode.processing_ms``): p50 / p99 / mean, and the frame rate 1000 / mean;
* ``round_trip_ms``: from the feeder's publish of a frame to its receipt of the observation;
* ``node_cpu_ms_per_frame``: the node process's CPU time (all its threads: MediaPipe's, Zenoh's,
  asyncio's) over the timed frames only, divided by their number. Other users of a shared core
  inflate wall times much more than CPU times: ``node_cpu_fps`` = 1000 / that is what one free
  core would sustain. ``cpu_ms_per_frame_by_thread`` splits it by thread;
* ``stages_cpu_ms`` (MediaPipe): the same frames through each stage alone, in this process, CPU
  ms per frame (p50 / mean): JPEG decode, BGR->RGB, MediaPipe's ``process()`` (the graph: crop,
  landmark network, filters), our part of the backend (landmarks -> 15 joints + lift), and the
  observation message (build + encode). ``process()`` alone is the floor of this backend;
* ``mediapipe_profile_ms`` (MediaPipe): MediaPipe's own profiler on those frames: median wall ms
  per call of its landmark network (the TFLite/XNNPACK inference) and of its crop into the
  network's input, and the network's share of all the graph's calculator time. Wall time:
  waiting for a shared core inflates it (the share stays meaningful);
* ``tflite_landmark_invoke_cpu_ms``: where ai-edge-litert is installed, the bare landmark model
  (pose_landmark_full.tflite from the wheel) invoked by LiteRT's interpreter on one thread: the
  network alone, outside MediaPipe (another TFLite build than MediaPipe's).

``loadavg`` (1, 5, 15 min) before and after says how shared the machine was.
Usage: ``python benchmarks/detect.py [--frames 300] [--warmup 20] [--onnx-model FILE] [--cpu N] [--no-stages]``.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.metadata
import importlib.util
import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

KEY_PREFIX = "activemocap/bench_detect"
FRAME_TIMEOUT_S = 30.0
WIDTH_PX, HEIGHT_PX = 640, 480
CYCLE_FRAMES = 90
JPEG_QUALITY = 90
FRAME_DESCRIPTION = (f"{WIDTH_PX}x{HEIGHT_PX} JPEG q{JPEG_QUALITY}: skimage astronaut ~440 px high on grey, moving "
                     f"(sway +-40 px, bob +-8 px, lean +-4 deg, scale +-4 %, {CYCLE_FRAMES}-frame cycle)")


def stream_frames_bgr(count: int = CYCLE_FRAMES) -> list[np.ndarray]:
    """``count`` frames (480, 640, 3) uint8 BGR of one motion cycle of the astronaut (see the module docstring)."""
    import cv2
    from skimage import data

    person = np.ascontiguousarray(data.astronaut()[..., ::-1])  # 512 x 512
    frames = []
    for i in range(count):
        phase = 2.0 * math.pi * i / count
        scale = 440.0 / 512.0 * (1.0 + 0.04 * math.sin(2.0 * phase))
        centre = (WIDTH_PX / 2.0 + 40.0 * math.sin(phase), HEIGHT_PX / 2.0 + 8.0 * math.sin(3.0 * phase))
        matrix = cv2.getRotationMatrix2D((256.0, 256.0), 4.0 * math.sin(phase + 1.0), scale)
        matrix[:, 2] += np.asarray(centre) - (256.0, 256.0)
        frames.append(cv2.warpAffine(person, matrix, (WIDTH_PX, HEIGHT_PX), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=(127, 127, 127)))
    return frames


def stream_jpegs(count: int = CYCLE_FRAMES) -> list[bytes]:
    import cv2

    return [cv2.imencode(".jpg", f, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])[1].tobytes() for f in stream_frames_bgr(count)]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stats(values_ms) -> dict:
    arr = np.asarray(values_ms, dtype=float)
    return {
        "p50": round(float(np.percentile(arr, 50)), 2),
        "p99": round(float(np.percentile(arr, 99)), 2),
        "mean": round(float(arr.mean()), 2),
        "fps": round(1000.0 / float(arr.mean()), 1),
    }


def _threads() -> dict[str, tuple[str, int, int]]:
    """Thread id -> (name, CPU time so far in clock ticks, the core it last ran on), from /proc."""
    out = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                stat = f.read()
        except FileNotFoundError:
            continue
        name = stat[stat.index("(") + 1:stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2:].split()
        out[tid] = (name, int(fields[11]) + int(fields[12]), int(fields[36]))
    return out


def _thread_kind(name: str) -> str:
    """MediaPipe's threads name themselves "mediapipe/<id>"; Python 3.11 gives its threads no OS name."""
    if name.startswith("mediapipe"):
        return "mediapipe graph (crop, landmark network, filters)"
    if name.startswith("python"):
        return "python threads (asyncio loop, JPEG decode, our backend code, message, publish)"
    return "zenoh and other native threads"


def feeder(endpoint: str, frames: int, warmup: int) -> int:
    """The hub and the frame source: prints "ready", feeds frames in lockstep, prints the round trips as JSON."""
    from core.camera import Intrinsics
    from core.messages import FrameMsg, Keys, ObservationMsg
    from core.zenoh_io import Publisher, open_session

    keys = Keys(KEY_PREFIX)
    jpegs = stream_jpegs()
    intrinsics = Intrinsics(WIDTH_PX, HEIGHT_PX, 500.0)
    arrived: dict[int, float] = {}
    found: dict[int, bool] = {}
    cond = threading.Condition()

    def on_observation(sample) -> None:
        obs = ObservationMsg.from_sample(sample.payload.to_bytes())
        with cond:
            arrived[obs.frame_id] = time.perf_counter()
            found[obs.frame_id] = bool(np.any(obs.confidence > 0))
            cond.notify_all()

    def frame(i: int) -> FrameMsg:
        return FrameMsg(i, i / 30.0, "jpeg", WIDTH_PX, HEIGHT_PX, jpegs[i % len(jpegs)], intrinsics)

    hub = open_session(listen=[endpoint], mode="router")
    sub = hub.declare_subscriber(keys.observation, on_observation)
    publisher = Publisher(hub, keys.frame)
    print("ready", flush=True)
    cpu_start = time.process_time()
    try:
        deadline = time.monotonic() + FRAME_TIMEOUT_S
        with cond:  # until the node's subscription has reached the hub
            while not arrived:
                if time.monotonic() > deadline:
                    raise TimeoutError("the detector node never answered")
                publisher.publish(frame(0))
                cond.wait(0.2)
        round_trip = []
        for i in range(1, warmup + frames + 1):
            sent = time.perf_counter()
            publisher.publish(frame(i))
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
    print(json.dumps({"round_trip_ms": round_trip, "person_found_fraction": float(np.mean([found[i] for i in timed])),
                      "cpu_ms_per_frame": (time.process_time() - cpu_start) / (warmup + frames) * 1e3,
                      "cores": sorted(os.sched_getaffinity(0))}))
    return 0


class _WindowedDetector:
    """The node's detector, snapshotting process and per-thread CPU after frame ``first`` and after frame ``last``.

    The window between the two holds exactly the frames first+1 .. last, each received, decoded,
    estimated and published (the snapshot after frame ``first`` comes before its publish, the one
    after ``last`` before the last publish: one publish in, one out).
    """

    def __init__(self, detector, first: int, last: int) -> None:
        self._detector = detector
        self.counters = detector.counters
        self.backend = detector.backend
        self._first, self._last = first, last
        self.snapshots: dict[int, tuple[float, dict]] = {}

    def detect(self, frame):
        observation = self._detector.detect(frame)
        if frame.frame_id in (self._first, self._last):
            self.snapshots[frame.frame_id] = (time.process_time(), _threads())
        return observation


def bench_node(name: str, options: dict, frames: int, warmup: int, feeder_cpu: int) -> dict:
    from perception.backend import create_backend
    from perception.detector import Detector
    from perception.node import DetectorNode, ZenohFrameSource
    from core.messages import Keys
    from core.zenoh_io import open_session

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
        detector = _WindowedDetector(Detector(backend), warmup, warmup + frames)

        async def run() -> list[float]:
            node = DetectorNode(session, detector, keys, ZenohFrameSource(session, keys))
            stop = asyncio.Event()
            task = asyncio.create_task(node.run(stop))
            try:
                while proc.poll() is None:
                    await asyncio.sleep(0.1)
            finally:
                stop.set()
                await task
                node.close()
            return list(node.processing_ms)[-frames:]

        try:
            node_ms = asyncio.run(run())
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
    (cpu0, threads0), (cpu1, threads1) = detector.snapshots[warmup], detector.snapshots[warmup + frames]
    tick_ms = 1e3 / os.sysconf("SC_CLK_TCK")
    by_kind: dict[str, float] = {}
    for tid, (thread_name, ticks, _) in threads1.items():
        kind = _thread_kind(thread_name)
        by_kind[kind] = by_kind.get(kind, 0.0) + (ticks - threads0.get(tid, (thread_name, 0, 0))[1]) * tick_ms / frames
    return {
        "frames": frames,
        "person_found_fraction": round(fed["person_found_fraction"], 3),
        "node_ms": _stats(node_ms),
        "round_trip_ms": _stats(fed["round_trip_ms"]),
        "node_cpu_ms_per_frame": round((cpu1 - cpu0) / frames * 1e3, 2),
        "node_cpu_fps": round(frames / (cpu1 - cpu0), 1),
        "cpu_ms_per_frame_by_thread": {k: round(v, 2) for k, v in sorted(by_kind.items())},
        "node_threads": len(threads1),
        "node_thread_cores": sorted({core for _, _, core in threads1.values()}),
        "feeder_cpu_ms_per_frame": round(fed["cpu_ms_per_frame"], 2),
        "feeder_cores": fed["cores"],
    }


def _cpu_ms(fn, items, repeat: int = 1) -> dict:
    """CPU ms (this process, all threads) of ``fn(item)`` per item: p50 and mean."""
    times = []
    for _ in range(repeat):
        for item in items:
            start = time.process_time()
            fn(item)
            times.append((time.process_time() - start) * 1e3)
    arr = np.asarray(times)
    return {"p50": round(float(np.median(arr)), 2), "mean": round(float(arr.mean()), 2)}


def bench_mediapipe_stages(options: dict, frames: int, warmup: int) -> dict:
    """Each stage of the MediaPipe path alone on the benchmark's frames, and MediaPipe's own profile."""
    import cv2

    from perception.backend import create_backend
    from perception.detector import Detector, decode_image
    from perception.mediapipe_backend import LANDMARK_INFERENCE_NODE, estimate_from_result, read_profile
    from core.camera import Intrinsics
    from core.messages import FrameMsg

    intrinsics = Intrinsics(WIDTH_PX, HEIGHT_PX, 500.0)
    jpegs = stream_jpegs()
    messages = [FrameMsg(i, i / 30.0, "jpeg", WIDTH_PX, HEIGHT_PX, jpegs[i % len(jpegs)], intrinsics)
                for i in range(warmup + frames)]
    bgr = [decode_image(m) for m in messages]
    rgb = [cv2.cvtColor(b, cv2.COLOR_BGR2RGB) for b in bgr]
    out: dict = {
        "decode_jpeg": _cpu_ms(decode_image, messages[:frames]),
        "bgr_to_rgb": _cpu_ms(lambda b: cv2.cvtColor(b, cv2.COLOR_BGR2RGB), bgr[:frames]),
    }
    backend = create_backend("mediapipe", options)
    try:
        graph = backend.graph  # MediaPipe's SolutionBase: process() alone, as the backend calls it
        for image in rgb[:warmup]:
            graph.process({"image": image})
        out["mediapipe_process"] = _cpu_ms(lambda image: graph.process({"image": image}), rgb[warmup:])
        results = [graph.process({"image": image}) for image in rgb[:frames]]
        detector = Detector(backend)
        out["landmarks_to_15_joints_and_lift"] = _cpu_ms(lambda r: estimate_from_result(r, WIDTH_PX, HEIGHT_PX), results)
        estimates = [estimate_from_result(r, WIDTH_PX, HEIGHT_PX) for r in results]
        pairs = list(zip(messages, estimates))
        out["observation_build_and_encode"] = _cpu_ms(lambda p: detector._observation(*p).to_sample(), pairs)
    finally:
        backend.close()
    with tempfile.TemporaryDirectory() as profile_dir:
        profiled = create_backend("mediapipe", {**options, "profile_dir": profile_dir})
        try:
            for image in rgb:
                profiled.estimate_rgb(image)
        finally:
            profiled.close()
        profile = read_profile(profile_dir)
    crop = "poselandmarkbyroicpu__ImageToTensorCalculator"
    out_profile = {
        "landmark_network_median_ms": profile[LANDMARK_INFERENCE_NODE].median_ms,
        "crop_to_network_input_median_ms": profile[crop].median_ms,
        "person_detector_calls": sum(t.calls for n, t in profile.items()
                                     if n.startswith("posedetectioncpu__inferencecalculator")),
        "frames": len(rgb),
        "all_calculators_mean_ms_per_frame": round(sum(t.mean_ms * t.calls for t in profile.values()) / len(rgb), 2),
        "landmark_network_share_of_graph_time": round(
            profile[LANDMARK_INFERENCE_NODE].mean_ms * profile[LANDMARK_INFERENCE_NODE].calls
            / sum(t.mean_ms * t.calls for t in profile.values()), 3),
    }
    return {"stages_cpu_ms": out, "mediapipe_profile_ms": out_profile}


def bench_tflite_invoke(frames: int) -> dict:
    """The bare landmark network through LiteRT on one thread, CPU ms per invoke (needs ai-edge-litert)."""
    from pathlib import Path

    import mediapipe
    from ai_edge_litert.interpreter import Interpreter

    model = Path(mediapipe.__file__).resolve().parent / "modules" / "pose_landmark" / "pose_landmark_full.tflite"
    interpreter = Interpreter(model_path=str(model), num_threads=1)
    interpreter.allocate_tensors()
    tensor = interpreter.get_input_details()[0]
    crop = np.asarray(stream_frames_bgr(1)[0][:, 80:560, ::-1], dtype=np.float32)  # any input: the cost does not depend on it
    import cv2

    interpreter.set_tensor(tensor["index"], (cv2.resize(crop, (256, 256)) / 255.0)[None].astype(np.float32))
    for _ in range(5):
        interpreter.invoke()
    stats = _cpu_ms(lambda _: interpreter.invoke(), range(frames))
    return {"model": model.name, "litert": importlib.metadata.version("ai-edge-litert"), **stats}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300, help="frames timed per backend (default 300)")
    parser.add_argument("--warmup", type=int, default=20, help="frames run before timing (default 20)")
    parser.add_argument("--onnx-model", help="ONNX top-down model file for the onnx backend (none ships)")
    parser.add_argument("--onnx-output", default="simcc", choices=["simcc", "heatmap"])
    parser.add_argument("--cpu", type=int, default=None, help="pin the node to this CPU core (default: the first allowed one)")
    parser.add_argument("--no-stages", action="store_true", help="skip the per-stage and floor measurements")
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
    cpu_model = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")), "?")
    result: dict = {
        "benchmark": "detect",
        "frame": FRAME_DESCRIPTION,
        "jpeg_bytes_mean": int(np.mean([len(j) for j in stream_jpegs()])),
        "cores": {
            "allowed_at_start": allowed,
            "node": sorted(os.sched_getaffinity(0)),
            "feeder": [feeder_cpu],
            "machine_cores": os.cpu_count(),
            "cpu_model": cpu_model,
        },
        "loadavg_before": [round(x, 2) for x in os.getloadavg()],
        "python": sys.executable,
        "backends": {},
    }
    if importlib.util.find_spec("mediapipe") is not None:
        options = {"static_image_mode": False, "smooth_landmarks": True, "threads": 1}
        entry = {"options": options, **bench_node("mediapipe", options, args.frames, args.warmup, feeder_cpu)}
        if not args.no_stages:
            entry.update(bench_mediapipe_stages(options, args.frames, args.warmup))
            if importlib.util.find_spec("ai_edge_litert") is not None:
                entry["tflite_landmark_invoke_cpu_ms"] = bench_tflite_invoke(min(args.frames, 100))
            else:
                entry["tflite_landmark_invoke_cpu_ms"] = {"skipped": "ai-edge-litert not installed here"}
        result["backends"]["mediapipe"] = entry
    else:
        result["backends"]["mediapipe"] = {"skipped": "mediapipe not installed here (use venv-detect/bin/python)"}
    if args.onnx_model and importlib.util.find_spec("onnxruntime") is not None:
        options = {"model_path": args.onnx_model, "output": args.onnx_output, "threads": 1}
        result["backends"]["onnx"] = {"model": args.onnx_model,
                                      **bench_node("onnx", options, args.frames, args.warmup, feeder_cpu)}
    else:
        result["backends"]["onnx"] = {"skipped": "needs --onnx-model FILE and onnxruntime (no weights ship with activemocap)"}
    result["loadavg_after"] = [round(x, 2) for x in os.getloadavg()]
    ran = [b for b in result["backends"].values() if "node_thread_cores" in b]
    used = {c for b in ran for c in b["node_thread_cores"] + b["feeder_cores"]}
    result["cores"]["ran_on_one_core"] = bool(ran) and used == {cpu}
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
