"""Unit tests of the per-step safety filter (problem (19)): solve paths, CLF slack, policies."""

from __future__ import annotations

import re

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.optimize import minimize

import dtcbf

DT = 0.1


# -- helpers -----------------------------------------------------------------------------------
def example1(bounds=(-5.0, 5.0), gammas=(0.3, 0.4), **kw):
    A = np.array([[0.9, 0.2], [-0.1, 0.95]])
    sys_ = dtcbf.LinearSystem(A, np.array([[0.0], [1.0]]))
    cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0, name="h"), gammas=gammas)
    flt = dtcbf.SafetyFilter(sys_, [cbf], u_min=bounds[0], u_max=bounds[1], **kw)
    return sys_, flt


def rhs21(x, g1=0.3, g2=0.4, M=1.0):
    (a11, a12), (a21, a22) = (0.9, 0.2), (-0.1, 0.95)
    x1, x2 = x
    return (
        ((a11 - 1) * x1 + a12 * x2) * (1 - a11 - g1 - g2)
        + (M - x1) * g1 * g2
        - a12 * (a21 * x1 + (a22 - 1) * x2)
    )


def double_integrator_2d(relative_degree: int) -> dtcbf.LinearSystem:
    """Planar double integrator, state (p1, p2, v1, v2); u enters p after 1 or 2 steps."""
    I2, Z2 = np.eye(2), np.zeros((2, 2))
    A = np.block([[I2, DT * I2], [Z2, I2]])
    Bp = 0.5 * DT**2 * I2 if relative_degree == 1 else Z2
    B = np.vstack([Bp, DT * I2])
    return dtcbf.LinearSystem(A, B, dt=DT)


def disk(x):
    return 1.0 - x[0] ** 2 - x[1] ** 2


def complex_step_jacobian(fun):
    """Exact (to rounding) derivative of an analytic ``fun: R^n -> R`` by the complex step."""

    def jac(z):
        z = np.asarray(z, dtype=float)
        out = np.empty(z.size)
        for j in range(z.size):
            e = np.zeros(z.size, dtype=complex)
            e[j] = 1e-30j
            out[j] = np.imag(fun(z + e)) / 1e-30
        return out

    return jac


def slsqp(cost, cost_grad, x0, constraints, bounds):
    """Reference optimum by SciPy's SLSQP with exact (complex-step) constraint gradients.

    SLSQP may stop with "positive directional derivative" (status 8) once it is at the limit
    of its precision; the point is then accepted if it satisfies the constraints.
    """
    res = minimize(
        cost,
        x0,
        jac=cost_grad,
        method="SLSQP",
        bounds=bounds,
        constraints=[
            {"type": "ineq", "fun": f, "jac": complex_step_jacobian(f)} for f in constraints
        ],
        options={"ftol": 1e-12, "maxiter": 1000},
    )
    assert res.status in (0, 8), f"reference SLSQP failed: {res.message}"
    for f in constraints:
        assert f(res.x) >= -1e-8, f"reference SLSQP point infeasible: {f(res.x)}"
    return res.x


# -- the QP path ---------------------------------------------------------------------------------
def test_affine_rows_need_one_qp_per_step(rng):
    sys_, flt = example1()
    n_active = 0
    for _ in range(50):
        x = np.array([rng.uniform(-1.0, 0.9), rng.uniform(-0.5, 0.5)])
        u_nom = rng.uniform(-5, 5, 1)
        res = flt.solve(x, u_nom)
        assert res.iterations == 1, f"affine row took {res.iterations} QP solves at x={x}"
        bound = rhs21(x) / 0.2  # (21): b a12 u <= RHS with b a12 = 0.2
        if bound < -5:
            assert not res.feasible
            continue
        assert res.feasible and res.policy == "optimal"
        exact = np.clip(min(u_nom[0], bound), -5, 5)
        n_active += bool(u_nom[0] > bound)
        # the filter's back-off, margin * tol in scaled units (half range 5)
        back = 5.0 * dtcbf.FilterOptions().margin * dtcbf.FilterOptions().tol
        assert_allclose(
            res.u, [exact], rtol=0, atol=1.01 * back, err_msg=f"not the optimum at x={x}"
        )
    assert n_active > 10, f"only {n_active} states had an active row"


