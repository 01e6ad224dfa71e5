"""Input contracts that are checked rather than trusted.

1. ``Barrier(fn_batch=...)`` must compute the same function as ``fn``: the first batched
   evaluation compares the two on a few rows.
2. ``Barrier(affine=True)`` is a claim checked by the midpoint identity on the first batched
   evaluation with two distinct states.
3. ``AdaptiveCBF(alphas=...)`` converts its class-K functions like ``HighOrderCBF(alphas=...)``.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

import dtcbf

C = np.array([0.7, -1.3])
D = 0.4


def lin(x: np.ndarray) -> float:
    return float(C @ x + D)


def lin_batch(X: np.ndarray) -> np.ndarray:
    return X @ C + D


# -- 1. fn_batch against fn ----------------------------------------------------------------------
def test_fn_batch_that_disagrees_with_fn_raises():
    b = dtcbf.Barrier(lin, fn_batch=lambda X: 2 * lin_batch(X), name="hb")
    X = np.array([[1.0, 0.0], [0.5, 2.0], [-1.0, 3.0]])
    with pytest.raises(dtcbf.ValidationError) as err:
        b.batch(X)
    msg = str(err.value)
    assert msg.startswith("barrier 'hb': fn_batch disagrees with fn at the state x = ")
    assert "fn_batch must compute the same function as fn" in msg
    # both values are named: row 0 gives fn = 1.1, fn_batch = 2.2
    assert repr(2 * lin(X[0])) in msg and repr(lin(X[0])) in msg


def test_fn_batch_disagreeing_on_one_row_only_is_caught():
    """A batch form wrong only on the last row (e.g. an off-by-one) is found: the check looks
    at the first, middle and last rows."""

    def bad(X: np.ndarray) -> np.ndarray:
        out = lin_batch(X)
        out[-1] += 1e-3
        return out

    b = dtcbf.Barrier(lin, fn_batch=bad, name="h")
    with pytest.raises(dtcbf.ValidationError, match="fn_batch disagrees with fn"):
        b.batch(np.arange(10.0).reshape(5, 2))


def test_correct_fn_batch_is_used_and_checked_once():
    calls = {"fn": 0, "batch": 0}

    def fn(x: np.ndarray) -> float:
        calls["fn"] += 1
        return lin(x)

    def fb(X: np.ndarray) -> np.ndarray:
        calls["batch"] += 1
        return lin_batch(X)

    b = dtcbf.Barrier(fn, fn_batch=fb, name="h")
    rng = np.random.default_rng(0)
    X = rng.standard_normal((4, 6, 2)) * 1e3
    out = b.batch(X)
    assert out.shape == (4, 6)
    assert_allclose(out, X @ C + D, rtol=1e-14, atol=0)
    assert calls == {"fn": 3, "batch": 1}, "fn_batch is compared with fn on 3 rows"
    b.batch(X[:2])
    b.batch(X)
    assert calls == {"fn": 3, "batch": 3}, "later calls cost nothing extra"


def test_fn_batch_check_is_relative_not_absolute():
    """Rounding differences between the scalar and batched forms pass at any scale, a
    relative error well above rounding fails even on tiny values."""
    tiny = dtcbf.Barrier(
        lambda x: 1e-30 * lin(x), fn_batch=lambda X: 1e-30 * lin_batch(X) * (1 + 1e-6)
    )
    with pytest.raises(dtcbf.ValidationError, match="fn_batch disagrees"):
        tiny.batch(np.array([[1.0, 2.0], [3.0, 4.0]]))
    # same function, rows summed in a different order: passes at 1e12 scale
    big = dtcbf.Barrier(
        lambda x: float(1e12 * (x[0] * C[0] + x[1] * C[1]) + D),
        fn_batch=lambda X: 1e12 * (X[:, 1] * C[1] + X[:, 0] * C[0]) + D,
    )
    big.batch(np.random.default_rng(1).standard_normal((7, 2)))


def test_fn_batch_agreeing_nan_is_accepted():
    b = dtcbf.Barrier(lambda x: np.sqrt(x[0]), fn_batch=lambda X: np.sqrt(X[:, 0]), name="hs")
    with np.errstate(invalid="ignore"):
        out = b.batch(np.array([[-1.0, 0.0], [4.0, 0.0], [9.0, 0.0]]))
    assert np.isnan(out[0]) and out[1:].tolist() == [2.0, 3.0]


def test_fn_batch_shape_error_still_reported_first():
    b = dtcbf.Barrier(lambda x: 1.0, fn_batch=lambda X: np.zeros((X.shape[0], 2)), name="h1")
    with pytest.raises(dtcbf.ShapeError, match=r"^barrier 'h1' returned shape \(3, 2\)"):
        b.batch(np.zeros((3, 2)))


# -- 2. affine=True is checked ---------------------------------------------------------------------
def test_affine_claim_on_a_quadratic_raises():
    b = dtcbf.Barrier(lambda x: 1.0 - x[0] ** 2, name="hq", affine=True)
    with pytest.raises(dtcbf.ValidationError) as err:
        b.batch(np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 1.0]]))
    msg = str(err.value)
    assert msg.startswith("barrier 'hq' was declared affine=True but h is not affine: ")


def test_affine_claim_on_a_quadratic_with_fn_batch_raises():
    b = dtcbf.Barrier(
        lambda x: float(x @ x), fn_batch=lambda X: np.sum(X * X, axis=-1), name="hq", affine=True
    )
    with pytest.raises(dtcbf.ValidationError, match="declared affine=True but h is not affine"):
        b.batch(np.random.default_rng(2).standard_normal((5, 3)))


def test_affine_claim_waits_for_two_distinct_states():
    b = dtcbf.Barrier(lambda x: 1.0 - x[0] ** 2, name="hq", affine=True)
    b.batch(np.zeros((4, 2)))  # one distinct state: nothing to compare yet
    b.batch(np.ones((1, 2)))
    with pytest.raises(dtcbf.ValidationError, match="declared affine=True"):
        b.batch(np.array([[0.0, 0.0], [2.0, 0.0]]))


@pytest.mark.parametrize("scale", [1e-12, 1.0, 1e12])
def test_affine_helpers_pass_at_any_scale(scale):
    rng = np.random.default_rng(3)
    bars = [
        dtcbf.half_space([1.0, -2.0, 0.5], 0.3 * scale),
        dtcbf.upper_limit(1, 2.0 * scale),
        dtcbf.lower_limit(2, -scale),
        *dtcbf.joint_limits([-scale, -scale], [scale, 2 * scale]),
        dtcbf.Barrier(lambda x: scale * (3.0 - x[0] + 2 * x[2]), affine=True),
    ]
    X = rng.standard_normal((3, 8, 3)) * scale
    for b in bars:
        assert b.batch(X).shape == (3, 8)
        assert b._affine_checked  # the claim was checked (and held)


def test_affine_false_is_not_checked():
    b = dtcbf.Barrier(lambda x: 1.0 - x[0] ** 2, name="hq")
    assert_allclose(b.batch(np.array([[0.0], [1.0], [2.0]])), [1.0, 0.0, -3.0])


# -- 3. AdaptiveCBF(alphas=...) like HighOrderCBF(alphas=...) ---------------------------------------
BAR = dtcbf.upper_limit(0, 1.0, name="h")


def _rows(blk: dtcbf.AdaptiveCBF) -> np.ndarray:
    rng = np.random.default_rng(4)
    xs = rng.standard_normal((blk.m + 1, 5, 2))
    extras = rng.uniform(0.1, 0.9, (5, blk.n_extra))
    return blk.rows(xs, extras, blk.initial_aux())


def test_adaptive_alphas_accept_numbers_like_high_order_cbf():
    dtcbf.HighOrderCBF(BAR, alphas=(0.5, 0.5))  # the reference behaviour
    blk = dtcbf.AdaptiveCBF(BAR, 2, alphas=(0.5, 0.5))
    assert all(a.is_linear and a.linear_gain == 0.5 for a in blk.alphas)
    ref = dtcbf.AdaptiveCBF(
        BAR, 2, alphas=[dtcbf.ClassK(lambda r: 0.5 * r, linear_gain=0.5) for _ in range(2)]
    )
    assert_allclose(_rows(blk), _rows(ref), rtol=0, atol=0)


def test_adaptive_alphas_mixed_number_classk_callable():
    blk = dtcbf.AdaptiveCBF(BAR, 3, alphas=(0.5, dtcbf.Linear(0.3), lambda r: 0.2 * r))
    ref = dtcbf.AdaptiveCBF(
        BAR, 3, alphas=(dtcbf.Linear(0.5), dtcbf.Linear(0.3), dtcbf.Linear(0.2))
    )
    assert_allclose(_rows(blk), _rows(ref), rtol=1e-15, atol=1e-15)


@pytest.mark.parametrize("bad", [1.5, 0.0, -0.2, np.nan, "x"])
def test_adaptive_alphas_bad_number_same_error_as_high_order_cbf(bad):
    with pytest.raises(dtcbf.ClassKError) as hi:
        dtcbf.HighOrderCBF(BAR, alphas=(bad,), name="h")
    with pytest.raises(dtcbf.ClassKError) as ad:
        dtcbf.AdaptiveCBF(BAR, 1, alphas=(bad,))
    assert str(ad.value) == str(hi.value)


def test_adaptive_alphas_bad_callable_same_error_as_high_order_cbf():
    with pytest.raises(dtcbf.ClassKError) as hi:
        dtcbf.HighOrderCBF(BAR, alphas=(lambda r: 2 * r,), name="h")
    with pytest.raises(dtcbf.ClassKError) as ad:
        dtcbf.AdaptiveCBF(BAR, 1, alphas=(lambda r: 2 * r,))
    assert str(ad.value) == str(hi.value)
    assert "alpha_1 of h" in str(ad.value)


@pytest.mark.parametrize("bad", [0.5, "0.5", dtcbf.Linear(0.5), lambda r: 0.5 * r])
def test_adaptive_alphas_not_a_sequence_names_the_argument(bad):
    with pytest.raises(dtcbf.ValidationError, match=r"^alphas = .*one class-K function per order"):
        dtcbf.AdaptiveCBF(BAR, 2, alphas=bad)


def test_adaptive_alphas_length_still_checked():
    with pytest.raises(dtcbf.ValidationError, match=r"^alphas has 1 entries, expected m = 2"):
        dtcbf.AdaptiveCBF(BAR, 2, alphas=(0.5,))
