"""The error hierarchy of dtcbf.

Every error raised on purpose by the library derives from :class:`DTCBFError`. Errors about
bad input also derive from the matching builtin (``ValueError``, ``TypeError``), so callers may
catch either the library's class or the builtin one.
"""

from __future__ import annotations

import difflib
import functools
import inspect
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

F = TypeVar("F", bound=Callable[..., Any])

__all__ = [
    "DTCBFError",
    "ValidationError",
    "ShapeError",
    "ClassKError",
    "RelativeDegreeError",
    "InfeasibleError",
    "SolverError",
    "ConfigError",
    "ArgumentError",
    "known_kwargs",
]


class DTCBFError(Exception):
    """Base class of every error raised by dtcbf."""


class ValidationError(DTCBFError, ValueError):
    """An argument has a bad value (NaN, wrong sign, inconsistent bounds, ...)."""


class ShapeError(ValidationError):
    """An array argument has the wrong shape."""


class ClassKError(ValidationError):
    """A class-K function or gain violates the discrete-time requirement alpha(r) < r."""


class ConfigError(ValidationError):
    """An experiment or CLI configuration is invalid."""


class RelativeDegreeError(ValidationError):
    """The declared relative degree of a barrier does not match the system.

    Attributes:
        declared: the relative degree the CBF was built with.
        detected: the relative degree found by rolling the system forward (``None`` when the
            input did not appear within the searched horizon).
        barrier: name of the barrier.
    """

    def __init__(self, message: str, *, declared: int, detected: int | None, barrier: str):
        super().__init__(message)
        self.declared = declared
        self.detected = detected
        self.barrier = barrier


class InfeasibleError(DTCBFError):
    """A safety-filter step has no input satisfying every hard constraint.

    Raised only under the ``"raise"`` infeasibility policy. ``result`` is the full
    :class:`dtcbf.FilterResult` of the step, with its diagnosis.
    """

    def __init__(self, message: str, result: Any = None):
        super().__init__(message)
        self.result = result


class ArgumentError(DTCBFError, TypeError):
    """A call passed an unknown keyword argument."""


def known_kwargs(fn: F) -> F:
    """Reject unknown keyword arguments with a message that suggests the intended one."""
    sig = inspect.signature(fn)
    kinds = (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    names = [p.name for p in sig.parameters.values() if p.kind in kinds and p.name != "self"]
    accepted = frozenset(names)
    label = fn.__qualname__.replace(".__init__", "")

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        for key in kwargs:
            if key not in accepted:
                lower = {n.lower(): n for n in names}
                close = difflib.get_close_matches(key.lower(), list(lower), n=1)
                hint = f"; did you mean {lower[close[0]]!r}?" if close else "."
                raise ArgumentError(
                    f"{label}() got an unknown keyword argument {key!r}{hint} "
                    f"Accepted: {', '.join(names)}"
                )
        return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


class SolverError(DTCBFError):
    """A numerical solver failed for a reason other than infeasibility."""


def as_vector(
    value: Any, name: str, size: int | None = None, *, allow_inf: bool = False
) -> np.ndarray:
    """Convert ``value`` to a float vector, checking its size and finiteness.

    Raises:
        ShapeError: if the array is not one-dimensional of length ``size``.
        ValidationError: if it holds NaN (or inf, unless ``allow_inf``).
    """
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"{name} must be an array of numbers, got {value!r}") from exc
    if arr.ndim == 0 and size is not None:
        arr = np.full(size, float(arr))
    if arr.ndim != 1 or (size is not None and arr.shape[0] != size):
        expected = f"({size},)" if size is not None else "a 1-D array"
        raise ShapeError(f"{name} has shape {arr.shape}, expected {expected}")
    bad = np.isnan(arr) if allow_inf else ~np.isfinite(arr)
    if bad.any():
        idx = int(np.flatnonzero(bad)[0])
        raise ValidationError(
            f"{name}[{idx}] is {arr[idx]}; {name} must be finite"
            + ("" if allow_inf else " (no NaN or inf)")
        )
    return arr


def as_matrix(value: Any, name: str, shape: tuple[int | None, int | None]) -> np.ndarray:
    """Convert ``value`` to a finite float matrix of the given shape (``None`` = any)."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"{name} must be a matrix of numbers, got {value!r}") from exc
    if arr.ndim == 1 and shape[1] == 1:
        arr = arr.reshape(-1, 1)
    ok = arr.ndim == 2 and all(s is None or s == a for s, a in zip(shape, arr.shape))
    if not ok:
        want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"
        raise ShapeError(f"{name} has shape {arr.shape}, expected {want}")
    if not np.isfinite(arr).all():
        raise ValidationError(f"{name} holds NaN or inf; it must be finite")
    return arr
