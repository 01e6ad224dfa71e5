"""Compiled code that ships with dtcbf: the generic kernels built ahead of time.

Numba compiles the library's generic kernels (the decision numerics, DAQP's entry, the first
pass, the SQP, the batched step, the shipped models' kernels) on first use -- 25-45 s on a
2-core machine -- and keeps them in its cache. This module lets a fresh install skip that:
the folder ``shipped/`` beside it holds those kernels, and the rows kernels of the paper's
experiments' filters, compiled for the baseline x86-64 CPU (``NUMBA_CPU_NAME=generic``: SSE2
only, so they run on every x86-64 machine) by ``python tools/ship_kernels.py``.

Every cached kernel of the library uses :class:`ShippedCache`, Numba's own per-function cache
with one more place to look: when Numba's cache on this machine has no entry, the shipped
entry for the same signature and the same function (Numba's key: the bytecode, the closure,
the source file's hash) is loaded. It is used only where it was built for: the same Numba
version (Numba's index), the same Python (the file names), the same target triple (the key),
and -- for the library's kernels, whose code links functions of other files, which Numba's
per-file check does not see -- the same sources of every module in the kernels' import
closure (``manifest.json``). Anywhere else nothing shipped is used and Numba compiles as
before. New compilations are saved to Numba's cache as always, never to the shipped folder.

The shipped kernels are machine code for the baseline CPU; Numba's code for the host CPU
would use AVX where it has it. The kernels compute the same results on both (Numba emits no
fused multiply-adds and the vector math calls the same libm without ``fastmath``), and the
bench measured no difference in their speed (the filters' dimensions are small).
"""

from __future__ import annotations

import ast
import functools
import hashlib
import json
import os
import shutil
import sys
import weakref
from pathlib import Path
from typing import Any

import numba
from numba.core.caching import FunctionCache, IndexDataCacheFile
from numba.core.ccallback import CFunc
from numba.core.dispatcher import Dispatcher

from .symbols import unique_ids

__all__ = ["FOLDER", "ShippedCache", "cfunc", "export", "manifest", "ship", "ship_module"]

#: Where the shipped kernels are (``numba/<module>/`` and ``manifest.json``).
FOLDER = Path(__file__).resolve().parent / "shipped"
#: The CPU they are compiled for: the part of Numba's key that names the machine.
PORTABLE_CPU = ("generic", "")
#: Modules whose kernels are keyed by their own fingerprint (generated rows kernels).
FINGERPRINTED = "dtcbf_rows_"

unique_ids()  # before this process compiles anything the cache could hand to another

# every live one (weakly: the kernels of evicted rows kernels go with them)
_ATTACHED: weakref.WeakSet[ShippedCache] = weakref.WeakSet()


class ShippedCache(FunctionCache):
    """Numba's cache of one function, falling back to the shipped entry on a miss (module
    docstring)."""

    def __init__(self, py_func: Any) -> None:
        super().__init__(py_func)
        self.module = py_func.__module__
        self._cache_file = _Index(self._cache_path, self._impl.filename_base, self._stamp())
        _ATTACHED.add(self)

    def _stamp(self) -> Any:
        return self._impl.locator.get_source_stamp()

    def _load_overload(self, sig: Any, target_context: Any) -> Any:
        data = super()._load_overload(sig, target_context)
        if data is not None or not self._enabled:
            return data
        shipped = self._shipped_file()
        if shipped is None:
            return None
        codegen = target_context.codegen()
        key = self._index_key(sig, codegen)
        data = shipped.load((key[0], _portable(codegen), key[2]))
        if data is not None:
            data = self._impl.rebuild(target_context, data)
        return data

    def has_entries(self) -> bool:
        """Whether Numba's cache or the shipped folder holds a fresh entry for the function."""
        if self._cache_file.entries():
            return True
        shipped = self._shipped_file()
        return shipped is not None and bool(shipped.entries())

    def _shipped_file(self) -> _Index | None:
        if _disabled() or (not self.module.startswith(FINGERPRINTED) and manifest() is None):
            return None
        folder = FOLDER / "numba" / self.module
        if not folder.is_dir():
            return None
        return _Index(str(folder), self._impl.filename_base, self._stamp())

    def export(self, root: Path) -> int:
        """Copy this function's entries from Numba's cache to ``root``'s layout of the shipped
        folder: the number of data files copied."""
        index = self._cache_file.index_path()
        overloads = self._cache_file.entries()
        if not overloads:
            return 0
        folder = root / "numba" / self.module
        folder.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(index, folder / index.name)
        for name in set(overloads.values()):
            shutil.copyfile(index.parent / name, folder / name)
        return len(set(overloads.values()))


class _Index(IndexDataCacheFile):
    """Numba's index and data files of one function, with the two reads used here named."""

    def entries(self) -> dict[Any, str]:
        """The fresh entries (key -> data file); empty when stale or absent."""
        return dict(self._load_index())

    def index_path(self) -> Path:
        return Path(self._index_path)


