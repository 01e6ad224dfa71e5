"""The SQP of a filter step: one Numba function, whatever the engine.

:func:`sqp_kernel` runs sequential quadratic programming with an exact-penalty line search
from one start. Each iteration linearises the true rows by a tangent stencil at the iterate
(:func:`tangent`), adds the rows' curvature weighted by the last multipliers
(finite-difference Hessians, made positive semidefinite: :func:`lagrangian_hessian`) to the
cost's Hessian, and solves the QP with DAQP, its rows shifted inward first
(:func:`shifted_qp`). When the linearisation admits no point, a restoration step minimises the
largest linearised violation instead (:func:`min_max_step`). Steps are accepted by an Armijo
test on the l1 merit ``cost + mu sum_j max(0, -g_j) / row_scale_j`` (:func:`line_search`).
It works in scaled variables ``zeta = z / D`` on rows normalised by their local gradient, so
that every number it compares is a distance in scaled inputs (free of the rows' units).

Where the rows' exact Jacobian is known (:mod:`dtcbf.engines.derivatives`), the tangent comes
from a C entry ``int64 jac(double *x, int64 k, double *z, double *aux, int64 n_aux, double *P,
int64 n_P, double *g, double *J)`` (rows ``g``, Jacobian ``J`` row-major; 1 when it raised)
instead of the stencil (:func:`tangent`); ``jac = 0``: the stencil.

The rows come from a C entry of :mod:`dtcbf.engines.compiled.rows_abi`'s signature: on the
compiled engine the filter's rows kernel (``c_entry``), on the host engine a ctypes callback
into :meth:`~dtcbf.engines.host.HostEvaluator.rows`; DAQP through its C entry
(:mod:`dtcbf.solvers.daqp_native`), or a ctypes callback into ``daqp.solve`` of the same ABI when
that entry is off. Both are addresses (runtime data), so the kernel is compiled once per
machine into Numba's cache. :func:`dtcbf.solvers.sqp.sqp` picks the entries and calls it; the
compiled first pass (:mod:`dtcbf.engines.compiled.first_pass`) calls it directly.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
from numba import carray

from ..engines.compiled.rows_abi import call_address, float_pointer, int_pointer, rows_ok
from ..engines.compiled.shipped import cfunc, ship_module
from ..numerics import HELPER_JIT, central_stencil, normalise_rows
from .daqp_native import solve_ge

__all__ = [
    "sqp_kernel", "load", "entry", "ENTRY_SIGNATURE", "tangent", "tangent_jacobian",
    "lagrangian_hessian", "row_curvature", "psd", "shifted_qp", "daqp_solve", "solved",
    "min_max_step", "multipliers", "line_search", "merit", "max_violation", "REASONS",
    "SOLVER_FAILED", "RAISED", "CONVERGED_STEP", "TINY_STEP", "VANISHED_STEP", "ARMIJO",
    "HALVINGS", "RELAXATION", "INITIAL_PENALTY", "PENALTY_FACTOR", "MIN_MAX_T_HESSIAN",
    "MIN_MAX_REGULARISATION"
]  # fmt: skip

#: The QP step's largest scaled component at or below which SQP has converged (a KKT point
#: of the true problem to that accuracy).
CONVERGED_STEP = 1e-9
#: A QP step at or below this (its largest scaled component) is under the resolution of the
#: finite-difference model: when the line search rejects or damps it, the iterate is a KKT
#: point to that resolution (taking such steps creeps along a boundary by 1e-8 per QP: one
#: step of the adaptive arm took 80 QPs doing so).
TINY_STEP = 1e-6
#: An accepted step at or below this (its largest scaled component): the steps vanished.
VANISHED_STEP = 1e-12
#: Armijo's constant: a step of length ``a`` is accepted when the merit falls by at least
#: ``ARMIJO * a`` times the decrease the QP predicts.
ARMIJO = 1e-4
#: The line search tries the step lengths ``1, 1/2, ..., 1/2^(HALVINGS - 1)``.
HALVINGS = 10
#: The QP's rows are kept ``margin * tol`` inside their boundaries; where that admits no
#: point, on them; then relaxed by ``RELAXATION * tol`` (a fraction of what the check allows).
RELAXATION = 0.5
#: The l1 merit's penalty ``mu`` starts here and is raised to ``PENALTY_FACTOR`` times the
#: largest multiplier (scaled by its row's scale) whenever that is more (an exact penalty
#: needs ``mu`` above every multiplier).
INITIAL_PENALTY = 1.0
PENALTY_FACTOR = 2.0
#: The min-max-violation QP's cost: ``t^2`` (its Hessian ``MIN_MAX_T_HESSIAN``) plus
#: ``MIN_MAX_REGULARISATION / 2`` times ``|zeta - zeta_ref|^2``, only to make its solution
#: unique.
MIN_MAX_T_HESSIAN = 2.0
MIN_MAX_REGULARISATION = 1e-10

#: What the integer reason of :func:`sqp_kernel` means.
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
    "the rows entry raised",
)
_CONVERGED, _RESOLUTION, _NOT_FINITE, _STATIONARY, _QP_FAILURE, _SOLVER = range(6)
SOLVER_FAILED = _SOLVER  # the reason whose text is DAQP's message for the returned flag
_STALLED, _LINE_SEARCH, _VANISHED, _DOMAIN, _LIMIT, _RAISED = range(6, 12)
RAISED = _RAISED  # the rows entry returned 1: the caller reports why


@numba.njit(**HELPER_JIT)
def psd(M):  # type: ignore[no-untyped-def]
    """The positive-semidefinite part of the symmetric part of ``M``."""
    n = M.shape[0]
    S = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            S[i, j] = 0.5 * (M[i, j] + M[j, i])
    w, V = np.linalg.eigh(S)
    out = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            s = 0.0
            for c in range(n):
                s += V[i, c] * max(w[c], 0.0) * V[j, c]
            out[i, j] = s
    return out


@numba.njit(**HELPER_JIT)
def daqp_solve(qp, settings, H, f, A, b, lbs, ubs):  # type: ignore[no-untyped-def]
    """DAQP (its entry at address ``qp``) on ``min 0.5 x'Hx + f'x  s.t.  lbs <= x <= ubs,
    A x >= b``: ``(flag, x, lam)``."""
    x = np.empty(f.shape[0])
    lam = np.empty(f.shape[0] + A.shape[0])
    flag, _ = solve_ge(qp, settings, H, f, A, b, lbs, ubs, x, lam)
    return flag, x, lam


@numba.njit(**HELPER_JIT)
def solved(flag):  # type: ignore[no-untyped-def]
    """Whether DAQP's exit ``flag`` is an optimum (soft constraints relaxed or not)."""
    return flag == 1 or flag == 2


