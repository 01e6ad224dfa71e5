"""Paper Example 1 (eq. (13)-(15)) and its high-order revisit (eq. (20)-(21)).

The LTI system ``x_{k+1} = A x_k + [0, b]^T u_k`` with output ``y = x_1`` has ``CB = 0`` and
``CAB = a12 b != 0``: the safety constraint ``M - y >= 0`` has relative degree 2. A first-order
DT-CBF cannot act on it (eq. (15) has no ``u``); the second-order one gives the affine bound
(21) on ``u``, ``b a12 u <= RHS``, i.e. the library's row ``c + J u >= 0`` with ``J = -b a12``
and ``c = RHS``.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

import dtcbf

# A stable-ish plant with b a12 > 0 (eigenvalues 0.925 +- 0.139i, modulus ~0.935).
A1 = np.array([[0.9, 0.2], [-0.1, 0.95]])
B1 = 1.0
M1 = 1.0


def example1_system(A: np.ndarray = A1, b: float = B1) -> dtcbf.LinearSystem:
    return dtcbf.LinearSystem(A, np.array([[0.0], [b]]), name="example 1")


def rhs21(A: np.ndarray, b: float, M: float, g1: float, g2: float, x: np.ndarray) -> float:
    """Right-hand side of eq. (21), written out exactly as in the paper."""
    (a11, a12), (a21, a22) = A
    x1, x2 = x
    return (
        ((a11 - 1) * x1 + a12 * x2) * (1 - a11 - g1 - g2)
        + (M - x1) * g1 * g2
        - a12 * (a21 * x1 + (a22 - 1) * x2)
    )


def rhs21_scale(A: np.ndarray, b: float, M: float, g1: float, g2: float, x: np.ndarray) -> float:
    """Sum of the absolute values of the terms of (21): the size rounding errors scale with."""
    (a11, a12), (a21, a22) = A
    x1, x2 = x
    return (
        (abs((a11 - 1) * x1) + abs(a12 * x2)) * (1 + abs(a11) + g1 + g2)
        + (abs(M) + abs(x1)) * g1 * g2
        + abs(a12) * (abs(a21 * x1) + abs((a22 - 1) * x2))
        + abs(M)
        + abs(x1)
    )


# -- eq. (15): a first-order DT-CBF on a relative-degree-2 output -----------------------------
def test_first_order_cbf_raises_relative_degree_error():
    sys_ = example1_system()
    cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, M1, name="h"), gammas=(0.3,))
    flt = dtcbf.SafetyFilter(sys_, [cbf], u_min=-5.0, u_max=5.0)
    with pytest.raises(dtcbf.RelativeDegreeError, match=r"relative degree 2") as info:
        flt.solve(np.array([0.0, 0.0]), np.array([3.0]))
    err = info.value
    assert err.detected == 2, f"detected relative degree should be 2, got {err.detected}"
    assert err.declared == 1, f"declared relative degree should be 1, got {err.declared}"
    assert err.barrier == "h"
    assert isinstance(err, ValueError), "RelativeDegreeError must also be a ValueError"


def test_first_order_row_does_not_depend_on_u_eq15():
    """With the check off, the first-order row is (15): constant in u, equal to Delta h + alpha h."""
    sys_ = example1_system()
    g1 = 0.3
    cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, M1, name="h"), gammas=(g1,))
    flt = dtcbf.SafetyFilter(sys_, [cbf], u_min=-5.0, u_max=5.0, check_relative_degree=False)
    x = np.array([0.4, 0.7])
    prob = flt.build(x, np.array([2.0]))
    (a11, a12), _ = A1
    lhs15 = -(a11 * x[0] + a12 * x[1]) + x[0] + g1 * (M1 - x[0])
    assert_allclose(prob.J, 0.0, atol=1e-14, err_msg="u must not appear in eq. (15)")
    assert_allclose(prob.c[0], lhs15, rtol=1e-12, err_msg="row must equal eq. (15) LHS - RHS")


def test_first_order_violated_row_is_reported_infeasible():
    """A violated u-independent row (15) cannot be fixed by u: the step is infeasible."""
    sys_ = example1_system()
    cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, M1, name="h"), gammas=(0.1,))
    flt = dtcbf.SafetyFilter(sys_, [cbf], u_min=-5.0, u_max=5.0, check_relative_degree=False)
    x = np.array([0.95, 2.0])  # moving up fast: x1 -> 1.255 > M whatever u is
    res = flt.solve(x, np.array([0.0]))
    assert not res.feasible, "a violated constraint without u must never be reported feasible"
    assert res.constraints["psi1[h]"] < 0
    assert "does not depend on the decision variables" in res.diagnosis


# -- eq. (20)-(21): the second-order DT-CBF -----------------------------------------------------
def test_second_order_cbf_keeps_output_below_M_for_300_steps():
    sys_ = example1_system()
    g = (0.3, 0.4)
    h = dtcbf.upper_limit(0, M1, name="h")
    flt = dtcbf.SafetyFilter(sys_, [dtcbf.HighOrderCBF(h, gammas=g)], u_min=-5.0, u_max=5.0)
    x0 = np.array([0.0, 0.0])
    nominal = lambda k, x: np.array([3.0])  # pushes y well above M: DC gain 3 * 6.67 = 20
    traj = dtcbf.simulate(sys_, flt, x0, steps=300, nominal=nominal)
    free = dtcbf.simulate(sys_, None, x0, steps=300, nominal=nominal)

    assert free.x[:, 0].max() > M1 + 1.0, "the nominal input must push y above M (else vacuous)"
    assert traj.feasible.all(), f"infeasible steps: {traj.infeasible_steps}"
    assert np.all(M1 - traj.x[:, 0] >= -1e-9), f"M - y min = {np.min(M1 - traj.x[:, 0])}"
    assert np.all(traj.u >= -5.0) and np.all(traj.u <= 5.0), "input bounds violated"
    active = np.abs(traj.u[:, 0] - traj.u_nom[:, 0]) > 1e-9
    assert active.sum() > 100, f"the CBF was active on only {active.sum()} steps"
    # psi_1 (eq. (20)) stays non-negative as well: C_0 and C_1 are both invariant.
    psi1 = -(traj.x[1:, 0] - traj.x[:-1, 0]) + g[0] * (M1 - traj.x[:-1, 0])
    assert np.all(psi1 >= -1e-9), f"psi_1 min = {psi1.min()}"
    # The recorded barrier is M - y itself.
    assert_allclose(
        traj.barriers["h"], M1 - traj.x[:, 0], rtol=0, atol=1e-15, err_msg="recorded h != M - y"
    )
    # y approaches M from below (the constraint is what stops it).
    assert traj.x[-1, 0] > M1 - 1e-3, f"y should settle at M, ended at {traj.x[-1, 0]}"


def test_constraint_row_sign_matches_b_a12():
    """b a12 > 0: (21) is an upper bound on u, and the filter returns min(u_nom, RHS / (b a12))."""
    sys_ = example1_system()
    g1, g2 = 0.3, 0.4
    h = dtcbf.upper_limit(0, M1, name="h")
    flt = dtcbf.SafetyFilter(sys_, [dtcbf.HighOrderCBF(h, gammas=(g1, g2))], u_min=-5, u_max=5)
    x = np.array([0.8, 0.5])
    rhs = rhs21(A1, B1, M1, g1, g2, x)
    u_bound = rhs / (B1 * A1[0, 1])
    assert -5 < u_bound < 3.0, "test setup: the bound must be active and within the box"
    res = flt.solve(x, np.array([3.0]))
    assert res.feasible
    # The filter keeps its back-off, margin * tol in scaled units (of the half range 5).
    back = 5.0 * dtcbf.FilterOptions().margin * dtcbf.FilterOptions().tol
    assert_allclose(
        res.u, [u_bound], rtol=0, atol=1.01 * back, err_msg="u must sit on (21)'s bound"
    )
    assert res.u[0] <= u_bound, "u must be on the safe side of (21)"
    res = flt.solve(x, np.array([u_bound - 1.0]))
    assert_allclose(res.u, [u_bound - 1.0], rtol=1e-12, err_msg="inactive (21) must leave u_nom")


def _check_row(a, b, M, g1, g2, x, u_nom, bound):
    A = np.asarray(a, dtype=float).reshape(2, 2)
    sys_ = example1_system(A, b)
    h = dtcbf.upper_limit(0, M, name="h")
    flt = dtcbf.SafetyFilter(
        sys_,
        [dtcbf.HighOrderCBF(h, gammas=(g1, g2))],
        u_min=None if bound is None else -bound,
        u_max=None if bound is None else bound,
    )
    prob = flt.build(np.asarray(x), np.array([u_nom]))
    assert prob.row_names == ["psi2[h]"]
    J_expected = -b * A[0, 1]
    c_expected = rhs21(A, b, M, g1, g2, np.asarray(x))
    # Rounding scales with the size of the terms (and, for c = g0 - J z0, with |J z0| and |J| D).
    size = rhs21_scale(A, b, M, g1, g2, np.asarray(x)) + abs(J_expected) * (
        abs(prob.z0[0]) + prob.scale[0]
    )
    assert_allclose(
        prob.J[0, 0],
        J_expected,
        rtol=1e-12,
        atol=1e-12 * size / prob.scale[0],
        err_msg=f"J != -b a12 for A={A.tolist()}, b={b}",
    )
    assert_allclose(
        prob.c[0],
        c_expected,
        rtol=1e-12,
        atol=1e-12 * size,
        err_msg=f"c != RHS of (21) for A={A.tolist()}, b={b}, M={M}, gammas={(g1, g2)}, x={x}",
    )


_coef = st.floats(-2.0, 2.0, allow_nan=False)
_nonzero = st.one_of(st.floats(0.05, 2.0), st.floats(-2.0, -0.05))
_gamma = st.floats(0.0, 1.0, exclude_min=True)


@settings(max_examples=300)
@given(
    a11=_coef,
    a12=_nonzero,
    a21=_coef,
    a22=_coef,
    b=st.one_of(st.floats(0.05, 3.0), st.floats(-3.0, -0.05)),
    M=st.floats(-10.0, 10.0),
    g1=_gamma,
    g2=_gamma,
    x=st.tuples(st.floats(-5.0, 5.0), st.floats(-5.0, 5.0)),
    u_nom=st.floats(-5.0, 5.0),
    bound=st.one_of(st.none(), st.floats(0.01, 100.0)),
)
def test_row_equals_closed_form_21_hypothesis(a11, a12, a21, a22, b, M, g1, g2, x, u_nom, bound):
    _check_row([a11, a12, a21, a22], b, M, g1, g2, x, u_nom, bound)


def test_row_equals_closed_form_21_seeded(rng):
    for _ in range(500):
        a = rng.uniform(-2, 2, 4)
        a[1] = rng.choice([-1, 1]) * rng.uniform(0.05, 2)
        b = rng.choice([-1, 1]) * rng.uniform(0.05, 3)
        g1, g2 = rng.uniform(1e-3, 1.0, 2)
        bound = None if rng.random() < 0.3 else rng.uniform(0.01, 100)
        _check_row(
            a, b, rng.uniform(-10, 10), g1, g2, rng.uniform(-5, 5, 2), rng.uniform(-5, 5), bound
        )
