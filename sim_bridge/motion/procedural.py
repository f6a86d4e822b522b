"""Procedural motions that need no data file: walk, run around a circle, dance with twirls, stand.

Each motion is a set of joint-angle trajectories on one fixed skeleton with the average adult
bone lengths of ``core.skeleton.AVERAGE_BONE_LENGTHS_M`` (about 1.75 m tall, pelvis about
0.95 m above the ground); poses come from forward kinematics, so every bone keeps its length
exactly. Body frame = NED at heading 0: x forward (north), y right (east), z down. Each frame
is lifted so the lower ankle is :data:`ANKLE_HEIGHT_M` above the ground (d = 0), apart from the
short flight phase of the run. The seed varies phase, amplitude and cadence by a few percent.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from core.skeleton import (
    AVERAGE_BONE_LENGTHS_M, BONE_NAMES, HEAD, JOINT_NAMES, L_ANKLE, L_ELBOW, L_HIP, L_KNEE, L_SHOULDER, L_WRIST, NECK,
    NUM_JOINTS, PELVIS, R_ANKLE, R_ELBOW, R_HIP, R_KNEE, R_SHOULDER, R_WRIST,
)

from .errors import MotionError
from .kinematics import KinematicTree
from .rotations import axis_rotation

ANKLE_HEIGHT_M = 0.08
"""Height of the ankle joint above the sole when the foot is flat on the ground."""
GRAVITY_M_S2 = 9.81

# Nodes of the procedural tree = the 15 joints, parents first; node i is the tip of the bone from its parent.
_NODES = (PELVIS, NECK, HEAD, R_SHOULDER, R_ELBOW, R_WRIST, L_SHOULDER, L_ELBOW, L_WRIST,
          R_HIP, R_KNEE, R_ANKLE, L_HIP, L_KNEE, L_ANKLE)
_NODE = {joint: n for n, joint in enumerate(_NODES)}
_PARENT_JOINT = {NECK: PELVIS, HEAD: NECK, R_SHOULDER: NECK, R_ELBOW: R_SHOULDER, R_WRIST: R_ELBOW,
                 L_SHOULDER: NECK, L_ELBOW: L_SHOULDER, L_WRIST: L_ELBOW, R_HIP: PELVIS, R_KNEE: R_HIP,
                 R_ANKLE: R_KNEE, L_HIP: PELVIS, L_KNEE: L_HIP, L_ANKLE: L_KNEE}
_COLLAR_DIR = np.array([0.0, 0.96, 0.28])  # unit: sideways and a little down (shoulders, hips)
_DOWN = np.array([0.0, 0.0, 1.0])
_BONE_DIRECTION = {
    NECK: -_DOWN, HEAD: -_DOWN,
    R_SHOULDER: _COLLAR_DIR, L_SHOULDER: _COLLAR_DIR * [1, -1, 1],
    R_HIP: _COLLAR_DIR, L_HIP: _COLLAR_DIR * [1, -1, 1],
    R_ELBOW: _DOWN, R_WRIST: _DOWN, L_ELBOW: _DOWN, L_WRIST: _DOWN,
    R_KNEE: _DOWN, R_ANKLE: _DOWN, L_KNEE: _DOWN, L_ANKLE: _DOWN,
}


def _bone_length(child: int) -> float:
    parent = _PARENT_JOINT[child]
    a, b = JOINT_NAMES[child], JOINT_NAMES[parent]
    for name in (f"{a}-{b}", f"{b}-{a}"):
        if name in BONE_NAMES:
            return float(AVERAGE_BONE_LENGTHS_M[BONE_NAMES.index(name)])
    raise AssertionError(f"no bone {a}-{b}")


def average_tree() -> KinematicTree:
    """The fixed procedural skeleton: the 15 joints as nodes, average adult bone lengths, rest pose standing, arms down."""
    offsets = np.zeros((NUM_JOINTS, 3))
    parents = np.full(NUM_JOINTS, -1)
    for n, joint in enumerate(_NODES[1:], start=1):
        offsets[n] = _bone_length(joint) * _BONE_DIRECTION[joint]
        parents[n] = _NODE[_PARENT_JOINT[joint]]
    return KinematicTree(
        names=tuple(JOINT_NAMES[j] for j in _NODES),
        parents=parents,
        offsets_m=offsets,
        offset_in_own_frame=True,
        joint_nodes=tuple((_NODE[j],) for j in range(NUM_JOINTS)),
        to_ned=np.eye(3),
    )


@dataclass
class _Angles:
    """Joint angles (T,) in radians; signs: flexion forward positive, abduction outward positive."""

    yaw: np.ndarray
    pelvis_roll: np.ndarray
    pelvis_pitch: np.ndarray
    torso_lean: np.ndarray  # forward
    torso_twist: np.ndarray  # about the spine, clockwise from above
    head_nod: np.ndarray  # forward
    shoulder_flex: tuple[np.ndarray, np.ndarray]  # (right, left)
    shoulder_abd: tuple[np.ndarray, np.ndarray]
    elbow_flex: tuple[np.ndarray, np.ndarray]
    hip_flex: tuple[np.ndarray, np.ndarray]
    hip_abd: tuple[np.ndarray, np.ndarray]
    knee_flex: tuple[np.ndarray, np.ndarray]


def _rotations(a: _Angles) -> np.ndarray:
    """Local rotations (T, 15, 3, 3) of the procedural tree from joint angles."""
    t = a.yaw.size
    rot = np.broadcast_to(np.eye(3), (t, NUM_JOINTS, 3, 3)).copy()
    rx, ry, rz = (lambda v, ax=ax: axis_rotation(ax, v) for ax in "xyz")
    rot[:, _NODE[PELVIS]] = rz(a.yaw) @ ry(a.pelvis_pitch) @ rx(a.pelvis_roll)
    rot[:, _NODE[NECK]] = ry(-a.torso_lean) @ rz(a.torso_twist)  # Ry(+) tilts an upward bone backwards
    rot[:, _NODE[HEAD]] = ry(-a.head_nod)
    for side, (elbow, wrist, knee, ankle, out) in enumerate(
        ((R_ELBOW, R_WRIST, R_KNEE, R_ANKLE, -1.0), (L_ELBOW, L_WRIST, L_KNEE, L_ANKLE, 1.0))
    ):
        # A downward bone: Ry(+) swings it forward, Rx(-) swings it to the right.
        rot[:, _NODE[elbow]] = rx(out * a.shoulder_abd[side]) @ ry(a.shoulder_flex[side])
        rot[:, _NODE[wrist]] = ry(a.elbow_flex[side])
        rot[:, _NODE[knee]] = rx(out * a.hip_abd[side]) @ ry(a.hip_flex[side])
        rot[:, _NODE[ankle]] = ry(-a.knee_flex[side])
    return rot


@dataclass(frozen=True)
class _Style:
    """Seeded variation: phase (rad), amplitude and cadence factors."""

    phase_rad: float
    amplitude: float
    cadence: float

    @classmethod
    def from_seed(cls, seed: int) -> "_Style":
        rng = np.random.default_rng(seed)
        return cls(float(rng.uniform(0, 2 * np.pi)), float(rng.uniform(0.9, 1.1)), float(rng.uniform(0.95, 1.05)))


def _pair(right: np.ndarray, left: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return right, left


def _zeros(t: np.ndarray) -> np.ndarray:
    return np.zeros_like(t)


def _swing_knee(psi: np.ndarray, peak_rad: float, base_rad: float, power: float) -> np.ndarray:
    """Knee flexion that peaks in mid-swing, when the hip passes neutral going forward (psi = 0)."""
    return base_rad + peak_rad * ((1.0 + np.cos(psi)) / 2.0) ** power


def _walk(t: np.ndarray, s: _Style, speed_m_s: float = 1.3) -> tuple[_Angles, np.ndarray, np.ndarray]:
    if not 0.1 <= speed_m_s <= 2.5:
        raise MotionError(f"walk: speed_m_s must be in [0.1, 2.5], got {speed_m_s}")
    freq_hz = 0.9 * np.sqrt(speed_m_s / 1.3) * s.cadence  # strides per second
    psi = 2 * np.pi * freq_hz * t + s.phase_rad
    amp = s.amplitude * min(1.0, speed_m_s / 1.3) ** 0.5
    sin = np.sin(psi)
    angles = _Angles(
        yaw=0.05 * amp * sin,
        pelvis_roll=0.03 * amp * np.sin(2 * psi),
        pelvis_pitch=_zeros(t),
        torso_lean=0.05 + 0.0 * t,
        torso_twist=-0.10 * amp * sin,
        head_nod=0.05 + 0.0 * t,
        shoulder_flex=_pair(-0.30 * amp * sin, 0.30 * amp * sin),
        shoulder_abd=_pair(0.08 + 0.0 * t, 0.08 + 0.0 * t),
        elbow_flex=_pair(0.30 + 0.15 * amp * (1 - sin) / 2, 0.30 + 0.15 * amp * (1 + sin) / 2),
        hip_flex=_pair(0.38 * amp * sin, -0.38 * amp * sin),
        hip_abd=_pair(0.02 + 0.0 * t, 0.02 + 0.0 * t),
        knee_flex=_pair(_swing_knee(psi, 0.65 * amp, 0.08, 3.0), _swing_knee(psi + np.pi, 0.65 * amp, 0.08, 3.0)),
    )
    horizontal = np.stack([speed_m_s * t, 0.02 * amp * sin], axis=-1)
    return angles, horizontal, _zeros(t)


def _run_circle(
    t: np.ndarray, s: _Style, radius_m: float = 3.0, speed_m_s: float = 3.0
) -> tuple[_Angles, np.ndarray, np.ndarray]:
    if not 0.5 <= radius_m <= 100.0:
        raise MotionError(f"run_circle: radius_m must be in [0.5, 100], got {radius_m}")
    if not 0.5 <= speed_m_s <= 8.0:
        raise MotionError(f"run_circle: speed_m_s must be in [0.5, 8], got {speed_m_s}")
    freq_hz = 1.4 * s.cadence
    psi = 2 * np.pi * freq_hz * t + s.phase_rad
    amp = s.amplitude
    sin = np.sin(psi)
    omega = speed_m_s / radius_m
    heading = -omega * t  # counter-clockwise seen from above: the centre is on the left
    lean_in = np.arctan(speed_m_s**2 / (GRAVITY_M_S2 * radius_m))
    angles = _Angles(
        yaw=heading + 0.06 * amp * sin,
        pelvis_roll=-lean_in + 0.0 * t,  # roll left into the turn
        pelvis_pitch=_zeros(t),
        torso_lean=0.18 + 0.0 * t,
        torso_twist=-0.15 * amp * sin,
        head_nod=-0.1 + 0.0 * t,
        shoulder_flex=_pair(-0.55 * amp * sin, 0.55 * amp * sin),
        shoulder_abd=_pair(0.12 + 0.0 * t, 0.12 + 0.0 * t),
        elbow_flex=_pair(1.35 + 0.15 * sin, 1.35 - 0.15 * sin),
        hip_flex=_pair(0.15 + 0.55 * amp * sin, 0.15 - 0.55 * amp * sin),
        hip_abd=_pair(0.02 + 0.0 * t, 0.02 + 0.0 * t),
        knee_flex=_pair(_swing_knee(psi, 1.3 * amp, 0.25, 2.0), _swing_knee(psi + np.pi, 1.3 * amp, 0.25, 2.0)),
    )
    horizontal = np.stack([radius_m * np.sin(omega * t), -radius_m + radius_m * np.cos(omega * t)], axis=-1)
    flight = 0.05 * amp * np.maximum(0.0, np.sin(2 * psi)) ** 2
    return angles, horizontal, flight


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _dance(t: np.ndarray, s: _Style, twirl_period_s: float = 4.0) -> tuple[_Angles, np.ndarray, np.ndarray]:
    """Sway with arm waves and knee bends, then a full twirl with the arms raised, every ``twirl_period_s``."""
    if not 2.0 <= twirl_period_s <= 60.0:
        raise MotionError(f"dance: twirl_period_s must be in [2, 60], got {twirl_period_s}")
    twirl_s = 1.5
    cycle = (t + s.phase_rad / (2 * np.pi) * twirl_period_s) / twirl_period_s
    frac_s = (cycle - np.floor(cycle)) * twirl_period_s
    spin = _smoothstep((frac_s - (twirl_period_s - twirl_s)) / twirl_s)
    yaw = 2 * np.pi * (np.floor(cycle) + spin)
    yaw = yaw - yaw[0] if yaw.size else yaw
    raised = np.sin(np.pi * np.clip((frac_s - (twirl_period_s - twirl_s - 0.5)) / (twirl_s + 0.5), 0, 1)) ** 2
    beat = 2 * np.pi * s.cadence * t + s.phase_rad  # one beat per second
    amp = s.amplitude
    bend = 0.9 * amp * (1 - np.cos(beat)) / 2 * (1 - raised)
    wave = np.sin(beat / 2)
    angles = _Angles(
        yaw=yaw + 0.15 * amp * wave * (1 - raised),
        pelvis_roll=0.06 * amp * wave * (1 - raised),
        pelvis_pitch=_zeros(t),
        torso_lean=0.05 + 0.1 * bend,
        torso_twist=0.2 * amp * np.sin(beat) * (1 - raised),
        head_nod=0.1 * np.sin(beat),
        shoulder_flex=_pair(0.6 * amp * wave * (1 - raised), -0.6 * amp * wave * (1 - raised)),
        shoulder_abd=_pair(0.4 + 0.3 * amp * np.sin(beat) + 2.0 * raised, 0.4 - 0.3 * amp * np.sin(beat) + 2.0 * raised),
        elbow_flex=_pair(0.5 + 0.4 * (1 + wave) / 2 - 0.3 * raised, 0.5 + 0.4 * (1 - wave) / 2 - 0.3 * raised),
        hip_flex=_pair(bend * 0.5, bend * 0.5),
        hip_abd=_pair(0.08 + 0.0 * t, 0.08 + 0.0 * t),
        knee_flex=_pair(0.05 + bend, 0.05 + bend),
    )
    horizontal = np.stack([_zeros(t), 0.05 * amp * wave * (1 - raised)], axis=-1)
    return angles, horizontal, _zeros(t)


def _stand(t: np.ndarray, s: _Style) -> tuple[_Angles, np.ndarray, np.ndarray]:
    """Standing still for calibration: only a slow sway of about a centimetre."""
    sway = np.sin(2 * np.pi * 0.2 * s.cadence * t + s.phase_rad)
    sway2 = np.sin(2 * np.pi * 0.13 * s.cadence * t + 2 * s.phase_rad)
    amp = s.amplitude
    angles = _Angles(
        yaw=0.01 * amp * sway2,
        pelvis_roll=_zeros(t),
        pelvis_pitch=_zeros(t),
        torso_lean=0.02 + 0.01 * amp * sway,
        torso_twist=_zeros(t),
        head_nod=0.03 + 0.01 * amp * sway2,
        shoulder_flex=_pair(0.03 * amp * sway, 0.03 * amp * sway),
        shoulder_abd=_pair(0.15 + 0.0 * t, 0.15 + 0.0 * t),
        elbow_flex=_pair(0.2 + 0.0 * t, 0.2 + 0.0 * t),
        hip_flex=_pair(_zeros(t), _zeros(t)),
        hip_abd=_pair(0.04 + 0.0 * t, 0.04 + 0.0 * t),
        knee_flex=_pair(0.03 + 0.0 * t, 0.03 + 0.0 * t),
    )
    horizontal = np.stack([0.01 * amp * sway, 0.008 * amp * sway2], axis=-1)
    return angles, horizontal, _zeros(t)


_GENERATORS: dict[str, Callable[..., tuple[_Angles, np.ndarray, np.ndarray]]] = {
    "walk": _walk,
    "run_circle": _run_circle,
    "dance": _dance,
    "stand": _stand,
}
PROCEDURAL_MOTIONS: tuple[str, ...] = tuple(_GENERATORS)
PROCEDURAL_OPTIONS: dict[str, tuple[str, ...]] = {
    "walk": ("speed_m_s",),
    "run_circle": ("radius_m", "speed_m_s"),
    "dance": ("twirl_period_s",),
    "stand": (),
}
"""Keyword options of each procedural motion (spec ``"run_circle:radius_m=5,speed_m_s=2.5"``)."""
DEFAULT_DURATION_S = 20.0
"""Length of a procedural clip when no frame count is asked for."""


def generate(name: str, times_s: np.ndarray, *, seed: int = 0, **options: float) -> np.ndarray:
    """Joints (T, 15, 3) in NED of motion ``name`` at times (T,) seconds from the motion's start.

    Heading 0 (north) at the start, pelvis near (0, 0), ground at d = 0, ankles at
    -ANKLE_HEIGHT_M or above. Bone lengths are exactly those of :func:`average_tree`.
    """
    if name not in _GENERATORS:
        raise MotionError(f"unknown procedural motion {name!r}; known: {', '.join(PROCEDURAL_MOTIONS)}")
    unknown = set(options) - set(PROCEDURAL_OPTIONS[name])
    if unknown:
        raise MotionError(
            f"procedural motion {name!r}: unknown option(s) {', '.join(sorted(unknown))}; "
            f"known: {', '.join(PROCEDURAL_OPTIONS[name]) or 'none'}"
        )
    t = np.asarray(times_s, dtype=float)
    angles, horizontal, lift = _GENERATORS[name](t, _Style.from_seed(seed), **options)
    tree = average_tree()
    nodes = tree.node_positions(np.zeros((t.size, 3)), _rotations(angles))
    joints = tree.raw_joints(nodes)
    lowest_ankle_d = np.maximum(joints[:, R_ANKLE, 2], joints[:, L_ANKLE, 2])
    shift = np.zeros((t.size, 3))
    shift[:, :2] = horizontal
    shift[:, 2] = -ANKLE_HEIGHT_M - lowest_ankle_d - lift
    return joints + shift[:, None, :]
