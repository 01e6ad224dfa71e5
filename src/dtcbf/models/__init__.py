"""Plant models: manipulators in momentum form (Sec. V-B), the 3-link stand-in arm, and
manipulators from Pinocchio (imported on first use: ``pip install 'dtcbf[robots]'``)."""

from .arm3 import ElbowArm3
from .manipulator import (
    DiscreteManipulator,
    ManipulatorModel,
    discrete_manipulator,
    momentum_residual,
)
from .pinocchio_model import JointLimits, PinocchioModel, joint_limits_of, pinocchio_model

__all__ = [
    "DiscreteManipulator",
    "ElbowArm3",
    "JointLimits",
    "ManipulatorModel",
    "PinocchioModel",
    "discrete_manipulator",
    "joint_limits_of",
    "momentum_residual",
    "pinocchio_model",
]
