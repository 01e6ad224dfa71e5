"""Regression tests of issue 8: the filter's verdict must be true.

Every reproducer of the issue is checked against the *true* constraint rows, written out here by
hand (dynamics, barrier and psi chain), never through the library's own evaluation:

* a step reported feasible must satisfy its true rows at the returned ``u`` (within a tiny
  tolerance taken from the row's own local slope, as the README's check promises), and
* where a safe input exists, the step must be reported feasible and safe.

The sections follow the issue's items (1: the check's tolerance from local derivatives; 2: the
barrier's units; 3: no false "infeasible" from a linear model of a nonlinear row; 4: adaptive
gains in range; 5: further verdict and policy cases). Tests about an optimum check the returned
input against a known, independently computed one; the others check the verdict.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
from scipy.optimize import brentq

import dtcbf
from dtcbf.solvers import QPSolution

#: relative tolerance of the final check in scaled-input units (the filter's default ``tol``
#: is 1e-9 of the input range; we allow ten times that).
CHECK = 1e-8


def _row_tol(slope: float, half_range: float, magnitude: float) -> float:
    """Allowed violation of a row: CHECK * |local slope| * half the input range, plus rounding
    relative to the magnitude of the terms the row is made of."""
    return CHECK * abs(slope) * half_range + 1e-12 * abs(magnitude)


# ---------------------------------------------------------------------------------------------
# hand-written rows: sanity checks against known values (from the text)
# ---------------------------------------------------------------------------------------------


def _cubic_row(x: float, u: float) -> float:
    """Item 1: x+ = x + 0.1 u, h = 1 - x^3, gamma 0.5: psi1 = h(x+) - h(x) + 0.5 h(x)."""
    h = lambda s: 1.0 - s**3
    return h(x + 0.1 * u) - h(x) + 0.5 * h(x)


def _exp_row(x: float, u: float) -> float:
    """Item 1b: x+ = x + exp(u), h = 1 - x, gamma 0.5."""
    h = lambda s: 1.0 - s
    return h(x + np.exp(u)) - h(x) + 0.5 * h(x)


def _circle_row(x, u, c, r, gamma) -> float:
    """Item 3: x+ = x + u, h = |x - c|^2 - r^2."""
    x, u, c = (np.asarray(v, dtype=float) for v in (x, u, c))

    def h(s):
        return (s[0] - c[0]) ** 2 + (s[1] - c[1]) ** 2 - r**2

    return float(h(x + u) - h(x) + gamma * h(x))


def _bilinear_row(x: float, u) -> float:
    """Item 3c: x+ = x + u1 u2, h = x - 0.5, gamma 1."""
    h = lambda s: s - 0.5
    return h(x + u[0] * u[1]) - h(x) + 1.0 * h(x)


def test_hand_written_rows_match_known_values():
    # item 1: psi1(0.5, u) = 0.5625 - (0.5 + 0.1 u)^3; at u = 10: 0.5625 - 3.375 = -2.8125
    assert _cubic_row(0.5, 0.0) == pytest.approx(0.4375, rel=1e-14)
    assert _cubic_row(0.5, 10.0) == pytest.approx(-2.8125, rel=1e-14)
    # item 1b: psi1 = 0.25 - exp(u): -0.75 at u = 0 (the value)
    assert _exp_row(0.5, 0.0) == pytest.approx(-0.75, rel=1e-14)
    # item 3: u = 0 satisfies the row (0.375); u = (1, 0) lands on the centre (-0.625)
    assert _circle_row([-1, 0], [0, 0], [0, 0], 0.5, 0.5) == pytest.approx(0.375, rel=1e-14)
    assert _circle_row([-1, 0], [1, 0], [0, 0], 0.5, 0.5) == pytest.approx(-0.625, rel=1e-14)
    # item 3b: u = (1, 1) gives +4.55 (the value, 4.54876 to more digits)
    c = [-0.08, 0.15]
    assert _circle_row([0.15, 1.12], [1, 1], c, 0.5, 0.2) == pytest.approx(4.54876, rel=1e-12)
    # item 3c: psi1 = u1 u2 - 0.5 at x = 0
    assert _bilinear_row(0.0, [1.0, 1.0]) == pytest.approx(0.5, rel=1e-14)
    assert _bilinear_row(0.0, [0.1, 0.1]) == pytest.approx(-0.49, rel=1e-14)


# ---------------------------------------------------------------------------------------------
# item 1: the tolerance must come from local derivatives, not the wide stencil
# ---------------------------------------------------------------------------------------------


def _cubic_filter():
    s = dtcbf.LinearSystem([[1.0]], [[0.1]])
    h = dtcbf.Barrier(lambda x: 1.0 - x[0] ** 3, name="h")
    f = dtcbf.SafetyFilter(s, [dtcbf.HighOrderCBF(h, gammas=(0.5,))], u_min=[-1e5], u_max=[1e5])
    return s, f


def test_cubic_barrier_step_is_feasible_and_its_true_row_holds():
    _, f = _cubic_filter()
    r = f.solve([0.5], [10.0])
    u = float(r.u[0])
    slope = -0.3 * (0.5 + 0.1 * u) ** 2
    tol = _row_tol(slope, 1e5, 1.0)
    assert r.feasible, (r.status, r.diagnosis)
    assert _cubic_row(0.5, u) >= -tol, (u, _cubic_row(0.5, u), tol)
    assert 1.0 - (0.5 + 0.1 * u) ** 3 >= 0.0  # x_next is safe
    assert -1e5 <= u <= 1e5


def test_cubic_barrier_input_is_the_root_of_its_row():
    """The true optimum is the root of the row (the nominal 10 is unsafe): u* = 3.2548..."""
    _, f = _cubic_filter()
    r = f.solve([0.5], [10.0])
    u_star = brentq(lambda u: _cubic_row(0.5, u), 0.0, 10.0, xtol=1e-15, rtol=1e-15)
    assert u_star == pytest.approx(10.0 * (0.5625 ** (1 / 3) - 0.5), rel=1e-12)
    assert u_star == pytest.approx(3.2548, abs=1e-4)
    # 1e-6 relative of u*, or 1e-8 of the input range (the filter's tolerance is 1e-9 of it)
    assert float(r.u[0]) == pytest.approx(u_star, rel=1e-6, abs=1e-8 * 2e5)


def test_cubic_barrier_closed_loop_stays_safe_and_feasible():
    s, f = _cubic_filter()
    tr = dtcbf.simulate(s, f, [0.5], steps=5, nominal=lambda k, x: np.array([10.0]))
    assert tr.steps == 5
    # h(x_k) recomputed by hand from the states, and the states by hand from the inputs
    x = 0.5
    for k in range(5):
        assert tr.x[k, 0] == pytest.approx(x, rel=1e-12)
        x = x + 0.1 * float(tr.u[k, 0])
    hk = 1.0 - tr.x[:, 0] ** 3
    assert np.all(hk >= -1e-9 * 0.875), hk
    assert tr.feasible.all()  # a safe input (u = 0 keeps h >= 0.5 h) exists at every step


def test_exponential_input_map_step_is_feasible_and_its_true_row_holds():
    s = dtcbf.DiscreteSystem(lambda x, u, k: x + np.exp(u), nx=1, nu=1)
    h = dtcbf.Barrier(lambda x: 1.0 - x[0], name="h")
    f = dtcbf.SafetyFilter(s, [dtcbf.HighOrderCBF(h, gammas=(0.5,))], u_min=[-30.0], u_max=[30.0])
    r = f.solve([0.5], [0.0])
    u = float(r.u[0])
    tol = _row_tol(np.exp(u), 30.0, 1.0)
    assert r.feasible
    assert _exp_row(0.5, u) >= -tol, (u, _exp_row(0.5, u), tol)
    assert 0.5 + np.exp(u) <= 1.0 + 1e-12


def test_exponential_input_map_input_is_log_one_quarter():
    s = dtcbf.DiscreteSystem(lambda x, u, k: x + np.exp(u), nx=1, nu=1)
    h = dtcbf.Barrier(lambda x: 1.0 - x[0], name="h")
    f = dtcbf.SafetyFilter(s, [dtcbf.HighOrderCBF(h, gammas=(0.5,))], u_min=[-30.0], u_max=[30.0])
    r = f.solve([0.5], [0.0])
    u_star = np.log(0.25)  # psi1 = 0.25 - exp(u)
    assert float(r.u[0]) == pytest.approx(u_star, rel=1e-6, abs=1e-8 * 60.0)


# ---------------------------------------------------------------------------------------------
# item 2: the verdict must not depend on the barrier's units
# ---------------------------------------------------------------------------------------------

SCALES = (1.0, 1e-12, 1e-14, 1e14)


def test_barrier_scale_changes_neither_u_nor_the_verdict():
    s = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    us, verdicts = [], []
    for sc in SCALES:
        h = dtcbf.Barrier(lambda x, sc=sc: sc * (1.0 - x[0]))
        f = dtcbf.SafetyFilter(s, [dtcbf.HighOrderCBF(h, gammas=(0.5,))])
        r = f.solve([0.9], [1.0])
        u = float(r.u[0])
        # true row: sc (1 - 0.9 - u) - sc 0.1 + 0.5 sc 0.1 = sc (0.05 - u)
        row = sc * (1.0 - (0.9 + u)) - sc * 0.1 + 0.5 * sc * 0.1
        assert r.feasible, (sc, r.status, r.diagnosis)
        assert row >= -sc * 1e-8, (sc, u, row)
        assert 0.9 + u <= 1.0 * (1 + 1e-12), (sc, u)  # x_next <= 1
        us.append(u)
        verdicts.append((r.feasible, r.status))
    assert len(set(verdicts)) == 1, verdicts
    np.testing.assert_allclose(us, us[0], rtol=1e-9, atol=0)
    assert us[0] == pytest.approx(0.05, rel=1e-6)


def _nano_filter(h, u_bound):
    s = dtcbf.DiscreteSystem(lambda x, u, k: x + u, nx=1, nu=1)
    f = dtcbf.SafetyFilter(
        s, [dtcbf.HighOrderCBF(dtcbf.Barrier(h, name="h"), gammas=(0.5,))],
        u_min=[-u_bound], u_max=[u_bound],
    )  # fmt: skip
    return s, f


@pytest.mark.parametrize("u_bound", [1e-6, 1e-7, 1e-8])
def test_nano_positioning_barrier_in_si_units_stays_safe_like_normalised(u_bound):
    """``h = 1e-14 - x^2`` (SI units, metres) vs the same set written ``1 - (x / 1e-7)^2``;
    the nominal input pushes outward at 1 um per step, the actuator moves at most
    ``u_bound`` per step. (On the main of issue 8 the SI writing fails for u_bound = 1e-7 and
    1e-8: x reaches 5e-7 and 2e-6 with every step reported feasible.)"""
    lim = 1e-7
    trs = []
    for h in (lambda x: 1e-14 - x[0] ** 2, lambda x: 1.0 - (x[0] / 1e-7) ** 2):
        s, f = _nano_filter(h, u_bound)
        tr = dtcbf.simulate(s, f, [0.0], steps=200, nominal=lambda k, x: np.array([1e-6]))
        assert tr.steps == 200
        xs = tr.x[:, 0]
        # the states by hand: x_{k+1} = x_k + u_k
        np.testing.assert_allclose(xs[1:], xs[:-1] + tr.u[:, 0], rtol=0, atol=1e-22)
        assert np.all(np.abs(tr.u[:, 0]) <= u_bound * (1 + 1e-12))
        nxt = np.abs(xs[1:])
        bad = np.flatnonzero(tr.feasible & (nxt > lim * (1 + 1e-9)))
        assert bad.size == 0, (
            f"{bad.size} steps reported feasible with |x_next| > 1e-7 (max {nxt.max():.3g})"
        )
        # u = 0 is safe at every safe state (psi1 = h(x) / 2 >= 0): every step must be feasible
        assert tr.feasible.all(), np.flatnonzero(~tr.feasible)[:10]
        trs.append(tr)
    a, b = trs
    np.testing.assert_array_equal(a.feasible, b.feasible)
    np.testing.assert_allclose(a.x[:, 0], b.x[:, 0], rtol=0, atol=1e-6 * lim)


# ---------------------------------------------------------------------------------------------
# item 3: no false "infeasible" from a linear model of a nonlinear row
# ---------------------------------------------------------------------------------------------


def _single_integrator_filter(c, r, gamma, box=1.0):
    s = dtcbf.DiscreteSystem(lambda x, u, k: x + u, nx=2, nu=2)
    c = np.asarray(c, dtype=float)
    h = dtcbf.Barrier(lambda x: float((x[0] - c[0]) ** 2 + (x[1] - c[1]) ** 2 - r**2), name="obst")
    return dtcbf.SafetyFilter(
        s, [dtcbf.HighOrderCBF(h, gammas=(gamma,))], u_min=[-box, -box], u_max=[box, box]
    )


def _assert_safe_circle(res, x, c, r, gamma, box=1.0):
    assert res.feasible, (res.status, res.u, res.diagnosis)
    u = np.asarray(res.u, dtype=float)
    assert np.all(np.abs(u) <= box * (1 + 1e-12)), u
    xn = np.asarray(x) + u
    slope = 2.0 * np.linalg.norm(xn - np.asarray(c))
    row = _circle_row(x, u, c, r, gamma)
    assert row >= -_row_tol(slope, box, 1.0 + r**2), (u, row)
    assert (xn[0] - c[0]) ** 2 + (xn[1] - c[1]) ** 2 >= r**2  # not on the obstacle


def test_obstacle_centre_ahead_is_feasible_and_safe():
    f = _single_integrator_filter([0.0, 0.0], 0.5, 0.5)
    res = f.solve([-1.0, 0.0], [1.0, 0.0])
    _assert_safe_circle(res, [-1.0, 0.0], [0.0, 0.0], 0.5, 0.5)


def test_obstacle_centre_ahead_reaches_the_optimal_cost():
    """x + u_nom is the obstacle's centre; every point of the circle |x+| = sqrt(0.625) in the
    box is an optimum, all at cost |u - u_nom|^2 = 0.625."""
    f = _single_integrator_filter([0.0, 0.0], 0.5, 0.5)
    res = f.solve([-1.0, 0.0], [1.0, 0.0])
    assert res.feasible
    cost = float(np.sum((res.u - np.array([1.0, 0.0])) ** 2))
    assert cost == pytest.approx(0.625, rel=1e-6)


def test_off_centre_obstacle_is_feasible_and_safe():
    c = [-0.08, 0.15]
    f = _single_integrator_filter(c, 0.5, 0.2)
    x = [0.15, 1.12]
    res = f.solve(x, [-0.35, -1.43])
    assert _circle_row(x, [1.0, 1.0], c, 0.5, 0.2) > 4.5  # a safe input exists
    _assert_safe_circle(res, x, c, 0.5, 0.2)


def test_bilinear_inputs_step_is_feasible_and_its_true_row_holds():
    s = dtcbf.DiscreteSystem(lambda x, u, k: x + u[0] * u[1], nx=1, nu=2)
    h = dtcbf.Barrier(lambda x: x[0] - 0.5, name="h")
    f = dtcbf.SafetyFilter(
        s, [dtcbf.HighOrderCBF(h, gammas=(1.0,))], u_min=[-1.0, -1.0], u_max=[1.0, 1.0]
    )
    res = f.solve([0.0], [0.1, 0.1])
    assert res.feasible, (res.status, res.u, res.diagnosis)
    u = np.asarray(res.u)
    assert np.all(np.abs(u) <= 1.0 * (1 + 1e-12))
    slope = float(np.hypot(u[0], u[1]))
    assert _bilinear_row(0.0, u) >= -_row_tol(slope, 1.0, 1.0), u


def test_bilinear_inputs_optimum_is_on_the_diagonal():
    """min |u - (0.1, 0.1)|^2 s.t. u1 u2 >= 0.5 in the box: u = (sqrt 0.5, sqrt 0.5)."""
    s = dtcbf.DiscreteSystem(lambda x, u, k: x + u[0] * u[1], nx=1, nu=2)
    h = dtcbf.Barrier(lambda x: x[0] - 0.5, name="h")
    f = dtcbf.SafetyFilter(
        s, [dtcbf.HighOrderCBF(h, gammas=(1.0,))], u_min=[-1.0, -1.0], u_max=[1.0, 1.0]
    )
    res = f.solve([0.0], [0.1, 0.1])
    np.testing.assert_allclose(res.u, [np.sqrt(0.5)] * 2, rtol=0, atol=1e-6)


def test_least_violation_inside_an_obstacle_beats_the_clipped_nominal_and_the_corners():
    """A truly infeasible step (x is inside a large obstacle and the box is small), nominal
    aimed at the centre from a symmetric point: the least-violation input must not be worse than
    the clipped nominal (which lands on the centre), nor than the best corner of the box."""
    x, c, r, g, box = np.array([-0.3, 0.0]), [0.0, 0.0], 1.0, 0.5, 0.3
    f = _single_integrator_filter(c, r, g, box=box)
    res = f.solve(x, [0.3, 0.0])
    # the true row over a fine grid of the box: max is -0.095 (< 0, infeasible)
    t = np.linspace(-box, box, 601)
    U1, U2 = np.meshgrid(t, t)
    rows = (x[0] + U1) ** 2 + (x[1] + U2) ** 2 - r**2 - (1 - g) * (x @ x - r**2)
    assert rows.max() == pytest.approx(-0.095, abs=1e-12)
    assert not res.feasible
    viol = max(0.0, -_circle_row(x, res.u, c, r, g))
    nominal = max(0.0, -_circle_row(x, [0.3, 0.0], c, r, g))
    corners = min(
        max(0.0, -_circle_row(x, [a, b], c, r, g)) for a in (-box, box) for b in (-box, box)
    )
    assert nominal == pytest.approx(0.545)
    assert corners == pytest.approx(0.095)
    assert viol <= nominal + 1e-9
    assert viol <= corners + 1e-9, (res.u, viol)


# ---------------------------------------------------------------------------------------------
# item 4: adaptive gains stay in [gamma_min, gamma_max]
# ---------------------------------------------------------------------------------------------


def _adaptive_run():
    A = np.eye(3) + np.diag([0.1, 0.1], 1)
    B = np.array([[0.0], [0.0], [0.1]])
    s = dtcbf.LinearSystem(A, B)
    cbf = dtcbf.AdaptiveCBF(
        dtcbf.upper_limit(0, 1.0, name="h"), 3, gamma0=0.5, gamma_max=0.6, betas=(0.9, 0.1)
    )
    f = dtcbf.SafetyFilter(s, [cbf], u_min=[-2.0], u_max=[2.0])
    tr = dtcbf.simulate(
        s, f, np.zeros(3), steps=60, nominal=lambda k, x: np.array([5.0 * (2.0 - x[0]) - 2 * x[1]])
    )
    return A, B, f, tr


def _adaptive_rows(A, B, x, u, c1, c2, v1, v2, g3, gmin, gmax, b_lo, b_hi):
    """Rows of an AdaptiveCBF with m = 3 and h = 1 - x[0], written out from (22)-(25), (31c).

    ``c1 = (gamma_{1,1}, gamma_{1,2})``, ``c2 = (gamma_{2,1},)`` are the chains at ``k``.
    """
    xs = [np.asarray(x, dtype=float)]
    for _ in range(3):
        xs.append(A @ xs[-1] + B @ np.atleast_1d(u))
    h = [1.0 - xi[0] for xi in xs]
    g1 = [c1[0], c1[0] + c1[1], c1[0] + 2 * c1[1] + v1]  # gamma_1 at k, k+1, k+2
    g2 = [c2[0], c2[0] + v2]  # gamma_2 at k, k+1
    p1 = [h[t + 1] - h[t] + g1[t] * h[t] for t in range(3)]
    p2 = [p1[t + 1] - p1[t] + g2[t] * p1[t] for t in range(2)]
    p3 = p2[1] - p2[0] + g3 * p2[0]

    def second_order(H, beta):  # relative degree 2 on the chain of gamma_1
        q = [H[t + 1] - H[t] + beta * H[t] for t in range(2)]
        return q[1] - q[0] + beta * q[0]

    def first_order(H, beta):
        return H[1] - H[0] + beta * H[0]

    rows = {
        "psi3[h]": p3,
        "gamma1_min[h]": second_order([g - gmin for g in g1], b_lo),
        "gamma1_max[h]": second_order([gmax - g for g in g1], b_hi),
        "gamma2_min[h]": first_order([g - gmin for g in g2], b_lo),
        "gamma2_max[h]": first_order([gmax - g for g in g2], b_hi),
    }
    return rows


def test_adaptive_gains_stay_within_their_bounds():
    _, _, f, tr = _adaptive_run()
    assert tr.steps == 60
    gmin, gmax = 1e-3, 0.6
    for name in ("gamma1[h]", "gamma2[h]"):
        g = tr.values[name]
        out = np.flatnonzero((g < gmin - 1e-9) | (g > gmax + 1e-9))
        assert out.size == 0, f"{name} outside [{gmin}, {gmax}] at k = {out}: {g[out]}"
    # and after the last step
    assert gmin - 1e-9 <= f.aux[0][0][0] <= gmax + 1e-9
    assert gmin - 1e-9 <= f.aux[0][1][0] <= gmax + 1e-9


def test_adaptive_feasible_steps_satisfy_every_true_row():
    """The closed loop of :func:`_adaptive_run` stepped here by hand (``x+ = A x + B u``), so that
    each step's chain states are the ones the filter used (``result.aux``: the filter may
    project the gains into range, so they cannot be rebuilt from the virtual inputs alone)."""
    A, B, f, tr = _adaptive_run()
    gmin, gmax, b_lo, b_hi = 1e-3, 0.6, 0.9, 0.1
    f.reset()
    x = np.zeros(3)
    bad, n_feasible = [], 0
    for k in range(60):
        res = f.solve(x, [5.0 * (2.0 - x[0]) - 2 * x[1]], k)
        c1, c2 = (np.asarray(a, dtype=float) for a in res.aux[0])
        v1, v2, g3 = (float(res.extras[n]) for n in ("v1[h]", "v2[h]", "gamma3[h]"))
        u = np.asarray(res.u, dtype=float)
        # the same run as simulate's
        np.testing.assert_allclose(x, tr.x[k], rtol=1e-9, atol=1e-12)
        assert res.feasible == tr.feasible[k]
        assert gmin - 1e-9 <= c1[0] <= gmax + 1e-9, (k, c1)
        assert gmin - 1e-9 <= c2[0] <= gmax + 1e-9, (k, c2)
        rows = _adaptive_rows(A, B, x, u, c1, c2, v1, v2, g3, gmin, gmax, b_lo, b_hi)
        if res.feasible:
            n_feasible += 1
            assert np.all(np.abs(u) <= 2.0 * (1 + 1e-12))
            assert 1e-6 - 1e-12 <= g3 <= 1 - 1e-6 + 1e-12
            for name, val in rows.items():
                if val < -1e-8:
                    bad.append((k, name, val))
        x = A @ x + B @ u
    assert not bad, f"steps reported feasible with violated rows: {bad[:6]}"
    assert n_feasible > 0


# ---------------------------------------------------------------------------------------------
# item 5: the raise policy, fn_batch, huge nominals, adaptive alphas, violation, solver failure
# ---------------------------------------------------------------------------------------------


def _infeasible_adaptive_filter(policy="raise"):
    """Double integrator, h = 1 - p, at p = 0.999 moving out at 5 with |u| <= 1: psi2 <= 0.01 -
    0.499 gamma_1(k+1) < 0 whatever (u, v1, gamma_2), since (31c) keeps gamma_1(k+1) >= 0.25."""
    s = dtcbf.LinearSystem([[1.0, 0.1], [0.0, 1.0]], [[0.0], [0.1]])
    cbf = dtcbf.AdaptiveCBF(dtcbf.upper_limit(0, 1.0, name="h"), 2, gamma0=0.5)
    return dtcbf.SafetyFilter(s, [cbf], u_min=[-1.0], u_max=[1.0], infeasible=policy)


def test_raise_policy_leaves_the_adaptive_state_unchanged():
    f = _infeasible_adaptive_filter("raise")
    before = tuple(np.array(a, copy=True) for a in f.aux)
    with pytest.raises(dtcbf.InfeasibleError):
        f.solve([0.999, 5.0], [0.0])
    assert len(f.aux) == len(before)
    for a, b in zip(f.aux, before):
        np.testing.assert_array_equal(a, b)


def test_filter_refuses_a_fn_batch_that_disagrees_with_fn():
    """A ``fn_batch`` that disagrees with ``fn`` is refused, as a disagreeing step_batch is."""
    s = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    h = dtcbf.Barrier(lambda x: 1.0 - x[0], name="h", fn_batch=lambda X: 2.0 - X[:, 0])
    f = dtcbf.SafetyFilter(s, [dtcbf.HighOrderCBF(h, gammas=(0.5,))], check_relative_degree=False)
    with pytest.raises(dtcbf.ValidationError):
        f.solve([0.9], [1.0])


@pytest.mark.parametrize("x0", [0.9, 0.0])  # constraint active (u = 0.5) / inactive (u = 1)
def test_huge_nominal_is_solved_as_its_clipped_value(x0):
    s = dtcbf.LinearSystem([[1.0]], [[0.1]])
    out = []
    for un in (2.0, 1e308):
        h = dtcbf.Barrier(lambda x: 1.0 - x[0], name="h")
        f = dtcbf.SafetyFilter(s, [dtcbf.HighOrderCBF(h, gammas=(0.5,))], u_min=[-1.0], u_max=[1.0])
        out.append(f.solve([x0], [un]))
    a, b = out
    assert a.feasible and b.feasible, (a.status, b.status, b.diagnosis)
    assert a.status == b.status
    expected = 0.5 if x0 == 0.9 else 1.0  # psi1 = 0.05 - 0.1 u  /  0.5 - 0.1 u
    assert float(a.u[0]) == pytest.approx(expected, rel=1e-7)
    assert float(b.u[0]) == pytest.approx(float(a.u[0]), rel=1e-9)


def test_adaptive_alphas_given_as_numbers_solve_like_the_default_alphas():
    h = dtcbf.upper_limit(0, 1.0, name="h")
    dtcbf.HighOrderCBF(h, alphas=(1.0, 1.0))  # accepted (linear gains)
    cbf = dtcbf.AdaptiveCBF(h, 2, alphas=(1.0, 1.0))  # must be accepted too
    ref = dtcbf.AdaptiveCBF(h, 2)  # identity alphas
    s = dtcbf.LinearSystem([[1.0, 0.1], [0.0, 1.0]], [[0.0], [0.1]])
    a = dtcbf.SafetyFilter(s, [cbf], u_min=[-2.0], u_max=[2.0]).solve([0.5, 1.0], [2.0])
    b = dtcbf.SafetyFilter(s, [ref], u_min=[-2.0], u_max=[2.0]).solve([0.5, 1.0], [2.0])
    assert a.feasible == b.feasible
    np.testing.assert_allclose(a.z, b.z, rtol=1e-9, atol=1e-12)


def test_violation_is_the_largest_shortfall_of_the_soft_rows():
    """Two CBF rows (all soft), one violated whatever u: ``violation = max_j max(0, -g_j)``."""
    s = dtcbf.LinearSystem([[1.0]], [[0.1]])
    cbfs = [
        dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0, name="hi"), gammas=(0.5,)),
        dtcbf.HighOrderCBF(dtcbf.lower_limit(0, -10.0, name="lo"), gammas=(0.5,)),
    ]
    f = dtcbf.SafetyFilter(s, cbfs, u_min=[-1.0], u_max=[1.0])
    res = f.solve([1.5], [0.0])
    u = float(res.u[0])
    # hand rows: hi: -0.25 - 0.1 u (<= -0.15), lo: 11.5 + 0.1 u - 0.5 * 11.5
    hi = (1.0 - (1.5 + 0.1 * u)) - 0.5 * (1.0 - 1.5)
    lo = ((1.5 + 0.1 * u) + 10.0) - 0.5 * (1.5 + 10.0)
    assert not res.feasible
    assert res.constraints["psi1[hi]"] == pytest.approx(hi, rel=1e-9)
    assert res.constraints["psi1[lo]"] == pytest.approx(lo, rel=1e-9)
    expected = max(max(0.0, -v) for v in res.constraints.values())
    assert res.violation == pytest.approx(expected, rel=1e-12)
    assert res.violation == pytest.approx(0.15, rel=1e-6)  # least violation: u = -1
    assert u == pytest.approx(-1.0, abs=1e-6)


def test_violation_of_an_adaptive_block_is_its_soft_psi_row():
    """The adaptive block's soft row is psi_m; the gain rows are hard and must hold."""
    f = _infeasible_adaptive_filter("least-violation")
    res = f.solve([0.999, 5.0], [0.0])
    assert not res.feasible
    soft = [v for n, v in res.constraints.items() if n.startswith("psi")]
    assert res.violation == pytest.approx(max(max(0.0, -v) for v in soft), rel=1e-12)


