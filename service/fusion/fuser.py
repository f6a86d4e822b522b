"""The sliding-window pose fuser the daemon calls once per observation.

The window holds the last k observed frames (the current one included) and M future frames
that only smoothness and bone lengths constrain (the paper's forecast). Each update:

1. First frame: back-project the 2D joints to the depth matching an average human; place the
   scaled lift at that pelvis and slide it (translation only) until it reprojects onto the 2D
   joints; then refine with the single-frame energy (no smoothness: one frame).
2. Later frames: warm start from the previous MAP window: drop the oldest frame when the window
   is full, keep the others, and extrapolate the new current frame and the future frames at the
   constant velocity of the previous window's last two observed frames.
3. Levenberg-Marquardt MAP solve (:func:`service.fusion.solver.solve_map`). Optionally
   (``anchor_frames`` > 0) the MAP poses of the last frames that left the window stay as fixed
   anchors of the smoothness term, a fixed-lag smoother. Off by default: an anchor carries the
   previous window's depth error into the next one as a constant, and over long episodes (an
   abrupt reversal of the motion, or views 20 degrees apart) that feedback runs away to metres.

A team's other drones film the same subject: :meth:`PoseFuser.add_views` takes their
observations; every window built from then on holds each of them that lies within
``max_slot_offset_s`` of one of its observed frames as an extra view of that frame
(:mod:`service.fusion.slots`, docs/fusion.md "Several cameras"). Without them every window is
exactly the single-camera one.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from service.fusion.energy import EnergyWeights
from service.fusion.ground import GroundSettings, with_ground_contact
from service.fusion.initialise import anchored_lift_pose
from service.fusion.solver import SolveResult, SolverOptions, solve_map
from service.fusion.slots import assign_slots
from service.fusion.window import ExtraViews, PreparedFrame, WindowData, frame_interval, prepare_frame, window_from_frames
from core.observation import InputError, Observation, checked_array
from core.skeleton import NUM_BONES, PELVIS


@dataclass(frozen=True)
class FusionResult:
    """One fused window.

    * ``poses_m`` (F, 15, 3) NED, oldest first; ``times_s`` (F,).
    * ``current_index``: index of the latest observed frame; ``middle_index``: (F - 1) // 2,
      the frame the paper evaluates.
    * ``converged``, ``reason`` (empty when converged), ``iterations``, ``cost`` (final energy).
    * ``window``: the :class:`WindowData` that was solved (what the planner builds on).
    """

    poses_m: np.ndarray
    times_s: np.ndarray
    current_index: int
    middle_index: int
    converged: bool
    reason: str
    iterations: int
    cost: float
    window: WindowData

    @property
    def current_pose_m(self) -> np.ndarray:
        """(15, 3) pose of the latest observed frame."""
        return self.poses_m[self.current_index]

    @property
    def future_poses_m(self) -> np.ndarray:
        """(M, 15, 3) forecast poses after the current frame."""
        return self.poses_m[self.current_index + 1 :]


@dataclass(frozen=True)
class FuserSettings:
    """Window sizes, weights and solver settings of a :class:`PoseFuser` (config ``[fusion]``)."""

    past_frames: int = 6
    future_frames: int = 3
    weights: EnergyWeights = EnergyWeights()
    solver: SolverOptions = SolverOptions()
    lift_noise_std_m: float = 0.05
    """Per-coordinate noise std of the lift, metres, for the de-biased lift scale (0 = plain least squares)."""
    anchor_frames: int = 0
    """How many MAP poses of frames that left the window stay as fixed smoothness anchors (0 = none)."""
    ground: GroundSettings = GroundSettings()
    """The ground under the subject (its term counts with ``weights.ground``)."""
    max_slot_offset_s: float | None = None
    """How far another member's observation may lie from the frame it is assigned to, seconds
    (config ``team.max_slot_offset_s``); None = half the window's frame interval."""
    max_pending_views: int = 256
    """How many other members' observations the fuser holds at most (the oldest go first)."""
    restart_gap_s: float = 1.0
    """A frame that comes more than this after the previous one starts the window anew, seconds (0 = never).
    Across a long gap (a link loss, the subject out of view) a smoothness prior ties the frames after it to
    a motion that no longer holds, and the warm start extrapolates the old velocity over the whole gap."""
    swap_ratio: float = 0.0
    """The left/right swap test (:func:`service.fusion.swap.swap_test`) against the previous window's forecast:
    a frame whose sides fit it better than this ratio exchanged is exchanged before it is fused (0 = no test)."""

    def __post_init__(self) -> None:
        if self.past_frames < 1:
            raise ValueError(f"fuser settings: past_frames must be >= 1, got {self.past_frames}")
        if self.future_frames < 0:
            raise ValueError(f"fuser settings: future_frames must be >= 0, got {self.future_frames}")
        if self.anchor_frames < 0:
            raise ValueError(f"fuser settings: anchor_frames must be >= 0, got {self.anchor_frames}")
        if not np.isfinite(self.lift_noise_std_m) or self.lift_noise_std_m < 0:
            raise ValueError(f"fuser settings: lift_noise_std_m must be >= 0, got {self.lift_noise_std_m}")
        if self.max_slot_offset_s is not None and (not np.isfinite(self.max_slot_offset_s) or self.max_slot_offset_s < 0):
            raise ValueError(f"fuser settings: max_slot_offset_s must be >= 0 or None, got {self.max_slot_offset_s}")
        if self.max_pending_views < 0:
            raise ValueError(f"fuser settings: max_pending_views must be >= 0, got {self.max_pending_views}")
        if not np.isfinite(self.restart_gap_s) or self.restart_gap_s < 0:
            raise ValueError(f"fuser settings: restart_gap_s must be >= 0, got {self.restart_gap_s}")
        if not (np.isfinite(self.swap_ratio) and 0.0 <= self.swap_ratio <= 1.0):
            raise ValueError(f"fuser settings: swap_ratio must be in [0, 1], got {self.swap_ratio}")

    @classmethod
    def from_config(cls, cfg, rate_hz: float | None = None) -> "FuserSettings":
        """From a :class:`config.Config` (``fusion`` and ``fusion.reconstruction_weights``) for frames at
        ``rate_hz`` (default ``daemon.frame_rate_hz``): the window's seconds become frames here."""
        fusion = cfg.section("fusion")
        rate = float(cfg.get_key("daemon.frame_rate_hz") if rate_hz is None else rate_hz)
        return cls(
            past_frames=max(1, int(round(float(fusion["past_window_s"]) * rate))),
            future_frames=max(0, int(round(float(fusion["future_window_s"]) * rate))),
            weights=EnergyWeights.from_config(fusion["reconstruction_weights"], fusion["normalisation"], fusion["smoothness_order"]),
            solver=SolverOptions.from_config(fusion),
            lift_noise_std_m=float(fusion["lift_noise_std_m"]),
            anchor_frames=int(fusion["anchor_frames"]),
            ground=GroundSettings.from_config(fusion["ground"]),
            restart_gap_s=float(fusion["restart_gap_s"]),
            swap_ratio=float(fusion["swap_ratio"]),
        )


