import numpy as np
import pytest

import config
from core.camera import Intrinsics, camera_looking_at
from core.observation import InputError, Observation
from core.skeleton import (
    BONES,
    JOINT_NAMES,
    NUM_BONES,
    PELVIS,
    SYMMETRIC_BONE_PAIRS,
    bone_lengths,
)


def test_skeleton_matches_the_paper():
    assert len(JOINT_NAMES) == 15 and JOINT_NAMES[PELVIS] == "pelvis" and PELVIS == 14
    assert NUM_BONES == 14 and BONES.shape == (14, 2)
    edges = {frozenset(JOINT_NAMES[i] for i in b) for b in BONES}
    assert len(edges) == 14
    # A tree: 15 joints, 14 edges, connected.
    seen, frontier = {PELVIS}, [PELVIS]
    while frontier:
        j = frontier.pop()
        for a, b in BONES:
            for x, y in ((a, b), (b, a)):
                if x == j and y not in seen:
                    seen.add(y)
                    frontier.append(y)
    assert len(seen) == 15
    for left, right in SYMMETRIC_BONE_PAIRS:
        lname = "-".join(JOINT_NAMES[i] for i in BONES[left])
        rname = "-".join(JOINT_NAMES[i] for i in BONES[right])
        assert lname.replace("left", "right") == rname


def test_bone_lengths_broadcast():
    poses = np.random.default_rng(0).normal(size=(4, 3, 15, 3))
    lengths = bone_lengths(poses)
    assert lengths.shape == (4, 3, 14)
    a, b = BONES[0]
    assert lengths[1, 2, 0] == pytest.approx(np.linalg.norm(poses[1, 2, a] - poses[1, 2, b]))


def test_config_defaults_load_and_precedence(tmp_path):
    cfg = config.load()
    assert cfg.get_key("camera.focal_px") == 512.0
    user = tmp_path / "user.toml"
    user.write_text("[camera]\nfocal_px = 600.0\n")
    cfg = config.load(user)
    assert cfg.get_key("camera.focal_px") == 600.0          # config over default
    assert cfg.resolve("camera.focal_px", 700.0) == 700.0   # argument over config
    assert cfg.resolve("camera.focal_px", None) == 600.0
    assert Intrinsics.from_config(cfg.section("camera")).focal_px == 600.0


@pytest.mark.parametrize(
    "text, match",
    [
        ("[camera]\nfocal = 1.0\n", "unknown config key 'camera.focal'"),
        ("[nosuch]\nx = 1\n", "unknown config key 'nosuch'"),
        ("[camera]\nfocal_px = 'big'\n", "'camera.focal_px' must be float"),
        ("[camera]\nwidth_px = 1.5\n", "'camera.width_px' must be int"),
        ("[camera]\nfocal_px = -3.0\n", "'camera.focal_px' = -3.0 is outside"),
        ("[camera]\nfocal_px = nan\n", "must be finite"),
        ("camera = 3\n", "'camera' must be a table"),
        ("[camera\n", "not valid TOML"),
    ],
)
def test_bad_config_names_the_key(tmp_path, text, match):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(config.ConfigError, match=match) as err:
        config.load(path)
    assert str(path) in str(err.value)


def test_missing_config_file_is_named(tmp_path):
    with pytest.raises(config.ConfigError, match="not found"):
        config.load(tmp_path / "absent.toml")


def test_argument_out_of_range_is_rejected():
    with pytest.raises(config.ConfigError, match="camera.focal_px"):
        config.load().resolve("camera.focal_px", -1.0)


def _obs(**kw):
    cam = camera_looking_at(np.array([7.0, 0, -1]), np.zeros(3))
    base = dict(timestamp_s=0.0, keypoints_px=np.zeros((15, 2)), confidence=np.ones(15), lift_m=np.zeros((15, 3)), camera=cam)
    base.update(kw)
    return Observation(**base)


def test_observation_validates_fields():
    obs = _obs()
    assert obs.lift_confidence.shape == (15,) and not obs.keypoints_px.flags.writeable
    kp = np.zeros((15, 2))
    kp[3, 1] = np.nan
    with pytest.raises(InputError, match="keypoints_px"):
        _obs(keypoints_px=kp)
    with pytest.raises(InputError, match=r"lift_m: expected shape \(15, 3\)"):
        _obs(lift_m=np.zeros((14, 3)))
    with pytest.raises(InputError, match="confidence"):
        _obs(confidence=np.full(15, 2.0))
    with pytest.raises(InputError, match="timestamp_s"):
        _obs(timestamp_s=float("inf"))
