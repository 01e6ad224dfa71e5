"""The compiled engine's first pass of a step, in one call: probe, exact QP and check.

A step of :class:`~dtcbf.filter.SafetyFilter` starts with the same work whatever its rows:
the context (the clipped target ``z0``, the scaled cost), the probe (the rows at ``z0``, the
wide stencil and the random probes: the linear model, which rows are affine, each row's
scale); then, when every row is affine, the exact QP and the check of its solution, and when
a row is curved, the QP of the affine rows alone, SQP from the clipped nominal (the search's
first start, :mod:`dtcbf.solvers.sqp_compiled`) and the full check of its end point. On the
compiled engine that work is one Numba function (:func:`first_pass`), compiled once per
machine, calling the filter's rows kernel through its C entry (:mod:`dtcbf.engines.compiled.rows_abi`) and DAQP
through its own (:mod:`dtcbf.solvers.daqp_native`): the same arithmetic, in the same order,
as the filter's Python path, so the two give the same ``u`` bit for bit (tested).

Its outcome is one of

* :data:`SOLVED`: every row affine, the QP (rows tightened by the margin) optimal, and its
  solution passed the check of :func:`dtcbf.filter.verify.verify` (with the affine rows' gradients);
  or a curved row, SQP from the clipped nominal converged, and its end point passed the full
  check: the step is decided, exactly as the Python path decides it;
* :data:`PROBED`: the probe is complete, the rest is not decided here (a QP that is not
  optimal, a point that failed the check, affine rows that admit no point, SQP that did not
  converge): the filter's Python path carries on from the probe, without evaluating it again;
* :data:`REDO`: the probe left the finite range, ``x`` or ``u_nom`` is not finite, or the
  rows kernel raised (the Python path checks the inputs, repeats the probe on the host and
  reports what it finds).
"""

from __future__ import annotations

import numba
import numpy as np

from ...numerics import (
    HELPER_JIT,
    affinity_kernel,
    backoff_data,
    backoff_trust,
    clip_to_box,
    normalise_rows,
    probe_design,
    rounding_noise,
    rounding_step,
    row_norms_kernel,
    row_scale,
    rows_hold,
    slacks_raised,
    stencil_jacobian,
)
from ...solvers.sqp_compiled import RAISED, TINY_STEP, daqp_solve, solved, tangent_jacobian
from .rows_abi import call_address
from .rows_abi import rows_ok as _rows
from .shipped import ship_module

__all__ = [
    "SOLVED",
    "PROBED",
    "REDO",
    "Layout",
    "spans",
    "first_pass",
    "batch_step",
    "load",
    "load_batch",
]

SOLVED, PROBED, REDO = 0, 1, 2


class Layout:
    """Where the first pass writes each of its outputs in its one float buffer (one array
    crosses back to Python: returning fifteen costs 5 us). Each output's span is an attribute
    (a ``slice``)."""

    NAMES = ("z0", "target", "fs", "zc", "excess", "g0", "curvature", "scales", "g", "tols",
             "norms", "affine", "rows_ok", "J", "xs", "summary")  # fmt: skip

    z0: slice
    target: slice
    fs: slice
    zc: slice
    excess: slice
    g0: slice
    curvature: slice
    scales: slice
    g: slice
    tols: slice
    norms: slice
    affine: slice
    rows_ok: slice
    J: slice
    xs: slice
    summary: slice  # the result's violation, input violation, QPs and starts, when SOLVED

    def __init__(self, nz: int, nrows: int, horizon: int, nx: int, nu: int) -> None:
        self.nz, self.nrows, self.horizon, self.nx = nz, nrows, horizon, nx
        off = spans.py_func(nz, nrows, horizon, nx)
        for i, name in enumerate(self.NAMES):
            setattr(self, name, slice(off[i], off[i + 1]))
        self.size = off[-1]

    def probe(self, out: np.ndarray) -> tuple[np.ndarray, ...]:
        """``(g0, J, affine, curvature, scales)`` as :meth:`SafetyFilter._probe` returns them."""
        return (
            out[self.g0], out[self.J].reshape(self.nrows, self.nz), out[self.affine] > 0.5,
            out[self.curvature], out[self.scales],
        )  # fmt: skip


_CHECK = 3  # decide: a candidate to evaluate and check
_CURVED = 4  # decide: a curved row, and no constant one violated: the search's first start


