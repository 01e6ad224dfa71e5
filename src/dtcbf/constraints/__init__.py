"""Constraint blocks: what a filter step must keep, each contributing rows ``g(z) >= 0``.

* :mod:`~dtcbf.constraints.blocks` -- the abstract :class:`ConstraintBlock`;
* :mod:`~dtcbf.constraints.barriers` and :mod:`~dtcbf.constraints.classk` -- barrier functions
  ``h`` and class-K functions;
* :mod:`~dtcbf.constraints.cbf` -- high-order DT-CBFs (eqs. (16)-(18));
* :mod:`~dtcbf.constraints.adaptive` -- adaptive DT-CBFs (eqs. (22)-(31));
* :mod:`~dtcbf.constraints.clf` -- DT-CLFs and high-order DT-CLFs;
* :mod:`~dtcbf.constraints.cartesian` -- barriers on a robot frame's position (Pinocchio).
"""

from __future__ import annotations

from .._lazy import lazy_exports

TYPE_CHECKING = False

if TYPE_CHECKING:  # pragma: no cover
    from .adaptive import AdaptiveCBF, GainCLF
    from .barriers import Barrier, box, half_space, joint_limits, lower_limit, upper_limit
    from .blocks import ConstraintBlock
    from .cbf import HighOrderCBF, detect_relative_degree, psi_table
    from .classk import ClassK, Linear
    from .clf import CLF, HighOrderCLF

__getattr__, __dir__ = lazy_exports(__name__, __file__)