def test_affine_rows_whole_simulation_uses_one_qp_per_step():
    sys_, flt = example1()
    x = np.zeros(2)
    iterations = []
    for k in range(100):
        res = flt.solve(x, np.array([3.0]), k)
        iterations.append(res.iterations)
        x = sys_.step(x, res.u, k)
    assert set(iterations) == {1}, f"QP solves per step: {sorted(set(iterations))}"


def test_two_affine_barriers_two_inputs_exact_projection():
    """Two half-spaces on a 2-input, relative-degree-1 system: the QP gives the projection."""
    sys_ = dtcbf.LinearSystem(np.eye(2), np.eye(2))
    hs = [dtcbf.upper_limit(0, 1.0, name="a"), dtcbf.half_space([1.0, 1.0], 1.5, name="b")]
    flt = dtcbf.SafetyFilter(sys_, [dtcbf.HighOrderCBF(h, gammas=(1.0,)) for h in hs])
    x = np.array([0.0, 0.0])
    res = flt.solve(x, np.array([2.0, 2.0]))
    # gamma = 1: rows are h(x+) >= 0: u1 <= 1, u1 + u2 <= 1.5. The projection of (2, 2) onto
    # the second is (0.75, 0.75), which meets the first: it is the optimum.
    assert res.iterations == 1
    assert_allclose(res.u, [0.75, 0.75], atol=1e-8, err_msg="projection onto two half-spaces")
    res = flt.solve(x, np.array([3.0, 1.0]))
    # now both rows are active: u = (1, 0.5), multipliers (1.5, 0.5) >= 0
    assert_allclose(res.u, [1.0, 0.5], atol=1e-8, err_msg="vertex of the two half-spaces")
    assert res.feasible


@pytest.mark.parametrize("size", [1e3, 1e6, 1e9])
def test_large_unbounded_inputs_stay_feasible(size):
    """Without bounds the input scale is |u_nom|; the QP must not degrade with it.

    (The cost in scaled variables, 2 w D^2, once reached 1e12 here and DAQP declared the
    one-row QP infeasible.)
    """
    sys_ = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 0.5 * size, name="h"), gammas=(0.5,))
    flt = dtcbf.SafetyFilter(sys_, [cbf])
    res = flt.solve(np.zeros(1), np.array([size]))
    # h(x+) - (1 - 0.5) h(x) >= 0  <=>  u <= 0.5 size - 0.25 size = 0.25 size
    assert res.feasible and res.iterations == 1, res.message
    assert_allclose(res.u, [0.25 * size], rtol=1e-8, err_msg="u on the half-space")


# -- the SQP path for nonlinear rows -----------------------------------------------------------
def disk_psi(sys_, x, u, m, gammas):
    """psi_m of h = 1 - |p|^2 along the rollout holding u (eq. (16), linear alphas)."""
    hs = [disk(x)]
    xx = x
    for _ in range(m):
        xx = sys_.A @ xx + sys_.B @ u
        hs.append(disk(xx))
    for g in gammas:
        hs = [hs[i + 1] - (1 - g) * hs[i] for i in range(len(hs) - 1)]
    return hs[0]