@numba.njit(inline="always")
def spans(nz, nrows, horizon, nx):  # type: ignore[no-untyped-def]
    """Where each output of :class:`Layout`'s ``NAMES`` starts in the buffer, and its end
    (17 offsets, a tuple of integers: no allocation in the hot path): the one description of
    the buffer, read by :class:`Layout` (Python), :func:`_views`, :func:`_prepare` and
    :func:`batch_step` (compiled). Sizes: ``nz`` for the first five, ``nrows`` for the next
    eight, then ``J`` ``(nrows, nz)``, ``xs`` ``(horizon + 1, nx)`` and the summary (4)."""
    R, a = nrows, 5 * nz
    b = a + 8 * R
    c = b + R * nz
    d = c + (horizon + 1) * nx
    return (0, nz, 2 * nz, 3 * nz, 4 * nz, a, a + R, a + 2 * R, a + 3 * R, a + 4 * R,
            a + 5 * R, a + 6 * R, a + 7 * R, b, c, d, d + 4)  # fmt: skip


@numba.njit(**HELPER_JIT)
def _views(out, nz, nrows, horizon, nx):  # type: ignore[no-untyped-def]
    """The outputs' views into ``out``, in :class:`Layout`'s order (at :func:`spans`)."""
    o = spans(nz, nrows, horizon, nx)
    return (
        out[o[0] : o[1]], out[o[1] : o[2]], out[o[2] : o[3]], out[o[3] : o[4]],
        out[o[4] : o[5]], out[o[5] : o[6]], out[o[6] : o[7]], out[o[7] : o[8]],
        out[o[8] : o[9]], out[o[9] : o[10]], out[o[10] : o[11]], out[o[11] : o[12]],
        out[o[12] : o[13]], out[o[13] : o[14]].reshape((nrows, nz)),
        out[o[14] : o[15]].reshape((horizon + 1, nx)), out[o[15] : o[16]],
    )  # fmt: skip


@numba.njit(**HELPER_JIT)
def _prepare(x, u_nom, x_target, lower, upper, far_lower, far_upper, D, cost_r, R, nrows,  # type: ignore[no-untyped-def]
             horizon):  # fmt: skip
    """The inputs' check, the context (``SafetyFilter._context``) and the probe points:
    ``(ok, out, Z, G, xs)``."""
    nz = D.shape[0]
    nu = u_nom.shape[0]
    nx = x.shape[0]
    out = np.zeros(spans(nz, nrows, horizon, nx)[-1])
    Z = np.empty((1 + 2 * nz + 2 * R.shape[0], nz))
    G = np.empty((Z.shape[0], nrows))
    xs = np.empty((horizon + 1, nx))
    for i in range(nx):  # the inputs were not checked on the Python side
        if not abs(x[i]) < np.inf:
            return False, out, Z, G, xs
    for i in range(nu):
        if not abs(u_nom[i]) < np.inf:
            return False, out, Z, G, xs
    v = _views(out, nz, nrows, horizon, nx)
    z0, target, fs = v[0], v[1], v[2]
    for i in range(nz):
        t = u_nom[i] if i < nu else x_target[i - nu]
        z0[i] = min(max(t, lower[i]), upper[i])
        t = min(max(t, far_lower[i]), far_upper[i])
        target[i] = t
        fs[i] = -cost_r[i] * (t / D[i])
    probe_design(z0, D, lower, upper, R, Z)
    return True, out, Z, G, xs


