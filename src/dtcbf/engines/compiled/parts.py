"""What the compiled engine compiles of a filter's parts: the system's step, barriers, class-K
functions and a CLF's functions, each as a Numba function with its runtime data.

A user's plain function is compiled by Numba for the argument types of its kind (``_KINDS``)
and checked to return what the engine reads; a shipped type (a linear system, the barrier
helpers, linear gains, the manipulator) has a kernel taking its numbers as data, so filters
that differ only in numbers share one compiled kernel. A function with a string attribute
``dtcbf_host_only`` is not tried: that string is the reason it runs on the host.

Numba freezes the globals and closure variables a user's function reads when it compiles it:
a function that reads a global which later changes must run on the host (``engine="host"``).
"""

from __future__ import annotations

import threading
import types as pytypes
import weakref
from collections import OrderedDict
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
    "function_part",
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
_USER: weakref.WeakKeyDictionary[Any, dict[str, Any]] = weakref.WeakKeyDictionary()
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
    "scalar": (("float",), 0),  # alpha(r)
    "matrix": (("vec",), 2),  # B(q)
    "pair": (("vec", "vec"), 1),  # f(q, qd)
}


def first_line(exc: Exception) -> str:
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0] if lines else ''}"


def _user(fn: Any, kind: str, label: str) -> Any:
    """``fn`` compiled by Numba for arguments of ``kind``, checked to return what the engine
    reads (a float vector for a step, a real number for a barrier); raises NotCompilable."""
    host_only = getattr(fn, "dtcbf_host_only", None)
    if isinstance(host_only, str):  # a function that says why it runs on the host (Pinocchio)
        raise NotCompilable(label, host_only)
    numba = numba_module()
    if isinstance(fn, numba.core.registry.CPUDispatcher):
        jf = fn
    else:
        if not isinstance(fn, pytypes.FunctionType):
            raise NotCompilable(
                label,
                f"{_describe(fn)} is a {type(fn).__name__}, not a plain function (Numba "
                "compiles functions, not bound methods or callable objects)",
            )
        with LOCK:
            entry = _USER.get(fn)
        if entry is not None and kind in entry:
            return entry[kind]
        # bounds checked: a user's index past the state raises (and the host names it)
        jf = numba.njit(error_model="numpy", boundscheck=True)(fn)
    t = numba.types
    names, ndim = _KINDS[kind]
    sig = tuple({"vec": t.float64[::1], "int": t.int64, "float": t.float64}[a] for a in names)
    sig += _omitted(getattr(jf, "py_func", fn), len(sig), t)  # lambda x, s=scale: ...
    try:
        jf.compile(sig)
        ret = jf.overloads[sig].signature.return_type
    except Exception as exc:  # noqa: BLE001 - any failure of Numba's typing or lowering
        raise NotCompilable(label, f"{_describe(fn)}: {first_line(exc)}") from None
    if ndim == 0:
        ok = isinstance(ret, (t.Float, t.Integer)) and not isinstance(ret, t.Boolean)
    else:
        ok = isinstance(ret, t.Array) and isinstance(ret.dtype, t.Float) and ret.ndim == ndim
    if not ok:
        want = "a real number" if ndim == 0 else f"a {ndim}-d float array"
        raise NotCompilable(
            label, f"{_describe(fn)} returns {ret} under Numba; the compiled engine needs {want}"
        )
    if isinstance(fn, pytypes.FunctionType):
        with LOCK:
            _USER.setdefault(fn, {})[kind] = jf
    return jf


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
    from ...systems.discrete import DiscreteSystem, LinearSystem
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
    if (
        type(system).step is not DiscreteSystem.step
        or type(system)._batch is not DiscreteSystem._batch
    ):
        raise NotCompilable(label, f"{type(system).__name__} overrides DiscreteSystem.step")
    return Part(_user(system._step, "step", label), EMPTY, data=False)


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
    """The barrier: a helper's kernel ``(x, p)``, or the user's ``h(x)``."""
    from ...constraints.barriers import Barrier
    from ...constraints.clf import _Negated
    from . import kernels

    label = f"barrier {barrier.name!r}"
    if type(barrier).__call__ is not Barrier.__call__ or type(barrier).batch is not Barrier.batch:
        raise NotCompilable(label, f"{type(barrier).__name__} overrides Barrier's evaluation")
    spec = getattr(barrier, "_kernel", None)
    if spec is not None:
        name, params = spec
        return Part(getattr(kernels, name), np.asarray(params, dtype=float))
    if isinstance(barrier.fn, _Negated):  # a HighOrderCLF's -V
        return Part(_negated_clf(barrier.fn.clf), EMPTY, data=False)
    kind = "state_time" if barrier.time_varying else "state"
    return Part(_user(barrier.fn, kind, label), EMPTY, data=False)


def _negated_clf(clf: Any) -> Any:
    """``-V(x - x_ref(k), k)`` compiled: the barrier of a :class:`~dtcbf.constraints.clf.HighOrderCLF`
    from its CLF's ``V`` and goal (a function of ``(x, k)`` when either reads the time)."""
    numba = numba_module()
    fn: Any
    label = f"the Lyapunov function of HighOrderCLF {clf.name!r}"
    V = _user(clf.V, "state_time" if clf.time_varying else "state", label)
    tv = clf.time_varying
    if clf.reference is not None:
        ref = _user(clf.reference, "time", f"the goal of HighOrderCLF {clf.name!r}")

        def h_ref(x, k):  # type: ignore[no-untyped-def]
            return -V(x - ref(k), k) if tv else -V(x - ref(k))

        fn = h_ref
    else:
        goal = np.zeros(0) if clf.goal is None else np.array(clf.goal, dtype=float)
        shift = clf.goal is not None

        def h_goal(x, k):  # type: ignore[no-untyped-def]
            e = x - goal if shift else x
            return -V(e, k) if tv else -V(e)

        def h_state(x):  # type: ignore[no-untyped-def]
            return -V(x - goal) if shift else -V(x)

        fn = h_goal if tv else h_state
    return _user(numba.njit(error_model="numpy", boundscheck=True)(fn), "state_time"
                 if (tv or clf.reference is not None) else "state", label)  # fmt: skip


def alpha_part(alpha: Any, label: str) -> Part:
    """The class-K function: ``(r, p)`` with a linear gain as data, or the user's ``alpha(r)``."""
    from . import kernels

    if alpha.linear_gain is not None:
        return Part(kernels.linear_alpha, np.array([alpha.linear_gain]))
    return Part(_user(alpha.fn, "scalar", label), EMPTY, data=False)


def function_part(fn: Any, label: str, kind: str = "state") -> Part:
    """A user's function (a CLF's ``V`` of the state, of the state and time; its reference
    ``x_ref(k)``), compiled for ``kind``."""
    return Part(_user(fn, kind, label), EMPTY, data=False)


# -- code generation --------------------------------------------------------------------------
