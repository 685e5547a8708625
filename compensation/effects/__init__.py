"""Physical error effects: estimator-style components shared by worlds and models, and the
bounded least-squares estimator that fits them (:mod:`.solver`)."""

from compensation.effects.base import (
    STAGES,
    Effect,
    NotFittedError,
    Param,
    twist_of_point_motion,
)
from compensation.effects.library import (
    JointCompliance,
    JointZeroOffsets,
    LinkLengthErrors,
    PathRepeatability,
    SpindleRunout,
    SpindleTilt,
    ThermalDrift,
    ToolWear,
    smooth_noise,
)
from compensation.effects.process import CuttingForce, ToolBending, average_forces
from compensation.effects.solver import BoundedGLS, parameter_covariance, prior_precision
from robotprog.execution import Engagement, ExecutionContext, compose_poses

EFFECTS = (
    ThermalDrift,
    ToolWear,
    SpindleRunout,
    SpindleTilt,
    JointZeroOffsets,
    LinkLengthErrors,
    JointCompliance,
    CuttingForce,
    ToolBending,
    PathRepeatability,
)

__all__ = [
    "EFFECTS",
    "STAGES",
    "BoundedGLS",
    "CuttingForce",
    "Effect",
    "Engagement",
    "ExecutionContext",
    "JointCompliance",
    "JointZeroOffsets",
    "LinkLengthErrors",
    "NotFittedError",
    "Param",
    "PathRepeatability",
    "SpindleRunout",
    "SpindleTilt",
    "ThermalDrift",
    "ToolBending",
    "ToolWear",
    "average_forces",
    "compose_poses",
    "parameter_covariance",
    "prior_precision",
    "smooth_noise",
    "twist_of_point_motion",
]
