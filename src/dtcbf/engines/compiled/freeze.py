"""What a user's function reads from outside itself, frozen so that Numba compiles it.

Numba freezes the global and closure numbers and arrays a function reads but cannot type a
settings object: ``lambda x: (x[0] - cfg.ox) ** 2 - cfg.r ** 2`` does not compile as it is.
:func:`freeze` rewrites the function from its source: what it reads from outside itself --
closure variables, globals, the defaults past the arguments its caller passes, and attribute
chains rooted at them (``cfg.ox``, ``self.params.k``, ``settings.obstacle.centre``) of any
object -- is **read once, when it is frozen**, and becomes a constant of a new function with
the user's name, file and lines (Numba's messages point to the user's code). A later change of
``cfg.ox`` is not seen. Frozen: numbers, strings, ``None``, enum members, NumPy arrays of
numbers (a copy) and tuples of these. Left as they are: modules and what Numba knows (NumPy's,
``math``'s, builtins, ``@numba.njit`` functions); a plain function it calls is frozen and
compiled the same way; ``np.clip`` runs as ``np.minimum(np.maximum(a, lo), hi)`` on scalars
(Numba 0.68's takes arrays only). Lists, dicts, sets, methods and objects read whole are named
with their fix in :attr:`Frozen.problems`, which :func:`explain` reports first; else it names
the expression Numba's error points to. A function without source (typed at the REPL, made by
``exec``), or whose source no longer matches its code, is compiled as it is.
"""

from __future__ import annotations
import __future__

import ast
import builtins
import contextlib
import copy
import enum
import functools
import hashlib
import linecache
import math
import os
import re
import types as pytypes
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ...errors import ArgumentError, ValidationError

__all__ = ["Frozen", "freeze", "frozen_inputs", "explain", "JIT_OPTIONS"]

#: how the compiled engine compiles a user's function (and the helpers it calls): a user's
#: index past the state raises (and the host engine names it)
JIT_OPTIONS: dict[str, Any] = {"error_model": "numpy", "boundscheck": True}

_HOST = "or use engine='host'"
_FUTURE = sum(getattr(__future__, f).compiler_flag for f in __future__.all_feature_names)


@dataclass(frozen=True, eq=False)
class Frozen:
    """A user's function made ready for Numba by :func:`freeze`: ``fn`` to compile (the
    rewritten function, or the user's when ``note`` says why not); ``values`` frozen, by
    expression (``{"cfg.ox": 2.0}``; a helper it calls as ``"helper"`` -- its place and a hash
    of its source -- and the helper's values as ``"helper: cfg.r"``); ``problems``: what could
    not be frozen, each naming the expression and the fix; ``names``: the new global names ->
    the expressions they replace; ``nodes``: ``(file, rewritten tree)`` of it and its helpers."""

    fn: Any
    values: dict[str, Any]
    problems: tuple[str, ...] = ()
    names: dict[str, str] = field(default_factory=dict)
    note: str = ""
    nodes: tuple[tuple[str, ast.AST], ...] = ()


def freeze(fn: Any, nargs: int | None = None) -> Frozen:
    """``fn`` rewritten with what it reads from outside itself frozen (module docstring).

    Args:
        fn: a plain Python function (``def`` or ``lambda``).
        nargs: how many positional arguments its caller passes; the parameters after those
            that have a default are frozen at it. Default: its parameters without a default.
    """
    if not isinstance(fn, pytypes.FunctionType):
        raise ArgumentError(f"fn = {fn!r} is a {type(fn).__name__}; freeze takes a function")
    required = fn.__code__.co_argcount - len(fn.__defaults__ or ())
    if nargs is not None and (isinstance(nargs, bool) or not isinstance(nargs, int) or nargs < 0):
        raise ValidationError(f"nargs = {nargs!r}; give the number of positional arguments (>= 0)")
    n = required if nargs is None else max(nargs, required)  # a required one is never frozen
    try:
        return _freeze(fn, n, frozenset())
    except Exception as exc:  # noqa: BLE001 - a rewrite that fails compiles the function as it is
        return Frozen(fn, _native_values(fn), note=f"rewrite failed: {type(exc).__name__}: {exc}")


