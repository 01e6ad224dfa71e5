"""The SQP of :func:`dtcbf.solvers.sqp.sqp`, compiled around a filter's rows kernel.

On the compiled engine a step with curved rows spends its time in SQP iterations: a tangent
stencil, the rows' Hessians, a QP, a line search — each a handful of kernel calls, and about
130 us of interpreted NumPy around them. Here the same iteration is one Numba function
(:func:`sqp_kernel`), compiled once per machine into Numba's cache, calling the filter's rows
kernel through its C entry (:mod:`dtcbf.engines.compiled.rows_abi`) and DAQP through its own
(:mod:`dtcbf.solvers.daqp_native`).

It is the same algorithm, step for step: the same stencils, shifts, multipliers, penalty, line
search and stopping rules as :func:`~dtcbf.solvers.sqp.sqp` (whose docstring describes them).
Sums are taken in a fixed order, so its numbers equal the Python version's to rounding, not
bit for bit; the step's verdict is decided afterwards by :func:`dtcbf.filter.verify.verify` in either
case.
"""

from __future__ import annotations

import numba
import numpy as np

from ..engines.compiled.rows_abi import rows_ok as _rows
from ..numerics import central_stencil, normalise_rows
from .daqp_native import solve_ge

__all__ = ["sqp_kernel", "load", "REASONS", "SOLVER_FAILED", "RAISED"]

#: What the integer reason of the compiled SQP means (the Python version's texts).
REASONS = (
    "converged",
    "converged (finite-difference resolution)",
    "the rows are not finite at the start",
    "a violated row is stationary there (zero local gradient)",
    "QP failure",
    "the QP solver failed",
    "restoration stalled",
    "line search failed",
    "steps vanished",
    "the rows left their domain",
    "iteration limit",
    "the rows kernel raised",
)
_CONVERGED, _RESOLUTION, _NOT_FINITE, _STATIONARY, _QP_FAILURE, _SOLVER = range(6)
SOLVER_FAILED = _SOLVER  # the reason whose text is DAQP's message for the returned flag
_STALLED, _LINE_SEARCH, _VANISHED, _DOMAIN, _LIMIT, _RAISED = range(6, 12)
RAISED = _RAISED  # the kernel raised: the Python SQP repeats the start on the host


@numba.njit(error_model="numpy", cache=True)
def _psd(M):  # type: ignore[no-untyped-def]
    """The positive-semidefinite part of the symmetric part of ``M``."""
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    n = M.shape[0]
    out = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            s = 0.0
            for c in range(n):
                s += V[i, c] * max(w[c], 0.0) * V[j, c]
            out[i, j] = s
    return out


@numba.njit(error_model="numpy", cache=True)
def _solve(qp, settings, H, f, A, b, lbs, ubs):  # type: ignore[no-untyped-def]
    """DAQP on ``lbs <= x <= ubs, A x >= b``: ``(flag, x, lam)``."""
    x = np.empty(f.shape[0])
    lam = np.empty(f.shape[0] + A.shape[0])
    flag, _ = solve_ge(qp, settings, H, f, A, b, lbs, ubs, x, lam)
    return flag, x, lam


@numba.njit(error_model="numpy", cache=True)
def _min_max_violation(qp, settings, A, b, lbs, ubs, zeta_ref):  # type: ignore[no-untyped-def]
    """:func:`dtcbf.solvers.sqp.min_max_violation` with every row soft and no caps:
    ``(ok, zeta)``."""
    nz, nl = A.shape[1], A.shape[0]
    H = np.zeros((nz + 1, nz + 1))
    f = np.zeros(nz + 1)
    for i in range(nz):
        H[i, i] = 1e-10
        f[i] = -1e-10 * zeta_ref[i]
    H[nz, nz] = 2.0
    A1 = np.empty((nl, nz + 1))
    for r in range(nl):
        for c in range(nz):
            A1[r, c] = A[r, c]
        A1[r, nz] = 1.0
    lo = np.empty(nz + 1)
    hi = np.empty(nz + 1)
    lo[:nz] = lbs
    hi[:nz] = ubs
    lo[nz] = 0.0
    hi[nz] = np.inf
    flag, z, _ = _solve(qp, settings, H, f, A1, b, lo, hi)
    out = np.empty(nz)
    for i in range(nz):
        out[i] = min(max(z[i], lbs[i]), ubs[i])
    return flag == 1 or flag == 2, out