@numba.njit(**HELPER_JIT)
def min_max_step(qp, settings, A, b, lbs, ubs, zeta_ref):  # type: ignore[no-untyped-def]
    """:func:`dtcbf.solvers.sqp.min_max_violation` with every row soft and no caps, by DAQP
    alone: ``(ok, zeta)``."""
    nz, nl = A.shape[1], A.shape[0]
    H = np.zeros((nz + 1, nz + 1))
    f = np.zeros(nz + 1)
    for i in range(nz):
        H[i, i] = MIN_MAX_REGULARISATION
        f[i] = -MIN_MAX_REGULARISATION * zeta_ref[i]
    H[nz, nz] = MIN_MAX_T_HESSIAN
    A1 = np.empty((nl, nz + 1))
    for r in range(nl):
        for c in range(nz):
            A1[r, c] = A[r, c]
        A1[r, nz] = 1.0
    lo = np.empty(nz + 1)
    hi = np.empty(nz + 1)
    for i in range(nz):
        lo[i] = lbs[i]
        hi[i] = ubs[i]
    lo[nz] = 0.0
    hi[nz] = np.inf
    flag, z, _ = daqp_solve(qp, settings, H, f, A1, b, lo, hi)
    out = np.empty(nz)
    for i in range(nz):
        out[i] = min(max(z[i], lbs[i]), ubs[i])
    return solved(flag), out


@numba.njit(**HELPER_JIT)
def merit(G, Z, D, Hs, fs, row_scale, mu, out):  # type: ignore[no-untyped-def]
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


@numba.njit(**HELPER_JIT)
def max_violation(G, row_scale, out):  # type: ignore[no-untyped-def]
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


@numba.njit(**HELPER_JIT)
def tangent_jacobian(G, h, J):  # type: ignore[no-untyped-def]
    """:func:`dtcbf.engines.host.difference_jacobian` from the tangent stencil's rows ``G``
    (the centre, then ``+h_i e_i``, then ``-h_i e_i``): the Jacobian into ``J``."""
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


