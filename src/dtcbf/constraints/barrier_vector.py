"""Several barriers read by one block: ``HighOrderCBF([h_1, ..., h_m], gammas=...)``.

A :class:`BarrierVector` stacks barriers of one relative degree -- the joint limits of a
robot (:func:`~dtcbf.constraints.barriers.joint_limits`), the faces of a box -- into one vector
function ``h(x) (m,)``, so that one block writes one row per barrier from one description
(:meth:`~dtcbf.constraints.cbf.HighOrderCBF.emit_rows`): the host engine evaluates them with
one call per rollout (one gather where every barrier is a coordinate limit), the compiled
engine writes each component's code as it would for its own block. The rows, their names and
their values are those of one :class:`~dtcbf.constraints.cbf.HighOrderCBF` per barrier.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import ValidationError, short_repr
from .barriers import Barrier

__all__ = ["BarrierVector"]


class BarrierVector:
    """``m`` barriers as one vector function ``h(x) = (h_1(x), ..., h_m(x))``.

    Args:
        barriers: the barriers (each a :class:`Barrier`), at least one; their names must be
            distinct (they name the rows).

    Attributes:
        components: the barriers; ``names`` their names; ``m`` their number.
        time_varying: whether any reads the time step.
        reads: the union of their ``reads`` (``None`` if one reads every state entry).
    """

    def __init__(self, barriers: Sequence[Barrier]) -> None:
        items = list(barriers)
        if not items:
            raise ValidationError("barriers is empty; give at least one Barrier")
        for j, b in enumerate(items):
            if not isinstance(b, Barrier):
                raise ValidationError(
                    f"barriers[{j}] = {short_repr(b)} ({type(b).__name__}); give Barrier objects "
                    "(e.g. from joint_limits or box)"
                )
        names = [b.name for b in items]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValidationError(
                f"barriers: the names {dup} repeat; each barrier names its row, so give "
                "distinct names"
            )
        self.components: tuple[Barrier, ...] = tuple(items)
        self.names = names
        self.m = len(items)
        self.name = names[0] if self.m == 1 else f"{names[0]}..{names[-1]}"
        self.time_varying = any(b.time_varying for b in items)
        reads: set[int] = set()
        for b in items:
            if b.reads is None:
                self.reads: tuple[int, ...] | None = None
                break
            reads.update(b.reads)
        else:
            self.reads = tuple(sorted(reads))
        # every component a limit on one coordinate (upper_limit, lower_limit, box,
        # joint_limits): one gather, the same arithmetic as each component's
        coords = [getattr(b, "coordinate", None) for b in items]
        self._coords: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        if all(c is not None for c in coords):
            idx, sign, value = (np.array(v) for v in zip(*coords))
            self._coords = (idx.astype(np.intp), sign.astype(float) > 0, value.astype(float))

    @property
    def has_gradient(self) -> bool:
        return all(b.has_gradient for b in self.components)

    def batch(self, X: np.ndarray, k: Any = 0) -> np.ndarray:
        """``h`` of the rows of ``X`` (any leading shape, last axis ``nx``): ``(..., m)``."""
        if self._coords is not None and type(X) is np.ndarray and X.dtype == np.float64:
            idx, lower, value = self._coords
            x = X[..., idx]
            return np.where(lower, x - value, value - x)
        return np.stack([b.batch(X, k) for b in self.components], axis=-1)

    def __call__(self, x: np.ndarray, k: int = 0) -> np.ndarray:
        return np.array([b(x, k) for b in self.components], dtype=float)

    def gradient(self, x: np.ndarray, k: int = 0) -> np.ndarray:
        """``dh/dx`` ``(m, nx)``."""
        if self._coords is not None:
            idx, lower, _ = self._coords
            out = np.zeros((self.m, np.shape(x)[-1]))
            out[np.arange(self.m), idx] = np.where(lower, 1.0, -1.0)
            return out
        return np.stack([b.gradient(x, k) for b in self.components])

    def check_state_size(self, nx: int, where: str = "") -> None:
        for b in self.components:
            b.check_state_size(nx, where)

    def __repr__(self) -> str:
        return f"BarrierVector({self.names!r})"