def frozen_inputs(fn: Any, nargs: int | None = None) -> dict[str, object]:
    """What :func:`freeze` freezes of ``fn`` now: expression -> value, sorted, deterministic
    for the same code and values (with the source, a key for a cache of compiled kernels). For
    a function compiled as it is (no source) or a Numba-compiled one (its ``py_func``): the
    global and closure values Numba itself freezes, by name."""
    py = getattr(fn, "py_func", None)
    if isinstance(py, pytypes.FunctionType):
        return _native_values(py)
    return dict(freeze(fn, nargs).values)


def _freeze(fn: pytypes.FunctionType, nargs: int, active: frozenset[Any]) -> Frozen:
    node, note = _source(fn)
    if node is None:
        return Frozen(fn, _native_values(fn), note=note)
    if any(isinstance(n, (ast.Global, ast.Nonlocal)) for n in ast.walk(node)):
        return Frozen(fn, _native_values(fn), note="it declares a global or nonlocal name")
    node = copy.deepcopy(node)  # the parsed file is shared: rewrite a copy
    code = fn.__code__
    positional = node.args.posonlyargs + node.args.args
    given = fn.__defaults__ or ()
    defaults = dict(zip(code.co_varnames[code.co_argcount - len(given) : code.co_argcount], given))
    frozen_args = {a.arg: defaults[a.arg] for a in positional[nargs:] if a.arg in defaults}
    frozen_args.update(fn.__kwdefaults__ or {})  # the keyword-only ones with a default
    body: list[ast.stmt] = (
        node.body if isinstance(node, ast.FunctionDef) else [ast.Return(value=node.body)]
    )
    stored = _assigned(body)
    kept = {a.arg for a in [*positional[:nargs], *node.args.kwonlyargs, node.args.vararg,
                            node.args.kwarg] if a is not None}  # fmt: skip
    local = stored | (kept - set(frozen_args))
    rw = _Rewrite(fn, local, frozen_args, active)
    body = [rw.visit(s) for s in body]
    for name in sorted(set(frozen_args) & stored):  # a frozen argument the function reassigns
        body.insert(0, ast.Assign(targets=[ast.Name(name, ast.Store())],
                                  value=rw.frozen(ast.Name(name, ast.Load()), frozen_args[name], name)))  # fmt: skip
    new, tree = _build(fn, node, body, nargs, rw.globals)
    nodes = ((code.co_filename, tree), *rw.nodes)
    values = dict(sorted(rw.values.items()))
    return Frozen(new, values, tuple(rw.problems), rw.names, "", nodes)


def _build(
    fn: pytypes.FunctionType, node: Any, body: list[Any], nargs: int, names: dict[str, Any]
) -> tuple[Any, ast.FunctionDef]:
    """The rewritten function ``def <name>(<its first nargs parameters>, *args, <keyword-only
    ones without default>, **kw): body`` and its tree, compiled with the user's file and lines
    and run in a namespace of the frozen and kept values only (no decorator, default or
    annotation of the user's is evaluated)."""
    code = fn.__code__
    args = copy.copy(node.args)
    positional = args.posonlyargs + args.args
    n_only = len(args.posonlyargs)
    args.posonlyargs, args.args = positional[:nargs][:n_only], positional[n_only:nargs]
    kwonly = [a for a, d in zip(args.kwonlyargs, args.kw_defaults) if d is None]
    args.kwonlyargs, args.kw_defaults, args.defaults = kwonly, [None] * len(kwonly), []
    for a in filter(None, [*args.posonlyargs, *args.args, *kwonly, args.vararg, args.kwarg]):
        a.annotation = None
    fdef = ast.parse("def f():\n    pass").body[0]  # every field of this Python's FunctionDef
    assert isinstance(fdef, ast.FunctionDef)
    fdef.name, fdef.args, fdef.body, fdef.returns = code.co_name, args, body, None
    ast.copy_location(fdef, node)
    fdef.lineno = code.co_firstlineno
    module = ast.fix_missing_locations(ast.Module(body=[fdef], type_ignores=[]))
    compiled = compile(module, code.co_filename, "exec", code.co_flags & _FUTURE, True)
    g = fn.__globals__
    namespace = {"__builtins__": g.get("__builtins__", builtins), "__name__": fn.__module__}
    namespace.update(names)
    exec(compiled, namespace)  # noqa: S102 - defines the function only
    new = namespace[code.co_name]
    new.__qualname__, new.__doc__, new.__module__ = fn.__qualname__, fn.__doc__, fn.__module__
    tail = len(fn.__defaults__ or ()) - (code.co_argcount - nargs)
    new.__defaults__ = tuple(fn.__defaults__[:tail]) if fn.__defaults__ and tail > 0 else None
    return new, fdef


