"""What the compiled engine compiles of a filter's parts: the system's step, barriers, class-K
functions and a CLF's functions (its ``V`` of the error from its goal, the rate's squared
error: :class:`~dtcbf.constraints.clf.LyapunovValue`), each as a Numba function with its
runtime data. What a block's rows read of these is its description
(:meth:`~dtcbf.constraints.blocks.ConstraintBlock.emit_rows`), from which
:mod:`dtcbf.engines.compiled.codegen` binds the parts it names.

A user's plain function is compiled by Numba for the argument types of its kind (``_KINDS``)
and checked to return what the engine reads; a shipped type (a linear system, the barrier
helpers, linear gains, the manipulator) has a kernel taking its numbers as data, so filters
that differ only in numbers share one compiled kernel. A function with a string attribute
``dtcbf_host_only`` is not tried: that string is the reason it runs on the host.

What a user's function reads from outside itself is **frozen when it is first compiled**
(:mod:`dtcbf.engines.compiled.freeze` rewrites it from its source): closure variables, globals,
the defaults past its kind's arguments and attribute chains rooted at them (``cfg.ox``,
``self.params.k``) become constants when they are numbers, NumPy arrays (a copy) or tuples of
these. A later change (``cfg.ox = 3.0``) is not seen by the compiled engine: the compiled
function is kept per user function, and the check of a filter's first batch against the host
(:class:`~dtcbf.engines.compiled.evaluator.CompiledEvaluator`) finds a difference only at that
batch -- a filter built after the change then warns and runs on the host; a change after its
first batch goes unseen. A function whose values change must run on the host
(``engine="host"``). What cannot be frozen or compiled (a list, a dict, an object read whole,
a SciPy call) is named, with its fix, in :class:`NotCompilable`'s reason.
"""

from __future__ import annotations

import contextlib
import threading
import types as pytypes
import weakref
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from ...errors import DTCBFError

__all__ = [
    "NotCompilable",
    "Part",
    "cache_info",
    "cache_clear",
    "system_part",
    "barrier_part",
    "alpha_part",
    "state_function_part",
    "KERNEL_CACHE_SIZE",
    "EMPTY",
    "KERNELS",
    "LOCK",
    "first_line",
    "numba_module",
]


class NotCompilable(DTCBFError):
    """A part of the filter cannot run in the compiled engine; ``part`` names it."""

    def __init__(self, part: str, reason: str) -> None:
        super().__init__(f"{part} did not compile with Numba: {reason}")
        self.part = part
        self.reason = reason


@dataclass(frozen=True)
class Part:
    """A compiled function whose last argument is its runtime data ``params`` (``data``), or
    a user's compiled function taking no data (``data=False``: called as the user wrote it)."""

    fn: Any
    params: np.ndarray
    data: bool = True
    # a system's step split into the part without u and the rest (kernels.make_manipulator_step):
    # (prepare(x, k, p, scratch), finish(x, u, k, p, scratch, out), scratch size), or None
    split: tuple[Any, Any, int] | None = None


LOCK = threading.Lock()
_USER: weakref.WeakKeyDictionary[Any, dict[Any, Any]] = weakref.WeakKeyDictionary()
# compiled kernels by structure, most recent last; bounded, so that a long sweep building new
# user functions for every filter does not keep every kernel alive
KERNELS: OrderedDict[tuple[Any, ...], Any] = OrderedDict()
KERNEL_CACHE_SIZE = 256
EMPTY = np.zeros(0)


def cache_info() -> dict[str, int]:
    """How many user functions and row kernels the compiled engine holds compiled."""
    return {"user_functions": len(_USER), "kernels": len(KERNELS)}


def cache_clear() -> None:
    """Drop every compiled kernel (the next solve of each filter compiles again)."""
    with LOCK:
        _USER.clear()
        KERNELS.clear()


def numba_module() -> Any:
    import numba

    return numba


def _describe(fn: Any) -> str:
    name = getattr(fn, "__qualname__", None) or type(fn).__name__
    code = getattr(fn, "__code__", None)
    where = f" ({code.co_filename}:{code.co_firstlineno})" if code is not None else ""
    return f"{name}{where}"


