"""Compiled array routines of the step's decision path, shared by both engines.

The filter's own numerics (not the user's functions): the overflow-free row norms and the
affinity test of the probes; and the host engine's ψ chain of linear class-K functions
(:func:`linear_chain`, the arithmetic of :func:`~dtcbf.constraints.blocks.psi_table`). They take and return float arrays only, so they compile once per
machine (Numba's cache) whatever the system, and the host and compiled engines run the same
code: one implementation of every number a verdict reads.
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np

from .engines.compiled.shipped import ship_module

__all__ = [
    "HELPER_JIT",
    "linear_chain",
    "row_norms_kernel",
    "affinity_kernel",
    "random_probes",
    "probe_design",
    "central_stencil",
    "stencil_jacobian",
    "row_scale",
    "clip_to_box",
    "rows_hold",
    "rounding_step",
    "rounding_noise",
    "ROUNDING_ULPS",
    "normalise_rows",
    "warm_up",
]

_EPS = float(np.finfo(float).eps)


#: Numba's options of a compiled helper only compiled code calls: no Python or C wrapper made
#: for it (less to compile on a new machine), kept in Numba's cache like the rest.
HELPER_JIT: dict[str, Any] = {
    "error_model": "numpy", "cache": True, "no_cpython_wrapper": True, "no_cfunc_wrapper": True,
}  # fmt: skip


@numba.njit(error_model="numpy", cache=True)
def row_norms_kernel(M, out):  # type: ignore[no-untyped-def]
    """Euclidean norm of each row of ``M (R, C)`` into ``out (R,)``: the plain sum of squares
    where it stays in the normal range, else scaled by the row's largest entry (a row of 1e160
    or 1e-200 has its norm, not inf or 0); a row holding inf or nan has norm inf."""
    R, C = M.shape
    for i in range(R):
        s = 0.0
        for j in range(C):
            s += M[i, j] * M[i, j]
        n = math.sqrt(s)
        if n > 1e-150 and n < 1e150:
            out[i] = n
            continue
        top = 0.0
        bad = False
        for j in range(C):
            a = abs(M[i, j])
            if not a < math.inf:  # inf or nan
                bad = True
                break
            if a > top:
                top = a
        if bad:
            out[i] = math.inf
        elif top == 0.0:
            out[i] = 0.0
        else:
            s = 0.0
            for j in range(C):
                v = M[i, j] / top
                s += v * v
            out[i] = math.sqrt(s) * top


@numba.njit(error_model="numpy", cache=True)
def scaled_norms(J, D):  # type: ignore[no-untyped-def]
    """The norms of the rows of ``J`` in scaled variables, ``||J_r * D||``."""
    R, nz = J.shape
    JD = np.empty((R, nz))
    for r in range(R):
        for c in range(nz):
            JD[r, c] = J[r, c] * D[c]
    norms = np.empty(R)
    row_norms_kernel(JD, norms)
    return norms


@numba.njit(error_model="numpy", cache=True)
def affinity_kernel(g0, J, z0, D, Z, G, affine_tol, ok, curvature):  # type: ignore[no-untyped-def]
    """See :func:`dtcbf.engines.host.affinity`; writes the mask and the curvatures."""
    P, nz = Z.shape
    R = g0.shape[0]
    norms = scaled_norms(J, D)
    dist = np.empty(P)
    for p in range(P):
        m = 0.0
        for c in range(nz):
            v = abs((Z[p, c] - z0[c]) / D[c])
            if v != v:
                m = v
                break
            if v > m:
                m = v
        dist[p] = m
    tiny = 1e3 * _EPS
    for r in range(R):
        good = True
        for c in range(nz):
            if not abs(J[r, c]) < math.inf:
                good = False
        worst = 0.0
        for p in range(P):
            s = 0.0
            for c in range(nz):
                s += (Z[p, c] - z0[c]) * J[r, c]
            pred = g0[r] + s
            err = abs(G[p, r] - pred)
            mag = max(abs(G[p, r]), abs(g0[r])) + abs(pred)
            if not abs(G[p, r]) < math.inf:
                good = False
            if not err <= affine_tol * norms[r] * dist[p] + tiny * mag:
                good = False
            if err <= tiny * mag:
                rel = 0.0
            else:
                denom = norms[r] * dist[p]
                rel = err / denom if denom > 0 else math.nan
            if rel > worst:
                worst = rel
        ok[r] = good
        if good:
            curvature[r] = 0.0
        else:
            curvature[r] = worst if worst == worst else math.inf


@numba.njit(error_model="numpy", cache=True)
def random_probes(z0, D, lower, upper, R, Z, base):  # type: ignore[no-untyped-def]
    """Rows ``base ..`` of ``Z``: for the uniforms ``R (n, nz)``, the points
    ``lo (1 - R) + hi R`` of the variable box (within one scaled unit of ``z0`` along an
    unbounded variable, clipped to the float range), then their midpoints with ``z0``."""
    nz = z0.shape[0]
    n = R.shape[0]
    big = 1.7976931348623157e308
    for c in range(nz):
        finite = abs(lower[c]) < math.inf and abs(upper[c]) < math.inf
        if finite:
            lo, hi = lower[c], upper[c]
        else:
            lo = min(max(z0[c] - D[c], -big), big)
            hi = min(max(z0[c] + D[c], -big), big)
        for p in range(n):
            v = lo * (1.0 - R[p, c]) + hi * R[p, c]  # (not lo + R (hi - lo): may overflow)
            Z[base + p, c] = v
            Z[base + n + p, c] = 0.5 * v + 0.5 * z0[c]


@numba.njit(error_model="numpy", cache=True)
def probe_design(z0, D, lower, upper, R, Z):  # type: ignore[no-untyped-def]
    """The probe points of one step into ``Z (1 + 2 nz + 2 n, nz)``: ``z0``, the wide stencil
    ``z0 +- D_i e_i``, and the random probes of :func:`random_probes` for ``R (n, nz)``."""
    central_stencil(z0, D, Z)
    random_probes(z0, D, lower, upper, R, Z, 1 + 2 * z0.shape[0])


@numba.njit(error_model="numpy", cache=True)
def central_stencil(z, h, Z):  # type: ignore[no-untyped-def]
    """Rows ``0 .. 2 nz`` of ``Z``: ``z``, then ``z + h_i e_i``, then ``z - h_i e_i``."""
    nz = z.shape[0]
    for i in range(1 + 2 * nz):
        for c in range(nz):
            Z[i, c] = z[c]
    for i in range(nz):
        Z[1 + i, i] = z[i] + h[i]
        Z[1 + nz + i, i] = z[i] - h[i]


@numba.njit(error_model="numpy", cache=True)
def stencil_jacobian(G, D, J):  # type: ignore[no-untyped-def]
    """``J (R, nz)`` from the wide stencil's rows ``G[1 : 1 + 2 nz]`` (central differences one
    scaled unit wide); returns whether every entry is finite."""
    R, nz = J.shape
    finite = True
    for r in range(R):
        for i in range(nz):
            v = (G[1 + i, r] - G[1 + nz + i, r]) / (2.0 * D[i])
            J[r, i] = v
            if not abs(v) < math.inf:
                finite = False
    return finite


@numba.njit(error_model="numpy", cache=True)
def row_scale(G, J, D, out):  # type: ignore[no-untyped-def]
    """Each row's scale for comparing violations: its gradient norm in scaled variables, else
    its largest finite change over the probes ``G``, else ``|g0|``, else 1."""
    R, nz = J.shape
    norms = scaled_norms(J, D)
    for r in range(R):
        g0 = G[0, r]
        spread = 0.0
        for p in range(G.shape[0]):
            d = abs(G[p, r] - g0)
            if d > spread:  # nan compares false: skipped
                spread = d
        if not spread < math.inf:
            spread = 0.0
        if norms[r] > 0:
            out[r] = norms[r]
        elif spread > 0:
            out[r] = spread
        elif abs(g0) > 0:
            out[r] = abs(g0)
        else:
            out[r] = 1.0


@numba.njit(error_model="numpy", cache=True)
def clip_to_box(z, lower, upper, tol, D, excess, zc):  # type: ignore[no-untyped-def]
    """How far ``z`` left the box (``excess``), and ``z`` clipped into it (``zc``; nan read
    as 0); returns whether ``z`` is finite and within ``tol`` scaled units of the box."""
    ok = True
    for i in range(z.shape[0]):
        v = z[i]
        e = max(max(lower[i] - v, v - upper[i]), 0.0)
        excess[i] = e
        if not (e <= tol * D[i] and abs(v) < math.inf):
            ok = False
        if v != v:
            v = 0.0
        elif v == math.inf:
            v = 1.7976931348623157e308
        elif v == -math.inf:
            v = -1.7976931348623157e308
        zc[i] = min(max(v, lower[i]), upper[i])
    return ok


#: How far the rounding probe moves each variable: this many ulps of its size (or of its scale).
ROUNDING_ULPS = 8.0


@numba.njit(error_model="numpy", cache=True)
def rounding_step(z, D, s):  # type: ignore[no-untyped-def]
    """The rounding probe's step ``s`` at ``z``: :data:`ROUNDING_ULPS` ulps of each variable's
    size (its scale ``D`` where it is smaller), every variable moved together."""
    for i in range(z.shape[0]):
        s[i] = ROUNDING_ULPS * _EPS * max(abs(z[i]), D[i])


@numba.njit(error_model="numpy", cache=True)
def rounding_noise(g, Gp, Gm, J, s, noise):  # type: ignore[no-untyped-def]
    """Each row's rounding noise at ``z``, measured: four times the largest change of ``g``
    between ``z`` and ``z +- s`` (a few ulps, :func:`rounding_step`) beyond its tangent
    ``J s`` (``J`` unscaled, its non-finite entries skipped). Over a few ulps a row changes by
    what its evaluation rounds -- terms far larger than its value round by far more than its
    own ulps -- and not by a kink or a curve (they move it by their slope change times the
    step), so neither can pass for noise. Writes ``noise`` (0 where not finite)."""
    for r in range(g.shape[0]):
        js = 0.0
        for c in range(s.shape[0]):
            v = J[r, c] * s[c]
            if abs(v) < math.inf:
                js += v
        d = max(abs(Gp[r] - g[r] - js), abs(Gm[r] - g[r] + js))
        noise[r] = 4.0 * d if abs(d) < math.inf else 0.0


@numba.njit(error_model="numpy", cache=True)
def rows_hold(g, grad_norm, mag, noise, tol, tols, ok):  # type: ignore[no-untyped-def]
    """Row ``j`` holds when ``g_j >= -(tol ||grad_j|| + 64 eps mag_j + noise_j)``, with
    ``mag_j`` the largest ``|g_j|`` nearby (the first term taken as 0 where it is not finite);
    writes the tolerances and the mask, returns whether every row holds."""
    every = True
    for j in range(g.shape[0]):
        t = tol * grad_norm[j] + 64.0 * _EPS * mag[j]
        if not abs(t) < math.inf:
            t = 0.0
        t += noise[j]
        tols[j] = t
        holds = abs(g[j]) < math.inf and g[j] >= -t
        ok[j] = holds
        every = every and holds
    return every


@numba.njit(error_model="numpy", cache=True)
def normalise_rows(g, J, z, D, norms, live):  # type: ignore[no-untyped-def]
    """See :func:`dtcbf.solvers.sqp.normalised_rows`: writes the norms and the live mask and
    returns ``(A, b)`` of the live rows."""
    R, nz = J.shape
    Js = np.empty((R, nz))
    for r in range(R):
        for c in range(nz):
            Js[r, c] = J[r, c] * D[c]
    row_norms_kernel(Js, norms)
    n = 0
    for r in range(R):
        live[r] = norms[r] > 64.0 * _EPS * abs(g[r]) and norms[r] > 0
        if live[r]:
            n += 1
    A = np.empty((n, nz))
    b = np.empty(n)
    i = 0
    for r in range(R):
        if live[r]:
            s = 0.0
            for c in range(nz):
                A[i, c] = Js[r, c] / norms[r]
                s += Js[r, c] * (z[c] / D[c])
            b[i] = (s - g[r]) / norms[r]
            i += 1
    return A, b


@numba.njit(error_model="numpy", cache=True)
def backoff_trust(pairs, nz, radius):  # type: ignore[no-untyped-def]
    """The back-off's trust region about a point, per entry of ``z`` in scaled units:
    ``radius`` (its tangent holds that near), unbounded for a slack (``pairs``: the
    ``(row, entry)`` of ``ProblemLayout.slack_pairs``; its row is linear in it)."""
    t = np.full(nz, radius)
    for p in range(pairs.shape[0]):
        t[pairs[p, 1]] = np.inf
    return t


@numba.njit(error_model="numpy", cache=True)
def backoff_data(g, J, z, D, lbs, ubs, H, tight, trust, norms, live):  # type: ignore[no-untyped-def]
    """The back-off's QP at a feasible point ``z`` with a row below zero (the rows' tangent
    ``g``, ``J`` there, unscaled; :meth:`dtcbf.filter.search.StepSolver._backed_off`, and the
    compiled first pass): the live rows normalised (:func:`normalise_rows`, writing ``norms``
    and ``live``) and tightened by ``tight``, the scaled bounds ``lbs``/``ubs`` within
    ``trust[i]`` scaled units of ``z`` (:func:`backoff_trust`), and
    the linear term of the point nearest ``z`` in the cost's metric ``H``: ``(A, b, f, lb,
    ub)`` for ``min 0.5 zeta'H zeta + f'zeta``."""
    A, b = normalise_rows(g, J, z, D, norms, live)
    for i in range(b.shape[0]):
        b[i] += tight
    nz = D.shape[0]
    near = np.empty(nz)
    lb = np.empty(nz)
    ub = np.empty(nz)
    f = np.empty(nz)
    for i in range(nz):
        near[i] = z[i] / D[i]
        lb[i] = max(lbs[i], near[i] - trust[i])
        ub[i] = min(ubs[i], near[i] + trust[i])
    for i in range(nz):
        s = 0.0
        for j in range(nz):
            s += H[i, j] * near[j]
        f[i] = -s
    return A, b, f, lb, ub


@numba.njit(error_model="numpy", cache=True)
def slacks_raised(z, g, norms, pairs, tight, upper, out, g_out):  # type: ignore[no-untyped-def]
    """The back-off of the slack rows (``pairs``: ``(row, entry of z)``, a unit slack
    satisfying the row, ``ProblemLayout.slack_pairs``) at ``z`` with rows ``g``: each slack
    raised until its row is ``tight`` inside (in units of the row's scaled gradient norm
    ``norms``), within its bound ``upper``, into ``out``, and the rows there into ``g_out``
    -- exact, a row being linear in its slack (the back-off's QP then needs no slack moved:
    DAQP declines a slack whose row barely depends on it). Whether any slack was raised."""
    for i in range(z.shape[0]):
        out[i] = z[i]
    for r in range(g.shape[0]):
        g_out[r] = g[r]
    for p in range(pairs.shape[0]):
        r, e = pairs[p, 0], pairs[p, 1]
        need = tight * norms[r] - g[r]
        if 0.0 < need < np.inf:
            out[e] = max(out[e], min(z[e] + need, upper[e]))
    moved = False
    for p in range(pairs.shape[0]):
        r, e = pairs[p, 0], pairs[p, 1]
        if out[e] != z[e]:
            g_out[r] += out[e] - z[e]
            moved = True
    return moved


_WARM = [False]


def warm_up() -> None:
    """Load every kernel here once (from Numba's cache, or compiling it on a new machine), so
    that no step of a control loop pays for it. Called when a filter resolves its engine."""
    if _WARM[0]:
        return
    one, two = np.ones(1), np.ones((1, 1))
    flag = np.empty(1, dtype=np.bool_)
    row_norms_kernel(two, np.empty(1))
    affinity_kernel(one, two, one, one, two, two, 1e-9, flag, np.empty(1))
    probe_design(one, one, -one, one, two, np.empty((5, 1)))
    stencil_jacobian(np.ones((3, 1)), one, np.empty((1, 1)))
    row_scale(two, two, one, np.empty(1))
    clip_to_box(one, -one, one, 1e-9, one, np.empty(1), np.empty(1))
    rows_hold(one, one, one, one, 1e-9, np.empty(1), flag)
    rounding_step(one, one, np.empty(1))
    rounding_noise(one, one, one, two, one, np.empty(1))
    normalise_rows(one, two, one, one, np.empty(1), flag)
    backoff_data(one, two, one, one, -one, one, two, 1e-9, one, np.empty(1), flag)
    pairs = np.zeros((1, 2), dtype=np.int64)
    backoff_trust(pairs, 1, 1e-6)
    slacks_raised(one, one, one, pairs, 1e-9, one, np.empty(1), np.empty(1))
    _WARM[0] = True


@numba.njit(error_model="numpy", cache=True)
def linear_chain(hs, gains, timed):  # type: ignore[no-untyped-def]
    """The last level of the ψ chain (16) of ``hs (n, B)`` with the linear class-K functions
    ``alpha_j(r) = gains[j - 1] r`` (``m`` gains), ``(n - m, B)``; with the multipliers of
    (23) when ``timed`` is not empty: ``timed[j - 1, i, b]`` multiplies ``alpha_j`` at row ``i``.
    The arithmetic of :func:`~dtcbf.constraints.blocks.psi_table`, term by term in its order
    (the same numbers), in one compiled call instead of a few NumPy operations per level."""
    n, B = hs.shape
    m = gains.shape[0]
    cur = hs.copy()
    for j in range(m):
        g = gains[j]
        for i in range(n - 1 - j):  # row i of level j + 1 from rows i, i + 1 of level j
            for b in range(B):
                now = cur[i, b]
                a = g * now
                if timed.shape[0]:
                    a = timed[j, i, b] * a
                cur[i, b] = (cur[i + 1, b] - now) + a
    return cur[: n - m]


ship_module(globals())  # the shipped fallback of Numba's cache (engines.compiled.shipped)
