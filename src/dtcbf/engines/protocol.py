"""The evaluator protocol: everything the filter asks of an engine.

The filter (:mod:`dtcbf.filter`) never asks which engine it has; it calls these, which
:class:`~dtcbf.engines.host.HostEvaluator` implements and
:class:`~dtcbf.engines.compiled.evaluator.CompiledEvaluator` specialises.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from ..filter.problem import StepContext

__all__ = ["Evaluator"]


class Evaluator(Protocol):
    """How the rows of a filter's step and their derivatives are computed."""

    @property
    def engine(self) -> str:
        """``"compiled"`` or ``"host"``: the engine in use (the compiled engine says ``"host"``
        once it handed its calls to the host)."""

    @property
    def kernel_ready(self) -> bool:
        """The compiled rows kernel is checked against the host's and in use (the compiled
        first pass applies)."""

    #: the rows kernel's C entry (made by :meth:`make_entry` after the filter's first step), once made (``None`` on the host)
    entry: Any

    #: the filter's ``options.derivatives == "auto"``: exact tangents where available
    use_exact: bool

    @property
    def exact_derivatives(self) -> bool:
        """Whether :meth:`tangent` is exact (:mod:`dtcbf.engines.derivatives`)."""

    def exact_tangent(
        self, ctx: StepContext, z: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """The rows at ``z`` and their exact Jacobian, or ``None`` where not available."""

    def rows(self, ctx: StepContext, Z: np.ndarray) -> np.ndarray:
        """The rows of the candidates ``Z (B, nz)``, ``(B, n_rows)``."""

    def rows_exact(self, ctx: StepContext, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rows at ``z`` predicted by the plant's own ``step``, and the prediction."""

    def tangent(
        self, ctx: StepContext, z: np.ndarray, step: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """The rows at ``z`` and their Jacobian: exact where available, else by a central
        stencil ``step`` scaled units wide."""

    def hessians(self, ctx: StepContext, z: np.ndarray, step: float) -> np.ndarray:
        """The rows' Hessians in scaled variables at ``z``, ``(n_rows, nz, nz)``."""

    @property
    def horizon(self) -> int:
        """The longest prediction the rows read."""

    def make_entry(self) -> Any:
        """The rows kernel's C entry, made on first use."""

    def sqp_entry(self, ctx: StepContext) -> tuple[int, np.ndarray, np.ndarray] | None:
        """The compiled rows entry the SQP kernel reads the rows through (its address, the
        flat auxiliary states, the kernel's data), or ``None``: the SQP reads :meth:`rows`
        through a callback."""

    def hessian_stencil_arrays(self, step: float) -> tuple[np.ndarray, np.ndarray]:
        """The Hessian stencil's offsets (scaled) and variable pairs ``(n, 2)``, as the SQP
        kernel takes them."""
