"""MediaPipe BlazePose through its legacy ``solutions.pose`` graph, fully offline, on a set number of threads.

The mediapipe 0.10.21 wheel carries pose_detection.tflite and pose_landmark_full.tflite, which is
model_complexity=1; complexities 0 (lite) and 2 (heavy) make mediapipe download their models at
start, which fails offline, so they are refused here. 2D keypoints are the image landmarks times
the image size; the confidence is each landmark's visibility, set to 0 for landmarks that fall
outside the image (BlazePose extrapolates off-frame joints). The 3D lift comes from the world
landmarks (metres, hip-centred): see :func:`perception.lift.lift_from_mediapipe_world`.

The graph is the wheel's own (``pose_landmark_cpu.binarypb``, what ``solutions.pose.Pose`` runs),
built here rather than through ``Pose`` so that the thread count is ours: MediaPipe's default
executor starts one thread per core and hands each frame between them, and its XNNPACK delegate
picks its own count; :func:`pose_graph_config` sets both to ``threads`` (1 = one core). The
segmentation mask is neither requested nor smoothed. Where the time goes (benchmarks/detect.py):
almost all of it is the landmark network's inference, then MediaPipe's crop of the person into the
network's 256x256 input; the person detector runs only when tracking is lost (video mode).

mediapipe pins numpy<2 and protobuf<5, so it lives in the detector's own environment
(scripts/setup-detect-env.sh), never in the daemon's.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from perception.backend import BackendError, PoseEstimate, check_image
from perception.joint_maps import BLAZEPOSE_33
from perception.lift import lift_from_mediapipe_world

OFFLINE_MODEL_COMPLEXITY = 1
POSE_GRAPH = "mediapipe/modules/pose_landmark/pose_landmark_cpu.binarypb"
"""The pose graph inside the mediapipe wheel, relative to its site-packages folder."""
LANDMARK_INFERENCE_NODE = "poselandmarkbyroicpu__inferencecalculator__poselandmarkbyroicpu__InferenceCalculator"
"""The node of the expanded graph that runs pose_landmark_full.tflite (named in profiles)."""
PROFILE_BIN_US = 250
PROFILE_BINS = 800
"""The profiler's run-time histogram: 0.25 ms bins up to 200 ms (longer calls fall in the last bin)."""


def _require_mediapipe():
    try:
        import mediapipe
        from mediapipe.python import solution_base  # noqa: F401 - checks the legacy API is there
    except ImportError as exc:
        raise BackendError(
            "backend mediapipe needs mediapipe==0.10.21, which lives in the detector's own environment: "
            "run scripts/setup-detect-env.sh and use venv-detect/bin/python -m perception detect"
        ) from exc
    return mediapipe


def pose_graph_config(threads: int = 1, profile_dir: str | Path | None = None):
    """The wheel's pose graph (a CalculatorGraphConfig, subgraphs expanded) on ``threads`` threads.

    ``threads`` sizes MediaPipe's default executor and every XNNPACK delegate (the person detector's
    and the landmark network's). ``profile_dir``: also switch on MediaPipe's graph profiler, which
    writes per-calculator run times there when the graph closes (see :func:`read_profile`); the
    profiler deadlocks a one-thread executor (mediapipe 0.10.21), so a profiled graph's executor
    gets at least 2 threads (XNNPACK keeps ``threads``).
    """
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise BackendError(f"threads: expected a whole number >= 1, got {threads!r}")
    mediapipe = _require_mediapipe()
    from mediapipe.calculators.tensor import inference_calculator_pb2
    from mediapipe.framework import calculator_pb2
    # The graph's expansion turns num_threads into a default-executor entry whose thread count is a
    # ThreadPoolExecutorOptions extension: unless that type is loaded, protobuf drops the count when
    # SolutionBase parses the config, and MediaPipe starts one thread per core instead.
    from mediapipe.framework import thread_pool_executor_pb2  # noqa: F401
    from mediapipe.python._framework_bindings import validated_graph_config

    path = Path(mediapipe.__file__).resolve().parents[1] / POSE_GRAPH
    raw = calculator_pb2.CalculatorGraphConfig()
    raw.ParseFromString(path.read_bytes())
    raw.num_threads = threads
    if profile_dir is not None:
        Path(profile_dir).mkdir(parents=True, exist_ok=True)
        raw.num_threads = max(threads, 2)
        profiler = raw.profiler_config
        profiler.enable_profiler = True
        profiler.trace_enabled = True
        profiler.trace_log_path = str(profile_dir).rstrip("/") + "/"
        profiler.trace_log_count = 1
        profiler.trace_log_interval_count = 1_000_000
        profiler.histogram_interval_size_usec = PROFILE_BIN_US
        profiler.num_histogram_intervals = PROFILE_BINS
    validated = validated_graph_config.ValidatedGraphConfig()
    validated.initialize(graph_config=raw)  # expands the subgraphs, so the inference nodes can be reached
    graph = calculator_pb2.CalculatorGraphConfig()
    graph.ParseFromString(validated.binary_config)
    options_type = inference_calculator_pb2.InferenceCalculatorOptions
    found = 0
    for node in graph.node:
        if not node.calculator.startswith("InferenceCalculator"):
            continue
        for packed in node.node_options:
            options = options_type()
            if packed.Unpack(options):
                options.delegate.xnnpack.num_threads = threads
                packed.Pack(options)
                found += 1
        if node.options.HasExtension(options_type.ext):
            node.options.Extensions[options_type.ext].delegate.xnnpack.num_threads = threads
            found += 1
    if found != 2:
        raise BackendError(f"mediapipe pose graph: expected 2 inference nodes in {path}, found {found} (not mediapipe 0.10.21?)")
    return graph


