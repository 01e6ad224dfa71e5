"""A filter's rows kernel behind a C entry, so generic compiled code can call it.

The compiled step (:mod:`dtcbf.engines.compiled.first_pass`) and the SQP kernel
(:mod:`dtcbf.solvers.sqp_compiled`) are the same for every filter; only the rows kernel
(:mod:`dtcbf.engines.compiled`) is generated per structure. Linking a kernel into them would make
Numba optimise them anew for every structure (seconds each); instead each kernel gets a small C
adapter (:func:`c_entry`, a ``numba.cfunc``) and the generic code, compiled once per machine
into Numba's cache, calls the adapter at its address (runtime data) through
:func:`rows_ok` (:func:`call_address`).

The adapter's C signature::

    int64 rows(double *x, int64 k, double *Z, int64 n_candidates, double *aux, int64 n_aux,
               double *P, int64 n_P, double *G, double *xs)

It returns 0, or 1 when the kernel raised (a user's index past the state, a step returning
a state of another size): the caller then repeats the evaluation on the host, which reports
the error (the first pass hands the step to the Python path; the SQP repeats its start on
the Python rows entry of the same signature, :mod:`dtcbf.solvers.entries`, which is also how
it reads the host engine's rows).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Any

import numba
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from .shipped import cfunc

__all__ = [
    "adapter_source",
    "c_entry",
    "rows_ok",
    "call_address",
    "float_pointer",
    "int_pointer",
]

_F = types.CPointer(types.float64)
SIGNATURE = types.int64(_F, types.int64, _F, types.int64, _F, types.int64, _F, types.int64, _F, _F)

_ADAPTERS: OrderedDict[Any, Any] = OrderedDict()
_LOCK = threading.Lock()


def adapter_source(nx: int, nz: int, n_rows: int, horizon: int) -> str:
    """The source of the C adapter ``adapter`` of the rows kernel bound as ``kernel_jit``, for
    its sizes (written beside the kernel's own source: :mod:`dtcbf.engines.compiled.codegen`)."""
    return (
        "def adapter(xp, k, Zp, nb, auxp, naux, Pp, nP, Gp, xsp):\n"
        "    try:\n"
        f"        kernel_jit(carray(xp, ({nx},)), k, carray(Zp, (nb, {nz})),\n"
        "                   carray(auxp, (naux,)), carray(Pp, (nP,)),\n"
        f"                   carray(Gp, (nb, {n_rows})), carray(xsp, ({horizon + 1}, {nx})))\n"
        "    except Exception:  # reported as a status: a cfunc cannot raise\n"
        "        return 1\n"
        "    return 0\n"
    )


def c_entry(kernel: Any) -> Any:
    """The C adapter of a :class:`~dtcbf.engines.compiled.codegen.RowsKernel` (one per
    kernel, an LRU of 256; from Numba's cache when the kernel's source is kept in a file);
    its ``.address`` is what :func:`rows_ok` calls."""
    key = kernel.fn
    with _LOCK:
        entry = _ADAPTERS.get(key)
        if entry is not None:
            _ADAPTERS.move_to_end(key)
            return entry
    entry = cfunc(SIGNATURE, kernel.adapter, cache=kernel.cached, error_model="numpy")
    with _LOCK:
        _ADAPTERS[key] = entry
        while len(_ADAPTERS) > 256:
            _ADAPTERS.popitem(last=False)
    return entry


@intrinsic
def call_address(typingctx, fn, args):  # type: ignore[no-untyped-def]
    """Call the C function at address ``fn`` with the tuple ``args`` -- integers (addresses,
    sizes) passed as ``int64``, floats as ``double`` -- returning its ``int64``: how generic
    compiled code calls a rows kernel's entry (:func:`rows_ok`) and the first pass the SQP's
    (:func:`dtcbf.solvers.sqp_compiled.entry`), without linking their code into its own."""
    kinds = []
    for a in args:
        if isinstance(a, types.Float):
            kinds.append("f")
        elif isinstance(a, (types.Integer, types.Boolean)):
            kinds.append("i")
        else:
            return None  # not a C scalar: no such call
    sig = types.int64(fn, args)

    def codegen(context, builder, signature, llargs):  # type: ignore[no-untyped-def]
        i64, f64 = ir.IntType(64), ir.DoubleType()
        fnty = ir.FunctionType(i64, [f64 if k == "f" else i64 for k in kinds])
        f = builder.inttoptr(llargs[0], fnty.as_pointer())
        vals = []
        for j, k in enumerate(kinds):
            v = builder.extract_value(llargs[1], j)
            if k == "f":
                vals.append(v if v.type == f64 else builder.fpext(v, f64))
            elif v.type.width < 64:
                vals.append(builder.zext(v, i64))
            else:
                vals.append(v)
        return builder.call(f, vals)

    return sig, codegen


@intrinsic
def float_pointer(typingctx, address):  # type: ignore[no-untyped-def]
    """The ``double *`` at integer ``address`` (for ``numba.carray`` in a C entry)."""
    sig = types.CPointer(types.float64)(address)

    def codegen(context, builder, signature, llargs):  # type: ignore[no-untyped-def]
        return builder.inttoptr(llargs[0], ir.DoubleType().as_pointer())

    return sig, codegen


@intrinsic
def int_pointer(typingctx, address):  # type: ignore[no-untyped-def]
    """The ``int64 *`` at integer ``address``."""
    sig = types.CPointer(types.int64)(address)

    def codegen(context, builder, signature, llargs):  # type: ignore[no-untyped-def]
        return builder.inttoptr(llargs[0], ir.IntType(64).as_pointer())

    return sig, codegen


@numba.njit(inline="always")
def rows_ok(rows, x, k, Z, aux, P, G, xs):  # type: ignore[no-untyped-def]
    """The rows kernel at address ``rows`` (:mod:`dtcbf.engines.compiled.rows_abi`) on the candidates ``Z``;
    ``False`` when it raised."""
    status = call_address(rows, (
        x.ctypes.data, k, Z.ctypes.data, Z.shape[0], aux.ctypes.data, aux.shape[0],
        P.ctypes.data, P.shape[0], G.ctypes.data, xs.ctypes.data,
    ))  # fmt: skip
    return status == 0
