"""The C entries into Python the SQP kernel reads through (:mod:`dtcbf.solvers.entries`)."""

from __future__ import annotations

import daqp
import numpy as np
import pytest

from dtcbf.solvers import daqp_native
from dtcbf.solvers.entries import RAISED_FLAG, PythonEntries

BOTH_ENGINES = False  # no filter here


def _solve(address, settings, H, f, A, b, lbs, ubs):
    x, lam = np.full(f.shape[0], np.nan), np.full(f.shape[0] + A.shape[0], np.nan)
    flag, its = daqp_native.solve_ge(address, settings, H, f, A, b, lbs, ubs, x, lam)
    return int(flag), int(its), x, lam


def test_the_python_qp_entry_equals_daqps_c_entry():
    """The QP entry made of ``daqp.solve`` reads the problem DAQP's C entry is given (the
    structs :func:`~dtcbf.solvers.daqp_native.quadprog` lays out) and writes the same
    solution, multipliers, exit flag and iterations, on every problem of the self-test's
    battery (solved, infeasible, unbounded variables, no rows, a huge right-hand side)."""
    nat = daqp_native.native()
    assert nat is not None, daqp_native.REASON
    entries = PythonEntries()
    address = entries.daqp()
    for H, f, A, b, lbs, ubs in daqp_native._battery():
        ref = _solve(nat.address, nat.settings, H, f, A, b, lbs, ubs)
        out = _solve(address, np.zeros(1), H, f, A, b, lbs, ubs)
        assert out[:2] == ref[:2]
        if ref[0] in (1, 2):
            np.testing.assert_array_equal(out[2], ref[2])
            np.testing.assert_array_equal(out[3], ref[3])
    entries.reraise()  # nothing kept


def test_an_exception_inside_the_python_qp_entry_is_kept_and_raised(monkeypatch):
    """``daqp.solve`` raising inside the entry: the caller sees the exit flag
    :data:`RAISED_FLAG` (a failure, never an optimum), and ``reraise`` raises the exception
    (an interrupt as an interrupt)."""
    H, f, A, b, lbs, ubs = daqp_native._battery()[3]
    for exc in (RuntimeError("solver broke"), KeyboardInterrupt()):

        def broken(*args, exc=exc, **kw):
            raise exc

        monkeypatch.setattr(daqp, "solve", broken)
        entries = PythonEntries()
        flag, _, _, _ = _solve(entries.daqp(), np.zeros(1), H, f, A, b, lbs, ubs)
        assert flag == RAISED_FLAG
        with pytest.raises(type(exc)):
            entries.reraise()
