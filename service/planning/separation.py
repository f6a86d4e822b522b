"""Separation between the drones of a team: where the other members will be, and which candidates keep clear.

Each member announces its chosen candidate's predicted positions (``core.messages.TeamPlanMsg``);
between two announced positions it is taken to fly straight at constant velocity, before the first
and after the last it holds. :class:`MemberTracks` holds those paths for every other member and
answers "where are they at times t". :func:`separated_candidates` drops the flight candidates whose
predicted path comes within ``min_separation_m`` of any member's path at the same times; the check
covers the straight segments between steps, not only the steps themselves (two drones crossing at
8 m/s relative speed cover 1.6 m in one 0.2 s step). Pure numpy, vectorised over candidates, members
and steps; the safety envelope (``service.daemon.envelope``) uses the same segment geometry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_EPS = 1e-12


def _finite(name: str, value, ndim: int, last: int | None = None) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != ndim or (last is not None and arr.shape[-1] != last):
        want = ", ".join(["N"] * (ndim - 1) + [str(last) if last is not None else "N"])
        raise ValueError(f"{name}: expected shape ({want}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return arr


def interpolate_tracks(times_s, positions_m, at_s) -> np.ndarray:
    """(K, S, 3) positions of K paths at ``at_s`` (S,) s: piecewise linear through the knots, held outside them.

    ``times_s`` (K, T) strictly increasing per row (T >= 1), s; ``positions_m`` (K, T, 3) NED m.
    """
    t = _finite("times_s", times_s, 2)
    q = _finite("positions_m", positions_m, 3, 3)
    x = _finite("at_s", at_s, 1)
    if q.shape[:2] != t.shape or t.shape[1] < 1:
        raise ValueError(f"positions_m: expected shape ({t.shape[0]}, {t.shape[1]}, 3) with T >= 1, got {q.shape}")
    if np.any(np.diff(t, axis=1) <= 0):
        raise ValueError("times_s: each row must be strictly increasing")
    k, n = t.shape
    if n == 1:
        return np.broadcast_to(q, (k, x.size, 3)).copy()
    # Segment index per (member, query): the last knot at or before the query, clamped to a real segment.
    idx = np.clip((t[:, :, None] <= x[None, None, :]).sum(axis=1) - 1, 0, n - 2)  # (K, S)
    rows = np.arange(k)[:, None]
    t0, t1 = t[rows, idx], t[rows, idx + 1]
    w = np.clip((x[None, :] - t0) / (t1 - t0), 0.0, 1.0)[..., None]
    return (1.0 - w) * q[rows, idx] + w * q[rows, idx + 1]


def path_min_distance(relative_m) -> np.ndarray:
    """(...) smallest distance to the origin along the polyline through ``relative_m`` (..., S, 3), S >= 1.

    For two drones that each fly straight between common times, the polyline of their relative
    positions is exactly their relative path, so this is their closest approach.
    """
    r = np.asarray(relative_m, dtype=float)
    if r.shape[-2] == 1:
        return np.linalg.norm(r[..., 0, :], axis=-1)
    a, d = r[..., :-1, :], np.diff(r, axis=-2)
    dd = np.einsum("...i,...i->...", d, d)
    s = np.clip(-np.einsum("...i,...i->...", a, d) / np.maximum(dd, _EPS), 0.0, 1.0)
    closest = a + s[..., None] * d
    return np.linalg.norm(closest, axis=-1).min(axis=-1)


@dataclass(frozen=True)
class MemberTracks:
    """The other members' paths at one instant: ``member_ids`` (K,), knot ``times_s`` (K, T) s on the team's
    clock, each row strictly increasing, and ``positions_m`` (K, T, 3) NED m. A member that holds its
    position has one knot (rows are padded by repeating the last position at later times).
    """

    member_ids: tuple[str, ...]
    times_s: np.ndarray
    positions_m: np.ndarray

    def __post_init__(self) -> None:
        ids = tuple(self.member_ids)
        t = _finite("times_s", self.times_s, 2)
        q = _finite("positions_m", self.positions_m, 3, 3)
        if t.shape[0] != len(ids) or q.shape[:2] != t.shape or (ids and t.shape[1] < 1):
            raise ValueError(f"MemberTracks: expected times_s ({len(ids)}, T >= 1) and positions_m ({len(ids)}, T, 3), "
                             f"got {t.shape} and {q.shape}")
        if np.any(np.diff(t, axis=1) <= 0):
            raise ValueError("times_s: each row must be strictly increasing")
        for name, arr in (("times_s", t), ("positions_m", q)):
            arr = arr.copy()
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "member_ids", ids)

    @staticmethod
    def empty() -> "MemberTracks":
        return MemberTracks((), np.zeros((0, 1)), np.zeros((0, 1, 3)))

    @staticmethod
    def from_paths(paths: dict[str, tuple[np.ndarray, np.ndarray]]) -> "MemberTracks":
        """From ``{member_id: (times_s (T_i,), positions_m (T_i, 3))}``, padding every path to the longest."""
        if not paths:
            return MemberTracks.empty()
        width = max(len(t) for t, _ in paths.values())
        times, positions = [], []
        for name, (t, q) in paths.items():
            t = np.asarray(t, dtype=float).reshape(-1)
            q = np.asarray(q, dtype=float).reshape(-1, 3)
            if t.size < 1 or q.shape[0] != t.size:
                raise ValueError(f"MemberTracks: path of {name!r} needs T >= 1 times and (T, 3) positions")
            pad = width - t.size
            # Later knots at the last position: a hold, and the rows stay strictly increasing.
            times.append(np.concatenate([t, t[-1] + 1.0 + np.arange(pad)]))
            positions.append(np.concatenate([q, np.repeat(q[-1:], pad, axis=0)]))
        return MemberTracks(tuple(paths), np.array(times), np.array(positions))

    def __len__(self) -> int:
        return len(self.member_ids)

    def without(self, member_ids) -> "MemberTracks":
        """The same tracks less the members ``member_ids`` (ids not held are ignored)."""
        keep = [k for k, m in enumerate(self.member_ids) if m not in set(member_ids)]
        if len(keep) == len(self.member_ids):
            return self
        if not keep:
            return MemberTracks.empty()
        return MemberTracks(tuple(self.member_ids[k] for k in keep), self.times_s[keep], self.positions_m[keep])

    def at(self, times_s) -> np.ndarray:
        """(K, S, 3) NED m: every member at ``times_s`` (S,) s."""
        if not self.member_ids:
            return np.zeros((0, np.asarray(times_s).size, 3))
        return interpolate_tracks(self.times_s, self.positions_m, times_s)

    def horizon(self, now_s: float, horizon_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The members over the next ``horizon_s`` s for the safety envelope: (positions (K, S, 3) NED m, offsets (S,) s
        from ``now_s``, the first 0), sampled at every knot inside the horizon, so the piecewise-linear paths are exact."""
        if not (math.isfinite(now_s) and math.isfinite(horizon_s) and horizon_s > 0):
            raise ValueError(f"horizon: now_s must be finite and horizon_s positive, got {now_s!r}, {horizon_s!r}")
        inner = self.times_s[(self.times_s > now_s) & (self.times_s < now_s + horizon_s)] - now_s
        offsets = np.unique(np.concatenate([[0.0, horizon_s], inner]))
        return self.at(now_s + offsets), offsets