def test_every_solver_failing_raises_solver_error_under_raise(monkeypatch):
    """Every QP (DAQP) and the SciPy fallback fail: under ``"raise"`` that is a SolverError.

    NOTE: this patches ``solve_qp`` wherever a ``dtcbf`` module has imported it (today
    ``dtcbf.filter``) and ``scipy.optimize.minimize`` (the SLSQP fallback), also where a
    ``dtcbf`` module imported it by name. If the filter gains another solver path (or imports
    the solver under another name), this test needs adjusting.
    """
    import scipy.optimize

    from dtcbf.solvers import qp as qp_module

    original = qp_module.solve_qp

    def broken(H, f, A, b, lb, ub, **kw):
        return QPSolution(
            z=np.zeros(np.shape(f)[0]), status="failed", lam=np.zeros(0), iterations=0,
            flag=-4, message="DAQP: iteration limit reached",
        )  # fmt: skip

    class _Failed:
        def __init__(self, x0):
            self.x = np.asarray(x0, dtype=float)
            self.success = False
            self.status = 9
            self.message = "Iteration limit reached"
            self.fun = np.nan
            self.nit = 0

    def broken_minimize(fun, x0, *args, **kwargs):
        return _Failed(x0)

    for name, mod in list(sys.modules.items()):
        if (name == "dtcbf" or name.startswith("dtcbf.")) and getattr(
            mod, "solve_qp", None
        ) is original:
            monkeypatch.setattr(mod, "solve_qp", broken)
    real_minimize = scipy.optimize.minimize
    for name, mod in list(sys.modules.items()):
        if (name == "dtcbf" or name.startswith("dtcbf.")) and getattr(
            mod, "minimize", None
        ) is real_minimize:
            monkeypatch.setattr(mod, "minimize", broken_minimize)
    monkeypatch.setattr(scipy.optimize, "minimize", broken_minimize)
    # and the exact LP that checks the min-max QP's failures (HiGHS) fails too
    import dtcbf.solvers.sqp as sqp_module

    monkeypatch.setattr(sqp_module, "_exact_lp", lambda *a: None)

    s = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0, name="h"), gammas=(0.5,))
    f = dtcbf.SafetyFilter(s, [cbf], u_min=[-1.0], u_max=[1.0], infeasible="raise")
    with pytest.raises(dtcbf.SolverError):
        f.solve([0.9], [1.0])


