"""High-order DT-CLFs: the ψ construction on ``-V`` drives a ``V`` of positions of a
second-order system to zero where the one-step CLF is refused; the decay bound it implies,
``V_{k+1} <= (1 - gamma_1) V_k - (1 - gamma_2)^k psi_1(x_0)``, holds along random runs whose
slack stays 0 (a property over random double integrators, gains and goals)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import dtcbf
from dtcbf import CLF, HighOrderCLF, LinearSystem, SafetyFilter, simulate


def _double_integrator(T=0.1):
    return LinearSystem(np.array([[1.0, T], [0.0, 1.0]]), np.array([[0.0], [T]]), dt=T,
                        name="double integrator")  # fmt: skip


def _position(e):
    return e[0] ** 2


def _zero(k, x):
    return np.zeros(1)


def test_a_position_clf_needs_the_high_order_form_and_then_converges():
    system = _double_integrator()
    one_step = SafetyFilter(system, [CLF(_position, c3=0.2, goal=[1.0, 0.0])])
    with pytest.raises(dtcbf.RelativeDegreeError, match="high-order DT-CLF|velocity"):
        one_step.solve(np.zeros(2), np.zeros(1))
    clf = HighOrderCLF(_position, (0.2, 0.3), goal=[1.0, 0.0], weight=1e4)
    flt = SafetyFilter(system, [clf], u_min=[-5.0], u_max=[5.0])
    tr = simulate(system, flt, np.zeros(2), steps=100, nominal=_zero)
    assert tr.feasible.all()
    assert tr.values["V"][0] == pytest.approx(1.0)  # report: V itself, not -V
    assert tr.values["V"][-1] < 1e-9
    assert set(tr.extras) == {"delta[V]"} and set(tr.constraints) == {"clf2[V]"}
    r = flt.solve(np.zeros(2), np.zeros(1))
    assert r.delta.shape == (1,) and r.delta[0] >= 0


def test_the_declared_order_is_checked():
    flt = SafetyFilter(_double_integrator(), [HighOrderCLF(_position, (0.5,))])
    with pytest.raises(dtcbf.RelativeDegreeError, match="relative degree 2"):
        flt.solve(np.array([1.0, 0.0]), np.zeros(1))


def test_order_one_is_the_hard_dt_clf():
    system = _double_integrator()

    def V(e):
        return e[0] ** 2 + 0.5 * e[0] * e[1] + 0.5 * e[1] ** 2

    hard = SafetyFilter(system, [CLF(V, c3=0.05, rate="value", relaxed=False)])
    high = SafetyFilter(system, [HighOrderCLF(V, (0.05,), weight=1e8)])
    for x in ([1.0, 0.0], [0.3, -2.0], [-1.5, 0.7]):
        a, b = hard.solve(np.array(x), np.zeros(1)), high.solve(np.array(x), np.zeros(1))
        assert a.feasible and b.feasible and b.delta[0] == 0.0
        np.testing.assert_allclose(b.u, a.u, rtol=1e-7, atol=1e-9)


def test_a_reference_and_a_time_varying_v_are_the_same_clf():
    system, T = _double_integrator(), 0.1

    def ref(k):
        return np.array([math.sin(T * k), math.cos(T * k)])

    def V_of_time(x, k):
        return (x[0] - math.sin(T * k)) ** 2

    runs = [
        simulate(system, SafetyFilter(system, [c], u_min=[-5.0], u_max=[5.0]), np.zeros(2),
                 steps=150, nominal=_zero)
        for c in (HighOrderCLF(_position, (0.3, 0.3), goal=ref, weight=1e4),
                  HighOrderCLF(V_of_time, (0.3, 0.3), weight=1e4))
    ]  # fmt: skip
    np.testing.assert_allclose(runs[0].u, runs[1].u, atol=1e-9)
    err = np.abs([x[0] - math.sin(T * k) for k, x in enumerate(runs[0].x)])
    assert err[-50:].max() < 0.05  # it tracks the moving reference


@settings(max_examples=25, deadline=None)
@given(
    T=st.floats(0.05, 0.3),
    g1=st.floats(0.05, 0.6),
    g2=st.floats(0.05, 0.6),
    goal=st.floats(-3.0, 3.0),
    p0=st.floats(-3.0, 3.0),
    v0=st.floats(-2.0, 2.0),
)
def test_the_decay_bound_holds_where_the_slack_is_zero(T, g1, g2, goal, p0, v0):
    system = _double_integrator(T)
    flt = SafetyFilter(system, [HighOrderCLF(_position, (g1, g2), goal=[goal, 0.0], weight=1e9)])
    tr = simulate(system, flt, np.array([p0, v0]), steps=40, nominal=_zero)
    assert tr.feasible.all()
    V = (tr.x[:, 0] - goal) ** 2
    psi1_0 = (1 - g1) * V[0] - V[1]  # psi_1(x_0) of psi_0 = -V, under the applied u_0
    assert tr.values["psi1[V]"][0] == pytest.approx(psi1_0, rel=1e-9, abs=1e-12)
    scale = max(1.0, float(V.max()))
    # the bound rests on psi_2 >= 0 at every step before: it holds up to the first slack
    # (near the goal, psi_1 > 0 asks for a decay V cannot keep up as it nears 0)
    slack = np.flatnonzero(tr.extras["delta[V]"] > 0)
    for k in range(int(slack[0]) if slack.size else tr.steps):
        bound = (1 - g1) * V[k] - (1 - g2) ** k * psi1_0
        assert V[k + 1] <= bound + 1e-9 * scale, (k, V[k + 1], bound)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("inf"), "big"])
def test_a_bad_weight_is_refused(bad):
    with pytest.raises(dtcbf.ValidationError, match="weight"):
        HighOrderCLF(_position, (0.5, 0.5), weight=bad)


def test_a_high_order_clf_filter_travels_to_other_processes():
    flt = SafetyFilter(_double_integrator(), [HighOrderCLF(_position, (0.2, 0.3), goal=[1.0, 0.0])])
    dtcbf.check_picklable(flt)


@pytest.mark.parametrize("kind", ["high-order CLF", "soft CBF"])
def test_a_row_its_slack_satisfies_is_never_reported_infeasible(kind):
    """Near the goal with a 1e9 price, SQP's line search failed from every start and a step
    whose slack row is satisfiable by the slack alone came out "no feasible input found"; the
    slack raised by the row's shortfall restores a feasible input (then SQP from there)."""
    T, g1, g2 = 0.25, 0.2336714048701115, 0.5859375
    system = _double_integrator(T)
    if kind == "soft CBF":
        block = dtcbf.HighOrderCBF(dtcbf.Barrier(lambda x: -(x[0] ** 2)), (g1, g2), soft=1e9)
    else:
        block = HighOrderCLF(_position, (g1, g2), weight=1e9)
    flt = SafetyFilter(system, [block])
    r = flt.solve(np.array([-0.00062246, 0.00248979]), np.zeros(1), 12)
    assert r.feasible
    assert r.policy in ("optimal", "slack-restored")
    assert r.u[0] == pytest.approx(-0.00996, abs=1e-4)  # the optimum, not the restored start


