"""dtcbf: discrete-time control barrier functions, high-order and adaptive (Xiong et al. 2023)."""

from ._version import __version__
from .adaptive import AdaptiveCBF, GainCLF
from .barriers import Barrier, box, half_space, joint_limits, lower_limit, upper_limit
from .blocks import ConstraintBlock
from .cbf import HighOrderCBF, detect_relative_degree, psi_table
from .classk import ClassK, Linear
from .clf import CLF
from .errors import (
    ArgumentError,
    ClassKError,
    ConfigError,
    DTCBFError,
    InfeasibleError,
    RelativeDegreeError,
    ShapeError,
    SolverError,
    ValidationError,
)
from .filter import FilterResult, SafetyFilter, Status, StepProblem
from .options import FilterOptions
from .simulate import SimulationInterrupted, Trajectory, simulate
from .systems import DiscreteSystem, LinearSystem

__all__ = [
    "__version__",
    "AdaptiveCBF",
    "GainCLF",
    "Barrier",
    "box",
    "half_space",
    "joint_limits",
    "lower_limit",
    "upper_limit",
    "ConstraintBlock",
    "HighOrderCBF",
    "detect_relative_degree",
    "psi_table",
    "ClassK",
    "Linear",
    "CLF",
    "DTCBFError",
    "ArgumentError",
    "ValidationError",
    "ShapeError",
    "ClassKError",
    "ConfigError",
    "RelativeDegreeError",
    "InfeasibleError",
    "SolverError",
    "FilterResult",
    "FilterOptions",
    "SafetyFilter",
    "Status",
    "StepProblem",
    "simulate",
    "Trajectory",
    "SimulationInterrupted",
    "DiscreteSystem",
    "LinearSystem",
]
