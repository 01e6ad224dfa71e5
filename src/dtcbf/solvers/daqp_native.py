"""DAQP's C entry ``daqp_quadprog`` called from compiled code, without Python in between.

The ``daqp`` wheel's extension module exports DAQP's C API. A compiled step (see
:mod:`dtcbf.engines.compiled.first_pass`) and :func:`dtcbf.solvers.qp.solve_qp` call it through :func:`quadprog`,
which lays out DAQP's ``DAQPProblem`` and ``DAQPResult`` structs in NumPy buffers and calls the
function at its address (runtime data, so the kernels stay in Numba's on-disk cache).

The struct layouts are DAQP's (``types.h``, ``api.h``): read for the versions in
:data:`VERIFIED` (0.8.0 to 0.11.0 have the same ``DAQPProblem`` and ``DAQPResult``; the settings
are filled by DAQP's own ``daqp_default_settings``, and only the first field, ``primal_tol``, is
written here). Before first use, :func:`native` solves a battery of problems both ways and
compares the solutions, multipliers, exit flags and iteration counts with ``daqp.solve``
exactly; any difference, another DAQP version or a missing symbol leaves the native path off
(:func:`native` returns ``None`` and :data:`REASON` says why), and everything runs through
``daqp.solve`` as before.
"""

from __future__ import annotations

import ctypes
import importlib.metadata
import threading
from typing import NamedTuple

import daqp
import numba
import numpy as np
from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic

from ..engines.compiled.shipped import ship_module

__all__ = ["NativeDAQP", "native", "quadprog", "solve_ge", "VERIFIED", "PRIMAL_TOL"]

#: DAQP versions (major, minor) whose struct layouts were read and match this module's.
VERIFIED = ((0, 8), (0, 9), (0, 10), (0, 11))
#: DAQP's primal feasibility tolerance used by every dtcbf QP.
PRIMAL_TOL = 1e-11
BIG = 1e30  # an infinite bound, as DAQP is given it


class NativeDAQP(NamedTuple):
    """The address of ``daqp_quadprog`` and the settings buffer every call passes."""

    address: int
    settings: np.ndarray


@intrinsic
def _call3(typingctx, fn, a, b, c):  # type: ignore[no-untyped-def]
    """``((void (*)(void*, void*, void*)) fn)(a, b, c)`` for integer addresses."""
    sig = types.void(types.int64, types.int64, types.int64, types.int64)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        i8p = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.VoidType(), [i8p, i8p, i8p])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        builder.call(f, [builder.inttoptr(v, i8p) for v in args[1:]])
        return context.get_dummy_value()

    return sig, codegen


@numba.njit(cache=True)
def quadprog(address, settings, H, f, A, bupper, blower, sense, x, lam):  # type: ignore[no-untyped-def]
    """DAQP on ``min 0.5 x'Hx + f'x  s.t.  blower <= [x; A x] <= bupper`` (the first
    ``len(bupper) - len(A)`` entries bound ``x``): writes ``x`` and ``lam``, returns DAQP's exit
    flag and iteration count. Every array C-contiguous; ``sense`` int32, zeros."""
    n = f.shape[0]
    m = bupper.shape[0]
    problem = np.zeros(10, np.int64)  # DAQPProblem (80 bytes)
    pi = problem.view(np.int32)
    pi[0] = n
    pi[1] = m
    pi[2] = m - A.shape[0]
    problem[2] = H.ctypes.data
    problem[3] = f.ctypes.data
    problem[4] = A.ctypes.data if A.shape[0] > 0 else 0
    problem[5] = bupper.ctypes.data
    problem[6] = blower.ctypes.data
    problem[7] = sense.ctypes.data
    result = np.zeros(16, np.int64)  # DAQPResult (64 bytes), with room to spare
    result[0] = x.ctypes.data
    result[1] = lam.ctypes.data
    _call3(address, result.ctypes.data, problem.ctypes.data, settings.ctypes.data)
    ri = result.view(np.int32)
    return ri[8], ri[9]


@numba.njit(cache=True)
def solve_ge(address, settings, H, f, A, b, lbs, ubs, x, lam):  # type: ignore[no-untyped-def]
    """DAQP on ``min 0.5 x'Hx + f'x  s.t.  lbs <= x <= ubs,  A x >= b`` (infinite bounds
    allowed): the form of :func:`dtcbf.solvers.qp.solve_qp`. Returns the exit flag and the
    iterations."""
    n = f.shape[0]
    m = A.shape[0]
    bupper = np.empty(n + m)
    blower = np.empty(n + m)
    for i in range(n):
        bupper[i] = min(ubs[i], BIG)
        blower[i] = max(lbs[i], -BIG)
    for j in range(m):
        bupper[n + j] = BIG
        blower[n + j] = max(b[j], -BIG)
    sense = np.zeros(n + m, np.int32)
    return quadprog(address, settings, H, f, A, bupper, blower, sense, x, lam)


