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
        fn_batch: optional vectorised form ``X (B, nx) -> (B,)``; it must compute the same
            function as ``fn`` (row ``b`` equal to ``fn(X[b])``). The first :meth:`batch` call
            that uses it compares it with ``fn`` on up to 3 of the rows.
        affine: a claim that ``h`` is affine in ``x``. It is checked, not trusted: the first
            :meth:`batch` evaluation with at least 2 distinct states verifies the midpoint
            identity ``h((xa + xb) / 2) == (h(xa) + h(xb)) / 2`` to rounding level on one or two
            pairs of its states. (A passing check does not prove affinity; the filter still
            verifies every constraint at the returned input.)

    Raises:
        ValidationError: from :meth:`batch`, if ``fn_batch`` disagrees with ``fn`` or a barrier
            declared ``affine=True`` fails the midpoint identity.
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
        # one-time checks of fn_batch against fn and of the affine claim (see batch)
        self._batch_checked = fn_batch is None
        self._affine_checked = not self.affine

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
        if not self._batch_checked and flat.shape[0] > 0:
            self._check_batch(flat, out)
            self._batch_checked = True
        if not self._affine_checked:
            self._affine_checked = self._check_affine(flat, out)
        return out.reshape(lead)

    def _check_batch(self, flat: np.ndarray, out: np.ndarray) -> None:
        """Compare ``fn_batch``'s values ``out`` with ``fn`` on (up to) 3 rows of ``flat``."""
        n = flat.shape[0]
        rows = sorted({0, n // 2, n - 1})
        ref = np.array([self(flat[b]) for b in rows])
        got = out[rows]
        finite = np.isfinite(ref) & np.isfinite(got)
        scale = max(np.abs(ref[finite]).max(initial=0.0), np.abs(got[finite]).max(initial=0.0))
        eps = np.finfo(float).eps
        for j, b in enumerate(rows):
            r, g = ref[j], got[j]
            if finite[j]:
                ok = abs(g - r) <= 1e-9 * scale + 1e3 * eps * max(abs(r), abs(g))
            else:  # both nan, or the same infinity
                ok = bool((np.isnan(r) and np.isnan(g)) or r == g)
            if not ok:
                raise ValidationError(
                    f"barrier {self.name!r}: fn_batch disagrees with fn at the state "
                    f"x = {flat[b]}: fn_batch gives {g!r}, fn gives {r!r}; fn_batch must compute "
                    "the same function as fn (row b of fn_batch(X) equal to fn(X[b]))"
                )

    def _check_affine(self, flat: np.ndarray, out: np.ndarray) -> bool:
        """Midpoint test of the ``affine=True`` claim on one or two pairs of rows of ``flat``.

        Returns ``False`` (check again later) when the batch has fewer than 2 distinct states
        with finite values. The tolerance is scale-free: rounding of the three values plus
        ``1e-9`` of the difference between the pair's values.
        """
        idx = np.flatnonzero(np.isfinite(out) & np.isfinite(flat).all(axis=1))
        if idx.size < 2:
            return False
        vals = out[idx]
        lo, hi = int(idx[np.argmin(vals)]), int(idx[np.argmax(vals)])
        if out[lo] == out[hi]:  # h constant over the batch: any two distinct states
            other = idx[np.any(flat[idx] != flat[idx[0]], axis=1)]
            if other.size == 0:
                return False
            pairs = [(int(idx[0]), int(other[0]))]
        else:
            pairs = [(lo, hi)]
            # a second segment: the row whose value is nearest the middle, paired with the
            # farther end, so the pair's values still differ by at least half the range
            mid_val = 0.5 * (out[lo] + out[hi])
            k = int(idx[np.argmin(np.abs(vals - mid_val))])
            end = lo if abs(out[k] - out[lo]) >= abs(out[k] - out[hi]) else hi
            if k not in (lo, hi) and np.any(flat[k] != flat[end]):
                pairs.append((end, k))
        eps = np.finfo(float).eps
        for a, b in pairs:
            xa, xb = flat[a], flat[b]
            xm = 0.5 * (xa + xb)
            ha, hb, hm = self(xa), self(xb), self(xm)
            tol = 1e3 * eps * (abs(ha) + abs(hb) + abs(hm)) + 1e-9 * abs(ha - hb)
            err = hm - 0.5 * (ha + hb)
            if not abs(err) <= tol:  # also catches a non-finite h at the midpoint
                raise ValidationError(
                    f"barrier {self.name!r} was declared affine=True but h is not affine: "
                    f"h(xa) = {ha!r} at xa = {xa}, h(xb) = {hb!r} at xb = {xb}, but at the "
                    f"midpoint h((xa + xb) / 2) = {hm!r}, not (h(xa) + h(xb)) / 2 = "
                    f"{0.5 * (ha + hb)!r}. Build the Barrier without affine=True, or fix h"
                )
        return True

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