def separated_candidates(candidate_positions_m, member_positions_m, min_separation_m: float,
                         start_m=None, member_start_m=None) -> np.ndarray:
    """(C,) True where a candidate keeps at least ``min_separation_m`` (m) from every member at every time.

    ``candidate_positions_m`` (C, N, 3) and ``member_positions_m`` (K, N, 3): NED m at the same N
    times (e.g. :meth:`MemberTracks.at` the candidates' step times). With ``start_m`` (3,), the drone
    now, and ``member_start_m`` (K, 3), the members now, the first segment (now -> step 1) is checked
    too. All True when K = 0.
    """
    c = _finite("candidate_positions_m", candidate_positions_m, 3, 3)
    m = _finite("member_positions_m", member_positions_m, 3, 3)
    if not (math.isfinite(min_separation_m) and min_separation_m >= 0):
        raise ValueError(f"min_separation_m: must be finite and >= 0, got {min_separation_m!r}")
    if m.shape[0] and m.shape[1] != c.shape[1]:
        raise ValueError(f"member_positions_m: expected {c.shape[1]} steps like the candidates, got {m.shape[1]}")
    if m.shape[0] == 0:
        return np.ones(c.shape[0], dtype=bool)
    if (start_m is None) != (member_start_m is None):
        raise ValueError("start_m and member_start_m: give both or neither")
    if start_m is not None:
        start = _finite("start_m", start_m, 1, 3)
        member_start = _finite("member_start_m", member_start_m, 2, 3)
        if member_start.shape[0] != m.shape[0]:
            raise ValueError(f"member_start_m: expected shape ({m.shape[0]}, 3), got {member_start.shape}")
        c = np.concatenate([np.broadcast_to(start, (c.shape[0], 1, 3)), c], axis=1)
        m = np.concatenate([member_start[:, None], m], axis=1)
    relative = c[:, None] - m[None]  # (C, K, N', 3)
    return np.all(path_min_distance(relative) >= min_separation_m, axis=1)


__all__ = ["MemberTracks", "interpolate_tracks", "path_min_distance", "separated_candidates"]