@numba.njit(**HELPER_JIT)
def tangent(rows, jac, x, k, aux, P, z, h, Zs, Gs, J, xs):  # type: ignore[no-untyped-def]
    """The rows at ``z`` into ``Gs[0]`` and their Jacobian into ``J``: from the exact entry
    ``jac`` when given (nonzero), else by the tangent stencil at ``z`` (half-widths ``h``,
    into ``Zs``, its rows into ``Gs``); ``False`` when the entry raised."""
    if jac != 0:
        g0 = Gs[0]
        status = call_address(jac, (
            x.ctypes.data, k, z.ctypes.data, aux.ctypes.data, aux.shape[0], P.ctypes.data,
            P.shape[0], g0.ctypes.data, J.ctypes.data,
        ))  # fmt: skip
        return status == 0
    central_stencil(z, h, Zs)
    if not rows_ok(rows, x, k, Zs, aux, P, Gs, xs):
        return False
    tangent_jacobian(Gs, h, J)
    return True


@numba.njit(**HELPER_JIT)
def row_curvature(Gh, lam, hess_step, pairs, nz):  # type: ignore[no-untyped-def]
    """``-sum_j lam_j hess g_j`` in scaled variables from the rows ``Gh`` of the Hessian
    stencil (:meth:`~dtcbf.engines.host.HostEvaluator.hessians`: the centre, ``+-e_i``, then
    the four corners of each of the variable ``pairs``, ``hess_step`` wide); a non-finite
    difference counts as zero."""
    M = np.zeros((nz, nz))
    s2 = hess_step * hess_step
    base = 1 + 2 * nz
    for r in range(Gh.shape[1]):
        if lam[r] == 0.0:
            continue
        for i in range(nz):
            v = (Gh[1 + 2 * i, r] + Gh[2 + 2 * i, r] - 2.0 * Gh[0, r]) / s2
            M[i, i] -= lam[r] * (v if abs(v) < np.inf else 0.0)
        for q in range(pairs.shape[0]):
            i, j = pairs[q, 0], pairs[q, 1]
            a_, b_ = Gh[base + 4 * q, r], Gh[base + 4 * q + 1, r]
            c_, d_ = Gh[base + 4 * q + 2, r], Gh[base + 4 * q + 3, r]
            v = (a_ - b_ - c_ + d_) / (4.0 * s2)
            v = v if abs(v) < np.inf else 0.0
            M[i, j] -= lam[r] * v
            M[j, i] -= lam[r] * v
    return M


@numba.njit(**HELPER_JIT)
def lagrangian_hessian(  # type: ignore[no-untyped-def]
    rows, x, k, aux, P, z, D, Hs, lam, curved, hess_step, offsets, pairs, Zh, Gh, xs
):
    """The QP's Hessian at ``z``: the cost's ``diag(Hs)``, plus, for ``curved`` rows with a
    positive multiplier in ``lam``, the positive-semidefinite part of the rows' curvature
    (:func:`row_curvature` on the Hessian stencil ``offsets``, evaluated into ``Zh``/``Gh``).
    ``(ok, Hq)``: ``ok`` is ``False`` when the rows entry raised."""
    nz = D.shape[0]
    Hq = np.zeros((nz, nz))
    for i in range(nz):
        Hq[i, i] = Hs[i]
    any_lam = False
    for r in range(lam.shape[0]):
        if lam[r] > 0:
            any_lam = True
    if not (curved and any_lam):
        return True, Hq
    for p in range(offsets.shape[0]):
        for i in range(nz):
            Zh[p, i] = z[i] + offsets[p, i] * D[i]
    if not rows_ok(rows, x, k, Zh, aux, P, Gh, xs):
        return False, Hq
    Mp = psd(row_curvature(Gh, lam, hess_step, pairs, nz))
    for i in range(nz):
        for j in range(nz):
            Hq[i, j] += Mp[i, j]
    return True, Hq


