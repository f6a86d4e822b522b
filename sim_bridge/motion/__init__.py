"""Motion sources: the subject's 15 joints over time in the NED world, from CMU mocap files or procedurally.

``load_motion(spec, ...)`` is the one entry point; see docs/motion.md for specs, joint mappings and frames.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import numpy as np

from .clip import MotionClip
from .errors import MotionError
from .kinematics import Y_UP_TO_NED, ArticulatedMotion, facing_yaw_rad, place
from .procedural import DEFAULT_DURATION_S, PROCEDURAL_MOTIONS, PROCEDURAL_OPTIONS, generate

__all__ = [
    "MotionClip",
    "MotionError",
    "PROCEDURAL_MOTIONS",
    "PROCEDURAL_OPTIONS",
    "DEFAULT_DURATION_S",
    "EXTEND_MODES",
    "Y_UP_TO_NED",
    "facing_yaw_rad",
    "load_motion",
    "read_articulated",
    "SAMPLING_RATE_HZ",
    "sampling_rate",
]

MAX_RATE_HZ = 1000.0
EXTEND_MODES = ("error", "loop", "mirror")

SAMPLING_RATE_HZ = 60.0
"""The least rate of a clip that a world samples at any time (its cameras' frames, which follow a capture
that starts between two frames): linearly interpolated between samples at the 5 Hz camera rate, the motion
would lose its curvature by an amount that depends on that phase, and with it the error of the fused
estimate (up to 13 % with two cameras, docs/motion.md)."""


def sampling_rate(rate_hz: float) -> tuple[float, int]:
    """(the rate to load a clip at, its multiple of ``rate_hz``): the least whole multiple of ``rate_hz`` that
    reaches :data:`SAMPLING_RATE_HZ`, so that the frames at ``rate_hz`` are still exactly samples."""
    factor = max(1, math.ceil(SAMPLING_RATE_HZ / float(rate_hz) - 1e-9))
    return float(rate_hz) * factor, factor
_AMC_WITH_ASF = re.compile(r"^(?P<amc>.+\.amc):(?P<asf>.+\.asf)$", re.IGNORECASE)


def _check_args(rate_hz, start_time_s, position_m, heading_rad, num_frames) -> tuple[float, float]:
    if isinstance(rate_hz, bool) or not isinstance(rate_hz, (int, float)) or not (0 < rate_hz <= MAX_RATE_HZ):
        raise MotionError(f"load_motion: rate_hz must be in (0, {MAX_RATE_HZ:g}] Hz, got {rate_hz!r}")
    if not isinstance(start_time_s, (int, float)) or not math.isfinite(start_time_s):
        raise MotionError(f"load_motion: start_time_s must be finite, got {start_time_s!r}")
    try:
        north, east = (float(v) for v in position_m)
    except (TypeError, ValueError):
        raise MotionError(f"load_motion: position_m must be (north, east) in metres, got {position_m!r}") from None
    if not (math.isfinite(north) and math.isfinite(east)):
        raise MotionError(f"load_motion: position_m must be finite, got {position_m!r}")
    if not isinstance(heading_rad, (int, float)) or not math.isfinite(heading_rad):
        raise MotionError(f"load_motion: heading_rad must be finite, got {heading_rad!r}")
    if num_frames is not None and (isinstance(num_frames, bool) or not isinstance(num_frames, (int, np.integer)) or num_frames < 1):
        raise MotionError(f"load_motion: num_frames must be a positive integer or None, got {num_frames!r}")
    return north, east


def _parse_procedural(spec: str) -> tuple[str, dict[str, float]] | None:
    name, _, opts = spec.partition(":")
    if name not in PROCEDURAL_MOTIONS:
        return None
    options: dict[str, float] = {}
    for item in filter(None, (o.strip() for o in opts.split(","))):
        key, eq, value = item.partition("=")
        try:
            if not eq:
                raise ValueError
            options[key.strip()] = float(value)
        except ValueError:
            raise MotionError(f"motion spec {spec!r}: option {item!r} must be key=number") from None
        if not math.isfinite(options[key.strip()]):
            raise MotionError(f"motion spec {spec!r}: option {key.strip()} must be finite")
    return name, options


def read_articulated(spec: str) -> ArticulatedMotion:
    """The motion of a file spec (``x.amc``, ``x.amc:y.asf`` or ``x.bvh``) in angle space, at the file's own rate."""
    match = _AMC_WITH_ASF.match(spec)
    if match:
        from .asf_amc import read_asf_amc

        return read_asf_amc(Path(match["amc"]), Path(match["asf"]))
    path = Path(spec)
    suffix = path.suffix.lower()
    if suffix == ".amc":
        from .asf_amc import default_asf_path, read_asf_amc

        return read_asf_amc(path, default_asf_path(path))
    if suffix == ".bvh":
        from .bvh import read_bvh

        return read_bvh(path)
    raise MotionError(
        f"motion spec {spec!r}: not a procedural motion ({', '.join(PROCEDURAL_MOTIONS)}) nor a .amc/.bvh file"
    )


