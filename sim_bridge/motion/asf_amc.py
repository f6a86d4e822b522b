"""CMU / Acclaim ASF (skeleton) + AMC (motion) reader, onto an angle-space :class:`ArticulatedMotion`.

Forward kinematics (Acclaim): a bone's global rotation is G = G_parent @ C @ M(dofs) @ C^-1,
with C the bone's ``axis`` (Euler angles, applied in the listed order) and M = Rz @ Ry @ Rx of
its dof angles; its tip = parent tip + length * G @ direction. The root's translation and
rotation come from the AMC ``root`` line in the ASF ``:root order``; its rotation is composed in
the ``:root axis`` order. Lengths: ASF units are inches * ``:units length`` (0.45 for CMU), so
metres = value * 0.0254 / length (0.056444 for CMU). Frames are ``AMC_RATE_HZ`` apart (CMU does
not store the rate; most CMU trials are 120 fps).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.skeleton import JOINT_INDEX, NUM_JOINTS

from .errors import MotionError
from .kinematics import Y_UP_TO_NED, ArticulatedMotion, KinematicTree
from .rotations import euler_matrix

AMC_RATE_HZ = 120.0
INCH_M = 0.0254

# 15 joints -> ASF node ("root" or a bone whose TIP is the joint).
ASF_JOINT_MAP: dict[str, str] = {
    "head": "head",  # top of the head bone
    "neck": "thorax",  # tip of the thorax = start of lowerneck and of both clavicles
    "right_shoulder": "rclavicle",  # clavicle tip = humerus start
    "right_elbow": "rhumerus",
    "right_wrist": "rradius",
    "left_shoulder": "lclavicle",
    "left_elbow": "lhumerus",
    "left_wrist": "lradius",
    "right_hip": "rhipjoint",  # hip-joint tip = femur start
    "right_knee": "rfemur",
    "right_ankle": "rtibia",
    "left_hip": "lhipjoint",
    "left_knee": "lfemur",
    "left_ankle": "ltibia",
    "pelvis": "root",
}


def default_asf_path(amc_path: Path) -> Path:
    """The skeleton beside an AMC file, named by subject: ``07_05.amc`` -> ``07.asf``."""
    subject = amc_path.stem.split("_")[0]
    return amc_path.with_name(f"{subject}.asf")


_CMU_TRIAL = re.compile(r"^(\d+)_\d+$")  # 07_05.amc: subject 07, trial 05
_CMU_SKELETON = re.compile(r"^(\d+)$")  # 07.asf


def check_same_subject(amc_path: Path, asf_path: Path) -> None:
    """CMU names a trial ``SS_TT.amc`` and its subject's skeleton ``SS.asf``: refuse another subject's.

    Every CMU skeleton has the same bones with the same degrees of freedom (only lengths and axes
    differ), so a trial reads on any subject's skeleton and animates a body it was not captured on.
    """
    trial, skeleton = _CMU_TRIAL.match(amc_path.stem), _CMU_SKELETON.match(asf_path.stem)
    if trial and skeleton and int(trial[1]) != int(skeleton[1]):
        raise MotionError(f"{amc_path}: a CMU trial of subject {trial[1]}, but the skeleton {asf_path} is subject "
                          f"{skeleton[1]}'s (its bone lengths and axes would animate another body); "
                          f"give the subject's own, {default_asf_path(amc_path).name}")


@dataclass
class _Bone:
    name: str
    line: int
    direction: np.ndarray | None = None
    length: float | None = None
    axis_deg: np.ndarray | None = None
    axis_order: str = "XYZ"
    dofs: tuple[str, ...] = ()


@dataclass
class AsfSkeleton:
    """A parsed ASF: bones in hierarchy order (parents first), with root channels and units."""

    path: Path
    length_unit_m: float
    angle_scale: float  # to radians
    root_order: tuple[str, ...]
    root_axis: str
    bone_names: list[str] = field(default_factory=list)
    parents: list[int] = field(default_factory=list)  # index into bone_names; -1 = root
    offsets: list[np.ndarray] = field(default_factory=list)  # (3,) metres
    axis_rot: list[np.ndarray] = field(default_factory=list)  # (3, 3) C
    dofs: list[tuple[str, ...]] = field(default_factory=list)


def _floats(path: Path, lineno: int, tokens: list[str], n: int, what: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in tokens[:n]])
    except ValueError:
        raise MotionError(f"{path}:{lineno}: {what}: expected {n} numbers, got {' '.join(tokens)!r}") from None
    if values.size != n or not np.all(np.isfinite(values)):
        raise MotionError(f"{path}:{lineno}: {what}: expected {n} finite numbers, got {' '.join(tokens)!r}")
    return values


def _read_text(path: Path) -> list[str]:
    try:
        return path.read_text(encoding="latin-1").splitlines()
    except OSError as exc:
        raise MotionError(f"{path}: cannot read: {exc.strerror or exc}") from None


def read_asf(path: Path) -> AsfSkeleton:
    """Parse an ASF file; errors name the file and line."""
    path = Path(path)
    lines = _read_text(path)
    section = None
    length_unit = 1.0
    angle_scale = np.pi / 180.0
    root_order: tuple[str, ...] = ("TX", "TY", "TZ", "RX", "RY", "RZ")
    root_axis = "XYZ"
    bones: dict[str, _Bone] = {}
    bone: _Bone | None = None
    hierarchy: list[tuple[int, list[str]]] = []
    in_hierarchy_block = False
    for lineno, raw in enumerate(lines, start=1):
        tokens = raw.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        key = tokens[0].lower()
        if key.startswith(":"):
            section = key
            if section == ":bonedata" or section == ":hierarchy":
                bone = None
            continue
        if section == ":units":
            if key == "length":
                length_unit = float(_floats(path, lineno, tokens[1:], 1, "units length")[0])
                if length_unit <= 0:
                    raise MotionError(f"{path}:{lineno}: units length must be positive")
            elif key == "angle":
                unit = tokens[1].lower() if len(tokens) > 1 else ""
                if unit not in ("deg", "rad"):
                    raise MotionError(f"{path}:{lineno}: units angle must be deg or rad, got {unit!r}")
                angle_scale = np.pi / 180.0 if unit == "deg" else 1.0
        elif section == ":root":
            if key == "order":
                root_order = tuple(t.upper() for t in tokens[1:])
                if sorted(root_order) != sorted(("TX", "TY", "TZ", "RX", "RY", "RZ")):
                    raise MotionError(f"{path}:{lineno}: root order must list TX TY TZ RX RY RZ once each, got {' '.join(tokens[1:])!r}")
            elif key == "axis":
                root_axis = tokens[1].upper() if len(tokens) > 1 else ""
                if sorted(root_axis) != ["X", "Y", "Z"]:
                    raise MotionError(f"{path}:{lineno}: root axis must be a permutation of XYZ, got {root_axis!r}")
        elif section == ":bonedata":
            if key == "begin":
                bone = _Bone(name="", line=lineno)
            elif key == "end":
                if bone is None:
                    raise MotionError(f"{path}:{lineno}: 'end' without 'begin'")
                for attr in ("direction", "length", "axis_deg"):
                    if getattr(bone, attr) is None:
                        raise MotionError(f"{path}:{bone.line}: bone {bone.name or '?'} lacks its {attr.split('_')[0]}")
                if not bone.name:
                    raise MotionError(f"{path}:{bone.line}: bone lacks its name")
                if bone.name in bones or bone.name == "root":
                    raise MotionError(f"{path}:{bone.line}: bone name {bone.name!r} repeated")
                bones[bone.name] = bone
                bone = None
            elif bone is None:
                continue
            elif key == "name":
                bone.name = tokens[1] if len(tokens) > 1 else ""
            elif key == "direction":
                d = _floats(path, lineno, tokens[1:], 3, f"bone {bone.name} direction")
                if np.linalg.norm(d) < 1e-9:
                    raise MotionError(f"{path}:{lineno}: bone {bone.name} direction is zero")
                bone.direction = d / np.linalg.norm(d)
            elif key == "length":
                bone.length = float(_floats(path, lineno, tokens[1:], 1, f"bone {bone.name} length")[0])
                if bone.length < 0:
                    raise MotionError(f"{path}:{lineno}: bone {bone.name} length is negative")
            elif key == "axis":
                bone.axis_deg = _floats(path, lineno, tokens[1:], 3, f"bone {bone.name} axis")
                order = tokens[4].upper() if len(tokens) > 4 else "XYZ"
                if sorted(order) != ["X", "Y", "Z"]:
                    raise MotionError(f"{path}:{lineno}: bone {bone.name} axis order must be a permutation of XYZ, got {order!r}")
                bone.axis_order = order
            elif key == "dof":
                dofs = tuple(t.lower() for t in tokens[1:])
                if not dofs or any(d not in ("rx", "ry", "rz") for d in dofs) or len(set(dofs)) != len(dofs):
                    raise MotionError(f"{path}:{lineno}: bone {bone.name} dof must list rx/ry/rz once each, got {' '.join(tokens[1:])!r}")
                bone.dofs = dofs
        elif section == ":hierarchy":
            if key == "begin":
                in_hierarchy_block = True
            elif key == "end":
                in_hierarchy_block = False
            elif in_hierarchy_block:
                hierarchy.append((lineno, tokens))
    if not bones:
        raise MotionError(f"{path}: no :bonedata bones found (is this an ASF file?)")
    if not hierarchy:
        raise MotionError(f"{path}: no :hierarchy found")

    skel = AsfSkeleton(path, INCH_M / length_unit, angle_scale, root_order, root_axis)
    index = {"root": -1}
    for lineno, tokens in hierarchy:
        parent = tokens[0]
        if parent not in index:
            raise MotionError(f"{path}:{lineno}: hierarchy parent {parent!r} is not defined above (or is not a bone)")
        for child in tokens[1:]:
            if child not in bones:
                raise MotionError(f"{path}:{lineno}: hierarchy names unknown bone {child!r}")
            if child in index:
                raise MotionError(f"{path}:{lineno}: bone {child!r} has two parents")
            b = bones[child]
            index[child] = len(skel.bone_names)
            skel.bone_names.append(child)
            skel.parents.append(index[parent])
            skel.offsets.append(b.length * skel.length_unit_m * b.direction)
            angles = b.axis_deg * angle_scale
            skel.axis_rot.append(euler_matrix(angles[::-1], b.axis_order[::-1].lower()))
            skel.dofs.append(b.dofs)
    missing = set(bones) - set(index)
    if missing:
        raise MotionError(f"{path}: bones not in the :hierarchy: {', '.join(sorted(missing))}")
    return skel


_INT = re.compile(r"^\d+$")


def read_amc(path: Path, skel: AsfSkeleton) -> tuple[np.ndarray, np.ndarray]:
    """Root positions (F, 3) metres in the source frame and local rotations (F, 1 + B, 3, 3) of an AMC file."""
    path = Path(path)
    lines = _read_text(path)
    names = {"root": -1} | {n: i for i, n in enumerate(skel.bone_names)}
    ndof = [6] + [len(d) for d in skel.dofs]
    needed = {n for n, i in names.items() if ndof[i + 1] > 0}
    frames: list[dict[int, list[float]]] = []
    frame_lines: list[int] = []
    current: dict[int, list[float]] | None = None
    for lineno, raw in enumerate(lines, start=1):
        tokens = raw.split()
        if not tokens or tokens[0].startswith("#") or tokens[0].startswith(":"):
            continue
        if len(tokens) == 1 and _INT.match(tokens[0]):
            if int(tokens[0]) != len(frames) + 1:
                raise MotionError(f"{path}:{lineno}: frame number {tokens[0]} out of sequence (expected {len(frames) + 1})")
            current = {}
            frames.append(current)
            frame_lines.append(lineno)
            continue
        if current is None:
            raise MotionError(f"{path}:{lineno}: data before the first frame number: {raw.strip()[:40]!r}")
        name = tokens[0]
        if name not in names:
            raise MotionError(f"{path}:{lineno}: unknown bone {name!r}: the skeleton {skel.path} has no such bone "
                              "(is it this motion's skeleton?)")
        i = names[name]
        if len(tokens) - 1 != ndof[i + 1]:
            dofs = " ".join(skel.root_order) if i < 0 else " ".join(skel.dofs[i]) or "none"
            raise MotionError(f"{path}:{lineno}: bone {name} needs {ndof[i + 1]} value{'s' if ndof[i + 1] != 1 else ''} "
                              f"(dof {dofs} in the skeleton {skel.path}), got {len(tokens) - 1} "
                              "(is it this motion's skeleton?)")
        try:
            current[i] = [float(v) for v in tokens[1:]]
        except ValueError:
            raise MotionError(f"{path}:{lineno}: bone {name}: expected {ndof[i + 1]} numbers, got {raw.strip()!r}") from None
        if not all(math.isfinite(v) for v in current[i]):
            raise MotionError(f"{path}:{lineno}: bone {name}: values must be finite, got {raw.strip()!r}")
    if not frames:
        raise MotionError(f"{path}: no frames found (is this an AMC file?)")
    for f, (frame, lineno) in enumerate(zip(frames, frame_lines)):
        if len(frame) != len(needed):
            absent = sorted(n for n in needed if names[n] not in frame)
            raise MotionError(f"{path}:{lineno}: frame {f + 1} lacks bone(s) {', '.join(absent)}, "
                              f"which the skeleton {skel.path} moves")

    num_frames = len(frames)
    root = np.array([frame[-1] for frame in frames])
    order = list(skel.root_order)
    root_pos = root[:, [order.index("TX"), order.index("TY"), order.index("TZ")]] * skel.length_unit_m
    root_axes = skel.root_axis[::-1].lower()
    root_angles = root[:, [order.index("R" + a.upper()) for a in root_axes]] * skel.angle_scale
    rotations = np.empty((num_frames, 1 + len(skel.bone_names), 3, 3))
    rotations[:, 0] = euler_matrix(root_angles, root_axes)
    for b, dofs in enumerate(skel.dofs):
        c = skel.axis_rot[b]
        if not dofs:
            rotations[:, b + 1] = np.eye(3)
            continue
        values = np.array([frame[b] for frame in frames]) * skel.angle_scale
        angles = np.zeros((num_frames, 3))  # (rz, ry, rx)
        for k, dof in enumerate(dofs):
            angles[:, "zyx".index(dof[1])] = values[:, k]
        rotations[:, b + 1] = c @ euler_matrix(angles, "zyx") @ c.T
    return root_pos, rotations


def asf_tree(skel: AsfSkeleton) -> KinematicTree:
    """The ASF skeleton as a kinematic tree: node 0 = root, node 1 + b = tip of bone b."""
    names = ("root", *skel.bone_names)
    missing = [bone for bone in ASF_JOINT_MAP.values() if bone not in names]
    if missing:
        raise MotionError(f"{skel.path}: lacks the bone(s) {', '.join(missing)} needed for the 15-joint skeleton")
    joint_nodes = [()] * NUM_JOINTS
    for joint, bone in ASF_JOINT_MAP.items():
        joint_nodes[JOINT_INDEX[joint]] = (names.index(bone),)
    return KinematicTree(
        names=names,
        parents=np.array([-1] + [p + 1 for p in skel.parents]),
        offsets_m=np.vstack([np.zeros(3)] + skel.offsets),
        offset_in_own_frame=True,
        joint_nodes=tuple(joint_nodes),
        to_ned=Y_UP_TO_NED,
    )


def read_asf_amc(amc_path: Path, asf_path: Path, rate_hz: float = AMC_RATE_HZ) -> ArticulatedMotion:
    """An AMC motion on its ASF skeleton, in angle space at ``rate_hz`` (times from 0)."""
    amc_path, asf_path = Path(amc_path), Path(asf_path)
    if not amc_path.is_file():
        raise MotionError(f"{amc_path}: AMC file not found")
    if not asf_path.is_file():
        raise MotionError(f"{asf_path}: ASF skeleton for {amc_path.name} not found (give it as 'file.amc:skeleton.asf')")
    check_same_subject(amc_path, asf_path)
    skel = read_asf(asf_path)
    tree = asf_tree(skel)
    root_pos, rotations = read_amc(amc_path, skel)
    times = np.arange(root_pos.shape[0]) / rate_hz
    return ArticulatedMotion(amc_path.name, tree, times, root_pos, rotations)
