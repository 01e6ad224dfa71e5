"""The compiled engine: every row of the per-step problem in one Numba kernel per filter.

The kernel is generated from the filter's structure -- the system's step, each block's
barrier, class-K functions, CLF and adaptive gain chains -- and evaluates, for a batch of
candidates ``Z (B, nz)``, the rollout by the system's own ``step`` and every row, in one call.
All numbers (matrices, limits, gains, betas, rates) are runtime data of the kernel (the array
``P``), so filters that differ only in numbers share one compiled kernel: a sweep over gains or
bounds compiles once per structure.

What compiles:

* a :class:`~dtcbf.systems.DiscreteSystem` whose ``step`` is a plain function Numba accepts
  (``math`` and NumPy code usually is); :class:`~dtcbf.systems.LinearSystem`; a
  :class:`~dtcbf.models.manipulator.DiscreteManipulator` with ``a = "unit"`` whose model gives
  kernels (``ElbowArm3``) or plain functions;
* barriers built from plain functions and the helpers (``half_space``, ``upper_limit``,
  ``lower_limit``, ``box``, ``joint_limits``); class-K functions (linear gains as data);
  :class:`~dtcbf.cbf.HighOrderCBF`, :class:`~dtcbf.adaptive.AdaptiveCBF`, :class:`~dtcbf.clf.CLF`.

When a part does not compile, :func:`compile_rows` raises :class:`NotCompilable` naming it, and
the filter falls back to the host engine with one :class:`~dtcbf.errors.EngineWarning`. A
function with a string attribute ``dtcbf_host_only`` is not tried: that string is the reason
(the functions of :func:`dtcbf.models.pinocchio_model` and :mod:`dtcbf.cartesian` call
Pinocchio's C++ library and carry it).

Numba freezes the globals and closure variables a user's function reads when it compiles it:
a function that reads a global which later changes must run on the host (``engine="host"``).
"""

from __future__ import annotations

import threading
import types as pytypes
import warnings
import weakref
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._interrupts import interrupts, reraise_interrupt
from .blocks import ConstraintBlock
from .errors import DTCBFError, EngineWarning
from .evaluate import HostEvaluator
from .problem import StepContext

__all__ = [
    "NotCompilable",
    "RowsKernel",
    "CompiledEvaluator",
    "compile_rows",
    "cache_info",
    "cache_clear",
]


class NotCompilable(DTCBFError):
    """A part of the filter cannot run in the compiled engine; ``part`` names it."""

    def __init__(self, part: str, reason: str) -> None:
        super().__init__(f"{part} did not compile with Numba: {reason}")
        self.part = part
        self.reason = reason


@dataclass(frozen=True)
class _Part:
    """A compiled function whose last argument is its runtime data ``params`` (``data``), or
    a user's compiled function taking no data (``data=False``: called as the user wrote it)."""

    fn: Any
    params: np.ndarray
    data: bool = True
    # a system's step split into the part without u and the rest (kernels.make_manipulator_step):
    # (prepare(x, k, p, scratch), finish(x, u, k, p, scratch, out), scratch size), or None
    split: tuple[Any, Any, int] | None = None


_LOCK = threading.Lock()
_USER: weakref.WeakKeyDictionary[Any, dict[str, Any]] = weakref.WeakKeyDictionary()
# compiled kernels by structure, most recent last; bounded, so that a long sweep building new
# user functions for every filter does not keep every kernel alive
_KERNELS: OrderedDict[tuple[Any, ...], Any] = OrderedDict()
KERNEL_CACHE_SIZE = 256
_EMPTY = np.zeros(0)


def cache_info() -> dict[str, int]:
    """How many user functions and row kernels the compiled engine holds compiled."""
    return {"user_functions": len(_USER), "kernels": len(_KERNELS)}


def cache_clear() -> None:
    """Drop every compiled kernel (the next solve of each filter compiles again)."""
    with _LOCK:
        _USER.clear()
        _KERNELS.clear()


def _numba() -> Any:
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


def _first_line(exc: Exception) -> str:
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0] if lines else ''}"