@pytest.mark.parametrize("c", [1e-300, 1e-200, 1e-160, 1e-14, 1.0, 1e14, 1e160, 1e200, 1e300])
def test_verdict_and_u_free_of_barrier_units_to_the_float_range(c):
    """Norms of rows computed without squaring overflow/underflow: a barrier of size 1e300 or
    1e-300 gives the optimum of the unit barrier (an adversarial review found u = 0 beyond
    1e155 and 'no feasible input found' below 1e-160)."""
    system = dtcbf.DiscreteSystem(lambda x, u, k: x + 0.1 * u, nx=1, nu=1)
    barrier = dtcbf.Barrier(lambda x, c=c: c * (1.0 - x[0] ** 2), name="h")
    flt = dtcbf.SafetyFilter(
        system, [dtcbf.HighOrderCBF(barrier, gammas=(0.5,))], u_min=[-1.0], u_max=[1.0]
    )
    res = flt.solve([0.9], [1.0])
    u_star = (np.sqrt(1.0 - 0.5 * (1.0 - 0.81)) - 0.9) / 0.1  # psi_1 = 0 by hand
    assert res.feasible, res.message
    np.testing.assert_allclose(res.u, [u_star], rtol=0, atol=1e-7, err_msg=f"scale {c:g}")


def _upper_limit_filter(**kw):
    system = dtcbf.LinearSystem([[1.0]], [[1.0]])
    cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.5,))
    return dtcbf.SafetyFilter(system, [cbf], check_relative_degree=False, **kw)


