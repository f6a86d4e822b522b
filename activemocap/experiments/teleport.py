"""The teleportation experiment of the paper (section 4, Table 1): pure core, no I/O.

Protocol (docs/planning.md):

* The subject follows a motion clip (5 Hz). At every frame the camera may teleport to one of C
  (18) candidates on a horizontal ring of radius 7 m around the subject's pelvis, at pelvis
  height, 20 degrees apart, looking at the pelvis. ``ring_centre = "subject"`` (default, the
  paper's setting: the rig is placed around the subject, like a multi-camera studio whose
  camera poses the planner knows) centres it on the true pelvis of the next frame;
  ``"forecast"`` on the planner's forecast pelvis (then an estimate that drifts drags the ring
  with it, and a policy that lets depth drift can lose the subject for good). A candidate is
  valid when the planner predicts every forecast joint in front of its camera and inside its
  image (the paper's rule for fixed cameras).
* Observations are the paper's noisy ground truth (:mod:`sim_bridge.observe`); the noise of
  frame t comes from ``default_rng([seed, 0, t])``, so every policy and every oracle trial sees
  the same noise draw for the same frame.
* Reconstruction: :class:`service.fusion.fuser.PoseFuser` over the last k + M observed frames
  (reconstruction weights), without the fuser's fixed anchor frames by default
  (``anchor_frames = 0``: the paper's window; with anchors, nearly parallel consecutive views, as
  constant rotation gives, let a depth error feed back through the anchors and grow without bound); the error of a decision is the mean per-joint position error (m)
  of the middle frame of that window after the chosen frame was observed (frame t for the
  window t-1, t, t+1), averaged over the decisions of the episode.
* Decision at frame t: the last k = 2 fused frames, forecast M = 1 frame, score the candidates
  (decision weights), let the policy choose. The oracle tries every valid candidate with the
  real next observation (a copy of the fuser) and keeps the lowest error; the expected-error
  oracle (``oracle-expected``) scores each with two other noise draws of that frame
  (``default_rng([seed, 2, t, d])``) instead, so it cannot pick the luckiest draw; in their episodes the
  rank correlation (Spearman) between the predicted uncertainty and the actual error across
  the valid candidates is recorded per decision.
* Seeds vary the noise and the starting viewpoint (``default_rng([seed, 1])``); the motion
  itself does not depend on the seed.
* With ``observations = "detector"`` each filmed view is rendered (the seed's body and clothes) and
  the real detector makes its observation (:mod:`activemocap.detector_loop`: a node of its own per
  episode, every frame once, in order); the oracles, which film every candidate of a frame, need the
  simulated observations.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from activemocap.detector_loop import DetectorLoopSettings
from core.camera import CameraPose, Intrinsics, camera_looking_at
from service.fusion.energy import EnergyWeights
from service.fusion.fuser import FuserSettings, PoseFuser
from service.fusion.ground import GroundSettings
from service.fusion.solver import SolverOptions
from service.planning.planner import PlannerSettings, forecast_window, score_decision
from service.planning.policy import Candidates, DecisionContext, NoValidCandidate, make_policy
from service.planning.uncertainty import visible_candidates
from core.skeleton import PELVIS, bone_lengths
from sim_bridge.motion import MotionClip
from sim_bridge.observe import ObservationNoise, simulate_observation


RING_CENTRES = ("subject", "forecast")
POLICIES = ("active", "random", "rotation-cw", "rotation-ccw", "angle", "oracle", "oracle-expected")
"""The experiment's policy names: the flight experiment's for those both have (constant rotation by its direction)."""
OBSERVATION_SOURCES = ("simulated", "detector")
"""Who makes the observations: the simulated noisy ground truth, or the detector on rendered frames."""


def teleport_policy(name: str, seed: int):
    """The policy ``name`` (one of :data:`POLICIES`) of an episode with ``seed``."""
    if name not in POLICIES:
        hint = " (the policy is now named rotation-cw or rotation-ccw)" if name == "rotation" else ""
        raise ValueError(f"teleport: unknown policy {name!r}{hint}; choose from {', '.join(POLICIES)}")
    if name.startswith("rotation-"):
        return make_policy("rotation", seed=seed, rotation_direction=name.removeprefix("rotation-"))
    return make_policy(name, seed=seed)


@dataclass(frozen=True)
class TeleportSettings:
    """Everything an episode depends on (config ``[teleport]``, ``[fusion]``, ``[planning]``, ``[observation]``)."""

    radius_m: float = 7.0
    num_candidates: int = 18
    planner: PlannerSettings = field(default_factory=PlannerSettings)
    reconstruction_weights: EnergyWeights = EnergyWeights()
    solver: SolverOptions = SolverOptions()
    lift_noise_std_m: float = 0.05
    noise: ObservationNoise = field(default_factory=ObservationNoise)
    intrinsics: Intrinsics = field(default_factory=Intrinsics)
    ring_centre: str = "subject"
    anchor_frames: int = 0
    ground: GroundSettings = GroundSettings()
    observations: str = "simulated"
    detector: DetectorLoopSettings = field(default_factory=DetectorLoopSettings)
    """With ``observations = "detector"``: the node's table and the rendering's settings."""

    def __post_init__(self) -> None:
        if self.observations not in OBSERVATION_SOURCES:
            raise ValueError(f"teleport.observations: must be one of {', '.join(OBSERVATION_SOURCES)}, got {self.observations!r}")
        if self.ring_centre not in RING_CENTRES:
            raise ValueError(f"teleport: ring_centre must be one of {RING_CENTRES}, got {self.ring_centre!r}")
        if self.anchor_frames < 0:
            raise ValueError(f"teleport: anchor_frames must be >= 0, got {self.anchor_frames}")
        if not np.isfinite(self.radius_m) or self.radius_m <= 0:
            raise ValueError(f"teleport: radius_m must be positive, got {self.radius_m!r}")
        if self.num_candidates < 2:
            raise ValueError(f"teleport: num_candidates must be >= 2, got {self.num_candidates}")

    @property
    def window_frames(self) -> int:
        """Frames of the reconstruction window (k + M)."""
        return self.planner.past_frames + self.planner.future_frames


def ring_bearings(num_candidates: int) -> np.ndarray:
    """(C,) bearings 0, 2 pi / C, ... radians (clockwise from north seen from above)."""
    return 2.0 * np.pi * np.arange(num_candidates) / num_candidates


def ring_candidates(center_m, radius_m: float, num_candidates: int) -> Candidates:
    """C candidates on a horizontal ring around ``center_m`` (3,) at its height, cameras looking at it (valid = all)."""
    center = np.asarray(center_m, dtype=float)
    bearing = ring_bearings(num_candidates)
    positions = center + radius_m * np.stack([np.cos(bearing), np.sin(bearing), np.zeros_like(bearing)], -1)
    cams = camera_looking_at(positions, np.broadcast_to(center, positions.shape))
    cams = CameraPose(cams.position_m[:, None], cams.rotation[:, None])
    return Candidates(positions, cams, np.ones(num_candidates, dtype=bool), bearing)


@dataclass(frozen=True)
class EpisodeResult:
    """One (clip, policy, seed) episode.

    * ``frame_errors_m`` (D,): error of each decision's middle frame; ``mean_error_m`` their mean.
    * ``evaluated_frames`` (D,): clip frame index of each error.
    * ``chosen`` (D,): candidate index per decision; ``camera_positions_m`` (T, 3) per frame;
      ``pelvis_m`` (T, 3) the true pelvis per frame.
    * ``rank_correlations`` (D',): Spearman correlations per decision (oracle episodes only).
    * ``candidate_scores`` / ``candidate_errors_m`` (D, C): predicted uncertainty and actual error of
      every candidate per decision (oracle episodes only, else (0, C); NaN for invalid candidates).
    * ``snapshot``: for one decision, candidate positions, predicted scores and actual errors (or None).
    """

    clip: str
    policy: str
    seed: int
    frame_errors_m: np.ndarray
    evaluated_frames: np.ndarray
    chosen: np.ndarray
    camera_positions_m: np.ndarray
    pelvis_m: np.ndarray
    rank_correlations: np.ndarray
    snapshot: dict | None
    candidate_scores: np.ndarray
    candidate_errors_m: np.ndarray

    @property
    def mean_error_m(self) -> float:
        return float(np.mean(self.frame_errors_m))


def spearman(a, b) -> float | None:
    """Spearman rank correlation of two (n,) arrays (average ranks for ties); None when either is constant or n < 3."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.size < 3 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return None

    def ranks(x):
        order = np.argsort(x, kind="stable")
        r = np.empty(x.size)
        r[order] = np.arange(x.size, dtype=float)
        for v in np.unique(x):  # average ranks of ties
            tie = x == v
            if np.count_nonzero(tie) > 1:
                r[tie] = r[tie].mean()
        return r

    ra, rb = ranks(a), ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    return float(np.sum(ra * rb) / np.sqrt(np.sum(ra * ra) * np.sum(rb * rb)))


def _middle_error(result, truth: np.ndarray, frame: int) -> float:
    """Mean per-joint error (m) of the fused window's middle frame; ``frame`` is the window's last frame."""
    n = result.poses_m.shape[0]
    clip_frame = frame - (n - 1) + result.middle_index
    return float(np.mean(np.linalg.norm(result.poses_m[result.middle_index] - truth[clip_frame], axis=-1)))


class EpisodeRecording:
    """One teleport episode as a flight recording (MCAP, docs/viewer.md): the camera teleported from ring
    viewpoint to ring viewpoint is the "vehicle"; each decision's ring is the plan (one step per candidate)."""

    def __init__(self, path, policy_name: str) -> None:
        from core.messages import Keys
        from service.recording.mcap_file import McapRecorder

        self.keys = Keys()
        self.policy = policy_name
        self.recorder = McapRecorder(path, self.keys.prefix, metadata={"experiment": "teleport", "policy": policy_name})

    def frame(self, observation, truth_m: np.ndarray) -> None:
        from core.messages import GroundTruthMsg, ObservationMsg, VehicleMsg

        cam, t = observation.camera, float(observation.timestamp_s)
        axis = cam.rotation[:, 2]  # the optical axis in NED
        yaw, pitch = float(np.arctan2(axis[1], axis[0])), float(np.arctan2(-axis[2], np.hypot(axis[0], axis[1])))
        k = self.keys
        self.recorder.write(k.observation, ObservationMsg.from_observation(observation, source="teleport"))
        self.recorder.write(k.ground_truth, GroundTruthMsg(observation.frame_id, t, truth_m, cam, cam.position_m, yaw, pitch,
                                                           t, "teleport"))
        self.recorder.write(k.vehicle, VehicleMsg(t, cam.position_m, np.zeros(3), yaw, "TELEPORT", True))

    def fused(self, frame: int, result) -> None:
        from core.messages import FusedPoseMsg

        self.recorder.write(self.keys.fused_pose, FusedPoseMsg(frame, float(result.times_s[-1]), result.poses_m[-1]))

    def decision(self, frame: int, time_s: float, ring: Candidates, uncertainty, index: int, window) -> None:
        from core.messages import PlanMsg, WindowMsg

        valid = np.asarray(ring.valid, dtype=bool)
        scores = np.zeros(valid.size) if uncertainty is None else np.clip(np.nan_to_num(uncertainty, posinf=1e300), -1e300, 1e300)
        names = [f"{np.degrees(b) % 360:.0f} deg" for b in ring.bearing_rad]
        self.recorder.write(self.keys.plan, PlanMsg(frame, time_s, names, np.asarray(ring.positions_m)[:, None, :], scores,
                                                    valid, index if valid[index] else -1, self.policy))
        times = np.concatenate([window.past.times_s, window.future_times_s])
        self.recorder.write(self.keys.window, WindowMsg(frame, time_s, times, window.poses_m, window.num_past - 1, np.zeros(3), 0.0))

    def close(self):
        return self.recorder.close()


def run_episode(clip: MotionClip, policy_name: str, seed: int, settings: TeleportSettings = TeleportSettings(),
                snapshot_decision: int | None = None, record_path=None) -> EpisodeResult:
    """Run one episode of ``policy_name`` on ``clip`` (at its own rate; T >= k + 2 frames).

    ``record_path``: also write the episode as an MCAP recording there (:class:`EpisodeRecording`).
    """
    detector = None
    if settings.observations == "detector":
        if teleport_policy(policy_name, seed).needs_oracle:
            raise ValueError(f"teleport: the {policy_name} policy films every candidate of a frame, which needs the "
                             f"simulated observations, not the detector")
        from activemocap.detector_loop import EpisodeDetector

        detector = EpisodeDetector(clip.joints_m, seed, settings.detector, name=clip.name)
    recording = EpisodeRecording(record_path, policy_name) if record_path is not None else None
    try:
        return _run_episode(clip, policy_name, seed, settings, snapshot_decision, recording, detector)
    finally:
        if recording is not None:
            recording.close()
        if detector is not None:
            detector.close()


def _run_episode(clip: MotionClip, policy_name: str, seed: int, settings: TeleportSettings, snapshot_decision: int | None,
                 recording: EpisodeRecording | None, detector=None) -> EpisodeResult:
    truth = clip.joints_m
    n_frames = truth.shape[0]
    k, m = settings.planner.past_frames, settings.planner.future_frames
    if n_frames < k + 2:
        raise ValueError(f"teleport: clip {clip.name!r} has {n_frames} frames, need at least {k + 2}")
    lengths = bone_lengths(truth[0])
    fuser = PoseFuser(
        lengths,
        FuserSettings(past_frames=k + m, future_frames=0, weights=settings.reconstruction_weights,
                      solver=settings.solver, lift_noise_std_m=settings.lift_noise_std_m, anchor_frames=settings.anchor_frames,
                      ground=settings.ground),
    )
    policy = teleport_policy(policy_name, seed)
    start = int(np.random.default_rng([seed, 1]).integers(settings.num_candidates))
    bearings = ring_bearings(settings.num_candidates)
    policy.reset(float(bearings[start]))
    needs_scores = policy.needs_uncertainty or policy.needs_oracle

    def observe(frame: int, camera: CameraPose, draw: int | None = None):
        rng = np.random.default_rng([seed, 0, frame] if draw is None else [seed, 2, frame, draw])
        return simulate_observation(truth[frame], camera, settings.intrinsics, settings.noise, rng, float(clip.times_s[frame]), frame)

    def take(frame: int, camera: CameraPose):
        """The frame actually filmed (by the detector, where it is in the loop): fused (and recorded)."""
        if detector is None:
            obs = observe(frame, camera)
        else:
            obs = detector.observe_view(frame, float(clip.times_s[frame]), truth[frame], camera,
                                        settings.intrinsics).to_observation()
        result = fuser.update(obs)
        if recording is not None:
            recording.frame(obs, truth[frame])
            recording.fused(frame, result)
        return result

    camera_positions = np.zeros((n_frames, 3))
    for frame in range(k):
        ring = ring_candidates(truth[frame, PELVIS], settings.radius_m, settings.num_candidates)
        camera_positions[frame] = ring.positions_m[start]
        take(frame, ring.cameras[start, 0])
    current_bearing = float(bearings[start])
    errors, frames, chosen, correlations, all_scores, all_errors = [], [], [], [], [], []
    snapshot = None
    for decision, frame in enumerate(range(k - 1, n_frames - 1)):
        result = fuser.last_result
        window = forecast_window(result.window, result.poses_m, settings.planner)
        centre = truth[frame + 1, PELVIS] if settings.ring_centre == "subject" else window.poses_m[window.num_past, PELVIS]
        ring = ring_candidates(centre, settings.radius_m, settings.num_candidates)
        cams = ring.cameras
        if needs_scores:
            scores = score_decision(window, cams, settings.planner)
            visible, uncertainty = scores.visible, scores.scores
        else:
            visible, uncertainty = visible_candidates(window, cams, settings.planner.uncertainty.visibility_margin_px), None
        candidates = ring.with_valid(visible)

        def evaluate(index: int, draw: int | None = None, _cams=cams, _frame=frame + 1) -> float:
            trial = copy.deepcopy(fuser)
            return _middle_error(trial.update(observe(_frame, _cams[index, 0], draw)), truth, _frame)

        context = DecisionContext(candidates, current_bearing, uncertainty, evaluate if policy.needs_oracle else None)
        try:
            index = policy.choose(context)
        except NoValidCandidate:
            index = int(np.argmin(np.abs(np.angle(np.exp(1j * (bearings - current_bearing))))))
        if policy.needs_oracle:
            actual = policy.last_errors_m
            valid = np.isfinite(actual)
            rho = spearman(uncertainty[valid], actual[valid])
            all_scores.append(np.where(valid, uncertainty, np.nan))
            all_errors.append(np.where(valid, actual, np.nan))
            if rho is not None:
                correlations.append(rho)
            if snapshot_decision is not None and decision == snapshot_decision:
                snapshot = {
                    "frame": frame + 1,
                    "candidate_positions_m": ring.positions_m.tolist(),
                    "subject_m": window.poses_m[window.num_past, PELVIS].tolist(),
                    "uncertainty": uncertainty.tolist(),
                    "actual_error_m": np.where(valid, actual, np.nan).tolist(),
                    "valid": valid.tolist(),
                    "previous_bearing_rad": current_bearing,
                    "spearman": rho,
                }
        if recording is not None:
            recording.decision(frame, float(clip.times_s[frame]), candidates, uncertainty, index, window)
        result = take(frame + 1, cams[index, 0])
        camera_positions[frame + 1] = ring.positions_m[index]
        current_bearing = float(ring.bearing_rad[index])
        errors.append(_middle_error(result, truth, frame + 1))
        frames.append(frame + 1 - (result.poses_m.shape[0] - 1) + result.middle_index)
        chosen.append(index)
    return EpisodeResult(
        clip=clip.name, policy=policy_name, seed=seed,
        frame_errors_m=np.asarray(errors), evaluated_frames=np.asarray(frames, dtype=int), chosen=np.asarray(chosen, dtype=int),
        camera_positions_m=camera_positions, pelvis_m=np.array(truth[:, PELVIS]),
        rank_correlations=np.asarray(correlations), snapshot=snapshot,
        candidate_scores=np.asarray(all_scores).reshape(-1, settings.num_candidates),
        candidate_errors_m=np.asarray(all_errors).reshape(-1, settings.num_candidates),
    )


@dataclass(frozen=True)
class ExperimentResult:
    """All episodes of an experiment, with the per-(clip, policy) summary."""

    episodes: tuple[EpisodeResult, ...]
    clips: tuple[str, ...]
    policies: tuple[str, ...]
    seeds: tuple[int, ...]

    def summary(self) -> dict[str, dict[str, dict[str, float]]]:
        """{clip: {policy: {"mean_m", "std_m", "seeds"}}}: mean and std over seeds of the episode means."""
        out: dict[str, dict[str, dict[str, float]]] = {}
        for clip in self.clips:
            out[clip] = {}
            for policy in self.policies:
                values = [e.mean_error_m for e in self.episodes if e.clip == clip and e.policy == policy]
                if values:
                    out[clip][policy] = {"mean_m": float(np.mean(values)), "std_m": float(np.std(values)), "seeds": len(values)}
        return out

    def rank_correlation(self) -> dict[str, dict[str, float]]:
        """{clip: {"mean", "std", "decisions"}}: Spearman correlation of predicted uncertainty and actual error."""
        out = {}
        for clip in self.clips:
            values = np.concatenate([e.rank_correlations for e in self.episodes if e.clip == clip] or [np.empty(0)])
            if values.size:
                out[clip] = {"mean": float(values.mean()), "std": float(values.std()), "decisions": int(values.size)}
        return out


def episode_job(job) -> EpisodeResult:
    """An executor's job of :func:`plan_episodes`: ``(clip, policy, seed, settings, snapshot_decision, record_path)``."""
    clip, policy, seed, settings, snapshot, record_path = job
    return run_episode(clip, policy, seed, settings, snapshot, record_path)


def plan_episodes(clips: Sequence[MotionClip], policies: Sequence[str], seeds: Sequence[int], settings: TeleportSettings,
                  snapshot_decision: int | None, cfg, record_dir=None) -> list:
    """Every (clip, policy, seed) episode as a :class:`~activemocap.experiments.sweep.Planned`, keyed by the clip's
    content, the policy, the seed and the effective config ``cfg`` (the oracle's first seed takes the snapshot;
    ``record_dir``: each episode's recording there, ``{clip}_{policy}_seed{N}.mcap``)."""
    from pathlib import Path

    from activemocap.experiments.sweep import Planned, clip_hash, content_hash, episode_key

    config_hash = content_hash({"experiment": "teleport", "config": cfg.as_dict(), "snapshot_decision": snapshot_decision})
    out = []
    for clip in clips:
        content = clip_hash(clip.joints_m, clip.times_s)
        for policy in policies:
            teleport_policy(policy, 0)  # a wrong name fails here, before any episode
            for seed in seeds:
                snap = snapshot_decision if (seed == seeds[0] and policy == "oracle") else None
                record = None if record_dir is None else str(Path(record_dir) / f"{clip.name}_{policy}_seed{int(seed)}.mcap")
                out.append(Planned(episode_key(content, policy, int(seed), config_hash), f"{clip.name}/{policy}/seed {int(seed)}",
                                   (clip, policy, int(seed), settings, snap, record)))
    return out


def run_experiment(
    clips: Sequence[MotionClip],
    policies: Sequence[str],
    seeds: Sequence[int],
    settings: TeleportSettings = TeleportSettings(),
    progress: Callable[[EpisodeResult], None] | None = None,
    snapshot_decision: int | None = None,
) -> ExperimentResult:
    """Every (clip, policy, seed) episode, in that order; ``progress`` is called after each."""
    episodes = []
    for clip in clips:
        for policy in policies:
            for seed in seeds:
                snap = snapshot_decision if (seed == seeds[0] and policy == "oracle") else None
                episode = run_episode(clip, policy, int(seed), settings, snap)
                episodes.append(episode)
                if progress is not None:
                    progress(episode)
    return ExperimentResult(tuple(episodes), tuple(c.name for c in clips), tuple(policies), tuple(int(s) for s in seeds))