@numba.njit(**HELPER_JIT)
def shifted_qp(qp, settings, Hq, grad_f, zeta, A, b, lbs, ubs, shifts, first):  # type: ignore[no-untyped-def]
    """The QP step's problem ``min 0.5 d'Hq d + grad_f'd`` in ``zeta + d`` with the rows
    ``A zeta' >= b + shift``, for the ``shifts`` from index ``first`` on until one admits a
    point (rows kept ``margin * tol`` inside; where that admits nothing -- rows tight
    against each other, a feasible set that is a single point along some direction -- on the
    boundary, then relaxed). ``(flag, zeta', lam, b + shift, first', qps)``: ``first'`` the
    index of the shift an optimum needed (kept: retrying the margin at every iteration would
    double the QPs; a point converged without it tries it once more), else ``first``."""
    nz = zeta.shape[0]
    rhs0 = np.empty(nz)
    for i in range(nz):
        s = 0.0
        for j in range(nz):
            s += Hq[i, j] * zeta[j]
        rhs0[i] = grad_f[i] - s
    flag = -1
    shift = 0.0
    zs = zeta
    lq = np.empty(0)
    bs = np.empty(b.shape[0])
    qps = 0
    for si in range(first, shifts.shape[0]):
        shift = shifts[si]
        for j in range(b.shape[0]):
            bs[j] = b[j] + shift
        flag, zs, lq = daqp_solve(qp, settings, Hq, rhs0, A, bs, lbs, ubs)
        qps += 1
        if flag != -1:
            break
    if solved(flag):
        for si in range(shifts.shape[0]):
            if shifts[si] == shift:
                first = si
                break
    return flag, zs, lq, bs, first, qps


@numba.njit(**HELPER_JIT)
def multipliers(lq, live, norms, row_scale, nz, mu):  # type: ignore[no-untyped-def]
    """The rows' multipliers from the QP's (``lq``: the bounds', then the live rows'), in the
    rows' own units, and the penalty raised to twice the largest scaled one: ``(lam, mu)``."""
    R = live.shape[0]
    lam = np.zeros(R)
    n_live = 0
    top = 0.0
    for r in range(R):
        if live[r]:
            lam[r] = abs(lq[nz + n_live]) / norms[r]
            n_live += 1
        top = max(top, lam[r] * row_scale[r])
    return lam, max(mu, PENALTY_FACTOR * top)


@numba.njit(**HELPER_JIT)
def line_search(g, Gt, Zt, zeta, D, Hs, fs, row_scale, mu, grad_f, d, alphas, restoring):  # type: ignore[no-untyped-def]
    """The first step length ``alphas[a]`` whose rows ``Gt`` at ``Zt`` are accepted, ``a``
    (``-1``: none). Restoring: the largest violation falls by Armijo's fraction. Otherwise
    Armijo's test on the merit against the decrease the QP step ``d`` predicts; failing
    every length, a second chance: a step that reduces the violation and does not raise the
    merit."""
    R, n = g.shape[0], alphas.shape[0]
    one_g = np.empty((1, R))
    for r in range(R):
        one_g[0, r] = g[r]
    one = np.empty(1)
    vt = np.empty(n)
    if restoring:
        max_violation(one_g, row_scale, one)
        max_violation(Gt, row_scale, vt)
        for a in range(n):
            if vt[a] < one[0] * (1 - ARMIJO * alphas[a]):
                return a
        return -1
    z1 = np.empty((1, D.shape[0]))
    for i in range(D.shape[0]):
        z1[0, i] = zeta[i] * D[i]
    merit(one_g, z1, D, Hs, fs, row_scale, mu, one)
    phi0 = one[0]
    phit = np.empty(n)
    merit(Gt, Zt, D, Hs, fs, row_scale, mu, phit)
    viol0 = 0.0
    for r in range(R):
        viol0 += max(0.0, -g[r]) / row_scale[r]
    pred = 0.0
    for i in range(D.shape[0]):
        pred += grad_f[i] * d[i]
    pred -= mu * viol0
    for a in range(n):
        if phit[a] <= phi0 + ARMIJO * alphas[a] * min(pred, 0.0):
            return a
    max_violation(Gt, row_scale, vt)
    max_violation(one_g, row_scale, one)
    for a in range(n):
        if vt[a] <= one[0] and phit[a] <= phi0:
            return a
    return -1


@numba.njit(**HELPER_JIT)
def _start(z_start, D, lbs, ubs):  # type: ignore[no-untyped-def]
    """The start in scaled variables, clipped into the bounds (a non-finite entry: 0)."""
    zeta = np.empty(D.shape[0])
    for i in range(D.shape[0]):
        v = min(max(z_start[i] / D[i], lbs[i]), ubs[i])
        zeta[i] = v if abs(v) < np.inf else 0.0
    return zeta


@numba.njit(**HELPER_JIT)
def _finite_rows(Gs, g):  # type: ignore[no-untyped-def]
    """The stencil's centre row ``Gs[0]`` into ``g``; whether it is finite."""
    finite = True
    for r in range(g.shape[0]):
        g[r] = Gs[0, r]
        if not abs(g[r]) < np.inf:
            finite = False
    return finite


