"""The body asset and its numpy skinning: anny's own posed vertices reproduced; the render mesh a subset of it."""

from __future__ import annotations

import numpy as np
import pytest

from sim_bridge.body import BodyAssetError, load_body_asset, skin
from sim_bridge.body.lod import coarse_mesh


@pytest.fixture(scope="module")
def asset():
    return load_body_asset()


def test_asset_is_the_cmu_rig_with_its_shapes(asset):
    assert asset.num_bones == 31 and asset.bone_labels[0] == "Hips"
    assert {"LeftForeArm", "RightUpLeg", "Head", "Neck1"} <= set(asset.bone_labels)
    assert asset.rest_vertices.shape == (len(asset.shape_names), asset.num_vertices, 3) and len(asset.shape_names) >= 3
    assert np.allclose(asset.skin_weights.sum(axis=1), 1.0, atol=1e-5)
    assert np.allclose(asset.regressor.sum(axis=1), 1.0, atol=1e-5)
    # anny's axes: Z up (about 1.6-1.9 m tall), the face towards -Y, the left hand at +X.
    rest = asset.rest_vertices[0]
    assert 1.5 < np.ptp(rest[:, 2]) < 2.0
    kp = asset.keypoints(rest)
    assert kp[asset.keypoint("nose"), 1] < kp[asset.keypoint("left_ear"), 1]
    assert kp[asset.keypoint("left_wrist"), 0] > 0.2 > -0.2 > kp[asset.keypoint("right_wrist"), 0]
    # The shapes differ.
    assert np.abs(asset.rest_vertices[1] - asset.rest_vertices[0]).max() > 0.02


def test_numpy_skinning_reproduces_annys_vertices(asset):
    assert len(asset.reference_transforms) >= 2
    for shape, transforms, expected in zip(asset.reference_shape, asset.reference_transforms, asset.reference_vertices):
        posed = skin(asset.rest_vertices[shape], asset.skin_weights, transforms)
        moved = np.linalg.norm(expected - asset.rest_vertices[shape][asset.reference_vertex_index], axis=1)
        assert moved.max() > 0.1  # the reference poses are not the rest pose
        assert np.abs(posed[asset.reference_vertex_index] - expected).max() < 1e-5


def test_skin_checks_its_transforms(asset):
    with pytest.raises(ValueError, match="transforms must have shape"):
        skin(asset.rest_vertices[0], asset.skin_weights, np.zeros((3, 3, 4)))
    bad = np.tile(np.eye(3, 4), (asset.num_bones, 1, 1))
    bad[4, 0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        skin(asset.rest_vertices[0], asset.skin_weights, bad)


def test_missing_or_broken_asset_names_the_file(tmp_path):
    with pytest.raises(BodyAssetError, match="nothere.npz"):
        load_body_asset(tmp_path / "nothere.npz")
    partial = tmp_path / "partial.npz"
    np.savez(partial, faces=np.zeros((1, 3), dtype=np.uint16))
    with pytest.raises(BodyAssetError, match="partial.npz: missing arrays .*rest_vertices"):
        load_body_asset(partial)


def test_coarse_mesh_keeps_original_vertices_and_orientation(asset):
    rest = asset.rest_vertices[0]
    mesh = coarse_mesh(rest, asset.faces, 0.015)
    assert len(mesh.faces) < 0.5 * len(asset.faces)
    assert np.all(np.diff(mesh.vertex_index) > 0) and mesh.vertex_index.max() < asset.num_vertices
    v = rest[mesh.vertex_index]
    tri = v[mesh.faces]
    n_new = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    orig = rest[asset.faces[mesh.face_index]]
    n_old = np.cross(orig[:, 1] - orig[:, 0], orig[:, 2] - orig[:, 0])
    assert np.all(np.einsum("fi,fi->f", n_new, n_old) > 0)
    assert len({tuple(sorted(f)) for f in mesh.faces.tolist()}) == len(mesh.faces)
    # Closed surface, outward: the signed volume stays close to the full mesh's.
    def volume(vertices, faces):
        t = vertices[faces]
        return np.einsum("fi,fi->f", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0
    assert volume(v, mesh.faces) == pytest.approx(volume(rest, asset.faces), rel=0.05)
    full = coarse_mesh(rest, asset.faces, 0.0)
    assert len(full.faces) == len(asset.faces)
    with pytest.raises(ValueError, match="cell_m"):
        coarse_mesh(rest, asset.faces, -1.0)