@numba.njit(**HELPER_JIT)
def _decide(out, Z, G, nx, lower, upper, D, H, margin, tol, affine_tol, horizon, qp, settings):  # type: ignore[no-untyped-def]
    """The probe (``SafetyFilter._probe``) from the rows ``G`` at ``Z``, and, when every row
    is affine, the exact QP and the candidate clipped into the box: ``(outcome, Z1, xs)`` with
    the candidate in ``Z1`` when the outcome is ``_CHECK``, and the view of ``out`` its
    prediction is written to."""
    nz = D.shape[0]
    nrows = G.shape[1]
    (z0, _, fs, zc, excess, g0, curvature, scales, _, _, norms, affine_f, _, J, xs,
     _) = _views(out, nz, nrows, horizon, nx)  # fmt: skip
    Z1 = np.empty((1, nz))
    for r in range(nrows):
        g0[r] = G[0, r]
        if not abs(g0[r]) < np.inf:
            return REDO, Z1, xs
    if not stencil_jacobian(G, D, J):
        return REDO, Z1, xs
    affine = np.empty(nrows, dtype=np.bool_)
    affinity_kernel(g0, J, z0, D, Z[1:], G[1:], affine_tol, affine, curvature)
    row_scale(G, J, D, scales)
    for r in range(nrows):
        affine_f[r] = 1.0 if affine[r] else 0.0
    live = np.empty(nrows, dtype=np.bool_)
    A, b = normalise_rows(g0, J, z0, D, norms, live)
    curved = False
    for r in range(nrows):
        if affine[r] and not live[r] and g0[r] < 0:
            return PROBED, Z1, xs  # a constant row violated: the Python path decides it
        curved = curved or not affine[r]
    if curved:
        return _CURVED, Z1, xs
    # the exact QP, rows tightened by the margin (solve_qp)
    lbs = np.empty(nz)
    ubs = np.empty(nz)
    for i in range(nz):
        lbs[i] = lower[i] / D[i]
        ubs[i] = upper[i] / D[i]
    for r in range(b.shape[0]):
        b[r] += margin
    flag, zeta, _ = daqp_solve(qp, settings, H, fs, A, b, lbs, ubs)
    if flag != 1 and flag != 2:
        return PROBED, Z1, xs
    # the check's first half (verify): the candidate clipped into the box
    z = np.empty(nz)
    for i in range(nz):
        z[i] = zeta[i] * D[i]
    if not clip_to_box(z, lower, upper, tol, D, excess, zc):
        return PROBED, Z1, xs
    for i in range(nz):
        Z1[0, i] = zc[i]
    return _CHECK, Z1, xs


@numba.njit(**HELPER_JIT)
def _check(out, G1, nz, nu, horizon, nx, tol):  # type: ignore[no-untyped-def]
    """The check's second half (verify with the affine rows' gradients) on the rows ``G1`` at
    the candidate, its prediction in ``out``'s ``xs``: the outcome, :data:`PROBED` for a
    row below zero within the tolerance too (``StepSolver._move_inwards`` moves it in)."""
    nrows = G1.shape[1]
    (_, _, _, _, excess, _, _, _, g, tols, norms, _, rows_ok_f, _, xs,
     summary) = _views(out, nz, nrows, horizon, nx)  # fmt: skip
    for i in range(horizon + 1):
        for c in range(nx):
            if not abs(xs[i, c]) < np.inf:
                return PROBED
    for r in range(nrows):
        g[r] = G1[0, r]
    rows_ok = np.empty(nrows, dtype=np.bool_)
    mag = np.empty(nrows)
    for r in range(nrows):
        mag[r] = abs(g[r])
    every = rows_hold(g, norms, mag, np.zeros(nrows), tol, tols, rows_ok)
    violation, input_violation = 0.0, 0.0
    for r in range(nrows):
        rows_ok_f[r] = 1.0 if rows_ok[r] else 0.0
        violation = max(violation, -g[r])
    for i in range(nu):
        input_violation = max(input_violation, excess[i])
    summary[0] = violation
    summary[1] = input_violation
    summary[2] = 1.0  # one QP
    summary[3] = 0.0  # no SQP start
    if not every:
        return PROBED
    for r in range(nrows):
        if g[r] < 0:  # within the tolerance only: the Python path moves the row inwards
            return PROBED
    return SOLVED


@numba.njit(**HELPER_JIT)
def _affine_rows_admit(qp, settings, A, b, live, affine_f, H, fs, lbs, ubs, tol):  # type: ignore[no-untyped-def]
    """The QP of the live affine rows alone (``A zeta >= b`` relaxed by ``tol``), when some
    but not all live rows are affine: ``(admit, qps)``, ``admit`` ``False`` when DAQP finds
    those rows infeasible (the Python path decides the proof)."""
    nz = lbs.shape[0]
    n_flat, n_live = 0, 0
    for r in range(live.shape[0]):
        if live[r]:
            n_live += 1
            if affine_f[r] > 0.5:
                n_flat += 1
    if not 0 < n_flat < n_live:
        return True, 0
    A_f = np.empty((n_flat, nz))
    b_f = np.empty(n_flat)
    i_live, i_f = 0, 0
    for r in range(live.shape[0]):
        if live[r]:
            if affine_f[r] > 0.5:
                for c in range(nz):
                    A_f[i_f, c] = A[i_live, c]
                b_f[i_f] = b[i_live] - tol
                i_f += 1
            i_live += 1
    flag, _, _ = daqp_solve(qp, settings, H, fs, A_f, b_f, lbs, ubs)
    return flag != -1, 1