@numba.njit(**HELPER_JIT)
def _prepare_rows(J, g, zeta, D, norms, live):  # type: ignore[no-untyped-def]
    """The linearisation's rows ``A zeta' >= b`` (non-finite Jacobian entries zeroed first);
    ``(A, b, stationary)``: ``stationary`` when a violated row has no gradient."""
    for r in range(J.shape[0]):
        for i in range(J.shape[1]):
            if not abs(J[r, i]) < np.inf:
                J[r, i] = 0.0
    A, b = normalise_rows(g, J, _mul(zeta, D), D, norms, live)
    stationary = False
    for r in range(g.shape[0]):
        if not live[r] and g[r] < 0:
            stationary = True
    return A, b, stationary


@numba.njit(error_model="numpy", cache=True)
def sqp_kernel(  # type: ignore[no-untyped-def]
    rows, jac, x, k, aux, P, z_start, D, lbs, ubs, Hs, fs, row_scale, tol, margin, grad_step,
    hess_step, offsets, pairs, max_iter, curved, horizon, qp, settings,
):  # fmt: skip
    """SQP (module docstring) from ``z_start`` with the rows entry at address ``rows``
    (its ``x``, ``k``, ``aux``, ``P``), the exact tangent's at ``jac`` (0: none) and DAQP's
    at ``qp`` (with ``settings``); the Hessian stencil's ``offsets`` and variable ``pairs`` as
    :meth:`~dtcbf.engines.host.HostEvaluator.hessian_stencil_arrays` gives them. Returns ``(z,
    converged, iterations, reason, flag)``: ``reason`` an index into :data:`REASONS`,
    ``flag`` DAQP's last exit flag (its message when the QP solver failed)."""
    nz, R = D.shape[0], row_scale.shape[0]
    xs = np.empty((horizon + 1, x.shape[0]))  # the rows entry's prediction: not read here
    zeta = _start(z_start, D, lbs, ubs)
    mu, lam, iterations, flag, again = INITIAL_PENALTY, np.zeros(R), 0, 0, True
    first = np.int64(0)  # not the literal 0: shifted_qp is compiled for an int64 only
    alphas = np.empty(HALVINGS)
    for a in range(HALVINGS):
        alphas[a] = 0.5**a
    shifts = np.array([margin * tol, 0.0, -RELAXATION * tol])
    h = np.empty(nz)
    for i in range(nz):
        h[i] = grad_step * D[i]
    Zs, Gs = np.empty((1 + 2 * nz, nz)), np.empty((1 + 2 * nz, R))
    J, g = np.empty((R, nz)), np.empty(R)
    Zh, Gh = np.empty((offsets.shape[0], nz)), np.empty((offsets.shape[0], R))
    Zt, Gt = np.empty((HALVINGS, nz)), np.empty((HALVINGS, R))
    norms, live = np.empty(R), np.empty(R, dtype=np.bool_)
    reason = _LIMIT  # one exit, after the loop (the kernel stays small enough to optimise)
    for it in range(max_iter + 1):  # the tangent at the start, then after each step
        if not tangent(rows, jac, x, k, aux, P, _mul(zeta, D), h, Zs, Gs, J, xs):
            reason, flag = _RAISED, 0
            break
        if not _finite_rows(Gs, g):
            reason = _NOT_FINITE if it == 0 else _DOMAIN
            break
        if it == max_iter:
            break
        A, b, stationary = _prepare_rows(J, g, zeta, D, norms, live)
        if stationary:
            reason = _STATIONARY
            break
        ok, Hq = lagrangian_hessian(
            rows, x, k, aux, P, _mul(zeta, D), D, Hs, lam, curved, hess_step, offsets, pairs,
            Zh, Gh, xs,
        )  # fmt: skip
        if not ok:
            reason, flag = _RAISED, 0
            break
        grad_f = np.empty(nz)
        for i in range(nz):
            grad_f[i] = Hs[i] * zeta[i] + fs[i]
        flag, target, lq, b, first, qps = shifted_qp(
            qp, settings, Hq, grad_f, zeta, A, b, lbs, ubs, shifts, first
        )
        iterations += qps
        restoring = flag == -1
        if restoring:
            ok, target = min_max_step(qp, settings, A, b, lbs, ubs, zeta)
            if not ok:
                reason = _QP_FAILURE
                break
        elif not solved(flag):
            reason = _SOLVER
            break
        else:
            lam, mu = multipliers(lq, live, norms, row_scale, nz, mu)
        d = np.empty(nz)
        dmax = 0.0
        for i in range(nz):
            d[i] = target[i] - zeta[i]
            dmax = max(dmax, abs(d[i]))
        if dmax <= CONVERGED_STEP and not restoring:
            if first == 0 or not again:
                reason = _CONVERGED
                break
            first, again = np.int64(0), False  # converged without the back-off: try it again
            continue
        for a in range(HALVINGS):
            for i in range(nz):
                Zt[a, i] = (zeta[i] + alphas[a] * d[i]) * D[i]
        if not rows_ok(rows, x, k, Zt, aux, P, Gt, xs):
            reason, flag = _RAISED, 0
            break
        first_ok = line_search(g, Gt, Zt, zeta, D, Hs, fs, row_scale, mu, grad_f, d, alphas,
                               restoring)  # fmt: skip
        tiny = not restoring and dmax <= TINY_STEP
        if first_ok < 0 or (tiny and first_ok > 0):
            # tiny: the merit's change is rounding, the model's KKT point (its QP's, whole)
            reason = _RESOLUTION if tiny else (_STALLED if restoring else _LINE_SEARCH)
            zeta = _start(_mul(target, D), D, lbs, ubs) if tiny else zeta
            break
        a = alphas[first_ok]
        step = 0.0
        for i in range(nz):
            zeta[i] = min(max(zeta[i] + a * d[i], lbs[i]), ubs[i])
            step = max(step, abs(a * d[i]))
        if step <= VANISHED_STEP:
            reason = _VANISHED
            break
    return _mul(zeta, D), reason <= _RESOLUTION, iterations, reason, flag


