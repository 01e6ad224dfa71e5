"""A filter's rows kernel behind a C entry, so generic compiled code can call it.

The compiled step (:mod:`dtcbf.engines.compiled.first_pass`) and the SQP kernel
(:mod:`dtcbf.solvers.sqp_compiled`) are the same for every filter; only the rows kernel
(:mod:`dtcbf.engines.compiled`) is generated per structure. Linking a kernel into them would make
Numba optimise them anew for every structure (seconds each); instead each kernel gets a small C
adapter (:func:`c_entry`, a ``numba.cfunc``) and the generic code, compiled once per machine
into Numba's cache, calls the adapter at its address (runtime data) through
:func:`call_rows`.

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
from numba import carray, types
from numba.extending import intrinsic

__all__ = ["c_entry", "call_rows", "rows_ok"]

_F = types.CPointer(types.float64)
SIGNATURE = types.int64(_F, types.int64, _F, types.int64, _F, types.int64, _F, types.int64, _F, _F)

_ADAPTERS: OrderedDict[Any, Any] = OrderedDict()
_LOCK = threading.Lock()


@intrinsic
def call_rows(typingctx, fn, x, k, Z, nb, aux, naux, P, nP, G, xs):  # type: ignore[no-untyped-def]
    """Call the adapter at address ``fn`` with the addresses and sizes of the arrays
    (module docstring); returns its status."""
    sig = types.int64(*([types.int64] * 11))

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        i8p, i64 = ir.IntType(8).as_pointer(), ir.IntType(64)
        fnty = ir.FunctionType(i64, [i8p, i64, i8p, i64, i8p, i64, i8p, i64, i8p, i8p])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        kinds = (i8p, i64, i8p, i64, i8p, i64, i8p, i64, i8p, i8p)
        vals = [builder.inttoptr(v, t) if t is i8p else v for v, t in zip(args[1:], kinds)]
        return builder.call(f, vals)

    return sig, codegen


def c_entry(kernel_fn: Any, nx: int, nz: int, n_rows: int, horizon: int) -> Any:
    """The C adapter of a rows kernel (one per kernel, an LRU of 256); its ``.address`` is
    what :func:`call_rows` takes."""
    key = (kernel_fn, nx, nz, n_rows, horizon)
    with _LOCK:
        entry = _ADAPTERS.get(key)
        if entry is not None:
            _ADAPTERS.move_to_end(key)
            return entry
    h1 = horizon + 1

    def adapter(xp, k, Zp, nb, auxp, naux, Pp, nP, Gp, xsp):  # type: ignore[no-untyped-def]
        try:
            kernel_fn(
                carray(xp, (nx,)), k, carray(Zp, (nb, nz)), carray(auxp, (naux,)),
                carray(Pp, (nP,)), carray(Gp, (nb, n_rows)), carray(xsp, (h1, nx)),
            )  # fmt: skip
        except Exception:  # noqa: BLE001 - reported as a status: a cfunc cannot raise
            return 1
        return 0

    entry = numba.cfunc(SIGNATURE, error_model="numpy")(adapter)
    with _LOCK:
        _ADAPTERS[key] = entry
        while len(_ADAPTERS) > 256:
            _ADAPTERS.popitem(last=False)
    return entry


@numba.njit(inline="always")
def rows_ok(rows, x, k, Z, aux, P, G, xs):  # type: ignore[no-untyped-def]
    """The rows kernel at address ``rows`` (:mod:`dtcbf.engines.compiled.rows_abi`) on the candidates ``Z``;
    ``False`` when it raised."""
    status = call_rows(
        rows, x.ctypes.data, k, Z.ctypes.data, Z.shape[0], aux.ctypes.data, aux.shape[0],
        P.ctypes.data, P.shape[0], G.ctypes.data, xs.ctypes.data,
    )  # fmt: skip
    return status == 0
