"""Class-K functions for discrete-time CBFs (paper Definitions 3-5, Remark 2).

A discrete-time CBF needs ``alpha(r) < r`` for every ``r > 0`` (Definition 4) on top of the
class-K properties (continuous, strictly increasing, ``alpha(0) = 0``). For the linear choice
``alpha(r) = gamma r`` this reads ``0 < gamma <= 1`` (Remark 2 admits ``gamma = 1``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ..errors import (
    ClassKError,
    ValidationError,
    as_name,
    as_real,
    call_user,
    known_kwargs,
    returned_array,
)

__all__ = ["ClassK", "Linear", "as_class_k"]

# Probe points for checking a user's alpha at construction: from tiny to large arguments.
_PROBES = np.concatenate([np.geomspace(1e-8, 1e8, 49)])


class ClassK:
    """A class-K function ``alpha`` with ``alpha(r) < r`` for ``r > 0``.

    Args:
        fn: the function, applied element-wise to arrays. It is called on the barrier value
            ``psi_{i-1}(x_k)``, which may be negative outside the safe set; ``fn`` must accept
            negative arguments (an extended class-K function).
        name: label for messages.
        linear_gain: set when ``fn(r) == linear_gain * r``; lets the filter know the CBF rows
            are affine in the ψ values.
        derivative: optional ``alpha'(r)``, element-wise: with it the host engine's exact
            tangents (:mod:`dtcbf.engines.derivatives`) differentiate the ψ chain through
            ``alpha``; checked against central differences of ``fn`` at the probe points.

    Raises:
        ClassKError: if ``fn(0) != 0``, ``fn`` is not strictly increasing on the probe points,
            or ``fn(r) >= r`` for some probed ``r > 0`` (excepting ``r`` itself when
            ``linear_gain == 1``).
    """

    @known_kwargs
    def __init__(
        self, fn: Callable[[Any], Any], *, name: str = "alpha", linear_gain: float | None = None,
        derivative: Callable[[Any], Any] | None = None,
    ):  # fmt: skip
        name = as_name(name)
        if not callable(fn):
            raise ClassKError(f"{name} must be callable r -> alpha(r), got {fn!r}")
        if derivative is not None and not callable(derivative):
            raise ClassKError(f"{name}: derivative must be callable r -> alpha'(r), or None")
        self.fn = fn
        self.name = name
        self.derivative = derivative
        if linear_gain is not None:
            g = as_real(linear_gain, f"{name}: linear_gain", error=ClassKError)
            if not np.isfinite(g) or not 0.0 < g <= 1.0:
                raise ClassKError(
                    f"{name}: linear_gain = {linear_gain!r} is outside (0, 1]; a discrete-time "
                    "CBF needs alpha(r) = gamma r < r for r > 0 (Remark 2: 0 < gamma <= 1)"
                )
            linear_gain = g
        self.linear_gain = linear_gain
        if linear_gain is None:
            self._check()
        if derivative is not None:
            self._check_derivative()

    def _check_derivative(self) -> None:
        """``derivative`` against central differences of ``fn`` at the probe points (and their
        negatives), to 1e-5 of the slopes' size."""
        r = np.concatenate([-_PROBES[::4], _PROBES[::4]])
        h = 1e-6 * np.maximum(np.abs(r), 1e-12)
        fd = (np.asarray(self(r + h), float) - np.asarray(self(r - h), float)) / (2.0 * h)
        assert self.derivative is not None  # the caller's condition
        raw = call_user(self.derivative, (r.copy(),), self._failed, r)
        try:
            got = returned_array(raw, f"{self.name} (derivative)", "real numbers").reshape(-1)
        except ValidationError as exc:
            raise ClassKError(str(exc)) from exc
        if got.shape != r.shape:
            raise ClassKError(f"{self.name}: derivative must return one slope per argument")
        bad = ~(np.abs(got - fd) <= 1e-5 * np.maximum(np.abs(fd), np.abs(got)) + 1e-9)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ClassKError(
                f"{self.name}: derivative({r[i]:.3g}) = {got[i]:.6g} but central differences of "
                f"alpha give {fd[i]:.6g}; give alpha's derivative r -> alpha'(r)"
            )

    def slope(self, r: Any) -> np.ndarray:
        """``alpha'(r)`` element-wise (the gain of a linear one, else ``derivative``)."""
        if self.linear_gain is not None:
            return np.full(np.shape(r), self.linear_gain)
        if self.derivative is None:
            raise ClassKError(f"{self.name} has no derivative; give ClassK(..., derivative=)")
        arg = np.asarray(r, dtype=float)
        raw = call_user(self.derivative, (arg,), self._failed, arg)
        try:
            out: np.ndarray = returned_array(raw, f"{self.name} (derivative)", "real numbers")
        except ValidationError as exc:
            raise ClassKError(str(exc)) from exc
        return out

    def _check(self) -> None:
        name = self.name
        raw0 = call_user(self.fn, (np.zeros(1),), self._failed_check)
        raw = call_user(self.fn, (_PROBES.copy(),), self._failed_check)
        want = "real numbers, one per argument"
        try:
            v0 = returned_array(raw0, name, want).reshape(-1)
            vals = returned_array(raw, name, want).reshape(-1)
        except ValidationError as exc:
            raise ClassKError(str(exc)) from exc
        if v0.size < 1:
            raise ClassKError(f"{name} must return finite values of the same shape as its argument")
        at0 = float(v0[0])
        if vals.shape != _PROBES.shape or not np.isfinite(vals).all() or not np.isfinite(at0):
            raise ClassKError(f"{name} must return finite values of the same shape as its argument")
        if abs(at0) > 1e-12:
            raise ClassKError(f"{name}(0) = {at0}, but a class-K function needs alpha(0) = 0")
        if np.any(np.diff(vals) <= 0) or vals[0] <= 0:
            i = int(np.flatnonzero(np.diff(np.concatenate([[0.0], vals])) <= 0)[0])
            raise ClassKError(
                f"{name} is not strictly increasing: {name}({_PROBES[i]:.3g}) = {vals[i]:.6g}; "
                "class-K functions must be strictly increasing with alpha(0) = 0"
            )
        bad = vals >= _PROBES
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ClassKError(
                f"{name}({_PROBES[i]:.3g}) = {vals[i]:.6g} is not below its argument; a "
                "discrete-time CBF needs alpha(r) < r for r > 0 (Definition 4 of the paper), "
                "e.g. alpha(r) = gamma r with 0 < gamma < 1"
            )

    def _failed_check(self, exc: Exception) -> ClassKError:
        return ClassKError(
            f"{self.name} failed when called on an array of arguments: {exc!r}; "
            "class-K functions must accept NumPy arrays element-wise"
        )

    def _failed(self, exc: Exception, arg: np.ndarray) -> ClassKError:
        return ClassKError(
            f"{self.name} failed on an array of shape {arg.shape}: "
            f"{type(exc).__name__}: {exc}; class-K functions must accept NumPy arrays "
            "element-wise (including negative arguments outside the safe set)"
        )

    def __call__(self, r: Any) -> np.ndarray:
        if self.linear_gain is not None:
            return self.linear_gain * np.asarray(r, dtype=float)
        arg = np.asarray(r, dtype=float)
        raw = call_user(self.fn, (arg,), self._failed, arg)
        try:
            return returned_array(raw, self.name, "real numbers")
        except ValidationError as exc:
            raise ClassKError(str(exc)) from exc

    @property
    def is_linear(self) -> bool:
        return self.linear_gain is not None

    def __repr__(self) -> str:
        if self.linear_gain is not None:
            return f"Linear({self.linear_gain})"
        return f"ClassK({self.name})"


