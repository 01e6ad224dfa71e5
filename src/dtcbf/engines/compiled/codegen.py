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
  :class:`~dtcbf.constraints.cbf.HighOrderCBF`, :class:`~dtcbf.constraints.adaptive.AdaptiveCBF`, :class:`~dtcbf.constraints.clf.CLF`.

When a part does not compile, :func:`compile_rows` raises :class:`NotCompilable` naming it, and
the filter falls back to the host engine with one :class:`~dtcbf.errors.EngineWarning`. A
function with a string attribute ``dtcbf_host_only`` is not tried: that string is the reason
(the functions of :func:`dtcbf.models.pinocchio_model` and :mod:`dtcbf.cartesian` call
Pinocchio's C++ library and carry it).

Numba freezes the globals and closure variables a user's function reads when it compiles it:
a function that reads a global which later changes must run on the host (``engine="host"``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ...constraints.blocks import ConstraintBlock
from ...filter.problem import StepContext
from .parts import (
    EMPTY,
    KERNEL_CACHE_SIZE,
    KERNELS,
    LOCK,
    NotCompilable,
    Part,
    alpha_part,
    barrier_part,
    first_line,
    function_part,
    numba_module,
    system_part,
)

__all__ = ["RowsKernel", "compile_rows"]


def _h_call(h: tuple[str, str], barrier: Any) -> str:
    """The generated call of a barrier at the rollout's row ``t``: ``h(x_{k+t}, k + t)`` for a
    time-varying one, ``h(x_{k+t})`` (with its data) otherwise."""
    if barrier.time_varying:
        return f"{h[0]}(xs[t], k + t)"
    return f"{h[0]}(xs[t]{h[1]})"


class _Code:
    """The kernel's source, its bound names and its runtime data."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.buffers: dict[str, str] = {}  # work arrays a block needs: name -> allocation
        self.names: dict[str, Any] = {"np": np}
        self.params: list[np.ndarray] = []
        self.size = 0

    def bind(self, part: Part) -> tuple[str, str]:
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
    betas = [code.bind(Part(kernels.linear_alpha, np.array([beta]))) for beta in block.betas]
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
    from ...constraints.adaptive import AdaptiveCBF
    from ...constraints.cbf import HighOrderCBF
    from ...constraints.clf import CLF, HighOrderCLF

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
    numba = numba_module()
    with LOCK:
        fn = KERNELS.get(key)
        if fn is not None:
            KERNELS.move_to_end(key)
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
            raise NotCompilable("the filter's rows kernel", first_line(exc)) from None
        with LOCK:
            KERNELS[key] = fn
            while len(KERNELS) > KERNEL_CACHE_SIZE:
                KERNELS.popitem(last=False)
    P = np.concatenate(code.params) if code.params else EMPTY
    return RowsKernel(fn, P, horizon, nx, row, source)
