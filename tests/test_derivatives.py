"""Exact derivatives (dtcbf.engines.derivatives): the system's Jacobians and the barriers'
gradients, differentiated along the rollout into the rows' exact Jacobian; checked against
central differences when a filter is first solved, a wrong one an error naming the part.

Also the vector blocks (one HighOrderCBF over several barriers, dtcbf.constraints.barrier_vector)
and the rollouts' partial last step (only the state entries the rows read), which the robots'
filters are built from.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

import dtcbf
from dtcbf import Barrier, DiscreteSystem, FilterOptions, HighOrderCBF, SafetyFilter
from dtcbf.constraints.barriers import joint_limits
from dtcbf.errors import ValidationError

BOTH_ENGINES = False  # the exact derivatives are the host engine's; vector blocks pick theirs
T = 0.1


def unicycle_step(x, u, k):
    return np.array([
        x[0] + T * x[2] * np.cos(x[3]), x[1] + T * x[2] * np.sin(x[3]),
        x[2] + T * u[0], x[3] + T * u[1],
    ])  # fmt: skip


def unicycle_jacobian(x, u, k):
    A = np.eye(4)
    A[0, 2], A[0, 3] = T * np.cos(x[3]), -T * x[2] * np.sin(x[3])
    A[1, 2], A[1, 3] = T * np.sin(x[3]), T * x[2] * np.cos(x[3])
    B = np.zeros((4, 2))
    B[2, 0] = B[3, 1] = T
    return A, B


def disc(x):
    return (x[0] - 2.0) ** 2 + x[1] ** 2 - 1.0


def disc_gradient(x):
    return np.array([2.0 * (x[0] - 2.0), 2.0 * x[1], 0.0, 0.0])


def unicycle_filter(jacobian=unicycle_jacobian, gradient=disc_gradient, **options):
    system = DiscreteSystem(unicycle_step, nx=4, nu=2, jacobian=jacobian, name="unicycle")
    barrier = Barrier(disc, name="disc", gradient=gradient)
    return SafetyFilter(
        system, [HighOrderCBF(barrier, gammas=(0.3, 0.3))], u_min=[-1.0, -1.0],
        u_max=[1.0, 1.0], engine="host", options=FilterOptions(**options),
    )  # fmt: skip


def test_the_exact_jacobian_is_the_stencils_to_its_accuracy():
    exact, stencil = unicycle_filter(), unicycle_filter(derivatives="stencil")
    x = np.array([0.0, 0.1, 1.0, 0.3])
    for z in ([0.2, 0.1], [-0.7, 0.9], [1.0, -1.0]):
        g, J = exact.jacobian_at(x, z)
        g2, J2 = stencil.jacobian_at(x, z)
        assert exact._evaluator.exact_derivatives and not stencil._evaluator.exact_derivatives
        assert_allclose(g, g2, rtol=0, atol=0)  # the same rows: only the Jacobian differs
        assert_allclose(J, J2, rtol=1e-6, atol=1e-9 * np.abs(J).max())
        # and it is exact: d psi_2 / d u by the chain rule written out here
        x1 = unicycle_step(x, np.asarray(z), 0)
        x2 = unicycle_step(x1, np.asarray(z), 1)
        A1, B1 = unicycle_jacobian(x1, z, 1)
        _, B0 = unicycle_jacobian(x, z, 0)
        want = disc_gradient(x2) @ (A1 @ B0 + B1) + (0.3 + 0.3 - 2.0) * disc_gradient(x1) @ B0
        assert_allclose(J[0], want, rtol=1e-13, atol=1e-15)


def test_a_closed_loop_with_exact_derivatives_takes_the_stencils_steps():
    runs = {}
    for mode in ("auto", "stencil"):
        f = unicycle_filter(derivatives=mode)
        x, us = np.array([-1.0, 0.4, 1.0, 0.0]), []  # around the disc, every step feasible
        for k in range(60):
            r = f.solve(x, np.array([0.5, 0.0]), k)
            assert r.feasible
            us.append(r.u)
            x = unicycle_step(x, r.u, k)
        runs[mode] = np.array(us)
    assert_allclose(runs["auto"], runs["stencil"], rtol=0, atol=1e-6)


@pytest.mark.parametrize("part", ["system", "barrier"])
def test_a_wrong_derivative_is_an_error_naming_the_part(part):
    def wrong_jacobian(x, u, k):
        A, B = unicycle_jacobian(x, u, k)
        A[1, 3] *= 1.01  # one entry 1 % off
        return A, B

    def wrong_gradient(x):
        return disc_gradient(x) * np.array([1.0, 1.001, 1.0, 1.0])

    f = (
        unicycle_filter(jacobian=wrong_jacobian)
        if part == "system"
        else unicycle_filter(gradient=wrong_gradient)
    )
    with pytest.raises(ValidationError) as err:
        f.solve(np.array([0.0, 0.1, 1.0, 0.3]), np.array([0.5, 0.0]), 0)
    text = str(err.value)
    if part == "system":
        assert "unicycle" in text and "jacobian" in text and "d u[1]" in text
    else:
        assert "barrier 'disc'" in text and "gradient" in text


def test_without_every_derivative_the_stencil_is_used_and_why_is_said():
    f = unicycle_filter(gradient=None)
    f.solve(np.array([0.0, 0.1, 1.0, 0.3]), np.array([0.5, 0.0]), 0)
    ev = f._evaluator
    assert not ev.exact_derivatives and "'disc' has no gradient" in ev.exact.reason
    f = unicycle_filter(jacobian=None)
    assert "gives no exact derivatives" in f._evaluator.exact.reason
    system = DiscreteSystem(unicycle_step, nx=4, nu=2, jacobian=unicycle_jacobian)
    barrier = Barrier(disc, name="disc", gradient=disc_gradient)
    curved = SafetyFilter(
        system, [HighOrderCBF(barrier, alphas=(lambda r: r / (1.0 + np.abs(r)), 0.3))],
        engine="host",
    )  # fmt: skip
    curved.solve(np.array([0.0, 0.1, 1.0, 0.3]), np.array([0.5, 0.0]), 0)
    assert "is not linear" in curved._evaluator.exact.reason


def test_bad_derivative_arguments_are_refused():
    with pytest.raises(ValidationError, match="jacobian must be callable"):
        DiscreteSystem(unicycle_step, nx=4, nu=2, jacobian=3)
    with pytest.raises(ValidationError, match="gradient = 3 must be callable"):
        Barrier(disc, gradient=3)
    with pytest.raises(ValidationError, match="derivatives = 'exact'"):
        FilterOptions(derivatives="exact")
    system = DiscreteSystem(unicycle_step, nx=4, nu=2, jacobian=lambda x, u, k: (np.eye(4),))
    with pytest.raises(ValidationError, match="must return a pair"):
        system.jacobians(np.zeros(4), np.zeros(2))
    with pytest.raises(ValidationError, match="shape"):
        Barrier(disc, gradient=lambda x: np.zeros(3)).gradient(np.zeros(4))


@settings(max_examples=25, deadline=None)
@given(
    a=st.floats(0.2, 2.0), b=st.floats(-1.0, 1.0), c=st.floats(0.1, 3.0),
    scale=st.sampled_from([1e-6, 1.0, 1e6]), degree=st.sampled_from([1, 2, 3]),
    seed=st.integers(0, 10_000),
)  # fmt: skip
def test_exact_tangents_of_random_nonlinear_systems_match_differences(a, b, c, scale, degree, seed):
    """Random maps x+ = x + T (chain of degree ``degree`` in u, sin coupling), barriers
    c - ||x||^2 scaled by ``scale``: the exact Jacobian equals the stencil's to its accuracy at
    random inputs, at every scale (relative comparison)."""
    rng = np.random.default_rng(seed)
    n = degree + 1

    def step(x, u, k):
        out = x.copy()
        out[:-1] += T * (x[1:] + b * np.sin(a * x[:-1]))
        out[-1] += T * u[0]
        return out

    def jacobian(x, u, k):
        A = np.eye(n)
        for i in range(n - 1):
            A[i, i + 1] += T
            A[i, i] += T * b * a * np.cos(a * x[i])
        B = np.zeros((n, 1))
        B[-1, 0] = T
        return A, B

    barrier = Barrier(
        lambda x: scale * (c - x[0] ** 2), name="h",
        gradient=lambda x: scale * np.concatenate([[-2.0 * x[0]], np.zeros(n - 1)]),
    )  # fmt: skip
    system = DiscreteSystem(step, nx=n, nu=1, jacobian=jacobian)
    cbf = HighOrderCBF(barrier, gammas=(0.5,) * degree)
    exact = SafetyFilter(system, [cbf], u_min=[-2.0], u_max=[2.0], engine="host")
    stencil = SafetyFilter(
        system, [cbf], u_min=[-2.0], u_max=[2.0], engine="host",
        options=FilterOptions(derivatives="stencil"),
    )  # fmt: skip
    x = rng.uniform(-1.0, 1.0, n)
    z = rng.uniform(-2.0, 2.0, 1)
    g, J = exact.jacobian_at(x, z)
    g2, J2 = stencil.jacobian_at(x, z)
    assert exact._evaluator.exact_derivatives
    assert_allclose(g, g2, rtol=0, atol=0)
    assert_allclose(J, J2, rtol=1e-5, atol=1e-7 * np.abs(J).max() + 1e-12 * scale)


# -- vector blocks ------------------------------------------------------------------------------


def double_integrator(n):
    A = np.eye(2 * n)
    A[:n, n:] = T * np.eye(n)
    B = np.vstack([np.zeros((n, n)), T * np.eye(n)])
    return dtcbf.LinearSystem(A, B)


@pytest.mark.parametrize("which", ["host", "compiled"])
def test_a_vector_of_barriers_is_the_blocks_one_by_one(which):
    """HighOrderCBF(joint_limits(...)) has the rows, names, values and closed loop of one
    HighOrderCBF per barrier, bit for bit, on either engine."""
    n = 3
    system = double_integrator(n)
    limits = joint_limits([-1.0, -0.5, -2.0], [1.0, 0.8, 0.3])
    one = SafetyFilter(
        system, [HighOrderCBF(limits, gammas=(0.4, 0.3))], u_min=-5.0, u_max=5.0, engine=which
    )
    each = SafetyFilter(
        system, [HighOrderCBF(b, gammas=(0.4, 0.3)) for b in limits], u_min=-5.0, u_max=5.0,
        engine=which,
    )  # fmt: skip
    assert len(one.blocks) == 1 and one.row_names == each.row_names
    x = np.array([0.5, 0.6, -1.5, 1.0, 0.5, -1.0])
    runs = []
    for f in (one, each):
        xk, us, reports = x.copy(), [], []
        for k in range(30):
            r = f.solve(xk, np.array([4.0, 4.0, 4.0]) * np.cos(k / 3), k)
            assert r.feasible
            us.append(r.u)
            reports.append(r.report)
            xk = system.step(xk, r.u, k)
        runs.append((np.array(us), reports))
        assert f.engine == which
    assert np.array_equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1]


def test_vector_blocks_refuse_what_they_cannot_be():
    limits = joint_limits([-1.0], [1.0])
    with pytest.raises(ValidationError, match="a soft CBF has one slack"):
        HighOrderCBF(limits, gammas=(0.5, 0.5), soft=10.0)
    with pytest.raises(ValidationError, match="repeat"):
        HighOrderCBF([limits[0], limits[0]], gammas=(0.5, 0.5))
    with pytest.raises(ValidationError, match="barriers is empty"):
        HighOrderCBF([], gammas=(0.5,))
    with pytest.raises(ValidationError, match=r"barriers\[1\]"):
        HighOrderCBF([limits[0], 3], gammas=(0.5,))


def test_a_vector_block_checks_each_relative_degree():
    system = double_integrator(2)
    bad = [dtcbf.upper_limit(0, 1.0, name="pos"), dtcbf.upper_limit(2, 1.0, name="vel")]
    with pytest.raises(dtcbf.RelativeDegreeError, match="vel"):
        SafetyFilter(system, [HighOrderCBF(bad, gammas=(0.5, 0.5))], engine="host").solve(
            np.zeros(4), np.zeros(2)
        )


# -- the partial last step ----------------------------------------------------------------------


def test_a_wrong_reads_claim_is_caught():
    """A barrier claiming to read x[0] alone but reading x[4] (a velocity, unpredicted at a
    position-only last step; times 0, so the relative degree stays 2): the batch check against
    the plant's step refuses it."""
    pytest.importorskip("pinocchio")
    from dtcbf.models import ElbowArm3, discrete_manipulator

    system = discrete_manipulator(ElbowArm3().model(), T=0.01)
    liar = Barrier(lambda x: 1.0 - x[0] + 0.0 * x[4], name="liar", reads=[0])
    f = SafetyFilter(system, [HighOrderCBF(liar, gammas=(0.5, 0.5))], engine="host")
    with pytest.raises(ValidationError, match="reads= claim"):
        f.solve(np.zeros(6), np.zeros(3))


