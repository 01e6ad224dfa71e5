"""dtcbf: discrete-time control barrier functions, high-order and adaptive (Xiong et al. 2023).

The public names are imported on first use (PEP 562): ``import dtcbf`` is light, so that the
command line can install its interrupt handler before NumPy and SciPy load.
"""

from __future__ import annotations

import importlib

from ._version import __version__

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing (mypy reads the name)

_WHERE: dict[str, str] = {
    "AdaptiveCBF": "adaptive",
    "GainCLF": "adaptive",
    "Barrier": "barriers",
    "box": "barriers",
    "half_space": "barriers",
    "joint_limits": "barriers",
    "lower_limit": "barriers",
    "upper_limit": "barriers",
    "ConstraintBlock": "blocks",
    "HighOrderCBF": "cbf",
    "detect_relative_degree": "cbf",
    "psi_table": "cbf",
    "ClassK": "classk",
    "Linear": "classk",
    "CLF": "clf",
    "HighOrderCLF": "clf",
    "ArgumentError": "errors",
    "ClassKError": "errors",
    "ConfigError": "errors",
    "DTCBFError": "errors",
    "EngineWarning": "errors",
    "InfeasibleError": "errors",
    "RelativeDegreeError": "errors",
    "ShapeError": "errors",
    "SolverError": "errors",
    "ValidationError": "errors",
    "FilterResult": "filter",
    "SafetyFilter": "filter",
    "Status": "filter",
    "StepProblem": "filter",
    "FilterOptions": "options",
    "SimulationInterrupted": "simulation",
    "Trajectory": "simulation",
    "simulate": "simulation",
    "simulate_batch": "batch",
    "plot_states": "plotting",
    "plot_inputs": "plotting",
    "BatchInterrupted": "batch",
    "check_picklable": "portable",
    "sweep": "sweeps",
    "SweepResult": "sweeps",
    "DiscreteSystem": "systems",
    "LinearSystem": "systems",
}

if TYPE_CHECKING:  # pragma: no cover
    from typing import Any

    from .adaptive import AdaptiveCBF, GainCLF
    from .barriers import Barrier, box, half_space, joint_limits, lower_limit, upper_limit
    from .batch import BatchInterrupted, simulate_batch
    from .blocks import ConstraintBlock
    from .cbf import HighOrderCBF, detect_relative_degree, psi_table
    from .classk import ClassK, Linear
    from .clf import CLF, HighOrderCLF
    from .errors import (
        ArgumentError,
        ClassKError,
        ConfigError,
        DTCBFError,
        EngineWarning,
        InfeasibleError,
        RelativeDegreeError,
        ShapeError,
        SolverError,
        ValidationError,
    )
    from .filter import FilterResult, SafetyFilter, Status, StepProblem
    from .options import FilterOptions
    from .plotting import plot_inputs, plot_states
    from .portable import check_picklable
    from .simulation import SimulationInterrupted, Trajectory, simulate
    from .sweeps import SweepResult, sweep
    from .systems import DiscreteSystem, LinearSystem


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'dtcbf' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE))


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
    "HighOrderCLF",
    "DTCBFError",
    "ArgumentError",
    "ValidationError",
    "ShapeError",
    "ClassKError",
    "ConfigError",
    "RelativeDegreeError",
    "InfeasibleError",
    "SolverError",
    "EngineWarning",
    "FilterResult",
    "FilterOptions",
    "SafetyFilter",
    "Status",
    "StepProblem",
    "simulate",
    "simulate_batch",
    "BatchInterrupted",
    "plot_states",
    "plot_inputs",
    "check_picklable",
    "sweep",
    "SweepResult",
    "Trajectory",
    "SimulationInterrupted",
    "DiscreteSystem",
    "LinearSystem",
]
