"""Learn what the detector gets wrong: render many views, run the real detector, fit the view table.

:func:`collect` renders the skinned human (:class:`sim_bridge.render_human.HumanScene`) along short
orbits around several clips, at several distances and elevations, the camera looking at the pelvis,
and hands each frame, in order, to a detector node in its own environment
(:class:`activemocap.detector_link.DetectorLink`, one fresh node per orbit: the tracker and the zoomed
second look work as they do in the loop). Every frame's truth (the clip's 15 joints, the very
ground truth a simulated observation starts from) and the detector's answer are kept as
:class:`Samples`. :func:`fit` turns the samples into a :class:`core.observation_model.ObservationModel`
(pure numpy, no detector): per view cell and joint, the pixel error's RMS per coordinate, the
missed frames and joints, the left/right swaps, the mean confidence and the lift's error, and
one correlation time of the errors from frame to frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.observation_model import ObservationModel, view_of
from core.skeleton import NUM_JOINTS, PELVIS

FIT_CLIPS = ("dance", "run_circle", "../shared/data/cmu/09_06.amc", "walk")
"""The clips filmed; the flight experiment's clips are walk, 07_05, 131_04 and 10_01 (walk here with other seeds)."""
DISTANCES_M = (4.5, 7.0, 9.5)
ELEVATIONS_DEG = (0.0, 10.0, 20.0)
DISTANCE_EDGES_M = (5.75, 8.25)
ELEVATION_EDGES_RAD = (math.radians(5.0), math.radians(15.0))
YAW_EDGES_RAD = (-math.pi / 4, math.pi / 4, 3 * math.pi / 4, 5 * math.pi / 4)
"""Four yaw bins: in front, on the subject's right, behind, on its left."""
WARMUP_FRAMES = 2
"""Frames at the start of each orbit left out (the node's first detection; the loop's take-off and approach see those)."""
PRIOR_FRAMES = 8.0
"""A cell's figures are pulled towards its distance bin's as if that many frames of them were in it."""
SWAP_RATIO = 0.5
"""A found frame counts as swapped when its sided joints fit the truth this much better exchanged (median px)."""


@dataclass(frozen=True)
class Samples:
    """N frames of the detector against the truth.

    ``orbit`` (N,) int: the orbit (one node's run) a frame belongs to, frames in order within it;
    ``camera_position_m`` (N, 3) NED; ``joints_m`` (N, 15, 3) the true joints NED; ``truth_px`` (N, 15, 2)
    their projection; ``truth_lift_m`` (N, 15, 3) relative to the pelvis in the camera frame;
    ``keypoints_px`` (N, 15, 2), ``confidence`` (N, 15), ``lift_m`` (N, 15, 3), ``lift_confidence``
    (N, 15): the detector's observation; ``rate_hz``: the orbits' frame rate.
    """

    orbit: np.ndarray
    camera_position_m: np.ndarray
    joints_m: np.ndarray
    truth_px: np.ndarray
    truth_lift_m: np.ndarray
    keypoints_px: np.ndarray
    confidence: np.ndarray
    lift_m: np.ndarray
    lift_confidence: np.ndarray
    rate_hz: float

    @classmethod
    def concatenate(cls, parts: list["Samples"]) -> "Samples":
        """One set of several (their orbits numbered on); the same frame rate throughout."""
        if len({p.rate_hz for p in parts}) != 1:
            raise ValueError("samples: the parts have different frame rates")
        offsets = np.cumsum([0] + [int(p.orbit.max()) + 1 if len(p.orbit) else 0 for p in parts[:-1]])
        arrays = {k: np.concatenate([getattr(p, k) for p in parts]) for k in _ARRAYS if k != "orbit"}
        return cls(orbit=np.concatenate([p.orbit + o for p, o in zip(parts, offsets)]), **arrays, rate_hz=parts[0].rate_hz)

    def save(self, path) -> None:
        np.savez_compressed(path, rate_hz=self.rate_hz, **{k: getattr(self, k) for k in _ARRAYS})

    @classmethod
    def load(cls, path) -> "Samples":
        with np.load(path) as z:
            return cls(**{k: z[k] for k in _ARRAYS}, rate_hz=float(z["rate_hz"]))