def test_the_partial_step_computes_the_positions_of_the_full_one(rng):
    from dtcbf.models import ElbowArm3, discrete_manipulator

    system = discrete_manipulator(ElbowArm3().model(), T=0.01)
    X, U = rng.normal(size=(5, 6)), rng.normal(size=(5, 3)) * 100
    full = system.step_batch(X, U, 0)
    part = system.partial_step(X, U, 0, (0, 1, 2))
    assert np.array_equal(part[:, :3], full[:, :3]) and np.isnan(part[:, 3:]).all()
    assert np.array_equal(system.partial_step(X, U, 0, (0, 4)), full)


# -- robots: Pinocchio's analytic derivatives -------------------------------------------------


@pytest.fixture(scope="module")
def panda_system():
    pytest.importorskip("pinocchio")
    from dtcbf.experiments import panda

    return panda.build(panda.Config())


def test_pinocchio_sensitivities_are_exact(panda_system, rng):
    model, system, joints, table, _ = panda_system
    E = 1e-6
    for _ in range(3):
        x = np.concatenate([rng.uniform(-1.5, 1.5, 7), rng.uniform(-1, 1, 7)])
        u = rng.uniform(-20, 20, 7)
        q, a = x[:7], rng.normal(size=7)
        fd = np.column_stack([
            (model.inertia(q + E * e) @ a - model.inertia(q - E * e) @ a) / (2 * E)
            for e in np.eye(7)
        ])  # fmt: skip
        assert_allclose(model.inertia_derivative(q, a), fd, rtol=0, atol=1e-7 * np.abs(fd).max())
        S1 = system.sensitivity(x, u, 0, None)
        S2 = system.sensitivity(system.step(x, u, 0), u, 1, S1)

        def roll(v, x=x):
            return system.step(system.step(x, v, 0), v, 1)

        fd = np.column_stack([(roll(u + E * e) - roll(u - E * e)) / (2 * E) for e in np.eye(7)])
        assert_allclose(S2, fd, rtol=0, atol=1e-7 * np.abs(fd).max())
        grad = table.gradient(x)
        fd = np.array([(table(x + E * e) - table(x - E * e)) / (2 * E) for e in np.eye(14)])
        assert_allclose(grad, fd, rtol=0, atol=1e-8)
        assert not grad[7:].any()  # the tool point reads q only