def _user(fn: Any, kind: str, label: str) -> Any:
    """``fn`` compiled by Numba for arguments of ``kind``, checked to return what the engine
    reads (a float vector for a step, a real number for a barrier); raises NotCompilable."""
    host_only = getattr(fn, "dtcbf_host_only", None)
    if isinstance(host_only, str):  # a function that says why it runs on the host (Pinocchio)
        raise NotCompilable(label, host_only)
    numba = _numba()
    if isinstance(fn, numba.core.registry.CPUDispatcher):
        jf = fn
    else:
        if not isinstance(fn, pytypes.FunctionType):
            raise NotCompilable(
                label,
                f"{_describe(fn)} is a {type(fn).__name__}, not a plain function (Numba "
                "compiles functions, not bound methods or callable objects)",
            )
        with _LOCK:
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
        raise NotCompilable(label, f"{_describe(fn)}: {_first_line(exc)}") from None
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
        with _LOCK:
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
    numba = _numba()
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
    with _LOCK:
        entry = _USER.get(fn) if isinstance(fn, pytypes.FunctionType) else None
        if entry is not None and key in entry:
            return entry[key]
    out = _adapter(jf, nargs)
    if isinstance(fn, pytypes.FunctionType):
        with _LOCK:
            _USER.setdefault(fn, {})[key] = out
    return out


# -- parts of the shipped types ---------------------------------------------------------------


