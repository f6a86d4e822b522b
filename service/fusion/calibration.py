"""Calibration mode (paper section 3.1.2): the subject stands still, the camera moves.

One static pose P (15, 3) NED minimises, over all T calibration frames::

    E_calib = a_p * sum_t sum_j c_tj || Pi(P_j; camera_t, K) - u_tj ||^2  +  a_sym * sum_(l,r) (|bone_l| - |bone_r|)^2

with (l, r) the left/right bone pairs of :data:`core.skeleton.SYMMETRIC_BONE_PAIRS`, and
``a_p = w_p / (T*15)``, ``a_sym = w_sym / 6`` under the "mean" normalisation
(``w_p / (T*15*2)`` under "coordinate", w / 1 under "sum").
The subject's bone lengths are those of P. P is initialised by linear (DLT) triangulation of each
joint over the frames that see it and refined by Gauss-Newton with a line search.

Results are saved as JSON (atomically: temp file + rename) and loaded back with validation.

A fit always returns *some* pose, also when its input was nonsense (a subject who walked during
the orbit, a starved input giving a handful of frames, a mis-posed camera): :func:`check_calibration`
refuses it unless every bone lies in a human range, left and right agree, the fit explains the 2D
joints (its RMS reprojection residual) and the subject stood still (the spread of the per-frame
fused joints over the calibration frames). :class:`CalibrationChecks` holds the bounds
(config ``[calibration]``); each failed check says which bound and by how much.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.camera import CameraPose, project
from core.files import read_json_file
from service.fusion.energy import BONE_EPS_M2, NORMALISATIONS, projection_jacobian
from core.observation import InputError, Observation
from core.skeleton import BONE_NAMES, BONES, JOINT_NAMES, NUM_BONES, NUM_JOINTS, SYMMETRIC_BONE_PAIRS, bone_lengths

FORMAT = "activemocap-calibration"
VERSION = 1


class CalibrationFileError(ValueError):
    """A calibration file is missing, unreadable or malformed; the message names the file and the field."""


@dataclass(frozen=True)
class CalibrationWeights:
    """Weights of the calibration energy (config ``[calibration]``)."""

    projection: float = 1e-4
    symmetry: float = 1.0
    normalisation: str = "mean"

    def __post_init__(self) -> None:
        for name in ("projection", "symmetry"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"calibration weights: {name} must be finite and >= 0, got {v!r}")
        if self.projection <= 0:
            raise ValueError("calibration weights: projection must be positive")
        if self.normalisation not in NORMALISATIONS:
            raise ValueError(f"calibration weights: normalisation must be one of {NORMALISATIONS}, got {self.normalisation!r}")

    @classmethod
    def from_config(cls, section: dict, normalisation: str = "mean") -> "CalibrationWeights":
        return cls(float(section["projection_weight"]), float(section["symmetry_weight"]), normalisation)


@dataclass(frozen=True)
class Calibration:
    """A calibrated subject: the static pose ``pose_m`` (15, 3) NED and its ``bone_lengths_m`` (14,).

    ``cost``: final E_calib; ``num_frames``: calibration frames used; ``converged``/``reason``/``iterations``
    as in :class:`service.fusion.solver.SolveResult`.
    """

    pose_m: np.ndarray
    bone_lengths_m: np.ndarray
    cost: float
    num_frames: int
    converged: bool
    iterations: int
    reason: str = ""


@dataclass(frozen=True)
class _Frames:
    keypoints_px: np.ndarray  # (T, 15, 2)
    confidence: np.ndarray  # (T, 15)
    camera: CameraPose  # (T,)
    intrinsics: object


def _frames(observations: Sequence[Observation]) -> _Frames:
    if len(observations) < 2:
        raise InputError(f"observations: calibration needs at least 2 frames, got {len(observations)}")
    intr = observations[0].intrinsics
    for o in observations:
        if not isinstance(o, Observation):
            raise InputError(f"observations: expected Observation items, got {type(o).__name__}")
        if o.intrinsics != intr:
            raise InputError("intrinsics: all calibration frames must share one camera model")
    conf = np.stack([o.confidence for o in observations])
    seen = np.sum(conf > 0, axis=0)
    if np.any(seen < 2):
        missing = [JOINT_NAMES[j] for j in np.flatnonzero(seen < 2)]
        raise InputError(f"confidence: joints seen in fewer than 2 calibration frames: {', '.join(missing)}")
    return _Frames(
        np.stack([o.keypoints_px for o in observations]), conf, CameraPose.stack([o.camera for o in observations]), intr
    )


def _scales(weights: CalibrationWeights, num_frames: int) -> tuple[float, float]:
    if weights.normalisation == "mean":
        return weights.projection / (num_frames * NUM_JOINTS), weights.symmetry / len(SYMMETRIC_BONE_PAIRS)
    if weights.normalisation == "coordinate":
        return weights.projection / (num_frames * NUM_JOINTS * 2), weights.symmetry / len(SYMMETRIC_BONE_PAIRS)
    return weights.projection, weights.symmetry


def triangulate(frames: _Frames) -> np.ndarray:
    """Linear (DLT) triangulation (15, 3) of each joint over the frames where its confidence is positive."""
    k = frames.intrinsics.matrix
    rt = np.swapaxes(frames.camera.rotation, -1, -2)  # (T, 3, 3) camera_from_world
    p = k @ np.concatenate([rt, -(rt @ frames.camera.position_m[..., None])], axis=-1)  # (T, 3, 4)
    u = frames.keypoints_px[..., 0].T[..., None]  # (15, T, 1)
    v = frames.keypoints_px[..., 1].T[..., None]
    w = np.sqrt(frames.confidence).T[..., None]  # (15, T, 1)
    rows = np.concatenate([w * (u * p[None, :, 2] - p[None, :, 0]), w * (v * p[None, :, 2] - p[None, :, 1])], axis=1)
    _, _, vt = np.linalg.svd(rows)
    h = vt[:, -1, :]
    if np.any(np.abs(h[:, 3]) < 1e-12):
        raise InputError("observations: calibration views do not triangulate (cameras too close together?)")
    return h[:, :3] / h[:, 3:4]


def calibration_energy(pose_m, frames: _Frames, weights: CalibrationWeights) -> float:
    """E_calib at a static pose (15, 3)."""
    r, _ = _residuals_and_jacobian(np.asarray(pose_m, dtype=float), frames, weights, jacobian=False)
    return float(r @ r)


def _residuals_and_jacobian(pose: np.ndarray, frames: _Frames, weights: CalibrationWeights, jacobian: bool = True):
    t = frames.keypoints_px.shape[0]
    a_p, a_s = _scales(weights, t)
    poses = np.broadcast_to(pose, (t, NUM_JOINTS, 3))
    wp = np.sqrt(a_p * frames.confidence)[..., None]  # (T, 15, 1)
    rp = wp * (project(poses, frames.camera, frames.intrinsics) - frames.keypoints_px)
    d = pose[BONES[:, 0]] - pose[BONES[:, 1]]
    length = np.sqrt(np.sum(d * d, axis=-1) + BONE_EPS_M2)
    left, right = SYMMETRIC_BONE_PAIRS[:, 0], SYMMETRIC_BONE_PAIRS[:, 1]
    rs = np.sqrt(a_s) * (length[left] - length[right])
    r = np.concatenate([rp.reshape(-1), rs])
    if not jacobian:
        return r, None
    jp = np.zeros((t, NUM_JOINTS, 2, NUM_JOINTS, 3))
    joints = np.arange(NUM_JOINTS)
    jp[:, joints, :, joints, :] = np.swapaxes(wp[..., None] * projection_jacobian(poses, frames.camera, frames.intrinsics), 0, 1)
    unit = d / length[:, None]  # (14, 3) d|bone|/d joint b1
    jbone = np.zeros((NUM_BONES, NUM_JOINTS, 3))
    jbone[np.arange(NUM_BONES), BONES[:, 0]] = unit
    jbone[np.arange(NUM_BONES), BONES[:, 1]] = -unit
    js = np.sqrt(a_s) * (jbone[left] - jbone[right])
    return r, np.concatenate([jp.reshape(-1, NUM_JOINTS * 3), js.reshape(-1, NUM_JOINTS * 3)])


def calibrate(
    observations: Sequence[Observation],
    weights: CalibrationWeights = CalibrationWeights(),
    max_iterations: int = 50,
    rel_tolerance: float = 1e-10,
    step_tolerance_m: float = 1e-6,
) -> Calibration:
    """Fit the static pose to all calibration frames; InputError on bad or insufficient input."""
    frames = _frames(observations)
    x = triangulate(frames)
    r, jac = _residuals_and_jacobian(x, frames, weights)
    cost = float(r @ r)
    scale = float(np.mean(np.einsum("ri,ri->i", jac, jac)))
    lam = 1e-9 * scale
    for iteration in range(1, max_iterations + 1):
        g = jac.T @ r
        h = jac.T @ jac + lam * np.eye(NUM_JOINTS * 3)
        try:
            step = -np.linalg.solve(h, g).reshape(NUM_JOINTS, 3)
        except np.linalg.LinAlgError:
            lam = max(10 * lam, 1e-12 * scale)
            continue
        alpha, new_cost = 1.0, np.inf
        for _ in range(8):
            new_cost = calibration_energy(x + alpha * step, frames, weights)
            if np.isfinite(new_cost) and new_cost <= cost + 2e-4 * alpha * float(g @ step.reshape(-1)):
                break
            alpha *= 0.5
        else:
            lam = max(10 * lam, 1e-12 * scale)
            if lam > 1e6 * scale:
                return _result(x, frames, cost, iteration, False, "no descent step found")
            continue
        x = x + alpha * step
        decrease = cost - new_cost
        r, jac = _residuals_and_jacobian(x, frames, weights)
        cost = float(r @ r)
        if decrease <= rel_tolerance * max(cost, 1e-300) or alpha * np.max(np.abs(step)) <= step_tolerance_m:
            return _result(x, frames, cost, iteration, True, "")
    return _result(x, frames, cost, max_iterations, False, f"not converged after {max_iterations} iterations")


def bone_length_std_m(
    observations: Sequence[Observation],
    pose_m,
    weights: CalibrationWeights = CalibrationWeights(),
    noise_std_px: float = 3.0,
) -> np.ndarray:
    """Expected std (14,) metres of the calibrated bone lengths under Gaussian 2D noise of ``noise_std_px`` per coordinate.

    The first-order (Gauss-Newton) covariance of the calibration estimate at ``pose_m`` (15, 3):
    with H = J^T J of E_calib and J_p the projection rows, cov(P) = s^2 H^+ J_p^T J_p H^+ (the
    sandwich form, since the symmetry term is a prior, not a measurement), mapped to the bone
    lengths by their Jacobian. Without symmetry this is the Cramer-Rao bound of the views; it
    tells whether a calibration geometry can reach a required precision at all (docs/fusion.md).
    Confidences are taken as 0/1 (a joint is seen or not).
    """
    frames = _frames(observations)
    pose = np.asarray(pose_m, dtype=float)
    _, jac = _residuals_and_jacobian(pose, frames, weights)
    n_proj = frames.keypoints_px.size
    jp = jac[:n_proj]  # rows already scaled by sqrt(a_p): the noise on them has variance a_p s^2
    a_p, _ = _scales(weights, frames.keypoints_px.shape[0])
    h_inv = np.linalg.pinv(jac.T @ jac)
    cov = a_p * noise_std_px**2 * h_inv @ (jp.T @ jp) @ h_inv
    d = pose[BONES[:, 0]] - pose[BONES[:, 1]]
    unit = d / np.sqrt(np.sum(d * d, axis=-1) + BONE_EPS_M2)[:, None]
    jb = np.zeros((NUM_BONES, NUM_JOINTS, 3))
    jb[np.arange(NUM_BONES), BONES[:, 0]] = unit
    jb[np.arange(NUM_BONES), BONES[:, 1]] = -unit
    jb = jb.reshape(NUM_BONES, -1)
    return np.sqrt(np.maximum(np.einsum("bi,ij,bj->b", jb, cov, jb), 0.0))


@dataclass(frozen=True)
class CalibrationChecks:
    """What a calibration must satisfy to be used (config ``[calibration]``, units per field).

    * ``bone_min_m``, ``bone_max_m`` (14,): the human range of each bone of
      :data:`core.skeleton.BONE_NAMES`, metres;
    * ``max_asymmetry``: largest ``|left - right| / mean(left, right)`` of a left/right bone pair, dimensionless;
    * ``max_residual_px``: largest RMS reprojection residual of the fitted still pose over the confident joints, pixels;
    * ``max_spread_m``: largest stillness spread (median over joints of each fused joint's RMS distance
      from its mean over the calibration frames), metres.
    """

    bone_min_m: np.ndarray
    bone_max_m: np.ndarray
    max_asymmetry: float = 0.2
    max_residual_px: float = 8.0
    max_spread_m: float = 1.0

    def __post_init__(self) -> None:
        for name in ("bone_min_m", "bone_max_m"):
            arr = np.array(getattr(self, name), dtype=float)
            if arr.shape != (NUM_BONES,) or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
                raise ValueError(f"calibration.{name}: expected {NUM_BONES} positive lengths (one per bone of "
                                 f"core.skeleton.BONE_NAMES), got {arr.tolist()!r}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        bad = np.flatnonzero(self.bone_min_m >= self.bone_max_m)
        if bad.size:
            raise ValueError(f"calibration.bone_min_m: {BONE_NAMES[bad[0]]} minimum {self.bone_min_m[bad[0]]} m is not "
                             f"below its maximum {self.bone_max_m[bad[0]]} m (calibration.bone_max_m)")
        for name in ("max_asymmetry", "max_residual_px", "max_spread_m"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"calibration.{name}: must be finite and > 0, got {v!r}")
            object.__setattr__(self, name, v)

    @classmethod
    def from_config(cls, section: dict) -> "CalibrationChecks":
        return cls(np.asarray(section["bone_min_m"], dtype=float), np.asarray(section["bone_max_m"], dtype=float),
                   float(section["max_asymmetry"]), float(section["max_residual_px"]), float(section["max_spread_m"]))


@dataclass(frozen=True)
class CalibrationReport:
    """The figures a calibration was judged by and the checks it failed (``failures``: one sentence each).

    ``residual_px``: RMS reprojection residual over confident joints, pixels; ``asymmetry``: the largest
    relative left/right difference; ``spread_m``: the stillness spread (None when no fused poses were given).
    """

    residual_px: float
    asymmetry: float
    spread_m: float | None
    failures: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return not self.failures

    def summary(self) -> str:
        return "; ".join(self.failures) if self.failures else "all checks passed"


def reprojection_residual_px(observations: Sequence[Observation], pose_m) -> float:
    """RMS distance (pixels) between the projected still pose (15, 3) and the 2D joints, over confident joints."""
    frames = _frames(observations)
    poses = np.broadcast_to(np.asarray(pose_m, dtype=float), (frames.keypoints_px.shape[0], NUM_JOINTS, 3))
    err = np.sum(np.square(project(poses, frames.camera, frames.intrinsics) - frames.keypoints_px), axis=-1)
    seen = frames.confidence > 0
    return float(np.sqrt(np.mean(err[seen]))) if np.any(seen) else float("inf")


def stillness_spread_m(fused_poses_m) -> float:
    """Median over joints of each joint's RMS distance (metres) from its mean over frames of ``fused_poses_m`` (T, 15, 3)."""
    poses = np.asarray(fused_poses_m, dtype=float)
    if poses.ndim != 3 or poses.shape[1:] != (NUM_JOINTS, 3) or poses.shape[0] < 2:
        raise InputError(f"fused_poses_m: expected (T >= 2, {NUM_JOINTS}, 3), got {poses.shape}")
    rms = np.sqrt(np.mean(np.sum(np.square(poses - poses.mean(axis=0)), axis=-1), axis=0))
    return float(np.median(rms))


