"""Automatic vectorisation of a user's function by transposition.

A function written for one state ``x (nx,)`` (and one input ``u (nu,)``) often runs unchanged
on a batch held *transposed*: with ``x`` of shape ``(nx, B)``, ``x[0]`` is the row of the
``B`` first entries, ``np.cos(x[2])`` works entry by entry, ``A @ x`` maps every column and
``np.array([...])`` of such rows is ``(nx, B)``. One call then does the work of ``B``.

:class:`Transposition` holds, for one function, whether that call is accepted. The first batch
of at least two distinct candidates decides it: the transposed call is accepted only if it
returns a float64 array of exactly the expected shape whose values equal the one-at-a-time
calls on that batch (to rounding: relative ``1e-12``, the same NaNs and infinities), and that
batch's values are the one-at-a-time ones. Otherwise -- an exception (``if x[0] > 0:`` raises
"truth value ambiguous", ``float(x[0])`` and ``math.cos`` need one number, ``np.dot(x, w)``
does not align), a wrong shape or dtype (a scalar ``max``, a list), different values
(``x.sum()`` over the whole batch) -- the function is called one candidate at a time from then
on, silently. An accepted call that later raises or returns a wrong shape also falls back for
good (the one-at-a-time calls then report a failing function as they always do).

It serves a system's ``step`` (:class:`~dtcbf.systems.discrete.DiscreteSystem` without
``step_batch``: ``step(x (nx, B), u (nu, B), k) -> (nx, B)``) and any scalar function of the
state through :func:`map_states` (a :class:`~dtcbf.constraints.barriers.Barrier` without
``fn_batch``: ``h(x (nx, B)) -> (B,)``, or ``h(x, k)`` once per time step); a user's own
batched form is always preferred.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["Transposition", "agree", "map_states"]

UNTRIED, ACCEPTED, REFUSED = 0, 1, 2
#: the relative difference of a transposed call's values from the one-at-a-time ones accepted
RELATIVE = 1e-12


def agree(a: np.ndarray, b: np.ndarray, relative: float = RELATIVE) -> bool:
    """Whether ``a`` and ``b`` (same shape) are equal to rounding: finite entries within
    ``relative`` of the larger magnitude, the others identical (NaN where NaN, the same
    infinity)."""
    with np.errstate(invalid="ignore", over="ignore"):
        finite = np.isfinite(a) & np.isfinite(b)
        close = np.abs(a - b) <= relative * np.maximum(np.abs(a), np.abs(b))
        same = (a == b) | (np.isnan(a) & np.isnan(b))
    return bool(np.all(np.where(finite, close, same)))


def _distinct(columns: tuple[np.ndarray, ...]) -> bool:
    """Whether the candidates (the columns of the ``(n, B)`` arrays) are not all one."""
    return any(c.shape[-1] >= 2 and bool(np.any(c != c[..., :1])) for c in columns)


class Transposition:
    """Whether one user function is called on transposed batches (module docstring).

    The state is the function's owner's (a system, a barrier): it starts untried, and is
    accepted or refused once, for good.
    """

    __slots__ = ("mode",)

    def __init__(self) -> None:
        self.mode = UNTRIED

    @property
    def accepted(self) -> bool:
        """The transposed call was checked and is in use."""
        return self.mode == ACCEPTED

    @property
    def refused(self) -> bool:
        """The function is called one candidate at a time, for good."""
        return self.mode == REFUSED

    def evaluate(
        self,
        fn: Callable[..., Any],
        columns: tuple[np.ndarray, ...],
        rest: tuple[Any, ...],
        shape: tuple[int, ...],
        loop: Callable[[], np.ndarray],
    ) -> np.ndarray:
        """``fn(*columns, *rest)`` when accepted, else ``loop()`` (the one-at-a-time values).

        Args:
            fn: the user's function.
            columns: its batched arguments, transposed: ``(n, B)`` each, candidate ``b`` in
                column ``b`` (C-contiguous copies: the function may keep or change them).
            rest: the arguments shared by every candidate (the time step).
            shape: the shape the transposed call must return (``(nx, B)``, ``(B,)``).
            loop: the values of the candidates one at a time, of ``shape`` (checked, raising
                the library's message for a failing function).
        """
        if self.mode == REFUSED:
            return loop()
        if self.mode == ACCEPTED:
            out = self._call(fn, columns, rest, shape)
            if out is not None:
                return out
            self.mode = REFUSED
            return loop()
        if not _distinct(columns):  # one candidate (or all alike) cannot tell: decide later
            return loop()
        with warnings.catch_warnings(), np.errstate(all="ignore"):  # a trial must not warn
            warnings.simplefilter("ignore")
            out = self._call(fn, columns, rest, shape)
        ref = loop()
        self.mode = ACCEPTED if out is not None and agree(out, ref) else REFUSED
        return ref

    @staticmethod
    def _call(
        fn: Callable[..., Any], columns: tuple[np.ndarray, ...], rest: tuple[Any, ...],
        shape: tuple[int, ...],
    ) -> np.ndarray | None:  # fmt: skip
        """The transposed call's value, or ``None`` when it raised or returned anything but a
        float64 array of ``shape``."""
        try:
            out = fn(*columns, *rest)
        except Exception:  # noqa: BLE001 - any failure means "not vectorisable"
            return None
        if type(out) is np.ndarray and out.dtype == np.float64 and out.shape == shape:
            return out
        return None

    def __repr__(self) -> str:
        return f"Transposition({('untried', 'accepted', 'refused')[self.mode]})"


def map_states(
    auto: Transposition,
    fn: Callable[..., Any],
    X: np.ndarray,
    K: np.ndarray | None,
    one: Callable[[np.ndarray, int | None], float],
) -> np.ndarray:
    """A scalar function of the state on the rows of ``X (N, nx)``, ``(N,)``: ``fn`` on the
    states transposed ``(nx, N)`` where ``auto`` accepted it (one call per distinct time of
    ``K (N,)``, ``fn(x, k)``; ``K`` ``None``: ``fn(x)``), else ``one(x, k)`` per row (the
    caller's checked one-state call, ``k`` ``None`` without times)."""
    N = X.shape[0]
    if K is None:
        if auto.refused or N == 0:
            return np.array([one(x, None) for x in X], dtype=float).reshape(N)
        return auto.evaluate(
            fn, (np.ascontiguousarray(X.T),), (), (N,),
            lambda: np.array([one(x, None) for x in X], dtype=float),
        )  # fmt: skip
    times = K.tolist()
    if auto.refused or N == 0:
        return np.array([one(x, k) for x, k in zip(X, times)], dtype=float).reshape(N)
    out = np.empty(N)
    for k in sorted(set(times)):  # one call per time step: fn(X_t, k) of one k
        at = np.flatnonzero(K == k)
        Xk = X[at]

        def each(Xk: np.ndarray = Xk, k: int = k) -> np.ndarray:
            return np.array([one(x, k) for x in Xk], dtype=float)

        out[at] = auto.evaluate(fn, (np.ascontiguousarray(Xk.T),), (k,), (at.size,), each)
    return out
