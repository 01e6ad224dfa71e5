"""The compiled decision numerics against plain NumPy references (the code they replaced)."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from dtcbf.engines.host import affinity
from dtcbf.filter.problem import row_norms

_EPS = np.finfo(float).eps


def ref_row_norms(M):
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        out = np.sqrt(np.einsum("ij,ij->i", M, M))
    redo = ~((out > 1e-150) & (out < 1e150))
    if redo.any():
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            top = np.max(np.abs(M), axis=1, keepdims=True, initial=0.0)
            safe = np.where((top > 0) & np.isfinite(top), top, 1.0)
            scaled = np.linalg.norm(M / safe, axis=1) * np.squeeze(safe, axis=1)
            scaled = np.where(np.isfinite(np.squeeze(top, axis=1)), scaled, np.inf)
        out = np.where(redo, scaled, out)
    return out


def ref_affinity(g0, J, z0, D, Z, G, affine_tol):
    dist = np.max(np.abs((Z - z0[None, :]) / D[None, :]), axis=1)
    with np.errstate(invalid="ignore", over="ignore"):
        pred = g0[None, :] + (Z - z0[None, :]) @ J.T
        err = np.abs(G - pred)
        norms = ref_row_norms(J * D[None, :])
        mag = np.maximum(np.abs(G), np.abs(g0)[None, :]) + np.abs(pred)
        thr = affine_tol * norms[None, :] * dist[:, None] + 1e3 * _EPS * mag
        ok = np.isfinite(G).all(axis=0) & np.isfinite(J).all(axis=1) & np.all(err <= thr, axis=0)
        denom = norms[None, :] * dist[:, None]
        rel = np.where(err <= 1e3 * _EPS * mag, 0.0, err / np.where(denom > 0, denom, np.nan))
    curvature = np.where(
        ok, 0.0, np.nan_to_num(np.nanmax(rel, axis=0, initial=0.0), nan=np.inf, posinf=np.inf)
    )
    return ok, curvature


finite = st.floats(-1e6, 1e6, allow_nan=False)
wild = st.one_of(
    finite, st.sampled_from([0.0, np.inf, -np.inf, np.nan, 1e-200, 1e200, -1e170, 1e-160])
)


@given(hnp.arrays(float, hnp.array_shapes(min_dims=2, max_dims=2, max_side=5), elements=wild))
def test_row_norms_match_the_numpy_reference(M):
    ref, got = ref_row_norms(M), row_norms(M)
    np.testing.assert_allclose(got, ref, rtol=1e-14)  # same inf / nan pattern, same value
    np.testing.assert_allclose(row_norms(M.T, axis=0), ref, rtol=1e-14)


@given(st.data(), st.integers(1, 4), st.integers(1, 4), st.integers(1, 6))
def test_affinity_matches_the_numpy_reference(data, R, nz, P):
    arr = lambda shape, el: data.draw(hnp.arrays(float, shape, elements=el))  # noqa: E731
    g0, J, z0 = arr(R, finite), arr((R, nz), wild), arr(nz, finite)
    D = arr(nz, st.floats(1e-3, 1e3))
    Z, G = arr((P, nz), finite), arr((P, R), wild)
    # rows that are affine to rounding, next to the arbitrary ones
    if data.draw(st.booleans()):
        Jf = np.nan_to_num(J, nan=1.0, posinf=1.0, neginf=-1.0)
        G = g0[None, :] + (Z - z0[None, :]) @ Jf.T
        J = Jf
    ok_ref, curv_ref = ref_affinity(g0, J, z0, D, Z, G, 1e-9)
    ok, curv = affinity(g0, J, z0, D, Z, G, 1e-9)
    np.testing.assert_array_equal(ok, ok_ref)
    np.testing.assert_allclose(curv, curv_ref, rtol=1e-9)