@pytest.mark.parametrize("m", [1, 2])
def test_nonlinear_barrier_sqp_matches_slsqp(m):
    """h = 1 - |p|^2 on a double integrator: the row is quadratic in u (a ball in u-space)."""
    sys_ = double_integrator_2d(m)
    gammas = (0.5,) * m
    cbf = dtcbf.HighOrderCBF(dtcbf.Barrier(disk, name="disk"), gammas=gammas)
    u_lim = 20.0
    flt = dtcbf.SafetyFilter(sys_, [cbf], u_min=-u_lim, u_max=u_lim)
    x = np.array([0.5, 0.4, 2.0, 1.5])  # moving outwards
    u_nom = np.array([15.0, 10.0])  # pushing outwards too
    psi_m = lambda u: disk_psi(sys_, x, u, m, gammas)
    assert psi_m(u_nom) < -0.1, "test setup: u_nom must violate the constraint"

    ref = slsqp(
        lambda u: 0.5 * np.sum((u - u_nom) ** 2),
        lambda u: u - u_nom,
        np.zeros(2),
        [psi_m],
        [(-u_lim, u_lim)] * 2,
    )
    assert abs(psi_m(ref)) < 1e-8, "test setup: the constraint must be active at the optimum"
    res = flt.solve(x, u_nom)
    assert res.feasible, res.message
    assert res.iterations > 1, "a nonlinear row must go through the SQP iterations"
    assert_allclose(res.u, ref, rtol=0, atol=1e-6, err_msg="SQP optimum != SLSQP optimum")
    # psi_m = h(x_{k+m}) + const, so the feasible set is the ball |q + a u|^2 <= 1 + const and
    # the optimum is the projection of u_nom onto it.
    q = (np.linalg.matrix_power(sys_.A, m) @ x)[:2]
    a = 0.5 * DT**2 if m == 1 else DT**2
    const = psi_m(np.zeros(2)) - (1.0 - q @ q)
    centre, radius = -q / a, np.sqrt(1.0 + const) / a
    exact = centre + radius * (u_nom - centre) / np.linalg.norm(u_nom - centre)
    assert_allclose(res.u, exact, rtol=0, atol=1e-7, err_msg="not the projection onto the ball")
    assert_allclose(
        res.constraints[f"psi{m}[disk]"], psi_m(res.u), rtol=1e-9, atol=1e-12,
        err_msg="reported row value must be psi_m at u",
    )  # fmt: skip


def test_nonlinear_barrier_sqp_respects_active_bound():
    """With a tight input box both a bound and the nonlinear row are active."""
    sys_ = double_integrator_2d(1)
    cbf = dtcbf.HighOrderCBF(dtcbf.Barrier(disk, name="disk"), gammas=(0.5,))
    lo, hi = np.array([-20.0, -3.0]), np.array([20.0, 20.0])
    flt = dtcbf.SafetyFilter(sys_, [cbf], u_min=lo, u_max=hi)
    x = np.array([0.5, 0.4, 2.0, 1.5])
    u_nom = np.array([15.0, 10.0])
    psi1 = lambda u: disk_psi(sys_, x, u, 1, (0.5,))
    ref = slsqp(lambda u: 0.5 * np.sum((u - u_nom) ** 2), lambda u: u - u_nom, np.zeros(2),
                [psi1], list(zip(lo, hi)))  # fmt: skip
    assert_allclose(ref[1], lo[1], atol=1e-9, err_msg="test setup: the bound u2 >= -3 is active")
    assert abs(psi1(ref)) < 1e-8, "test setup: the row must be active"
    res = flt.solve(x, u_nom)
    assert res.feasible, res.message
    assert_allclose(res.u, ref, rtol=0, atol=1e-6, err_msg="SQP optimum != SLSQP optimum")


def pendulum_step(x, u, k):
    return np.array([x[0] + DT * x[1], x[1] + DT * (-np.sin(x[0]) + 2.0 * np.tanh(u[0]))])


def test_non_control_affine_system_sqp_matches_slsqp():
    """x+ = x + dt (x2, -sin x1 + 2 tanh u): a linear barrier gives a row nonlinear in u.

    Linearised at u_nom = 2 (where tanh is flat) the row cannot be met inside the box, yet the
    true row can (near u = -2.4): the filter must not take the linearisation's infeasibility
    for the problem's.
    """
    sys_ = dtcbf.DiscreteSystem(pendulum_step, nx=2, nu=1, dt=DT, name="pendulum-ish")
    g = (0.4, 0.6)
    cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0, name="h"), gammas=g)
    flt = dtcbf.SafetyFilter(sys_, [cbf], u_min=-3.0, u_max=3.0)
    x = np.array([0.9, 0.5])
    u_nom = np.array([2.0])

    def psi2(u):
        x1 = pendulum_step(x, u, 0)
        x2 = pendulum_step(x1, u, 1)
        h0, h1, h2 = 1 - x[0], 1 - x1[0], 1 - x2[0]
        p0, p1 = h1 - (1 - g[0]) * h0, h2 - (1 - g[0]) * h1
        return p1 - (1 - g[1]) * p0

    assert psi2(u_nom) < 0 < psi2(np.array([-3.0])), "test setup: feasible, u_nom violating"
    ref = slsqp(lambda u: 0.5 * np.sum((u - u_nom) ** 2), lambda u: u - u_nom, np.array([-3.0]),
                [psi2], [(-3.0, 3.0)])  # fmt: skip
    res = flt.solve(x, u_nom)
    assert res.feasible, res.message
    assert res.iterations > 1
    assert_allclose(res.u, ref, rtol=0, atol=1e-6, err_msg="filter optimum != SLSQP optimum")