@pytest.mark.parametrize("u_nom, u_star", [(1e308, 0.25), (-1e308, -1.0), (1e-300, 1e-300)])
def test_extreme_nominal_inputs_within_bounds(u_nom, u_star):
    """x+ = x + u, h = 1 - x, x = 0.5: psi_1 = 0.25 - u (u <= 0.25), |u| <= 1. No overflow
    warning (the suite turns RuntimeWarnings from dtcbf into errors)."""
    res = _upper_limit_filter(u_min=[-1.0], u_max=[1.0]).solve([0.5], [u_nom])
    assert res.feasible, res.message
    back = dtcbf.FilterOptions().margin * dtcbf.FilterOptions().tol  # half range 1
    np.testing.assert_allclose(res.u, [u_star], rtol=1e-9, atol=1.01 * back)


def test_a_row_constant_near_the_nominal_is_not_called_proven_for_unbounded_inputs():
    """x = 1e300: u of size 1 cannot move h = 1 - x in floating point, but u = -5e299 can. With
    an unbounded input that is no proof of infeasibility; with input_scale it is solved."""
    res = _upper_limit_filter().solve([1e300], [0.0])
    assert not res.feasible and res.status is dtcbf.Status.NO_FEASIBLE_FOUND, res.message
    assert "not shown constant along the unbounded inputs" in res.diagnosis
    res = _upper_limit_filter(input_scale=[1e300]).solve([1e300], [0.0])
    assert res.feasible, res.message
    assert 1.0 - (1e300 + res.u[0]) >= 0.5 * (1.0 - 1e300) * (1 + 1e-9), "psi_1 >= 0 by hand"


