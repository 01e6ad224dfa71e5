"""dtcbf: discrete-time control barrier functions, high-order and adaptive (Xiong et al. 2023).

The public names are imported on first use (PEP 562, :mod:`dtcbf._lazy`): ``import dtcbf`` is
light, so that the command line can install its interrupt handler before NumPy and SciPy load.
The imports under ``TYPE_CHECKING`` below are the one list of the public API: ``__all__`` and
the look-up are derived from them.

The layout of the package (the README's "Architecture" section draws it):

* ``systems/`` -- discrete-time systems; ``models/`` -- the shipped robot models;
* ``constraints/`` -- blocks: barriers, class-K functions, (high-order) CBFs, CLFs, adaptive
  CBFs, Cartesian barriers;
* ``filter/`` -- the per-step problem, the :class:`SafetyFilter` that orchestrates it, the
  search, the verdict (``verify``) and the infeasibility policies;
* ``engines/`` -- how rows are evaluated: ``host`` (Python / NumPy) and ``compiled`` (Numba:
  code generation, kernels, the C entry, the first pass);
* ``solvers/`` -- QP backends (DAQP) and SQP;
* ``sim/`` -- closed loops, batches, sweeps, throughput;
* ``experiments/``, ``cli``, ``bench``, ``plotting`` -- the paper's experiments and tools.
"""

from __future__ import annotations

from ._lazy import lazy_exports
from ._version import __version__

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing (mypy reads the name)

if TYPE_CHECKING:  # pragma: no cover
    from .constraints.adaptive import AdaptiveCBF, GainCLF
    from .constraints.barriers import (
        Barrier,
        box,
        half_space,
        joint_limits,
        lower_limit,
        upper_limit,
    )
    from .constraints.blocks import ConstraintBlock
    from .constraints.cbf import HighOrderCBF, detect_relative_degree, psi_table
    from .constraints.classk import ClassK, Linear
    from .constraints.clf import CLF, HighOrderCLF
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
    from .filter.safety_filter import FilterResult, SafetyFilter, Status, StepProblem
    from .options import FilterOptions
    from .plotting import plot_inputs, plot_states
    from .sim.batch import BatchInterrupted, simulate_batch
    from .sim.portable import check_picklable
    from .sim.simulation import SimulationInterrupted, Trajectory, simulate
    from .sim.sweeps import SweepResult, sweep
    from .systems.discrete import DiscreteSystem, LinearSystem


__getattr__, __dir__ = lazy_exports(__name__, __file__, extra=("__version__",))