_ARRAYS = ("orbit", "camera_position_m", "joints_m", "truth_px", "truth_lift_m", "keypoints_px", "confidence", "lift_m",
           "lift_confidence")


def orbits(clips=FIT_CLIPS, distances_m=DISTANCES_M, elevations_deg=ELEVATIONS_DEG, seed: int = 0):
    """(clip spec, distance m, elevation rad, start bearing rad, appearance seed) of every orbit, seeded."""
    rng = np.random.default_rng(seed)
    out = []
    for c, clip in enumerate(clips):
        for distance in distances_m:
            for elevation in elevations_deg:
                out.append((clip, float(distance), math.radians(elevation), float(rng.uniform(-math.pi, math.pi)),
                            int(seed) * 1000 + 100 + len(out)))
    return out


def collect(cfg, *, frames: int = 40, rate_hz: float = 5.0, seed: int = 0, clips=FIT_CLIPS, distances_m=DISTANCES_M,
            elevations_deg=ELEVATIONS_DEG, progress=None) -> Samples:
    """Render ``frames`` frames of each orbit (one turn around the subject, the camera at a fixed distance and
    elevation looking at the pelvis, the subject performing the clip) and run each orbit through a fresh detector
    node (config ``[detector]``, ``[camera]``, ``sim.jpeg_quality``). ``progress(done, total)`` after each orbit."""
    from activemocap.detector_link import DetectorLink
    from core.camera import CameraPose, Intrinsics, camera_looking_at, project, world_to_camera
    from core.messages import FrameMsg
    from sim_bridge.motion import load_motion
    from sim_bridge.render import encode_jpeg
    from sim_bridge.render_human import HumanScene

    intrinsics = Intrinsics.from_config(cfg.section("camera"))
    quality = int(cfg.get_key("sim.jpeg_quality"))
    plan = orbits(clips, distances_m, elevations_deg, seed)
    rows: dict[str, list] = {k: [] for k in _ARRAYS}
    for index, (spec, distance, elevation, bearing0, look_seed) in enumerate(plan):
        clip = load_motion(spec, rate_hz=rate_hz, position_m=(0.0, 0.0), heading_rad=bearing0, num_frames=frames,
                           seed=look_seed, extend="loop")
        scene = HumanScene(clip.joints_m, look_seed, name=clip.name)
        with DetectorLink(detector_table=cfg.section("detector")) as link:
            for k in range(frames):
                joints = clip.joints_m[k]
                pelvis = joints[PELVIS]
                a = bearing0 + 2.0 * math.pi * k / frames
                offset = distance * np.array([math.cos(elevation) * math.cos(a), math.cos(elevation) * math.sin(a),
                                              -math.sin(elevation)])
                camera = camera_looking_at(pelvis + offset, pelvis)
                image = scene.render(joints, camera, intrinsics)
                msg = link.observe(FrameMsg(frame_id=k, timestamp_s=k / rate_hz, encoding="jpeg", width_px=intrinsics.width_px,
                                            height_px=intrinsics.height_px, image=encode_jpeg(image, quality),
                                            intrinsics=intrinsics, camera=camera, source="observation_fit"))
                if k < WARMUP_FRAMES:
                    continue
                rel = joints - pelvis
                rows["orbit"].append(index)
                rows["camera_position_m"].append(camera.position_m)
                rows["joints_m"].append(joints)
                rows["truth_px"].append(project(joints, camera, intrinsics))
                rows["truth_lift_m"].append(world_to_camera(rel, CameraPose(np.zeros(3), camera.rotation)))
                rows["keypoints_px"].append(msg.keypoints_px)
                rows["confidence"].append(msg.confidence)
                rows["lift_m"].append(msg.lift_m)
                rows["lift_confidence"].append(msg.lift_confidence)
        if progress is not None:
            progress(index + 1, len(plan))
    arrays = {k: np.asarray(v, dtype=int if k == "orbit" else float) for k, v in rows.items()}
    return Samples(**arrays, rate_hz=float(rate_hz))


