"""A coarser mesh for rendering: vertex clustering on the rest pose, keeping original vertices.

At the distances a drone films a person (3-10 m, a few hundred pixels tall) most of the
mesh's triangles (the face, the fingers) are far below a pixel. Clustering the rest vertices
on a grid of ``cell_m`` and keeping, per cell, the original vertex nearest the cell's mean
leaves a mesh whose vertices are a subset of the original ones (so they skin exactly as
before) with a fraction of the triangles. Triangles that collapse, repeat or turn over are
dropped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CoarseMesh:
    """vertex_index: (V',) original vertices kept; faces: (F', 3) into ``vertex_index``; face_index: (F',) the original face each came from."""

    vertex_index: np.ndarray
    faces: np.ndarray
    face_index: np.ndarray


def coarse_mesh(rest_vertices_m: np.ndarray, faces: np.ndarray, cell_m: float) -> CoarseMesh:
    """The clustered mesh of rest vertices (V, 3) and faces (F, 3) on a grid of ``cell_m`` metres (0: unchanged)."""
    if not (np.isfinite(cell_m) and cell_m >= 0.0):
        raise ValueError(f"coarse_mesh: cell_m must be >= 0, got {cell_m}")
    n = len(rest_vertices_m)
    if cell_m == 0.0:
        return CoarseMesh(np.arange(n), np.asarray(faces), np.arange(len(faces)))
    cells = np.floor(rest_vertices_m / cell_m).astype(np.int64)
    _, cluster = np.unique(cells, axis=0, return_inverse=True)
    cluster = cluster.ravel()
    k = int(cluster.max()) + 1
    counts = np.bincount(cluster, minlength=k)
    mean = np.stack([np.bincount(cluster, rest_vertices_m[:, i], minlength=k) for i in range(3)], axis=1) / counts[:, None]
    dist = np.linalg.norm(rest_vertices_m - mean[cluster], axis=1)
    order = np.lexsort((dist, cluster))  # by cluster, nearest first
    first = np.ones(n, dtype=bool)
    first[1:] = cluster[order[1:]] != cluster[order[:-1]]
    representative = np.empty(k, dtype=np.intp)
    representative[cluster[order[first]]] = order[first]
    mapped = representative[cluster][faces]  # (F, 3) original vertex ids
    ok = (mapped[:, 0] != mapped[:, 1]) & (mapped[:, 1] != mapped[:, 2]) & (mapped[:, 0] != mapped[:, 2])
    before = _normals(rest_vertices_m, faces)
    after = _normals(rest_vertices_m, mapped)
    ok &= np.einsum("fi,fi->f", before, after) > 0.0
    face_index = np.flatnonzero(ok)
    _, unique_at = np.unique(np.sort(mapped[face_index], axis=1), axis=0, return_index=True)
    face_index = face_index[np.sort(unique_at)]
    kept = mapped[face_index]
    vertex_index, local = np.unique(kept, return_inverse=True)
    return CoarseMesh(vertex_index, local.reshape(-1, 3), face_index)


def _normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
