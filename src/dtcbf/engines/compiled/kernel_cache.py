"""Compiled code kept between processes: where, and under which key.

The library's generic kernels (the first pass, the SQP, DAQP's entry, the shipped models'
kernels) are ordinary ``cache=True`` Numba functions: Numba keeps them once per machine, in
``__pycache__`` beside the installed sources when that is writable (editable and site-packages
installs) and otherwise in its user-wide cache directory (a read-only install), or in
``NUMBA_CACHE_DIR`` when that is set.

A filter's rows kernel is generated per structure (:mod:`dtcbf.engines.compiled.codegen`), so
it has no source file for Numba to key a cache by. :func:`kernel_module` writes the generated
source, with its C adapter (:mod:`dtcbf.engines.compiled.rows_abi`), to a file named by
:func:`fingerprint` of everything the compiled code computes with -- the generated source, the
code of each function it binds (the library's kernels and the user's functions), and the
values those read from outside themselves (globals, closure variables, defaults: frozen when
compiled) -- and imports it, so that Numba caches the kernel and its adapter beside it: a new
process building a filter of the same structure and the same functions loads them instead of
compiling. A function whose reads cannot be described (an object of an unknown type) has no
fingerprint: its kernel is compiled in memory, as before.

The directory: ``DTCBF_CACHE_DIR`` when set, else ``NUMBA_CACHE_DIR/dtcbf`` when that is set,
else the user cache directory (``$XDG_CACHE_HOME/dtcbf`` or ``~/.cache/dtcbf``). Set
``DTCBF_CACHE_DIR`` to an empty string to keep rows kernels in memory only. Removing the
directory is always safe (the next process compiles again).
"""

from __future__ import annotations

import builtins
import hashlib
import importlib.util
import os
import sys
import tempfile
import types
from pathlib import Path
from typing import Any

import numpy as np

from ..._version import __version__

__all__ = [
    "cache_dir",
    "fingerprint",
    "global_names",
    "is_cached",
    "kernel_key",
    "kernel_module",
    "FORMAT",
]

#: Bumped when the generated files change form (part of every key).
FORMAT = 1


def is_cached(dispatcher: Any) -> bool:
    """Whether Numba's cache, or the shipped folder (:mod:`~dtcbf.engines.compiled.shipped`),
    holds a fresh entry for ``dispatcher`` (their indexes are read; when that cannot be told,
    ``True``: no second process)."""
    from .shipped import cache_of

    try:
        return bool(cache_of(dispatcher).has_entries())
    except Exception:  # noqa: BLE001 - Numba's cache internals: unknown means cached
        return True


def cache_dir() -> Path | None:
    """Where rows kernels are kept (module docstring), or ``None`` for memory only."""
    given = os.environ.get("DTCBF_CACHE_DIR")
    if given is not None:
        return Path(given).expanduser() if given else None
    numba_dir = os.environ.get("NUMBA_CACHE_DIR")
    if numba_dir:
        return Path(numba_dir).expanduser() / "dtcbf"
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "dtcbf"


class _Unknown(Exception):
    """A value :func:`fingerprint` cannot describe."""


def fingerprint(*objects: Any) -> str | None:
    """A hex digest describing ``objects`` by what they compute (module docstring), equal for
    equal code and values in any process; ``None`` when one of them reads a value of a type
    it cannot describe."""
    h = hashlib.sha256()
    try:
        for obj in objects:
            _describe(obj, h, set())
    except (_Unknown, RecursionError):
        return None
    return h.hexdigest()


def _describe(obj: Any, h: Any, seen: set[int]) -> None:
    def put(tag: str, text: str | bytes = "") -> None:
        h.update(tag.encode() + b"\0")
        h.update(text if isinstance(text, bytes) else text.encode())
        h.update(b"\1")

    if obj is None or isinstance(obj, (bool, int, float, complex, str, bytes, np.generic)):
        put(type(obj).__name__, repr(obj))
    elif isinstance(obj, np.ndarray):
        if obj.dtype.hasobject:
            raise _Unknown(obj)
        put("ndarray", f"{obj.dtype.str}{obj.shape}")
        put("data", np.ascontiguousarray(obj).tobytes())
    elif isinstance(obj, (tuple, list)):
        put(type(obj).__name__, str(len(obj)))
        for item in obj:
            _describe(item, h, seen)
    elif isinstance(obj, types.ModuleType):
        put("module", obj.__name__)
    elif isinstance(obj, types.FunctionType):
        _function(obj, h, seen, put)
    elif isinstance(obj, types.CodeType):
        _code(obj, h, seen, put)
    elif hasattr(obj, "py_func") and hasattr(obj, "targetoptions"):  # a Numba dispatcher
        put("dispatcher", repr(sorted(obj.targetoptions.items())))
        _describe(obj.py_func, h, seen)
    elif isinstance(obj, (types.BuiltinFunctionType, np.ufunc, type)):
        put("named", f"{getattr(obj, '__module__', None)}.{obj.__qualname__}")
    else:
        raise _Unknown(obj)


def _function(fn: types.FunctionType, h: Any, seen: set[int], put: Any) -> None:
    put("function", f"{fn.__module__}.{fn.__qualname__}")
    if id(fn) in seen:  # a function reading itself (recursion): named once
        return
    seen.add(id(fn))
    _code(fn.__code__, h, seen, put)
    for name in sorted(global_names(fn.__code__)):
        if name in fn.__globals__:
            put("global", name)
            _describe(fn.__globals__[name], h, seen)
        elif not hasattr(builtins, name):
            put("unbound", name)
    for cell in fn.__closure__ or ():
        try:
            value = cell.cell_contents
        except ValueError:  # an empty cell
            value = None
        _describe(value, h, seen)
    _describe(fn.__defaults__ or (), h, seen)
    _describe(sorted((fn.__kwdefaults__ or {}).items()), h, seen)


def _code(code: types.CodeType, h: Any, seen: set[int], put: Any) -> None:
    put("code", code.co_code)
    put("names", repr((code.co_names, code.co_varnames, code.co_freevars, code.co_cellvars)))
    for const in code.co_consts:
        _describe(const, h, seen)


def global_names(code: types.CodeType) -> set[str]:
    """The names ``code`` and the code nested in it look up (globals, attributes)."""
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= global_names(const)
    return names


def kernel_module(source: str, names: dict[str, Any], key: str) -> types.ModuleType | None:
    """The generated ``source`` as a module imported from the cache directory's file for
    ``key`` (written once, atomically), with ``names`` bound in it; ``None`` when there is no
    writable cache directory (the caller then compiles in memory)."""
    root = cache_dir()
    if root is None:
        return None
    name = f"dtcbf_rows_{key[:32]}"
    path = root / "kernels" / f"{name}.py"
    text = f"# generated by dtcbf {__version__}: a filter's rows kernel (dtcbf.engines.compiled)\n"
    text += source
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if not path.exists() or path.read_text() != text:
            fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
            with os.fdopen(fd, "w") as fh:
                fh.write(text)
            os.replace(tmp, path)  # atomic: another process reads the old file or the new
    except OSError:
        return None
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        return None
    module = importlib.util.module_from_spec(spec)
    module.__dict__.update(names)
    try:
        spec.loader.exec_module(module)
    except OSError:
        return None
    sys.modules.setdefault(name, module)
    return module


def kernel_key(source: str, names: dict[str, Any]) -> str | None:
    """The key of a rows kernel: its source and what each bound name computes."""
    import numba

    return fingerprint(
        FORMAT, __version__, numba.__version__, source, sorted(names.items(), key=lambda t: t[0])
    )
