"""Sending filters, blocks and systems to other processes (process pools, Dask workers).

Everything the library builds pickles: the barrier helpers and linear class-K functions are
module-level callables, and a :class:`~dtcbf.filter.SafetyFilter` pickles without its engine
(the compiled kernels are built or loaded again where it is unpickled). A user's function
pickles when Python can find it by name — a ``def`` at module level; a ``lambda`` or a function
defined inside another does not. :func:`check_picklable` says which part of an object stops it,
before any work is sent.
"""

from __future__ import annotations

import pickle
from typing import Any

from ..errors import ValidationError

__all__ = ["check_picklable"]


def _fails(obj: Any) -> Exception | None:
    try:
        pickle.dumps(obj)
    except Exception as exc:  # noqa: BLE001 - whatever pickle raises for this object
        return exc
    return None


def _children(obj: Any) -> list[tuple[str, Any]]:
    if isinstance(obj, dict):
        return [(f"[{k!r}]", v) for k, v in obj.items()]
    if isinstance(obj, (list, tuple)):
        return [(f"[{i}]", v) for i, v in enumerate(obj)]
    state = getattr(obj, "__getstate__", None)
    try:
        d = state() if callable(state) else None
    except Exception:  # noqa: BLE001 - an object whose state cannot be read: stop here
        d = None
    if not isinstance(d, dict):
        d = getattr(obj, "__dict__", None)
    if not isinstance(d, dict):
        return []
    return [(f".{k}", v) for k, v in d.items()]


def _describe(obj: Any) -> str:
    code = getattr(obj, "__code__", None)
    name = getattr(obj, "__qualname__", None) or type(obj).__name__
    if code is not None:
        return f"{name} ({code.co_filename}:{code.co_firstlineno})"
    return f"{name} (a {type(obj).__name__})"


def check_picklable(obj: Any, name: str = "object") -> None:
    """Raise :class:`ValidationError` naming the part of ``obj`` that cannot be pickled.

    The message gives the attribute path (``filter.blocks[0].barrier.fn``), the function or
    object and where it was defined, and the fix.
    """
    exc = _fails(obj)
    if exc is None:
        return
    path, part, depth = name, obj, 0
    while depth < 12:  # the deepest part that still fails
        for label, child in _children(part):
            if _fails(child) is not None:
                path, part = path + label, child
                break
        else:
            break
        depth += 1
    raise ValidationError(
        f"{path} = {_describe(part)} cannot be pickled ({type(exc).__name__}: {exc}), so "
        f"{name} cannot be sent to other processes; define the function with def at module "
        "level (a lambda or a function defined inside another cannot be pickled), or run "
        "in this process"
    )
