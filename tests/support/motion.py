"""Small synthetic ASF/AMC and BVH files for the motion tests (geometry known in closed form)."""

from __future__ import annotations

from pathlib import Path

ASF_UNIT_M = 0.0254 / 0.45

# (name, parent, direction (Y up, left = +x, front = +z), length in ASF units, dofs, axis)
SYNTH_BONES = (
    ("lhipjoint", "root", (1, 0, 0), 1.5, "", "0 0 0"),
    ("lfemur", "lhipjoint", (0, -1, 0), 7.0, "rx ry rz", "0 0 0"),
    ("ltibia", "lfemur", (0, -1, 0), 7.0, "rx", "0 0 0"),
    ("lfoot", "ltibia", (0, 0, 1), 2.0, "rx", "0 0 0"),
    ("rhipjoint", "root", (-1, 0, 0), 1.5, "", "0 0 0"),
    ("rfemur", "rhipjoint", (0, -1, 0), 7.0, "rx ry rz", "0 0 0"),
    ("rtibia", "rfemur", (0, -1, 0), 7.0, "rx", "{rtibia_axis}"),
    ("rfoot", "rtibia", (0, 0, 1), 2.0, "rx", "0 0 0"),
    ("lowerback", "root", (0, 1, 0), 3.0, "rx ry rz", "0 0 0"),
    ("thorax", "lowerback", (0, 1, 0), 3.0, "rx ry rz", "0 0 0"),
    ("lowerneck", "thorax", (0, 1, 0), 2.0, "rx ry rz", "0 0 0"),
    ("head", "lowerneck", (0, 1, 0), 2.5, "rx ry rz", "0 0 0"),
    ("lclavicle", "thorax", (1, 0, 0), 3.0, "ry rz", "0 0 0"),
    ("lhumerus", "lclavicle", (0, -1, 0), 5.0, "rx ry rz", "0 0 0"),
    ("lradius", "lhumerus", (0, -1, 0), 4.5, "rx", "0 0 0"),
    ("rclavicle", "thorax", (-1, 0, 0), 3.0, "ry rz", "0 0 0"),
    ("rhumerus", "rclavicle", (0, -1, 0), 5.0, "rx ry rz", "0 0 0"),
    ("rradius", "rhumerus", (0, -1, 0), 4.5, "rx", "0 0 0"),
)


def asf_text(rtibia_axis: str = "0 0 0") -> str:
    out = [
        "# synthetic", ":version 1.10", ":name TEST", ":units", "  mass 1.0", "  length 0.45", "  angle deg",
        ":root", "   order TX TY TZ RX RY RZ", "   axis XYZ", "   position 0 0 0", "   orientation 0 0 0", ":bonedata",
    ]
    for i, (name, _, direction, length, dofs, axis) in enumerate(SYNTH_BONES, start=1):
        out += ["  begin", f"     id {i}", f"     name {name}", f"     direction {direction[0]} {direction[1]} {direction[2]}",
                f"     length {length}", f"     axis {axis.format(rtibia_axis=rtibia_axis)} XYZ"]
        if dofs:
            out.append(f"    dof {dofs}")
        out.append("  end")
    children: dict[str, list[str]] = {}
    for name, parent, *_ in SYNTH_BONES:
        children.setdefault(parent, []).append(name)
    out += [":hierarchy", "  begin"] + [f"    {p} {' '.join(c)}" for p, c in children.items()] + ["  end"]
    return "\n".join(out) + "\n"


def amc_text(frames: list[dict[str, str]], root: str = "0 17 0 0 0 0") -> str:
    """AMC text: each frame maps bone -> values (others zero)."""
    out = ["#!OML:ASF synthetic", ":FULLY-SPECIFIED", ":DEGREES"]
    for f, values in enumerate(frames, start=1):
        out.append(str(f))
        out.append(f"root {values.get('root', root)}")
        for name, _, _, _, dofs, _ in SYNTH_BONES:
            if dofs:
                out.append(f"{name} {values.get(name, ' '.join('0' for _ in dofs.split()))}")
    return "\n".join(out) + "\n"


