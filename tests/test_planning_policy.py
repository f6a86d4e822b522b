"""The viewpoint policies on an 18-point ring (the same interface serves the flight candidates)."""

from __future__ import annotations

import numpy as np
import pytest

from service.planning.policy import (
    POLICY_NAMES,
    Candidates,
    DecisionContext,
    NoValidCandidate,
    bearing_around,
    make_policy,
)
from activemocap.experiments.teleport import ring_candidates


def _ring(valid=None) -> Candidates:
    ring = ring_candidates(np.array([1.0, 2.0, -1.0]), 7.0, 18)
    return ring if valid is None else ring.with_valid(valid)


def test_ring_geometry():
    ring = _ring()
    assert ring.count == 18
    assert np.allclose(np.linalg.norm(ring.positions_m - [1.0, 2.0, -1.0], axis=1), 7.0)
    assert np.allclose(ring.positions_m[:, 2], -1.0)
    assert np.allclose(np.diff(ring.bearing_rad), np.deg2rad(20.0))
    assert np.allclose(bearing_around([1.0, 2.0, -1.0], ring.positions_m), np.angle(np.exp(1j * ring.bearing_rad)))
    axis = ring.cameras.rotation[:, 0, :, 2]
    to_center = ([1.0, 2.0, -1.0] - ring.positions_m) / 7.0
    assert np.allclose(axis, to_center)


def test_active_picks_least_uncertain_valid():
    valid = np.ones(18, bool)
    valid[3] = False
    scores = np.arange(18, 0, -1.0)
    scores[3] = -1.0  # best but invalid
    ctx = DecisionContext(_ring(valid), 0.0, uncertainty=scores)
    assert make_policy("active").choose(ctx) == 17


def test_random_is_seeded_and_valid():
    valid = np.zeros(18, bool)
    valid[[2, 5, 11]] = True
    ctx = DecisionContext(_ring(valid), 0.0)
    a, b = make_policy("random", seed=3), make_policy("random", seed=3)
    picks_a = [a.choose(ctx) for _ in range(30)]
    assert picks_a == [b.choose(ctx) for _ in range(30)]
    assert set(picks_a) == {2, 5, 11}
    a.reset(0.0)
    assert [a.choose(ctx) for _ in range(30)] == picks_a


@pytest.mark.parametrize(("direction", "expected"), [("cw", 6), ("ccw", 4)])
def test_rotation_takes_the_next_candidate(direction, expected):
    ring = _ring()
    ctx = DecisionContext(ring, float(ring.bearing_rad[5]))
    assert make_policy("rotation", rotation_direction=direction).choose(ctx) == expected


def test_rotation_skips_invalid_and_wraps():
    valid = np.ones(18, bool)
    valid[0] = False
    ring = _ring(valid)
    ctx = DecisionContext(ring, float(ring.bearing_rad[17]))
    assert make_policy("rotation").choose(ctx) == 1


def test_constant_angle_keeps_start_bearing():
    ring = _ring()
    policy = make_policy("angle")
    policy.reset(float(ring.bearing_rad[7]) + 0.05)
    assert policy.choose(DecisionContext(ring, float(ring.bearing_rad[2]))) == 7


def test_oracle_uses_the_callback_on_valid_candidates_only():
    valid = np.ones(18, bool)
    valid[9] = False
    calls = []

    def evaluate(i):
        calls.append(i)
        return abs(i - 9) + 0.5

    policy = make_policy("oracle")
    choice = policy.choose(DecisionContext(_ring(valid), 0.0, evaluate=evaluate))
    assert choice in (8, 10) and choice == 8
    assert 9 not in calls and len(calls) == 17
    assert np.isinf(policy.last_errors_m[9])


def test_expected_error_oracle_averages_other_noise_draws():
    valid = np.ones(18, bool)
    valid[3] = False
    calls = []

    def evaluate(i, draw=None):
        calls.append((i, draw))
        if draw is None:  # the real draw: candidate 5 is lucky, which this oracle must not see
            return 0.0 if i == 5 else 1.0
        return abs(i - 12) + 0.1 * draw

    policy = make_policy("oracle-expected")
    assert policy.choose(DecisionContext(_ring(valid), 0.0, evaluate=evaluate)) == 12
    assert all(draw is not None for _, draw in calls) and len(calls) == 17 * 2
    assert policy.last_errors_m[12] == pytest.approx(0.05) and np.isinf(policy.last_errors_m[3])
    with pytest.raises(ValueError, match="draws"):
        type(policy)(draws=0)


def test_no_valid_candidate_raises():
    ctx = DecisionContext(_ring(np.zeros(18, bool)), 0.0, uncertainty=np.zeros(18))
    for name in POLICY_NAMES:
        with pytest.raises(NoValidCandidate):
            make_policy(name).choose(DecisionContext(ctx.candidates, 0.0, np.zeros(18), evaluate=lambda i: 0.0))


def test_unknown_policy_and_bad_candidates():
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("greedy")
    ring = _ring()
    with pytest.raises(ValueError, match="valid"):
        Candidates(ring.positions_m, ring.cameras, np.ones(3, bool), ring.bearing_rad)
