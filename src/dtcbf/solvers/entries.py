"""C entries into Python, for the SQP kernel (:mod:`dtcbf.solvers.sqp_compiled`).

The SQP kernel reads a filter's rows and solves its QPs through C entries given by address.
On the compiled engine they are compiled code (the rows kernel's ``c_entry``, DAQP's
``daqp_quadprog``); :class:`PythonEntries` makes the same entries out of Python, as ctypes
callbacks:

* :meth:`PythonEntries.rows` -- the signature of :mod:`dtcbf.engines.compiled.rows_abi`,
  evaluating ``evaluator.rows(ctx, Z)`` (the host engine; the compiled engine before its
  entry is made, or after its kernel raised). It writes the rows ``G``; the flat ``x``,
  ``k``, ``aux`` and ``P`` arguments and the prediction ``xs`` are neither read nor written
  (the SQP kernel does not read ``xs``).
* :meth:`PythonEntries.jacobian` -- the SQP kernel's exact-tangent entry
  (:mod:`dtcbf.solvers.sqp_compiled`), evaluating ``evaluator.tangent(ctx, z, step)``: the
  rows and their exact Jacobian (:mod:`dtcbf.engines.derivatives`) on the host engine;
* :meth:`PythonEntries.daqp` -- the ABI :func:`dtcbf.solvers.daqp_native.quadprog` calls
  (``void f(void *result, void *problem, void *settings)``, the structs as it lays them
  out), solving by ``daqp.solve`` (DAQP's C entry off: an unverified DAQP version); the
  settings are ignored (DAQP's defaults with dtcbf's primal tolerance, as ``native`` sets).

A C caller cannot receive an exception: one raised inside a callback is kept (the first),
the callback reports a failure (the rows entry returns 1; the QP entry the exit flag
:data:`RAISED_FLAG`, which the kernel treats as a solver failure and returns on), and
:meth:`PythonEntries.reraise` raises it once the kernel has returned -- the library's own
errors (a user's function failing, non-finite rows) exactly as the host raises them, and an
interrupt as :class:`KeyboardInterrupt`.
"""

from __future__ import annotations

import ctypes
import math
from typing import Any

import daqp
import numpy as np

from .._interrupts import interrupts, reraise_interrupt
from .daqp_native import PRIMAL_TOL

__all__ = ["PythonEntries", "RAISED_FLAG"]

#: The exit flag the Python QP entry reports when ``daqp.solve`` raised (not one of DAQP's).
RAISED_FLAG = -100

_P, _I = ctypes.c_void_p, ctypes.c_int64
_ROWS = ctypes.CFUNCTYPE(_I, _P, _I, _P, _I, _P, _I, _P, _I, _P, _P)
_QP = ctypes.CFUNCTYPE(None, _P, _P, _P)
_JAC = ctypes.CFUNCTYPE(_I, _P, _I, _P, _P, _I, _P, _I, _P, _P)


def _view(address: int | None, shape: tuple[int, ...], dtype: Any = np.float64) -> np.ndarray:
    """The C array at ``address`` as a NumPy array of ``shape`` (no copy)."""
    n = math.prod(shape)
    if n == 0 or not address:
        return np.zeros(shape, dtype=dtype)
    ctype = ctypes.c_double if dtype is np.float64 else ctypes.c_int32
    return np.frombuffer(memoryview((ctype * n).from_address(address)), dtype=dtype).reshape(shape)


class PythonEntries:
    """The C entries into Python of one SQP call (module docstring), and the first exception
    raised inside them. Keep the object alive while the entries' addresses are in use."""

    __slots__ = ("errors", "before", "_alive")

    def __init__(self) -> None:
        self.errors: list[BaseException] = []
        self.before = interrupts()  # the interrupts counted when the call began
        self._alive: list[Any] = []

    def rows(self, evaluator: Any, ctx: Any) -> int:
        """The address of a rows entry evaluating ``evaluator.rows(ctx, Z)``."""
        errors, nz, n_rows = self.errors, evaluator.nz, evaluator.n_rows

        def entry(x, k, Z, nb, aux, naux, P, nP, G, xs):  # type: ignore[no-untyped-def]
            try:  # Z copied: the evaluator may keep what it is given, the kernel reuses it
                _view(G, (nb, n_rows))[...] = evaluator.rows(ctx, _view(Z, (nb, nz)).copy())
            except BaseException as exc:  # noqa: BLE001 - kept; reraise() raises it
                errors.append(exc)
                return 1
            return 0

        return self._address(_ROWS(entry))

    def jacobian(self, evaluator: Any, ctx: Any, step: float) -> int:
        """The address of a tangent entry evaluating ``evaluator.tangent(ctx, z, step)``."""
        errors, nz, n_rows = self.errors, evaluator.nz, evaluator.n_rows

        def entry(x, k, z, aux, naux, P, nP, g, J):  # type: ignore[no-untyped-def]
            try:
                g0, J0 = evaluator.tangent(ctx, _view(z, (nz,)).copy(), step)
                _view(g, (n_rows,))[...] = g0
                _view(J, (n_rows, nz))[...] = J0
            except BaseException as exc:  # noqa: BLE001 - kept; reraise() raises it
                errors.append(exc)
                return 1
            return 0

        return self._address(_JAC(entry))

    def daqp(self) -> int:
        """The address of a QP entry solving by ``daqp.solve``."""
        errors = self.errors

        def entry(result, problem, settings):  # type: ignore[no-untyped-def]
            out = _view(result, (10,), np.int32)  # DAQPResult: [8] exit flag, [9] iterations
            try:
                n, m, ms = _view(problem, (3,), np.int32).tolist()
                at = (ctypes.c_void_p * 6).from_address(problem + 16)  # M f A bupper blower sense
                x, _, flag, info = daqp.solve(
                    _view(at[0], (n, n)).copy(), _view(at[1], (n,)).copy(),
                    _view(at[2], (m - ms, n)).copy(), _view(at[3], (m,)).copy(),
                    _view(at[4], (m,)).copy(), _view(at[5], (m,), np.int32).copy(),
                    primal_tol=PRIMAL_TOL,
                )  # fmt: skip
                ptr = (ctypes.c_void_p * 2).from_address(result)
                _view(ptr[0], (n,))[...] = x
                _view(ptr[1], (m,))[...] = info.get("lam", np.zeros(m))
                out[8], out[9] = int(flag), int(info.get("iterations", 0))
            except BaseException as exc:  # noqa: BLE001 - kept; reraise() raises it
                errors.append(exc)
                out[8] = RAISED_FLAG

        return self._address(_QP(entry))

    def _address(self, fn: Any) -> int:
        self._alive.append(fn)
        return int(ctypes.cast(fn, ctypes.c_void_p).value or 0)

    def reraise(self) -> None:
        """Raise the first exception an entry kept (an interrupt hidden in it, or counted
        since the call began, as :class:`KeyboardInterrupt`), if any."""
        if self.errors:
            exc = self.errors[0]
            reraise_interrupt(exc, self.before)
            raise exc