@numba.njit(error_model="numpy", cache=True)
def _merit(G, Z, D, Hs, fs, row_scale, mu, out):  # type: ignore[no-untyped-def]
    """The l1 merit ``cost + mu sum_j max(0, -g_j) / row_scale_j`` of each candidate."""
    for p in range(G.shape[0]):
        viol = 0.0
        for j in range(G.shape[1]):
            viol += max(0.0, -G[p, j]) / row_scale[j]
        cost = 0.0
        lin = 0.0
        for i in range(D.shape[0]):
            zeta = Z[p, i] / D[i]
            cost += Hs[i] * (zeta * zeta)
            lin += zeta * fs[i]
        v = 0.5 * cost + lin + mu * viol
        out[p] = v if abs(v) < np.inf else np.inf


@numba.njit(error_model="numpy", cache=True)
def _max_viol(G, row_scale, out):  # type: ignore[no-untyped-def]
    """The largest scaled violation of each candidate (inf where a row is not finite)."""
    for p in range(G.shape[0]):
        m = 0.0
        finite = True
        for j in range(G.shape[1]):
            v = G[p, j]
            if not abs(v) < np.inf:
                finite = False
            m = max(m, max(0.0, -v) / row_scale[j])
        out[p] = m if finite else np.inf


@numba.njit(error_model="numpy", cache=True)
def _difference_jacobian(G, h, J):  # type: ignore[no-untyped-def]
    """:func:`dtcbf.engines.host.difference_jacobian` from the tangent stencil's rows ``G``."""
    nz = h.shape[0]
    for r in range(G.shape[1]):
        g0 = G[0, r]
        for i in range(nz):
            gp, gm = G[1 + i, r], G[1 + nz + i, r]
            central = (gp - gm) / (2.0 * h[i])
            if abs(central) < np.inf:
                J[r, i] = central
            else:
                fwd = (gp - g0) / h[i]
                J[r, i] = fwd if abs(fwd) < np.inf else (g0 - gm) / h[i]


@numba.njit(inline="always")
def _mul(a, b):  # type: ignore[no-untyped-def]
    """``a * b`` elementwise by a loop (an array expression would make every new structure
    compile Numba's broadcasting checks and their messages: seconds per process)."""
    out = np.empty(a.shape[0])
    for i in range(a.shape[0]):
        out[i] = a[i] * b[i]
    return out


