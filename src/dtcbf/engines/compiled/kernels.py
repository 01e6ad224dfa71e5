"""Numba kernels of the shipped models, for the compiled engine (:mod:`dtcbf.engines.compiled`).

Every function takes its numbers as a runtime array ``p`` (never as compile-time constants), so
a sweep over limits, gains or masses compiles once. Each mirrors a host implementation exactly:

* :func:`linear_step` -- :class:`~dtcbf.systems.LinearSystem`, ``p = (A.flat, B.flat)``;
* :func:`half_space`, :func:`upper_limit`, :func:`lower_limit` -- the barrier helpers;
* :func:`linear_alpha` -- ``alpha(r) = p[0] r``;
* :func:`arm3_inertia`, :func:`arm3_force` -- :class:`~dtcbf.models.arm3.ElbowArm3`, ``p`` its
  seven constants;
* the manipulator's step -- eqs. (27)/(28) with ``a_k = 1`` for an inertia and a force given
  as kernels (:func:`make_manipulator_step`), also split into the part that does not depend
  on ``u`` and the rest, so that a rows kernel does the first once for all its candidates.
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np

from .shipped import ship_module

__all__ = [
    "JIT",
    "linear_step",
    "linear_prepare",
    "linear_finish",
    "half_space",
    "upper_limit",
    "lower_limit",
    "linear_alpha",
    "arm3_inertia",
    "arm3_force",
    "make_manipulator_step",
    "manipulator_scratch",
    "spd_factor",
    "spd_solve_factored",
    "spd_solve",
    "spd_solve_into",
]

# numpy's error model: a division by zero gives inf / nan as on the host, not an exception
JIT: dict[str, Any] = {"error_model": "numpy", "cache": False}


@numba.njit(error_model="numpy", cache=True)
def linear_step(x, u, k, p):  # type: ignore[no-untyped-def]
    nx, nu = x.shape[0], u.shape[0]
    out = np.empty(nx)
    for i in range(nx):
        s = 0.0
        for j in range(nx):
            s += p[i * nx + j] * x[j]
        t = 0.0
        base = nx * nx + i * nu
        for j in range(nu):
            t += p[base + j] * u[j]
        out[i] = s + t
    return out


@numba.njit(error_model="numpy", cache=True)
def linear_prepare(x, k, p, scratch):  # type: ignore[no-untyped-def]
    """:func:`linear_step`'s part without ``u``: ``scratch[:nx] = A x``."""
    nx = x.shape[0]
    for i in range(nx):
        s = 0.0
        for j in range(nx):
            s += p[i * nx + j] * x[j]
        scratch[i] = s


@numba.njit(error_model="numpy", cache=True)
def linear_finish(x, u, k, p, scratch, out):  # type: ignore[no-untyped-def]
    """:func:`linear_step` into ``out`` from :func:`linear_prepare`'s ``scratch``."""
    nx, nu = x.shape[0], u.shape[0]
    for i in range(nx):
        t = 0.0
        base = nx * nx + i * nu
        for j in range(nu):
            t += p[base + j] * u[j]
        out[i] = scratch[i] + t


@numba.njit(error_model="numpy", cache=True)
def half_space(x, p):  # type: ignore[no-untyped-def]
    s = 0.0
    for j in range(x.shape[0]):
        s += p[1 + j] * x[j]
    return p[0] - s


@numba.njit(error_model="numpy", cache=True)
def upper_limit(x, p):  # type: ignore[no-untyped-def]
    return p[1] - x[int(p[0])]


@numba.njit(error_model="numpy", cache=True)
def lower_limit(x, p):  # type: ignore[no-untyped-def]
    return x[int(p[0])] - p[1]


@numba.njit(error_model="numpy", cache=True)
def linear_alpha(r, p):  # type: ignore[no-untyped-def]
    return p[0] * r


@numba.njit(error_model="numpy", cache=True)
def arm3_inertia(q, p):  # type: ignore[no-untyped-def]
    i1z, a, b, c = p[0], p[1], p[2], p[3]
    c2 = math.cos(q[1])
    c3 = math.cos(q[2])
    c23 = math.cos(q[1] + q[2])
    out = np.zeros((3, 3))
    out[0, 0] = i1z + a * c2 * c2 + b * c2 * c23 + c * c23 * c23
    out[1, 1] = a + b * c3 + c
    out[1, 2] = out[2, 1] = 0.5 * b * c3 + c
    out[2, 2] = c
    return out


@numba.njit(error_model="numpy", cache=True)
def arm3_force(q, qd, p):  # type: ignore[no-untyped-def]
    a, b, c, g2, g23 = p[1], p[2], p[3], p[4], p[5]
    q2, q3 = q[1], q[2]
    w1, w2, w3 = qd[0], qd[1], qd[2]
    s3 = math.sin(q3)
    c23 = math.cos(q2 + q3)
    s_a = math.sin(2.0 * q2)
    s_b = math.sin(2.0 * q2 + q3)
    s_c = math.sin(2.0 * (q2 + q3))
    w1s = w1 * w1
    f2 = -g2 * math.cos(q2) - g23 * c23 - 0.5 * w1s * (a * s_a + b * s_b + c * s_c)
    f3 = -g23 * c23 - 0.25 * b * w1s * (s3 + s_b) - 0.5 * b * s3 * w2 * (w2 + w3)
    f3 -= 0.5 * c * w1s * s_c
    out = np.zeros(3)
    out[1] = f2
    out[2] = f3
    return out


