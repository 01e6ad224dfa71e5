"""The abstract interface every per-step constraint implements.

A *block* contributes rows ``g(z) >= 0`` to the per-step problem of the safety filter, where
``z = (u, extras)`` stacks the input and the block's own extra decision variables (a CLF slack,
the virtual inputs and last gain of an adaptive CBF, ...). A block may also carry an auxiliary
state between steps (the adaptive gains).
"""

from __future__ import annotations

import abc
from typing import Any

import numpy as np

__all__ = ["ConstraintBlock"]


class ConstraintBlock(abc.ABC):
    """Abstract base of :class:`HighOrderCBF`, :class:`CLF` and :class:`AdaptiveCBF`."""

    name: str
    priority: int = 0

    @property
    @abc.abstractmethod
    def horizon(self) -> int:
        """How many steps of prediction ``rows`` reads (``xs`` has ``horizon + 1`` states)."""

    @property
    @abc.abstractmethod
    def row_names(self) -> list[str]:
        """One name per row returned by :meth:`rows`."""

    @abc.abstractmethod
    def rows(self, xs: np.ndarray, extras: np.ndarray, aux: Any, k: int = 0) -> np.ndarray:
        """Constraint values for a batch of candidates.

        Args:
            xs: predictions, shape ``(>= horizon + 1, B, nx)``; ``xs[i, b]`` is ``x_{k+i}`` under
                candidate ``b``'s input.
            extras: the block's extra decision variables per candidate, ``(B, n_extra)``.
            aux: the block's auxiliary state at step ``k`` (``None`` for stateless blocks).
            k: the time step of ``xs[0]`` (time-varying barriers read ``k + i`` at ``xs[i]``).

        Returns:
            ``(B, len(row_names))`` values; the constraint is ``rows >= 0``.
        """

    @abc.abstractmethod
    def report(self, xs: np.ndarray, aux: Any, k: int = 0) -> dict[str, float]:
        """Named values (barrier, ψ's, V, gains) to record along a trajectory."""

    @property
    def soft_rows(self) -> list[bool]:
        """Which rows the least-violation policy may violate (default: all).

        Rows that the block's own extra variables can always satisfy (a relaxed CLF, the gain
        limits of an adaptive CBF) stay hard, so an infeasible step never corrupts them.
        """
        return [True] * len(self.row_names)

    @property
    def slack_rows(self) -> list[tuple[int, int]]:
        """``(row, extra)`` pairs (indices within the block) of the rows that hold ``+1`` times
        one of the block's extras with no upper bound (a relaxed CLF's ``delta``, a soft CBF's
        slack): raising that extra by a row's shortfall satisfies the row exactly. Default:
        none."""
        return []

    @property
    def row_priorities(self) -> list[int]:
        """Each row's priority under the least-violation policy (higher: given way last;
        read for the rows of :attr:`soft_rows` only). Default: the block's ``priority``."""
        return [self.priority] * len(self.row_names)

    # -- extras and auxiliary state: none by default ----------------------------------------
    @property
    def n_extra(self) -> int:
        return 0

    @property
    def extra_names(self) -> list[str]:
        return []

    def extra_spec(self) -> dict[str, np.ndarray]:
        """Bounds, cost weight and target, and scale of each extra variable.

        The cost of extra ``e`` is ``weight_e * (z_e - target_e)**2``.
        """
        empty = np.zeros(0)
        return {"lower": empty, "upper": empty, "weight": empty, "target": empty, "scale": empty}

    def initial_aux(self) -> Any:
        """The auxiliary state at ``k = 0``."""
        return None

    def check_aux(self, aux: Any, label: str = "aux") -> Any:
        """A user-supplied auxiliary state ``aux`` for this block, checked and normalised.

        Default (a stateless block): only ``None`` is accepted, and returned. ``label`` is how
        messages name the argument (e.g. ``"aux[1]"``).

        Raises:
            ValidationError: for anything else.
        """
        if aux is None:
            return None
        from ..errors import ValidationError, _short

        raise ValidationError(
            f"{label} = {_short(aux)}: block {getattr(self, 'name', '?')!r} "
            f"({type(self).__name__}) has no auxiliary state; pass None"
        )

    def next_aux(self, aux: Any, extras: np.ndarray) -> Any:
        """The auxiliary state at ``k + 1`` once ``extras`` were applied at ``k``."""
        return aux

    def check_system(self, system: Any) -> None:
        """Raise :class:`dtcbf.ValidationError` if the block cannot read ``system``'s states
        (e.g. a barrier on ``x[5]`` of a 1-state system). Default: nothing to check."""
        return None

    def check_relative_degree(
        self, system: Any, x: Any, k: int = 0, *, input_scale: Any = 1.0
    ) -> None:
        """Raise :class:`dtcbf.RelativeDegreeError` if the block does not fit ``system``."""
        return None
