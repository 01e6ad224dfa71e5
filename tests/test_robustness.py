"""Tries to break the filter: extreme scales, nearly degenerate rows, solver trouble.

The invariant under test: ``feasible=True`` is reported only when every hard constraint holds
at the returned input (checked here independently of the library's own evaluation), and a
step that is not solved is never reported feasible.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

import dtcbf
from dtcbf.filter import Status
from dtcbf.solvers import QPSolution

EPS = np.finfo(float).eps


def _psi_m(A, B, c, d, gammas, x, u):
    """psi_m(x_k) of eq. (16) for h(x) = c.x + d and linear gains, written out directly."""
    m = len(gammas)
    xs = [x]
    for _ in range(m):
        xs.append(A @ xs[-1] + B @ u)
    table = [np.array([c @ xi + d for xi in xs])]
    for g in gammas:
        prev = table[-1]
        table.append(prev[1:] - prev[:-1] + g * prev[:-1])
    magnitude = max(abs(c) @ abs(xi) + abs(d) for xi in xs)
    return float(table[-1][0]), magnitude


@st.composite
def instances(draw):
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    m = draw(st.integers(1, 3))
    nx = draw(st.integers(m, 4))
    nu = draw(st.integers(1, 2))
    sx = 10.0 ** draw(st.integers(-9, 9))  # state scale
    su = 10.0 ** draw(st.integers(-9, 9))  # input scale
    # chain structure: the output c.x = x_0 sees u first after m steps
    A = np.eye(nx)
    for i in range(nx - 1):
        A[i, i + 1] = rng.uniform(0.05, 0.5) * draw(st.sampled_from([1.0, -1.0]))
    B = np.zeros((nx, nu))
    B[m - 1 :, :] = rng.standard_normal((nx - m + 1, nu))
    degenerate = draw(st.booleans())
    if degenerate:  # a nearly degenerate row: the input barely reaches the output
        B *= 10.0 ** draw(st.integers(-13, -8))
    B *= sx / su
    c = np.zeros(nx)
    c[0] = -1.0
    d = sx * rng.uniform(0.1, 2.0)  # h = d - x_0
    gammas = tuple(float(g) for g in rng.uniform(0.05, 1.0, m))
    x = sx * rng.uniform(-1.0, 1.0, nx)
    lo = -su * rng.uniform(0.1, 3.0, nu)
    hi = su * rng.uniform(0.1, 3.0, nu)
    if draw(st.booleans()):
        lo[:] = -np.inf
        hi[:] = np.inf
    u_nom = su * rng.uniform(-10.0, 10.0, nu)
    return A, B, c, d, gammas, x, lo, hi, u_nom


@settings(max_examples=3000, deadline=None)
@given(instances(), st.sampled_from(["least-violation", "nominal-clipped"]))
def test_feasible_only_when_every_constraint_holds(inst, policy):
    A, B, c, d, gammas, x, lo, hi, u_nom = inst
    system = dtcbf.LinearSystem(A, B)
    barrier = dtcbf.Barrier(lambda z: c @ z + d, fn_batch=lambda Z: Z @ c + d, name="h")
    flt = dtcbf.SafetyFilter(
        system, [dtcbf.HighOrderCBF(barrier, gammas=gammas)], u_min=lo, u_max=hi,
        infeasible=policy, check_relative_degree=False,
    )  # fmt: skip
    res = flt.solve(x, u_nom)
    assert np.isfinite(res.u).all(), "the filter must always return a finite input"
    if not res.feasible:
        event("infeasible")
        assert res.diagnosis, "an infeasible step must say why"
        return
    event(
        "feasible, constraint active"
        if not np.allclose(res.u, np.clip(u_nom, lo, hi))
        else "feasible, inactive"
    )
    assert np.all(res.u >= lo) and np.all(res.u <= hi), "a feasible u is within its bounds"
    psi, magnitude = _psi_m(A, B, c, d, gammas, x, res.u)
    # the library's per-row tolerance plus the rounding of evaluating psi at this magnitude
    allowed = res.tol[0] + 1e3 * EPS * magnitude
    assert psi >= -allowed, f"psi_m = {psi} < -{allowed} but the step was reported feasible"


@settings(max_examples=300, deadline=None)
@given(instances())
def test_raise_policy_raises_exactly_when_infeasible(inst):
    A, B, c, d, gammas, x, lo, hi, u_nom = inst
    system = dtcbf.LinearSystem(A, B)
    barrier = dtcbf.Barrier(lambda z: c @ z + d, name="h")
    cbf = dtcbf.HighOrderCBF(barrier, gammas=gammas)
    kw = dict(u_min=lo, u_max=hi, check_relative_degree=False)
    soft = dtcbf.SafetyFilter(system, [cbf], **kw).solve(x, u_nom)
    hard = dtcbf.SafetyFilter(system, [cbf], infeasible="raise", **kw)
    if soft.feasible:
        res = hard.solve(x, u_nom)
        np.testing.assert_allclose(res.u, soft.u, rtol=0, atol=0, err_msg="same problem, same u")
    else:
        with pytest.raises(dtcbf.InfeasibleError) as info:
            hard.solve(x, u_nom)
        assert info.value.result is not None and not info.value.result.feasible


def test_infeasible_diagnosis_names_the_conflict():
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.0], [0.1]])
    system = dtcbf.LinearSystem(A, B)
    cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0, name="M-y"), gammas=(0.5, 0.5))
    flt = dtcbf.SafetyFilter(system, [cbf], u_min=[-1.0], u_max=[1.0])
    res = flt.solve([0.99, 2.0], [0.0])  # too fast to stop with |u| <= 1
    assert not res.feasible and res.status is Status.INFEASIBLE
    assert res.policy == "least-violation"
    assert "psi2[M-y] needs u1 <= " in res.diagnosis and "but u1_min = -1" in res.diagnosis
    assert res.u[0] == pytest.approx(-1.0), "least violation pushes u to the bound"
    assert "least-violation" in res.message and "infeasible" in res.message


def test_degenerate_row_decided_without_solver():
    """A row that no longer depends on u and is violated: infeasible, said so."""
    system = dtcbf.DiscreteSystem(lambda x, u, k: np.array([x[0] + 0.0 * u[0]]), nx=1, nu=1)
    cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0, name="h"), gammas=(0.5,))
    flt = dtcbf.SafetyFilter(system, [cbf], u_min=[-1.0], u_max=[1.0], check_relative_degree=False)
    res = flt.solve([1.5], [0.0])
    assert not res.feasible
    assert "does not depend on the decision variables" in res.diagnosis
    ok = flt.solve([0.5], [0.3])  # same degenerate row, satisfied: the step is fine
    assert ok.feasible and ok.u[0] == pytest.approx(0.3)


def test_solver_failure_is_never_feasible(monkeypatch):
    import daqp

    import dtcbf.filter.policy as policy
    import dtcbf.filter.search as search
    import dtcbf.solvers.sqp as sqp_module
    from dtcbf.solvers import daqp_native

    def broken(H, f, A, b, lb, ub, **kw):
        return QPSolution(z=np.zeros(f.shape[0]), status="failed", lam=np.zeros(0),
                          iterations=0, flag=-4, message="DAQP: iteration limit reached")  # fmt: skip

    def broken_daqp(H, f, A, bupper, blower, sense, **kw):
        return np.zeros(f.shape[0]), 0.0, -4, {"lam": np.zeros(bupper.shape[0]), "iterations": 0}

    monkeypatch.setattr(search, "solve_qp", broken)  # the step's QPs
    monkeypatch.setattr(policy, "solve_qp", broken)  # the least violation's
    monkeypatch.setattr(sqp_module, "solve_qp", broken)  # the min-max-violation QP
    monkeypatch.setattr(sqp_module, "_exact_lp", lambda *a: None)  # the LP check fails too
    # the SQP kernel's QPs: DAQP's C entry off, so they go through daqp.solve, which fails
    monkeypatch.setattr(daqp_native, "_STATE", [None])
    monkeypatch.setattr(daqp, "solve", broken_daqp)
    system = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.5,))
    flt = dtcbf.SafetyFilter(system, [cbf])
    res = flt.solve([0.0], [5.0])  # the nominal is unsafe: the QP had to move it
    assert res.status is Status.SOLVER_FAILURE and not res.feasible
    assert "iteration limit" in res.diagnosis
    # one verdict: a returned input that passes the check is feasible whatever produced it
    res = flt.solve([0.0], [0.1])
    assert res.feasible and res.constraints["psi1[x0_max]"] >= 0.0
    # curved rows (a disc, drifting out of it): SQP from the one start ends on the QP failure,
    # which the step reports, not feasible
    drift = dtcbf.DiscreteSystem(lambda x, u, k: x + np.array([0.3, 0.0]) + u, nx=2, nu=2)
    disc = dtcbf.Barrier(lambda x: 1.0 - x[0] ** 2 - x[1] ** 2, name="disc")
    flt = dtcbf.SafetyFilter(
        drift, [dtcbf.HighOrderCBF(disc, gammas=(0.5,))], u_min=[-2.0, -2.0], u_max=[2.0, 2.0],
        options=dtcbf.FilterOptions(max_starts=1),
    )  # fmt: skip
    res = flt.solve([0.8, 0.0], [1.5, 0.0])
    assert not res.feasible and res.constraints["psi1[disc]"] < 0.0
    assert "SQP from the clipped nominal: DAQP: iteration limit reached" in res.diagnosis


def test_nan_from_the_system_is_an_error_not_a_result():
    system = dtcbf.DiscreteSystem(lambda x, u, k: x + np.sqrt(u - 1.0), nx=1, nu=1)
    cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.5,))
    flt = dtcbf.SafetyFilter(system, [cbf], check_relative_degree=False)
    with pytest.raises(dtcbf.ValidationError, match="not finite"):
        with np.errstate(invalid="ignore"):
            flt.solve([0.0], [0.0])


def test_batched_prediction_must_agree_with_step():
    """A step_batch that disagrees with step would make every prediction wrong: refused."""
    system = dtcbf.DiscreteSystem(
        lambda x, u, k: x + u, nx=1, nu=1, step_batch=lambda X, U, k: X + 0.5 * U
    )
    cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0, name="h"), gammas=(1.0,))
    flt = dtcbf.SafetyFilter(system, [cbf], check_relative_degree=False)
    with pytest.raises(dtcbf.ValidationError, match="step_batch and control_affine must compute"):
        flt.solve([0.0], [2.0])


@pytest.mark.parametrize("u_nom", [1.0, 1e3, 1e9, 1e12])
def test_optimum_does_not_drift_with_the_nominal_input(u_nom):
    """x+ = x + u, h = 1 - x, gamma = 0.5 from x = 0: the exact answer is u = 0.5."""
    system = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0, name="h"), gammas=(0.5,))
    res = dtcbf.SafetyFilter(system, [cbf]).solve([0.0], [u_nom])
    assert res.feasible and res.policy == "optimal"
    # not backed off by more than the filter's margin (2 tol of the unit input scale)
    back = dtcbf.FilterOptions().margin * dtcbf.FilterOptions().tol
    np.testing.assert_allclose(res.u, [0.5], rtol=0, atol=1.01 * back, err_msg="u drifted")
    assert res.tol[0] <= 1e-8, "the tolerance must not grow with u_nom"


@pytest.mark.parametrize(
    "x_scale, u_scale", [(1.0, 1e-9), (1e9, 1.0), (1e-9, 1e-9), (1.0, 1e9), (1e9, 1e9)]
)
def test_relative_degree_detection_is_scale_free(x_scale, u_scale):
    """Example 1's double integrator keeps relative degree 2 whatever the units."""
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.0], [0.1]])
    system = dtcbf.LinearSystem(A, B)
    h = dtcbf.upper_limit(0, 2.0 * x_scale)
    x = np.array([x_scale, 0.3 * x_scale])
    assert dtcbf.detect_relative_degree(system, h, x, input_scale=u_scale) == 2


