"""Plant models: manipulators in momentum form (Sec. V-B) and the 3-link stand-in arm."""

from .arm3 import ElbowArm3
from .manipulator import (
    DiscreteManipulator,
    ManipulatorModel,
    discrete_manipulator,
    momentum_residual,
)

__all__ = [
    "DiscreteManipulator",
    "ElbowArm3",
    "ManipulatorModel",
    "discrete_manipulator",
    "momentum_residual",
]
