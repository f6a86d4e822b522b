"""ASF/AMC and BVH readers: FK on synthetic files with known geometry, malformed files, the CMU clips."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support.env import CMU_DIR
from tests.support.motion import ASF_UNIT_M, BVH_CHANNELS, bvh_row, bvh_text, write_asf_amc
from core.skeleton import (
    HEAD, L_ANKLE, L_HIP, L_KNEE, L_SHOULDER, NECK, PELVIS, R_ANKLE, R_HIP, R_KNEE, bone_lengths,
)
from sim_bridge.motion import MotionError, load_motion
from sim_bridge.motion.bvh import read_bvh
from sim_bridge.motion.kinematics import facing_yaw_rad

CMU_CLIPS = ("07_05.amc", "09_06.amc", "131_04.amc", "10_01.bvh")


def _wrap(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


# ---------------------------------------------------------------- synthetic ASF/AMC


def test_asf_rest_pose_geometry(tmp_path):
    amc = write_asf_amc(tmp_path, [{}, {}])
    clip = load_motion(str(amc), rate_hz=120.0)
    j = clip.joints_m[0]
    u = ASF_UNIT_M
    np.testing.assert_allclose(j[R_HIP] - j[PELVIS], [0, 1.5 * u, 0], atol=1e-12)  # right = east when facing north
    np.testing.assert_allclose(j[L_KNEE] - j[L_HIP], [0, 0, 7.0 * u], atol=1e-12)  # down = +d
    np.testing.assert_allclose(j[NECK] - j[PELVIS], [0, 0, -6.0 * u], atol=1e-12)
    np.testing.assert_allclose(j[HEAD] - j[NECK], [0, 0, -4.5 * u], atol=1e-12)
    np.testing.assert_allclose(j[L_SHOULDER] - j[NECK], [0, -3.0 * u, 0], atol=1e-12)
    # the ground is the lowest point (the foot bones point forward from the ankles)
    assert j[R_ANKLE, 2] == pytest.approx(0.0, abs=1e-12)
    assert clip.name == "42_01.amc"


def test_asf_knee_flexion_and_axis_convention(tmp_path):
    u = ASF_UNIT_M
    amc = write_asf_amc(tmp_path, [{}, {"rtibia": "90"}])
    j = load_motion(str(amc), rate_hz=120.0).joints_m[1]
    np.testing.assert_allclose(j[R_ANKLE] - j[R_KNEE], [-7.0 * u, 0, 0], atol=1e-12)  # the shank swings backwards
    # With the tibia's axis C = Ry(90 deg), its rx rotates about C's x axis (the source's -z): the shank swings right.
    (tmp_path / "c").mkdir()
    amc = write_asf_amc(tmp_path / "c", [{}, {"rtibia": "90"}], rtibia_axis="0 90 0")
    j = load_motion(str(amc), rate_hz=120.0).joints_m[1]
    np.testing.assert_allclose(j[R_ANKLE] - j[R_KNEE], [0, 7.0 * u, 0], atol=1e-12)


def test_asf_root_translation_and_rotation(tmp_path):
    # frame 2: root moved 10 units along +z (forward) and turned 90 deg about y (Y up: left turn)
    amc = write_asf_amc(tmp_path, [{}, {"root": "0 17 10 0 90 0"}])
    clip = load_motion(str(amc), rate_hz=120.0, heading_rad=0.0)
    np.testing.assert_allclose(clip.pelvis_m[1] - clip.pelvis_m[0], [10 * ASF_UNIT_M, 0, 0], atol=1e-12)
    assert _wrap(facing_yaw_rad(clip.joints_m[1]) - facing_yaw_rad(clip.joints_m[0])) == pytest.approx(-np.pi / 2)


def test_asf_resampling_uses_slerp_in_angle_space(tmp_path):
    frames = [{"rtibia": f"{a}", "root": f"0 17 {z} 0 0 0"} for a, z in ((0, 0), (90, 12))]
    amc = write_asf_amc(tmp_path, frames)
    clip = load_motion(str(amc), rate_hz=240.0)  # frames at 0, 1/240 (half way), 1/120
    assert clip.num_frames == 3
    j = clip.joints_m[1]
    u = ASF_UNIT_M
    half = np.radians(45.0)
    np.testing.assert_allclose(j[R_ANKLE] - j[R_KNEE], 7.0 * u * np.array([-np.sin(half), 0, np.cos(half)]), atol=1e-12)
    np.testing.assert_allclose(clip.pelvis_m[1, 0] - clip.pelvis_m[0, 0], 6 * u, atol=1e-12)
    np.testing.assert_allclose(bone_lengths(clip.joints_m), np.broadcast_to(clip.bone_lengths_m, (3, 14)), rtol=1e-12)


def test_asf_explicit_skeleton_spec(tmp_path):
    amc = write_asf_amc(tmp_path, [{}, {}], subject="77")
    renamed = tmp_path / "walk.amc"
    renamed.write_text(amc.read_text())
    with pytest.raises(MotionError, match="walk.asf"):
        load_motion(str(renamed))
    clip = load_motion(f"{renamed}:{tmp_path / '77.asf'}", rate_hz=120.0)
    assert clip.num_frames == 2


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda amc, asf: amc.write_text(amc.read_text().replace("rfemur 0 0 0", "rfemur 0 x 0", 1)), r"42_01\.amc:\d+: .*rfemur"),
        (lambda amc, asf: amc.write_text(amc.read_text().replace("rfemur 0 0 0", "rfemur 0 0", 1)), r"42_01\.amc:\d+: bone rfemur needs 3"),
        (lambda amc, asf: amc.write_text(amc.read_text().replace("rfemur 0 0 0", "rfemurx 0 0 0", 1)), r"42_01\.amc:\d+: unknown bone"),
        (lambda amc, asf: amc.write_text(amc.read_text().replace("\n2\n", "\n3\n", 1)), r"42_01\.amc:\d+: frame number 3"),
        (lambda amc, asf: amc.write_text("#!OML\n:FULLY-SPECIFIED\n"), r"42_01\.amc: no frames"),
        (lambda amc, asf: amc.unlink(), r"42_01\.amc: AMC file not found"),
        (lambda amc, asf: asf.unlink(), r"42\.asf: ASF skeleton"),
        (lambda amc, asf: asf.write_text(asf.read_text().replace("length 7.0", "length seven", 1)), r"42\.asf:\d+: .*length"),
        (lambda amc, asf: asf.write_text(asf.read_text().replace("    rfemur rtibia", "    rfemur", 1)), r"42\.asf:\d+: hierarchy parent 'rtibia' is not defined"),
        (lambda amc, asf: asf.write_text(asf.read_text().replace("    rtibia rfoot\n", "", 1)), r"42\.asf: bones not in the :hierarchy: rfoot"),
        (lambda amc, asf: asf.write_text(asf.read_text().replace("name head", "name skull", 1)), r"42\.asf:\d+: hierarchy names unknown bone 'head'"),
        (lambda amc, asf: asf.write_text(asf.read_text().replace("order TX TY TZ RX RY RZ", "order TX TY RX RY RZ", 1)), r"42\.asf:\d+: root order"),
    ],
)
def test_malformed_asf_amc_names_file_and_line(tmp_path, edit, match):
    amc = write_asf_amc(tmp_path, [{}, {}])
    edit(amc, tmp_path / "42.asf")
    with pytest.raises(MotionError, match=match):
        load_motion(str(amc))


def test_too_many_frames_and_unknown_extension(tmp_path):
    amc = write_asf_amc(tmp_path, [{}] * 25)  # 0.2 s at 120 fps: 2 frames at 5 Hz
    assert load_motion(str(amc)).num_frames == 2
    with pytest.raises(MotionError, match="num_frames=3 exceeds"):
        load_motion(str(amc), num_frames=3)
    with pytest.raises(MotionError, match="not a procedural motion"):
        load_motion(str(tmp_path / "clip.fbx"))


# ---------------------------------------------------------------- synthetic BVH


def test_bvh_geometry_units_and_knee(tmp_path):
    path = tmp_path / "s.bvh"
    path.write_text(bvh_text([bvh_row(), bvh_row(rShin=(0.0, 90.0, 0.0))]))
    clip = load_motion(str(path), rate_hz=10.0)
    j0, j1 = clip.joints_m
    np.testing.assert_allclose(j0[R_HIP] - j0[PELVIS], [0, 0.09, 0.03], atol=1e-12)  # centimetres detected
    np.testing.assert_allclose(j0[R_ANKLE] - j0[R_KNEE], [0, 0, 0.42], atol=1e-12)
    np.testing.assert_allclose(j1[R_ANKLE] - j1[R_KNEE], [-0.42, 0, 0], atol=1e-12)  # Xrotation 90: shank backwards
    np.testing.assert_allclose(j0[HEAD] - j0[NECK], [0, 0, -0.28], atol=1e-12)  # head End Site
    assert read_bvh(path, length_unit_m=0.02).tree.offsets_m[1, 1] == pytest.approx(0.2)


def test_bvh_channel_order_is_respected(tmp_path):
    """Root channels Zrot Yrot Xrot: R = Rz @ Ry @ Rx; a 90 deg Yrotation (Y up) turns the subject left."""
    path = tmp_path / "s.bvh"
    turned = bvh_row()
    turned[4] = 90.0
    path.write_text(bvh_text([bvh_row(), turned]))
    clip = load_motion(str(path), rate_hz=10.0)
    assert _wrap(facing_yaw_rad(clip.joints_m[1]) - facing_yaw_rad(clip.joints_m[0])) == pytest.approx(-np.pi / 2)


def test_bvh_line_endings(tmp_path):
    text = bvh_text([bvh_row(), bvh_row(rShin=(10.0, 20.0, 30.0))])
    (tmp_path / "lf.bvh").write_bytes(text.encode())
    lines = text.split("\n")
    mixed = "\n".join(line + ("\r" if i % 3 == 0 else "") for i, line in enumerate(lines))
    (tmp_path / "mixed.bvh").write_bytes(mixed.encode())
    a = load_motion(str(tmp_path / "lf.bvh"), rate_hz=10.0)
    b = load_motion(str(tmp_path / "mixed.bvh"), rate_hz=10.0)
    np.testing.assert_array_equal(a.joints_m, b.joints_m)


@pytest.mark.parametrize(
    "mangle, match",
    [
        (lambda t: t.replace("Frames: 2", "Frames: 3"), r"s\.bvh:\d+: .*truncated"),
        (lambda t: t.replace("OFFSET 0 -43 0", "OFFSET 0 -4x3 0", 1), r"s\.bvh:\d+: joint rShin OFFSET"),
        (lambda t: t.replace("Frame Time: 0.1", "Frame Time: -1"), r"s\.bvh:\d+: Frame Time"),
        (lambda t: t.replace("HIERARCHY", "HIERARCH"), r"s\.bvh:1: expected 'HIERARCHY'"),
        (lambda t: t[: t.index("MOTION")], r"s\.bvh:\d+: file ends"),
        (lambda t: t.replace("JOINT rShin", "JOINT rShinbone"), r"s\.bvh: no joint named rShin or RightLeg"),
        (lambda t: t.replace("CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 3 Zrotation Xrotation Wrotation", 1), r"s\.bvh:\d+: joint abdomen: bad"),
    ],
)
def test_malformed_bvh_names_file_and_line(tmp_path, mangle, match):
    path = tmp_path / "s.bvh"
    path.write_text(mangle(bvh_text([bvh_row(), bvh_row()])))
    with pytest.raises(MotionError, match=match):
        load_motion(str(path))


def test_bvh_bad_value_and_missing_file(tmp_path):
    path = tmp_path / "s.bvh"
    text = bvh_text([bvh_row(), bvh_row()])
    path.write_text(text[: text.rindex("\n", 0, len(text) - 1)] + "\n" + " ".join(["0"] * (BVH_CHANNELS - 1)) + " abc\n")
    with pytest.raises(MotionError, match=r"s\.bvh:\d+: motion value 'abc'"):
        load_motion(str(path))
    with pytest.raises(MotionError, match=r"nope\.bvh: cannot read"):
        load_motion(str(tmp_path / "nope.bvh"))


# ---------------------------------------------------------------- the CMU clips


@pytest.fixture(scope="module")
def cmu_clips():
    if not CMU_DIR.is_dir():
        pytest.skip(f"shared data not found at {CMU_DIR}")
    return {name: load_motion(str(CMU_DIR / name), heading_rad=0.5, position_m=(3.0, -4.0)) for name in CMU_CLIPS}


@pytest.mark.shared_data
@pytest.mark.parametrize("name", CMU_CLIPS)
@pytest.mark.parametrize("rate_hz", [5.0, 120.0])
def test_cmu_bone_lengths_constant(cmu_dir, name, rate_hz):
    clip = load_motion(str(cmu_dir / name), rate_hz=rate_hz)
    lengths = bone_lengths(clip.joints_m)
    np.testing.assert_allclose(lengths, np.broadcast_to(lengths[0], lengths.shape), rtol=1e-9, atol=0)
    assert np.all(lengths > 0.05)


@pytest.mark.shared_data
@pytest.mark.parametrize("name", CMU_CLIPS)
def test_cmu_placed_upright_and_adult_sized(cmu_clips, name):
    clip = cmu_clips[name]
    j = clip.joints_m
    np.testing.assert_allclose(clip.pelvis_m[0, :2], [3.0, -4.0], atol=1e-12)
    assert abs(_wrap(facing_yaw_rad(j[0]) - 0.5)) < 1e-9
    assert np.all(j[:, HEAD, 2] < j[:, PELVIS, 2]), "head above pelvis"
    assert np.all(j[..., 2] < 0), "every joint above the ground"
    assert np.max(j[:, [R_ANKLE, L_ANKLE], 2]) > -0.15, "feet reach the ground"
    height = -j[0, HEAD, 2]
    assert 1.4 <= height <= 2.0
    assert 0.75 <= -clip.pelvis_m[0, 2] <= 1.1
    np.testing.assert_allclose(clip.times_s, np.arange(clip.num_frames) / 5.0, atol=1e-12)


@pytest.mark.shared_data
def test_cmu_frame_counts_at_5hz(cmu_clips):
    # 517, 141, 1086 frames at 120 fps and 802 frames at 1/0.00833333 fps
    assert {n: c.num_frames for n, c in cmu_clips.items()} == {"07_05.amc": 22, "09_06.amc": 6, "131_04.amc": 46, "10_01.bvh": 34}


@pytest.mark.shared_data
@pytest.mark.parametrize("name, low, high", [("07_05.amc", 0.7, 1.3), ("09_06.amc", 2.5, 5.0)])
def test_cmu_walk_and_run_move_forward(cmu_clips, name, low, high):
    clip = cmu_clips[name]
    travel = clip.pelvis_m[-1, :2] - clip.pelvis_m[0, :2]
    forward = np.array([np.cos(0.5), np.sin(0.5)])
    assert low <= travel @ forward / clip.duration_s <= high
    assert abs(travel @ np.array([-forward[1], forward[0]])) < 0.2 * np.linalg.norm(travel)


@pytest.mark.shared_data
def test_cmu_walk_knees_bend_forward(cmu_clips):
    """FK sign check: in a walk the knees sit in front of the hip-ankle line, never far behind it."""
    j = cmu_clips["07_05.amc"].joints_m
    forward = np.array([np.cos(0.5), np.sin(0.5), 0.0])
    for hip, knee, ankle in ((R_HIP, R_KNEE, R_ANKLE), (L_HIP, L_KNEE, L_ANKLE)):
        bulge = (j[:, knee] - 0.5 * (j[:, hip] + j[:, ankle])) @ forward
        assert bulge.max() > 0.05 and bulge.min() > -0.03


@pytest.mark.shared_data
def test_cmu_native_rate_reproduces_the_file_frames(cmu_dir):
    """At the file's own rate no interpolation happens; at 5 Hz each frame is a file frame (every 24th)."""
    native = load_motion(str(cmu_dir / "07_05.amc"), rate_hz=120.0)
    assert native.num_frames == 517
    slow = load_motion(str(cmu_dir / "07_05.amc"), rate_hz=5.0)
    np.testing.assert_allclose(slow.joints_m, native.joints_m[::24][: slow.num_frames], atol=1e-9)


@pytest.mark.shared_data
def test_cmu_bvh_line_endings_do_not_matter(cmu_dir, tmp_path):
    data = (cmu_dir / "10_01.bvh").read_bytes()
    assert b"\r\n" in data and data.replace(b"\r\n", b"").count(b"\n") > 0, "the file mixes CRLF and LF"
    (tmp_path / "10_01.bvh").write_bytes(data.replace(b"\r\n", b"\n"))
    a = load_motion(str(cmu_dir / "10_01.bvh"), num_frames=10)
    b = load_motion(str(tmp_path / "10_01.bvh"), num_frames=10)
    np.testing.assert_array_equal(a.joints_m, b.joints_m)