# what a user's function of each kind is compiled for: its argument types, and the number of
# dimensions of the float it must return (0: a real number)
_KINDS = {
    "step": (("vec", "vec", "int"), 1),  # (x, u, k) -> x_next
    "state": (("vec",), 0),  # h(x), V(x)
    "state_time": (("vec", "int"), 0),  # h(x, k): a time-varying barrier
    "time": (("int",), 1),  # x_ref(k): a CLF's reference
    "state_data": (("vec", "vec"), 0),  # V(x - goal) with the goal as data
    "state_time_data": (("vec", "int", "vec"), 0),  # V(x - x_ref(k), k)
    "scalar": (("float",), 0),  # alpha(r)
    "matrix": (("vec",), 2),  # B(q)
    "pair": (("vec", "vec"), 1),  # f(q, qd)
}


def first_line(exc: Exception) -> str:
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0] if lines else ''}"


def _user(fn: Any, kind: str, label: str) -> Any:
    """``fn`` compiled by Numba for arguments of ``kind``, checked to return what the engine
    reads (a float vector for a step, a real number for a barrier); raises NotCompilable.

    A plain function is compiled as :func:`~dtcbf.engines.compiled.freeze.freeze` rewrites it
    (what it reads from outside itself frozen now), once per function and kind; a
    Numba-compiled one as it is. Inside :func:`deferred_checks` the function is returned
    uncompiled and its compilation and check are recorded instead (a rows kernel loaded from
    the cache needs neither)."""
    host_only = getattr(fn, "dtcbf_host_only", None)
    if isinstance(host_only, str):  # a function that says why it runs on the host (Pinocchio)
        raise NotCompilable(label, host_only)
    numba = numba_module()
    from .freeze import JIT_OPTIONS, freeze

    names, _ = _KINDS[kind]
    frozen = None
    plain = isinstance(fn, pytypes.FunctionType)
    if isinstance(fn, numba.core.registry.CPUDispatcher):
        jf = fn
    else:
        if not plain:
            raise NotCompilable(
                label,
                f"{_describe(fn)} is a {type(fn).__name__}, not a plain function (Numba "
                "compiles functions, not bound methods or callable objects)",
            )
        with LOCK:
            entry = _USER.get(fn)
        if entry is not None and kind in entry:
            jf, frozen, checked = entry[kind]
            if checked:
                return jf
        else:
            frozen = freeze(fn, len(names))  # defaults past the kind's arguments frozen too
            jf = numba.njit(**JIT_OPTIONS)(frozen.fn)
            with LOCK:
                _USER.setdefault(fn, {})[kind] = (jf, frozen, False)

    def check() -> None:
        _check(jf, fn, frozen, kind, label)
        if plain:
            with LOCK:
                _USER.setdefault(fn, {})[kind] = (jf, frozen, True)

    pending = getattr(_DEFERRED, "checks", None)
    if pending is not None:
        pending.append(check)
    else:
        check()
    return jf


def _check(jf: Any, fn: Any, frozen: Any, kind: str, label: str) -> None:
    """Compile ``jf`` for ``kind``'s arguments and check what it returns (:func:`_user`)."""
    from .freeze import explain

    t = numba_module().types
    names, ndim = _KINDS[kind]
    sig = tuple({"vec": t.float64[::1], "int": t.int64, "float": t.float64}[a] for a in names)
    sig += _omitted(getattr(jf, "py_func", fn), len(sig), t)  # lambda x, s=scale: ...
    try:
        jf.compile(sig)
        ret = jf.overloads[sig].signature.return_type
    except Exception as exc:  # noqa: BLE001 - any failure of Numba's typing or lowering
        reason = explain(frozen, exc) or first_line(exc)  # the expression and its fix
        raise NotCompilable(label, f"{_describe(fn)}: {reason}") from None
    if ndim == 0:
        ok = isinstance(ret, (t.Float, t.Integer)) and not isinstance(ret, t.Boolean)
    else:
        ok = isinstance(ret, t.Array) and isinstance(ret.dtype, t.Float) and ret.ndim == ndim
    if not ok:
        want = "a real number" if ndim == 0 else f"a {ndim}-d float array"
        raise NotCompilable(
            label, f"{_describe(fn)} returns {ret} under Numba; the compiled engine needs {want}"
        )


_DEFERRED = threading.local()


@contextlib.contextmanager
def deferred_checks() -> Iterator[list[Callable[[], None]]]:
    """Inside the block, :func:`_user` records each function's compilation and check in the
    list yielded instead of doing it (:func:`~dtcbf.engines.compiled.codegen.compile_rows`
    runs them unless the rows kernel loads from the cache)."""
    before = getattr(_DEFERRED, "checks", None)
    checks: list[Callable[[], None]] = []
    _DEFERRED.checks = checks
    try:
        yield checks
    finally:
        _DEFERRED.checks = before