@numba.njit(**HELPER_JIT)
def _tangent_check(rows, x, k, aux, P, zc, D, grad_step, tol, g, norms, tols, rows_ok, xs, Ju):  # type: ignore[no-untyped-def]
    """The full check of :func:`dtcbf.filter.verify.verify` at ``zc`` (the rows, their
    prediction into ``xs``, the tangent stencil's gradients, the rounding noise), writing ``g``,
    ``norms``, ``tols``, ``rows_ok`` and the tangent's Jacobian ``Ju`` (unscaled): :data:`REDO` (the rows kernel raised, or the
    prediction is not finite: the host's step names it), else :data:`SOLVED` when every row
    holds and :data:`PROBED` when one does not."""
    nz, nx, nrows = D.shape[0], x.shape[0], g.shape[0]
    Z1 = np.empty((1, nz))
    for i in range(nz):
        Z1[0, i] = zc[i]
    G1 = np.empty((1, nrows))
    if not _rows(rows, x, k, Z1, aux, P, G1, xs):
        return REDO
    for i in range(xs.shape[0]):
        for c in range(nx):
            if not abs(xs[i, c]) < np.inf:
                return REDO
    h = np.empty(nz)
    for i in range(nz):
        h[i] = grad_step * D[i]
    s = np.empty(nz)
    rounding_step(zc, D, s)
    Zt = np.empty((2 * nz + 2, nz))  # the tangent stencil, then the rounding probe z +- s
    for p in range(2 * nz):
        for c in range(nz):
            Zt[p, c] = zc[c]
    for i in range(nz):
        Zt[i, i] = zc[i] + h[i]
        Zt[nz + i, i] = zc[i] - h[i]
        Zt[2 * nz, i] = zc[i] + s[i]
        Zt[2 * nz + 1, i] = zc[i] - s[i]
    Gt = np.empty((2 * nz + 2, nrows))
    if not _rows(rows, x, k, Zt, aux, P, Gt, np.empty(xs.shape)):
        return REDO
    Gs = np.empty((1 + 2 * nz, nrows))
    mag = np.empty(nrows)
    for r in range(nrows):
        g[r] = G1[0, r]
        Gs[0, r] = g[r]
        mag[r] = abs(g[r])
        for p in range(2 * nz):
            v = Gt[p, r]
            Gs[1 + p, r] = v
            if abs(v) < np.inf:
                mag[r] = max(mag[r], abs(v))
    Jz = np.empty((nrows, nz))
    tangent_jacobian(Gs, h, Jz)
    noise = np.empty(nrows)
    rounding_noise(g, Gt[2 * nz], Gt[2 * nz + 1], Jz, s, noise)  # Jz still unscaled here
    for r in range(nrows):
        for i in range(nz):
            Ju[r, i] = Jz[r, i]
            v = Jz[r, i] * D[i]
            Jz[r, i] = v if abs(v) < np.inf else 0.0
    row_norms_kernel(Jz, norms)
    return SOLVED if rows_hold(g, norms, mag, noise, tol, tols, rows_ok) else PROBED