def _portable(codegen: Any) -> tuple[str, str, str]:
    return (codegen.magic_tuple()[0], *PORTABLE_CPU)


def cache_of(compiled: Any) -> Any:
    """The cache of a Numba dispatcher or ``CFunc`` (Numba keeps it private: read here only)."""
    return compiled._cache


def _give_cache(compiled: Any, py_func: Any) -> Any:
    compiled._cache = ShippedCache(py_func)  # what enable_caching() does, with ours
    return compiled


def ship(dispatcher: Any) -> Any:
    """Give a ``cache=True`` Numba dispatcher the shipped fallback (before it compiles);
    returned for use as a decorator's last step."""
    if isinstance(cache_of(dispatcher), FunctionCache):
        _give_cache(dispatcher, dispatcher.py_func)
    return dispatcher


def ship_module(namespace: dict[str, Any]) -> None:
    """:func:`ship` every cached dispatcher a module defines (called at the end of a kernel
    module with its ``globals()``)."""
    name = namespace["__name__"]
    for value in list(namespace.values()):
        if isinstance(value, Dispatcher) and value.py_func.__module__ == name:
            ship(value)


def cfunc(signature: Any, fn: Any, cache: bool = True, **options: Any) -> Any:
    """``numba.cfunc(signature, cache=cache, **options)(fn)`` with the shipped fallback."""
    if not cache:
        return numba.cfunc(signature, **options)(fn)
    from numba.core import sigutils

    res = _give_cache(CFunc(fn, sigutils.normalize_signature(signature), {}, options), fn)
    res.compile()
    return res


# ----------------------------------------------------------------------------- the manifest


def _closure_files() -> list[Path]:
    """The library's source files the shipped kernels' code comes from: every module that
    defines one, and the package modules those import, transitively (parsed, not imported)."""
    package = Path(__file__).resolve().parents[2]  # src/dtcbf
    todo = sorted(
        {c.module for c in _ATTACHED if c.module.startswith("dtcbf.")}
        | {"dtcbf.numerics", "dtcbf.solvers.sqp_compiled", "dtcbf.solvers.daqp_native",
           "dtcbf.engines.compiled.first_pass", "dtcbf.engines.compiled.kernels"}
    )  # fmt: skip
    seen: dict[str, Path] = {}
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        path = _module_file(package, mod)
        if path is None:
            continue
        seen[mod] = path
        todo.extend(_imports(path, mod, path.name == "__init__.py"))
    return sorted(seen.values())


def _module_file(package: Path, mod: str) -> Path | None:
    parts = mod.split(".")[1:]
    base = package.joinpath(*parts)
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def _imports(path: Path, mod: str, is_package: bool) -> list[str]:
    here = mod.split(".") if is_package else mod.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            names = [f"{target}.{a.name}" for a in node.names]
            out += [m for m in [target, *names] if m.startswith("dtcbf")]
        elif isinstance(node, ast.Import):
            out += [a.name for a in node.names if a.name.startswith("dtcbf")]
    return out


def _sources_hash(files: list[str]) -> str:
    package = Path(__file__).resolve().parents[2]
    h = hashlib.sha256()
    for rel in files:
        h.update(rel.encode() + b"\0" + (package / rel).read_bytes() + b"\1")
    return h.hexdigest()


def _target() -> dict[str, str]:
    import llvmlite.binding as ll

    return {
        "numba": numba.__version__,
        "python": f"{sys.version_info[0]}.{sys.version_info[1]}",
        "triple": ll.get_process_triple(),
    }


def _disabled() -> bool:
    return bool(os.environ.get("DTCBF_NO_SHIPPED"))


@functools.lru_cache(maxsize=1)
def manifest() -> dict[str, Any] | None:
    """The shipped folder's manifest when its kernels apply here (module docstring): built
    for this Numba, this Python and this target, from the sources installed now; else
    ``None`` (``DTCBF_NO_SHIPPED=1`` forces ``None``)."""
    if _disabled():
        return None
    try:
        data = json.loads((FOLDER / "manifest.json").read_text())
        ok = data["target"] == _target() and data["sources_hash"] == _sources_hash(data["sources"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return data if ok else None


def export(root: Path) -> dict[str, Any]:
    """Write the shipped folder's content to ``root`` from this process's Numba cache (run by
    ``tools/ship_kernels.py`` in a process compiled for the baseline CPU, after the kernels
    and the experiments' filters have been compiled): its manifest."""
    from numba.core.registry import cpu_target

    if cpu_target.target_context.codegen().magic_tuple()[1:] != PORTABLE_CPU:
        raise RuntimeError("export needs NUMBA_CPU_NAME=generic (tools/ship_kernels.py)")
    package = Path(__file__).resolve().parents[2]
    files = [str(p.relative_to(package)) for p in _closure_files()]
    copied = sum(c.export(root) for c in list(_ATTACHED))
    data = {
        "target": _target(),
        "sources": files,
        "sources_hash": _sources_hash(files),
        "data_files": copied,
    }
    (root / "manifest.json").write_text(json.dumps(data, indent=1) + "\n")
    return data