def _omitted(fn: Any, given: int, t: Any) -> tuple[Any, ...]:
    """Numba's types for the parameters of ``fn`` after the ``given`` ones that have defaults
    (a value bound as a default, ``lambda x, s=scale: ...``): compiled as omitted, at their
    default. Nothing when there are none, or when they are not simple positional ones."""
    import inspect

    try:
        params = list(inspect.signature(fn).parameters.values())[given:]
    except (TypeError, ValueError):
        return ()
    kinds = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    if not params or any(p.kind not in kinds or p.default is p.empty for p in params):
        return ()
    return tuple(t.Omitted(p.default) for p in params)


def _adapter(jf: Any, nargs: int) -> Any:
    """A kernel ``(*args, p)`` calling ``jf(*args)``, for the manipulator step, which calls
    its inertia and force with their data ``p`` (a user's functions take none)."""
    numba = numba_module()
    if nargs == 1:

        def a1(x, p):  # type: ignore[no-untyped-def]
            return jf(x)

        return numba.njit(error_model="numpy")(a1)

    def a2(x, y, p):  # type: ignore[no-untyped-def]
        return jf(x, y)

    return numba.njit(error_model="numpy")(a2)


def _adapted(fn: Any, kind: str, nargs: int, label: str) -> Any:
    jf = _user(fn, kind, label)
    key = f"adapter-{kind}"
    with LOCK:
        entry = _USER.get(fn) if isinstance(fn, pytypes.FunctionType) else None
        if entry is not None and key in entry:
            return entry[key]
    out = _adapter(jf, nargs)
    if isinstance(fn, pytypes.FunctionType):
        with LOCK:
            _USER.setdefault(fn, {})[key] = out
    return out


# -- parts of the shipped types ---------------------------------------------------------------


def system_part(system: Any) -> Part:
    """The system's step: a kernel ``(x, u, k, p)``, or the user's ``step(x, u, k)``."""
    from ...models.manipulator import DiscreteManipulator
    from ...systems.discrete import LinearSystem
    from . import kernels

    label = f"the step of system {system.name!r}"
    if type(system) is LinearSystem:
        return Part(
            kernels.linear_step, np.concatenate([system.A.ravel(), system.B.ravel()]),
            split=(kernels.linear_prepare, kernels.linear_finish, system.nx),
        )  # fmt: skip
    if type(system) is DiscreteManipulator:
        if system.policy != "unit":
            raise NotCompilable(
                label, f"the slope policy a = {system.policy!r} is evaluated on the host"
            )
        return _manipulator_part(system, label)
    if not type(system).evaluates_as_given():
        raise NotCompilable(label, f"{type(system).__name__} overrides DiscreteSystem.step")
    return Part(_user(system.step_function, "step", label), EMPTY, data=False)


def _manipulator_part(system: Any, label: str) -> Part:
    from . import kernels

    model = system.model
    given = getattr(model, "kernels", None)
    if given is not None:
        inertia, force, pm = given
    else:
        inertia = _adapted(model.inertia, "matrix", 1, f"the inertia of {model.name!r}")
        force = _adapted(model.generalized_force, "pair", 2, f"the force of {model.name!r}")
        pm = EMPTY
    with LOCK:
        key = ("manipulator", inertia, force)
        fns = KERNELS.get(key)
        if fns is None:
            fns = KERNELS[key] = kernels.make_manipulator_step(inertia, force)
    step, prepare, finish = fns
    return Part(
        step, np.concatenate([[system.T], np.asarray(pm, dtype=float)]),
        split=(prepare, finish, kernels.manipulator_scratch(system.nu)),
    )  # fmt: skip


def barrier_part(barrier: Any) -> Part:
    """The barrier: a helper's kernel ``(x, p)``, the user's ``h(x)``, or a CLF's ``-V`` (a
    :class:`~dtcbf.constraints.clf.LyapunovValue`: the barrier of a HighOrderCLF)."""
    from ...constraints.barriers import Barrier
    from ...constraints.clf import LyapunovValue
    from . import kernels

    label = f"barrier {getattr(barrier, 'name', '?')!r}"
    if not isinstance(barrier, Barrier):
        raise NotCompilable(label, f"{_describe(barrier)} is not a dtcbf.Barrier")
    if type(barrier).__call__ is not Barrier.__call__ or type(barrier).batch is not Barrier.batch:
        raise NotCompilable(label, f"{type(barrier).__name__} overrides Barrier's evaluation")
    spec = barrier.kernel
    if spec is not None:
        name, params = spec
        return Part(getattr(kernels, name), np.asarray(params, dtype=float))
    if isinstance(barrier.fn, LyapunovValue):
        return clf_part(barrier.fn)
    kind = "state_time" if barrier.time_varying else "state"
    return Part(_user(barrier.fn, kind, label), EMPTY, data=False)


