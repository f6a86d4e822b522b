"""Sliding-window 3D pose fusion (paper section 3.1): energy, MAP solver, calibration, the fuser.

See ``docs/fusion.md``. The energy's definition lives in :mod:`service.fusion.energy`; its torch
reference in :mod:`service.fusion.torch_energy` (imported on demand: it pulls in torch).
"""

from service.fusion.calibration import (
    Calibration,
    CalibrationFileError,
    CalibrationWeights,
    bone_length_std_m,
    calibrate,
    load_calibration,
    save_calibration,
)
from service.fusion.energy import (
    EnergyTerms,
    EnergyWeights,
    NormalEquations,
    difference_matrix,
    energy,
    energy_terms,
    gradient,
    normal_equations,
    projection_jacobian,
    residuals_and_jacobian,
    smoothness_operator,
    term_scales,
)
from service.fusion.fuser import FuserSettings, FusionResult, PoseFuser
from service.fusion.initialise import anchored_lift_pose, backproject_pose, backprojection_depth, lift_pose
from service.fusion.slots import ObservationSlots, SlotAssignment, assign_observations, assign_slots
from service.fusion.solver import SolveResult, SolverOptions, solve_block_banded, solve_map
from service.fusion.window import (
    ExtraViews,
    WindowData,
    lift_scale,
    scaled_world_lift,
    window_from_observations,
    with_virtual_observations,
    with_virtual_views,
)
