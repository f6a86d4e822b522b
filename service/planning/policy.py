"""Viewpoint policies: which candidate to go to next. One interface for teleportation and flight.

Contract
--------
A decision offers C candidates as a :class:`Candidates`:

* ``positions_m`` (C, 3): NED metres, where the camera would be at the first future frame;
* ``cameras``: :class:`~core.camera.CameraPose` batch (C, M), the camera of each future frame;
* ``valid`` (C,) bool: the candidate may be chosen (in the image, inside the safety envelope, ...);
* ``bearing_rad`` (C,): the candidate's bearing around the subject, ``atan2(east, north)`` of
  ``positions_m - subject_m``, radians, clockwise seen from above (like PX4 yaw).

and a :class:`DecisionContext` with the current camera's bearing around the subject, the
uncertainty score of every candidate (only computed for policies with ``needs_uncertainty``)
and, for evaluation only, an ``evaluate(index, draw=None) -> error_m`` callback that runs the
real next observation from candidate ``index`` (``draw`` None), or the same frame seen from there
with an independent noise draw ``draw`` = 0, 1, ... (only given to policies with ``needs_oracle``).

A policy is a small object with ``name``, ``needs_uncertainty``, ``needs_oracle``,
``reset(start_bearing_rad)`` (called once at the start of an episode) and
``choose(context) -> int``, which returns the index of a valid candidate. When no candidate is
valid it raises :class:`NoValidCandidate`; the caller decides what to do (hover, keep the view).
Everything random comes from the seed given at construction.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from core.camera import CameraPose
from core.observation import InputError, checked_array

POLICY_NAMES = ("active", "random", "rotation", "angle", "oracle", "oracle-expected")


class NoValidCandidate(RuntimeError):
    """No candidate of a decision is valid."""


def bearing_around(subject_m, positions_m) -> np.ndarray:
    """Bearing (...) in radians of NED positions (..., 3) around ``subject_m`` (3,): atan2(east, north)."""
    d = np.asarray(positions_m, dtype=float) - np.asarray(subject_m, dtype=float)
    return np.arctan2(d[..., 1], d[..., 0])


def wrap_angle(angle_rad):
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(angle_rad, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class Candidates:
    """The C candidate viewpoints of one decision (shapes and units in the module docstring)."""

    positions_m: np.ndarray
    cameras: CameraPose = field(repr=False)
    valid: np.ndarray
    bearing_rad: np.ndarray

    def __post_init__(self) -> None:
        pos = checked_array("positions_m", self.positions_m, (None, 3))
        n = pos.shape[0]
        if n < 1:
            raise InputError("positions_m: need at least one candidate")
        valid = np.asarray(self.valid, dtype=bool)
        if valid.shape != (n,):
            raise InputError(f"valid: expected shape ({n},), got {valid.shape}")
        bearing = checked_array("bearing_rad", self.bearing_rad, (n,))
        if self.cameras.batch_shape[:1] != (n,) or len(self.cameras.batch_shape) not in (1, 2):
            raise InputError(f"cameras: expected batch shape ({n}, M) or ({n},), got {self.cameras.batch_shape}")
        for name, arr in (("positions_m", pos), ("valid", valid), ("bearing_rad", bearing)):
            arr = np.array(arr)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def count(self) -> int:
        return self.positions_m.shape[0]

    def with_valid(self, valid) -> "Candidates":
        """The same candidates with another validity mask (C,)."""
        return Candidates(self.positions_m, self.cameras, valid, self.bearing_rad)


@dataclass(frozen=True)
class DecisionContext:
    """Everything a policy may look at for one decision.

    * ``current_bearing_rad``: bearing of the current camera around the subject, radians.
    * ``uncertainty`` (C,) or None: candidate scores, lower = better (policies that need it get it).
    * ``evaluate``: oracle callback ``(index, draw=None) -> error_m`` (evaluation only), or None.
    """

    candidates: Candidates
    current_bearing_rad: float
    uncertainty: np.ndarray | None = None
    evaluate: Callable[..., float] | None = None


class Policy(Protocol):
    name: str
    needs_uncertainty: bool
    needs_oracle: bool

    def reset(self, start_bearing_rad: float) -> None: ...

    def choose(self, context: DecisionContext) -> int: ...


def _valid_indices(context: DecisionContext) -> np.ndarray:
    idx = np.flatnonzero(context.candidates.valid)
    if idx.size == 0:
        raise NoValidCandidate("no valid candidate in this decision")
    return idx


def _argmin_valid(values: np.ndarray, idx: np.ndarray) -> int:
    """The valid index of the smallest value (ties: the lowest index)."""
    return int(idx[np.argmin(values[idx])])


class ActivePolicy:
    """The candidate of least predicted uncertainty (the paper's method)."""

    name = "active"
    needs_uncertainty = True
    needs_oracle = False

    def reset(self, start_bearing_rad: float) -> None:
        pass

    def choose(self, context: DecisionContext) -> int:
        idx = _valid_indices(context)
        if context.uncertainty is None:
            raise ValueError("active policy: the context carries no uncertainty scores")
        scores = np.asarray(context.uncertainty, dtype=float)
        if scores.shape != (context.candidates.count,) or not np.all(np.isfinite(scores[idx])):
            raise ValueError("active policy: uncertainty must be finite with shape (C,)")
        return _argmin_valid(scores, idx)


class RandomPolicy:
    """A uniform choice among the valid candidates, from a seeded generator."""

    name = "random"
    needs_uncertainty = False
    needs_oracle = False

    def __init__(self, seed: int | np.random.Generator = 0):
        self._seed = seed
        self._rng = np.random.default_rng(seed)

    def reset(self, start_bearing_rad: float) -> None:
        self._rng = np.random.default_rng(self._seed)

    def choose(self, context: DecisionContext) -> int:
        idx = _valid_indices(context)
        return int(self._rng.choice(idx))


class ConstantRotationPolicy:
    """The next candidate around the subject in one direction (``"cw"``: bearing increasing, seen from above).

    With ``step_rad`` None it takes the valid candidate with the smallest strictly positive
    bearing step (the next point of a ring); otherwise the one whose positive step is closest
    to ``step_rad`` (for flight candidates, which all lie near the current bearing). If no
    candidate advances, the one that advances most (least backwards) is taken.
    """

    name = "rotation"
    needs_uncertainty = False
    needs_oracle = False

    def __init__(self, direction: str = "cw", step_rad: float | None = None, min_step_rad: float = 1e-3):
        if direction not in ("cw", "ccw"):
            raise ValueError(f"rotation policy: direction must be 'cw' or 'ccw', got {direction!r}")
        self.sign = 1.0 if direction == "cw" else -1.0
        self.step_rad = step_rad
        self.min_step_rad = min_step_rad

    def reset(self, start_bearing_rad: float) -> None:
        pass

    def choose(self, context: DecisionContext) -> int:
        idx = _valid_indices(context)
        step = self.sign * wrap_angle(context.candidates.bearing_rad[idx] - context.current_bearing_rad)
        step = np.where(step < -np.pi + 1e-12, np.pi, step)  # exactly opposite counts as forward
        forward = step > self.min_step_rad
        if not np.any(forward):
            return int(idx[np.argmax(step)])
        if self.step_rad is None:
            cost = np.where(forward, step, np.inf)
        else:
            cost = np.where(forward, np.abs(step - self.step_rad), np.inf)
        return int(idx[np.argmin(cost)])


class ConstantAnglePolicy:
    """Keep the starting bearing around the subject: the valid candidate closest to it."""

    name = "angle"
    needs_uncertainty = False
    needs_oracle = False

    def __init__(self) -> None:
        self.start_bearing_rad: float | None = None

    def reset(self, start_bearing_rad: float) -> None:
        self.start_bearing_rad = float(start_bearing_rad)

    def choose(self, context: DecisionContext) -> int:
        idx = _valid_indices(context)
        target = context.current_bearing_rad if self.start_bearing_rad is None else self.start_bearing_rad
        return _argmin_valid(np.abs(wrap_angle(context.candidates.bearing_rad - target)), idx)


class OraclePolicy:
    """Evaluation only: tries every valid candidate with the real next observation and keeps the lowest error."""

    name = "oracle"
    needs_uncertainty = False
    needs_oracle = True

    def __init__(self) -> None:
        self.last_errors_m: np.ndarray | None = None

    def reset(self, start_bearing_rad: float) -> None:
        self.last_errors_m = None

    def choose(self, context: DecisionContext) -> int:
        idx = _valid_indices(context)
        if context.evaluate is None:
            raise ValueError("oracle policy: the context carries no evaluate callback")
        errors = np.full(context.candidates.count, np.inf)
        for i in idx:  # evaluation only: one full observation + solve per candidate
            errors[i] = float(context.evaluate(int(i)))
        self.last_errors_m = errors
        return _argmin_valid(errors, idx)


class ExpectedErrorOraclePolicy(OraclePolicy):
    """Evaluation only: picks by each valid candidate's mean error over ``draws`` independent noise draws.

    The plain oracle scores a candidate with the very noise the next frame will have, so part of
    its lead is luck no predictor can have; this one picks by the error to expect there (the same
    frame, other noise draws), which is what a perfect uncertainty would rank by, and is then
    observed with the real draw like every other policy.
    """

    name = "oracle-expected"

    def __init__(self, draws: int = 2) -> None:
        super().__init__()
        if draws < 1:
            raise ValueError(f"oracle-expected: draws must be >= 1, got {draws}")
        self.draws = int(draws)

    def choose(self, context: DecisionContext) -> int:
        idx = _valid_indices(context)
        if context.evaluate is None:
            raise ValueError("oracle-expected policy: the context carries no evaluate callback")
        errors = np.full(context.candidates.count, np.inf)
        for i in idx:
            errors[i] = float(np.mean([context.evaluate(int(i), draw) for draw in range(self.draws)]))
        self.last_errors_m = errors
        return _argmin_valid(errors, idx)


def make_policy(name: str, seed: int = 0, rotation_direction: str = "cw", rotation_step_rad: float | None = None) -> Policy:
    """A policy by name (one of :data:`POLICY_NAMES`)."""
    if name == "active":
        return ActivePolicy()
    if name == "random":
        return RandomPolicy(seed)
    if name == "rotation":
        return ConstantRotationPolicy(rotation_direction, rotation_step_rad)
    if name == "angle":
        return ConstantAnglePolicy()
    if name == "oracle":
        return OraclePolicy()
    if name == "oracle-expected":
        return ExpectedErrorOraclePolicy()
    raise ValueError(f"unknown policy {name!r}; choose from {', '.join(POLICY_NAMES)}")