def test_a_failed_min_max_qp_is_decided_by_the_exact_lp(monkeypatch):
    """A DAQP failure (not only its "infeasible") on the least-violation problem went for
    "the hard rows conflict", and the no-worse-than-nominal limit was dropped (fuzzing: a row
    pushed 0.34 past its nominal violation). Now the exact LP decides; with only the cost QP
    failing, the least violation still holds every row no worse than at the nominal."""
    import dtcbf.solvers.sqp as sqp_module

    real = sqp_module.solve_qp

    def fails_on_min_max(H, f, A, b, lb, ub, **kw):
        if H[-1, -1] == 2.0 and np.all(np.diag(H)[:-1] == 1e-10):  # the min-max QP's shape
            return QPSolution(z=np.zeros(f.shape[0]), status="failed", lam=np.zeros(0),
                              iterations=0, flag=-4, message="DAQP: iteration limit reached")  # fmt: skip
        return real(H, f, A, b, lb, ub, **kw)

    monkeypatch.setattr(sqp_module, "solve_qp", fails_on_min_max)
    system = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    lo = dtcbf.HighOrderCBF(dtcbf.Barrier(lambda x: x[0] - 1.0, name="lo"), gammas=(0.5,))
    hi = dtcbf.HighOrderCBF(dtcbf.Barrier(lambda x: 0.2 - x[0], name="hi"), gammas=(0.5,))
    flt = dtcbf.SafetyFilter(system, [lo, hi], u_min=[-1.0], u_max=[1.0], engine="host")
    # psi1[lo] = u - 0.25, psi1[hi] = -0.15 - u; at u_nom = -1 only lo is violated: the least
    # violation keeps hi held (no worse than at the nominal) and brings lo to 0.4
    r = flt.solve([0.5], [-1.0])
    assert not r.feasible and r.policy == "least-violation"
    assert r.u[0] == pytest.approx(-0.15, abs=1e-7) and r.gave_way == ("psi1[lo]",)