def test_the_result_says_what_the_search_used():
    """Symmetric obstacle point: the clipped nominal is a stationary start, a later start
    succeeds (starts > 1); with no time budget the search stops after the first start and the
    result says the bound was used (and never calls the step feasible or proven infeasible)."""
    system = dtcbf.DiscreteSystem(lambda x, u, k: x + u, nx=2, nu=2)
    h = dtcbf.Barrier(lambda x: float(x @ x - 0.25), name="obst")

    def make(**kw):
        cbf = dtcbf.HighOrderCBF(h, gammas=(0.5,))
        return dtcbf.SafetyFilter(system, [cbf], u_min=[-1, -1], u_max=[1, 1], **kw)

    res = make().solve([-1.0, 0.0], [1.0, 0.0])
    assert res.feasible and res.starts > 1 and not res.search_budget_hit
    res = make(options=dtcbf.FilterOptions(search_time=1e-12)).solve([-1.0, 0.0], [1.0, 0.0])
    assert res.starts == 1 and res.search_budget_hit
    assert not res.feasible and res.status is dtcbf.Status.NO_FEASIBLE_FOUND, res.message
    assert "search time" in res.diagnosis
    exact = make().solve([-1.0, 0.0], [-1.0, 0.0])  # moving away: inactive, first start
    assert exact.feasible and exact.starts == 1