@dataclass(frozen=True)
class CalculatorTime:
    """One calculator's run times in a MediaPipe profile: calls, mean and median wall time per call, ms.

    The median comes from the profiler's histogram (0.25 ms bins), so the first call, which also
    loads the model, does not move it as it moves the mean.
    """

    calls: int
    mean_ms: float
    median_ms: float


def read_profile(profile_dir: str | Path) -> dict[str, CalculatorTime]:
    """Node name -> :class:`CalculatorTime`, from the profile a closed graph wrote to ``profile_dir``."""
    from mediapipe.framework import calculator_profile_pb2

    files = sorted(Path(profile_dir).glob("*.binarypb"), key=lambda p: p.stat().st_mtime)
    if not files:
        raise FileNotFoundError(f"no MediaPipe profile (*.binarypb) in {profile_dir}")
    profile = calculator_profile_pb2.GraphProfile()
    profile.ParseFromString(files[-1].read_bytes())
    total_us: dict[str, int] = {}
    histogram: dict[str, np.ndarray] = {}
    for calculator in profile.calculator_profiles:  # one entry per calculator per logging interval
        counts = np.zeros(PROFILE_BINS, dtype=np.int64)
        counts[: len(calculator.process_runtime.count)] = calculator.process_runtime.count
        total_us[calculator.name] = total_us.get(calculator.name, 0) + calculator.process_runtime.total
        histogram[calculator.name] = histogram.get(calculator.name, 0) + counts
    out = {}
    for name, counts in histogram.items():
        calls = int(counts.sum())
        if calls:
            median_bin = int(np.searchsorted(np.cumsum(counts), (calls + 1) / 2))
            out[name] = CalculatorTime(calls, total_us[name] / calls / 1e3, (median_bin + 0.5) * PROFILE_BIN_US / 1e3)
    return out


def pose_solution(
    *,
    threads: int = 1,
    static_image_mode: bool = False,
    smooth_landmarks: bool = True,
    min_detection_confidence: float = 0.5,
    min_tracking_confidence: float = 0.5,
    profile_dir: str | Path | None = None,
):
    """MediaPipe's pose graph as a ``SolutionBase``: ``process({"image": rgb})`` -> pose_landmarks, pose_world_landmarks.

    The side inputs and thresholds are those ``solutions.pose.Pose`` sets, with model_complexity 1
    and no segmentation.
    """
    for name, value in (("min_detection_confidence", min_detection_confidence), ("min_tracking_confidence", min_tracking_confidence)):
        if not 0.0 <= value <= 1.0:
            raise BackendError(f"{name}: expected a value in [0, 1], got {value}")
    graph = pose_graph_config(threads, profile_dir)
    from mediapipe.python.solution_base import SolutionBase

    return SolutionBase(
        graph_config=graph,
        side_inputs={
            "model_complexity": OFFLINE_MODEL_COMPLEXITY,
            "smooth_landmarks": bool(smooth_landmarks) and not static_image_mode,
            "enable_segmentation": False,
            "smooth_segmentation": False,
            "use_prev_landmarks": not static_image_mode,
        },
        calculator_params={
            "posedetectioncpu__TensorsToDetectionsCalculator.min_score_thresh": float(min_detection_confidence),
            "poselandmarkbyroicpu__tensorstoposelandmarksandsegmentation__ThresholdingCalculator.threshold":
                float(min_tracking_confidence),
        },
        outputs=["pose_landmarks", "pose_world_landmarks"],
    )