def test_max_iter_zero_checks_the_starting_points_only():
    """max_iter=0 runs no SQP iteration: the step returns a start that passes the check (here
    the clipped nominal is unsafe and the box centre safe), never an unchecked one."""
    sys_ = double_integrator_2d(1)
    mk = lambda **kw: dtcbf.SafetyFilter(
        sys_, [dtcbf.HighOrderCBF(dtcbf.Barrier(disk, name="disk"), gammas=(0.5,))],
        u_min=-50, u_max=50, **kw,
    )  # fmt: skip
    x, u_nom = np.array([0.5, 0.3, 1.0, 0.4]), np.array([30.0, 10.0])
    a = mk().solve(x, u_nom)
    b = mk(max_iter=0).solve(x, u_nom)
    assert abs(a.constraints["psi1[disk]"]) < 1e-8, "test setup: the row must be active"
    assert b.iterations == 0, "no SQP iteration may run"
    assert b.feasible and b.constraints["psi1[disk]"] >= 0.0, b.message
    cost = lambda r: float(np.sum((r.u - u_nom) ** 2))
    assert cost(a) < cost(b), "SQP must improve on an unrefined start"


def test_stencil_leaving_the_domain_is_narrowed():
    """h = sqrt(2 - x) - 1/2 is NaN beyond x = 2, which the first (wide) stencil reaches."""
    sys_ = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    h = dtcbf.Barrier(lambda x: np.sqrt(2.0 - x[0]) - 0.5, name="sq")
    cbf = dtcbf.HighOrderCBF(h, gammas=(0.5,))
    flt = dtcbf.SafetyFilter(sys_, [cbf], u_min=-1, u_max=1, check_relative_degree=False)
    x = np.array([1.5])
    res = flt.solve(x, np.array([0.3]))
    # psi_1 = sqrt(0.5 - u) - 1/2 - (1/2)(sqrt(0.5) - 1/2) >= 0  <=>  u <= 0.5 - r^2
    r = 0.5 + 0.5 * (np.sqrt(0.5) - 0.5)
    assert res.feasible, res.message
    assert_allclose(res.u, [0.5 - r**2], rtol=0, atol=1e-8, err_msg="u on the sqrt barrier")