@known_kwargs
def Linear(gamma: float, *, name: str = "gamma") -> ClassK:
    """The linear class-K function ``alpha(r) = gamma r`` with ``0 < gamma <= 1``.

    Raises:
        ClassKError: if ``gamma`` is not a finite number in ``(0, 1]``.
    """
    name = as_name(name)
    try:
        g = as_real(gamma, name, error=ClassKError)
    except ClassKError as exc:
        if isinstance(gamma, (complex, np.complexfloating)):
            raise
        raise ClassKError(f"{name} must be a number in (0, 1], got {gamma!r}") from exc
    if not np.isfinite(g) or not 0.0 < g <= 1.0:
        raise ClassKError(
            f"{name} = {gamma!r} is outside (0, 1]; a discrete-time CBF needs "
            "alpha(r) = gamma r < r for r > 0 (Remark 2: 0 < gamma <= 1)"
        )
    return ClassK(_Gain(g), name=name, linear_gain=g)


class _Gain:
    """``r -> gain r`` (a module-level callable: picklable, unlike a lambda)."""

    def __init__(self, gain: float) -> None:
        self.gain = gain

    def __call__(self, r: Any) -> Any:
        return self.gain * r


def as_class_k(value: Any, name: str) -> ClassK:
    """Accept a :class:`ClassK`, a number (linear gain) or a callable."""
    if isinstance(value, ClassK):
        return value
    if callable(value):
        return ClassK(value, name=name)
    return Linear(value, name=name)