@numba.njit(error_model="numpy", cache=True)
def spd_factor(B):  # type: ignore[no-untyped-def]
    """Cholesky ``B = L L^T`` in place of ``B``'s lower triangle; ``False`` when ``B`` is not
    positive definite (``B`` then partly overwritten)."""
    n = B.shape[0]
    for j in range(n):
        s = B[j, j]
        for t in range(j):
            s -= B[j, t] * B[j, t]
        if not s > 0.0:
            return False
        B[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            s = B[i, j]
            for t in range(j):
                s -= B[i, t] * B[j, t]
            B[i, j] = s / B[j, j]
    return True


@numba.njit(error_model="numpy", cache=True)
def spd_solve_factored(L, r, out):  # type: ignore[no-untyped-def]
    """``out = (L L^T)^-1 r`` for the factor of :func:`spd_factor`."""
    n = L.shape[0]
    for i in range(n):
        s = r[i]
        for t in range(i):
            s -= L[i, t] * out[t]
        out[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = out[i]
        for t in range(i + 1, n):
            s -= L[t, i] * out[t]
        out[i] = s / L[i, i]


@numba.njit(error_model="numpy", cache=True)
def spd_solve_into(B, r, out):  # type: ignore[no-untyped-def]
    """``out = B^-1 r`` for a symmetric positive-definite ``B``, by Cholesky in place of
    ``B``'s lower triangle (``B`` is overwritten); returns ``False``, with ``out``
    undefined, when ``B`` is not positive definite."""
    if not spd_factor(B):
        return False
    spd_solve_factored(B, r, out)
    return True


@numba.njit(error_model="numpy", cache=True)
def spd_solve(B, r):  # type: ignore[no-untyped-def]
    """``B^-1 r`` for a symmetric positive-definite ``B`` (Cholesky; LU when it is not)."""
    out = np.empty(B.shape[0])
    if spd_solve_into(B.copy(), r, out):
        return out
    return np.linalg.solve(B, r)


def make_manipulator_step(inertia: Any, force: Any) -> tuple[Any, Any, Any]:
    """The kernels of eqs. (27)/(28) with ``a_k = 1`` for ``inertia(q, pm)``,
    ``force(q, qd, pm)``, each with ``p = (T, pm...)``: ``(step, prepare, finish)``.

    ``step(x, u, k, p)`` returns ``x_{k+1}``. It is ``prepare`` and ``finish`` in turn: what
    does not depend on ``u`` -- ``q_{k+1} = q + T qd``, ``B(q) qd``, the force and the Cholesky
    factor of ``B(q_{k+1})`` -- is ``prepare(x, k, p, scratch)`` (``scratch`` of
    :func:`manipulator_scratch` floats), and ``finish(x, u, k, p, scratch, out)`` writes
    ``x_{k+1}`` into ``out`` from it. A rows kernel prepares the first step of its rollouts
    once for all its candidates (they share ``x_k``); the arithmetic is the same either way, so
    the three give the same numbers bit for bit."""

    @numba.njit(error_model="numpy")
    def prepare(x, k, p, scratch):  # type: ignore[no-untyped-def]
        n = x.shape[0] // 2
        T = p[0]
        pm = p[1:]
        q = x[:n]
        qd = x[n:]
        q1 = scratch[:n]
        for i in range(n):
            q1[i] = q[i] + T * qd[i]
        B0 = inertia(q, pm)
        f = force(q, qd, pm)
        s = scratch[n : 2 * n]
        for i in range(n):
            t = 0.0
            for j in range(n):
                t += B0[i, j] * qd[j]
            s[i] = t
            scratch[2 * n + i] = f[i]
        L = scratch[3 * n : 3 * n + n * n].reshape((n, n))
        B1 = inertia(q1, pm)
        for i in range(n):
            for j in range(n):
                L[i, j] = B1[i, j]
        scratch[3 * n + n * n] = 1.0 if spd_factor(L) else 0.0

    @numba.njit(error_model="numpy")
    def finish(x, u, k, p, scratch, out):  # type: ignore[no-untyped-def]
        n = x.shape[0] // 2
        T = p[0]
        rhs = scratch[4 * n + n * n : 5 * n + n * n]
        for i in range(n):
            out[i] = scratch[i]
            rhs[i] = scratch[n + i] + T * (scratch[2 * n + i] + u[i])
        if scratch[3 * n + n * n] > 0.5:
            spd_solve_factored(scratch[3 * n : 3 * n + n * n].reshape((n, n)), rhs, out[n : 2 * n])
        else:  # not positive definite: LU (cached: compiling np.linalg here would cost
            # seconds per process)
            qd1 = spd_solve(inertia(scratch[:n], p[1:]), rhs)
            for i in range(n):
                out[n + i] = qd1[i]

    @numba.njit(error_model="numpy")
    def manipulator_step(x, u, k, p):  # type: ignore[no-untyped-def]
        n = x.shape[0] // 2
        scratch = np.empty(manipulator_scratch(n))
        out = np.empty(2 * n)
        prepare(x, k, p, scratch)
        finish(x, u, k, p, scratch, out)
        return out

    return manipulator_step, prepare, finish


@numba.njit(error_model="numpy", cache=True)
def manipulator_scratch(n):  # type: ignore[no-untyped-def]
    """The floats :func:`make_manipulator_step`'s ``prepare`` writes for ``n`` joints."""
    return 5 * n + n * n + 1


ship_module(globals())  # the shipped fallback of Numba's cache (engines.compiled.shipped)