def test_a_wrong_pinocchio_derivative_is_caught(panda_system):
    from dtcbf.experiments import panda

    model, system, joints, table, ref = panda_system
    wrong = dataclasses.replace(
        model, inertia_derivative=lambda q, a: 1.02 * model.inertia_derivative(q, a)
    )
    from dtcbf.models import discrete_manipulator

    bad_system = discrete_manipulator(wrong, T=system.T)
    f = panda.make_filter(panda.Config(), wrong, bad_system, joints, table)
    x0 = np.concatenate([ref(0.0), ref.velocity(0.0)])
    with pytest.raises(ValidationError, match="jacobian"):
        f.solve(x0, np.zeros(7))


def test_pinocchio_rows_of_relative_degree_three_take_stencils(panda_system):
    model, system, joints, table, _ = panda_system
    f = SafetyFilter(system, [HighOrderCBF(table, gammas=(0.5, 0.5, 0.5))], engine="host",
                     check_relative_degree=False)  # fmt: skip
    assert "reach 2 steps, the rows read 3" in f._evaluator.exact.reason


def test_an_adaptive_cbf_takes_exact_tangents_too():
    """The adaptive block's rows (gains through the integrator chains, eq. (23)) on dual
    numbers: the exact Jacobian equals the stencil's, extras included."""
    system = DiscreteSystem(unicycle_step, nx=4, nu=2, jacobian=unicycle_jacobian)
    barrier = Barrier(disc, name="disc", gradient=disc_gradient)

    def adaptive():
        return dtcbf.AdaptiveCBF(barrier, 2, gamma_min=0.05, gamma_max=0.95)

    exact = SafetyFilter(system, [adaptive()], u_min=-1.0, u_max=1.0, engine="host")
    stencil = SafetyFilter(
        system, [adaptive()], u_min=-1.0, u_max=1.0, engine="host",
        options=FilterOptions(derivatives="stencil"),
    )  # fmt: skip
    x = np.array([0.0, 0.1, 1.0, 0.3])
    z = np.concatenate([[0.2, -0.1], np.linspace(0.1, 0.4, exact.nz - 2)])
    g, J = exact.jacobian_at(x, z)
    g2, J2 = stencil.jacobian_at(x, z)
    assert exact._evaluator.exact_derivatives, exact._evaluator.exact.reason
    assert_allclose(g, g2, rtol=0, atol=0)
    assert_allclose(J, J2, rtol=1e-6, atol=1e-9 * np.abs(J).max())
    assert np.abs(J[:, 2:]).max() > 0  # the extras enter


