"""The compiled engine: every row of the per-step problem in one Numba kernel per filter.

The kernel is generated from the filter's structure -- the system's step and each block's
description of its rows (:meth:`~dtcbf.constraints.blocks.ConstraintBlock.emit_rows`, run once
with the symbolic values of :class:`KernelRows`: the barriers, class-K functions, CLFs and gain
chains it reads become calls and loops of the source) -- and evaluates, for a batch of
candidates ``Z (B, nz)``, the rollout by the system's own ``step`` and every row, in one call.
The host engine evaluates the same descriptions with NumPy
(:class:`~dtcbf.constraints.blocks.HostRows`): no row formula is written twice.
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
  :class:`~dtcbf.constraints.cbf.HighOrderCBF`, :class:`~dtcbf.constraints.adaptive.AdaptiveCBF`, :class:`~dtcbf.constraints.clf.CLF`,
  and any block with a description of its rows (not one that implements ``rows`` itself).

When a part does not compile, :func:`compile_rows` raises :class:`NotCompilable` naming it, and
the filter falls back to the host engine with one :class:`~dtcbf.errors.EngineWarning`. A
function with a string attribute ``dtcbf_host_only`` is not tried: that string is the reason
(the functions of :func:`dtcbf.models.pinocchio_model` and :mod:`dtcbf.cartesian` call
Pinocchio's C++ library and carry it).

Numba freezes the globals and closure variables a user's function reads when it compiles it:
a function that reads a global which later changes must run on the host (``engine="host"``).
"""

from __future__ import annotations

import math
import operator
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ...constraints.blocks import ConstraintBlock, RowEmitter, flatten_aux
from ...filter.problem import StepContext
from .kernel_cache import is_cached, kernel_key, kernel_module
from .parts import (
    EMPTY,
    KERNEL_CACHE_SIZE,
    KERNELS,
    LOCK,
    NotCompilable,
    Part,
    alpha_part,
    barrier_part,
    deferred_checks,
    first_line,
    numba_module,
    state_function_part,
    system_part,
)
from .rows_abi import adapter_source
from .shipped import ship

__all__ = ["RowsKernel", "KernelRows", "compile_rows"]


class _Code:
    """The kernel's source, its bound names, its runtime data and its work arrays."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.names: dict[str, Any] = {"np": np}
        self.params: list[np.ndarray] = []
        self.size = 0
        self.bound: dict[tuple[str, int], tuple[Any, Any]] = {}  # -> (object, bound name)
        self.buffers = 0  # work arrays s0, s1, ... (shared by the blocks, one after another)
        self.width = 1  # their length
        self.temps = 0

    def bind(self, part: Part) -> tuple[str, str]:
        """A name for the part's function and the argument list after its own (``", P[a:b]"``
        for its data, empty for a user's function)."""
        name = f"f{len(self.names)}"
        self.names[name] = part.fn
        if not part.data:
            return name, ""
        lo = self.data(part.params)
        return name, f", P[{lo}:{self.size}]"

    def bind_once(self, kind: str, obj: Any, make: Callable[[], Any]) -> Any:
        """``make()`` for ``obj`` read as ``kind``, made once per kernel (a barrier or a class-K
        function read by several chains is one bound function and one slice of ``P``)."""
        key = (kind, id(obj))
        entry = self.bound.get(key)
        if entry is None:
            entry = self.bound[key] = (obj, make())  # obj kept: its id stays its own
        return entry[1]

    def data(self, values: Any) -> int:
        """Append ``values`` to ``P``; returns where they start."""
        arr = np.asarray(values, dtype=float).reshape(-1)
        lo = self.size
        self.params.append(arr)
        self.size += arr.size
        return lo

    def emit(self, indent: int, text: str) -> None:
        self.lines.append("    " * indent + text)


def _text(value: Any) -> str:
    """The source of a value in the kernel: an :class:`Expr`, or a number as a literal."""
    if isinstance(value, Expr):
        return value.text
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        raise TypeError(
            f"{value!r} ({type(value).__name__}) is not a value of the rows: a description "
            "computes with the emitter's values and numbers"
        )
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    v = float(value)
    if math.isfinite(v):
        return repr(v)
    return "np.nan" if math.isnan(v) else ("np.inf" if v > 0 else "(-np.inf)")