def test_a_row_constant_near_the_nominal_but_not_across_the_box_is_no_proof():
    """h = -1 + 50 max(0, x - 0.95), x+ = x + u, |u| <= 1, x = 0, u_nom = -1: the row is -1
    (constant) at every first probe, but u in [0.97, 1] satisfies it. A claim of
    infeasibility is checked at the box's vertices first; the search then finds the sliver."""
    system = dtcbf.DiscreteSystem(lambda x, u, k: x + u, nx=1, nu=1)
    h = dtcbf.Barrier(lambda x: -1.0 + 50.0 * max(0.0, x[0] - 0.95), name="sliver")
    cbf = dtcbf.HighOrderCBF(h, gammas=(1.0,))
    flt = dtcbf.SafetyFilter(system, [cbf], u_min=[-1.0], u_max=[1.0], check_relative_degree=False)
    res = flt.solve([0.0], [-1.0])
    assert res.status is not dtcbf.Status.INFEASIBLE, res.message
    assert res.feasible and 0.97 - 1e-9 <= res.u[0] <= 1.0, res.message


def test_a_kink_far_along_an_unbounded_input_voids_the_proof():
    """r1 = u - 2 and r2 = 1 - u + 100 max(0, u - 3) look affine and jointly infeasible near
    u = 0, but u = 3.1 satisfies both: with an unbounded input the claim is checked along the
    input at 10^j scaled units, and not made."""
    system = dtcbf.DiscreteSystem(lambda x, u, k: np.array([x[0] + u[0], x[1] + u[0]]), nx=2, nu=1)
    h1 = dtcbf.Barrier(lambda x: x[0] - 2.0, name="r1")
    h2 = dtcbf.Barrier(lambda x: -x[1] + 1.0 + 100.0 * max(0.0, x[1] - 3.0), name="r2")
    cbfs = [dtcbf.HighOrderCBF(h1, gammas=(1.0,)), dtcbf.HighOrderCBF(h2, gammas=(1.0,))]
    flt = dtcbf.SafetyFilter(system, cbfs, check_relative_degree=False)
    res = flt.solve([0.0, 0.0], [0.0])
    assert res.status is not dtcbf.Status.INFEASIBLE, res.message
    assert not res.feasible or min(res.constraints.values()) >= -1e-9