def test_the_check_stops_after_a_few_points():
    """A point whose differences do not settle is not judged; the check gives up after
    TRIED_POINTS (a kinked system does not pay for it at every step)."""
    from dtcbf.engines.derivatives import TRIED_POINTS

    f = unicycle_filter()
    ev = f._step_solver().ev
    ex = ev.exact
    ex.checked = 0
    ex.tried = TRIED_POINTS
    assert not ex.checking
    x = np.array([0.0, 0.1, 1.0, 0.3])
    f.jacobian_at(x, [0.2, 0.1])
    assert ex.tried == TRIED_POINTS and ex.checked == 0


def test_a_nonlinear_class_k_with_its_derivative_takes_exact_tangents():
    def rational(r):
        return 0.5 * (r + r / (1.0 + np.abs(r))) * 0.6

    def rational_slope(r):
        return 0.3 * (1.0 + 1.0 / (1.0 + np.abs(r)) ** 2)

    alpha = dtcbf.ClassK(rational, name="rational", derivative=rational_slope)
    system = DiscreteSystem(unicycle_step, nx=4, nu=2, jacobian=unicycle_jacobian)
    barrier = Barrier(disc, name="disc", gradient=disc_gradient)
    filters = [
        SafetyFilter(system, [HighOrderCBF(barrier, alphas=(alpha, 0.3))], u_min=-1.0,
                     u_max=1.0, engine="host", options=FilterOptions(derivatives=mode))
        for mode in ("auto", "stencil")
    ]  # fmt: skip
    x = np.array([0.0, 0.1, 1.0, 0.3])
    (g, J), (g2, J2) = (f.jacobian_at(x, [0.2, -0.4]) for f in filters)
    assert filters[0]._evaluator.exact_derivatives, filters[0]._evaluator.exact.reason
    assert_allclose(g, g2, rtol=0, atol=0)
    assert_allclose(J, J2, rtol=1e-6, atol=1e-9 * np.abs(J).max())
    with pytest.raises(dtcbf.ClassKError, match="derivative"):
        dtcbf.ClassK(rational, derivative=lambda r: 1.01 * rational_slope(r))