def check_calibration(calibration: "Calibration", observations: Sequence[Observation], checks: CalibrationChecks,
                      fused_poses_m=None) -> CalibrationReport:
    """Judge ``calibration`` (fitted to ``observations``) by ``checks``; ``fused_poses_m`` (T, 15, 3): the
    per-frame fused poses over the calibration frames, for the stillness check (skipped when None)."""
    failures: list[str] = []
    bones = np.asarray(calibration.bone_lengths_m, dtype=float)
    for b, name in enumerate(BONE_NAMES):
        lo, hi, v = checks.bone_min_m[b], checks.bone_max_m[b], bones[b]
        if not np.isfinite(v) or v < lo:
            failures.append(f"bone {name} is {v:.3g} m, below its {lo:g} m minimum (calibration.bone_min_m)")
        elif v > hi:
            failures.append(f"bone {name} is {v:.3g} m, above its {hi:g} m maximum (calibration.bone_max_m)")
    left, right = bones[SYMMETRIC_BONE_PAIRS[:, 0]], bones[SYMMETRIC_BONE_PAIRS[:, 1]]
    rel = np.abs(left - right) / np.maximum(0.5 * (left + right), 1e-9)
    worst = int(np.argmax(rel))
    asymmetry = float(rel[worst])
    if not asymmetry <= checks.max_asymmetry:
        l_name, r_name = BONE_NAMES[SYMMETRIC_BONE_PAIRS[worst, 0]], BONE_NAMES[SYMMETRIC_BONE_PAIRS[worst, 1]]
        failures.append(f"left/right bones differ by {asymmetry:.0%} ({l_name} {left[worst]:.3g} m, {r_name} "
                        f"{right[worst]:.3g} m), more than calibration.max_asymmetry = {checks.max_asymmetry:.0%}")
    residual = reprojection_residual_px(observations, calibration.pose_m)
    if not residual <= checks.max_residual_px:
        failures.append(f"the fit's RMS reprojection residual is {residual:.1f} px, above calibration.max_residual_px = "
                        f"{checks.max_residual_px:g} px")
    spread = None
    if fused_poses_m is not None and len(fused_poses_m) >= 2:
        spread = stillness_spread_m(fused_poses_m)
        if not spread <= checks.max_spread_m:
            failures.append(f"the subject moved: the fused joints spread {spread:.2f} m over the calibration frames, "
                            f"above calibration.max_spread_m = {checks.max_spread_m:g} m")
    return CalibrationReport(residual, asymmetry, spread, tuple(failures))