def test_an_affine_barrier_small_by_cancellation_passes_its_affinity_check():
    """Found by fuzzing: ``half_space`` at a state of size 1e6 with a normal of size 1e-6,
    where ``h = offset - c.x`` is 1e-8 only through cancellation, failed its own midpoint
    check (a tolerance relative to |h|, not to the size of the cancelled terms)."""
    c = np.array([-3.621123944928676e-08, -2.366123998154920e-06])
    x = np.array([226812.29217626477, -828061.1328380521])
    bar = dtcbf.half_space(c, float(c @ x) - 1e-8, name="h0")
    flt = dtcbf.SafetyFilter(dtcbf.LinearSystem(np.eye(2), np.eye(2)),
                             [dtcbf.HighOrderCBF(bar, gammas=(0.5,))],
                             u_min=[-1e-3, -1e-3], u_max=[1e-3, 1e-3])  # fmt: skip
    r = flt.solve(x, np.zeros(2))  # raised ValidationError: "declared affine=True but ..."
    # psi1 = -0.5e-8 - c.u <= -0.5e-8 + |c|_1 1e-3 < 0 over the box: infeasible (the rows'
    # own affinity test sees the rounding of 1e6-sized terms, so it is not claimed proven)
    assert not r.feasible
    assert r.status in (dtcbf.Status.INFEASIBLE, dtcbf.Status.NO_FEASIBLE_FOUND)
    # a barrier that is not affine is still refused, also one small by cancellation itself
    with pytest.raises(dtcbf.ValidationError, match="not affine"):
        bent = dtcbf.Barrier(lambda x: x[0] ** 2 - 1.0, affine=True, name="bent")
        bent.batch(np.array([[0.0, 0.0], [2.0, 0.0], [1.0, 0.0]]))
    with pytest.raises(dtcbf.ValidationError, match="not affine"):  # bends by 0.25 at 1e6
        far = dtcbf.Barrier(lambda x: x[0] ** 2 - 1e12, affine=True, name="far")
        far.batch(np.array([[1e6], [1e6 + 1.0]]))


