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
    "as_flag",
    "as_name",
    "call_user",
    "EngineWarning",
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


class EngineWarning(UserWarning):
    """A filter runs on the host engine because part of it does not compile (the message
    names the part); ``engine="host"`` chooses the host engine without the warning."""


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


def call_user(
    fn: Callable[..., Any],
    args: tuple[Any, ...],
    failed: Callable[..., DTCBFError],
    *context: Any,
) -> Any:
    """``fn(*args)`` for a function the user gave (a step, a barrier, a CLF, a nominal law).

    Any ``Exception`` it raises becomes ``failed(exc, *context)`` — a :class:`DTCBFError`
    naming the function — raised from it (the user's exception stays as the cause). A
    :class:`DTCBFError` raised inside passes through unchanged, and ``KeyboardInterrupt`` /
    ``SystemExit`` are never caught.
    """
    try:
        return fn(*args)
    except DTCBFError:
        raise
    except Exception as exc:  # noqa: BLE001 - whatever the user's function raises
        from ._interrupts import reraise_interrupt

        reraise_interrupt(exc)  # an interrupt in its chain is the interrupt
        raise failed(exc, *context) from exc


class SolverError(DTCBFError):
    """A numerical solver failed for a reason other than infeasibility."""


def short_repr(value: Any, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters (a long array stays readable in a message)."""
    try:
        text = repr(value)
    except Exception:  # noqa: BLE001 - a broken __repr__ must not hide the real error
        text = f"<{type(value).__name__} object>"
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def is_float_array(value: Any) -> bool:
    """Whether ``value`` is a float64 array: real numbers, nothing to convert or check."""
    return isinstance(value, np.ndarray) and value.dtype == np.float64


class NotReal(Exception):
    """Internal: ``value`` cannot be read as real numbers; ``reason`` says why."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def float_array(value: Any, *, strings: bool = True) -> np.ndarray:
    """``np.asarray(value, dtype=float)`` without its silent conversions.

    NumPy casts complex numbers to their real part (with only a warning) and ``None`` to NaN;
    both are refused here, and so are strings when ``strings`` is false (a function that
    returns ``"1.5"`` is broken even though the text reads as a number).

    Raises:
        NotReal: with ``reason`` one of ``"complex"``, ``"string"``, ``"none"``, ``"masked"``,
            ``"overflow"`` (an integer beyond the float range), ``"other"``.
    """
    if isinstance(value, np.ndarray):  # the common cases first: they are on hot paths
        if type(value) is not np.ndarray and isinstance(value, np.ma.MaskedArray):
            raise NotReal("masked")  # np.asarray would drop the mask silently
        if value.dtype == np.float64:
            return value
        if value.dtype.kind in "iub":
            return value.astype(float)
    elif isinstance(value, (float, int, np.floating, np.integer)):
        try:
            return np.asarray(value, dtype=float)
        except OverflowError as exc:  # a Python int beyond the float range (10**400)
            raise NotReal("overflow") from exc
    try:
        arr = np.asarray(value)
    except OverflowError as exc:
        raise NotReal("overflow") from exc
    except (TypeError, ValueError) as exc:  # ragged nesting, odd objects
        raise NotReal("other") from exc
    kind = arr.dtype.kind
    if kind == "c":
        raise NotReal("complex")
    if kind in "US" and not strings:
        raise NotReal("string")
    if kind == "O":
        items = list(arr.flat)
        if any(v is None for v in items):
            raise NotReal("none")
        if any(isinstance(v, (str, bytes)) for v in items) and not strings:
            raise NotReal("string")
        if any(np.iscomplexobj(v) for v in items):
            raise NotReal("complex")
    try:
        return arr.astype(float)
    except OverflowError as exc:
        raise NotReal("overflow") from exc
    except (TypeError, ValueError) as exc:
        raise NotReal("other") from exc


_COMPLEX_FIX = "imaginary parts are never dropped silently: pass np.real(...) if they are zero"
_OVERFLOW = "a number too large for a float (beyond +-1.8e308)"


def real_array(value: Any, name: str, *, what: str = "an array of numbers") -> np.ndarray:
    """``value`` (an argument called ``name``) as a float array, refusing complex values.

    Raises:
        ValidationError: if ``value`` holds complex values, ``None`` or anything that is not a
            number. Nothing else is checked (shape and finiteness are the caller's).
    """
    try:
        return float_array(value)
    except NotReal as exc:
        if exc.reason == "complex":
            raise ValidationError(
                f"{name} holds complex values ({short_repr(value)}); {name} must be real "
                f"({_COMPLEX_FIX})"
            ) from None
        if exc.reason == "masked":
            raise ValidationError(
                f"{name} is a masked array ({short_repr(value)}); pass {name}.filled(value) or a "
                "plain array (masks are never dropped silently)"
            ) from None
        if exc.reason == "overflow":
            raise ValidationError(
                f"{name} = {short_repr(value)} holds {_OVERFLOW}; {name} must be {what}"
            ) from exc.__cause__
        raise ValidationError(f"{name} must be {what}, got {short_repr(value)}") from exc.__cause__


def returned_array(value: Any, source: str, expected: str) -> np.ndarray:
    """What a user's function ``source`` returned, as a float array.

    Args:
        value: the returned object.
        source: the function, as messages name it (e.g. ``"plant.step"``, ``"barrier 'h'"``).
        expected: what the function must return (e.g. ``"the next state as a vector of
            nx = 2 real numbers"``).

    Raises:
        ValidationError: if ``value`` is a string, ``None``, holds complex values or anything
            else that is not real numbers. Shape and finiteness are the caller's to check.
    """
    try:
        return float_array(value, strings=False)
    except NotReal as exc:
        what = {
            "complex": "complex values",
            "string": "a string",
            "none": "None" if value is None else "None entries",
            "masked": "a masked array",
            "overflow": _OVERFLOW,
        }.get(exc.reason, f"a {type(value).__name__}, not numbers")
        fix = f" ({_COMPLEX_FIX})" if exc.reason == "complex" else ""
        raise ValidationError(
            f"{source} returned {what}: {short_repr(value)}; it must return {expected}{fix}"
        ) from exc.__cause__


def as_real(value: Any, name: str, *, error: type[ValidationError] | None = None) -> float:
    """``float(value)`` for a numeric argument ``name``, refusing complex numbers.

    Raises:
        ValidationError (or ``error``): if ``value`` is not a real number (finiteness and range
            are the caller's to check).
    """
    cls = error or ValidationError
    if isinstance(value, (complex, np.complexfloating)) or (
        isinstance(value, np.ndarray) and value.dtype.kind == "c"
    ):
        raise cls(
            f"{name} = {short_repr(value)} is complex; {name} must be a real number ({_COMPLEX_FIX})"
        )
    if value is None or isinstance(value, (bytes, bytearray)):
        raise cls(f"{name} must be a number, got {short_repr(value)}")
    if isinstance(value, np.ma.MaskedArray):
        raise cls(
            f"{name} is a masked array ({short_repr(value)}); pass {name}.filled(value) or a plain "
            "number"
        )
    try:
        arr = np.asarray(value)
        if arr.ndim != 0:
            raise TypeError("not a scalar")
        return float(arr) if arr.dtype.kind in "fiub" else float(value)
    except OverflowError as exc:
        raise cls(
            f"{name} = {short_repr(value)} is {_OVERFLOW}; {name} must be a finite number"
        ) from exc
    except (TypeError, ValueError) as exc:
        raise cls(f"{name} must be a number, got {short_repr(value)}") from exc


def as_flag(value: Any, name: str) -> bool:
    """A boolean argument ``name``: ``True``/``False``, a NumPy bool or the integers 0 and 1.

    Anything else (an array, a string such as ``"False"``, ``None``, ``2``) is refused rather
    than read by its truth value.

    Raises:
        ValidationError: naming ``name`` and the value.
    """
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)) and value in (0, 1):
        return bool(value)
    raise ValidationError(
        f"{name} = {short_repr(value)} ({type(value).__name__}); {name} must be True or False"
    )


