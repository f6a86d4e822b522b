"""Allowed ranges and choices for config keys, by dotted key. Keys not listed only get a type check.

Each module that owns a section adds its bounds here; the units are those of ``default.toml``.
"""

from __future__ import annotations

BOUNDS: dict[str, tuple[float | None, float | None]] = {
    "camera.width_px": (16, 16384),
    "camera.height_px": (16, 16384),
    "camera.focal_px": (1.0, 1e5),
    "camera.gimbal_pitch_rad": (-1.5708, 0.5236),
    "observation.noise_2d_std_px": (0.0, 100.0),
    "observation.noise_3d_std_m": (0.0, 2.0),
}

CHOICES: dict[str, tuple[object, ...]] = {}

# Tables whose keys are free-form (for example per-joint overrides); only their presence is checked.
OPEN_TABLES: frozenset[str] = frozenset()
