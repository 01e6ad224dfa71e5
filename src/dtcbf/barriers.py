"""Barrier functions ``h``: the safe set is ``C = {x : h(x) >= 0}`` (paper eq. (5)).

A :class:`Barrier` wraps any function of the state. Helpers build the common affine ones:
half-spaces, upper/lower limits on one coordinate, boxes and joint limits.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from .errors import ShapeError, ValidationError, as_vector, known_kwargs

__all__ = ["Barrier", "half_space", "upper_limit", "lower_limit", "box", "joint_limits"]


class Barrier:
    """A scalar barrier function ``h(x)``, safe where ``h(x) >= 0``.

    Args:
        fn: ``x (nx,) -> float``.
        name: label used in results and messages (e.g. ``"h1"``).
        fn_batch: optional vectorised form ``X (B, nx) -> (B,)``.
        affine: set when ``h`` is affine in ``x`` (informative; the filter still verifies every
            constraint at the returned input).
    """

    @known_kwargs
    def __init__(
        self,
        fn: Callable[[np.ndarray], Any],
        *,
        name: str = "h",
        fn_batch: Callable[[np.ndarray], Any] | None = None,
        affine: bool = False,
    ) -> None:
        if not callable(fn):
            raise ValidationError(f"barrier {name!r}: fn must be callable x -> h(x), got {fn!r}")
        if fn_batch is not None and not callable(fn_batch):
            raise ValidationError(f"barrier {name!r}: fn_batch must be callable or None")
        self.fn = fn
        self.fn_batch = fn_batch
        self.name = str(name)
        self.affine = bool(affine)

    def __call__(self, x: np.ndarray) -> float:
        value = np.asarray(self.fn(x), dtype=float)
        if value.size != 1:
            raise ShapeError(
                f"barrier {self.name!r} returned shape {value.shape}; a barrier must return one "
                "number h(x) per state (use one Barrier per constraint)"
            )
        return float(value.reshape(()))

    def batch(self, X: np.ndarray) -> np.ndarray:
        """Evaluate on the rows of ``X`` (any leading shape, last axis ``nx``)."""
        lead = X.shape[:-1]
        flat = X.reshape(-1, X.shape[-1])
        if self.fn_batch is not None:
            out = np.asarray(self.fn_batch(flat), dtype=float)
        else:
            out = np.array([self(x) for x in flat])
        if out.shape != (flat.shape[0],):
            raise ShapeError(
                f"barrier {self.name!r} returned shape {out.shape} for {flat.shape[0]} states; "
                "a barrier must return one number per state"
            )
        return out.reshape(lead)

    def __repr__(self) -> str:
        return f"Barrier({self.name!r})"


def half_space(normal: Any, offset: float, *, name: str = "h") -> Barrier:
    """``h(x) = offset - normal . x`` (safe where ``normal . x <= offset``)."""
    a = as_vector(normal, "normal")
    b = float(offset)
    if not np.isfinite(b):
        raise ValidationError(f"offset is {offset!r}; it must be finite")

    return Barrier(lambda x: b - a @ x, name=name, fn_batch=lambda X: b - X @ a, affine=True)


def _index(index: int, name: str) -> int:
    if not isinstance(index, (int, np.integer)) or isinstance(index, bool) or index < 0:
        raise ValidationError(f"{name} must be a non-negative integer state index, got {index!r}")
    return int(index)


def upper_limit(index: int, value: float, *, name: str | None = None) -> Barrier:
    """``h(x) = value - x[index]`` (safe where ``x[index] <= value``)."""
    i = _index(index, "index")
    v = float(value)
    if not np.isfinite(v):
        raise ValidationError(f"value is {value!r}; an upper limit must be finite")
    return Barrier(
        lambda x: v - x[i],
        name=name or f"x{i}_max",
        fn_batch=lambda X: v - X[:, i],
        affine=True,
    )


def lower_limit(index: int, value: float, *, name: str | None = None) -> Barrier:
    """``h(x) = x[index] - value`` (safe where ``x[index] >= value``)."""
    i = _index(index, "index")
    v = float(value)
    if not np.isfinite(v):
        raise ValidationError(f"value is {value!r}; a lower limit must be finite")
    return Barrier(
        lambda x: x[i] - v,
        name=name or f"x{i}_min",
        fn_batch=lambda X: X[:, i] - v,
        affine=True,
    )


def box(
    lower: Any,
    upper: Any,
    *,
    indices: Sequence[int] | None = None,
    names: tuple[str, str] = ("x{i}_min", "x{i}_max"),
) -> list[Barrier]:
    """Barriers for ``lower <= x[indices] <= upper``; infinite entries give no barrier.

    Args:
        lower, upper: limits, one per index (``-inf`` / ``inf`` for none).
        indices: state indices the limits apply to (default ``0 .. len(lower) - 1``).
        names: format strings for the lower and upper barrier names; ``{i}`` is the position
            in ``indices`` counted from 1.
    """
    lo = as_vector(lower, "lower", allow_inf=True)
    hi = as_vector(upper, "upper", lo.shape[0], allow_inf=True)
    idx = list(range(lo.shape[0])) if indices is None else [int(i) for i in indices]
    if len(idx) != lo.shape[0]:
        raise ShapeError(f"indices has {len(idx)} entries, expected {lo.shape[0]} (one per limit)")
    bad = lo > hi
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        raise ValidationError(
            f"lower[{j}] = {lo[j]} exceeds upper[{j}] = {hi[j]}; each lower limit must be <= its upper limit"
        )
    out: list[Barrier] = []
    for j, i in enumerate(idx):
        if np.isfinite(lo[j]):
            out.append(lower_limit(i, lo[j], name=names[0].format(i=j + 1)))
        if np.isfinite(hi[j]):
            out.append(upper_limit(i, hi[j], name=names[1].format(i=j + 1)))
    return out


def joint_limits(q_min: Any, q_max: Any, *, indices: Sequence[int] | None = None) -> list[Barrier]:
    """Joint-limit barriers ``b_i = q_i - q_i,min`` and ``h_i = q_i,max - q_i`` (paper eq. (29)).

    Named ``b1, h1, b2, h2, ...`` as in the paper; ``indices`` defaults to the first
    ``len(q_min)`` state entries (the joint angles of a ``(q, qd)`` state).
    """
    return box(q_min, q_max, indices=indices, names=("b{i}", "h{i}"))
