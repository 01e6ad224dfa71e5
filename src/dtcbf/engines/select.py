"""Which engine evaluates a filter's rows: the seam between the filter and the evaluators.

``"compiled"`` (:mod:`dtcbf.engines.compiled`): the system, barriers, class-K functions, CLFs and gain
chains in one Numba kernel per filter structure. ``"host"`` (:mod:`dtcbf.engines.host`): the
system's own Python / NumPy code, for anything Numba cannot compile (SciPy calls, Pinocchio,
objects). ``"auto"`` (the default) uses the compiled engine when every part compiles and
otherwise the host engine, with one :class:`~dtcbf.errors.EngineWarning` naming the part that
did not compile. The environment variable ``DTCBF_ENGINE`` sets the default for filters built
without ``engine=``. Both engines feed the same solver and the same verification.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from typing import Any

from .._interrupts import saving
from ..constraints.blocks import ConstraintBlock
from ..errors import EngineWarning, ValidationError
from .host import HostEvaluator

__all__ = ["ENGINES", "default_engine", "check_engine", "make_evaluator"]

ENGINES = ("auto", "compiled", "host")


def check_engine(engine: Any, name: str = "engine") -> str:
    if not isinstance(engine, str) or engine not in ENGINES:
        raise ValidationError(f"{name} = {engine!r}; choose one of {', '.join(ENGINES)}")
    return engine


def default_engine() -> str:
    """``DTCBF_ENGINE`` when set (checked), else ``"auto"``."""
    value = os.environ.get("DTCBF_ENGINE")
    return "auto" if not value else check_engine(value, "DTCBF_ENGINE")


def make_evaluator(system: Any, blocks: Sequence[ConstraintBlock], engine: str) -> HostEvaluator:
    """The evaluator for ``engine`` (module docstring); compiles the rows kernel when needed.

    Raises:
        ValidationError: ``engine="compiled"`` and a part does not compile (named).
    """
    if engine == "host":
        return HostEvaluator(system, blocks)
    from .compiled.codegen import compile_rows
    from .compiled.evaluator import CompiledEvaluator
    from .compiled.parts import NotCompilable

    try:
        with saving():  # a Ctrl-C during compilation waits for its end (Numba's callbacks
            # would print an interrupt they cannot raise)
            kernel = compile_rows(system, blocks)
    except NotCompilable as exc:
        if engine == "compiled":
            raise ValidationError(
                f"engine='compiled': {exc}. Use engine='auto' to fall back to the host engine, "
                "or rewrite the part with plain math / NumPy code"
            ) from None
        warnings.warn(
            EngineWarning(
                f"{exc}; this filter runs on the host engine (engine='host' chooses it "
                "without this warning)"
            ),
            stacklevel=4,
        )
        return HostEvaluator(system, blocks)
    return CompiledEvaluator(system, blocks, kernel)
