"""The rendered subject's body: the mesh, skinning and keypoint regressor exported from anny (scripts/build_body_asset.py).

The asset's frame is anny's: metres, Z up, the body facing -Y, its left at +X, in the rest
pose (an A-pose). Licence and provenance: ``sim_bridge/body/ASSET.md``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

ASSET_PATH = Path(__file__).resolve().parent / "anny_cmu_mb.npz"

_ARRAYS = ("meta_json", "bone_labels", "bone_parents", "faces", "vertex_bone_indices", "vertex_bone_weights",
           "shape_names", "rest_vertices", "keypoint_names", "regressor_rows", "regressor_vertices", "regressor_weights",
           "reference_shape", "reference_transforms", "reference_vertex_index", "reference_vertices")


class BodyAssetError(ValueError):
    """The body asset file is missing or malformed (the message names the file and the array)."""


@dataclass(frozen=True)
class BodyAsset:
    """One rigged body mesh with a few shapes, as exported from anny.

    bone_labels: (B,) bone names (CMU/MotionBuilder style, e.g. "LeftForeArm"); bone_parents: (B,) parent index, -1 at the root.
    faces: (F, 3) vertex indices, counter-clockwise seen from outside.
    skin_weights: (V, B) dense linear-blend skinning weights (rows sum to 1).
    shape_names: (S,) names; rest_vertices: (S, V, 3) each shape's rest vertices, metres.
    keypoint_names: (K,) anny's COCO keypoints kept; regressor: (K, V) sparse-in-content weights (rows sum to 1).
    reference_*: anny's own skinning of a few poses, for the tests (transforms (P, B, 3, 4),
    vertices (P, R, 3) at ``reference_vertex_index`` (R,), of shape ``reference_shape`` (P,)).
    """

    path: str
    meta: dict
    bone_labels: tuple[str, ...]
    bone_parents: np.ndarray
    faces: np.ndarray
    skin_weights: np.ndarray = field(repr=False)
    shape_names: tuple[str, ...]
    rest_vertices: np.ndarray = field(repr=False)
    keypoint_names: tuple[str, ...]
    regressor: np.ndarray = field(repr=False)
    reference_shape: np.ndarray = field(repr=False)
    reference_transforms: np.ndarray = field(repr=False)
    reference_vertex_index: np.ndarray = field(repr=False)
    reference_vertices: np.ndarray = field(repr=False)

    @property
    def num_vertices(self) -> int:
        return int(self.rest_vertices.shape[1])

    @property
    def num_bones(self) -> int:
        return len(self.bone_labels)

    def bone(self, label: str) -> int:
        """Index of the bone named ``label``."""
        try:
            return self.bone_labels.index(label)
        except ValueError:
            raise BodyAssetError(f"body asset {self.path}: no bone named {label!r}") from None

    def shape_index(self, name: str) -> int:
        try:
            return self.shape_names.index(name)
        except ValueError:
            raise BodyAssetError(f"body asset {self.path}: no body shape {name!r} (has {', '.join(self.shape_names)})") from None

    def keypoints(self, vertices_m: np.ndarray) -> np.ndarray:
        """anny's keypoints (..., K, 3) of vertices (..., V, 3)."""
        return self.regressor @ vertices_m

    def keypoint(self, name: str) -> int:
        try:
            return self.keypoint_names.index(name)
        except ValueError:
            raise BodyAssetError(f"body asset {self.path}: no keypoint {name!r}") from None


def load_body_asset(path: str | Path = ASSET_PATH) -> BodyAsset:
    """The body asset at ``path`` (default: the one shipped), checked; arrays read-only. Cached per path."""
    return _load(str(Path(path).resolve()))


@lru_cache(maxsize=4)
def _load(path: str) -> BodyAsset:
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise BodyAssetError(f"body asset {path}: cannot read it ({exc}); rebuild it with scripts/build_body_asset.py") from None
    with data:
        missing = [name for name in _ARRAYS if name not in data.files]
        if missing:
            raise BodyAssetError(f"body asset {path}: missing arrays {', '.join(missing)}")
        arrays = {name: data[name] for name in _ARRAYS}
    labels = tuple(str(x) for x in arrays["bone_labels"])
    n_bones = len(labels)
    rest = arrays["rest_vertices"].astype(np.float64)
    if rest.ndim != 3 or rest.shape[2] != 3 or not np.all(np.isfinite(rest)):
        raise BodyAssetError(f"body asset {path}: rest_vertices must be finite (S, V, 3), got {rest.shape}")
    n_vertices = rest.shape[1]
    parents = arrays["bone_parents"].astype(np.intp)
    if parents.shape != (n_bones,) or parents[0] != -1 or np.any(parents[1:] < 0) or np.any(parents[1:] >= np.arange(1, n_bones)):
        raise BodyAssetError(f"body asset {path}: bone_parents must list a parent before each child, root first")
    faces = arrays["faces"].astype(np.intp)
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= n_vertices:
        raise BodyAssetError(f"body asset {path}: faces must be (F, 3) indices below {n_vertices}")
    index, weight = arrays["vertex_bone_indices"].astype(np.intp), arrays["vertex_bone_weights"].astype(np.float64)
    if index.shape != weight.shape or index.shape[0] != n_vertices or index.max() >= n_bones:
        raise BodyAssetError(f"body asset {path}: vertex_bone_indices/weights must be (V, K) with bones below {n_bones}")
    skin = np.zeros((n_vertices, n_bones))
    np.add.at(skin, (np.arange(n_vertices)[:, None], index), weight)  # padded entries repeat an index with weight 0
    if np.max(np.abs(skin.sum(axis=1) - 1.0)) > 1e-4:
        raise BodyAssetError(f"body asset {path}: vertex_bone_weights rows must sum to 1")
    names = tuple(str(x) for x in arrays["keypoint_names"])
    rows, cols, w = arrays["regressor_rows"].astype(np.intp), arrays["regressor_vertices"].astype(np.intp), arrays["regressor_weights"]
    if rows.max() >= len(names) or cols.max() >= n_vertices:
        raise BodyAssetError(f"body asset {path}: the regressor's rows or vertices are out of range")
    regressor = np.zeros((len(names), n_vertices))
    np.add.at(regressor, (rows, cols), w.astype(np.float64))
    ref_index = arrays["reference_vertex_index"].astype(np.intp)
    out = BodyAsset(
        path=path, meta=json.loads(str(arrays["meta_json"])), bone_labels=labels, bone_parents=parents, faces=faces,
        skin_weights=skin, shape_names=tuple(str(x) for x in arrays["shape_names"]), rest_vertices=rest,
        keypoint_names=names, regressor=regressor, reference_shape=arrays["reference_shape"].astype(np.intp),
        reference_transforms=arrays["reference_transforms"].astype(np.float64), reference_vertex_index=ref_index,
        reference_vertices=arrays["reference_vertices"].astype(np.float64),
    )
    for value in (parents, faces, skin, rest, regressor, out.reference_shape, out.reference_transforms, ref_index,
                  out.reference_vertices):
        value.setflags(write=False)
    return out
