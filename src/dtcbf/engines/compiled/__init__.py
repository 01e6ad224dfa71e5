"""The compiled engine: every row of the per-step problem in one Numba kernel per filter.

* :mod:`~dtcbf.engines.compiled.codegen` -- the kernel generated from the filter's structure,
  and :class:`CompiledEvaluator`;
* :mod:`~dtcbf.engines.compiled.kernels` -- the shipped models' and helpers' kernels;
* :mod:`~dtcbf.engines.compiled.rows_abi` -- a kernel behind a C entry, for generic code;
* :mod:`~dtcbf.engines.compiled.first_pass` -- the compiled first pass of a step;
* :mod:`~dtcbf.engines.compiled.parts` and :mod:`~dtcbf.engines.compiled.freeze` -- a user's
  functions compiled (what they read frozen);
* :mod:`~dtcbf.engines.compiled.kernel_cache` -- generated kernels kept between processes;
* :mod:`~dtcbf.engines.compiled.shipped` -- the library's kernels compiled ahead of time;
* :mod:`~dtcbf.engines.compiled.symbols` -- Numba's symbol names unique across processes;
* :mod:`~dtcbf.engines.compiled.warmup` and :mod:`~dtcbf.engines.compiled.notice` -- compiling
  ahead of a loop, and saying so.
"""

from __future__ import annotations

from ..._lazy import lazy_exports

TYPE_CHECKING = False

if TYPE_CHECKING:  # pragma: no cover
    from .codegen import RowsKernel, compile_rows
    from .evaluator import CompiledEvaluator
    from .parts import NotCompilable, cache_clear, cache_info

__getattr__, __dir__ = lazy_exports(__name__, __file__)
