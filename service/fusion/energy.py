"""The fusion energy of the paper (section 3.1), in numpy with analytic Jacobians.

Variables: the poses X (F, 15, 3), NED metres, of one window (:class:`WindowData`). With the
effective weights ``a_t = w_t / n_t`` of :func:`term_scales` (``n_t`` = the normalisation count)::

    E_proj   = a_p * sum_f sum_j c_fj * || Pi(X_fj; camera_f, K) - u_fj ||^2          (pixels^2)
    E_lift   = a_l * sum_f sum_j l_fj * || (X_fj - X_f,pelvis) - lift_world_fj ||^2  (metres^2)
    E_smooth = a_s * sum_f sum_j || (D X)_fj ||^2                                      (metres^2)
    E_bone   = a_b * sum_f sum_b ( |X_f,b1 - X_f,b2|_eps - L_b )^2                     (metres^2)

* ``Pi`` is :func:`service.camera.project`: the camera depth is clamped at
  :data:`service.camera.MIN_DEPTH_M` (zero derivative below it), as in the torch version.
* ``D`` is the finite-difference operator over frames of order ``EnergyWeights.smoothness_order``
  (config ``fusion.smoothness_order``): 1 = first differences ``X_f - X_{f-1}`` (the paper's
  formula, f = 1..F-1), 2 = second differences ``X_{f+1} - 2 X_f + X_{f-1}`` (a constant-velocity
  prior, f = 1..F-2; the paper's released code calls it the "velocity" smoothness mode). See
  docs/fusion.md for why 2 is the default. ``D`` is (F - order, F), :func:`difference_matrix`.
  With A anchor frames (``WindowData.anchor_poses_m``, constants), D runs over the A + F frames
  [anchors, X]: ``D X`` becomes ``D_x X + D_a anchors`` (:func:`smoothness_operator`), and the
  count below uses A + F in place of F.
* ``lift_world_fj = m_f R_f lift_fj`` is precomputed in the window (constant w.r.t. X).
* ``|d|_eps = sqrt(d.d + BONE_EPS_M2)`` keeps the bone term differentiable at zero length.
* Normalisation (``EnergyWeights.normalisation``, config ``fusion.normalisation``):
  ``"mean"`` divides each term by a count that depends only on the window size, never on the
  confidences: n_p = n_l = F*15 (joint-frames), n_s = max(A + F - order, 1)*15, n_b = F*14; ``"sum"``
  uses n = 1 (the paper's formulas literally). Either way the total is ``sum_t a_t * S_t``.

The energy is a sum of squared residuals, ``E = r.r``. :func:`residuals_and_jacobian` gives r
and the dense Jacobian dr/dX (R, F*45) (columns in X.reshape(-1) order); the gradient is
``2 J^T r`` and the Gauss-Newton Hessian ``2 J^T J``. :func:`normal_equations` gives the
same products in the block-banded form a solver needs: per-frame 45x45 diagonal blocks and
the frame coupling ``a_s * D_x^T D_x`` (F, F): the block between frames f != g is
``frame_coupling[f, g] * I_45`` (zero beyond ``smoothness_order`` frames apart).

The torch reference with the same definition is :func:`service.fusion.torch_energy.energy_torch`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.camera import MIN_DEPTH_M, CameraPose, Intrinsics, project, world_to_camera
from service.fusion.window import WindowData
from service.observation import InputError
from service.skeleton import BONES, NUM_BONES, NUM_JOINTS, PELVIS

BONE_EPS_M2 = 1e-12
"""Added under the square root of a bone length so the bone term stays differentiable at zero length (m^2)."""

NORMALISATIONS = ("mean", "sum")
_INCIDENCE = np.zeros((NUM_BONES, NUM_JOINTS))
_INCIDENCE[np.arange(NUM_BONES), BONES[:, 0]] = 1.0
_INCIDENCE[np.arange(NUM_BONES), BONES[:, 1]] = -1.0
FRAME_VARS = NUM_JOINTS * 3
"""Variables per frame (45): joint-major, then x/y/z, as in ``X[f].reshape(-1)``."""


@dataclass(frozen=True)
class EnergyWeights:
    """Weights of the four terms (dimensionless multipliers of pixels^2 / metres^2) and the normalisation."""

    projection: float = 1e-4
    lift: float = 0.1
    smoothness: float = 1.0
    bone: float = 1.0
    normalisation: str = "mean"
    smoothness_order: int = 2

    def __post_init__(self) -> None:
        for name in ("projection", "lift", "smoothness", "bone"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"energy weights: {name} must be finite and >= 0, got {v!r}")
        if self.smoothness_order not in (1, 2):
            raise ValueError(f"energy weights: smoothness_order must be 1 or 2, got {self.smoothness_order!r}")
        if self.normalisation not in NORMALISATIONS:
            raise ValueError(f"energy weights: normalisation must be one of {NORMALISATIONS}, got {self.normalisation!r}")

    @classmethod
    def from_config(cls, weights: dict, normalisation: str = "mean", smoothness_order: int = 2) -> "EnergyWeights":
        """From a ``[fusion.reconstruction_weights]`` / ``[fusion.decision_weights]`` table and ``[fusion]`` keys."""
        return cls(
            smoothness_order=int(smoothness_order),
            projection=float(weights["projection"]),
            lift=float(weights["lift"]),
            smoothness=float(weights["smoothness"]),
            bone=float(weights["bone"]),
            normalisation=normalisation,
        )

    def replace(self, **changes) -> "EnergyWeights":
        return EnergyWeights(**{**self.__dict__, **changes})


@dataclass(frozen=True)
class TermScales:
    """Effective weights a_t = w_t / n_t of the four terms for one window size."""

    projection: float
    lift: float
    smoothness: float
    bone: float


def term_scales(weights: EnergyWeights, num_frames: int, num_anchor_frames: int = 0) -> TermScales:
    """The effective weights for a window of ``num_frames`` frames (the one place the normalisation lives)."""
    if weights.normalisation == "mean":
        n_p = n_l = num_frames * NUM_JOINTS
        n_s = max(num_anchor_frames + num_frames - weights.smoothness_order, 1) * NUM_JOINTS
        n_b = num_frames * NUM_BONES
    else:
        n_p = n_l = n_s = n_b = 1
    return TermScales(weights.projection / n_p, weights.lift / n_l, weights.smoothness / n_s, weights.bone / n_b)


@dataclass(frozen=True)
class EnergyTerms:
    """The four weighted terms of the energy (already multiplied by their effective weights)."""

    projection: float
    lift: float
    smoothness: float
    bone: float

    @property
    def total(self) -> float:
        return self.projection + self.lift + self.smoothness + self.bone


def difference_matrix(num_frames: int, order: int) -> np.ndarray:
    """Finite-difference operator D (max(F - order, 0), F) over frames: first or second differences."""
    d = np.eye(num_frames)
    for _ in range(order):
        d = d[1:] - d[:-1]
    return d


def smoothness_operator(data: WindowData, order: int) -> tuple[np.ndarray, np.ndarray]:
    """``(D_x (R, F), c (R, 45))`` with the smoothness residuals ``D_x @ X.reshape(F, 45) + c`` (R = max(A + F - order, 0)).

    D is :func:`difference_matrix` over the A anchor frames followed by the F window frames;
    ``c = D_a @ anchors`` is the anchors' constant part (zero rows without anchors).
    """
    a = data.num_anchor_frames
    d = difference_matrix(a + data.num_frames, order)
    const = d[:, :a] @ data.anchor_poses_m.reshape(a, FRAME_VARS)
    return d[:, a:], const


def check_poses(poses_m, num_frames: int, name: str = "poses_m") -> np.ndarray:
    """``poses_m`` as a finite float array (F, 15, 3); InputError naming ``name`` otherwise."""
    poses = np.asarray(poses_m, dtype=float)
    if poses.shape != (num_frames, NUM_JOINTS, 3):
        raise InputError(f"{name}: expected shape ({num_frames}, 15, 3), got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise InputError(f"{name}: contains NaN or infinite values")
    return poses


def projection_jacobian(points_m, camera: CameraPose, intrinsics: Intrinsics) -> np.ndarray:
    """d Pi / d X (..., J, 2, 3) of :func:`service.camera.project` at NED points (..., J, 3), pixels per metre.

    The camera's batch shape broadcasts with the points' leading dimensions. Where the depth is
    clamped at MIN_DEPTH_M its derivative is zero (as in torch's clamp).
    """
    pc = world_to_camera(points_m, camera)
    z = pc[..., 2]
    clamped = z < MIN_DEPTH_M
    zc = np.maximum(z, MIN_DEPTH_M)
    f = intrinsics.focal_px
    a = np.zeros(pc.shape[:-1] + (2, 3))
    a[..., 0, 0] = f / zc
    a[..., 1, 1] = f / zc
    a[..., 0, 2] = np.where(clamped, 0.0, -f * pc[..., 0] / zc**2)
    a[..., 1, 2] = np.where(clamped, 0.0, -f * pc[..., 1] / zc**2)
    # d p_cam / d X = R^T, so dPi/dX = A R^T.
    rt = np.swapaxes(camera.rotation, -1, -2)[..., None, :, :]
    return a @ rt


def _bone_vectors(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = poses[..., BONES[:, 0], :] - poses[..., BONES[:, 1], :]
    return d, np.sqrt(np.sum(d * d, axis=-1) + BONE_EPS_M2)


def energy_terms(poses_m, data: WindowData, weights: EnergyWeights) -> EnergyTerms:
    """The four weighted terms at poses (F, 15, 3)."""
    poses = check_poses(poses_m, data.num_frames)
    s = term_scales(weights, data.num_frames, data.num_anchor_frames)
    rp = project(poses, data.camera, data.intrinsics) - data.keypoints_px
    e_p = s.projection * float(np.sum(data.confidence * np.sum(rp * rp, axis=-1)))
    rl = (poses - poses[:, PELVIS : PELVIS + 1, :]) - data.lift_world_m
    e_l = s.lift * float(np.sum(data.lift_confidence * np.sum(rl * rl, axis=-1)))
    d_x, const = smoothness_operator(data, weights.smoothness_order)
    r_s = d_x @ poses.reshape(data.num_frames, FRAME_VARS) + const
    e_s = s.smoothness * float(np.sum(r_s * r_s))
    _, length = _bone_vectors(poses)
    e_b = s.bone * float(np.sum((length - data.bone_lengths_m) ** 2))
    return EnergyTerms(e_p, e_l, e_s, e_b)


def energy(poses_m, data: WindowData, weights: EnergyWeights) -> float:
    """E(X) at poses (F, 15, 3): the sum of :func:`energy_terms`."""
    return energy_terms(poses_m, data, weights).total


ROWS_PER_FRAME = NUM_JOINTS * 2 + NUM_JOINTS * 3 + NUM_BONES
"""Residual rows of one frame's own terms (89): projection (15*2), lift (15*3), bone (14)."""


def frame_residuals_and_jacobians(poses: np.ndarray, data: WindowData, scales: TermScales) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame residuals (F, 89) and Jacobians (F, 89, 45) of the projection, lift and bone terms.

    Row order within a frame: projection (joint, u/v), lift (joint, x/y/z), bone. Each frame's
    rows depend on that frame's variables only; smoothness is handled separately.
    """
    n_frames = poses.shape[0]
    joints = np.arange(NUM_JOINTS)
    eye = np.eye(3)

    wp = np.sqrt(scales.projection * data.confidence)  # (F, 15)
    rp = wp[..., None] * (project(poses, data.camera, data.intrinsics) - data.keypoints_px)
    a = wp[..., None, None] * projection_jacobian(poses, data.camera, data.intrinsics)  # (F, 15, 2, 3)
    jp = np.zeros((n_frames, NUM_JOINTS, 2, NUM_JOINTS, 3))
    jp[:, joints, :, joints, :] = np.swapaxes(a, 0, 1)

    wl = np.sqrt(scales.lift * data.lift_confidence)  # (F, 15)
    rl = wl[..., None] * ((poses - poses[:, PELVIS : PELVIS + 1, :]) - data.lift_world_m)
    jl = np.zeros((n_frames, NUM_JOINTS, 3, NUM_JOINTS, 3))
    block = wl[..., None, None] * eye  # (F, 15, 3, 3)
    jl[:, joints, :, joints, :] += np.swapaxes(block, 0, 1)
    jl[:, :, :, PELVIS, :] -= block

    wb = np.sqrt(scales.bone)
    d, length = _bone_vectors(poses)
    rb = wb * (length - data.bone_lengths_m)
    unit = wb * d / length[..., None]  # (F, 14, 3)
    jb = np.zeros((n_frames, NUM_BONES, NUM_JOINTS, 3))
    bones = np.arange(NUM_BONES)
    jb[:, bones, BONES[:, 0], :] = unit
    jb[:, bones, BONES[:, 1], :] = -unit

    r = np.concatenate([rp.reshape(n_frames, -1), rl.reshape(n_frames, -1), rb], axis=1)
    jac = np.concatenate(
        [jp.reshape(n_frames, -1, FRAME_VARS), jl.reshape(n_frames, -1, FRAME_VARS), jb.reshape(n_frames, -1, FRAME_VARS)],
        axis=1,
    )
    return r, jac


def residuals_and_jacobian(poses_m, data: WindowData, weights: EnergyWeights) -> tuple[np.ndarray, np.ndarray]:
    """All residuals r (R,) with E = r.r, and the dense Jacobian dr/dX (R, F*45).

    R = F*89 + (F-order)*45: the per-frame rows (frame-major, see :func:`frame_residuals_and_jacobians`)
    followed by the smoothness rows (row of D, then joint, x/y/z).
    Meant for tests and for whoever needs the full Gauss-Newton matrix; the solver uses
    :func:`normal_equations`.
    """
    poses = check_poses(poses_m, data.num_frames)
    n = poses.shape[0]
    s = term_scales(weights, n, data.num_anchor_frames)
    r_f, j_f = frame_residuals_and_jacobians(poses, data, s)
    jac_f = np.zeros((n, ROWS_PER_FRAME, n, FRAME_VARS))
    jac_f[np.arange(n), :, np.arange(n), :] = j_f
    d_x, const = smoothness_operator(data, weights.smoothness_order)
    d = np.sqrt(s.smoothness) * d_x
    r_s = d @ poses.reshape(n, FRAME_VARS) + np.sqrt(s.smoothness) * const
    jac_s = np.einsum("rf,ij->rifj", d, np.eye(FRAME_VARS))
    r = np.concatenate([r_f.reshape(-1), r_s.reshape(-1)])
    jac = np.concatenate([jac_f.reshape(-1, n * FRAME_VARS), jac_s.reshape(-1, n * FRAME_VARS)])
    return r, jac


def gradient(poses_m, data: WindowData, weights: EnergyWeights) -> np.ndarray:
    """dE/dX (F, 15, 3), analytic (``2 J^T r``)."""
    poses = check_poses(poses_m, data.num_frames)
    ne = normal_equations(poses, data, weights)
    return (2.0 * ne.jtr).reshape(poses.shape)


@dataclass(frozen=True)
class NormalEquations:
    """Gauss-Newton products at one point, block-banded over frames.

    * ``cost``: E = r.r.
    * ``jtr`` (F, 45): J^T r (the gradient of E is twice this).
    * ``jtj_diag`` (F, 45, 45): diagonal blocks of J^T J (smoothness included).
    * ``frame_coupling`` (F, F): ``a_s D^T D``; the block of J^T J between frames f != g is
      ``frame_coupling[f, g] * I_45``. Its diagonal is already in ``jtj_diag``.
    * ``bandwidth``: frames further apart than this do not couple (the smoothness order).
    """

    cost: float
    jtr: np.ndarray
    jtj_diag: np.ndarray
    frame_coupling: np.ndarray
    bandwidth: int


def _stretched_bone_curvature(poses: np.ndarray, data: WindowData, s: TermScales) -> np.ndarray:
    """Half the bone term's second-order Hessian part, (F, 45, 45), kept only for stretched bones (PSD).

    For E_b = a_b (|d| - L)^2 the exact Hessian w.r.t. d is 2 a_b [n n^T + (|d| - L)/|d| (I - n n^T)];
    Gauss-Newton keeps the first part. Adding the second where |d| > L lets steps follow the
    rotation of a limb (the sphere |d| = L) instead of cutting through it.
    """
    n_frames = poses.shape[0]
    d, length = _bone_vectors(poses)
    unit = d / length[..., None]
    c = s.bone * np.maximum(length - data.bone_lengths_m, 0.0) / length  # (F, 14)
    block = c[..., None, None] * (np.eye(3) - unit[..., :, None] * unit[..., None, :])  # (F, 14, 3, 3)
    # Each bone adds [[B, -B], [-B, B]] on its two joints: sum_b s_b s_b^T (x) B_b, s = +1/-1 incidence.
    h = np.einsum("bi,bj,fbkl->fikjl", _INCIDENCE, _INCIDENCE, block, optimize=True)
    return h.reshape(n_frames, FRAME_VARS, FRAME_VARS)


def normal_equations(poses: np.ndarray, data: WindowData, weights: EnergyWeights, bone_curvature: bool = False) -> NormalEquations:
    """J^T J (block-banded) and J^T r at poses (F, 15, 3) (assumed checked).

    ``bone_curvature`` adds the stretched bones' second-order term (:func:`_stretched_bone_curvature`)
    to ``jtj_diag``, for the solver; the default is the plain Gauss-Newton product.
    """
    n = poses.shape[0]
    s = term_scales(weights, n, data.num_anchor_frames)
    r_f, j_f = frame_residuals_and_jacobians(poses, data, s)
    jtj = np.swapaxes(j_f, 1, 2) @ j_f
    if bone_curvature:
        jtj += _stretched_bone_curvature(poses, data, s)
    jtr = np.einsum("frv,fr->fv", j_f, r_f)
    d, const = smoothness_operator(data, weights.smoothness_order)
    x = poses.reshape(n, FRAME_VARS)
    dx = d @ x + const
    coupling = s.smoothness * (d.T @ d)
    cost = float(np.sum(r_f * r_f) + s.smoothness * np.sum(dx * dx))
    jtr += s.smoothness * (d.T @ dx)
    idx = np.arange(FRAME_VARS)
    jtj[:, idx, idx] += np.diag(coupling)[:, None]
    return NormalEquations(cost, jtr, jtj, coupling, weights.smoothness_order)
