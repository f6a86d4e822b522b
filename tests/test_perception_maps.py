"""Each backend's joint table -> the project's 15 joints."""

from __future__ import annotations

import numpy as np
import pytest

from perception.joint_maps import BLAZEPOSE_33, COCO_17, HALPE_26, JOINT_MAPS, JointMap
from core.skeleton import JOINT_INDEX, JOINT_NAMES


def _named(joint_map: JointMap, rng) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    points = rng.normal(size=(joint_map.num_source_joints, 3))
    conf = rng.uniform(0.05, 1.0, size=joint_map.num_source_joints)
    return points, conf, {n: i for i, n in enumerate(joint_map.source_names)}


@pytest.mark.parametrize("joint_map", list(JOINT_MAPS.values()), ids=list(JOINT_MAPS))
def test_limbs_map_one_to_one_with_the_subjects_own_sides(joint_map):
    rng = np.random.default_rng(0)
    points, conf, src = _named(joint_map, rng)
    mapped, mapped_conf = joint_map.map_points(points), joint_map.map_confidence(conf)
    assert mapped.shape == (15, 3) and mapped_conf.shape == (15,)
    for side in ("left_", "right_"):
        for part in ("shoulder", "elbow", "wrist", "hip", "knee", "ankle"):
            j = JOINT_INDEX[side + part]
            np.testing.assert_array_equal(mapped[j], points[src[side + part]])
            assert mapped_conf[j] == conf[src[side + part]]


@pytest.mark.parametrize("joint_map", [BLAZEPOSE_33, COCO_17], ids=["blazepose33", "coco17"])
def test_pelvis_neck_head_are_midpoints_with_the_weaker_confidence(joint_map):
    rng = np.random.default_rng(1)
    points, conf, src = _named(joint_map, rng)
    mapped, mapped_conf = joint_map.map_points(points), joint_map.map_confidence(conf)
    for joint, (a, b) in {"pelvis": ("left_hip", "right_hip"), "neck": ("left_shoulder", "right_shoulder"),
                          "head": ("left_ear", "right_ear")}.items():
        np.testing.assert_allclose(mapped[JOINT_INDEX[joint]], (points[src[a]] + points[src[b]]) / 2)
        assert mapped_conf[JOINT_INDEX[joint]] == min(conf[src[a]], conf[src[b]])


def test_halpe_uses_its_own_neck_and_hip_centre():
    rng = np.random.default_rng(2)
    points, conf, src = _named(HALPE_26, rng)
    mapped = HALPE_26.map_points(points)
    np.testing.assert_array_equal(mapped[JOINT_INDEX["neck"]], points[src["neck"]])
    np.testing.assert_array_equal(mapped[JOINT_INDEX["pelvis"]], points[src["hip"]])
    np.testing.assert_allclose(mapped[JOINT_INDEX["head"]], (points[src["left_ear"]] + points[src["right_ear"]]) / 2)


def test_blazepose_order_matches_mediapipe_landmark_indices():
    # Indices from MediaPipe's PoseLandmark enum (written out here so the test needs no mediapipe).
    expected = {"nose": 0, "left_ear": 7, "right_ear": 8, "left_shoulder": 11, "right_shoulder": 12,
                "left_wrist": 15, "right_wrist": 16, "left_hip": 23, "right_hip": 24, "left_ankle": 27,
                "right_ankle": 28, "right_foot_index": 32}
    assert BLAZEPOSE_33.num_source_joints == 33
    for name, index in expected.items():
        assert BLAZEPOSE_33.source_names[index] == name


def test_coco_order():
    assert COCO_17.source_names[:5] == ("nose", "left_eye", "right_eye", "left_ear", "right_ear")
    assert COCO_17.source_names[16] == "right_ankle" and HALPE_26.source_names[17:20] == ("head", "neck", "hip")


def test_mapping_broadcasts_over_frames():
    rng = np.random.default_rng(3)
    points = rng.normal(size=(4, 17, 2))
    mapped = COCO_17.map_points(points)
    assert mapped.shape == (4, 15, 2)
    np.testing.assert_allclose(mapped[2], COCO_17.map_points(points[2]))


def test_wrong_shapes_and_bad_tables_are_refused():
    with pytest.raises(ValueError, match="coco17"):
        COCO_17.map_points(np.zeros((33, 2)))
    with pytest.raises(ValueError, match="coco17"):
        COCO_17.map_confidence(np.zeros(16))
    table = {name: ("a",) for name in JOINT_NAMES}
    with pytest.raises(ValueError, match="missing"):
        JointMap("broken", ("a",), {k: v for k, v in table.items() if k != "pelvis"})
    with pytest.raises(ValueError, match="pelvis"):
        JointMap("broken", ("a",), {**table, "pelvis": ("nope",)})