def test_a_clf_with_its_gradient_takes_exact_tangents():
    """A CLF's row reads V(x_{k+1}) (and the rate at x_k): with V's gradient, exact; a wrong
    gradient is refused naming the CLF."""

    def V(e):  # of the speed too: relative degree 1
        return e[0] ** 2 + 2.0 * e[1] ** 2 + e[2] ** 2

    def dV(e):
        return np.array([2.0 * e[0], 4.0 * e[1], 2.0 * e[2], 0.0])

    system = DiscreteSystem(unicycle_step, nx=4, nu=2, jacobian=unicycle_jacobian)

    def make(gradient, mode="auto"):
        clf = dtcbf.CLF(V, c3=0.1, goal=[3.0, 1.0, 0.0, 0.0], gradient=gradient, name="goal")
        return SafetyFilter(system, [clf], u_min=-1.0, u_max=1.0, engine="host",
                            options=FilterOptions(derivatives=mode))  # fmt: skip

    exact, stencil = make(dV), make(dV, "stencil")
    x = np.array([0.0, 0.1, 1.0, 0.3])
    z = np.array([0.2, -0.4, 0.5])
    (g, J), (g2, J2) = exact.jacobian_at(x, z), stencil.jacobian_at(x, z)
    assert exact._evaluator.exact_derivatives, exact._evaluator.exact.reason
    assert_allclose(g, g2, rtol=0, atol=0)
    assert_allclose(J, J2, rtol=1e-6, atol=1e-9 * np.abs(J).max())
    wrong = make(lambda e: dV(e) * np.array([1.0, 1.0, 1.01, 1.0]))
    with pytest.raises(ValidationError, match="CLF 'goal': its gradient disagrees"):
        wrong.solve(x, np.array([0.5, 0.0]))
    without = make(None)
    without.jacobian_at(x, z)
    assert "has no gradient" in without._evaluator.exact.reason