# -- CLF with slack ------------------------------------------------------------------------------
@pytest.mark.parametrize("rate", ["norm", "value"])
def test_clf_with_slack_matches_independent_slsqp(rate):
    """Problem (19) with a quadratic V, a CBF and bounds, against SLSQP over (u, delta)."""
    A = np.array([[1.0, DT], [0.0, 1.0]])
    B = np.array([[0.5 * DT**2], [DT]])
    sys_ = dtcbf.LinearSystem(A, B, dt=DT)
    P = np.array([[2.0, 0.5], [0.5, 1.0]])
    V = lambda x: x @ P @ x
    c3, p = 0.3, 4.0
    clf = dtcbf.CLF(V, c3=c3, weight=p, rate=rate)
    cbf = dtcbf.HighOrderCBF(dtcbf.lower_limit(0, -1.0, name="wall"), gammas=(0.3,))
    flt = dtcbf.SafetyFilter(sys_, [cbf], clf=clf, u_min=-3.0, u_max=3.0)
    x = np.array([0.8, 0.5])
    u_nom = np.array([2.0])  # the nominal input drives away from the origin

    def clf_row(z):  # delta - (V(x+) - V(x) + c3 rho(x)) >= 0, eq. (3) relaxed
        xn = A @ x + B @ z[:1]
        rho = x @ x if rate == "norm" else V(x)
        return z[1] - (V(xn) - V(x) + c3 * rho)

    def cbf_row(z):  # h(x+) - (1 - gamma) h(x) >= 0 with h = x1 + 1
        x1 = A @ x + B @ z[:1]
        return (x1[0] + 1) - 0.7 * (x[0] + 1)

    cost = lambda z: 0.5 * (z[0] - u_nom[0]) ** 2 + p * z[1] ** 2
    grad = lambda z: np.array([z[0] - u_nom[0], 2 * p * z[1]])
    ref = slsqp(cost, grad, np.array([0.0, 1.0]), [clf_row, cbf_row], [(-3.0, 3.0), (None, None)])
    assert ref[1] > 1e-3, "test setup: the slack must be needed (CLF conflicts with u_nom)"
    assert abs(clf_row(ref)) < 1e-8, "test setup: the CLF row must be active"
    res = flt.solve(x, u_nom)
    assert res.feasible, res.message
    assert_allclose(res.u, ref[:1], rtol=0, atol=1e-6, err_msg="u differs from SLSQP")
    assert_allclose(res.delta, ref[1:], rtol=0, atol=1e-6, err_msg="delta differs from SLSQP")
    assert_allclose(res.extras["delta[V]"], ref[1], rtol=0, atol=1e-6, err_msg="extras delta")
    assert res.constraints["clf[V]"] >= -res.tol[1]
    assert_allclose(res.report["V"], V(x), rtol=1e-12, err_msg="report V(x_k)")


def test_hard_clf_without_slack():
    A = np.array([[1.0, DT], [0.0, 1.0]])
    B = np.array([[0.5 * DT**2], [DT]])
    sys_ = dtcbf.LinearSystem(A, B, dt=DT)
    V = lambda x: float(x @ x)
    clf = dtcbf.CLF(V, c3=0.01, relaxed=False)
    flt = dtcbf.SafetyFilter(sys_, clf=clf, u_min=-50.0, u_max=50.0)
    x = np.array([0.5, 1.0])
    res = flt.solve(x, np.array([10.0]))
    assert res.feasible, res.message
    assert res.delta.size == 0 and res.extras == {}
    xn = A @ x + B @ res.u
    assert V(xn) - V(x) + 0.01 * (x @ x) <= 1e-9, "hard CLF decrease violated"


# -- infeasibility policies ----------------------------------------------------------------------
# x moves quickly towards M = 1; (21) then needs u far below u_min = -0.5.
X_BAD = np.array([0.9, 5.0])
U_NOM = np.array([2.0])


def test_setup_is_infeasible():
    need = rhs21(X_BAD) / 0.2  # b a12 u <= RHS with b a12 = 0.2
    assert need < -0.5 - 1.0, f"test setup: (21) needs u <= {need}, must be below u_min"


def test_least_violation_policy():
    _, flt = example1(bounds=(-0.5, 0.5))
    res = flt.solve(X_BAD, U_NOM)
    assert res.feasible is False
    assert res.status is dtcbf.Status.INFEASIBLE
    assert res.policy == "least-violation"
    assert res.diagnosis and "psi2[h]" in res.diagnosis and "u1_min" in res.diagnosis
    # bounds kept hard; the least violation of an upper bound on u is at u_min
    assert_allclose(res.u, [-0.5], rtol=0, atol=1e-9, err_msg="least violation is at u_min")
    assert res.violation > 0 and res.input_violation == 0.0
    assert_allclose(
        res.constraints["psi2[h]"], rhs21(X_BAD) - 0.2 * res.u[0], rtol=1e-9,
        err_msg="reported row must be the true (21) row at u",
    )  # fmt: skip
    assert "infeasible" in res.message


def test_raise_policy():
    _, flt = example1(bounds=(-0.5, 0.5), infeasible="raise")
    with pytest.raises(dtcbf.InfeasibleError, match="infeasible") as info:
        flt.solve(X_BAD, U_NOM)
    res = info.value.result
    assert isinstance(res, dtcbf.FilterResult)
    assert res.feasible is False and res.diagnosis
    assert not isinstance(info.value, ValueError), "infeasibility is not a bad argument"


