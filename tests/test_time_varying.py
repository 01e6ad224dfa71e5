"""Time-varying barriers ``h(x, k)``: the ψ chain reads ``h(x_{k+i}, k + i)`` along the
prediction (a barrier reading a frozen ``k`` is not safe), on both engines; Theorem 1 with time
as a property: a run feasible at every step from a start inside every set of the chain keeps
``h(x_k, k) >= 0``."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import dtcbf
from dtcbf import Barrier, HighOrderCBF, LinearSystem, SafetyFilter, simulate

T = 0.1
A = np.block([[np.eye(2), T * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
B = np.vstack([np.zeros((2, 2)), T * np.eye(2)])
PLANE = LinearSystem(A, B, dt=T, name="planar double integrator")
RADIUS = 0.5


def moving_obstacle(x, k):  # the obstacle moves down the y axis across the robot's path
    cy = 1.5 - 0.15 * k
    return (x[0] - 2.0) ** 2 + (x[1] - cy) ** 2 - 0.25


def to_goal(k, x):
    return np.array([1.5 * (4.0 - x[0]) - 1.5 * x[2], 1.5 * (0.0 - x[1]) - 1.5 * x[3]])


def _filter(barrier, gammas=(0.3, 0.3), bound=4.0):
    return SafetyFilter(PLANE, [HighOrderCBF(barrier, gammas=gammas)], u_min=[-bound] * 2,
                        u_max=[bound] * 2)  # fmt: skip


def test_a_function_of_x_and_k_is_time_varying():
    assert Barrier(moving_obstacle).time_varying
    assert not Barrier(lambda x: x[0]).time_varying
    assert not Barrier(lambda x, k=0: x[0]).time_varying  # k optional: a function of x
    assert Barrier(lambda x, k=0: x[0] - k, time_varying=True).time_varying
    h = Barrier(moving_obstacle, name="obs")
    x = np.array([2.0, 1.5, 0.0, 0.0])
    assert h(x, 0) == -(RADIUS**2) and h(x, 10) == pytest.approx(1.5**2 - RADIUS**2)
    X = np.tile(x, (3, 1))
    np.testing.assert_allclose(h.batch(X, k=np.array([0, 5, 10])),
                               [moving_obstacle(x, kk) for kk in (0, 5, 10)])  # fmt: skip


def test_fn_batch_of_a_time_varying_barrier_takes_the_times():
    def batched(X, K):
        cy = 1.5 - 0.15 * K
        return (X[:, 0] - 2.0) ** 2 + (X[:, 1] - cy) ** 2 - RADIUS**2

    h = Barrier(moving_obstacle, fn_batch=batched, name="obs")
    X = np.random.default_rng(0).normal(size=(4, 4))
    np.testing.assert_allclose(h.batch(X, k=np.arange(4)),
                               [moving_obstacle(X[i], i) for i in range(4)])  # fmt: skip


def test_the_moving_obstacle_is_avoided_where_a_frozen_time_hits_it(engine):
    """The barrier that reads the step's ``k`` from a closure is frozen during the two-step
    prediction: it reports every step feasible while the robot enters the obstacle. The
    time-varying barrier keeps it out."""
    clock = {"k": 0}

    def frozen(x):
        return moving_obstacle(x, clock["k"])

    x0 = np.zeros(4)
    steps = 60

    def nominal_ticking(k, x):
        clock["k"] = k
        return to_goal(k, x)

    flt = _filter(Barrier(frozen, name="obs"))
    flt = SafetyFilter(PLANE, flt.blocks, u_min=flt.u_min, u_max=flt.u_max, engine="host")
    frozen_run = simulate(PLANE, flt, x0, steps=steps, nominal=nominal_ticking)
    truth = np.array([moving_obstacle(x, k) for k, x in enumerate(frozen_run.x)])
    assert frozen_run.feasible.all() and truth.min() < -0.2  # silently unsafe (-0.226)

    tv = Barrier(moving_obstacle, name="obs")
    run = simulate(PLANE, _filter(tv), x0, steps=steps, nominal=to_goal)
    assert run.feasible.all()
    h = run.barriers["obs"]
    np.testing.assert_allclose(h, [moving_obstacle(x, k) for k, x in enumerate(run.x)])
    assert h.min() >= -1e-9
    assert np.abs(run.u - run.u_nom).max() > 0.1  # the filter acted


def test_the_relative_degree_is_checked_with_the_time_argument():
    tv = Barrier(moving_obstacle, name="obs")
    assert dtcbf.detect_relative_degree(PLANE, tv, np.zeros(4), k=7) == 2
    flt = SafetyFilter(PLANE, [HighOrderCBF(tv, gammas=(0.3,))], u_min=[-4.0] * 2,
                       u_max=[4.0] * 2)  # fmt: skip
    with pytest.raises(dtcbf.RelativeDegreeError):
        flt.solve(np.zeros(4), np.zeros(2), 3)


def test_both_engines_give_the_same_steps():
    tv = Barrier(moving_obstacle, name="obs")
    runs = []
    for engine in ("compiled", "host"):
        flt = SafetyFilter(PLANE, [HighOrderCBF(tv, gammas=(0.3, 0.3))], u_min=[-4.0] * 2,
                           u_max=[4.0] * 2, engine=engine)  # fmt: skip
        runs.append(simulate(PLANE, flt, np.zeros(4), steps=50, nominal=to_goal))
        assert flt.engine == engine
    np.testing.assert_array_equal(runs[0].feasible, runs[1].feasible)
    np.testing.assert_allclose(runs[0].u, runs[1].u, rtol=1e-7, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    speed=st.floats(0.0, 0.15),
    g1=st.floats(0.05, 0.9),
    g2=st.floats(0.05, 0.9),
    bound=st.sampled_from([1.0, 4.0, 20.0]),
    seed=st.integers(0, 2**16),
)
def test_theorem_1_with_time(speed, g1, g2, bound, seed):
    """Every step feasible, the start inside {h >= 0} and {psi_1 >= 0} (at k = 0): then
    ``h(x_k, k) >= 0`` at every step."""
    rng = np.random.default_rng(seed)
    phase = float(rng.uniform(0, 2 * math.pi))

    def h(x, k):
        cy = 1.5 * math.cos(phase + speed * k)
        return (x[0] - 2.0) ** 2 + (x[1] - cy) ** 2 - RADIUS**2

    x0 = np.array([0.0, float(rng.uniform(-1, 1)), 0.0, 0.0])
    bar = Barrier(h, name="obs")
    flt = SafetyFilter(PLANE, [HighOrderCBF(bar, gammas=(g1, g2))], u_min=[-bound] * 2,
                       u_max=[bound] * 2, engine="host")  # fmt: skip
    run = simulate(PLANE, flt, x0, steps=50, nominal=to_goal)
    h0, h1 = h(x0, 0), h(PLANE.step(x0, np.zeros(2), 0), 1)
    inside = h0 >= 0 and (h1 - h0 + g1 * h0) >= 0
    if run.feasible.all() and inside:
        assert run.barriers["obs"].min() >= -1e-9 * max(1.0, abs(h0))


def test_an_adaptive_cbf_reads_the_time_too():
    """AdaptiveCBF's chain (23) on a time-varying barrier: both engines, the same steps, and
    the barrier recorded at (x_k, k)."""
    tv = Barrier(moving_obstacle, name="obs")
    runs = []
    for engine in ("compiled", "host"):
        flt = SafetyFilter(PLANE, [dtcbf.AdaptiveCBF(tv, 2)], u_min=[-4.0] * 2, u_max=[4.0] * 2,
                           engine=engine)  # fmt: skip
        runs.append(simulate(PLANE, flt, np.zeros(4), steps=40, nominal=to_goal))
        assert flt.engine == engine
    np.testing.assert_array_equal(runs[0].feasible, runs[1].feasible)
    np.testing.assert_allclose(runs[0].u, runs[1].u, rtol=1e-6, atol=1e-8)
    h = runs[1].barriers["obs"]
    np.testing.assert_allclose(h, [moving_obstacle(x, k) for k, x in enumerate(runs[1].x)])


# -- time-varying CLFs and references -----------------------------------------------------------

LINE = LinearSystem(np.array([[1.0, T], [0.0, 1.0]]), np.array([[0.0], [T]]), dt=T,
                    name="double integrator")  # fmt: skip


def _ref(k):  # p_ref(t) = sin t, v_ref = cos t at t = k T
    return np.array([math.sin(T * k), math.cos(T * k)])


def _V(e):
    return e[0] ** 2 + 0.5 * e[0] * e[1] + 0.5 * e[1] ** 2


def _V_of_time(x, k):  # the same CLF written as a function of the state and time
    e0, e1 = x[0] - math.sin(T * k), x[1] - math.cos(T * k)
    return e0**2 + 0.5 * e0 * e1 + 0.5 * e1**2


def _clf_filter(clf):
    return SafetyFilter(LINE, [clf], u_min=[-5.0], u_max=[5.0])


def test_a_clf_of_x_and_k_is_time_varying():
    assert dtcbf.CLF(_V_of_time, c3=0.2).time_varying
    assert not dtcbf.CLF(_V, c3=0.2).time_varying
    assert dtcbf.CLF(lambda x, k=0: x @ x, c3=0.2, time_varying=True).time_varying


def test_the_row_reads_v_at_k_plus_1_and_the_reference_at_its_own_time():
    clf = dtcbf.CLF(_V, c3=0.2, rate="value", goal=_ref, name="track")
    tv = dtcbf.CLF(_V_of_time, c3=0.2, rate="value", name="track")
    for c in (clf, tv):
        c.check_system(LINE)
    rng = np.random.default_rng(3)
    xs = rng.normal(size=(2, 5, 2))
    Z = rng.normal(size=(5, 1))
    for k in (0, 7, 40):
        want = Z[:, 0] - (
            np.array([_V_of_time(x, k + 1) for x in xs[1]]) - 0.8 * _V_of_time(xs[0, 0], k)
        )
        np.testing.assert_allclose(clf.rows(xs, Z, None, k)[:, 0], want, rtol=1e-12)
        np.testing.assert_allclose(tv.rows(xs, Z, None, k)[:, 0], want, rtol=1e-12)
        assert clf.report(xs, None, k)["track"] == pytest.approx(_V_of_time(xs[0, 0], k))


def test_a_reference_clf_tracks_and_a_fixed_goal_does_not():
    runs = {}
    for label, clf in {
        "reference": dtcbf.CLF(_V, c3=0.2, rate="value", goal=_ref, weight=1e4),
        "time-varying V": dtcbf.CLF(_V_of_time, c3=0.2, rate="value", weight=1e4),
        "fixed goal": dtcbf.CLF(_V, c3=0.2, rate="value", goal=[0.5, 0.0], weight=1e4),
    }.items():
        tr = simulate(LINE, _clf_filter(clf), np.zeros(2), steps=200,
                      nominal=lambda k, x: np.zeros(1))  # fmt: skip
        assert tr.feasible.all()
        err = np.array([x[0] - math.sin(T * k) for k, x in enumerate(tr.x)])
        runs[label] = (tr, float(np.abs(err[-50:]).max()))
    assert runs["reference"][1] < 0.3 and runs["fixed goal"][1] > 1.0
    np.testing.assert_allclose(runs["reference"][0].u, runs["time-varying V"][0].u, atol=1e-9)


def test_a_time_varying_clf_the_input_cannot_move_is_refused():
    clf = dtcbf.CLF(lambda x, k: (x[0] - math.sin(T * k)) ** 2, c3=0.2)  # position only
    flt = _clf_filter(clf)
    with pytest.raises(dtcbf.RelativeDegreeError, match="does not depend on u_k.*velocity"):
        flt.solve(np.zeros(2), np.zeros(1))


def test_a_bad_reference_is_refused_when_the_filter_is_built():
    with pytest.raises(dtcbf.ValidationError, match=r"goal\(0\) returned .*2 finite numbers"):
        _clf_filter(dtcbf.CLF(_V, c3=0.2, goal=lambda k: np.zeros(3)))

    def broken(k):
        raise KeyError(k)

    with pytest.raises(dtcbf.ValidationError, match=r"goal\(k\) failed at k = 0: KeyError"):
        _clf_filter(dtcbf.CLF(_V, c3=0.2, goal=broken))


def test_v_batch_of_a_time_varying_clf_takes_the_times():
    def batched(X, K):
        e0, e1 = X[:, 0] - np.sin(T * K), X[:, 1] - np.cos(T * K)
        return e0**2 + 0.5 * e0 * e1 + 0.5 * e1**2

    one = dtcbf.CLF(_V_of_time, c3=0.2, rate="value")
    many = dtcbf.CLF(_V_of_time, c3=0.2, rate="value", V_batch=batched)
    xs = np.random.default_rng(4).normal(size=(2, 6, 2))
    Z = np.zeros((6, 1))
    np.testing.assert_allclose(many.rows(xs, Z, None, 9), one.rows(xs, Z, None, 9), rtol=1e-12)