@numba.njit(error_model="numpy", cache=True)
def sqp_kernel(  # type: ignore[no-untyped-def]
    rows, x, k, aux, P, z_start, D, lbs, ubs, Hs, fs, row_scale, tol, margin, grad_step,
    hess_step, offsets, pairs, max_iter, curved, horizon, qp, settings,
):  # fmt: skip
    """:func:`dtcbf.solvers.sqp.sqp` from ``z_start`` with the rows kernel at address
    ``rows``; the Hessian stencil's ``offsets`` and variable ``pairs`` as
    :meth:`~dtcbf.engines.host.HostEvaluator.hessians` builds them. Returns ``(z, converged,
    iterations, reason, flag)``: ``reason`` an index into :data:`REASONS`, ``flag`` DAQP's
    last exit flag (its message when the QP solver failed)."""
    nz = D.shape[0]
    nx = x.shape[0]
    R = row_scale.shape[0]
    xs = np.empty((horizon + 1, nx))
    zeta = np.empty(nz)
    for i in range(nz):
        v = min(max(z_start[i] / D[i], lbs[i]), ubs[i])
        zeta[i] = v if abs(v) < np.inf else 0.0
    mu = 1.0
    lam = np.zeros(R)
    have_lam = False
    iterations = 0
    alphas = np.empty(10)
    for a in range(10):
        alphas[a] = 0.5**a
    shifts = np.array([margin * tol, 0.0, -0.5 * tol])
    first_shift = 0
    h = grad_step * D
    # the tangent at zeta
    Zs = np.empty((1 + 2 * nz, nz))
    Gs = np.empty((1 + 2 * nz, R))
    J = np.empty((R, nz))
    central_stencil(_mul(zeta, D), h, Zs)
    if not _rows(rows, x, k, Zs, aux, P, Gs, xs):
        return _mul(zeta, D), False, iterations, _RAISED, 0
    _difference_jacobian(Gs, h, J)
    g = Gs[0].copy()
    flag = 0
    for r in range(R):
        if not abs(g[r]) < np.inf:
            return _mul(zeta, D), False, 0, _NOT_FINITE, 0
    Zh = np.empty((offsets.shape[0], nz))
    Gh = np.empty((offsets.shape[0], R))
    Zt = np.empty((10, nz))
    Gt = np.empty((10, R))
    phit = np.empty(10)
    vt = np.empty(10)
    one = np.empty(1)
    norms = np.empty(R)
    live = np.empty(R, dtype=np.bool_)
    for _ in range(max_iter):
        for r in range(R):
            for i in range(nz):
                if not abs(J[r, i]) < np.inf:
                    J[r, i] = 0.0
        A, b = normalise_rows(g, J, _mul(zeta, D), D, norms, live)
        for r in range(R):
            if not live[r] and g[r] < 0:
                return _mul(zeta, D), False, iterations, _STATIONARY, flag
        Hq = np.zeros((nz, nz))
        for i in range(nz):
            Hq[i, i] = Hs[i]
        any_lam = False
        for r in range(R):
            if lam[r] > 0:
                any_lam = True
        if curved and have_lam and any_lam:
            # the rows' Hessians in scaled variables (HostEvaluator.hessians)
            z = _mul(zeta, D)
            for p in range(offsets.shape[0]):
                for i in range(nz):
                    Zh[p, i] = z[i] + offsets[p, i] * D[i]
            if not _rows(rows, x, k, Zh, aux, P, Gh, xs):
                return _mul(zeta, D), False, iterations, _RAISED, 0
            M = np.zeros((nz, nz))
            s2 = hess_step * hess_step
            for r in range(R):
                if lam[r] == 0.0:
                    continue
                for i in range(nz):
                    v = (Gh[1 + 2 * i, r] + Gh[2 + 2 * i, r] - 2.0 * Gh[0, r]) / s2
                    M[i, i] -= lam[r] * (v if abs(v) < np.inf else 0.0)
                base = 1 + 2 * nz
                for q in range(pairs.shape[0]):
                    i, j = pairs[q, 0], pairs[q, 1]
                    a_, b_ = Gh[base + 4 * q, r], Gh[base + 4 * q + 1, r]
                    c_, d_ = Gh[base + 4 * q + 2, r], Gh[base + 4 * q + 3, r]
                    v = (a_ - b_ - c_ + d_) / (4.0 * s2)
                    v = v if abs(v) < np.inf else 0.0
                    M[i, j] -= lam[r] * v
                    M[j, i] -= lam[r] * v
            Mp = _psd(M)
            for i in range(nz):
                for j in range(nz):
                    Hq[i, j] += Mp[i, j]
        grad_f = np.empty(nz)
        for i in range(nz):
            grad_f[i] = Hs[i] * zeta[i] + fs[i]
        rhs0 = np.empty(nz)
        for i in range(nz):
            s = 0.0
            for j in range(nz):
                s += Hq[i, j] * zeta[j]
            rhs0[i] = grad_f[i] - s
        flag = -1
        shift = 0.0
        zs = zeta
        lq = lam
        bs = np.empty(b.shape[0])
        for si in range(first_shift, 3):
            shift = shifts[si]
            for j in range(b.shape[0]):
                bs[j] = b[j] + shift
            flag, zs, lq = _solve(qp, settings, Hq, rhs0, A, bs, lbs, ubs)
            iterations += 1
            if flag != -1:
                break
        optimal = flag == 1 or flag == 2
        if optimal:
            for si in range(3):
                if shifts[si] == shift:
                    first_shift = si
                    break
        b = bs
        restoring = False
        if flag == -1:
            ok_mm, target = _min_max_violation(qp, settings, A, b, lbs, ubs, zeta)
            if not ok_mm:
                return _mul(zeta, D), False, iterations, _QP_FAILURE, flag
            restoring = True
        elif not optimal:
            return _mul(zeta, D), False, iterations, _SOLVER, flag
        else:
            target = zs
            lam = np.zeros(R)
            n_live = 0
            top = 0.0
            for r in range(R):
                if live[r]:
                    lam[r] = abs(lq[nz + n_live]) / norms[r]
                    n_live += 1
                top = max(top, lam[r] * row_scale[r])
            have_lam = True
            mu = max(mu, 2.0 * top)
        d = np.empty(nz)
        for i in range(nz):
            d[i] = target[i] - zeta[i]
        dmax = 0.0
        for i in range(nz):
            dmax = max(dmax, abs(d[i]))
        if dmax <= 1e-9 and not restoring:
            return _mul(zeta, D), True, iterations, _CONVERGED, flag
        for a in range(10):
            for i in range(nz):
                Zt[a, i] = (zeta[i] + alphas[a] * d[i]) * D[i]
        if not _rows(rows, x, k, Zt, aux, P, Gt, xs):
            return _mul(zeta, D), False, iterations, _RAISED, 0
        first_ok = -1
        one_g = np.empty((1, R))
        for r in range(R):
            one_g[0, r] = g[r]
        if restoring:
            _max_viol(one_g, row_scale, one)
            v0 = one[0]
            _max_viol(Gt, row_scale, vt)
            for a in range(10):
                if vt[a] < v0 * (1 - 1e-4 * alphas[a]):
                    first_ok = a
                    break
        else:
            z1 = np.empty((1, nz))
            for i in range(nz):
                z1[0, i] = zeta[i] * D[i]
            _merit(one_g, z1, D, Hs, fs, row_scale, mu, one)
            phi0 = one[0]
            _merit(Gt, Zt, D, Hs, fs, row_scale, mu, phit)
            viol0 = 0.0
            for r in range(R):
                viol0 += max(0.0, -g[r]) / row_scale[r]
            pred = 0.0
            for i in range(nz):
                pred += grad_f[i] * d[i]
            pred -= mu * viol0
            for a in range(10):
                if phit[a] <= phi0 + 1e-4 * alphas[a] * min(pred, 0.0):
                    first_ok = a
                    break
            if first_ok < 0:
                _max_viol(Gt, row_scale, vt)
                _max_viol(one_g, row_scale, one)
                for a in range(10):
                    if vt[a] <= one[0] and phit[a] <= phi0:
                        first_ok = a
                        break
        tiny = not restoring and dmax <= 1e-6
        if first_ok < 0 or (tiny and first_ok > 0):
            if tiny:
                return _mul(zeta, D), True, iterations, _RESOLUTION, flag
            why = _STALLED if restoring else _LINE_SEARCH
            return _mul(zeta, D), False, iterations, why, flag
        a = alphas[first_ok]
        step = 0.0
        for i in range(nz):
            zeta[i] = min(max(zeta[i] + a * d[i], lbs[i]), ubs[i])
            step = max(step, abs(a * d[i]))
        if step <= 1e-12:
            return _mul(zeta, D), False, iterations, _VANISHED, flag
        central_stencil(_mul(zeta, D), h, Zs)
        if not _rows(rows, x, k, Zs, aux, P, Gs, xs):
            return _mul(zeta, D), False, iterations, _RAISED, 0
        _difference_jacobian(Gs, h, J)
        for r in range(R):
            g[r] = Gs[0, r]
            if not abs(g[r]) < np.inf:
                return _mul(zeta, D), False, iterations, _DOMAIN, flag
    return _mul(zeta, D), False, iterations, _LIMIT, flag


def load() -> None:
    """Load :func:`sqp_kernel` (from Numba's cache, or compiling it on a new machine) before
    a step needs it."""
    t = numba.types
    v, m = t.float64[::1], t.float64[:, ::1]
    f, i = t.float64, t.int64
    sqp_kernel.compile(
        (i, v, i, v, v, v, v, v, v, v, v, v, f, f, f, f, m, t.int64[:, ::1], i, t.boolean, i, i, v)
    )