def write_asf_amc(directory: Path, frames: list[dict[str, str]], rtibia_axis: str = "0 0 0", subject: str = "42") -> Path:
    (directory / f"{subject}.asf").write_text(asf_text(rtibia_axis))
    amc = directory / f"{subject}_01.amc"
    amc.write_text(amc_text(frames))
    return amc


def _joint(name: str, offset: tuple[float, float, float], children: str, indent: str, channels: str = "3 Zrotation Xrotation Yrotation") -> str:
    return (
        f"{indent}JOINT {name}\n{indent}{{\n{indent}  OFFSET {offset[0]} {offset[1]} {offset[2]}\n"
        f"{indent}  CHANNELS {channels}\n{children}{indent}}}\n"
    )


def _end(offset: tuple[float, float, float], indent: str) -> str:
    return f"{indent}End Site\n{indent}{{\n{indent}  OFFSET {offset[0]} {offset[1]} {offset[2]}\n{indent}}}\n"


def _chain(names_offsets, end_offset, indent="  ") -> str:
    """Nested joints (name, offset) ending in an End Site."""
    if not names_offsets:
        return _end(end_offset, indent)
    (name, offset), rest = names_offsets[0], names_offsets[1:]
    return _joint(name, offset, _chain(rest, end_offset, indent + "  "), indent)


BVH_CHANNELS = 3 * 18 + 6  # 18 rotating joints + the root


def bvh_text(frame_rows: list[list[float]], frame_time_s: float = 0.1) -> str:
    """A DAZ-named BVH in centimetres (about 170 cm tall); rows of BVH_CHANNELS values."""
    spine = _joint(
        "abdomen", (0, 10, 0),
        _joint(
            "chest", (0, 30, 0),
            _chain([("neck", (0, 12, 0)), ("head", (0, 10, 0))], (0, 18, 0), "      ")
            + _chain([("rCollar", (-3, 10, 0)), ("rShldr", (-15, 0, 0)), ("rForeArm", (-28, 0, 0)), ("rHand", (-25, 0, 0))], (-8, 0, 0), "      ")
            + _chain([("lCollar", (3, 10, 0)), ("lShldr", (15, 0, 0)), ("lForeArm", (28, 0, 0)), ("lHand", (25, 0, 0))], (8, 0, 0), "      "),
            "    ",
        ),
        "  ",
    )
    legs = (
        _chain([("rThigh", (-9, -3, 0)), ("rShin", (0, -43, 0)), ("rFoot", (0, -42, 0))], (0, -8, 12))
        + _chain([("lThigh", (9, -3, 0)), ("lShin", (0, -43, 0)), ("lFoot", (0, -42, 0))], (0, -8, 12))
    )
    header = (
        "HIERARCHY\nROOT hip\n{\n  OFFSET 0 0 0\n  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation\n"
        + spine + legs + "}\n"
    )
    body = "".join(" ".join(f"{v:g}" for v in row) + "\n" for row in frame_rows)
    return header + f"MOTION\nFrames: {len(frame_rows)}\nFrame Time: {frame_time_s}\n" + body


BVH_JOINT_ORDER = ("abdomen", "chest", "neck", "head", "rCollar", "rShldr", "rForeArm", "rHand",
                   "lCollar", "lShldr", "lForeArm", "lHand", "rThigh", "rShin", "rFoot", "lThigh", "lShin", "lFoot")


def bvh_row(root_cm=(0.0, 96.0, 0.0), **rotations_deg: tuple[float, float, float]) -> list[float]:
    """One frame: root position and, per joint, (Z, X, Y) rotation degrees (others zero)."""
    row = [*root_cm, 0.0, 0.0, 0.0]
    for name in BVH_JOINT_ORDER:
        row += list(rotations_deg.get(name, (0.0, 0.0, 0.0)))
    return row