def test_a_barrier_small_by_cancellation_passes_its_batch_check():
    """Found by fuzzing: ``half_space`` with terms of 1e8 and ``h = -9.6`` failed its own
    check that ``fn_batch`` equals ``fn`` (``n @ x`` and ``X @ n`` round apart by 1.5e-8, a
    tolerance relative to |h| refused it)."""
    n = np.array([116.48855642823324, -99.09984932773398])
    x = np.array([226812.29217626477, -828061.1328380521])
    lo = np.array([-0.04413451281097251, -0.00076721440474942])
    hi = np.array([0.00113814291577729, 0.00012979972305375])
    flt = dtcbf.SafetyFilter(
        dtcbf.LinearSystem(np.eye(2), np.eye(2)),
        [dtcbf.HighOrderCBF(dtcbf.half_space(n, 108481760.44216305, name="h"), gammas=(0.46,))],
        u_min=lo, u_max=hi,
    )  # fmt: skip
    r = flt.solve(x, np.array([-0.02113802535210323, -0.0004991463833236]))
    assert r.feasible  # raised: "fn_batch disagrees with fn ..."
    # a fn_batch that computes another function is still refused
    wrong = dtcbf.Barrier(lambda x: x[0], fn_batch=lambda X: X[:, 0] * (1 + 1e-6), name="w")
    with pytest.raises(dtcbf.ValidationError, match="fn_batch disagrees with fn"):
        wrong.batch(np.array([[1.0], [2.0], [3.0]]))


def test_an_input_whose_scale_the_probes_miss_voids_the_proof():
    """Issue 22's fuzz: a unicycle whose turn rate is in units of 1e8 with no input_scale (the
    probes, one unit wide, see psi1 flat along it). Turning around is feasible (psi1 = 0.15 at
    u = (1e8, pi/dt 1e8)), so "infeasible" must not be claimed: far along the unbounded input
    the row changes where its model is flat (it passed the affinity test's tolerance, which
    grows with the distance times the whole gradient)."""
    dt, s = 0.1, 1e8

    def step(x, u, k):
        th = x[1] + dt * u[1] / s
        return np.array([x[0] + dt * u[0] / s * np.cos(th), th])

    h = dtcbf.Barrier(lambda x: 1.0 - x[0], name="wall")
    flt = dtcbf.SafetyFilter(
        dtcbf.DiscreteSystem(step, nx=2, nu=2), [dtcbf.AdaptiveCBF(h, 1)],
        u_min=[1e8, -np.inf], u_max=[2e8, np.inf],
    )  # fmt: skip
    x = np.array([0.9, 0.0])
    assert flt.rows_at(x, np.array([1e8, np.pi / dt * s, 0.5]))[0] > 0.1  # a feasible input
    res = flt.solve(x, np.array([2e8, 0.0]))
    assert res.status is not dtcbf.Status.INFEASIBLE, res.diagnosis