def test_nominal_clipped_policy():
    _, flt = example1(bounds=(-0.5, 0.5), infeasible="nominal-clipped")
    res = flt.solve(X_BAD, U_NOM)
    assert res.feasible is False
    assert res.policy == "nominal-clipped"
    assert_allclose(res.u, np.clip(U_NOM, -0.5, 0.5), rtol=0, atol=0, err_msg="clip(u_nom)")
    assert res.diagnosis


@pytest.mark.parametrize("policy", ["least-violation", "nominal-clipped", "raise"])
def test_feasible_flag_matches_closed_form(policy, rng):
    """Over random states, feasible agrees with the closed form: some u in the box meets (21)."""
    lo, hi = -0.5, 0.5
    _, flt = example1(bounds=(lo, hi), infeasible=policy)
    seen = {True: 0, False: 0}
    for _ in range(150):
        x = np.array([rng.uniform(0.0, 1.0), rng.uniform(0.0, 4.0)])
        u_nom = rng.uniform(-2, 2, 1)
        best = rhs21(x) - 0.2 * lo  # the row's best value over the box (at u = lo)
        if abs(best) < 1e-6:
            continue
        try:
            res = flt.solve(x, u_nom)
        except dtcbf.InfeasibleError as exc:
            res = exc.result
            assert policy == "raise"
        seen[res.feasible] += 1
        assert res.feasible == (best > 0), f"x={x}: feasible={res.feasible}, best row {best}"
        if not res.feasible:
            row = res.constraints["psi2[h]"]
            assert row < -res.tol[0] or res.input_violation > 0, "flagged infeasible yet fine"
    assert seen[True] > 20 and seen[False] > 20, f"need both outcomes, got {seen}"


def test_never_feasible_when_rows_conflict():
    """Two barriers that cannot both hold (x1 <= -1 and x1 >= 1): never reported feasible."""
    sys_ = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    cbfs = [
        dtcbf.HighOrderCBF(dtcbf.upper_limit(0, -1.0, name="up"), gammas=(1.0,)),
        dtcbf.HighOrderCBF(dtcbf.lower_limit(0, 1.0, name="down"), gammas=(1.0,)),
    ]
    for policy in ("least-violation", "nominal-clipped"):
        flt = dtcbf.SafetyFilter(sys_, cbfs, infeasible=policy)
        res = flt.solve(np.zeros(1), np.zeros(1))
        assert res.feasible is False, policy
        assert res.violation > 0.5, policy
        assert res.diagnosis, policy


def test_a_clf_that_u_does_not_move_in_one_step_is_an_error():
    """A CLF on the position of a double integrator: V(x_{k+1}) does not depend on u_k, so its
    row would hold by its slack alone and the robot would not move (every step "solved")."""
    system = dtcbf.LinearSystem(np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.0], [0.1]]))
    flt = dtcbf.SafetyFilter(
        system, clf=dtcbf.CLF(lambda x: (x[0] - 1.0) ** 2, c3=0.1, name="goal"),
        u_min=[-1.0], u_max=[1.0],
    )  # fmt: skip
    with pytest.raises(
        dtcbf.RelativeDegreeError,
        match=r"CLF 'goal'.*u_k first appears in V\(x_\(k\+2\)\).*velocity",
    ) as info:
        flt.solve(np.zeros(2), np.zeros(1))
    assert info.value.declared == 1 and info.value.detected == 2
    moving = dtcbf.SafetyFilter(
        system, clf=dtcbf.CLF(lambda x: (x[0] - 1.0) ** 2 + x[1] ** 2, c3=0.1, name="goal"),
        u_min=[-1.0], u_max=[1.0],
    )  # fmt: skip
    assert moving.solve(np.zeros(2), np.zeros(1)).feasible


def _tight_filter(**kw):
    system = dtcbf.LinearSystem(np.array([[1.0]]), np.array([[0.1]]))
    cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0, name="h"), gammas=(0.5,))
    return dtcbf.SafetyFilter(system, [cbf], u_min=[0.5], u_max=[2.0], **kw)