@pytest.mark.parametrize(
    "block",
    [
        CLF(_position, c3=0.2),
        HighOrderCLF(_position, (0.3, 0.3)),
        dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.3, 0.3), soft=10.0),
        dtcbf.AdaptiveCBF(dtcbf.upper_limit(0, 1.0), 3, clf=dtcbf.GainCLF(targets=0.5)),
    ],
    ids=["CLF", "HighOrderCLF", "soft CBF", "AdaptiveCBF+GainCLF"],
)
def test_the_declared_slack_rows_are_unit_slacks(block):
    """What the restoration relies on: raising a declared extra by s raises its row by s
    exactly and leaves every other row as it was."""
    rng = np.random.default_rng(7)
    B, n = 4, block.horizon + 1
    xs = rng.normal(size=(n, B, 2))
    extras = rng.uniform(0.1, 0.9, size=(B, block.n_extra))
    aux = block.initial_aux()
    base = block.rows(xs, extras, aux, 0)
    assert block.slack_rows, "each of these blocks has slack rows"
    for row, extra in block.slack_rows:
        bumped = extras.copy()
        bumped[:, extra] += 0.25
        diff = block.rows(xs, bumped, aux, 0) - base
        np.testing.assert_allclose(diff[:, row], 0.25, rtol=1e-12)
        np.testing.assert_allclose(np.delete(diff, row, axis=1), 0.0, atol=1e-12)


@pytest.mark.parametrize("bad", [None, (), "fast", 0.5])
def test_the_gains_of_a_high_order_clf_are_asked_for_by_its_own_name(bad):
    with pytest.raises(dtcbf.ValidationError, match=r"gammas = .*HighOrderCLF\(V, gammas=") as e:
        HighOrderCLF(_position, bad)
    assert "alphas" not in str(e.value)  # HighOrderCLF takes no alphas


def test_a_hard_clf_takes_a_priority():
    assert CLF(_position, c3=0.2, relaxed=False, priority=2).priority == 2
    with pytest.raises(dtcbf.ValidationError, match="priority = .* must be an integer"):
        CLF(_position, c3=0.2, priority=0.5)