# -- finding the function's source ------------------------------------------------------------


@functools.lru_cache(maxsize=32)
def _parse(filename: str, text: str) -> tuple[dict[int, list[Any]], list[ast.stmt]] | None:
    """A source file's functions and lambdas by their first line (a decorator's for a
    decorated function, as in its code), and its top-level imports (:func:`_imported`)."""
    try:
        tree = ast.parse(text, filename)
    except (SyntaxError, ValueError):
        return None
    index: dict[int, list[Any]] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Lambda):
            index.setdefault(node.lineno, []).append(node)
        elif isinstance(node, ast.FunctionDef):
            for line in {node.lineno, *(d.lineno for d in node.decorator_list)}:
                index.setdefault(line, []).append(node)
    return index, _imported(tree)


def _source(fn: pytypes.FunctionType) -> tuple[Any, str]:
    """The ``ast.FunctionDef`` or ``ast.Lambda`` of ``fn`` in its file, checked to compile to
    ``fn``'s code (of several lambdas on one line, the one that does), or ``None`` and why."""
    code = fn.__code__
    lines = linecache.getlines(code.co_filename, fn.__globals__)
    if not lines:
        return None, f"its source ({code.co_filename}) is not available"
    parsed = _parse(code.co_filename, "".join(lines))
    if parsed is None:
        return None, f"its file {code.co_filename} does not parse"
    index, imports = parsed
    want, kind = _shape(code), ast.Lambda if code.co_name == "<lambda>" else ast.FunctionDef
    for node in index.get(code.co_firstlineno, ()):
        if not isinstance(node, kind) or getattr(node, "name", code.co_name) != code.co_name:
            continue
        if _shape(_compiled_alone(node, code, imports)) == want:
            return node, ""
    return None, f"its source in {code.co_filename} does not match its code (edited since?)"


def _imported(tree: ast.Module) -> list[ast.stmt]:
    """``import name`` for each name the module binds by an import at its top level (Python
    compiles ``np.f(x)`` differently when ``np`` is imported)."""
    names: set[str] = set()
    stack: list[ast.AST] = list(tree.body)
    while stack:
        n = stack.pop()
        if isinstance(n, (ast.Import, ast.ImportFrom)):
            names.update((a.asname or a.name).split(".")[0] for a in n.names if a.name != "*")
        elif not isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef, ast.expr)):
            stack.extend(ast.iter_child_nodes(n))  # if / try / with at the top level
    return [ast.Import(names=[ast.alias(name=n)]) for n in sorted(names)]


def _compiled_alone(
    node: Any, code: pytypes.CodeType, imports: list[ast.stmt]
) -> pytypes.CodeType | None:
    """``node`` compiled (not run) inside a function whose parameters are ``code``'s free
    variables, in a module importing what the user's does (so that it compiles as it did in the
    user's scope); its code object."""
    outer = ast.parse(f"def _outer({', '.join(code.co_freevars)}):\n    pass").body[0]
    assert isinstance(outer, ast.FunctionDef)
    inner = copy.copy(node)
    if isinstance(inner, ast.FunctionDef):  # renamed: its own name stays what it was (global)
        inner.decorator_list, inner.name = [], "_dtcbf_candidate"
    outer.body = [inner if isinstance(inner, ast.FunctionDef) else ast.Return(value=inner)]
    ast.copy_location(outer, node)
    module = ast.fix_missing_locations(ast.Module(body=[*imports, outer], type_ignores=[]))
    try:
        top = compile(module, code.co_filename, "exec", code.co_flags & _FUTURE, True)
    except (SyntaxError, ValueError, TypeError):
        return None
    for c in (c for o in top.co_consts if isinstance(o, pytypes.CodeType) for c in o.co_consts):
        if isinstance(c, pytypes.CodeType) and c.co_name in {code.co_name, "_dtcbf_candidate"}:
            return c
    return None