def test_a_message_keeps_the_row_names_case():
    res = _tight_filter().solve([0.99], [1.0])
    assert not res.feasible and res.diagnosis.startswith("psi1[h]")
    assert "psi1[h] needs u1 <= 0.05" in res.message and "Psi1" not in res.message


def test_the_raise_policy_says_no_input_was_applied():
    with pytest.raises(dtcbf.InfeasibleError) as info:
        _tight_filter(infeasible="raise").solve([0.99], [1.0])
    text = str(info.value)
    assert "raised under infeasible='raise'" in text and "not applied" in text
    assert "u from policy" not in text and "psi1[h] needs u1 <= 0.05" in text


def test_the_plotting_helpers_are_public_names():
    assert dtcbf.plot_states.__module__ == "dtcbf.plotting"
    assert dtcbf.plot_inputs.__module__ == "dtcbf.plotting"


def test_a_joint_conflict_names_each_rows_own_limit():
    """Two rows each satisfiable within the bounds but not together: the diagnosis says what
    each one needs of the input (u <= 0.5 and u >= 3.6 here, from the rows' own formulas:
    u <= 10 gamma_h (1 - x) and u >= 10 gamma_l (0.9 - x) at x = 0.5)."""
    system = dtcbf.LinearSystem(np.array([[1.0]]), np.array([[0.1]]))
    hi = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0, name="hi1"), gammas=(0.1,))
    lo = dtcbf.HighOrderCBF(dtcbf.lower_limit(0, 0.9, name="lo2"), gammas=(0.9,))
    res = dtcbf.SafetyFilter(system, [hi, lo], u_min=[-5.0], u_max=[5.0]).solve([0.5], [0.0])
    assert res.status is dtcbf.Status.INFEASIBLE
    assert "conflict jointly (psi1[hi1] needs u1 <= 0.5; psi1[lo2] needs u1 >= 3.6)" in res.message


def test_a_diagnosis_gives_one_number_per_quantity():
    """The best value found of a nonlinear row and the value at the least-violation point are
    the same quantity here (both at u = 1): printed once, then referred to; the search's
    account folds repeated outcomes (nine sampled starts that stalled alike)."""
    cubic = dtcbf.DiscreteSystem(lambda x, u, k: x + u**3, nx=1, nu=1, name="cubic")
    cbf = dtcbf.HighOrderCBF(dtcbf.lower_limit(0, 2.0, name="h"), gammas=(1.0,))
    res = dtcbf.SafetyFilter(cubic, [cbf], u_min=[-1.0], u_max=[1.0]).solve([0.0], [0.0])
    text = res.diagnosis
    assert "its best value found is -1 at u = [1.]" in text
    assert "Least violation achievable: psi1[h] at that value" in text
    assert len(re.findall(r"-1(?![\d.e])", text)) == 1, text  # the row's value, once
    assert text.count("SQP from a sampled point") <= 1
    assert re.search(r"SQP from \d+ sampled points: ", text), text


def test_a_clf_with_a_goal_drives_there_on_both_engines():
    """V and the rate of the error x - goal: the double integrator reaches the goal (1, 0);
    both engines give the same inputs. Without the goal the same V (written of x - goal by
    hand) with rate="norm" asks for a decrease of c3 ||x||^2 from the origin, nothing at the
    start x = 0, and the double integrator never leaves it."""
    system = dtcbf.LinearSystem(np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.0], [0.1]]))
    goal = np.array([1.0, 0.0])

    def V(e):
        return 2.0 * e[0] ** 2 + 2.0 * e[0] * e[1] + 2.0 * e[1] ** 2

    def zero(k, x):
        return np.zeros(1)

    runs = []
    for engine in ("compiled", "host"):
        clf = dtcbf.CLF(V, c3=0.05, goal=goal, weight=1e3)
        flt = dtcbf.SafetyFilter(system, clf=clf, u_min=[-2.0], u_max=[2.0], engine=engine)
        runs.append(dtcbf.simulate(system, flt, np.zeros(2), steps=400, nominal=zero))
        assert flt.engine == engine
    np.testing.assert_allclose(runs[0].u, runs[1].u, rtol=1e-6, atol=1e-9)
    assert np.abs(runs[1].x[-1] - goal).max() < 1e-2
    assert runs[1].values["V"][0] == pytest.approx(V(-goal))

    def V_by_hand(x):
        return V(x - goal)

    stalls = dtcbf.SafetyFilter(system, clf=dtcbf.CLF(V_by_hand, c3=0.05, weight=1e3),
                                u_min=[-2.0], u_max=[2.0], engine="host")  # fmt: skip
    tr = dtcbf.simulate(system, stalls, np.zeros(2), steps=400, nominal=zero)
    assert np.abs(tr.x[-1] - goal).max() > 0.05


