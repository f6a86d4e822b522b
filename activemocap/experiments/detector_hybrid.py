"""Hybrid observations of the flight experiment: which part of the detector's error costs the fused pose what.

With ``flight_experiment.observations = "detector"`` every frame is rendered and detected;
``flight_experiment.detector_hybrid`` then mixes the detector's observation with what the world knows
(the same episode, seed and frames), to take the detector's error apart (docs/perception.md):

* "none": the detector's observation as it is (the product's path);
* "simulated-lift": the detector's 2D joints with the world's simulated lift (the true lift plus the
  configured ``[observation]`` noise) and its confidences, left and right exchanged where the detector's 2D
  joints are (:func:`swapped_against_truth`: a lift that contradicts its own frame's 2D joints throws the
  window off, which no detector's lift does);
* "simulated-depth": the detector's observation with its lift's depth (camera z) taken from the simulated
  lift, brought to the detector's lift's scale (a least-squares fit of the two lifts' x and y), exchanged
  as in "simulated-lift": what the detector's lift costs through its depth alone;
* "simulated-2d": the world's simulated 2D joints (and confidences) with the detector's lift;
* "unbiased-2d": the detector's 2D joints less the pixel shift of fixed per-joint torso-frame offsets
  (``detector_offsets_file``, :mod:`core.joint_offsets`) placed on the true joints: the detector without
  the part of its error that is a fixed offset on the body, an oracle;
* "model-confidence": the detector's observation with each joint's 2D and lift confidence set from the
  learned model's spreads at the true view (``observation.model_file``): ``min(1, (sigma_sim / sigma)^2)``,
  ``sigma_sim`` the configured simulated noise the fusion's weights are tuned for.

A frame in which the detector found nobody stays empty in every hybrid, so the misses are the detector's.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from core.observation_model import MIRROR
from core.skeleton import PELVIS

DETECTOR_HYBRIDS = ("none", "simulated-lift", "simulated-depth", "simulated-2d", "unbiased-2d", "model-confidence")


class HybridError(ValueError):
    """A hybrid's input (its offsets file) is missing or malformed; the message names it."""


def swapped_against_truth(msg, capture) -> bool:
    """Whether the detection's sided joints fit the truth's projection better with left and right exchanged (the
    median pixel distance below :data:`activemocap.observation_fit.SWAP_RATIO` times the labelled one)."""
    from activemocap.observation_fit import SWAP_RATIO
    from core.camera import project
    from service.fusion.swap import SIDED

    truth = project(capture.joints_m, capture.camera, msg.intrinsics)
    seen = (msg.confidence > 0) & (msg.confidence[MIRROR] > 0)
    use = SIDED[seen[SIDED]]
    if use.size < 4:
        return False
    err = np.linalg.norm(msg.keypoints_px - truth, axis=-1)[use]
    err_swapped = np.linalg.norm(msg.keypoints_px[MIRROR] - truth, axis=-1)[use]
    return bool(np.median(err_swapped) < SWAP_RATIO * np.median(err))


def load_offsets(path: str | Path) -> np.ndarray:
    """(15, 3) torso-frame offsets (m) of a joint offsets file (:func:`core.joint_offsets.load_joint_offsets`)."""
    from core.joint_offsets import load_joint_offsets
    from core.observation import InputError

    try:
        return load_joint_offsets(path).offsets_m
    except InputError as exc:
        raise HybridError(f"flight_experiment.detector_offsets_file: {exc}") from None


@dataclasses.dataclass(frozen=True)
class Hybrid:
    """One episode's mix: ``kind`` of :data:`DETECTOR_HYBRIDS`; ``offsets_m`` (15, 3) for "unbiased-2d";
    ``model`` (:class:`core.observation_model.ObservationModel`) and the simulated spreads ``sigma_2d_px``,
    ``sigma_3d_m`` for "model-confidence"."""

    kind: str
    offsets_m: np.ndarray | None = None
    model: object = None
    sigma_2d_px: float = 3.0
    sigma_3d_m: float = 0.05

    def mix(self, msg, capture):
        """The :class:`~core.messages.ObservationMsg` to give the daemon for the detector's ``msg`` of ``capture``."""
        from core.camera import world_to_camera
        from core.joint_offsets import offset_pixels

        if self.kind == "none" or not np.any(msg.confidence > 0):
            return msg
        sim = capture.observation
        if self.kind == "simulated-lift":
            lift, lift_conf = np.array(sim.lift_m), np.array(sim.lift_confidence)
            if swapped_against_truth(msg, capture):
                lift, lift_conf = lift[MIRROR], lift_conf[MIRROR]
            return dataclasses.replace(msg, lift_m=lift, lift_confidence=lift_conf)
        if self.kind == "simulated-depth":
            sim_lift = np.array(sim.lift_m) - np.asarray(sim.lift_m)[PELVIS]
            if swapped_against_truth(msg, capture):
                sim_lift = sim_lift[MIRROR]
            lift = np.array(msg.lift_m)
            use = (msg.lift_confidence > 0) & (np.asarray(sim.lift_confidence) > 0)
            scale = float(np.sum(lift[use, :2] * sim_lift[use, :2]) / max(float(np.sum(sim_lift[use, :2] ** 2)), 1e-12))
            lift[:, 2] = scale * sim_lift[:, 2]
            return dataclasses.replace(msg, lift_m=lift, lift_confidence=np.where(use, msg.lift_confidence, 0.0))
        if self.kind == "simulated-2d":
            return dataclasses.replace(msg, keypoints_px=np.array(sim.keypoints_px), confidence=np.array(sim.confidence))
        if self.kind == "unbiased-2d":
            joints_cam = world_to_camera(capture.joints_m, capture.camera)
            shift = offset_pixels(joints_cam, self.offsets_m, msg.intrinsics.focal_px)
            return dataclasses.replace(msg, keypoints_px=msg.keypoints_px - shift)
        if self.kind == "model-confidence":
            view = self.model.lookup(capture.camera.position_m, capture.joints_m)
            c2 = np.minimum(1.0, (self.sigma_2d_px / view.std_2d_px) ** 2)
            c3 = np.minimum(1.0, (self.sigma_3d_m / view.std_3d_m) ** 2)
            return dataclasses.replace(msg, confidence=np.where(msg.confidence > 0, c2, 0.0),
                                       lift_confidence=np.where(msg.lift_confidence > 0, c3, 0.0))
        raise HybridError(f"flight_experiment.detector_hybrid: {self.kind!r} is not one of {', '.join(DETECTOR_HYBRIDS)}")


def hybrid_from_config(kind: str, offsets_file: str, cfg) -> Hybrid:
    """The episode's :class:`Hybrid` of ``kind`` (its inputs read from ``offsets_file`` and ``cfg``'s ``[observation]``)."""
    if kind not in DETECTOR_HYBRIDS:
        raise HybridError(f"flight_experiment.detector_hybrid: {kind!r} is not one of {', '.join(DETECTOR_HYBRIDS)}")
    if kind == "unbiased-2d":
        if not offsets_file:
            raise HybridError('flight_experiment.detector_hybrid = "unbiased-2d" needs flight_experiment.detector_offsets_file')
        return Hybrid(kind, offsets_m=load_offsets(offsets_file))
    if kind == "model-confidence":
        from core.observation_model import load_observation_model

        return Hybrid(kind, model=load_observation_model(str(cfg.get_key("observation.model_file"))),
                      sigma_2d_px=float(cfg.get_key("observation.noise_2d_std_px")),
                      sigma_3d_m=float(cfg.get_key("observation.noise_3d_std_m")))
    return Hybrid(kind)
