"""Build the rendered subject's body asset from the ``anny`` package, once, at build time.

Writes ``sim_bridge/body/anny_cmu_mb.npz``: the mesh of ``anny.Anny(rig="cmu_mb")`` (vertices
of a few body shapes, triangles, 7 skinning weights per vertex and their bones), the COCO
keypoint regressor's rows that the project's 15 joints are made of, and a few reference
posings (bone transforms and the vertices anny skins with them) that the tests compare the
numpy skinning against. The run time (``sim_bridge.body``) needs neither torch nor anny.

anny is not a dependency of the project: install it in a separate environment, e.g.

    python3 -m venv /work/venv-anny
    /work/venv-anny/bin/pip install torch==2.13.0   # first: the CPU build
    /work/venv-anny/bin/pip install anny==0.6.2
    ANNY_CACHE_DIR=/work/anny-cache /work/venv-anny/bin/python scripts/build_body_asset.py

The first build of the rig takes 1-3 minutes and writes about 0.8 GB to ``ANNY_CACHE_DIR``
(keep it outside the repository). The output is deterministic for one anny version.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

OUT_DEFAULT = Path(__file__).resolve().parents[1] / "sim_bridge" / "body" / "anny_cmu_mb.npz"

SHAPES: dict[str, dict[str, float]] = {
    # anny's phenotype parameters in [0, 1] (0.5 = MakeHuman's average); gender 0 = female, 1 = male.
    "male_average": {"gender": 1.0, "age": 0.5, "muscle": 0.5, "weight": 0.5, "height": 0.5, "proportions": 0.5},
    "female_average": {"gender": 0.0, "age": 0.5, "muscle": 0.5, "weight": 0.5, "height": 0.5, "proportions": 0.5},
    "male_heavy": {"gender": 0.9, "age": 0.6, "muscle": 0.6, "weight": 0.8, "height": 0.6, "proportions": 0.5},
    "female_slim": {"gender": 0.1, "age": 0.4, "muscle": 0.4, "weight": 0.3, "height": 0.4, "proportions": 0.5},
}

KEYPOINTS = ("nose", "left_ear", "right_ear", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
             "left_wrist", "right_wrist", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle",
             "right_ankle", "left_big_toe", "right_big_toe", "left_heel", "right_heel")
"""The COCO-WholeBody keypoints of anny kept in the asset (the 15 joints, the face's front and the feet)."""

REFERENCE_POSES = 3
REFERENCE_VERTICES = 600
REFERENCE_SEED = 0
REGRESSOR_MIN_WEIGHT = 1e-4


def build(out: Path) -> dict:
    import anny
    import torch

    torch.set_grad_enabled(False)
    model = anny.Anny(rig="cmu_mb").to(torch.float64)
    labels = list(model.bone_labels)
    parents = np.array(model.bone_parents, dtype=np.int8)
    faces = model.get_triangular_faces().cpu().numpy()
    if faces.max() >= 2**16:
        raise SystemExit("build_body_asset: the mesh has too many vertices for uint16 faces")
    bone_indices = model.vertex_bone_indices.cpu().numpy()
    bone_weights = model.vertex_bone_weights.cpu().numpy()

    regressor = anny.KeypointsRegressor.coco(model, labels=list(KEYPOINTS))
    dense = regressor.regression_weights.cpu().numpy()  # (K, V)
    reg_rows, reg_cols, reg_w = [], [], []
    for k in range(dense.shape[0]):
        cols = np.flatnonzero(dense[k] > REGRESSOR_MIN_WEIGHT)
        w = dense[k, cols] / dense[k, cols].sum()
        reg_rows.append(np.full(cols.size, k))
        reg_cols.append(cols)
        reg_w.append(w)

    rest_vertices, rest_heads, rest_tails = [], [], []
    ref_transforms, ref_vertices, ref_shape = [], [], []
    rng = np.random.default_rng(REFERENCE_SEED)
    ref_index = np.sort(rng.choice(len(bone_indices), REFERENCE_VERTICES, replace=False))
    for s, (name, phenotype) in enumerate(SHAPES.items()):
        rest = model(phenotype_kwargs=phenotype)
        rest_vertices.append(rest["rest_vertices"][0].numpy())
        rest_heads.append(rest["rest_bone_heads"][0].numpy())
        rest_tails.append(rest["rest_bone_tails"][0].numpy())
        if s >= 2:
            continue
        for _ in range(REFERENCE_POSES):
            axis_angle = rng.normal(0.0, 0.35, (len(labels), 3))
            pose = np.tile(np.eye(4), (1, len(labels), 1, 1))
            pose[0, :, :3, :3] = _rodrigues(axis_angle)
            pose[0, 0, :3, 3] = rng.normal(0.0, 0.5, 3)
            posed = model(pose_parameters=torch.from_numpy(pose), phenotype_kwargs=phenotype)
            transforms, _ = model.get_bone_transforms(torch.from_numpy(pose), posed["rest_bone_poses"])
            ref_transforms.append(transforms[0, :, :3, :].numpy())
            ref_vertices.append(posed["vertices"][0].numpy()[ref_index])
            ref_shape.append(s)

    meta = {
        "source": "anny (NAVER LABS Europe), anny.Anny(rig='cmu_mb'), topology 'anny', MakeHuman assets",
        "anny_version": anny.__version__,
        "torch_version": torch.__version__,
        "axes": "Z up, facing -Y, the body's left +X, metres; pelvis near the origin",
        "shapes": SHAPES,
        "keypoints": list(KEYPOINTS),
        "reference": {"poses_per_shape": REFERENCE_POSES, "vertices": REFERENCE_VERTICES, "seed": REFERENCE_SEED},
        "built_by": "scripts/build_body_asset.py",
    }
    arrays = {
        "meta_json": np.array(json.dumps(meta, sort_keys=True)),
        "bone_labels": np.array(labels),
        "bone_parents": parents,
        "faces": faces.astype(np.uint16),
        "vertex_bone_indices": bone_indices.astype(np.uint8),
        "vertex_bone_weights": bone_weights.astype(np.float32),
        "shape_names": np.array(list(SHAPES)),
        "rest_vertices": np.stack(rest_vertices).astype(np.float32),
        "rest_bone_heads": np.stack(rest_heads).astype(np.float32),
        "rest_bone_tails": np.stack(rest_tails).astype(np.float32),
        "keypoint_names": np.array(KEYPOINTS),
        "regressor_rows": np.concatenate(reg_rows).astype(np.uint8),
        "regressor_vertices": np.concatenate(reg_cols).astype(np.uint16),
        "regressor_weights": np.concatenate(reg_w).astype(np.float32),
        "reference_shape": np.array(ref_shape, dtype=np.uint8),
        "reference_transforms": np.stack(ref_transforms).astype(np.float32),
        "reference_vertex_index": ref_index.astype(np.uint16),
        "reference_vertices": np.stack(ref_vertices).astype(np.float32),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, out)
    return {"out": str(out), "bytes": out.stat().st_size, "vertices": int(len(bone_indices)), "faces": int(len(faces)),
            "bones": len(labels), "shapes": list(SHAPES), "anny_version": anny.__version__}


def _rodrigues(axis_angle: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices of axis-angle vectors (N, 3), radians."""
    angle = np.linalg.norm(axis_angle, axis=-1, keepdims=True)
    axis = axis_angle / np.maximum(angle, 1e-12)
    x, y, z = axis[:, 0], axis[:, 1], axis[:, 2]
    zero = np.zeros_like(x)
    k = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)
    a = angle[..., None]
    return np.eye(3) + np.sin(a) * k + (1.0 - np.cos(a)) * (k @ k)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=OUT_DEFAULT, help=f"output .npz (default {OUT_DEFAULT})")
    args = parser.parse_args()
    print(json.dumps(build(args.out), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
