"""Automatic vectorisation by transposition (dtcbf.engines.vectorise) and the host engine's
batched evaluation: a user's ``step`` / ``h`` written for one state is called once on a
transposed batch when that gives the one-at-a-time values, and one state at a time otherwise
(silently); the host engine's rows and a filter's steps are the same either way."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from numpy.testing import assert_allclose

import dtcbf
from dtcbf.constraints.blocks import psi_table
from dtcbf.engines.host import unique_rows
from dtcbf.engines.vectorise import Transposition, agree
from dtcbf.numerics import linear_chain

BOTH_ENGINES = False  # the host engine is the subject; the filters say engine="host"

T = 0.05


# -- functions written for one state ---------------------------------------------------------
def unicycle_np(x, u, k):
    """Vectorisable: NumPy ufuncs on entries, the result built with np.array."""
    return np.array(
        [x[0] + T * x[3] * np.cos(x[2]), x[1] + T * x[3] * np.sin(x[2]), x[2] + T * u[0],
         x[3] + T * u[1]]
    )  # fmt: skip


def unicycle_math(x, u, k):
    """Not vectorisable: float() and math.cos need one number."""
    px, py, th, v = float(x[0]), float(x[1]), float(x[2]), float(x[3])
    return np.array(
        [px + T * v * math.cos(th), py + T * v * math.sin(th), th + T * float(u[0]),
         v + T * float(u[1])]
    )  # fmt: skip


def unicycle_branch(x, u, k):
    """Not vectorisable: a branch on a value ("truth value ambiguous" on a batch)."""
    v = x[3] if x[3] > 0 else 0.0 * x[3]
    return unicycle_np(np.array([x[0], x[1], x[2], v]), u, k)


def unicycle_list(x, u, k):
    """Returns a list: refused on a batch (not a float64 array), converted one at a time."""
    return [float(v) for v in unicycle_np(x, u, k)]


def obstacle(x):
    return (x[0] - 2.0) ** 2 + (x[1] - 0.1) ** 2 - 0.6**2


W = np.array([1.0, -2.0, 0.5, 0.25])


def h_dot(x):
    return 1.0 - np.dot(x, W)  # (nx, B) . (nx,) does not align (unless B == nx: then wrong)


def h_max(x):
    return 2.0 - max(x[0], x[1])  # the builtin max compares whole rows: ambiguous


def h_sum(x):
    return 3.0 - x[0] - 0.1 * x.sum()  # runs on a batch, but sums every candidate's states


def h_size(x):
    return 3.0 - x[0] * x.size / 4.0  # x.size is nx for one state, nx * B for a batch


def h_timed(x, k):
    return 1.5 - x[3] - 0.01 * k


def _states(rng, n, nx=4):
    return rng.normal(size=(n, nx))


def _loop_step(step, X, U, k=0):
    return np.array([np.asarray(step(x, u, k), dtype=float) for x, u in zip(X, U)])


# -- the mechanism -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "step, accepted",
    [(unicycle_np, True), (unicycle_math, False), (unicycle_branch, False),
     (unicycle_list, False)],
)  # fmt: skip
def test_step_batch_is_the_one_at_a_time_map(rng, step, accepted):
    system = dtcbf.DiscreteSystem(step, nx=4, nu=2)
    X, U = _states(rng, 7), rng.normal(size=(7, 2))
    got = system.step_batch(X, U, 3)
    # bit for bit on the deciding batch (its values are the one-at-a-time ones), to rounding
    # after (NumPy's transcendental loops on arrays may differ in the last bit)
    assert_allclose(got, _loop_step(step, X, U, 3), rtol=1e-13, atol=0, err_msg="first batch")
    assert system.transposition.accepted is accepted
    assert system.transposition.refused is not accepted
    X2, U2 = _states(rng, 5), rng.normal(size=(5, 2))
    assert_allclose(system.step_batch(X2, U2, 4), _loop_step(step, X2, U2, 4), rtol=1e-13,
                    atol=1e-15, err_msg="a later batch")  # fmt: skip
    assert system.batched is accepted


@pytest.mark.parametrize(
    "fn, accepted", [(obstacle, True), (h_dot, False), (h_max, False), (h_sum, False),
                     (h_size, False)],
)  # fmt: skip
def test_barrier_batch_is_the_one_at_a_time_values(rng, fn, accepted):
    bar = dtcbf.Barrier(fn, name="h")
    X = _states(rng, 6)
    ref = np.array([fn(x) for x in X])
    assert_allclose(bar.batch(X), ref, rtol=1e-13, atol=1e-15)
    assert bar.transposition.accepted is accepted
    X2 = _states(rng, 9).reshape(3, 3, 4)  # any leading shape
    ref2 = np.array([fn(x) for x in X2.reshape(-1, 4)]).reshape(3, 3)
    assert_allclose(bar.batch(X2), ref2, rtol=1e-13, atol=1e-15)


def test_a_batch_as_long_as_the_state_is_checked_by_value(rng):
    """np.dot(x, w) on (nx, nx) runs and returns (nx,) = (B,): only its values tell."""
    bar = dtcbf.Barrier(h_dot, name="dot")
    X = _states(rng, 4)  # B == nx
    assert_allclose(bar.batch(X), [h_dot(x) for x in X], rtol=1e-13)
    assert bar.transposition.refused


def test_the_sum_over_the_batch_is_caught_by_the_check(rng):
    """h_sum's transposed call succeeds with the right shape and dtype; its values differ."""
    X = _states(rng, 5)
    transposed = h_sum(np.ascontiguousarray(X.T))
    assert transposed.shape == (5,) and transposed.dtype == np.float64
    assert not agree(transposed, np.array([h_sum(x) for x in X]))
    bar = dtcbf.Barrier(h_sum, name="sum")
    bar.batch(X)
    assert bar.transposition.refused


