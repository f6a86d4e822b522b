"""Linear-blend skinning in numpy: each vertex moved by the weighted sum of its bones' affine transforms.

The same arithmetic as anny's own LBS (``anny.skinning``), so the asset's reference vertices
are reproduced to float precision; one matrix product blends the transforms of all vertices.
"""

from __future__ import annotations

import numpy as np


def skin(rest_vertices_m: np.ndarray, skin_weights: np.ndarray, transforms: np.ndarray) -> np.ndarray:
    """Posed vertices (V, 3) of rest vertices (V, 3) under bone transforms (B, 3, 4) with weights (V, B).

    A transform maps a rest point x to ``T[:, :3] @ x + T[:, 3]`` (rest frame to the posed frame).
    """
    transforms = np.asarray(transforms, dtype=float)
    n_bones = skin_weights.shape[1]
    if transforms.shape != (n_bones, 3, 4):
        raise ValueError(f"skin: transforms must have shape ({n_bones}, 3, 4), got {transforms.shape}")
    if not np.all(np.isfinite(transforms)):
        raise ValueError("skin: transforms must be finite")
    blended = (skin_weights @ transforms.reshape(n_bones, 12)).reshape(-1, 3, 4)  # (V, 3, 4)
    return np.einsum("vij,vj->vi", blended[:, :, :3], rest_vertices_m) + blended[:, :, 3]