def swapped_frames(samples: Samples) -> np.ndarray:
    """(N,) bool: found frames whose sided joints fit the truth better than :data:`SWAP_RATIO` exchanged (median px)."""
    from service.fusion.swap import MIRROR, SIDED

    seen = (samples.confidence > 0) & (samples.confidence[:, MIRROR] > 0)
    err = np.linalg.norm(samples.keypoints_px - samples.truth_px, axis=-1)
    err_swapped = np.linalg.norm(samples.keypoints_px[:, MIRROR] - samples.truth_px, axis=-1)
    out = np.zeros(len(err), dtype=bool)
    for i in range(len(err)):
        use = SIDED[seen[i, SIDED]]
        if use.size >= 4:
            out[i] = np.median(err_swapped[i, use]) < SWAP_RATIO * np.median(err[i, use])
    return out


def fit(samples: Samples, *, distance_edges_m=DISTANCE_EDGES_M, elevation_edges_rad=ELEVATION_EDGES_RAD,
        yaw_edges_rad=YAW_EDGES_RAD, prior_frames: float = PRIOR_FRAMES) -> ObservationModel:
    """The view table of ``samples``: per cell (distance, elevation, yaw) and joint, shrunk towards the figures of
    the cell's distance bin by ``prior_frames`` (a cell without frames takes its distance bin's; a distance bin
    without frames, everything's). Swapped frames are counted, then exchanged back before their errors are taken.
    The lift's error is taken after the least-squares scale of each frame's lift (the fusion fits a scale)."""
    from service.fusion.swap import MIRROR

    shell = ObservationModel(distance_edges_m, elevation_edges_rad, yaw_edges_rad, *_blank((len(distance_edges_m) + 1,
                             len(elevation_edges_rad) + 1, len(yaw_edges_rad))))
    d, e, y = shell.cells(*view_of(samples.camera_position_m, samples.joints_m))
    shape = shell.shape
    cell = np.ravel_multi_index((d, e, y), shape)
    n_cells = int(np.prod(shape))
    found = np.any(samples.confidence > 0, axis=1)
    swap = swapped_frames(samples)
    kp = np.where(swap[:, None, None], samples.keypoints_px[:, MIRROR], samples.keypoints_px)
    conf = np.where(swap[:, None], samples.confidence[:, MIRROR], samples.confidence)
    lift = np.where(swap[:, None, None], samples.lift_m[:, MIRROR], samples.lift_m)
    seen = (conf > 0) & found[:, None]
    sq_px = np.sum((kp - samples.truth_px) ** 2, axis=-1) / 2.0  # per coordinate
    lift_rel = lift - lift[:, PELVIS : PELVIS + 1]
    truth = samples.truth_lift_m
    scale = np.sum(lift_rel * truth, axis=(1, 2)) / np.maximum(np.sum(lift_rel**2, axis=(1, 2)), 1e-12)
    sq_lift = np.sum((scale[:, None, None] * lift_rel - truth) ** 2, axis=-1) / 3.0
    lift_seen = seen & (np.where(swap[:, None], samples.lift_confidence[:, MIRROR], samples.lift_confidence) > 0)

    def sums(values: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per cell (and joint, for (N, 15) values): the sum over masked frames and their count."""
        tail = values.shape[1:]
        total = np.zeros((n_cells,) + tail)
        count = np.zeros((n_cells,) + tail)
        np.add.at(total, cell, np.where(mask, values, 0.0))
        np.add.at(count, cell, mask.astype(float))
        return total, count

    frames_all = np.bincount(cell, minlength=n_cells).astype(float)
    frames_found = np.bincount(cell, weights=found.astype(float), minlength=n_cells)
    stats = {
        "frame_miss": sums((~found).astype(float), np.ones_like(found)),
        "swap": sums(swap.astype(float), found),
        "joint_miss": sums((~seen).astype(float), np.broadcast_to(found[:, None], seen.shape)),
        "confidence": sums(conf, seen),
        "var_2d": sums(sq_px, seen),
        "var_3d": sums(sq_lift, lift_seen),
    }
    bins_d = np.unravel_index(np.arange(n_cells), shape)[0]
    out = {}
    for name, (total, count) in stats.items():
        grand = total.sum(axis=0) / np.maximum(count.sum(axis=0), 1e-12)
        prior = np.empty_like(total)
        for b in range(shape[0]):
            rows = bins_d == b
            c = count[rows].sum(axis=0)
            prior[rows] = np.where(c > 0, total[rows].sum(axis=0) / np.maximum(c, 1e-12), grand)
        # count is per frame, or per joint-frame; the prior weighs as prior_frames of the cell's own.
        out[name] = ((total + prior_frames * prior) / (count + prior_frames)).reshape(shape + total.shape[1:])
    corr = _correlation_s(samples, seen, kp, np.sqrt(out["var_2d"].reshape(n_cells, -1)[cell]))
    return ObservationModel(
        distance_edges_m, elevation_edges_rad, yaw_edges_rad,
        std_2d_px=np.sqrt(np.maximum(out["var_2d"], 1e-6)), joint_miss=out["joint_miss"], frame_miss=out["frame_miss"],
        swap=out["swap"], confidence=np.clip(out["confidence"], 1e-3, 1.0), std_3d_m=np.sqrt(np.maximum(out["var_3d"], 1e-8)),
        frames=frames_found.reshape(shape), correlation_s=corr,
    ) if frames_all.sum() else shell


def _blank(shape: tuple[int, int, int]) -> tuple:
    j = shape + (NUM_JOINTS,)
    return np.ones(j), np.zeros(j), np.zeros(shape), np.zeros(shape), np.ones(j), np.ones(j), np.zeros(shape)


def _correlation_s(samples: Samples, seen: np.ndarray, kp: np.ndarray, std_px: np.ndarray) -> float:
    """The AR(1) correlation time (s) of the pixel errors, each scaled by its cell's spread: from the correlation of
    consecutive frames of the same orbit where the joint is seen in both, ``-dt / ln(rho)`` (0 when rho <= 0)."""
    z = (kp - samples.truth_px) / std_px[..., None]
    same = samples.orbit[1:] == samples.orbit[:-1]
    both = same[:, None] & seen[1:] & seen[:-1]
    a, b = z[:-1][both], z[1:][both]
    if a.size < 10:
        return 0.0
    rho = float(np.sum(a * b) / math.sqrt(float(np.sum(a * a) * np.sum(b * b))))
    if rho <= 0.0:
        return 0.0
    return float(-1.0 / samples.rate_hz / math.log(min(rho, 0.999)))


def view_table(model: ObservationModel) -> str:
    """Markdown: one row per (distance, elevation) bin, per yaw bin the frames, missed frames, swaps and median
    pixel spread over the joints (a compact view of the model for docs/perception.md)."""
    names = ("front", "right", "back", "left") if model.shape[2] == 4 else [f"yaw{i}" for i in range(model.shape[2])]
    d_lab = _labels(model.distance_edges_m, "m", 1.0)
    e_lab = _labels(model.elevation_edges_rad, "deg", 180.0 / math.pi)
    head = "| distance | elevation | " + " | ".join(names) + " |"
    lines = [head, "|" + "---|" * (2 + len(names))]
    for i in range(model.shape[0]):
        for j in range(model.shape[1]):
            cells = [f"{model.frames[i, j, k]:.0f} fr, miss {100 * model.frame_miss[i, j, k]:.0f} %, swap "
                     f"{100 * model.swap[i, j, k]:.0f} %, {np.median(model.std_2d_px[i, j, k]):.1f} px"
                     for k in range(model.shape[2])]
            lines.append(f"| {d_lab[i]} | {e_lab[j]} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _labels(edges: np.ndarray, unit: str, factor: float) -> list[str]:
    e = [f"{v * factor:.3g}" for v in edges]
    if not e:
        return ["all"]
    return [f"< {e[0]} {unit}"] + [f"{a}-{b} {unit}" for a, b in zip(e[:-1], e[1:])] + [f">= {e[-1]} {unit}"]


__all__ = ["FIT_CLIPS", "Samples", "collect", "fit", "swapped_frames", "view_table", "orbits"]
