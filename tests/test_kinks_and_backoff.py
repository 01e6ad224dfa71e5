"""Strict verdicts at kinks, and feasible meaning psi >= 0 up to rounding (issue 22, items 1-2).

Every row here is written out by hand and evaluated independently of the library:

* a kink of the step or the barrier at the returned input does not widen the check's
  tolerance (it is ``tol * ||grad g||`` plus the rounding of the row's evaluation, measured over
  a few ulps, not the tangent stencil's second differences);
* the solve aims at rows tightened by ``margin * tol`` (the back-off), so a feasible verdict's
  hard rows are ``>= 0`` up to rounding whenever the tightened problem is feasible -- at every
  scale of the barrier and of the inputs.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

import dtcbf

EPS = np.finfo(float).eps
# each example of the property below builds new functions (its numbers are frozen into them):
# on the compiled engine every example compiles a rows kernel (~0.6 s)
COMPILED_EXAMPLES = 6
TOL = dtcbf.FilterOptions().tol


def _kinked(a: float, kink: float, gamma: float, x: float, bound: float = 2.0):
    """x+ = x + a max(u, kink), h = x: psi(u) = a max(u, kink) + gamma x (flat below the kink)."""

    def step(s, u, k):
        return np.array([s[0] + a * np.maximum(u[0], kink)])

    system = dtcbf.DiscreteSystem(step, nx=1, nu=1, name="kinked")
    cbf = dtcbf.HighOrderCBF(dtcbf.Barrier(lambda s: s[0], name="h"), gammas=(gamma,))
    flt = dtcbf.SafetyFilter(system, [cbf], u_min=[-bound], u_max=[bound])
    return flt, (lambda u: a * max(u, kink) + gamma * x)


@pytest.mark.parametrize("short", [1e-8, 1e-7, 3e-7])
def test_a_kink_at_the_returned_input_does_not_widen_the_tolerance(short):
    """The optimum sits just past a kink of the step (issue 22: 0.39 max(u, -0.724)); the
    row's tolerance stays tol * |slope| * D (it was 3e-6, 3000 times that, from the stencil's
    second differences across the kink) and the returned row is >= 0."""
    a, kink, gamma = 0.39, -0.724, 0.5
    x = (-a * kink - short) / gamma  # psi = -short on the flat side: u must pass the kink
    flt, psi = _kinked(a, kink, gamma, x)
    res = flt.solve(np.array([x]), np.array([-2.0]))
    assert res.feasible and res.u[0] > kink
    assert res.tol[0] <= 1.01 * TOL * a * 2.0 + 64 * EPS * abs(a * kink), res.tol
    assert psi(res.u[0]) >= 0.0, psi(res.u[0])


@settings(max_examples=60, deadline=None)
@given(
    a=st.floats(0.05, 2.0), kink=st.floats(-1.5, 1.5), gamma=st.floats(0.1, 0.9),
    short=st.floats(1e-10, 1e-3),
)  # fmt: skip
# found by this test: SQP ended 1e-7 before the kink, psi -1e-10 within the tolerance; the
# back-off's QP point did not rise (its tangent straddles the kink), so it goes on along the
# same direction, twice as long each time (fails on the previous code, both engines)
@example(a=1.0, kink=1.1114582487322618e-07, gamma=0.5, short=1e-10)
def test_kinked_steps_feasible_means_psi_at_least_zero(a, kink, gamma, short):
    """Random kinks with the optimum just past them: the verdict is feasible (a point exists
    past the kink, in the box) and the true row at the returned input is >= -(rounding)."""
    x = (-a * kink - short) / gamma
    u_star = kink + short / a
    if u_star >= 2.0 - 1e-6:
        return
    flt, psi = _kinked(a, kink, gamma, x)
    res = flt.solve(np.array([x]), np.array([-2.0]))
    assert res.feasible, res.diagnosis
    terms = abs(a * kink) + abs(gamma * x)
    assert psi(res.u[0]) >= -64 * EPS * terms, (psi(res.u[0]), res.u, u_star)
    assert abs(res.u[0] - u_star) <= 1e-6, (res.u, u_star)


def _absolute_barrier(c: float):
    """x+ = x + u, h = c (0.5 - |x - 0.3|) (a kink of the barrier at x = 0.3)."""
    system = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    h = dtcbf.Barrier(lambda s: c * (0.5 - abs(s[0] - 0.3)), name="abs")
    return dtcbf.SafetyFilter(system, [dtcbf.HighOrderCBF(h, gammas=(0.5,))], u_min=[-1], u_max=[1])


@pytest.mark.parametrize("c", [1e-8, 1.0, 1e8])
def test_a_kink_of_the_barrier_is_held_strictly_at_every_scale(c):
    """From x = 0.3 (on the kink), u_nom pushing out: psi = h(x + u) - 0.5 h(x) >= 0 gives
    |u| <= 0.25; the returned u is 0.25 backed off, its row >= 0, the same at every scale."""
    res = _absolute_barrier(c).solve(np.array([0.3]), np.array([1.0]))
    psi = c * (0.5 - abs(res.u[0])) - 0.5 * c * 0.5
    assert res.feasible and psi >= -64 * EPS * c, psi
    assert res.u[0] == pytest.approx(0.25, abs=1e-8)


@pytest.mark.parametrize("scale", [1e-6, 1.0, 1e6])
@pytest.mark.parametrize("u_nom", [1e5, 8e4, 79370.0526])
def test_a_cubic_barrier_with_wide_inputs_is_held_strictly(scale, u_nom):
    """Issue 22 item 4: x+ = x + 1e-5 u, h = c (1 - x^3), |u| <= 1e5 from x = 0: psi =
    c (0.5 - 1e-15 u^3) >= 0 for u <= 79370.0525... A nominal within the check's tolerance past
    the boundary (79370.0526, 1.5e-6 past it: tol * D is 1e-4 here) was returned as it came
    (psi = -3e-11 c); the back-off returns a point inside, at every barrier scale."""
    system = dtcbf.DiscreteSystem(lambda s, u, k: np.array([s[0] + 1e-5 * u[0]]), nx=1, nu=1)
    h = dtcbf.Barrier(lambda s, c=scale: c * (1.0 - s[0] ** 3), name="cubic")
    flt = dtcbf.SafetyFilter(
        system, [dtcbf.HighOrderCBF(h, gammas=(0.5,))], u_min=[-1e5], u_max=[1e5]
    )
    res = flt.solve(np.array([0.0]), np.array([u_nom]))
    x1 = 1e-5 * res.u[0]
    psi = 0.5 - x1**3  # psi / c
    assert res.feasible and psi >= -64 * EPS, psi
    assert res.u[0] == pytest.approx(0.5 ** (1 / 3) * 1e5, abs=1e-3)


def test_the_back_off_is_an_option_with_a_checked_range():
    assert dtcbf.FilterOptions().margin == 2.0
    assert dtcbf.FilterOptions(margin=0.5).margin == 0.5
    with pytest.raises(dtcbf.ValidationError, match=r"margin = 101.0; it must lie in \(0, 100\]"):
        dtcbf.FilterOptions(margin=101)
    with pytest.raises(dtcbf.ValidationError, match=r"margin = 0; it must be a finite number"):
        dtcbf.FilterOptions(margin=0)


CASES = Path(__file__).parent / "data" / "fuzz_backoff_cases.json"


@pytest.mark.parametrize("case", json.loads(CASES.read_text())["cases"],
                         ids=lambda c: f"{c['seed']}-{c['problem']}-{c['k']}")  # fmt: skip
def test_fuzz_steps_whose_row_sat_at_minus_tol_are_backed_off(fuzz, case, engine):
    """Steps of the fuzz whose feasible verdict kept a row at -0.95 tol (seed 505), both
    engines alike: problem 281, a CLF row the probes find affine (its curvature below
    ``affine_tol``) whose exact QP missed its margin -- a feasible point with a row below
    zero is now moved inwards as an infeasible one was (``StepSolver._move_inwards``);
    problem 192, an adaptive CBF's gain CLF rows and two slack rows whose back-off QP DAQP
    declared infeasible (the slack's coefficient 5e-6 of its row's gradient; the input at
    its bound) -- the slacks are now raised until their rows are ``margin * tol`` inside
    (``numerics.slacks_raised``); seed 808, problem 494, a half-plane row at -0.5 of the
    library's tolerance whose back-off QP DAQP declared infeasible in the cost's metric (a
    CLF's delta weighted 1e-12 against 1) -- solved again in the scaled inputs' metric; and
    its step 24, where the CLF's slack row was below zero too and both QPs failed on its
    slack -- the slacks are raised first and the QP centred there. Every row of these
    verdicts is now >= 0."""
    p = fuzz.build_problem(case["seed"], case["problem"])
    flt = p.make_filter(engine)
    x = np.array(case["x"])
    flt.prepare(x, case["k"])
    r = flt.solve(x, np.array(case["u_nom"]), case["k"], aux=fuzz.as_aux(case["aux"]),
                  commit=False)  # fmt: skip
    assert r.feasible
    g = np.array(list(r.constraints.values()))
    assert case["psi"] < 0 and r.constraints[case["row"]] > 0
    assert np.all(g >= 0), dict(zip(r.constraints, g))