def system_part(system: Any) -> _Part:
    """The system's step: a kernel ``(x, u, k, p)``, or the user's ``step(x, u, k)``."""
    from . import kernels
    from .models.manipulator import DiscreteManipulator
    from .systems import DiscreteSystem, LinearSystem

    label = f"the step of system {system.name!r}"
    if type(system) is LinearSystem:
        return _Part(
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
    return _Part(_user(system._step, "step", label), _EMPTY, data=False)


def _manipulator_part(system: Any, label: str) -> _Part:
    from . import kernels

    model = system.model
    given = getattr(model, "kernels", None)
    if given is not None:
        inertia, force, pm = given
    else:
        inertia = _adapted(model.inertia, "matrix", 1, f"the inertia of {model.name!r}")
        force = _adapted(model.generalized_force, "pair", 2, f"the force of {model.name!r}")
        pm = _EMPTY
    with _LOCK:
        key = ("manipulator", inertia, force)
        fns = _KERNELS.get(key)
        if fns is None:
            fns = _KERNELS[key] = kernels.make_manipulator_step(inertia, force)
    step, prepare, finish = fns
    return _Part(
        step, np.concatenate([[system.T], np.asarray(pm, dtype=float)]),
        split=(prepare, finish, kernels.manipulator_scratch(system.nu)),
    )  # fmt: skip


def barrier_part(barrier: Any) -> _Part:
    """The barrier: a helper's kernel ``(x, p)``, or the user's ``h(x)``."""
    from . import kernels
    from .barriers import Barrier
    from .clf import _Negated

    label = f"barrier {barrier.name!r}"
    if type(barrier).__call__ is not Barrier.__call__ or type(barrier).batch is not Barrier.batch:
        raise NotCompilable(label, f"{type(barrier).__name__} overrides Barrier's evaluation")
    spec = getattr(barrier, "_kernel", None)
    if spec is not None:
        name, params = spec
        return _Part(getattr(kernels, name), np.asarray(params, dtype=float))
    if isinstance(barrier.fn, _Negated):  # a HighOrderCLF's -V
        return _Part(_negated_clf(barrier.fn.clf), _EMPTY, data=False)
    kind = "state_time" if barrier.time_varying else "state"
    return _Part(_user(barrier.fn, kind, label), _EMPTY, data=False)


def _negated_clf(clf: Any) -> Any:
    """``-V(x - x_ref(k), k)`` compiled: the barrier of a :class:`~dtcbf.clf.HighOrderCLF`
    from its CLF's ``V`` and goal (a function of ``(x, k)`` when either reads the time)."""
    numba = _numba()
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


def _h_call(h: tuple[str, str], barrier: Any) -> str:
    """The generated call of a barrier at the rollout's row ``t``: ``h(x_{k+t}, k + t)`` for a
    time-varying one, ``h(x_{k+t})`` (with its data) otherwise."""
    if barrier.time_varying:
        return f"{h[0]}(xs[t], k + t)"
    return f"{h[0]}(xs[t]{h[1]})"


def alpha_part(alpha: Any, label: str) -> _Part:
    """The class-K function: ``(r, p)`` with a linear gain as data, or the user's ``alpha(r)``."""
    from . import kernels

    if alpha.linear_gain is not None:
        return _Part(kernels.linear_alpha, np.array([alpha.linear_gain]))
    return _Part(_user(alpha.fn, "scalar", label), _EMPTY, data=False)


def function_part(fn: Any, label: str, kind: str = "state") -> _Part:
    """A user's function (a CLF's ``V`` of the state, of the state and time; its reference
    ``x_ref(k)``), compiled for ``kind``."""
    return _Part(_user(fn, kind, label), _EMPTY, data=False)


# -- code generation --------------------------------------------------------------------------


class _Code:
    """The kernel's source, its bound names and its runtime data."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.buffers: dict[str, str] = {}  # work arrays a block needs: name -> allocation
        self.names: dict[str, Any] = {"np": np}
        self.params: list[np.ndarray] = []
        self.size = 0

    def bind(self, part: _Part) -> tuple[str, str]:
        """A name for the part's function and the argument list after its own (``", P[a:b]"``
        for its data, empty for a user's function)."""
        name = f"f{len(self.names)}"
        self.names[name] = part.fn
        if not part.data:
            return name, ""
        lo = self.data(part.params)
        return name, f", P[{lo}:{self.size}]"

    def data(self, values: Any) -> int:
        """Append ``values`` to ``P``; returns where they start."""
        arr = np.asarray(values, dtype=float).reshape(-1)
        lo = self.size
        self.params.append(arr)
        self.size += arr.size
        return lo

    def emit(self, indent: int, text: str) -> None:
        self.lines.append("    " * indent + text)


def _chain(code: _Code, var: str, m: int, alphas: Sequence[tuple[str, str]], gain: Any) -> None:
    """In-place ψ chain of eq. (16) on ``var[0..m]`` (``gain(j)``: the gain expression of
    order ``j`` at index ``t``, or ``None``)."""
    for j in range(1, m + 1):
        fn, data = alphas[j - 1]
        code.emit(2, f"for t in range({m - j + 1}):")
        a = f"{fn}({var}[t]{data})"
        g = gain(j)
        if g is not None:
            a = f"{g} * {a}"
        code.emit(3, f"{var}[t] = {var}[t + 1] - {var}[t] + {a}")


def _bind_alphas(code: _Code, block: Any) -> list[tuple[str, str]]:
    return [
        code.bind(alpha_part(a, f"alpha_{j + 1} of {block.name!r}"))
        for j, a in enumerate(block.alphas)
    ]


def _hocbf(code: _Code, block: Any, row: int, extra: int) -> None:
    m = block.relative_degree
    h = code.bind(barrier_part(block.barrier))
    alphas = _bind_alphas(code, block)
    code.emit(2, f"for t in range({m + 1}):")
    code.emit(3, f"hv[t] = {_h_call(h, block.barrier)}")
    _chain(code, "hv", m, alphas, lambda j: None)
    slack = f" + Z[b, {extra}]" if block.soft is not None else ""  # a soft CBF's slack
    code.emit(2, f"out[b, {row}] = hv[0]{slack}")


def _adaptive(code: _Code, block: Any, row: int, extra: int, aux: int) -> None:
    from . import kernels

    m = block.m
    h = code.bind(barrier_part(block.barrier))
    alphas = _bind_alphas(code, block)
    lo = code.data([block.gamma_min, block.gamma_max])
    off = aux
    for i in range(1, m):  # gamma_i(k + t), t = 0..m-i, along chain (22)
        n = m - i
        code.emit(2, f"for q in range({n}):")
        code.emit(3, f"S[q] = aux[{off} + q]")
        code.emit(2, f"pth[{i - 1}, 0] = S[0]")
        code.emit(2, f"for t in range(1, {n + 1}):")
        code.emit(3, f"for q in range({n - 1}):")
        code.emit(4, "S[q] = S[q] + S[q + 1]")
        code.emit(3, f"S[{n - 1}] = S[{n - 1}] + Z[b, {extra + i - 1}]")
        code.emit(3, f"pth[{i - 1}, t] = S[0]")
        off += n
    code.emit(2, f"for t in range({m + 1}):")
    code.emit(3, f"hv[t] = {_h_call(h, block.barrier)}")
    gm = f"Z[b, {extra + m - 1}]"
    _chain(code, "hv", m, alphas, lambda j: f"pth[{j - 1}, t]" if j < m else gm)
    code.emit(2, f"out[b, {row}] = hv[0]")
    r = row + 1
    betas = [code.bind(_Part(kernels.linear_alpha, np.array([beta]))) for beta in block.betas]
    for i in range(1, m):
        n = m - i  # the gain limits (31c): psi chains of relative degree m - i, linear betas
        for side, expr, beta in (
            ("lo", f"pth[{i - 1}, t] - P[{lo}]", betas[0]),
            ("hi", f"P[{lo + 1}] - pth[{i - 1}, t]", betas[1]),
        ):
            code.emit(2, f"for t in range({n + 1}):")
            code.emit(3, f"w[t] = {expr}")
            _chain(code, "w", n, [beta] * n, lambda j: None)
            code.emit(2, f"out[b, {r}] = w[0]  # gamma{i}_{side}")
            r += 1
    if block.clf is not None:
        t0 = code.data(block.clf_targets)
        c3i = code.data([block.clf.c3])
        for i in range(1, m):
            code.emit(2, f"g_now = pth[{i - 1}, 0]")
            code.emit(2, f"g_next = pth[{i - 1}, 1]")
            code.emit(2, f"tgt = P[{t0 + i - 1}]")
            code.emit(2, "v_now = (g_now - tgt) ** 2")
            rho = "g_now ** 2" if block.clf.rate == "literal" else "v_now"
            code.emit(
                2,
                f"out[b, {r}] = Z[b, {extra + m + i - 1}] - "
                f"((g_next - tgt) ** 2 - v_now + P[{c3i}] * {rho})",
            )
            r += 1


def _clf(code: _Code, block: Any, row: int, extra: int) -> None:
    label = f"the Lyapunov function of CLF {block.name!r}"
    kind = "state_time" if block.time_varying else "state"
    V = code.bind(function_part(block.V, label, kind))
    c3i = code.data([block.c3])
    now, nxt = "xs[0]", "xs[1]"
    if block.goal is not None or block.reference is not None:  # of the error x - goal
        code.buffers.update(e0="np.empty(xs.shape[1])", e1="np.empty(xs.shape[1])")
        if block.reference is not None:  # x_ref(k), x_ref(k + 1)
            ref = code.bind(
                function_part(block.reference, f"the goal of CLF {block.name!r}", "time")
            )
            code.emit(2, f"r0 = {ref[0]}(k)")
            code.emit(2, f"r1 = {ref[0]}(k + 1)")
            g0, g1 = "r0[q]", "r1[q]"
        else:
            g = code.data(block.goal)
            g0 = g1 = f"P[{g} + q]"
        code.emit(2, "for q in range(xs.shape[1]):")
        code.emit(3, f"e0[q] = xs[0, q] - {g0}")
        code.emit(3, f"e1[q] = xs[1, q] - {g1}")
        now, nxt = "e0", "e1"
    if block.time_varying:
        code.emit(2, f"v_now = {V[0]}({now}, k)")
        code.emit(2, f"v_next = {V[0]}({nxt}, k + 1)")
    else:
        code.emit(2, f"v_now = {V[0]}({now}{V[1]})")
        code.emit(2, f"v_next = {V[0]}({nxt}{V[1]})")
    if block.rate == "norm":
        code.emit(2, "rate = 0.0")
        code.emit(2, "for q in range(xs.shape[1]):")
        code.emit(3, f"rate += {now}[q] * {now}[q]")
    else:
        code.emit(2, "rate = v_now")
    delta = f"Z[b, {extra}]" if block.relaxed else "0.0"
    code.emit(2, f"out[b, {row}] = {delta} - (v_next - v_now + P[{c3i}] * rate)")


@dataclass(frozen=True)
class RowsKernel:
    """The compiled rows of one filter: ``fn(x, k, Z, aux, P, out, xs_last)``.

    ``P`` is the runtime data; :meth:`flat_aux` flattens the blocks' auxiliary states into
    ``aux``; ``source`` is the generated code (for inspection).
    """

    fn: Any
    P: np.ndarray
    horizon: int
    nx: int
    n_rows: int
    source: str

    def flat_aux(self, aux: tuple[Any, ...]) -> np.ndarray:
        parts = [np.asarray(s, dtype=float).reshape(-1) for a in aux if a for s in a]
        return np.concatenate(parts) if parts else _EMPTY

    def __call__(
        self, ctx: StepContext, Z: np.ndarray, aux: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        out = np.empty((Z.shape[0], self.n_rows))
        xs = np.empty((self.horizon + 1, self.nx))
        self.fn(ctx.x, ctx.k, Z, aux, self.P, out, xs)
        return out, xs


def _rollout(
    code: _Code, part: _Part, fn: str, data: str, horizon: int, nx: int, nu: int
) -> list[str]:
    """The candidates' loop and each one's rollout ``xs[0..horizon]`` under its input held.
    A step split into the part without ``u`` and the rest (:attr:`_Part.split`) prepares its
    first step once for every candidate (they share ``x_k``) and writes into ``xs`` without
    allocating; any other step is called as it is and its state copied."""
    head = [
        "    for b in range(Z.shape[0]):",
        f"        for c in range({nu}):",
        "            u[c] = Z[b, c]",
        f"        for c in range({nx}):",
        "            xs[0, c] = x[c]",
    ]
    if part.split is None or horizon == 0:
        return head + [
            f"        for i in range({horizon}):",
            f"            y = {fn}(xs[i], u, k + i{data})",
            f"            if y.shape[0] != {nx}:",
            "                raise ValueError('the step returned a state of another size')",
            f"            for c in range({nx}):",
            "                xs[i + 1, c] = y[c]",
        ]
    prepare, finish, size = part.split
    pre, _ = code.bind(_Part(prepare, _EMPTY, data=False))  # the step's own data: ``data``
    fin, _ = code.bind(_Part(finish, _EMPTY, data=False))
    return [
        f"    first = np.empty({size})",
        f"    later = np.empty({size})",
        f"    {pre}(x, k{data}, first)",
        *head,
        f"        {fin}(x, u, k{data}, first, xs[1])",
        f"        for i in range(1, {horizon}):",
        f"            {pre}(xs[i], k + i{data}, later)",
        f"            {fin}(xs[i], u, k + i{data}, later, xs[i + 1])",
    ]


def compile_rows(system: Any, blocks: Sequence[ConstraintBlock]) -> RowsKernel:
    """The filter's rows as one kernel (module docstring); raises :class:`NotCompilable`."""
    from .adaptive import AdaptiveCBF
    from .cbf import HighOrderCBF
    from .clf import CLF, HighOrderCLF

    code = _Code()
    sys_part = system_part(system)
    sys_fn, sys_data = code.bind(sys_part)
    nu, nx = system.nu, system.nx
    horizon = max([b.horizon for b in blocks], default=0)
    row, extra, aux = 0, nu, 0
    for b in blocks:
        if type(b) in (HighOrderCBF, HighOrderCLF):  # a HighOrderCLF's barrier is -V
            _hocbf(code, b, row, extra)
        elif type(b) is AdaptiveCBF:
            _adaptive(code, b, row, extra, aux)
            aux += sum(b.m - i for i in range(1, b.m))
        elif type(b) is CLF:
            _clf(code, b, row, extra)
        else:
            raise NotCompilable(
                f"block {getattr(b, 'name', '?')!r}",
                f"{type(b).__name__} is not a block type the compiled engine generates code for",
            )
        row += len(b.row_names)
        extra += b.n_extra
    width = max([b.horizon for b in blocks] + [1]) + 1
    src = [
        "def kernel(x, k, Z, aux, P, out, xs_last):",
        f"    xs = np.empty(({horizon + 1}, {nx}))",
        f"    hv = np.empty({width})",
        f"    w = np.empty({width})",
        f"    S = np.empty({width})",
        f"    pth = np.empty(({width}, {width}))",
        f"    u = np.empty({nu})",
        *(f"    {name} = {alloc}" for name, alloc in code.buffers.items()),
        *_rollout(code, sys_part, sys_fn, sys_data, horizon, nx, nu),
        *code.lines,
        f"    for i in range({horizon + 1}):",
        f"        for c in range({nx}):",
        "            xs_last[i, c] = xs[i, c]",
    ]
    source = "\n".join(src) + "\n"
    key = (
        source,
        *sorted(((n, f) for n, f in code.names.items() if n != "np"), key=lambda t: t[0]),
    )
    numba = _numba()
    with _LOCK:
        fn = _KERNELS.get(key)
        if fn is not None:
            _KERNELS.move_to_end(key)
    if fn is None:
        ns = dict(code.names)
        exec(compile(source, "<dtcbf rows kernel>", "exec"), ns)  # noqa: S102 - generated code
        fn = numba.njit(error_model="numpy")(ns["kernel"])
        t = numba.types
        sig = (t.float64[::1], t.int64, t.float64[:, ::1], t.float64[::1], t.float64[::1],
               t.float64[:, ::1], t.float64[:, ::1])  # fmt: skip
        try:
            fn.compile(sig)
        except Exception as exc:  # noqa: BLE001 - Numba's typing of the parts together
            raise NotCompilable("the filter's rows kernel", _first_line(exc)) from None
        with _LOCK:
            _KERNELS[key] = fn
            while len(_KERNELS) > KERNEL_CACHE_SIZE:
                _KERNELS.popitem(last=False)
    P = np.concatenate(code.params) if code.params else _EMPTY
    return RowsKernel(fn, P, horizon, nx, row, source)


class CompiledEvaluator(HostEvaluator):
    """:class:`~dtcbf.evaluate.HostEvaluator`'s interface with the rows from a
    :class:`RowsKernel`.

    A call the kernel cannot complete (a user's function raising, a wrong output shape) is
    repeated on the host, which raises the library's error for it; a prediction leaving the
    finite range in :meth:`rows_exact` is repeated there too (the host's ``step`` names it).
    The first rows computed are compared with the host's (``step`` through Python); if they
    differ beyond rounding the evaluator hands every call to the host from then on and warns
    once (a function reading a global that changed since it was compiled, say).
    """

    name = "compiled"

    def __init__(self, system: Any, blocks: Sequence[ConstraintBlock], kernel: RowsKernel) -> None:
        super().__init__(system, blocks)
        self.kernel = kernel
        self.fallback: str | None = None
        self._agreed = False
        self.entry: Any = None  # the kernel's C entry, once wanted
        self.entry_wanted = False
        self._pairs: dict[float, np.ndarray] = {}
        self._aux_key: Any = None
        self._aux_flat = _EMPTY

    @property
    def engine(self) -> str:
        return "host" if self.fallback is not None else "compiled"

    @property
    def kernel_ready(self) -> bool:
        """The kernel's rows were checked against the host's and are in use."""
        return self._agreed and self.fallback is None

    def make_entry(self) -> Any:
        """The kernel's C entry (:mod:`dtcbf.rows_abi`), compiled on first use (about 0.5 s
        per structure); the compiled first pass and SQP call the kernel through it."""
        if self.entry is None:
            from . import fused
            from .rows_abi import c_entry
            from .solvers import sqp_compiled

            k = self.kernel
            self.entry = c_entry(k.fn, k.nx, self.nz, k.n_rows, k.horizon)
            fused.load()
            sqp_compiled.load()
        return self.entry

    def hessian_stencil_arrays(self, step: float) -> tuple[np.ndarray, np.ndarray]:
        """The Hessian stencil's offsets and its variable pairs as an ``(n, 2)`` int64 array,
        as the compiled SQP takes them (built once per ``step``)."""
        offsets, pairs = self._hessian_stencil(step)
        arr = self._pairs.get(step)
        if arr is None:
            arr = self._pairs[step] = np.array(pairs, dtype=np.int64).reshape(-1, 2)
        return offsets, arr

    def compiled_sqp(
        self, ctx: StepContext, z_start: np.ndarray, options: Any, row_scale: np.ndarray,
        curved: bool,
    ) -> Any:  # fmt: skip
        """:func:`dtcbf.solvers.sqp.sqp` compiled (:mod:`dtcbf.solvers.sqp_compiled`), or
        ``None``: the C entry not compiled yet (it is then wanted: :attr:`entry_wanted`), the
        rows not checked yet, the native QP off, or the kernel raised (the Python SQP repeats
        the start on the host and reports it)."""
        from .solvers.daqp_native import native
        from .solvers.qp import _FLAGS
        from .solvers.sqp import SQPResult
        from .solvers.sqp_compiled import RAISED, REASONS, SOLVER_FAILED, sqp_kernel

        if not self.kernel_ready:
            return None
        nat = native()
        if self.entry is None or nat is None:
            self.entry_wanted = nat is not None
            return None
        offsets, pairs = self.hessian_stencil_arrays(options.hess_step)
        z, converged, its, reason, flag = sqp_kernel(
            self.entry.address, ctx.x, ctx.k, self._flat(ctx.aux), self.kernel.P,
            np.ascontiguousarray(z_start, dtype=float), ctx.D, ctx.lbs, ctx.ubs, ctx.Hs, ctx.fs,
            np.ascontiguousarray(row_scale, dtype=float), options.tol, options.margin,
            options.grad_step, options.hess_step, offsets, pairs, options.max_iter,
            bool(curved), self.horizon, nat.address, nat.settings,
        )  # fmt: skip
        if reason == RAISED:
            return None
        text = REASONS[reason]
        if reason == SOLVER_FAILED:
            text = f"DAQP: {_FLAGS.get(int(flag), f'exit flag {int(flag)}')}"
        return SQPResult(z, bool(converged), int(its), text)

    def _flat(self, aux: tuple[Any, ...]) -> np.ndarray:
        if aux is not self._aux_key:
            self._aux_flat = self.kernel.flat_aux(aux)
            self._aux_key = aux
        return self._aux_flat

    def rows(self, ctx: StepContext, Z: np.ndarray) -> np.ndarray:
        if self.fallback is not None:
            return super().rows(ctx, Z)
        Zc = np.ascontiguousarray(Z, dtype=float)
        before = interrupts()
        try:
            g, _ = self.kernel(ctx, Zc, self._flat(ctx.aux))
        except Exception as exc:  # noqa: BLE001 - the host call raises the library's error
            reraise_interrupt(exc, before)  # for it (an interrupt is not such a failure)
            return super().rows(ctx, Z)
        if not self._agreed:
            self._agree(ctx, Zc, g)
            if self.fallback is not None:
                return super().rows(ctx, Z)
        return g

    def rows_exact(self, ctx: StepContext, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.fallback is not None:
            return super().rows_exact(ctx, z)
        zc = np.ascontiguousarray(z, dtype=float)
        before = interrupts()
        try:
            g, xs = self.kernel(ctx, zc[None, :], self._flat(ctx.aux))
        except Exception as exc:  # noqa: BLE001 - the host call raises the library's error
            reraise_interrupt(exc, before)  # for it (an interrupt is not such a failure)
            return super().rows_exact(ctx, z)
        if not np.isfinite(xs).all():  # the host's step names a non-finite prediction
            return super().rows_exact(ctx, z)
        if not self._agreed:
            self._agree(ctx, zc[None, :], g)
            if self.fallback is not None:
                return super().rows_exact(ctx, z)
        return g[0], xs[:, None, :]

    def _agree(self, ctx: StepContext, Z: np.ndarray, g: np.ndarray) -> None:
        """Once, at the first batch whose rows are finite: the kernel's rows against the
        host's, by its batch path (which also checks the user's batch forms -- ``step_batch``,
        ``fn_batch``, ``V_batch`` -- against the single ones, raising as on the host) and by
        the plant's ``step`` at the first candidate."""
        if not np.isfinite(g).all():
            return
        self._agreed = True
        ref = np.vstack([super().rows_exact(ctx, Z[0])[0][None, :], super().rows(ctx, Z)])
        g = np.vstack([g[:1], g])
        scale = np.maximum(np.abs(ref), np.abs(g))
        with np.errstate(invalid="ignore"):
            bad = np.abs(ref - g) > 1e-8 * np.maximum(scale, 1e-300)
        bad &= np.isfinite(ref) | np.isfinite(g)
        if bad.any():
            i, j = (int(v[0]) for v in np.nonzero(bad))
            z = Z[max(i - 1, 0)]
            self.fallback = (
                f"the compiled rows differ from the host's: {self.row_names[j]} = {g[i, j]!r} "
                f"compiled, {ref[i, j]!r} on the host at x = {ctx.x}, z = {z} (a function "
                "reading a global that changed after it was compiled?)"
            )
            warnings.warn(
                EngineWarning(f"{self.fallback}; this filter runs on the host engine from now on"),
                stacklevel=4,
            )