def test_one_candidate_does_not_decide(rng):
    """A batch of one state (or of equal states) cannot tell x.sum() from x[0]: undecided."""
    bar = dtcbf.Barrier(h_sum, name="sum")
    x = _states(rng, 1)
    bar.batch(x)
    bar.batch(np.repeat(x, 3, axis=0))
    assert not bar.transposition.accepted and not bar.transposition.refused
    bar.batch(_states(rng, 3))
    assert bar.transposition.refused


def test_a_time_varying_barrier_is_called_per_time_step(rng):
    calls = []

    def h(x, k):
        calls.append((np.shape(x), k))
        return h_timed(x, k)

    bar = dtcbf.Barrier(h, name="timed")
    X = _states(rng, 12).reshape(3, 4, 4)
    K = np.array([[5], [6], [7]])
    ref = np.array([[h_timed(x, 5 + t) for x in X[t]] for t in range(3)])
    assert_allclose(bar.batch(X, k=K), ref, rtol=1e-13)
    assert bar.transposition.accepted
    calls.clear()
    assert_allclose(bar.batch(X, k=K), ref, rtol=1e-13)
    assert calls == [((4, 4), 5), ((4, 4), 6), ((4, 4), 7)]  # one (nx, B) call per time step


def test_an_accepted_function_that_later_fails_falls_back(rng):
    def h(x):
        if np.ndim(x) == 2 and x.shape[1] > 4:
            raise RuntimeError("no batches above 4")
        return obstacle(x)

    bar = dtcbf.Barrier(h, name="h")
    bar.batch(_states(rng, 3))
    assert bar.transposition.accepted
    X = _states(rng, 6)
    assert_allclose(bar.batch(X), [obstacle(x) for x in X], rtol=1e-13)
    assert bar.transposition.refused


def test_a_failing_function_is_still_reported_by_name(rng):
    def step(x, u, k):
        raise ZeroDivisionError("boom")

    system = dtcbf.DiscreteSystem(step, nx=4, nu=2, name="plant")
    with pytest.raises(dtcbf.ValidationError, match=r"plant\.step failed .*ZeroDivisionError"):
        system.step_batch(_states(rng, 3), rng.normal(size=(3, 2)))
    bar = dtcbf.Barrier(lambda x: 1.0 / 0.0, name="bad")
    with pytest.raises(dtcbf.ValidationError, match="barrier 'bad' failed"):
        bar.batch(_states(rng, 3))