def load_motion(
    spec: str | os.PathLike,
    *,
    rate_hz: float = 5.0,
    start_time_s: float = 0.0,
    position_m: tuple[float, float] = (0.0, 0.0),
    heading_rad: float = 0.0,
    num_frames: int | None = None,
    seed: int = 0,
    extend: str = "error",
) -> MotionClip:
    """A motion clip placed in the NED world and sampled at ``rate_hz``.

    spec: a procedural motion (``"walk"``, ``"run_circle"``, ``"dance"``, ``"stand"``, optionally
        with options, ``"run_circle:radius_m=5"``), or a ``.amc`` file (its skeleton is the
        ``.asf`` beside it named by subject, ``07_05.amc`` -> ``07.asf``; or ``"x.amc:y.asf"``), or a ``.bvh`` file.
    rate_hz: output frame rate; frames at ``start_time_s + k / rate_hz``.
    position_m: (north, east) of the pelvis at the first frame; heading_rad: the way the subject
        faces at the first frame (NED yaw, 0 = north). The feet stand on the ground d = 0.
    num_frames: frame count; None = the whole file, or DEFAULT_DURATION_S of a procedural motion.
    seed: varies a procedural motion's phase, amplitude and cadence (files ignore it).
    extend: what a file does when ``num_frames`` exceeds its length: ``"error"`` (the default)
        raises, ``"loop"`` loops it with a blended seam and a continued root trajectory
        (:func:`sim_bridge.motion.loop.looped`), ``"mirror"`` plays it back and forth (see
        ``MotionClip.mirrored_to``; every seam is a reversal of the motion).
    Raises MotionError (a ValueError) naming the file and line or the field.
    """
    if isinstance(spec, os.PathLike):
        spec = os.fspath(spec)
    if not isinstance(spec, str) or not spec:
        raise MotionError(f"load_motion: spec must be a non-empty string, got {spec!r}")
    north, east = _check_args(rate_hz, start_time_s, position_m, heading_rad, num_frames)
    if extend not in EXTEND_MODES:
        raise MotionError(f"load_motion: extend must be one of {', '.join(EXTEND_MODES)}, got {extend!r}")
    dt_s = 1.0 / float(rate_hz)
    procedural = _parse_procedural(spec)
    if procedural is not None:
        name, options = procedural
        n = num_frames if num_frames is not None else int(math.floor(DEFAULT_DURATION_S / dt_s + 1e-9)) + 1
        rel_t = dt_s * np.arange(n)
        joints = generate(name, rel_t, seed=seed, **options)
        placed = place(joints, ground_d_m=0.0, position_m=(north, east), heading_rad=heading_rad, facing_yaw_rad_at_start=0.0)
        return MotionClip(spec, start_time_s + rel_t, placed)
    motion = read_articulated(spec)
    available = int(math.floor(float(motion.times_s[-1]) / dt_s + 1e-9)) + 1
    if num_frames is not None and num_frames > available and extend == "error":
        raise MotionError(
            f"load_motion: num_frames={num_frames} exceeds the {available} frames of {spec!r} at {rate_hz:g} Hz"
        )
    name = Path(spec.split(":")[0] if _AMC_WITH_ASF.match(spec) else spec).name
    if num_frames is not None and num_frames > available and extend == "loop":
        from .loop import looped

        native = motion.joints_ned()
        placed = place(native, ground_d_m=motion.ground_d_m(), position_m=(north, east), heading_rad=heading_rad)
        rel_t = dt_s * np.arange(num_frames)
        long = looped(MotionClip(name, motion.times_s - motion.times_s[0], placed), float(rel_t[-1]))
        return MotionClip(name, start_time_s + rel_t, long.pose_at(rel_t))
    n = available if num_frames is None else min(num_frames, available)
    rel_t = dt_s * np.arange(n)
    joints = motion.resampled(rel_t).joints_ned()
    placed = place(joints, ground_d_m=motion.ground_d_m(), position_m=(north, east), heading_rad=heading_rad)
    clip = MotionClip(name, start_time_s + rel_t, placed)
    return clip if num_frames is None or num_frames <= available else clip.mirrored_to(num_frames)
