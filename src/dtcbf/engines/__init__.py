"""How a filter's rows and their derivatives are evaluated: the seam between the filter and
the evaluators.

* :mod:`~dtcbf.engines.select` -- which engine a filter uses (``"auto"``, ``"compiled"``,
  ``"host"``) and the evaluator for it;
* :mod:`~dtcbf.engines.host` -- the host engine: the system's and blocks' own Python / NumPy;
* :mod:`dtcbf.engines.compiled` -- the compiled engine: one generated Numba kernel per filter
  structure, its C entry, and the compiled first pass of a step.
"""

from __future__ import annotations

from .._lazy import lazy_exports

TYPE_CHECKING = False

if TYPE_CHECKING:  # pragma: no cover
    from .host import HostEvaluator
    from .select import ENGINES, check_engine, default_engine, make_evaluator

__getattr__, __dir__ = lazy_exports(__name__, __file__)
