"""The mission's own flight outside the capture, as velocity commands: to the start viewpoint, and the
calibration orbit around the subject. Pure functions of the vehicle state, the subject and ``[mission]``."""

from __future__ import annotations

import math

import numpy as np

GAIN = 0.8
"""Proportional gain of the approach, the orbit's radius and its altitude, 1/s."""


def start_point(subject_m: np.ndarray, home_m: np.ndarray, mission) -> np.ndarray:
    """The start viewpoint (3,) NED m: ``mission.start_radius_m`` from the subject at ``start_bearing_rad``,
    ``start_altitude_m`` above home."""
    return np.array([subject_m[0] + mission.start_radius_m * math.cos(mission.start_bearing_rad),
                     subject_m[1] + mission.start_radius_m * math.sin(mission.start_bearing_rad),
                     home_m[2] - mission.start_altitude_m])


def approach_velocity(target_m: np.ndarray, position_m: np.ndarray, mission) -> np.ndarray:
    """Straight at ``target_m``: ``mission.approach_speed_m_s``, slowing down proportionally near it."""
    d = target_m - position_m
    dist = float(np.linalg.norm(d))
    return d / max(dist, 1e-9) * min(mission.approach_speed_m_s, GAIN * dist)


def orbit_velocity(st, subject_m: np.ndarray, mission) -> np.ndarray:
    """Counter-clockwise (seen from above) around the subject at ``mission.calibration_speed_m_s``, held on the
    start radius and altitude."""
    rel = st.position_m[:2] - subject_m[:2]
    r = float(np.hypot(*rel))
    radial = rel / max(r, 1e-9)
    tangent = np.array([-radial[1], radial[0]])
    horizontal = tangent * mission.calibration_speed_m_s + radial * GAIN * (mission.start_radius_m - r)
    vertical = GAIN * ((st.home_m[2] - mission.start_altitude_m) - st.position_m[2])
    return np.array([horizontal[0], horizontal[1], vertical])