def test_a_high_order_clf_with_its_gradient_takes_exact_tangents():
    """HighOrderCLF: the ψ chain of -V (relative degree 2 on a double integrator's positions);
    with V's gradient the Jacobian is exact, and equals the stencil's."""
    n = 2
    A = np.eye(2 * n)
    A[:n, n:] = T * np.eye(n)
    B = np.vstack([np.zeros((n, n)), T * np.eye(n)])
    system = DiscreteSystem(
        lambda x, u, k: A @ x + B @ u, nx=2 * n, nu=n, jacobian=lambda x, u, k: (A, B)
    )

    def make(mode):
        clf = dtcbf.HighOrderCLF(
            lambda e: e[0] ** 2 + e[1] ** 2, (0.3, 0.3), goal=[1.0, -1.0, 0.0, 0.0],
            gradient=lambda e: np.array([2.0 * e[0], 2.0 * e[1], 0.0, 0.0]), name="home",
        )  # fmt: skip
        return SafetyFilter(system, [clf], u_min=-2.0, u_max=2.0, engine="host",
                            options=FilterOptions(derivatives=mode))  # fmt: skip

    exact, stencil = make("auto"), make("stencil")
    x = np.array([0.2, 0.3, -0.5, 0.4])
    z = np.array([0.7, -0.3, 0.1])
    (g, J), (g2, J2) = exact.jacobian_at(x, z), stencil.jacobian_at(x, z)
    assert exact._evaluator.exact_derivatives, exact._evaluator.exact.reason
    assert_allclose(g, g2, rtol=0, atol=0)
    assert_allclose(J, J2, rtol=1e-6, atol=1e-9 * np.abs(J).max())
    r = exact.solve(x, np.zeros(2))
    assert r.feasible