def _shape(code: pytypes.CodeType | None) -> Any:
    """What must agree between two code objects of the same function: instructions, names and
    constants, not line numbers."""
    if code is None:
        return None
    consts = tuple(
        _shape(c) if isinstance(c, pytypes.CodeType) else (type(c).__name__, repr(c))
        for c in code.co_consts
    )
    return (code.co_code, code.co_names, code.co_varnames, code.co_freevars, code.co_cellvars,
            code.co_argcount, code.co_posonlyargcount, code.co_kwonlyargcount, consts)  # fmt: skip


def _assigned(body: list[Any]) -> set[str]:
    """Every name ``body`` binds anywhere (nested functions and comprehensions included): never
    frozen, even where a nested scope would read an outer one."""
    out: set[str] = set()
    for n in (n for stmt in body for n in ast.walk(stmt)):
        if isinstance(n, ast.Name) and not isinstance(n.ctx, ast.Load):
            out.add(n.id)
        elif isinstance(n, (ast.arg, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out.add(n.arg if isinstance(n, ast.arg) else n.name)
        elif isinstance(n, ast.alias):
            out.add((n.asname or n.name).split(".")[0])
        elif isinstance(n, ast.ExceptHandler) and n.name:
            out.add(n.name)
    return out


# -- what can be frozen -----------------------------------------------------------------------


def _frozen_value(v: Any) -> tuple[bool, Any]:
    """``(True, the value to freeze)`` for what Numba takes as a constant, else ``(False, _)``."""
    if v is None or isinstance(v, (bool, str, np.bool_, np.number, float, complex, enum.Enum)):
        return True, v
    if isinstance(v, int):
        return -(2**63) <= v < 2**64, v
    if isinstance(v, np.ndarray):
        return v.dtype.kind in "biufc", np.array(v, order="C", copy=True)
    if isinstance(v, tuple):
        items = [_frozen_value(i) for i in v]
        if not all(ok for ok, _ in items):
            return False, None
        values = [i for _, i in items]
        return True, (type(v)(*values) if hasattr(type(v), "_fields") else tuple(values))
    return False, None


def _not_frozen(v: Any, expr: str) -> tuple[str, str] | None:
    """``(what it is, the fix)`` for a value that cannot be frozen; ``None`` for a module, a
    function, a type or what Numba's typing knows, left for Numba to resolve."""
    if isinstance(v, (pytypes.ModuleType, type, pytypes.FunctionType, np.ufunc)):
        return None
    if isinstance(v, (pytypes.BuiltinFunctionType, pytypes.BuiltinMethodType)):
        owner = getattr(v, "__self__", None)
        if owner is None or isinstance(owner, pytypes.ModuleType):
            return None
    if getattr(v, "py_func", None) is not None or (callable(v) and _numba_knows(v)):
        return None  # a Numba-compiled function, NumPy's functions
    table: list[tuple[Any, str, str]] = [
        (list, "a list", "make it a tuple or a NumPy array"),
        ((set, frozenset), "a set", "make it a tuple or a NumPy array"),
        (dict, "a dict", "put its numbers in an object's attributes (a dataclass, a "
         "SimpleNamespace), a tuple or a NumPy array"),
        (np.ndarray, f"an array of dtype {getattr(v, 'dtype', '?')}", "give it a numeric dtype"),
        (tuple, "a tuple of other things than numbers, arrays and tuples",
         "make its items numbers, NumPy arrays or tuples of these"),
        (int, "an integer too large for 64 bits", "make it a float"),
        ((pytypes.MethodType, pytypes.BuiltinMethodType), "a bound method",
         "make it a plain function taking what it reads as arguments"),
    ]  # fmt: skip
    for types, what, fix in table:
        if isinstance(v, types):
            return what, fix
    if callable(v):
        return f"a callable {type(v).__name__}", "make it a plain function (def or lambda)"
    return f"a {type(v).__name__}", f"read the numbers it holds where they are used ({expr}.x)"


@functools.lru_cache(maxsize=1)
def _numba_clip() -> Any:
    """``np.clip`` for scalars and arrays (Numba 0.68's takes arrays only): what it runs as."""
    import numba
    from numba.extending import overload

    def clip(a, a_min, a_max):  # type: ignore[no-untyped-def]
        return np.clip(a, a_min, a_max)

    @overload(clip)  # the parameters as clip's (Numba compares their names and annotations)
    def _clip(a, a_min, a_max):  # type: ignore[no-untyped-def]
        if isinstance(a, numba.types.Number):
            return lambda a, a_min, a_max: np.minimum(np.maximum(a, a_min), a_max)
        return lambda a, a_min, a_max: np.clip(a, a_min, a_max)

    return numba.njit(**JIT_OPTIONS)(lambda a, a_min, a_max: clip(a, a_min, a_max))


def _numba_knows(fn: Any) -> bool:
    """Whether Numba's typing resolves ``fn`` (NumPy's functions and ``register_jitable``
    ones do; a user's plain function does not)."""
    from numba.core.registry import cpu_target

    ctx = cpu_target.typing_context
    try:
        ctx.refresh()
        ctx.resolve_value_type(fn)
    except Exception:  # noqa: BLE001 - Numba raises ValueError or TypingError
        return False
    return True


def _native_values(fn: pytypes.FunctionType) -> dict[str, object]:
    """The global and closure values of ``fn`` that Numba freezes when it compiles it as it is."""
    from .kernel_cache import global_names

    scope = {n: fn.__globals__[n] for n in global_names(fn.__code__) if n in fn.__globals__}
    for name, cell in zip(fn.__code__.co_freevars, fn.__closure__ or ()):
        with contextlib.suppress(ValueError):  # not assigned yet
            scope[name] = cell.cell_contents
    frozen = {n: _frozen_value(scope[n]) for n in sorted(scope)}
    return {n: value for n, (ok, value) in frozen.items() if ok}


# -- the rewrite ------------------------------------------------------------------------------


class _Rewrite(ast.NodeTransformer):
    """Replaces each name or attribute chain the function reads from outside itself by a new
    global holding its value (see the module docstring); collects what it cannot freeze."""

    def __init__(self, fn: Any, local: set[str], args: dict[str, Any], active: frozenset[Any]):
        self.fn, self.local, self.args = fn, local, args
        self.active = active | {fn.__code__}
        self.closure = dict(zip(fn.__code__.co_freevars, fn.__closure__ or ()))
        self.globals: dict[str, Any] = {}  # the new function's namespace
        self.values: dict[str, Any] = {}
        self.names: dict[str, str] = {}
        self.problems: list[str] = []
        self.nodes: list[tuple[str, ast.AST]] = []
        self._fresh: dict[str, str] = {}  # expression -> its new name
        self._taken = set(fn.__code__.co_varnames) | set(fn.__code__.co_names) | local

    def visit_Name(self, node: ast.Name) -> Any:
        return self._chain([node]) if isinstance(node.ctx, ast.Load) else node

    def visit_Attribute(self, node: ast.Attribute) -> Any:
        chain: list[Any] = [node]
        while isinstance(chain[-1], ast.Attribute):
            chain.append(chain[-1].value)
        if not (isinstance(node.ctx, ast.Load) and isinstance(chain[-1], ast.Name)):
            return self.generic_visit(node)
        return self._chain(chain[::-1])

    def _lookup(self, name: str) -> tuple[str, Any] | None:
        if name in self.local:
            return None
        if name in self.args:
            return "default argument", self.args[name]
        if name in self.closure:
            try:
                return "closure variable", self.closure[name].cell_contents
            except ValueError:
                self.problems.append(
                    f"{name} (a closure variable) is unassigned: assign it, {_HOST}"
                )
                return None
        if name in self.fn.__globals__:
            return "global", self.fn.__globals__[name]
        return None  # a builtin, or undefined: left as it is

    def _chain(self, nodes: list[Any]) -> Any:
        """``nodes``: a name then the attributes read of it (``cfg``, ``cfg.ox``)."""
        root = nodes[0].id
        found = self._lookup(root)
        if found is None:
            return nodes[-1]
        where, value = found
        values = [value]
        for node in nodes[1:]:
            try:
                values.append(getattr(values[-1], node.attr))
            except Exception as exc:  # noqa: BLE001 - whatever the attribute's getter raises
                text = f"{ast.unparse(node)} cannot be read ({type(exc).__name__}: {exc})"
                self.problems.append(f"{text}: correct it, {_HOST}")
                return self._keep(root, value, nodes[-1])
        modules = [isinstance(v, pytypes.ModuleType) for v in values]
        if all(modules):
            return self._keep(root, value, nodes[-1])
        first = modules.index(False)  # np.linalg.norm: 2; cfg.ox: 0
        for i in range(len(nodes) - 1, first - 1, -1):  # the longest chain with a frozen value
            ok, frozen = _frozen_value(values[i])
            if ok:
                return self._replace(nodes, i, self.frozen(nodes[i], frozen))
        target, last = values[-1], len(nodes) - 1
        if target is np.clip:
            return self._replace(nodes, last, self._name(nodes[last], "np.clip", _numba_clip()))
        if isinstance(target, pytypes.FunctionType) and not _numba_knows(target):
            helper = self._helper(target, nodes[last])
            if helper is not None:
                return self._replace(nodes, last, helper)
        expr = ast.unparse(nodes[-1])
        bad = None if first == last > 0 else _not_frozen(target, expr)  # a module's: Numba's
        if bad is not None:
            owner = f"attribute of a {type(values[-2]).__name__} object" if last else where
            self.problems.append(f"{expr} ({bad[0]} {owner}) cannot be frozen: {bad[1]}, {_HOST}")
        if last == first or bad is not None:  # a module's function, or the user's name
            return self._keep(root, value, nodes[-1])
        return self._replace(nodes, last, self._name(nodes[last], expr, target))

    def _keep(self, root: str, value: Any, top: Any) -> Any:
        self.globals[root] = value
        return top

    @staticmethod
    def _replace(nodes: list[Any], i: int, new: Any) -> Any:
        if i + 1 < len(nodes):
            nodes[i + 1].value = new
            return nodes[-1]
        return new

    def _name(self, node: Any, expr: str, value: Any) -> ast.Name:
        """A new global name for ``expr`` holding ``value``, located at ``node``."""
        name = self._fresh.get(expr)
        if name is None:
            base = "_frozen_" + re.sub(r"\W+", "_", expr).strip("_")
            name, n = base, 1
            while name in self._taken:
                name, n = f"{base}_{n}", n + 1
            self._taken.add(name)
            self._fresh[expr] = name
            self.globals[name] = value
            self.names[name] = expr
        return ast.copy_location(ast.Name(name, ast.Load()), node)

    def frozen(self, node: Any, value: Any, expr: str | None = None) -> ast.Name:
        expr = ast.unparse(node) if expr is None else expr
        self.values[expr] = value
        return self._name(node, expr, value)

    def _helper(self, fn: pytypes.FunctionType, node: Any) -> ast.Name | None:
        """A plain function the user's calls, frozen and compiled the same way; ``None`` for one
        being frozen already (recursion), left to Numba."""
        if fn.__code__ in self.active:
            self.problems.append(f"{ast.unparse(node)} is recursive: make it @numba.njit, {_HOST}")
            return None
        import numba

        expr = ast.unparse(node)
        sub = _freeze(fn, fn.__code__.co_argcount, self.active)
        code = fn.__code__
        where = f"{fn.__qualname__} ({os.path.basename(code.co_filename)}:{code.co_firstlineno})"
        digest = hashlib.sha256(ast.dump(sub.nodes[0][1]).encode() if sub.nodes else code.co_code)
        self.values[expr] = f"function {where}, source sha256 {digest.hexdigest()[:16]}"
        self.values.update((f"{expr}: {k}", v) for k, v in sub.values.items())
        self.problems.extend(f"in {where}: {p}" for p in sub.problems)
        self.names.update(sub.names)
        self.nodes.extend(sub.nodes)
        return self._name(node, expr, numba.njit(**JIT_OPTIONS)(sub.fn))


# -- explaining a failed compilation ----------------------------------------------------------

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_FILE = re.compile(r'File "([^"]+)", line (\d+)')
_UNKNOWN = re.compile(r"Unknown attribute '(\w+)' of type (.+)")
_UNTYPED = re.compile(r"Untyped global name '(\w+)'(?::\s*(.*))?")
_NO_IMPL = re.compile(r"No implementation of function Function\(<[^>]*?'?([\w.]+)'?(?: at \w+)?>\)")
_MODULE = re.compile(r"Module\(<module '([\w.]+)'")
_CLASS = re.compile(r"<class '([\w.]+)'>")
_SUPPORTED = "write it with math / NumPy functions Numba supports"


def explain(frozen: Frozen | None, exc: BaseException) -> str | None:
    """One line naming what in the user's code did not compile and the fix: the first problem
    :func:`freeze` found, else the expression Numba's error points to; ``None`` when the error
    says neither (the caller then shows its first line)."""
    if frozen is not None and frozen.problems:
        more = len(frozen.problems) - 1
        return frozen.problems[0] + (f" (and {more} more)" if more else "")
    lines = [s.strip() for s in _ANSI.sub("", str(exc)).splitlines()]
    start = next((i + 1 for i, s in enumerate(lines) if s.startswith("Failed in ")), None)
    reason = "" if start is None else next((s for s in lines[start:] if s), "")  # Numba's only
    try:
        text = _explained(reason, lines, _location(frozen, lines)) if reason else ""
    except Exception:  # noqa: BLE001 - an explanation must never hide the error it explains
        return None
    names = frozen.names if frozen is not None else {}
    for name in sorted(names, key=len, reverse=True):  # _frozen_a_1 before _frozen_a
        text = text.replace(name, names[name])
    return text or None


def _location(frozen: Frozen | None, lines: list[str]) -> tuple[str, int, Any] | None:
    """Where Numba's error points in the user's code: ``(file, line, rewritten function)``."""
    files = {os.path.abspath(f): n for f, n in (frozen.nodes if frozen is not None else ())}
    found = None
    for m in filter(None, map(_FILE.search, lines)):
        path, line = os.path.abspath(m[1]), int(m[2])
        if path in files:
            return path, line, files[path]
        if found is None and f"{os.sep}numba{os.sep}" not in path:
            found = (path, line, None)
    return found


def _explained(reason: str, lines: list[str], where: tuple[str, int, Any] | None) -> str:
    m = _UNKNOWN.match(reason)
    if m is not None:
        expr = _expression(where, lambda n: isinstance(n, ast.Attribute) and n.attr == m[1])
        module = _MODULE.match(m[2])
        what = f"{module[1]}.{m[1]}" if module else f"attribute {m[1]!r} of {m[2]}"
        math_has = module is not None and module[1] != "math" and hasattr(math, m[1])
        if expr is not None:
            alt = f"use math.{m[1]}" if math_has else _SUPPORTED
            return f"{expr} is not supported by Numba (no {what} there): {alt}, {_HOST}"
    m = _UNTYPED.match(reason)
    if m is not None:
        expr = _expression(where, lambda n: isinstance(n, ast.Name) and n.id == m[1])
        cls = _CLASS.search(m[2] or "")
        what = f"a {cls[1]}" if cls is not None else (m[2] or "a value")
        return f"{expr or m[1]} ({what}) is not supported by Numba: {_SUPPORTED}, or a @numba.njit function, {_HOST}"  # fmt: skip
    m = _NO_IMPL.match(reason)
    if m is not None:
        name = m[1].rsplit(".", 1)[-1]
        expr = _expression(
            where, lambda n: isinstance(n, ast.Call) and ast.unparse(n.func).split(".")[-1] == name
        )
        sig = next((s[4:] for s in lines if s.startswith(">>> ")), "")
        if expr is not None:
            return f"{expr} is not supported by Numba for the arguments {sig}: {_SUPPORTED}, {_HOST}"  # fmt: skip
    if where is None:
        return reason
    path, line = where[0], where[1]
    source = linecache.getline(path, line).strip()
    return f"{reason} (at {os.path.basename(path)}:{line}: {source})" if source else reason


def _expression(where: tuple[str, int, Any] | None, match: Any) -> str | None:
    """The source of the first node of the rewritten function at Numba's line that ``match``
    accepts (the call when it is a call's function)."""
    if where is None or where[2] is None:
        return None
    _, line, tree = where
    parents = {id(c): p for p in ast.walk(tree) for c in ast.iter_child_nodes(p)}
    for n in ast.walk(tree):
        if getattr(n, "lineno", None) == line and match(n):
            parent = parents.get(id(n))
            if isinstance(parent, ast.Call) and parent.func is n:
                n = parent
            return ast.unparse(n)
    return None