@numba.njit(**HELPER_JIT)
def _backed_off(  # type: ignore[no-untyped-def]
    rows, x, k, aux, P, D, H, lower, upper, lbs, ubs, grad_step, tol, margin, zc, g, norms,
    tols, rows_ok, excess, Ju, xs, qp, settings, slack_pairs,
):  # fmt: skip
    """:meth:`dtcbf.filter.search.StepSolver._backed_off` at the feasible SQP end point ``zc``
    with a row below zero (its check's ``g``, ``norms``, ``Ju``): the slack rows' slacks
    raised (:func:`~dtcbf.numerics.slacks_raised`), then the QP of
    :func:`~dtcbf.numerics.backoff_data` there (in the scaled inputs' metric where DAQP finds
    it infeasible in the cost's), its point checked, and kept -- written into ``zc``, ``g``,
    ``norms``, ``tols``, ``rows_ok``, ``excess`` and ``xs`` -- when it is feasible and its
    worst row (normalised) is higher; else the same direction twice as long each time, to the
    trust region's edge (a kink within the step); else the slacks raised alone, by the same
    rule; else ``zc`` stays, as on the Python path (a feasible set thinner than the
    back-off). ``(outcome, QPs)``: :data:`SOLVED`, or :data:`REDO` when the rows kernel
    raised."""
    nz, nrows = D.shape[0], g.shape[0]
    for r in range(nrows):
        if not abs(g[r]) < np.inf:
            return SOLVED, 0
        for i in range(nz):
            if not abs(Ju[r, i]) < np.inf:
                return SOLVED, 0
    trust = backoff_trust(slack_pairs, nz, TINY_STEP)
    tight = margin * tol
    scale = np.empty(nrows)
    live = np.empty(nrows, dtype=np.bool_)
    A, b, f, lb, ub = backoff_data(g, Ju, zc, D, lbs, ubs, H, tight, trust, scale, live)
    worst = 0.0
    for r in range(nrows):
        if not scale[r] > 0:
            scale[r] = 1.0
        worst = min(worst, g[r] / scale[r])
    raised, g_raised = np.empty(nz), np.empty(nrows)
    lifted = slacks_raised(zc, g, scale, slack_pairs, tight, upper, raised, g_raised)
    if lifted:  # the QP centred at the slacks raised
        A, b, f, lb, ub = backoff_data(g_raised, Ju, raised, D, lbs, ubs, H, tight, trust,
                                       np.empty(nrows), live)  # fmt: skip
    near, qps = np.empty(nz), 1
    for i in range(nz):
        near[i] = (raised[i] if lifted else zc[i]) / D[i]
    flag, zeta, _ = daqp_solve(qp, settings, H, f, A, b, lb, ub)
    if not solved(flag):  # the nearest point in scaled units (search.py alike)
        flag, zeta, _ = daqp_solve(qp, settings, np.eye(nz), -near, A, b, lb, ub)
        qps = 2
    z, zw, ew = np.empty(nz), np.empty(nz), np.empty(excess.shape[0])
    d, reach, factor = np.empty(nz), 0.0, 1.0
    for i in range(nz):
        d[i] = zeta[i] - near[i]
        reach = max(reach, abs(d[i]) / trust[i])  # 1: the trust region's edge
    gw, nw, tw = np.empty(nrows), np.empty(nrows), np.empty(nrows)
    ok_w, xw, Jw = np.empty(nrows, dtype=np.bool_), np.empty(xs.shape), np.empty(Ju.shape)
    alone = not solved(flag)  # the QP's point, then the same direction longer (a kink:
    while True:  # search.py alike), then the slacks raised alone
        if not alone:
            for i in range(nz):
                z[i] = zeta[i] * D[i] if factor == 1.0 else (near[i] + factor * d[i]) * D[i]
        elif lifted:
            for i in range(nz):
                z[i] = raised[i]
        else:
            return SOLVED, qps
        bounds_ok = clip_to_box(z, lower, upper, tol, D, ew, zw)
        verdict = _tangent_check(rows, x, k, aux, P, zw, D, grad_step, tol, gw, nw, tw, ok_w,
                                 xw, Jw)  # fmt: skip
        if verdict == REDO:
            return REDO, qps
        lowest = np.inf
        for r in range(nrows):
            lowest = min(lowest, gw[r] / scale[r])
        if bounds_ok and verdict == SOLVED and lowest > worst:
            zc[:], g[:], norms[:], tols[:], rows_ok[:], excess[:], xs[:] = (
                zw,
                gw,
                nw,
                tw,
                ok_w,
                ew,
                xw,
            )
            return SOLVED, qps
        if alone:
            return SOLVED, qps
        factor *= 2.0
        alone = not 0.0 < reach * factor <= 1.0