class Expr:
    """A value of candidate ``b`` in the generated kernel, as source text (every operation
    parenthesised, so the kernel computes in the order the description wrote)."""

    __slots__ = ("text",)

    def __init__(self, text: str) -> None:
        self.text = text

    def _op(self, op: str, other: Any, swap: bool = False) -> Any:
        if isinstance(other, Seq):
            return NotImplemented  # the sequence's reflected operation maps over t
        a, b = self.text, _text(other)
        return Expr(f"({b} {op} {a})" if swap else f"({a} {op} {b})")

    def __add__(self, o: Any) -> Any:
        return self._op("+", o)

    def __radd__(self, o: Any) -> Any:
        return self._op("+", o, True)

    def __sub__(self, o: Any) -> Any:
        return self._op("-", o)

    def __rsub__(self, o: Any) -> Any:
        return self._op("-", o, True)

    def __mul__(self, o: Any) -> Any:
        return self._op("*", o)

    def __rmul__(self, o: Any) -> Any:
        return self._op("*", o, True)

    def __truediv__(self, o: Any) -> Any:
        return self._op("/", o)

    def __rtruediv__(self, o: Any) -> Any:
        return self._op("/", o, True)

    def __pow__(self, o: Any) -> Any:
        return self._op("**", o)

    def __rpow__(self, o: Any) -> Any:
        return self._op("**", o, True)

    def __neg__(self) -> Expr:
        return Expr(f"(-{self.text})")

    def __pos__(self) -> Expr:
        return self

    def __abs__(self) -> Expr:
        return Expr(f"abs({self.text})")

    def __bool__(self) -> bool:
        raise TypeError("a value of the rows kernel has no truth value: a description cannot "
                        "branch on the values it computes")  # fmt: skip


class Seq:
    """A sequence along the rollout's steps ``t`` in the generated kernel: the first ``n``
    entries of the work array ``buf``."""

    def __init__(self, em: KernelRows, buf: str, n: int) -> None:
        self.em, self.buf, self.n = em, buf, n
        self.consumed = False

    def __len__(self) -> int:
        return self.n

    def at(self, t: str) -> str:
        """The source of entry ``t`` (an index expression)."""
        if self.consumed:
            raise ValueError("a sequence passed to chain() is consumed: read the chain's result")
        return f"{self.buf}[{t}]"

    def __getitem__(self, t: int) -> Expr:
        if not isinstance(t, (int, np.integer)) or not -self.n <= t < self.n:
            raise IndexError(f"index {t!r} of a sequence of length {self.n}")
        return Expr(self.at(str(int(t) % self.n)))

    def _map(self, op: str, other: Any, swap: bool = False) -> Seq:
        return self.em.map(self, op, other, swap)

    def __add__(self, o: Any) -> Seq:
        return self._map("+", o)

    def __radd__(self, o: Any) -> Seq:
        return self._map("+", o, True)

    def __sub__(self, o: Any) -> Seq:
        return self._map("-", o)

    def __rsub__(self, o: Any) -> Seq:
        return self._map("-", o, True)

    def __mul__(self, o: Any) -> Seq:
        return self._map("*", o)

    def __rmul__(self, o: Any) -> Seq:
        return self._map("*", o, True)

    def __truediv__(self, o: Any) -> Seq:
        return self._map("/", o)

    def __rtruediv__(self, o: Any) -> Seq:
        return self._map("/", o, True)

    def __neg__(self) -> Seq:
        return self._map("*", -1.0, True)


def _componentwise(op: Any, swap: bool = False) -> Any:
    """An operator of :class:`Many`: ``op`` on each component (``other op item`` with
    ``swap``); a :class:`Many` operand pairs its components with this one's."""

    def method(self: Many, other: Any) -> Many:
        if isinstance(other, Many):
            if len(other.items) != len(self.items):
                raise ValueError(f"{len(self.items)} and {len(other.items)} components")
            pairs = zip(self.items, other.items)
            return Many([op(b, a) if swap else op(a, b) for a, b in pairs])
        return Many([op(other, a) if swap else op(a, other) for a in self.items])

    return method


class Many:
    """The components of a :class:`~dtcbf.constraints.barrier_vector.BarrierVector`'s values
    in the kernel (sequences or values, one per component), combined component by component."""

    __slots__ = ("items",)

    def __init__(self, items: Sequence[Any]) -> None:
        self.items = list(items)

    __add__, __radd__ = _componentwise(operator.add), _componentwise(operator.add, True)
    __sub__, __rsub__ = _componentwise(operator.sub), _componentwise(operator.sub, True)
    __mul__, __rmul__ = _componentwise(operator.mul), _componentwise(operator.mul, True)
    __truediv__ = _componentwise(operator.truediv)
    __rtruediv__ = _componentwise(operator.truediv, True)

    def __neg__(self) -> Many:
        return Many([-a for a in self.items])

    def __getitem__(self, t: int) -> Many:
        return Many([a[t] for a in self.items])


