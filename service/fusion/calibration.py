"""Calibration mode (paper section 3.1.2): the subject stands still, the camera moves.

One static pose P (15, 3) NED minimises, over all T calibration frames::

    E_calib = a_p * sum_t sum_j c_tj || Pi(P_j; camera_t, K) - u_tj ||^2  +  a_sym * sum_(l,r) (|bone_l| - |bone_r|)^2

with (l, r) the left/right bone pairs of :data:`service.skeleton.SYMMETRIC_BONE_PAIRS`, and
``a_p = w_p / (T*15)``, ``a_sym = w_sym / 6`` under the "mean" normalisation
(``w_p / (T*15*2)`` under "coordinate", w / 1 under "sum").
The subject's bone lengths are those of P. P is initialised by linear (DLT) triangulation of each
joint over the frames that see it and refined by Gauss-Newton with a line search.

Results are saved as JSON (atomically: temp file + rename) and loaded back with validation.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.camera import CameraPose, project
from service.fusion.energy import BONE_EPS_M2, NORMALISATIONS, projection_jacobian
from service.observation import InputError, Observation
from service.skeleton import BONE_NAMES, BONES, JOINT_NAMES, NUM_BONES, NUM_JOINTS, SYMMETRIC_BONE_PAIRS, bone_lengths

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
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise CalibrationFileError(f"{path}: calibration file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CalibrationFileError(f"{path}: not a readable JSON calibration file: {exc}") from None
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