def _entry(  # type: ignore[no-untyped-def]
    rows, jac, x, nx, k, aux, naux, P, nP, z_start, D, lbs, ubs, Hs, fs, nz, row_scale, nrows, tol,
    margin, grad_step, hess_step, offsets, n_off, pairs, n_pairs, max_iter, curved, horizon,
    qp, settings, n_settings, z_out, ints_out,
):  # fmt: skip
    """:func:`sqp_kernel` behind a C entry (:func:`entry`): arrays by address and size, the
    point into ``z_out`` and ``(converged, iterations, reason, flag)`` into ``ints_out``."""
    fp, ip = float_pointer, int_pointer
    z, converged, iterations, reason, flag = sqp_kernel(
        rows, jac, carray(fp(x), (nx,)), k, carray(fp(aux), (naux,)), carray(fp(P), (nP,)),
        carray(fp(z_start), (nz,)), carray(fp(D), (nz,)), carray(fp(lbs), (nz,)),
        carray(fp(ubs), (nz,)), carray(fp(Hs), (nz,)), carray(fp(fs), (nz,)),
        carray(fp(row_scale), (nrows,)), tol, margin, grad_step, hess_step,
        carray(fp(offsets), (n_off, nz)), carray(ip(pairs), (n_pairs, 2)), max_iter, curved != 0,
        horizon, qp, carray(fp(settings), (n_settings,)),
    )  # fmt: skip
    out = carray(fp(z_out), (nz,))
    for i in range(nz):
        out[i] = z[i]
    ints = carray(ip(ints_out), (4,))
    ints[0] = 1 if converged else 0
    ints[1] = iterations
    ints[2] = reason
    ints[3] = flag
    return 0


_I, _F = numba.types.int64, numba.types.float64
#: :func:`_entry`'s C signature: int64s (addresses, sizes, flags) but the four floats.
ENTRY_SIGNATURE = _I(*([_I] * 18), _F, _F, _F, _F, *([_I] * 12))
_ENTRY: list[Any] = []


def load() -> None:
    """Load :func:`sqp_kernel` and its C entry (from a cache, or compiled) before a step."""
    t = numba.types
    v, m, f, i = t.float64[::1], t.float64[:, ::1], t.float64, t.int64
    sqp_kernel.compile(
        (i, i, v, i, *(v,) * 9, f, f, f, f, m, t.int64[:, ::1], i, t.boolean, i, i, v)
    )
    if not _ENTRY:
        _ENTRY.append(cfunc(ENTRY_SIGNATURE, _entry, error_model="numpy"))


def entry() -> int:
    """The address of :func:`sqp_kernel`'s C entry, loaded first: the compiled first pass calls
    the SQP through it (``rows_abi.call_address``), so as not to compile the SQP's code again."""
    load()
    return int(_ENTRY[0].address)


ship_module(globals())  # the shipped fallback of Numba's cache (engines.compiled.shipped)