def _result(x, frames: _Frames, cost: float, iterations: int, converged: bool, reason: str) -> Calibration:
    if not np.all(np.isfinite(x)):
        raise InputError("observations: calibration diverged to non-finite values")
    pose = np.array(x)
    pose.setflags(write=False)
    lengths = bone_lengths(pose)
    lengths.setflags(write=False)
    return Calibration(pose, lengths, cost, frames.keypoints_px.shape[0], converged, iterations, reason)


def save_calibration(path: str | Path, calibration: Calibration) -> None:
    """Write ``calibration`` as JSON at ``path`` atomically (temp file in the same folder + rename)."""
    path = Path(path)
    doc = {
        "format": FORMAT,
        "version": VERSION,
        "bone_names": list(BONE_NAMES),
        "bone_lengths_m": [float(v) for v in calibration.bone_lengths_m],
        "joint_names": list(JOINT_NAMES),
        "pose_m": [[float(c) for c in joint] for joint in calibration.pose_m],
        "cost": float(calibration.cost),
        "num_frames": int(calibration.num_frames),
        "converged": bool(calibration.converged),
        "iterations": int(calibration.iterations),
        "reason": calibration.reason,
    }
    write_json_atomic(path, doc)


def write_json_atomic(path: str | Path, doc) -> None:
    """Dump ``doc`` as JSON to ``path`` via a temp file in the same folder and an atomic rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent if str(path.parent) else ".")
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(doc, fh, indent=2)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_calibration(path: str | Path) -> Calibration:
    """Read a file written by :func:`save_calibration`; CalibrationFileError naming the file and field otherwise."""
    path = Path(path)
    doc = read_json_file(path, CalibrationFileError, "calibration file not found", "not a readable JSON calibration file")
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CalibrationFileError(f"{path}: format: expected {FORMAT!r}")
    if doc.get("version") != VERSION:
        raise CalibrationFileError(f"{path}: version: expected {VERSION}, got {doc.get('version')!r}")
    if doc.get("bone_names") != list(BONE_NAMES):
        raise CalibrationFileError(f"{path}: bone_names: do not match the project's 14 bones")

    def array(name: str, shape: tuple[int, ...]) -> np.ndarray:
        try:
            arr = np.array(doc[name], dtype=float)
        except KeyError:
            raise CalibrationFileError(f"{path}: {name}: missing") from None
        except (TypeError, ValueError):
            raise CalibrationFileError(f"{path}: {name}: not numeric") from None
        if arr.shape != shape:
            raise CalibrationFileError(f"{path}: {name}: expected shape {shape}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise CalibrationFileError(f"{path}: {name}: contains NaN or infinite values")
        arr.setflags(write=False)
        return arr

    lengths = array("bone_lengths_m", (NUM_BONES,))
    if np.any(lengths <= 0):
        raise CalibrationFileError(f"{path}: bone_lengths_m: must be positive")
    pose = array("pose_m", (NUM_JOINTS, 3))
    try:
        return Calibration(
            pose, lengths, float(doc["cost"]), int(doc["num_frames"]), bool(doc["converged"]), int(doc["iterations"]),
            str(doc.get("reason", "")),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise CalibrationFileError(f"{path}: missing or malformed field: {exc}") from None