@numba.njit(**HELPER_JIT)
def _curved(  # type: ignore[no-untyped-def]
    rows, x, k, aux, P, out, nu, nrows, lower, upper, D, H, Hs, tol, margin, grad_step,
    hess_step, offsets, pairs, max_iter, horizon, qp, settings, sqp, slack_pairs,
):  # fmt: skip
    """A step with a curved row, as the Python path takes it (``SafetyFilter._solve_inner``
    and ``_search``): the QP of the affine rows alone (relaxed by ``tol``), then SQP from the
    clipped nominal and the full check of its end point (:func:`dtcbf.filter.verify.verify` with the
    tangent stencil). :data:`SOLVED` when that end point is a converged, verified feasible
    one; otherwise :data:`PROBED` (the affine rows infeasible: the Python path decides the
    proof; SQP not converged or its point infeasible: the Python path polishes it or tries
    its other starts) or :data:`REDO` (the rows kernel raised)."""
    nz, nx = D.shape[0], x.shape[0]
    (z0, _, fs, zc, excess, g0, _, scales, g, tols, norms, affine_f, rows_ok_f, J, xs,
     summary) = _views(out, nz, nrows, horizon, nx)  # fmt: skip
    lbs = np.empty(nz)
    ubs = np.empty(nz)
    for i in range(nz):
        lbs[i] = lower[i] / D[i]
        ubs[i] = upper[i] / D[i]
    live = np.empty(nrows, dtype=np.bool_)
    A, b = normalise_rows(g0, J, z0, D, norms, live)
    admit, iterations = _affine_rows_admit(qp, settings, A, b, live, affine_f, H, fs, lbs, ubs,
                                           tol)  # fmt: skip
    if not admit:
        return PROBED
    zs = np.empty(nz)
    ints = np.empty(4, dtype=np.int64)  # converged, iterations, reason, flag
    call_address(sqp, (
        rows, 0, x.ctypes.data, nx, k, aux.ctypes.data, aux.shape[0], P.ctypes.data, P.shape[0],
        z0.ctypes.data, D.ctypes.data, lbs.ctypes.data, ubs.ctypes.data, Hs.ctypes.data,
        fs.ctypes.data, nz, scales.ctypes.data, nrows, tol, margin, grad_step, hess_step,
        offsets.ctypes.data, offsets.shape[0], pairs.ctypes.data, pairs.shape[0], max_iter, 1,
        horizon, qp, settings.ctypes.data, settings.shape[0], zs.ctypes.data, ints.ctypes.data,
    ))  # fmt: skip
    z, converged, its, reason = zs, ints[0] != 0, ints[1], ints[2]
    if reason == RAISED:
        return REDO
    iterations += its
    if not converged:
        return PROBED
    bounds_ok = clip_to_box(z, lower, upper, tol, D, excess, zc)
    rows_ok = np.empty(nrows, dtype=np.bool_)
    Ju = np.empty((nrows, nz))
    verdict = _tangent_check(rows, x, k, aux, P, zc, D, grad_step, tol, g, norms, tols, rows_ok,
                             xs, Ju)  # fmt: skip
    if verdict == REDO:
        return REDO
    if not (bounds_ok and verdict == SOLVED):
        return PROBED
    for r in range(nrows):
        if g[r] < 0:  # within the tolerance only: backed off as the Python path does
            verdict, qps = _backed_off(rows, x, k, aux, P, D, H, lower, upper, lbs, ubs,
                                       grad_step, tol, margin, zc, g, norms, tols, rows_ok,
                                       excess, Ju, xs, qp, settings, slack_pairs)  # fmt: skip
            iterations += qps
            if verdict == REDO:
                return REDO
            break
    violation, input_violation = 0.0, 0.0
    for r in range(nrows):
        rows_ok_f[r] = 1.0
        violation = max(violation, -g[r])
    for i in range(nu):
        input_violation = max(input_violation, excess[i])
    summary[0] = violation
    summary[1] = input_violation
    summary[2] = iterations
    summary[3] = 1.0  # one SQP start: the clipped nominal
    return SOLVED