def as_priority(value: Any, name: str = "priority") -> int:
    """A priority argument: an integer (a NumPy integer too; not a bool, not a float).

    Raises:
        ValidationError: naming ``name``, the value and the fix.
    """
    if isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)):
        return int(value)
    raise ValidationError(
        f"{name} = {short_repr(value)} ({type(value).__name__}); {name} must be an integer "
        "(higher: kept longer when rows conflict; the default is 0), e.g. priority=1"
    )


def as_name(value: Any, name: str = "name", *, default: str | None = None) -> str:
    """A label argument ``name``: a ``str`` (``None`` or ``""`` give ``default`` when one is set).

    Raises:
        ValidationError: if ``value`` is not a string (an array, a list, a number, ...).
    """
    if default is not None and (value is None or (isinstance(value, str) and value == "")):
        return default
    if not isinstance(value, str):
        raise ValidationError(
            f"{name} = {short_repr(value)} ({type(value).__name__}); {name} must be a str, "
            f"e.g. {name}='h1'"
        )
    return str(value)


def as_items(value: Any) -> list[Any] | None:
    """The entries of a sequence-like ``value`` as a list, or ``None`` if it is not one
    (a string, bytes, a number, a 0-d array, a mapping, an object that cannot be iterated)."""
    if isinstance(value, (str, bytes, bytearray, dict)):
        return None
    if not (hasattr(value, "__len__") or hasattr(value, "__iter__")):
        return None
    if isinstance(value, np.ndarray) and value.ndim == 0:
        return None
    try:
        return list(value)
    except Exception:  # noqa: BLE001 - a broken __iter__ / __len__ is "not a sequence"
        return None


def as_vector(
    value: Any, name: str, size: int | None = None, *, allow_inf: bool = False
) -> np.ndarray:
    """Convert ``value`` to a float vector, checking its size and finiteness.

    Raises:
        ShapeError: if the array is not one-dimensional of length ``size``.
        ValidationError: if it holds NaN (or inf, unless ``allow_inf``), complex values,
            ``None`` or anything that is not a number.
    """
    arr = real_array(value, name)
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
    arr = real_array(value, name, what="a matrix of numbers")
    if arr.ndim == 1 and shape[1] == 1:
        arr = arr.reshape(-1, 1)
    ok = arr.ndim == 2 and all(s is None or s == a for s, a in zip(shape, arr.shape))
    if not ok:
        want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"
        raise ShapeError(f"{name} has shape {arr.shape}, expected {want}")
    if not np.isfinite(arr).all():
        raise ValidationError(f"{name} holds NaN or inf; it must be finite")
    return arr