def test_the_trial_is_silent(rng):
    """A transposed trial that warns (or overflows) and fails warns nothing: the fallback
    is normal."""

    def h(x):
        if np.ndim(x) == 2:
            warnings.warn("a batch", UserWarning, stacklevel=1)
            return np.exp(x[0] * 1e3) * 0.0  # overflow; values not the one-at-a-time ones
        return 1.0 - x[0]

    bar = dtcbf.Barrier(h, name="h")
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        X = np.abs(_states(rng, 4))
        assert_allclose(bar.batch(X), 1.0 - X[:, 0])
    assert bar.transposition.refused
    assert seen == []


def test_the_transposed_call_gets_copies(rng):
    """A function that writes into its argument cannot change the caller's states."""

    def h(x):
        x[0] = x[0] * 2.0
        return 1.0 - x[0]

    bar = dtcbf.Barrier(h, name="h")
    bar.batch(_states(rng, 5))  # decided (the one-at-a-time calls get views, as always)
    assert bar.transposition.accepted
    X = _states(rng, 5)
    before = X.copy()
    assert_allclose(bar.batch(X), 1.0 - 2.0 * before[:, 0])
    assert np.array_equal(X, before)


def test_transposition_states_are_final():
    t = Transposition()
    ones = (np.ones((2, 3)) * np.arange(3.0),)
    out = t.evaluate(lambda x: x[0] * 2.0, ones, (), (3,), lambda: np.arange(3.0) * 2.0)
    assert t.accepted and repr(t) == "Transposition(accepted)"
    assert_allclose(out, [0.0, 2.0, 4.0])
    refused = Transposition()
    refused.evaluate(lambda x: [1.0], ones, (), (3,), lambda: np.zeros(3))
    assert refused.refused
    assert_allclose(refused.evaluate(lambda x: x[0], ones, (), (3,), lambda: np.ones(3)), 1.0)


def test_agree_is_relative_and_exact_off_the_finite_values():
    a = np.array([1.0, 1e300, 0.0, np.nan, np.inf])
    assert agree(a, a * (1 + 1e-14))
    assert not agree(a, a * (1 + 1e-11))
    assert not agree(np.array([np.inf]), np.array([1e308]))
    assert not agree(np.array([np.nan]), np.array([0.0]))
    assert agree(np.array([-np.inf, np.nan]), np.array([-np.inf, np.nan]))


# -- the host engine's own pieces ----------------------------------------------------------------
def test_unique_rows(rng):
    base = rng.normal(size=(4, 3))
    idx = rng.integers(0, 4, 15)
    idx[:4] = [2, 0, 3, 1]
    U, inverse = unique_rows(base[idx])
    assert inverse is not None
    assert np.array_equal(U, base[[2, 0, 3, 1]])  # in the order they first appear
    assert np.array_equal(U[inverse], base[idx])
    distinct = rng.normal(size=(5, 3))
    U2, inv2 = unique_rows(distinct)
    assert inv2 is None and np.array_equal(U2, distinct)
    signed = np.array([[0.0], [-0.0]])  # bit for bit: -0.0 is its own input
    assert unique_rows(signed)[1] is None


@pytest.mark.parametrize("m", [1, 2, 3])
def test_the_compiled_linear_chain_is_psi_table(rng, m):
    B = 9
    hs = rng.normal(size=(m + 1, B)) * 10.0 ** rng.integers(-3, 4, size=(m + 1, B))
    alphas = [dtcbf.Linear(g) for g in rng.uniform(0.05, 1.0, m)]
    gains = np.array([a.linear_gain for a in alphas])
    untimed = np.zeros((0, 0, 0))
    assert np.array_equal(linear_chain(hs, gains, untimed), psi_table(hs, alphas)[-1])
    timed = [rng.uniform(0.5, 1.5, (m - j + 1, B)) for j in range(1, m + 1)]
    T3 = np.empty((m, m, B))
    for j, g in enumerate(timed):
        T3[j, : m - j] = g
    assert np.array_equal(linear_chain(hs, gains, T3), psi_table(hs, alphas, timed)[-1])