@numba.njit(error_model="numpy", cache=True)
def first_pass(  # type: ignore[no-untyped-def]
    rows, x, k, aux, P, u_nom, x_target, lower, upper, far_lower, far_upper, D, cost_r, H, R,
    margin, tol, affine_tol, nrows, horizon, qp, settings, Hs, grad_step, hess_step, offsets,
    pairs, max_iter, sqp_margin, sqp, slack_pairs,
):  # fmt: skip
    """The first pass (module docstring) with the rows kernel at address ``rows`` and the SQP's
    C entry at ``sqp`` (:func:`dtcbf.solvers.sqp_compiled.entry`): returns
    ``(outcome, out)``, the outputs in ``out`` as :class:`Layout` lays them out (the context's
    ``z0``, ``target``, ``fs``; the probe; the verdict's entries, valid when ``outcome`` is
    :data:`SOLVED`). A kernel that raised gives :data:`REDO`."""
    ok, out, Z, G, xs = _prepare(
        x, u_nom, x_target, lower, upper, far_lower, far_upper, D, cost_r, R, nrows, horizon
    )
    if not ok or not _rows(rows, x, k, Z, aux, P, G, xs):
        return REDO, out
    nx = x.shape[0]
    outcome, Z1, xs_out = _decide(
        out, Z, G, nx, lower, upper, D, H, margin, tol, affine_tol, horizon, qp, settings
    )
    if outcome == _CURVED:
        return _curved(
            rows, x, k, aux, P, out, u_nom.shape[0], nrows, lower, upper, D, H, Hs, tol,
            sqp_margin, grad_step, hess_step, offsets, pairs, max_iter, horizon, qp, settings,
            sqp, slack_pairs,
        ), out  # fmt: skip
    if outcome != _CHECK:
        return outcome, out
    G1 = np.empty((1, nrows))
    if not _rows(rows, x, k, Z1, aux, P, G1, xs_out):
        return REDO, out
    return _check(out, G1, D.shape[0], u_nom.shape[0], horizon, nx, tol), out


@numba.njit(error_model="numpy", cache=True)
def batch_step(  # type: ignore[no-untyped-def]
    rows, X, k, AUX, P, UN, XT, LO, UP, FLO, FUP, D, CR, H, R, margin, tol, affine_tol, nrows,
    horizon, qp, settings, Hs, grad_step, hess_step, offsets, pairs, max_iter, sqp_margin, sqp,
    slack_pairs, OUT, outcome, XN,
):  # fmt: skip
    """:func:`first_pass` for each scenario ``s`` of a batch (:mod:`dtcbf.sim.batch`): its state
    ``X[s]``, its data in row ``s`` of every stacked argument, the numbers the scenarios share
    as they are; the outcome in ``outcome[s]``, the outputs in ``OUT[s]`` (:class:`Layout`),
    and, when :data:`SOLVED`, the next state (the step's prediction at the returned input, the
    second row of ``xs``) in ``XN[s]``. The scenarios' arithmetic is each one's own: a
    scenario's results do not depend on the others in the batch."""
    nx = X.shape[1]
    base = spans(D.shape[1], nrows, horizon, nx)[14] + nx  # xs[1] in the Layout
    for s in range(X.shape[0]):
        o, out = first_pass(
            rows, X[s], k, AUX[s], P[s], UN[s], XT[s], LO[s], UP[s], FLO[s], FUP[s], D[s], CR[s],
            H[s], R[s], margin, tol, affine_tol, nrows, horizon, qp, settings, Hs[s], grad_step,
            hess_step, offsets, pairs, max_iter, sqp_margin, sqp, slack_pairs,
        )  # fmt: skip
        outcome[s] = o
        for i in range(out.shape[0]):
            OUT[s, i] = out[i]
        if o == SOLVED:
            for c in range(nx):
                XN[s, c] = out[base + c]


def load() -> None:
    """Load :func:`first_pass` (from Numba's cache, or compiling it on a new machine) before a
    step needs it."""
    t = numba.types
    v, m = t.float64[::1], t.float64[:, ::1]
    f, i = t.float64, t.int64
    first_pass.compile(
        (i, v, i, v, v, v, v, v, v, v, v, v, v, m, m, f, f, f, i, i, i, v, v, f, f, m,
         t.int64[:, ::1], i, f, i, t.int64[:, ::1])
    )  # fmt: skip


def load_batch() -> None:
    """Load :func:`batch_step` (from Numba's cache, or compiling it) before a batch needs it."""
    t = numba.types
    v, m = t.float64[::1], t.float64[:, ::1]
    f, i = t.float64, t.int64
    m3 = t.float64[:, :, ::1]
    batch_step.compile(
        (i, m, i, m, m, m, m, m, m, m, m, m, m, m3, m3, f, f, f, i, i, i, v, m, f, f, m,
         t.int64[:, ::1], i, f, i, t.int64[:, ::1], m, t.int64[::1], m)
    )  # fmt: skip


ship_module(globals())  # the shipped fallback of Numba's cache (engines.compiled.shipped)
