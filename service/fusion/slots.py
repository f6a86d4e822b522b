"""Which frame slot of a window each of a team's other observations measures (docs/fusion.md "Several cameras").

Every member's camera runs on its own clock and its own frame phase. An observation of another
member enters the window as an extra view of the window frame nearest to it in time, or not at
all when that frame is more than ``max_offset_s`` away: the energy treats the view as if it were
taken at the frame's time, so the subject's motion over the offset (speed times offset: 7.5 cm
for a 1.5 m/s walk 50 ms off) becomes an error of that measurement. The tolerance bounds it (it
becomes config ``team.max_slot_offset_s``; half a frame interval accepts every observation that
falls inside the window and gives each frame the views nearest it).

Assumption: the members' clocks are synchronised (NTP or PTP), so timestamps of different
members are comparable to far better than a frame interval; a member whose clock is off by
more than the tolerance has all its observations rejected, which the count shows.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from core.observation import InputError, Observation, checked_array
from service.fusion.window import frame_interval


@dataclass(frozen=True)
class SlotAssignment:
    """Nearest frame slots of N timestamps (:func:`assign_slots`).

    * ``slot`` (N,) int: the nearest frame of each timestamp (ties go to the earlier frame), -1
      where there is no frame at all.
    * ``offset_s`` (N,): timestamp minus that frame's time, seconds (inf where there is no frame).
    * ``accepted`` (N,) bool: ``|offset_s| <= max_offset_s``.
    """

    slot: np.ndarray
    offset_s: np.ndarray
    accepted: np.ndarray

    @property
    def num_rejected(self) -> int:
        return int(np.count_nonzero(~self.accepted))

    @property
    def accepted_indices(self) -> np.ndarray:
        """(A,) indices of the accepted timestamps, in input order."""
        return np.flatnonzero(self.accepted)

    @property
    def rejected_indices(self) -> np.ndarray:
        """(N - A,) indices of the rejected timestamps, in input order."""
        return np.flatnonzero(~self.accepted)


def assign_slots(timestamps_s, frame_times_s, max_offset_s: float) -> SlotAssignment:
    """The nearest of the frames ``frame_times_s`` (F,) (strictly increasing, seconds) to each of
    ``timestamps_s`` (N,) (seconds, same clock), accepted where it is at most ``max_offset_s`` away.

    Vectorised (one ``searchsorted``); N = 0 or F = 0 are fine (with no frame everything is
    rejected). Raises InputError naming the field for a wrong shape, NaN or infinite values,
    frame times that do not increase, or a negative or non-finite tolerance.
    """
    times = checked_array("timestamps_s", timestamps_s, (None,))
    frames = checked_array("frame_times_s", frame_times_s, (None,))
    if not np.isfinite(max_offset_s) or max_offset_s < 0:
        raise InputError(f"max_offset_s: must be finite and >= 0, got {max_offset_s!r}")
    if np.any(np.diff(frames) <= 0):
        raise InputError("frame_times_s: must be strictly increasing")
    n = times.shape[0]
    if frames.shape[0] == 0:
        return SlotAssignment(_frozen(np.full(n, -1, dtype=np.intp)), _frozen(np.full(n, np.inf)), _frozen(np.zeros(n, dtype=bool)))
    after = np.clip(np.searchsorted(frames, times, side="left"), 1, max(frames.shape[0] - 1, 1))
    before = after - 1
    if frames.shape[0] == 1:
        slot = np.zeros(n, dtype=np.intp)
    else:
        slot = np.where(times - frames[before] <= frames[after] - times, before, after).astype(np.intp)
    offset = times - frames[slot]
    return SlotAssignment(_frozen(slot), _frozen(offset), _frozen(np.abs(offset) <= max_offset_s))


@dataclass(frozen=True)
class ObservationSlots:
    """Observations split by :func:`assign_observations`: ``accepted`` with their ``slots`` (A,) int and
    ``offsets_s`` (A,), and the ``rejected`` ones (too far from every frame), both in input order."""

    accepted: tuple[Observation, ...]
    slots: np.ndarray
    offsets_s: np.ndarray
    rejected: tuple[Observation, ...]

    @property
    def num_rejected(self) -> int:
        return len(self.rejected)


def assign_observations(observations: Sequence[Observation], frame_times_s, max_offset_s: float) -> ObservationSlots:
    """:func:`assign_slots` for observations (their ``timestamp_s``); InputError naming the field on bad input."""
    if isinstance(observations, (str, bytes)) or not isinstance(observations, Sequence):
        raise InputError(f"observations: expected a sequence of Observation, got {type(observations).__name__}")
    for i, o in enumerate(observations):
        if not isinstance(o, Observation):
            raise InputError(f"observations[{i}]: expected an Observation, got {type(o).__name__}")
    result = assign_slots(np.array([o.timestamp_s for o in observations], dtype=float), frame_times_s, max_offset_s)
    accepted = result.accepted_indices
    return ObservationSlots(
        tuple(observations[i] for i in accepted), _frozen(result.slot[accepted]), _frozen(result.offset_s[accepted]),
        tuple(observations[i] for i in result.rejected_indices),
    )


def default_max_offset_s(frame_times_s) -> float:
    """Half the frame interval seen in ``frame_times_s`` (:func:`service.fusion.window.frame_interval`), seconds."""
    return 0.5 * frame_interval(checked_array("frame_times_s", frame_times_s, (None,)))


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr
