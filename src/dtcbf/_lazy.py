"""Lazy re-exports (PEP 562) declared once, by the import statements themselves.

A package lists what it re-exports as ordinary imports under ``if TYPE_CHECKING:`` -- type
checkers and readers see them as written -- and ends with::

    __getattr__, __dir__ = lazy_exports(__name__, __file__)

The first look-up of a name reads that block (its AST), imports the defining module and keeps
the value; ``__all__`` is the block's names in order. ``import dtcbf`` stays light (the command
line installs its interrupt handler before NumPy, SciPy and Numba load), one list says what is
public, and no subpackage's ``__init__`` imports its modules eagerly (no import cycles).
"""

from __future__ import annotations

import ast
import importlib
import sys
from collections.abc import Callable
from typing import Any

__all__ = ["lazy_exports"]


def _declared(package: str, init_file: str) -> dict[str, tuple[str, str]]:
    """``{public name: (absolute module, name in it)}`` from the ``if TYPE_CHECKING:`` block."""
    with open(init_file, encoding="utf-8") as f:
        tree = ast.parse(f.read(), init_file)
    table: dict[str, tuple[str, str]] = {}
    for node in tree.body:
        if not (isinstance(node, ast.If) and isinstance(node.test, ast.Name)):
            continue
        if node.test.id != "TYPE_CHECKING":
            continue
        for imp in node.body:
            if isinstance(imp, ast.ImportFrom) and imp.level > 0:
                base = package.rsplit(".", imp.level - 1)[0] if imp.level > 1 else package
                module = f"{base}.{imp.module}" if imp.module else base
                for alias in imp.names:
                    table[alias.asname or alias.name] = (module, alias.name)
    return table


def lazy_exports(
    package: str, init_file: str, extra: tuple[str, ...] = ()
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """The module ``__getattr__`` and ``__dir__`` of ``package`` (module docstring); ``extra``
    names (defined in the package itself, such as ``__version__``) lead ``__all__``."""
    cache: dict[str, dict[str, tuple[str, str]]] = {}

    def table() -> dict[str, tuple[str, str]]:
        if not cache:
            cache["t"] = _declared(package, init_file)
        return cache["t"]

    def __getattr__(name: str) -> Any:
        if name == "__all__":
            return [*extra, *table()]
        where = table().get(name)
        if where is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(where[0]), where[1])
        setattr(sys.modules[package], name, value)
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(table()))

    return __getattr__, __dir__
