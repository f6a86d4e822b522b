"""Retargeting the 15 joints of every motion source onto the body: the joints read back from the posed body
lie within 3 cm of the clip's, and the mesh goes where the limbs go."""

from __future__ import annotations

import numpy as np
import pytest

from core.skeleton import HEAD, L_ANKLE, L_WRIST, NUM_JOINTS, PELVIS, R_WRIST
from sim_bridge.body import RetargetError, fit_body, load_body_asset
from sim_bridge.body.appearance import REGION_NAMES, choose_appearance, face_colours, vertex_regions
from sim_bridge.motion import load_motion
from tests.support.env import SHARED_DATA

TOLERANCE_M = 0.03


@pytest.fixture(scope="module")
def asset():
    return load_body_asset()


def _worst_joint_error_m(asset, clip, shape: str, step: int = 2) -> np.ndarray:
    body = fit_body(asset, shape, clip.joints_m, clip.name)
    errors = [np.linalg.norm(body.pose(j).joints_m - j, axis=1) for j in clip.joints_m[::step]]
    return np.max(errors, axis=0)


@pytest.mark.parametrize("motion", ["walk", "dance", "run_circle"])
def test_procedural_joints_read_back_within_3_cm(asset, motion):
    clip = load_motion(motion, rate_hz=5.0, position_m=(4.0, -2.0), heading_rad=1.0, seed=3)
    for shape in asset.shape_names:
        worst = _worst_joint_error_m(asset, clip, shape)
        assert worst.shape == (NUM_JOINTS,)
        assert worst.max() < TOLERANCE_M, (shape, np.round(worst, 3))


@pytest.mark.shared_data
@pytest.mark.parametrize("name", ["07_05.amc", "10_01.bvh"])
def test_cmu_clip_joints_read_back_within_3_cm(asset, name):
    clip = load_motion(SHARED_DATA / "cmu" / name, rate_hz=5.0)
    for shape in asset.shape_names[:2]:
        worst = _worst_joint_error_m(asset, clip, shape)
        assert worst.max() < TOLERANCE_M, (shape, np.round(worst, 3))


def test_the_mesh_follows_the_limbs(asset):
    """The hands' vertices sit at the clip's wrists, the head's above the neck, the feet at the ankles, in NED."""
    clip = load_motion("walk", rate_hz=5.0, position_m=(10.0, 5.0), heading_rad=2.0)
    body = fit_body(asset, asset.shape_names[0], clip.joints_m)
    bones = np.argmax(asset.skin_weights, axis=1)
    for j in clip.joints_m[::4]:
        v = body.pose(j).vertices_m
        for joint, label in ((L_WRIST, "LeftHand"), (R_WRIST, "RightHand"), (L_ANKLE, "LeftFoot")):
            near = v[bones == asset.bone(label)]
            assert np.linalg.norm(near.mean(axis=0) - j[joint]) < 0.12, label
        head = v[bones == asset.bone("Head")]
        assert head[:, 2].min() < j[HEAD, 2] + 0.25 and head[:, 2].max() > j[HEAD, 2] - 0.05
        assert np.linalg.norm(head.mean(axis=0)[:2] - j[HEAD, :2]) < 0.12
        # The ground is at d = 0: the lowest vertex is near it (shoes on the ground, not under it).
        assert -0.12 < v[:, 2].max() < 0.08
        assert np.linalg.norm(v.mean(axis=0)[:2] - j[PELVIS, :2]) < 0.3


def test_degenerate_joints_are_refused(asset):
    clip = load_motion("stand", rate_hz=5.0)
    body = fit_body(asset, asset.shape_names[0], clip.joints_m)
    bad = clip.joints_m[0].copy()
    bad[:] = bad[PELVIS]
    with pytest.raises(RetargetError, match="coincide"):
        body.pose(bad)
    with pytest.raises(RetargetError, match="shape"):
        body.pose(np.zeros((14, 3)))
    with pytest.raises(RetargetError, match="degenerate|frame 0"):
        fit_body(asset, asset.shape_names[0], bad[None], "bad clip")


def test_appearance_is_drawn_by_seed(asset):
    assert choose_appearance(asset, 7) == choose_appearance(asset, 7)
    drawn = {choose_appearance(asset, s) for s in range(12)}
    assert len(drawn) >= 8 and len({a.shape for a in drawn}) >= 2
    a = choose_appearance(asset, 1)
    regions = vertex_regions(asset, a.shape, a.long_sleeves)
    counts = np.bincount(regions, minlength=len(REGION_NAMES))
    assert np.all(counts > 100), dict(zip(REGION_NAMES, counts))
    colours = face_colours(asset, a)
    assert colours.shape == (len(asset.faces), 3)
