"""The compiled engine's evaluator: :class:`~dtcbf.engines.host.HostEvaluator`'s interface with
the rows from a generated :class:`~dtcbf.engines.compiled.codegen.RowsKernel`."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..._interrupts import interrupts, reraise_interrupt
from ...constraints.blocks import ConstraintBlock
from ...errors import EngineWarning
from ...filter.problem import StepContext
from ..host import HostEvaluator
from .codegen import RowsKernel
from .parts import EMPTY

__all__ = ["CompiledEvaluator"]


class CompiledEvaluator(HostEvaluator):
    """:class:`~dtcbf.engines.host.HostEvaluator`'s interface with the rows from a
    :class:`RowsKernel`.

    A call the kernel cannot complete (a user's function raising, a wrong output shape) is
    repeated on the host, which raises the library's error for it; a prediction leaving the
    finite range in :meth:`rows_exact` is repeated there too (the host's ``step`` names it).
    The first rows computed are compared with the host's (``step`` through Python); if they
    differ beyond rounding the evaluator hands every call to the host from then on and warns
    once (a function reading a global that changed since it was compiled, say).
    """

    name = "compiled"

    def __init__(self, system: Any, blocks: Sequence[ConstraintBlock], kernel: RowsKernel) -> None:
        super().__init__(system, blocks)
        self.exact = None  # the compiled engine takes stencils (its arithmetic is the kernel's)
        self.kernel = kernel
        self.fallback: str | None = None
        self._agreed = False
        self.entry: Any = None  # the kernel's C entry, made after the filter's first step
        self._pairs: dict[float, np.ndarray] = {}
        self._aux_key: Any = None
        self._aux_flat = EMPTY

    @property
    def engine(self) -> str:
        return "host" if self.fallback is not None else "compiled"

    @property
    def kernel_ready(self) -> bool:
        """The kernel's rows were checked against the host's and are in use."""
        return self._agreed and self.fallback is None

    def make_entry(self) -> Any:
        """The kernel's C entry (:mod:`dtcbf.engines.compiled.rows_abi`), made after the filter's
        first step (about 0.5 s per structure, or loaded from the cache with the kernel) with the
        generic kernels; the compiled first pass and the SQP kernel call the rows kernel through
        it (:meth:`sqp_entry`)."""
        if self.entry is None:
            from .rows_abi import c_entry
            from .warmup import generic_kernels

            self.entry = c_entry(self.kernel)
            generic_kernels()
        return self.entry

    def hessian_stencil_arrays(self, step: float) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`HostEvaluator.hessian_stencil_arrays`, the pairs' array built once per
        ``step`` (the compiled first pass takes it every step)."""
        offsets, pairs = self._hessian_stencil(step)
        arr = self._pairs.get(step)
        if arr is None:
            arr = self._pairs[step] = np.array(pairs, dtype=np.int64).reshape(-1, 2)
        return offsets, arr

    def sqp_entry(self, ctx: StepContext) -> tuple[int, np.ndarray, np.ndarray] | None:
        """What the SQP kernel (:func:`dtcbf.solvers.sqp.sqp`) reads the rows through: the
        kernel's C entry's address, the flat auxiliary states and the kernel's parameters;
        ``None`` while the rows are not checked against the host's, or before the entry is
        made (at the end of the filter's first step,
        :meth:`~dtcbf.filter.fast_path.FastPath.compile`) -- the SQP then reads the rows through
        :meth:`rows`."""
        if not self.kernel_ready or self.entry is None:
            return None
        return self.entry.address, self.flat_aux(ctx.aux), self.kernel.P

    def flat_aux(self, aux: tuple[Any, ...]) -> np.ndarray:
        """The blocks' auxiliary states flattened as the kernel reads them (kept for the
        last ``aux`` seen: a filter's steps mostly pass the same tuple)."""
        if aux is not self._aux_key:
            self._aux_flat = self.kernel.flat_aux(aux)
            self._aux_key = aux
        return self._aux_flat

    def rows(self, ctx: StepContext, Z: np.ndarray) -> np.ndarray:
        if self.fallback is not None:
            return super().rows(ctx, Z)
        Zc = np.ascontiguousarray(Z, dtype=float)
        before = interrupts()
        try:
            g, _ = self.kernel(ctx, Zc, self.flat_aux(ctx.aux))
        except Exception as exc:  # noqa: BLE001 - the host call raises the library's error
            reraise_interrupt(exc, before)  # for it (an interrupt is not such a failure)
            return super().rows(ctx, Z)
        if not self._agreed:
            self._agree(ctx, Zc, g)
            if self.fallback is not None:
                return super().rows(ctx, Z)
        return g

    def rows_exact(self, ctx: StepContext, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.fallback is not None:
            return super().rows_exact(ctx, z)
        zc = np.ascontiguousarray(z, dtype=float)
        before = interrupts()
        try:
            g, xs = self.kernel(ctx, zc[None, :], self.flat_aux(ctx.aux))
        except Exception as exc:  # noqa: BLE001 - the host call raises the library's error
            reraise_interrupt(exc, before)  # for it (an interrupt is not such a failure)
            return super().rows_exact(ctx, z)
        if not np.isfinite(xs).all():  # the host's step names a non-finite prediction
            return super().rows_exact(ctx, z)
        if not self._agreed:
            self._agree(ctx, zc[None, :], g)
            if self.fallback is not None:
                return super().rows_exact(ctx, z)
        return g[0], xs[:, None, :]

    def _agree(self, ctx: StepContext, Z: np.ndarray, g: np.ndarray) -> None:
        """Once, at the first batch whose rows are finite: the kernel's rows against the
        host's, by its batch path (which also checks the user's batch forms -- ``step_batch``,
        ``fn_batch``, ``V_batch`` -- against the single ones, raising as on the host) and by
        the plant's ``step`` at the first candidate."""
        if not np.isfinite(g).all():
            return
        self._agreed = True
        ref = np.vstack([super().rows_exact(ctx, Z[0])[0][None, :], super().rows(ctx, Z)])
        g = np.vstack([g[:1], g])
        scale = np.maximum(np.abs(ref), np.abs(g))
        with np.errstate(invalid="ignore"):
            bad = np.abs(ref - g) > 1e-8 * np.maximum(scale, 1e-300)
        bad &= np.isfinite(ref) | np.isfinite(g)
        if bad.any():
            i, j = (int(v[0]) for v in np.nonzero(bad))
            z = Z[max(i - 1, 0)]
            self.fallback = (
                f"the compiled rows differ from the host's: {self.row_names[j]} = {g[i, j]!r} "
                f"compiled, {ref[i, j]!r} on the host at x = {ctx.x}, z = {z} (a function "
                "reading a global that changed after it was compiled?)"
            )
            warnings.warn(
                EngineWarning(f"{self.fallback}; this filter runs on the host engine from now on"),
                stacklevel=4,
            )
