"""BVH reader (HIERARCHY + MOTION) onto an angle-space :class:`ArticulatedMotion`.

A joint's position is its parent's plus R_parent @ OFFSET; its rotation is R_parent @ R_local,
with R_local the product of its rotation channels in the listed order (``Zrotation Xrotation
Yrotation`` -> Rz @ Rx @ Ry). Only the root may carry position channels. Line endings may be
LF, CRLF or mixed. BVH does not declare units: ``length_unit_m`` None picks them from the
rest pose's height (centimetres, ASF units of the cgspeed conversions, inches or metres; see
:func:`guess_length_unit_m`). Y up, converted to NED like ASF.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.skeleton import JOINT_INDEX, NUM_JOINTS

from .errors import MotionError
from .kinematics import Y_UP_TO_NED, ArticulatedMotion, KinematicTree
from .rotations import euler_matrix

# 15 joints -> candidate BVH joint names (case-insensitive), first match wins: the DAZ-friendly
# cgspeed names (10_01.bvh) and the MotionBuilder-friendly ones (cgspeed "mb2", the paper's clips).
BVH_JOINT_MAP: dict[str, tuple[str, ...]] = {
    "neck": ("neck",),  # base of the neck
    "right_shoulder": ("rShldr", "RightArm"),
    "right_elbow": ("rForeArm", "RightForeArm"),
    "right_wrist": ("rHand", "RightHand"),
    "left_shoulder": ("lShldr", "LeftArm"),
    "left_elbow": ("lForeArm", "LeftForeArm"),
    "left_wrist": ("lHand", "LeftHand"),
    "right_hip": ("rThigh", "RightUpLeg"),
    "right_knee": ("rShin", "RightLeg"),
    "right_ankle": ("rFoot", "RightFoot"),
    "left_hip": ("lThigh", "LeftUpLeg"),
    "left_knee": ("lShin", "LeftLeg"),
    "left_ankle": ("lFoot", "LeftFoot"),
}
"""The pelvis is the ROOT; the head is the End Site of the ``head`` joint, or else the midpoint of ``leftEye`` and ``rightEye``."""

UNIT_CANDIDATES_M: tuple[tuple[str, float, float, float], ...] = (
    # (name, metres per unit, lowest and highest rest height in units accepted)
    ("metres", 1.0, 1.0, 2.5),
    ("ASF units (inch * 0.45)", 0.0254 / 0.45, 17.0, 40.0),
    ("inches", 0.0254, 40.0, 99.0),
    ("centimetres", 0.01, 99.0, 250.0),
)


@dataclass
class _Node:
    name: str
    parent: int
    offset: np.ndarray
    channels: tuple[str, ...]
    line: int
    end_site: bool = False


class _Tokens:
    """Whitespace tokens of a text with their line numbers."""

    def __init__(self, path: Path, lines: list[str]):
        self.path = path
        self.items = [(tok, n) for n, line in enumerate(lines, start=1) for tok in line.split()]
        self.pos = 0

    def next(self, what: str) -> tuple[str, int]:
        if self.pos >= len(self.items):
            last = self.items[-1][1] if self.items else 0
            raise MotionError(f"{self.path}:{last}: file ends while reading {what}")
        item = self.items[self.pos]
        self.pos += 1
        return item

    def expect(self, word: str) -> int:
        tok, line = self.next(repr(word))
        if tok.lower() != word.lower():
            raise MotionError(f"{self.path}:{line}: expected {word!r}, got {tok!r}")
        return line

    def number(self, what: str) -> float:
        tok, line = self.next(what)
        try:
            value = float(tok)
        except ValueError:
            raise MotionError(f"{self.path}:{line}: {what}: expected a number, got {tok!r}") from None
        if not np.isfinite(value):
            raise MotionError(f"{self.path}:{line}: {what} is not finite")
        return value


_CHANNELS = {"xposition", "yposition", "zposition", "xrotation", "yrotation", "zrotation"}


def _parse_joint(tokens: _Tokens, nodes: list[_Node], parent: int, name: str, line: int) -> None:
    tokens.expect("{")
    tok, l_off = tokens.next("OFFSET")
    if tok.upper() != "OFFSET":
        raise MotionError(f"{tokens.path}:{l_off}: joint {name}: expected OFFSET, got {tok!r}")
    offset = np.array([tokens.number(f"joint {name} OFFSET") for _ in range(3)])
    tok, l_ch = tokens.next("CHANNELS")
    if tok.upper() != "CHANNELS":
        raise MotionError(f"{tokens.path}:{l_ch}: joint {name}: expected CHANNELS, got {tok!r}")
    count = tokens.number(f"joint {name} channel count")
    if count != int(count) or not 0 <= count <= 6:
        raise MotionError(f"{tokens.path}:{l_ch}: joint {name}: channel count must be 0..6, got {count:g}")
    channels = tuple(tokens.next(f"joint {name} channels")[0] for _ in range(int(count)))
    bad = [c for c in channels if c.lower() not in _CHANNELS]
    if bad or len({c.lower() for c in channels}) != len(channels):
        raise MotionError(f"{tokens.path}:{l_ch}: joint {name}: bad or repeated channels {' '.join(channels)!r}")
    if parent >= 0 and any(c.lower().endswith("position") for c in channels):
        raise MotionError(f"{tokens.path}:{l_ch}: joint {name}: position channels are only supported on the ROOT")
    index = len(nodes)
    nodes.append(_Node(name, parent, offset, channels, line))
    while True:
        tok, l_tok = tokens.next(f"the body of joint {name}")
        key = tok.upper()
        if key == "}":
            return
        if key == "JOINT":
            child, l_child = tokens.next("a joint name")
            _parse_joint(tokens, nodes, index, child, l_child)
        elif key == "END":
            tokens.expect("Site")
            tokens.expect("{")
            tokens.expect("OFFSET")
            end = np.array([tokens.number(f"End Site of {name} OFFSET") for _ in range(3)])
            tokens.expect("}")
            nodes.append(_Node(f"{name}/End Site", index, end, (), l_tok, end_site=True))
        else:
            raise MotionError(f"{tokens.path}:{l_tok}: joint {name}: unexpected {tok!r}")


def guess_length_unit_m(rest_height: float, path: Path) -> float:
    """Metres per file unit from the rest pose's height in file units (:data:`UNIT_CANDIDATES_M`)."""
    for _, metres, low, high in UNIT_CANDIDATES_M:
        if low <= rest_height < high:
            return metres
    raise MotionError(
        f"{path}: cannot tell the length unit from the rest height {rest_height:.3g} (expected a standing "
        "person in metres, ASF units, inches or centimetres); pass length_unit_m"
    )


