"""The detector in an experiment's loop: each filmed view rendered and its observation asked of a detector node.

An episode gets its own :class:`EpisodeDetector`: a fresh node (:class:`~activemocap.detector_link.DetectorLink`),
so its tracker starts from nothing, and a :class:`~sim_bridge.render_human.HumanScene` of the episode's
clip and seed (the body shape and clothes are the seed's). Every frame is sent once, in order, and the
episode waits for its observation: the same seed gives the same observations.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class DetectorLoopSettings:
    """What an episode's detector depends on: the node's ``[detector]`` table (nested dict, as
    ``cfg.section("detector")``), the rendering's degradations (``exposure_s``: motion blur, seconds;
    ``noise_std``: sensor noise, grey levels) and the frames' JPEG quality (1-100)."""

    detector_table: dict = field(default_factory=dict)
    exposure_s: float = 0.0
    noise_std: float = 0.0
    jpeg_quality: int = 85

    @classmethod
    def from_config(cls, cfg) -> "DetectorLoopSettings":
        """From ``[detector]`` and ``sim.render_exposure_s``, ``sim.render_noise_std``, ``sim.jpeg_quality``."""
        return cls(detector_table=cfg.section("detector"), exposure_s=float(cfg.get_key("sim.render_exposure_s")),
                   noise_std=float(cfg.get_key("sim.render_noise_std")), jpeg_quality=int(cfg.get_key("sim.jpeg_quality")))


class EpisodeDetector:
    """One episode's detector node and rendered human. ``joints_m`` (T, 15, 3) NED m: the clip's frames (the
    body is retargeted to them); ``name``: the clip's, for errors. :meth:`close` stops the node."""

    def __init__(self, joints_m: np.ndarray, seed: int, settings: DetectorLoopSettings, *, name: str = "") -> None:
        from activemocap.detector_link import DetectorLink
        from sim_bridge.render_human import HumanScene

        self.settings = settings
        self.scene = HumanScene(joints_m, seed, name=name, exposure_s=settings.exposure_s, noise_std=settings.noise_std)
        self.link = DetectorLink(detector_table=settings.detector_table or None)
        self.frames = 0
        self.found = 0

    def observe(self, frame, subject=None):
        """The node's :class:`~core.messages.ObservationMsg` of one :class:`~core.messages.FrameMsg`; ``subject``: the
        daemon's latest :class:`~core.messages.FusedPoseMsg` for the node's subject hint (None: none)."""
        msg = self.link.observe(frame, subject)
        self.frames += 1
        self.found += int(np.any(msg.confidence > 0))
        return msg

    def observe_capture(self, capture, world, subject=None):
        """The observation of a :class:`~sim_bridge.world.Capture` of ``world``, rendered as the bridge renders it
        (with the vehicle's and the subject's motion blur); ``subject`` as in :meth:`observe`."""
        from sim_bridge.render_human import frame_message

        return self.observe(frame_message(self.scene, capture, world, self.settings.jpeg_quality), subject)

    def observe_view(self, frame_id: int, timestamp_s: float, joints_m: np.ndarray, camera, intrinsics):
        """The observation of the subject posed on ``joints_m`` (15, 3) NED m seen from ``camera`` (a camera that
        does not move during the exposure: a teleported one), stamped ``timestamp_s``."""
        from core.messages import FrameMsg
        from sim_bridge.render import encode_jpeg
        from sim_bridge.render_human import sensor_noise

        image = sensor_noise(self.scene.render(joints_m, camera, intrinsics), self.settings.noise_std, self.scene.seed, frame_id)
        frame = FrameMsg(frame_id=int(frame_id), timestamp_s=float(timestamp_s), encoding="jpeg",
                         width_px=intrinsics.width_px, height_px=intrinsics.height_px,
                         image=encode_jpeg(image, self.settings.jpeg_quality), intrinsics=intrinsics, camera=camera,
                         source="experiment")
        return self.observe(frame)

    def counters(self) -> dict[str, int]:
        """``detector.frames``: frames rendered and detected; ``detector.found``: those in which it found the person."""
        return {"detector.frames": self.frames, "detector.found": self.found}

    def close(self) -> None:
        self.link.close()

    def __enter__(self) -> "EpisodeDetector":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