_LOCK = threading.Lock()
_STATE: list[NativeDAQP | None] = []
#: Why the native path is off (``None`` while it is on or not yet checked).
REASON: str | None = None


def _load() -> NativeDAQP:
    try:
        version = importlib.metadata.version("daqp")
    except importlib.metadata.PackageNotFoundError:
        version = getattr(daqp, "__version__", "unknown")
    parts = version.split(".")
    try:
        major_minor = (int(parts[0]), int(parts[1]))
    except (IndexError, ValueError):
        major_minor = (-1, -1)
    if major_minor not in VERIFIED:
        raise RuntimeError(f"daqp {version}: its struct layouts were not verified for this call")
    lib = ctypes.CDLL(daqp.__file__)
    fn = ctypes.cast(lib.daqp_quadprog, ctypes.c_void_p).value
    if not fn:
        raise RuntimeError("the daqp extension does not export daqp_quadprog")
    defaults = lib.daqp_default_settings
    defaults.argtypes = [ctypes.c_void_p]
    defaults.restype = None
    settings = np.zeros(64)  # DAQPSettings is 152 bytes in 0.11
    defaults(settings.ctypes.data)
    settings[0] = PRIMAL_TOL  # the first field of DAQPSettings in every verified version
    return NativeDAQP(int(fn), settings)


def _battery() -> list[tuple[np.ndarray, ...]]:
    """Problems of every outcome the filter meets: solved with active rows and bounds,
    unconstrained, infeasible, unbounded variables, a row of huge right-hand side."""
    rng = np.random.default_rng(12345)
    out: list[tuple[np.ndarray, ...]] = []
    for case in range(24):
        n = 1 + case % 4
        m = case % 5
        H = np.diag(rng.uniform(1e-3, 1.0, n))
        f = rng.normal(size=n)
        A = rng.normal(size=(m, n))
        b = rng.normal(size=m) * (3.0 if case % 3 == 0 else 0.5)
        lbs = np.where(rng.uniform(size=n) < 0.2, -np.inf, -rng.uniform(0.5, 2.0, n))
        ubs = np.where(rng.uniform(size=n) < 0.2, np.inf, rng.uniform(0.5, 2.0, n))
        if case == 7 and m:
            b[0] = 1e13
        out.append((H, f, A, b, lbs, ubs))
    return out


def _self_test(nat: NativeDAQP) -> str | None:
    for i, (H, f, A, b, lbs, ubs) in enumerate(_battery()):
        n, m = f.shape[0], A.shape[0]
        x, lam = np.empty(n), np.empty(n + m)
        flag, its = solve_ge(nat.address, nat.settings, H, f, A, b, lbs, ubs, x, lam)
        bupper = np.concatenate([np.minimum(ubs, BIG), np.full(m, BIG)])
        blower = np.concatenate([np.maximum(lbs, -BIG), np.maximum(b, -BIG)])
        ref, _, ref_flag, info = daqp.solve(
            H, f, A, bupper, blower, np.zeros(n + m, dtype=np.int32), primal_tol=PRIMAL_TOL
        )
        same = int(flag) == int(ref_flag) and int(its) == int(info["iterations"])
        if same and int(flag) in (1, 2):
            same = bool(np.array_equal(x, ref) and np.array_equal(lam, info["lam"]))
        if not same:
            return (
                f"the native call disagreed with daqp.solve on test problem {i} "
                f"(exit flag {int(flag)} vs {int(ref_flag)})"
            )
    return None


def native() -> NativeDAQP | None:
    """The native entry, checked against ``daqp.solve`` on first use; ``None`` when it is off
    (then :data:`REASON` says why)."""
    global REASON
    if _STATE:
        return _STATE[0]
    with _LOCK:
        if not _STATE:
            nat: NativeDAQP | None
            try:
                nat = _load()
                REASON = _self_test(nat)
            except Exception as exc:  # noqa: BLE001 - any failure leaves the native path off
                REASON = str(exc) or type(exc).__name__
            if REASON is not None:
                nat = None
            _STATE.append(nat)
    return _STATE[0]


ship_module(globals())  # the shipped fallback of Numba's cache (engines.compiled.shipped)