def _joint_nodes(nodes: list[_Node], path: Path) -> tuple[tuple[int, ...], ...]:
    by_name = {n.name.lower(): i for i, n in enumerate(nodes) if not n.end_site}
    out: list[tuple[int, ...]] = [()] * NUM_JOINTS
    out[JOINT_INDEX["pelvis"]] = (0,)
    for joint, candidates in BVH_JOINT_MAP.items():
        found = next((by_name[c.lower()] for c in candidates if c.lower() in by_name), None)
        if found is None:
            raise MotionError(f"{path}: no joint named {' or '.join(candidates)} for the {joint.replace('_', ' ')}")
        out[JOINT_INDEX[joint]] = (found,)
    head = by_name.get("head")
    head_end = [i for i, n in enumerate(nodes) if n.end_site and head is not None and n.parent == head]
    eyes = [by_name[e] for e in ("lefteye", "righteye") if e in by_name]
    if len(head_end) == 1:
        out[JOINT_INDEX["head"]] = (head_end[0],)
    elif len(eyes) == 2:
        out[JOINT_INDEX["head"]] = tuple(eyes)
    else:
        raise MotionError(f"{path}: no head End Site nor leftEye/rightEye joints for the head")
    return tuple(out)


def read_bvh(path: Path, length_unit_m: float | None = None) -> ArticulatedMotion:
    """A BVH file in angle space at its own frame time (times from 0); lengths in metres."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="latin-1").splitlines()
    except OSError as exc:
        raise MotionError(f"{path}: cannot read: {exc.strerror or exc}") from None
    tokens = _Tokens(path, lines)
    tokens.expect("HIERARCHY")
    tok, line = tokens.next("ROOT")
    if tok.upper() != "ROOT":
        raise MotionError(f"{path}:{line}: expected ROOT, got {tok!r}")
    root_name, root_line = tokens.next("the root name")
    nodes: list[_Node] = []
    _parse_joint(tokens, nodes, -1, root_name, root_line)
    tokens.expect("MOTION")
    tokens.expect("Frames:")
    num_frames = tokens.number("Frames")
    frame_line = tokens.items[tokens.pos - 1][1]
    if num_frames != int(num_frames) or num_frames < 1:
        raise MotionError(f"{path}:{frame_line}: Frames must be a positive integer, got {num_frames:g}")
    tokens.expect("Frame")
    tokens.expect("Time:")
    frame_time_s = tokens.number("Frame Time")
    if frame_time_s <= 0:
        raise MotionError(f"{path}:{tokens.items[tokens.pos - 1][1]}: Frame Time must be positive, got {frame_time_s:g}")
    num_channels = sum(len(n.channels) for n in nodes)
    data_items = tokens.items[tokens.pos :]
    expected = int(num_frames) * num_channels
    if len(data_items) < expected:
        last = data_items[-1][1] if data_items else frame_line
        raise MotionError(
            f"{path}:{last}: {len(data_items)} motion values for {int(num_frames)} frames x {num_channels} channels "
            f"({expected}); the file is truncated or Frames is wrong"
        )
    if len(data_items) > expected:
        raise MotionError(f"{path}:{data_items[expected][1]}: more motion values than {int(num_frames)} frames x {num_channels} channels")
    try:
        data = np.array([float(t) for t, _ in data_items]).reshape(int(num_frames), num_channels)
    except ValueError:
        bad = next((t, n) for t, n in data_items if not _is_float(t))
        raise MotionError(f"{path}:{bad[1]}: motion value {bad[0]!r} is not a number") from None
    if not np.all(np.isfinite(data)):
        bad_row = int(np.argwhere(~np.isfinite(data))[0, 0])
        raise MotionError(f"{path}: motion frame {bad_row + 1} has a non-finite value")

    offsets = np.array([n.offset for n in nodes])
    parents = np.array([n.parent for n in nodes])
    joint_nodes = _joint_nodes(nodes, path)
    if length_unit_m is None:
        rest_tree = KinematicTree(tuple(n.name for n in nodes), parents, offsets, False, joint_nodes, Y_UP_TO_NED)
        rest = rest_tree.node_positions(np.zeros((1, 3)), np.broadcast_to(np.eye(3), (1, len(nodes), 3, 3)))[0]
        length_unit_m = guess_length_unit_m(float(np.ptp(rest[:, 1])), path)
    elif not (np.isfinite(length_unit_m) and length_unit_m > 0):
        raise MotionError(f"read_bvh: length_unit_m must be positive, got {length_unit_m!r}")

    rotations = np.broadcast_to(np.eye(3), (int(num_frames), len(nodes), 3, 3)).copy()
    root_pos = np.zeros((int(num_frames), 3))
    column = 0
    for i, node in enumerate(nodes):
        names = [c.lower() for c in node.channels]
        cols = {c: column + k for k, c in enumerate(names)}
        column += len(names)
        for axis_index, axis in enumerate("xyz"):
            if f"{axis}position" in cols:
                root_pos[:, axis_index] = data[:, cols[f"{axis}position"]]
        rot_axes = "".join(c[0] for c in names if c.endswith("rotation"))
        if rot_axes:
            angles = np.radians(data[:, [cols[f"{a}rotation"] for a in rot_axes]])
            rotations[:, i] = euler_matrix(angles, rot_axes)
    root_pos = (root_pos + offsets[0]) * length_unit_m
    tree = KinematicTree(
        names=tuple(n.name for n in nodes),
        parents=parents,
        offsets_m=offsets * length_unit_m,
        offset_in_own_frame=False,
        joint_nodes=joint_nodes,
        to_ned=Y_UP_TO_NED,
    )
    times = np.arange(int(num_frames)) * frame_time_s
    return ArticulatedMotion(path.name, tree, times, root_pos, rotations)


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True