def test_a_clf_goal_of_another_size_is_refused():
    system = dtcbf.LinearSystem(np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.0], [0.1]]))
    clf = dtcbf.CLF(lambda e: e @ e, c3=0.1, goal=[1.0, 0.0, 0.0], name="g")
    with pytest.raises(dtcbf.ValidationError, match=r"CLF 'g': goal has 3 entries .* nx = 2"):
        dtcbf.SafetyFilter(system, clf=clf)


@pytest.mark.parametrize("engine_name", ["compiled", "host"])
def test_a_soft_cbf_gives_way_by_the_least_it_must(engine_name):
    """The joint conflict above with lo2 soft: hi1 (hard) holds, lo2 gives way by exactly its
    shortfall at the best input for it (0.31 at u = 0.5); where both can hold the slack is 0
    and u is the hard filter's (an exact penalty)."""
    system = dtcbf.LinearSystem(np.array([[1.0]]), np.array([[0.1]]))
    hi = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0, name="hi1"), gammas=(0.1,))

    def lo(**kw):
        return dtcbf.HighOrderCBF(dtcbf.lower_limit(0, 0.9, name="lo2"), gammas=(0.9,), **kw)

    soft = dtcbf.SafetyFilter(system, [hi, lo(soft=1e3)], u_min=[-5.0], u_max=[5.0],
                              engine=engine_name)  # fmt: skip
    res = soft.solve([0.5], [0.0])
    back = 1.01 * 5.0 * dtcbf.FilterOptions().margin * dtcbf.FilterOptions().tol  # half range 5
    assert res.feasible and res.u[0] == pytest.approx(0.5, abs=back)
    assert res.extras["slack[lo2]"] == pytest.approx(0.31, abs=back)
    assert res.constraints["psi1[hi1]"] >= -1e-9
    assert res.report["psi1[lo2]"] == pytest.approx(-0.31, abs=1e-8)  # the true psi, given way
    hard = dtcbf.SafetyFilter(system, [hi, lo()], u_min=[-5.0], u_max=[5.0], engine=engine_name)
    for x, un in (([0.95], [0.0]), ([0.92], [-2.0]), ([0.99], [3.0])):
        a, b = soft.solve(x, un), hard.solve(x, un)
        assert b.feasible and a.extras["slack[lo2]"] == pytest.approx(0.0, abs=1e-9)
        assert a.u[0] == pytest.approx(b.u[0], abs=1e-7)


def test_a_soft_cbfs_slack_is_recorded_and_bad_penalties_are_refused():
    system = dtcbf.LinearSystem(np.array([[1.0]]), np.array([[0.1]]))
    cbf = dtcbf.HighOrderCBF(dtcbf.lower_limit(0, 0.9, name="lo"), gammas=(0.9,), soft=100.0)
    flt = dtcbf.SafetyFilter(system, [cbf], u_min=[-1.0], u_max=[1.0])
    tr = dtcbf.simulate(system, flt, [0.5], steps=20, nominal=lambda k, x: np.zeros(1))
    assert tr.feasible.all() and tr.extras["slack[lo]"][0] > 0  # the bound forces a slack
    assert tr.extras["slack[lo]"][-1] == pytest.approx(0.0, abs=1e-9)  # it recovered
    for bad in (0.0, -1.0, float("inf"), "high"):
        with pytest.raises(dtcbf.ValidationError, match="soft"):
            dtcbf.HighOrderCBF(dtcbf.lower_limit(0, 0.9), gammas=(0.9,), soft=bad)