# -- filters on the host engine ------------------------------------------------------------------
def _unicycle_filter(step, h, *, batch=None):
    system = dtcbf.DiscreteSystem(step, nx=4, nu=2, dt=T, name="unicycle", step_batch=batch)
    blocks = [
        dtcbf.HighOrderCBF(dtcbf.Barrier(h, name="obstacle"), gammas=(0.3, 0.3)),
        dtcbf.HighOrderCBF(dtcbf.upper_limit(3, 1.5, name="v_max"), gammas=(0.5,)),
        dtcbf.HighOrderCBF(dtcbf.Barrier(lambda x: x[3], name="v_min"), gammas=(0.5,)),
    ]
    return system, dtcbf.SafetyFilter(
        system, blocks, u_min=[-2.0, -3.0], u_max=[2.0, 3.0], engine="host"
    )


def _nominal(k, x):
    heading = math.atan2(-x[1], 4.0 - x[0])
    err = math.atan2(math.sin(heading - x[2]), math.cos(heading - x[2]))
    return np.array([3.0 * err, 2.0 * (1.2 - x[3])])


def _one_at_a_time(step):
    """``step`` behind a float() of every entry: the per-candidate loop, for reference."""

    def loop(x, u, k):
        return step(np.array([float(v) for v in x]), np.array([float(v) for v in u]), k)

    return loop


def _obstacle_loop(x):
    return obstacle(np.array([float(v) for v in x]))


def test_host_rows_equal_the_per_candidate_loop(rng):
    """The rows of a batch (the tangent stencil) and at one point, both ways."""
    sys_v, fast = _unicycle_filter(unicycle_np, obstacle)
    sys_l, slow = _unicycle_filter(_one_at_a_time(unicycle_np), _obstacle_loop)
    x = np.array([0.9, 0.05, 0.1, 0.8])
    for k, z in enumerate(rng.uniform(-2.0, 2.0, (4, 2))):
        # the first batch decides; the later ones use the transposed calls
        (g1, J1), (g2, J2) = fast.jacobian_at(x, z, k), slow.jacobian_at(x, z, k)
        assert_allclose(g1, g2, rtol=1e-12, atol=1e-14)
        assert_allclose(J1, J2, rtol=1e-9, atol=1e-12)  # differences of rows equal to 1e-12
        assert_allclose(fast.rows_at(x, z, k), slow.rows_at(x, z, k), rtol=1e-12, atol=1e-14)
    assert sys_v.transposition.accepted and sys_l.transposition.refused


def test_a_filter_gives_the_same_steps_as_one_at_a_time(rng):
    """The same u, status and iterations whether step and h run on transposed batches."""
    sys_v, fast = _unicycle_filter(unicycle_np, obstacle)
    sys_l, slow = _unicycle_filter(_one_at_a_time(unicycle_np), _obstacle_loop)
    x = np.array([0.2, 0.0, 0.05, 0.6])
    for k in range(8):
        un = _nominal(k, x)
        a, b = fast.solve(x, un, k), slow.solve(x, un, k)
        assert a.status == b.status and a.iterations == b.iterations
        assert_allclose(a.u, b.u, rtol=0, atol=1e-10, err_msg=f"k = {k}")
        x = sys_l.step(x, b.u, k)
    assert sys_v.transposition.accepted and sys_l.transposition.refused
    assert fast.engine == slow.engine == "host"


def test_a_filter_with_step_batch_ignores_the_transposition(rng):
    def batch(X, U, k):
        return unicycle_np(X.T, U.T, k).T

    system, flt = _unicycle_filter(unicycle_math, obstacle, batch=batch)
    flt.solve(np.array([0.2, 0.0, 0.05, 0.6]), np.array([0.5, 0.5]), 0)
    assert not system.transposition.accepted and not system.transposition.refused