class KernelRows(RowEmitter):
    """The compiled engine's emitter: a block's :meth:`~ConstraintBlock.emit_rows` run once
    with symbolic values, writing the source of its rows for candidate ``b`` (inside the
    kernel's loop over the candidates) from row ``row``, extra ``extra`` (an index of ``Z``)
    and auxiliary entry ``aux`` on; ``nu`` inputs."""

    def __init__(
        self, code: _Code, block: ConstraintBlock, row: int, extra: int, aux: int, nu: int
    ) -> None:
        self.code, self.block = code, block
        self.row0, self.extra0, self.aux0, self.nu = row, extra, aux, nu
        self.n = 0
        self.buffers = 0

    def _buffer(self, n: int) -> str:
        name = f"s{self.buffers}"
        self.buffers += 1
        self.code.buffers = max(self.code.buffers, self.buffers)
        self.code.width = max(self.code.width, n)
        return name

    def _temp(self, text: str) -> Expr:
        name = f"v{self.code.temps}"
        self.code.temps += 1
        self.code.emit(2, f"{name} = {text}")
        return Expr(name)

    def u(self, j: int) -> Expr:
        if not 0 <= j < self.nu:
            raise IndexError(f"input {j} of a system with {self.nu} inputs")
        return Expr(f"Z[b, {int(j)}]")

    def extra(self, j: int) -> Expr:
        if not 0 <= j < self.block.n_extra:
            raise IndexError(f"extra {j} of a block with {self.block.n_extra} extras")
        return Expr(f"Z[b, {self.extra0 + int(j)}]")

    def aux(self, j: int) -> Expr:
        return Expr(f"aux[{self.aux0 + int(j)}]")

    def const(self, value: float) -> Expr:
        return Expr(f"P[{self.code.data([value])}]")

    def _reads(self, n: int) -> None:
        if n > self.block.horizon + 1:
            raise ValueError(f"it reads x_(k+{n - 1}) beyond its horizon {self.block.horizon}")

    def barrier(self, barrier: Any, n: int) -> Any:
        components = getattr(barrier, "components", None)
        if components is not None:  # a BarrierVector: each component's code
            return Many([self.barrier(c, n) for c in components])
        self._reads(n)
        fn, data = self.code.bind_once(
            "barrier", barrier, lambda: self.code.bind(barrier_part(barrier))
        )
        buf = self._buffer(n)
        time = ", k + t" if barrier.time_varying else ""
        self.code.emit(2, f"for t in range({n}):")
        self.code.emit(3, f"{buf}[t] = {fn}(xs[t]{time}{data})")
        return Seq(self, buf, n)

    def state(self, fn: Any, t: int) -> Expr:
        self._reads(t + 1)

        def make() -> tuple[str, str, bool]:
            part, timed = state_function_part(fn)
            return (*self.code.bind(part), timed)

        name, data, timed = self.code.bind_once("state", fn, make)
        return self._temp(f"{name}(xs[{t}]{f', k + {t}' if timed else ''}{data})")

    def chain(self, seq: Any, alphas: Sequence[Any], gains: Sequence[Any] | None = None) -> Any:
        if isinstance(seq, Many):
            return Many([self.chain(s, alphas, gains) for s in seq.items])
        if not isinstance(seq, Seq):
            raise TypeError(f"chain() takes a sequence, got {type(seq).__name__}")
        n, m = len(seq), len(alphas)
        if not 0 < m < n:
            raise ValueError(f"a chain of order {m} on a sequence of length {n}")
        seq.at("0")  # not consumed yet
        buf = seq.buf
        seq.consumed = True
        name = getattr(self.block, "name", "?")
        for j in range(1, m + 1):
            fn, data = self._alpha(alphas[j - 1], f"alpha_{j} of {name!r}")
            term = f"{fn}({buf}[t]{data})"
            if gains is not None:
                g = gains[j - 1]
                if isinstance(g, Seq):
                    if len(g) < n - j:
                        raise ValueError(f"gain {j} has {len(g)} values along t, not {n - j}")
                    term = f"{g.at('t')} * {term}"
                else:
                    term = f"{_text(g)} * {term}"
            self.code.emit(2, f"for t in range({n - j}):")
            self.code.emit(3, f"{buf}[t] = {buf}[t + 1] - {buf}[t] + {term}")
        return Seq(self, buf, n - m)

    def _alpha(self, alpha: Any, label: str) -> tuple[str, str]:
        bound: tuple[str, str] = self.code.bind_once(
            "alpha", alpha, lambda: self.code.bind(alpha_part(alpha, label))
        )
        return bound

    def integrator(self, offset: int, n: int, v: Any) -> Seq:
        S, path = self._buffer(n), self._buffer(n + 1)
        emit = self.code.emit
        emit(2, f"for q in range({n}):")
        emit(3, f"{S}[q] = aux[{self.aux0 + offset} + q]")
        emit(2, f"{path}[0] = {S}[0]")
        emit(2, f"for t in range(1, {n + 1}):")
        emit(3, f"for q in range({n - 1}):")
        emit(4, f"{S}[q] = {S}[q] + {S}[q + 1]")
        emit(3, f"{S}[{n - 1}] = {S}[{n - 1}] + {_text(v)}")
        emit(3, f"{path}[t] = {S}[0]")
        return Seq(self, path, n + 1)

    def map(self, seq: Seq, op: str, other: Any, swap: bool) -> Seq:
        """``seq op other`` (``other op seq`` with ``swap``) entry by entry, in a new array."""
        if isinstance(other, Seq):
            if len(other) != len(seq):
                raise ValueError(f"sequences of lengths {len(seq)} and {len(other)}")
            b = other.at("t")
        else:
            b = _text(other)
        a = seq.at("t")
        buf = self._buffer(len(seq))
        self.code.emit(2, f"for t in range({len(seq)}):")
        self.code.emit(3, f"{buf}[t] = " + (f"({b} {op} {a})" if swap else f"({a} {op} {b})"))
        return Seq(self, buf, len(seq))

    def let(self, value: Any) -> Any:
        return self._temp(value.text) if isinstance(value, Expr) else value

    def row(self, value: Any) -> None:
        if isinstance(value, Many):
            for item in value.items:
                self.row(item)
            return
        if self.n >= len(self.block.row_names):
            raise ValueError(f"it writes more rows than its {len(self.block.row_names)} names")
        self.code.emit(2, f"out[b, {self.row0 + self.n}] = {_text(value)}")
        self.n += 1