class PoseFuser:
    """Sliding-window MAP fusion of observations into 3D poses.

    ``bone_lengths_m`` (14,): the subject's calibrated bone lengths. Not thread-safe; one
    instance per subject.
    """

    def __init__(self, bone_lengths_m, settings: FuserSettings = FuserSettings()):
        self.bone_lengths_m = checked_array("bone_lengths_m", bone_lengths_m, (NUM_BONES,))
        if np.any(self.bone_lengths_m <= 0):
            raise InputError("bone_lengths_m: must be positive")
        self.settings = settings
        self._frames: deque[PreparedFrame] = deque(maxlen=settings.past_frames)  # the window's observations, prepared once
        self._previous: FusionResult | None = None
        self._anchors: deque[np.ndarray] = deque(maxlen=settings.anchor_frames)
        self._views: list[_PendingView] = []  # other members' observations, prepared once, oldest arrival first
        self._views_used = 0
        self._views_rejected = 0
        self.restarts = 0
        """How many times a long gap started the window anew (:attr:`FuserSettings.restart_gap_s`)."""
        self.swaps = 0
        """How many frames the swap test exchanged left for right (:attr:`FuserSettings.swap_ratio`)."""

    def reset(self) -> None:
        """Forget the window and the other members' observations (the next observation is a first frame again)."""
        self._frames.clear()
        self._anchors.clear()
        self._previous = None
        self._views.clear()

    @property
    def view_counts(self) -> dict[str, int]:
        """Other members' observations: ``pending`` (held for this or later windows), ``used`` (in at
        least one window, counted when they leave the fuser) and ``rejected`` (left without ever
        fitting a frame: more than the slot tolerance from every frame, or pushed out of the buffer)."""
        return {"pending": len(self._views), "used": self._views_used, "rejected": self._views_rejected}

    def add_views(self, observations: Sequence[Observation]) -> int:
        """Hold other members' observations (any order, their own cameras and intrinsics) for the windows to come.

        From the next :meth:`update` on, each one that lies within the slot tolerance of an observed
        frame of the window is fused as an extra view of the nearest one, for as long as that frame
        stays in the window. Returns how many were rejected at once: older than the current window's
        first frame by more than the tolerance (the window only moves on). InputError names a bad item.
        """
        if isinstance(observations, (str, bytes)) or not isinstance(observations, Sequence):
            raise InputError(f"observations: expected a sequence of Observation, got {type(observations).__name__}")
        for i, o in enumerate(observations):
            if not isinstance(o, Observation):
                raise InputError(f"observations[{i}]: expected an Observation, got {type(o).__name__}")
        oldest = self._oldest_admissible_s()
        rejected = 0
        for o in observations:
            if o.timestamp_s < oldest:
                rejected += 1
                continue
            self._views.append(_PendingView(prepare_frame(o, self.bone_lengths_m, self.settings.lift_noise_std_m)))
        overflow = len(self._views) - self.settings.max_pending_views
        if overflow > 0:
            self._retire(self._views[:overflow])
            del self._views[:overflow]
        self._views_rejected += rejected
        return rejected

    @property
    def last_result(self) -> FusionResult | None:
        return self._previous

    def update(self, observation: Observation) -> FusionResult:
        """Add one observation (later than the previous one) and solve the window; InputError on bad input."""
        if not isinstance(observation, Observation):
            raise InputError(f"observation: expected an Observation, got {type(observation).__name__}")
        if self._frames:
            last = self._frames[-1].observation
            if observation.timestamp_s <= last.timestamp_s:
                raise InputError(
                    f"timestamp_s: {observation.timestamp_s} is not after the previous frame's {last.timestamp_s}"
                )
            if observation.intrinsics != last.intrinsics:
                raise InputError("intrinsics: differ from the previous frame's (reset the fuser first)")
            gap = self.settings.restart_gap_s
            if gap > 0 and observation.timestamp_s - last.timestamp_s > gap:
                self._frames.clear()
                self._anchors.clear()
                self._previous = None
                self.restarts += 1
        if self.settings.swap_ratio > 0 and self._previous is not None:
            observation = self._swap_tested(observation, self._previous)
        full = len(self._frames) == self._frames.maxlen
        if full and self._previous is not None and self._anchors.maxlen:
            self._anchors.append(self._previous.poses_m[0])
        frame = prepare_frame(observation, self.bone_lengths_m, self.settings.lift_noise_std_m)
        self._frames.append(frame)
        window = window_from_frames(
            self._frames, num_future=self.settings.future_frames,
            anchor_poses_m=np.array(self._anchors) if self._anchors else None,
            extra_views=self._window_views() if self._views else None,
        )
        if self.settings.weights.ground > 0:
            window = with_ground_contact(window, self.settings.ground)
        if self._previous is None:
            initial = self._first_frame(frame, window)
        else:
            initial = self._warm_start(self._previous, window, dropped_oldest=full)
        solved = solve_map(window, self.settings.weights, initial, self.settings.solver)
        result = self._result(window, solved)
        self._previous = result
        return result

    def _swap_tested(self, observation: Observation, prev: FusionResult) -> Observation:
        """The observation, its sides exchanged where the previous window's pose nearest its time says so."""
        from service.fusion.swap import swap_test

        nearest = int(np.argmin(np.abs(prev.times_s - observation.timestamp_s)))
        observation, exchanged = swap_test(observation, prev.poses_m[nearest], self.settings.swap_ratio)
        self.swaps += int(exchanged)
        return observation

    def _slot_tolerance_s(self, frame_times_s: np.ndarray) -> float:
        if self.settings.max_slot_offset_s is not None:
            return self.settings.max_slot_offset_s
        return 0.5 * frame_interval(frame_times_s)

    def _oldest_admissible_s(self) -> float:
        """The earliest time an observation of another member can still be fused at (-inf before the first frame)."""
        if not self._frames:
            return -np.inf
        times = np.array([f.observation.timestamp_s for f in self._frames])
        return float(times[0]) - self._slot_tolerance_s(times)

    def _window_views(self) -> ExtraViews | None:
        """The pending views that fit the observed frames now in the window (nearest frame within the
        tolerance), after retiring those too old for it."""
        times = np.array([f.observation.timestamp_s for f in self._frames])
        tolerance = self._slot_tolerance_s(times)
        view_times = np.array([v.frame.observation.timestamp_s for v in self._views])
        stale = view_times < times[0] - tolerance
        if stale.any():
            self._retire([v for v, old in zip(self._views, stale) if old])
            self._views = [v for v, old in zip(self._views, stale) if not old]
            view_times = view_times[~stale]
        assigned = assign_slots(view_times, times, tolerance)
        taken = assigned.accepted_indices
        if taken.size == 0:
            return None
        for i in taken:
            self._views[i].used = True
        return ExtraViews.from_frames([self._views[i].frame for i in taken], assigned.slot[taken])

    def _retire(self, views: list[_PendingView]) -> None:
        used = sum(v.used for v in views)
        self._views_used += used
        self._views_rejected += len(views) - used

    def _first_frame(self, frame: PreparedFrame, window: WindowData) -> np.ndarray:
        pose = anchored_lift_pose(frame.observation, self.bone_lengths_m, self.settings.lift_noise_std_m)
        single = window_from_frames([frame])
        if self.settings.weights.ground > 0:
            single = with_ground_contact(single, self.settings.ground)
        refined = solve_map(single, self.settings.weights, pose[None], self.settings.solver).poses_m[0]
        return np.broadcast_to(refined, (window.num_frames,) + refined.shape).copy()

    def _warm_start(self, prev: FusionResult, window: WindowData, dropped_oldest: bool) -> np.ndarray:
        """Previous observed poses (shifted), then the new frames: pelvis at constant velocity, shape from the new lift."""
        observed = prev.poses_m[: prev.current_index + 1]
        if dropped_oldest:
            observed = observed[1:]
        last = prev.poses_m[prev.current_index]
        velocity = last - prev.poses_m[prev.current_index - 1] if prev.current_index >= 1 else np.zeros_like(last)
        steps = np.arange(1, self.settings.future_frames + 2)[:, None, None]
        extrapolated = last + steps * velocity  # (M + 1, 15, 3)
        new = observed.shape[0]
        lift = window.lift_world_m[new]
        use = window.lift_confidence[new] > 0
        shaped = extrapolated[:, PELVIS : PELVIS + 1, :] + lift
        extrapolated = np.where(use[None, :, None], shaped, extrapolated)
        return np.concatenate([observed, extrapolated])

    def _result(self, window: WindowData, solved: SolveResult) -> FusionResult:
        n_obs = int(np.sum(window.observed))
        return FusionResult(
            poses_m=solved.poses_m,
            times_s=window.times_s,
            current_index=n_obs - 1,
            middle_index=(window.num_frames - 1) // 2,
            converged=solved.converged,
            reason=solved.reason,
            iterations=solved.iterations,
            cost=solved.cost,
            window=window,
        )


class _PendingView:
    """Another member's observation held by the fuser: prepared once, and whether a window has used it."""

    __slots__ = ("frame", "used")

    def __init__(self, frame: PreparedFrame):
        self.frame = frame
        self.used = False
