"""The per-step safety filter: problem (19) of the paper, and (31) with adaptive CBFs.

* :mod:`~dtcbf.filter.problem` -- the layout of ``z`` and the immutable data of one step;
* :mod:`~dtcbf.filter.safety_filter` -- :class:`SafetyFilter`, which orchestrates a step;
* :mod:`~dtcbf.filter.verify` -- the one place a step is declared feasible;
* :mod:`~dtcbf.filter.infeasibility` -- the policies and the diagnosis of an infeasible step.
"""

from __future__ import annotations

from .._lazy import lazy_exports

TYPE_CHECKING = False

if TYPE_CHECKING:  # pragma: no cover
    from .problem import StepContext, StepProblem
    from .safety_filter import POLICIES, FilterResult, SafetyFilter, Status
    from .verify import Verdict, verify

__getattr__, __dir__ = lazy_exports(__name__, __file__)