def _emit_block(
    code: _Code, block: ConstraintBlock, row: int, extra: int, aux: int, nu: int
) -> None:
    """The source of ``block``'s rows from its description; raises :class:`NotCompilable`."""
    label = f"block {getattr(block, 'name', '?')!r}"
    if not block.describes_rows:
        raise NotCompilable(
            label,
            f"{type(block).__name__} implements rows itself (NumPy) with no description of "
            "its rows (emit_rows) to generate code from",
        )
    em = KernelRows(code, block, row, extra, aux, nu)
    try:
        block.emit_rows(em)
    except NotCompilable:
        raise
    except Exception as exc:  # noqa: BLE001 - a description the kernel cannot express
        raise NotCompilable(label, f"its description (emit_rows): {first_line(exc)}") from None
    if em.n != len(block.row_names):
        raise NotCompilable(
            label, f"emit_rows wrote {em.n} rows but row_names names {len(block.row_names)}"
        )


@dataclass(frozen=True)
class RowsKernel:
    """The compiled rows of one filter: ``fn(x, k, Z, aux, P, out, xs_last)``.

    ``P`` is the runtime data; :meth:`flat_aux` flattens the blocks' auxiliary states into
    ``aux``; ``source`` is the generated code (for inspection); ``adapter`` the Python
    function of its C adapter (:func:`~dtcbf.engines.compiled.rows_abi.c_entry` compiles it);
    ``cached``: both are kept in Numba's cache (:mod:`dtcbf.engines.compiled.kernel_cache`).
    """

    fn: Any
    P: np.ndarray
    horizon: int
    nx: int
    n_rows: int
    source: str
    adapter: Any = None
    cached: bool = False

    def flat_aux(self, aux: tuple[Any, ...]) -> np.ndarray:
        parts = [flatten_aux(a) for a in aux]
        return np.concatenate(parts) if parts else EMPTY

    def __call__(
        self, ctx: StepContext, Z: np.ndarray, aux: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        out = np.empty((Z.shape[0], self.n_rows))
        xs = np.empty((self.horizon + 1, self.nx))
        self.fn(ctx.x, ctx.k, Z, aux, self.P, out, xs)
        return out, xs


def _rollout(
    code: _Code, part: Part, fn: str, data: str, horizon: int, nx: int, nu: int
) -> list[str]:
    """The candidates' loop and each one's rollout ``xs[0..horizon]`` under its input held.
    A step split into the part without ``u`` and the rest (:attr:`Part.split`) prepares its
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
    pre, _ = code.bind(Part(prepare, EMPTY, data=False))  # the step's own data: ``data``
    fin, _ = code.bind(Part(finish, EMPTY, data=False))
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
    code = _Code()
    with deferred_checks() as checks:  # the user's functions compiled only if the kernel is
        sys_part = system_part(system)
        sys_fn, sys_data = code.bind(sys_part)
        nu, nx = system.nu, system.nx
        horizon = max([b.horizon for b in blocks], default=0)
        row, extra, aux = 0, nu, 0
        for b in blocks:
            _emit_block(code, b, row, extra, aux, nu)
            row += len(b.row_names)
            extra += b.n_extra
            aux += flatten_aux(b.initial_aux()).size
    src = [
        "def kernel(x, k, Z, aux, P, out, xs_last):",
        f"    xs = np.empty(({horizon + 1}, {nx}))",
        f"    u = np.empty({nu})",
        *(f"    s{i} = np.empty({code.width})" for i in range(code.buffers)),
        *_rollout(code, sys_part, sys_fn, sys_data, horizon, nx, nu),
        *code.lines,
        f"    for i in range({horizon + 1}):",
        f"        for c in range({nx}):",
        "            xs_last[i, c] = xs[i, c]",
    ]
    source = "\n".join(src) + "\n" + adapter_source(nx, extra, row, horizon)
    names = {n: f for n, f in code.names.items() if n != "np"}
    key = (source, *sorted(names.items(), key=lambda t: t[0]))
    with LOCK:
        made = KERNELS.get(key)
        if made is not None:
            KERNELS.move_to_end(key)
    if made is None:
        made = _compile_kernel(source, names, checks)
        with LOCK:
            KERNELS[key] = made
            while len(KERNELS) > KERNEL_CACHE_SIZE:
                KERNELS.popitem(last=False)
    fn, adapter, cached = made
    P = np.concatenate(code.params) if code.params else EMPTY
    return RowsKernel(fn, P, horizon, nx, row, source, adapter, cached)


def _compile_kernel(
    source: str, names: dict[str, Any], checks: Sequence[Callable[[], None]]
) -> tuple[Any, Any, bool]:
    """The generated ``source`` compiled: ``(kernel, adapter, cached)``, from a file of the
    kernel cache (:mod:`~dtcbf.engines.compiled.kernel_cache`) when its functions can be
    keyed, so that Numba loads it in a later process, else in memory. The user's functions'
    compilations and checks (``checks``, raising :class:`NotCompilable` naming the part) run
    first, unless Numba's cache holds the kernel (which needs neither)."""
    numba = numba_module()
    bound = {"np": np, "carray": numba.carray, **names}
    key = kernel_key(source, bound)
    module = None if key is None else kernel_module(source, bound, key)
    if module is not None:
        ns, cached = module.__dict__, True
    else:
        ns, cached = dict(bound), False
        exec(compile(source, "<dtcbf rows kernel>", "exec"), ns)  # noqa: S102 - generated code
    fn = ship(numba.njit(error_model="numpy", cache=cached)(ns["kernel"]))
    ns["kernel_jit"] = fn
    if not (cached and is_cached(fn)):
        for check in checks:
            check()
    t = numba.types
    sig = (t.float64[::1], t.int64, t.float64[:, ::1], t.float64[::1], t.float64[::1],
           t.float64[:, ::1], t.float64[:, ::1])  # fmt: skip
    try:
        with warnings.catch_warnings():  # Numba declining to cache: compiled all the same
            warnings.simplefilter("ignore", numba.NumbaWarning)
            fn.compile(sig)
    except Exception as exc:  # noqa: BLE001 - Numba's typing of the parts together
        raise NotCompilable("the filter's rows kernel", first_line(exc)) from None
    return fn, ns["adapter"], cached