def state_function_part(fn: Any) -> tuple[Part, bool]:
    """A function of the state a block's rows read (``em.state``): a barrier or a CLF's value
    (:class:`~dtcbf.constraints.clf.LyapunovValue`), and whether it takes the time step."""
    from ...constraints.barriers import Barrier
    from ...constraints.clf import LyapunovValue

    if isinstance(fn, Barrier):
        return barrier_part(fn), bool(fn.time_varying)
    if isinstance(fn, LyapunovValue):
        return clf_part(fn), fn.timed
    raise NotCompilable(
        f"the function {_describe(fn)}", "the compiled engine reads a Barrier or a CLF's value"
    )


def clf_part(value: Any) -> Part:
    """A CLF's :class:`~dtcbf.constraints.clf.LyapunovValue` compiled: ``(x, [k,] p)`` with
    its fixed goal as the data ``p``; ``V`` and the reference compiled by :func:`_user`, the
    wrapper made once per ``(V, reference)`` and kind."""
    clf = value.clf
    owner = "HighOrderCLF" if value.negate else "CLF"
    tv, ref, shift = clf.time_varying and not value.norm, clf.reference, clf.goal is not None
    goal = np.array(clf.goal, dtype=float) if shift else EMPTY
    key = ("clf", value.negate, value.norm, tv, shift, ref)
    with LOCK:
        cache = _USER.get(clf.V) if isinstance(clf.V, pytypes.FunctionType) else None
        made = None if cache is None else cache.get(key)
    if made is not None:
        return Part(made, goal)
    V = None if value.norm else _user(clf.V, "state_time" if tv else "state",
                                      f"the Lyapunov function of {owner} {clf.name!r}")  # fmt: skip
    R = None if ref is None else _user(ref, "time", f"the goal of {owner} {clf.name!r}")
    fn = _clf_wrapper(V, R, tv=tv, shift=shift, negate=value.negate)
    kind = "state_time_data" if value.timed else "state_data"
    jf = _user(numba_module().njit(error_model="numpy", boundscheck=True)(fn), kind,
               f"the Lyapunov function of {owner} {clf.name!r}")  # fmt: skip
    if isinstance(clf.V, pytypes.FunctionType):
        with LOCK:
            _USER.setdefault(clf.V, {})[key] = jf
    return Part(jf, goal)


def _clf_wrapper(V: Any, R: Any, *, tv: bool, shift: bool, negate: bool) -> Any:
    """``(x, [k,] p) -> s V(x - x_ref(k), [k])`` (``s = -1`` with ``negate``), or, with no
    ``V``, ``||x - x_ref(k)||^2`` summed entry by entry; ``p`` is the fixed goal."""
    s = -1.0 if negate else 1.0
    if V is None:
        if R is not None:

            def norm_ref(x, k, p):  # type: ignore[no-untyped-def]
                r = R(k)
                acc = 0.0
                for q in range(x.shape[0]):
                    acc += (x[q] - r[q]) * (x[q] - r[q])
                return acc

            return norm_ref

        def norm_goal(x, p):  # type: ignore[no-untyped-def]
            acc = 0.0
            for q in range(x.shape[0]):
                e = x[q] - p[q] if shift else x[q]
                acc += e * e
            return acc

        return norm_goal
    if R is not None:

        def v_ref(x, k, p):  # type: ignore[no-untyped-def]
            return s * V(x - R(k), k) if tv else s * V(x - R(k))

        return v_ref

    def v_goal_time(x, k, p):  # type: ignore[no-untyped-def]
        e = x - p if shift else x
        return s * V(e, k)

    def v_goal(x, p):  # type: ignore[no-untyped-def]
        return s * V(x - p) if shift else s * V(x)

    return v_goal_time if tv else v_goal


def alpha_part(alpha: Any, label: str) -> Part:
    """The class-K function: ``(r, p)`` with a linear gain as data, or the user's ``alpha(r)``."""
    from . import kernels

    if alpha.linear_gain is not None:
        return Part(kernels.linear_alpha, np.array([alpha.linear_gain]))
    return Part(_user(alpha.fn, "scalar", label), EMPTY, data=False)
