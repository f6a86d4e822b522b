"""How a flight looks, shared by the MCAP recorder's Foxglove scene and the Rerun viewer: colours, sizes.

Colours are RGBA in [0, 1]. Candidates are coloured by their predicted uncertainty on a viridis
ramp, scaled between the plan's lowest (dark purple) and highest (yellow) valid candidate;
invalid candidates are grey.
"""

from __future__ import annotations

import numpy as np

FUSED_RGBA = (1.0, 0.55, 0.1, 1.0)
"""The fused skeleton: orange."""
TRUE_RGBA = (0.15, 0.45, 1.0, 1.0)
"""The true (simulated) skeleton: blue."""
FORECAST_RGBA = (0.75, 0.35, 0.9, 0.45)
"""The window's forecast frames: translucent violet."""
DRONE_RGBA = (0.1, 0.1, 0.1, 1.0)
"""The drone and its trail: black."""
CHOSEN_RGBA = (1.0, 0.1, 0.1, 1.0)
"""The chosen candidate's marker: red."""
INVALID_RGBA = (0.6, 0.6, 0.6, 0.5)
"""A candidate outside the envelope: grey."""
OBSERVED_2D_RGBA = (0.1, 0.9, 0.2, 1.0)
"""Observed 2D joints on the image: green."""
REPROJECTED_2D_RGBA = (1.0, 0.55, 0.1, 1.0)
"""The fused pose reprojected into the image: orange, as the fused skeleton."""
TREE_RGBA = (0.45, 0.32, 0.18, 0.85)
"""Cylinders of the scene (trees, posts): bark brown."""
BUILDING_RGBA = (0.6, 0.6, 0.65, 0.7)
"""Boxes of the scene (buildings, walls): translucent grey."""
NO_FLY_RGBA = (0.95, 0.15, 0.1, 0.8)
"""No-fly polygons' outlines: red."""
NO_FLY_DRAWN_HEIGHT_M = 20.0
"""How high a no-fly zone's walls are drawn (it covers every altitude)."""
OCCLUDED_RGBA = (1.0, 0.0, 0.85, 1.0)
"""Joints an obstacle hid from the camera, and their blocked lines of sight: magenta."""
OUT_OF_FRAME_RGBA = (0.55, 0.55, 0.55, 1.0)
"""Joints out of frame (behind the camera or outside the image): grey."""
CHOSEN_VIEW_RGBA = (1.0, 0.1, 0.1, 1.0)
"""The chosen candidate's camera (its frustum at the end of its path): red, as its marker."""
CHOSEN_VIEW_DEPTH_M = 1.0
"""How deep the chosen view's frustum is drawn, metres."""
JOINT_RADIUS_M = 0.04
BONE_WIDTH_M = 0.02

_VIRIDIS = np.array([
    (0.267, 0.005, 0.329), (0.229, 0.322, 0.546), (0.128, 0.567, 0.551), (0.369, 0.789, 0.383), (0.993, 0.906, 0.144),
])


def viridis(t: np.ndarray) -> np.ndarray:
    """(..., 3) RGB of ``t`` in [0, 1] on a five-stop viridis ramp (no matplotlib in the recorder)."""
    t = np.clip(np.asarray(t, dtype=float), 0.0, 1.0) * (len(_VIRIDIS) - 1)
    lo = np.minimum(np.floor(t).astype(int), len(_VIRIDIS) - 2)
    frac = (t - lo)[..., None]
    return _VIRIDIS[lo] * (1.0 - frac) + _VIRIDIS[lo + 1] * frac


def uncertainty_fraction(uncertainty: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(C,) where each valid candidate's uncertainty lies between the plan's valid lowest (0) and highest (1); NaN if invalid."""
    u = np.asarray(uncertainty, dtype=float)
    ok = np.asarray(valid, dtype=bool)
    out = np.full(u.shape, np.nan)
    if ok.any():
        lo, hi = float(u[ok].min()), float(u[ok].max())
        out[ok] = (u[ok] - lo) / (hi - lo) if hi > lo else 0.0
    return out


def candidate_colours(uncertainty: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(C, 4) RGBA: viridis by :func:`uncertainty_fraction` for valid candidates, :data:`INVALID_RGBA` otherwise."""
    frac = uncertainty_fraction(uncertainty, valid)
    out = np.tile(np.asarray(INVALID_RGBA), (frac.size, 1))
    ok = np.isfinite(frac)
    out[ok, :3] = viridis(frac[ok])
    out[ok, 3] = 1.0
    return out