def estimate_from_result(result, width_px: int, height_px: int) -> PoseEstimate:
    """MediaPipe's ``process()`` result for a ``width_px`` x ``height_px`` image -> :class:`PoseEstimate`.

    Nothing found, or landmarks that are not 33 finite ones, give :meth:`PoseEstimate.nothing`;
    world landmarks that are not usable give no lift.
    """
    if result.pose_landmarks is None:
        return PoseEstimate.nothing(width_px, height_px)
    image_lm = np.array([(p.x, p.y, p.visibility) for p in result.pose_landmarks.landmark], dtype=float)
    if image_lm.shape != (BLAZEPOSE_33.num_source_joints, 3) or not np.all(np.isfinite(image_lm)):
        return PoseEstimate.nothing(width_px, height_px)
    pixels = image_lm[:, :2] * (width_px, height_px)
    inside = (pixels[:, 0] >= 0) & (pixels[:, 0] <= width_px) & (pixels[:, 1] >= 0) & (pixels[:, 1] <= height_px)
    visibility = np.where(inside, np.clip(image_lm[:, 2], 0.0, 1.0), 0.0)
    keypoints = BLAZEPOSE_33.map_points(pixels)
    confidence = BLAZEPOSE_33.map_confidence(visibility)
    lift = lift_conf = None
    if result.pose_world_landmarks is not None:
        world = np.array([(p.x, p.y, p.z) for p in result.pose_world_landmarks.landmark], dtype=float)
        if world.shape == (BLAZEPOSE_33.num_source_joints, 3) and np.all(np.isfinite(world)):
            lift, lift_conf = lift_from_mediapipe_world(world, np.clip(image_lm[:, 2], 0.0, 1.0))
    return PoseEstimate(keypoints, confidence, lift, lift_conf)


class MediaPipeBackend:
    """BlazePose full (33 landmarks) mapped to the 15 joints, with the world landmarks as the lift.

    * ``static_image_mode``: detect the person in every frame (True) or track from the last one
      (False, the default: the person detector runs only when tracking is lost).
    * ``smooth_landmarks``: MediaPipe's own temporal filter (video mode only).
    * ``min_detection_confidence`` / ``min_tracking_confidence``: MediaPipe's thresholds in [0, 1].
    * ``threads``: MediaPipe's executor threads and XNNPACK threads (1 = one core).
    * ``profile_dir``: write MediaPipe's per-calculator profile there on close (:func:`read_profile`).
    """

    name = "mediapipe"

    def __init__(
        self,
        *,
        model_complexity: int = OFFLINE_MODEL_COMPLEXITY,
        static_image_mode: bool = False,
        smooth_landmarks: bool = True,
        min_detection_confidence: float = 0.5,
        min_tracking_confidence: float = 0.5,
        threads: int = 1,
        profile_dir: str | None = None,
    ) -> None:
        if model_complexity != OFFLINE_MODEL_COMPLEXITY:
            raise BackendError(
                f"model_complexity: only {OFFLINE_MODEL_COMPLEXITY} runs offline (the wheel ships pose_landmark_full only; "
                f"{model_complexity} would make mediapipe download its model at start)"
            )
        self._pose = pose_solution(
            threads=threads,
            static_image_mode=bool(static_image_mode),
            smooth_landmarks=smooth_landmarks,
            min_detection_confidence=float(min_detection_confidence),
            min_tracking_confidence=float(min_tracking_confidence),
            profile_dir=profile_dir or None,
        )

    @property
    def graph(self):
        """The MediaPipe graph this backend runs (a SolutionBase: ``process({"image": rgb})``), None once closed."""
        return self._pose

    def estimate(self, image_bgr: np.ndarray) -> PoseEstimate:
        image = check_image(image_bgr)
        return self.estimate_rgb(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))

    def estimate_rgb(self, image_rgb: np.ndarray) -> PoseEstimate:
        """:meth:`estimate` for an image already in RGB order (MediaPipe's), without the colour conversion."""
        image = check_image(image_rgb)
        if self._pose is None:
            raise BackendError("backend mediapipe: already closed")
        return estimate_from_result(self._pose.process({"image": image}), image.shape[1], image.shape[0])

    def close(self) -> None:
        if self._pose is not None:
            self._pose.close()
            self._pose = None
