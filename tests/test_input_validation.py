"""Input validation: a bad argument, or a user function that returns or raises the wrong
thing, is a :class:`dtcbf.DTCBFError` naming the argument, the value and the fix.

Never a bare NumPy or Python exception (``IndexError``, ``AttributeError``, a ``TypeError`` or
``ValueError`` from a matmul or a float conversion, ``MemoryError``), and never a silent
conversion (complex values cut to their real part, a string read as a number). Contracts the
user declares are checked rather than trusted: ``Barrier(fn_batch=...)`` must compute ``fn``
(compared on a few rows of the first batch), ``Barrier(affine=True)`` must be affine (the
midpoint identity on the first batch with two distinct states), and ``AdaptiveCBF(alphas=...)``
converts its class-K functions like ``HighOrderCBF(alphas=...)``.

Sections, by what is validated: the error types; arrays and numbers; systems; barriers (their
functions, ``fn_batch``, ``affine=True``, the helpers and the states they read); class-K
functions; blocks (``HighOrderCBF``, ``AdaptiveCBF`` / ``GainCLF``, ``CLF``, auxiliary
states); the filter's arguments; ``solve``'s arguments and rows; ``simulate``'s arguments;
``Trajectory`` files; exceptions inside user functions; names, flags, keywords and huge integers
across the API.
"""

from __future__ import annotations

import os
import re
import tracemalloc

import numpy as np
import pytest
from numpy.testing import assert_allclose

import dtcbf
from dtcbf.constraints.classk import as_class_k
from dtcbf.errors import as_matrix, as_vector
from dtcbf.sim import simulation

# A number that is silently cut to 0.5 by np.asarray(..., dtype=float) (with only a warning).
CPLX = np.complex128(0.5 + 0.25j)
HUGE = 10**400  # a Python integer beyond the float range
ARR2 = np.array([1.0, 2.0])
BAR = dtcbf.upper_limit(0, 1.0, name="h")
C = np.array([0.7, -1.3])
D = 0.4


def lin(x: np.ndarray) -> float:
    return float(C @ x + D)


def lin_batch(X: np.ndarray) -> np.ndarray:
    return X @ C + D


def one_state(name: str = "one") -> dtcbf.LinearSystem:
    return dtcbf.LinearSystem(np.eye(1), np.eye(1), name=name)


def plant(step, *, nx=2, nu=1, **kw) -> dtcbf.DiscreteSystem:
    return dtcbf.DiscreteSystem(step, nx=nx, nu=nu, name="plant", **kw)


def zero_nominal(k, x):
    return [0.0]


def lti(nx=2, nu=1):
    A = np.eye(nx)
    B = np.zeros((nx, nu))
    B[-1] = 1.0
    return dtcbf.LinearSystem(A, B)


def cbf1(index=0, value=1.0, name="h"):
    return dtcbf.HighOrderCBF(dtcbf.upper_limit(index, value, name=name), gammas=(0.5,))


def good_filter(**kw):
    sys_ = dtcbf.LinearSystem(np.eye(2), np.eye(2))
    return dtcbf.SafetyFilter(sys_, [cbf1()], u_min=-1.0, u_max=1.0, **kw)


# -- the error types ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "cls, builtin",
    [
        (dtcbf.ValidationError, ValueError),
        (dtcbf.ShapeError, ValueError),
        (dtcbf.ClassKError, ValueError),
        (dtcbf.ConfigError, ValueError),
        (dtcbf.RelativeDegreeError, ValueError),
    ],
)
def test_input_errors_are_value_errors(cls, builtin):
    assert issubclass(cls, dtcbf.DTCBFError) and issubclass(cls, builtin)


def test_shape_error_is_a_validation_error():
    assert issubclass(dtcbf.ShapeError, dtcbf.ValidationError)
    assert issubclass(dtcbf.ClassKError, dtcbf.ValidationError)


def test_runtime_errors_are_not_value_errors():
    for cls in (dtcbf.InfeasibleError, dtcbf.SolverError):
        assert issubclass(cls, dtcbf.DTCBFError) and not issubclass(cls, ValueError)


# -- arrays and numbers (errors.as_vector, as_matrix) ------------------------------------------
def test_as_vector_errors():
    with pytest.raises(dtcbf.ValidationError, match=r"^v must be an array of numbers"):
        as_vector("abc", "v")
    with pytest.raises(dtcbf.ShapeError, match=r"^v has shape \(3,\), expected \(2,\)"):
        as_vector([1, 2, 3], "v", 2)
    with pytest.raises(dtcbf.ShapeError, match=r"^v has shape \(2, 2\), expected \(4,\)"):
        as_vector(np.eye(2), "v", 4)
    with pytest.raises(dtcbf.ValidationError, match=r"^v\[1\] is nan"):
        as_vector([0.0, np.nan], "v", 2)
    with pytest.raises(dtcbf.ValidationError, match=r"^v\[0\] is inf"):
        as_vector([np.inf], "v", 1)
    with pytest.raises(dtcbf.ValidationError, match=r"^v\[0\] is nan"):
        as_vector([np.nan], "v", 1, allow_inf=True)
    assert as_vector([np.inf], "v", 1, allow_inf=True)[0] == np.inf


def test_as_matrix_errors():
    with pytest.raises(dtcbf.ValidationError, match=r"^M must be a matrix of numbers"):
        as_matrix([["a"]], "M", (None, None))
    with pytest.raises(dtcbf.ShapeError, match=r"^M has shape \(2, 3\), expected \(2, 2\)"):
        as_matrix(np.zeros((2, 3)), "M", (2, 2))
    with pytest.raises(dtcbf.ValidationError, match=r"^M holds NaN or inf"):
        as_matrix([[np.nan]], "M", (1, 1))


@pytest.mark.parametrize("bad", [[1.0, 2.0j], np.array([CPLX, CPLX]), [CPLX, 1.0], CPLX])
def test_as_vector_refuses_complex_values(bad):
    with pytest.raises(dtcbf.ValidationError, match=r"^x holds complex values .*x must be real"):
        as_vector(bad, "x", 2)


def test_as_matrix_and_the_public_api_refuse_complex_values():
    with pytest.raises(dtcbf.ValidationError, match=r"^A holds complex values"):
        as_matrix([[1.0, 0.5j], [0.0, 1.0]], "A", (2, 2))
    with pytest.raises(dtcbf.ValidationError, match=r"^A holds complex values"):
        dtcbf.LinearSystem(np.eye(2) * CPLX, np.ones((2, 1)))
    with pytest.raises(dtcbf.ValidationError, match=r"^B holds complex values"):
        dtcbf.LinearSystem(np.eye(2), np.ones((2, 1)) * CPLX)
    flt = dtcbf.SafetyFilter(
        one_state(), [dtcbf.HighOrderCBF(BAR, gammas=(0.5,))], u_min=-1.0, u_max=1.0
    )  # fmt: skip
    with pytest.raises(dtcbf.ValidationError, match=r"^x holds complex values"):
        flt.solve(np.array([CPLX]), [0.0])
    with pytest.raises(dtcbf.ValidationError, match=r"^u_nom holds complex values"):
        flt.solve([0.0], np.array([CPLX]))
    with pytest.raises(dtcbf.ValidationError, match=r"^u_max holds complex values"):
        dtcbf.SafetyFilter(one_state(), [dtcbf.HighOrderCBF(BAR, gammas=(0.5,))], u_max=[CPLX])
    with pytest.raises(dtcbf.ValidationError, match=r"^x0 holds complex values"):
        dtcbf.simulate(one_state(), None, [CPLX], steps=1, nominal=zero_nominal)
    with pytest.raises(dtcbf.ValidationError, match=r"^normal holds complex values"):
        dtcbf.half_space([CPLX], 1.0)


def test_as_vector_none_is_not_read_as_nan():
    with pytest.raises(dtcbf.ValidationError, match=r"^x must be an array of numbers, got None"):
        as_vector(None, "x", 2)
    with pytest.raises(
        dtcbf.ValidationError, match=r"^x must be an array of numbers, got \[1\.0, None\]"
    ):
        as_vector([1.0, None], "x", 2)


def test_masked_arrays_are_refused():
    mx = np.ma.masked_array([0.0, 1.0], mask=[0, 1])
    with pytest.raises(dtcbf.ValidationError, match=r"^x is a masked array .*x\.filled\(value\)"):
        as_vector(mx, "x", 2)
    with pytest.raises(dtcbf.ValidationError, match=r"^A is a masked array"):
        as_matrix(np.ma.masked_array(np.eye(2)), "A", (2, 2))
    sys_ = dtcbf.LinearSystem(np.eye(2), np.ones((2, 1)))
    with pytest.raises(dtcbf.ValidationError, match=r"^x is a masked array"):
        sys_.step(mx, [0.0])
    with pytest.raises(dtcbf.ValidationError, match=r"^x0 is a masked array"):
        dtcbf.simulate(sys_, None, mx, steps=1, nominal=zero_nominal)
    with pytest.raises(dtcbf.ValidationError, match=r"^a is a masked array"):
        dtcbf.errors.as_real(np.ma.masked_array(1.0), "a")


def test_zero_dimensional_arrays_for_sequences():
    with pytest.raises(dtcbf.ValidationError, match=r"^indices = array\(0\); give a sequence"):
        dtcbf.box([0.0], [1.0], indices=np.array(0))
    with pytest.raises(dtcbf.ValidationError, match=r"^indices = array\(0\); give a sequence"):
        dtcbf.joint_limits([0.0], [1.0], indices=np.array(0))
    with pytest.raises(dtcbf.ShapeError, match=r"^lower has shape \(\)"):
        dtcbf.joint_limits(np.array(0.0), np.array(1.0))
    with pytest.raises(dtcbf.ValidationError, match=r"^gammas = array\(0\.5\); give one class-K"):
        dtcbf.HighOrderCBF(BAR, np.array(0.5))
    with pytest.raises(dtcbf.ValidationError, match=r"^alphas = array\(0\.5\); give one class-K"):
        dtcbf.AdaptiveCBF(BAR, 2, alphas=np.array(0.5))
    # 1-d arrays still work
    assert len(dtcbf.box([0.0], [1.0], indices=np.array([1]))) == 2
    assert dtcbf.HighOrderCBF(BAR, np.array([0.5, 0.5])).relative_degree == 2


# -- systems: construction ---------------------------------------------------------------------
def test_linear_system_shapes():
    with pytest.raises(dtcbf.ShapeError, match=r"^A has shape \(2, 3\), expected a square"):
        dtcbf.LinearSystem(np.zeros((2, 3)), np.zeros((2, 1)))
    with pytest.raises(dtcbf.ShapeError, match=r"^A has shape \(3,\)"):
        dtcbf.LinearSystem(np.zeros(3), np.zeros((3, 1)))
    with pytest.raises(dtcbf.ShapeError, match=r"^B has shape \(3, 1\), expected \(2, n\)"):
        dtcbf.LinearSystem(np.eye(2), np.zeros((3, 1)))
    with pytest.raises(dtcbf.ValidationError, match=r"^A holds NaN or inf"):
        dtcbf.LinearSystem([[np.nan]], [[1.0]])
    with pytest.raises(dtcbf.ValidationError, match=r"^B holds NaN or inf"):
        dtcbf.LinearSystem([[1.0]], [[np.inf]])
    with pytest.raises(ValueError, match=r"dt = -0.1"):
        dtcbf.LinearSystem(np.eye(1), np.eye(1), dt=-0.1)


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2", None])
@pytest.mark.parametrize("label", ["nx", "nu"])
def test_discrete_system_dimensions(label, bad):
    kw = {"nx": 2, "nu": 1, label: bad}
    with pytest.raises(dtcbf.ValidationError, match=rf"^{label} must be a positive integer"):
        dtcbf.DiscreteSystem(lambda x, u, k: x, **kw)


def test_discrete_system_callables_and_dt():
    with pytest.raises(dtcbf.ValidationError, match=r"^step must be callable"):
        dtcbf.DiscreteSystem(np.eye(2), nx=2, nu=1)
    with pytest.raises(dtcbf.ValidationError, match=r"^step_batch must be callable or None"):
        dtcbf.DiscreteSystem(lambda x, u, k: x, nx=2, nu=1, step_batch=3)
    with pytest.raises(dtcbf.ValidationError, match=r"^control_affine must be callable or None"):
        dtcbf.DiscreteSystem(lambda x, u, k: x, nx=2, nu=1, control_affine="f0, G")
    for dt in (0.0, -1.0, np.nan, np.inf):
        with pytest.raises(dtcbf.ValidationError, match=r"^dt = .*sampling time must be"):
            dtcbf.DiscreteSystem(lambda x, u, k: x, nx=2, nu=1, dt=dt)


@pytest.mark.parametrize("bad", ["a", 1j, [0.1, 0.2], object()])
def test_dt_that_is_not_a_number_names_dt(bad):
    with pytest.raises(dtcbf.ValidationError, match=r"^dt = .*the sampling time must be a finite"):
        dtcbf.DiscreteSystem(lambda x, u, k: x, nx=1, nu=1, dt=bad)
    with pytest.raises(dtcbf.ValidationError, match=r"^dt = "):
        dtcbf.LinearSystem(np.eye(1), np.eye(1), dt=bad)


# -- systems: step's arguments and what step, step_batch and control_affine return -------------
def test_system_step_arguments_and_signature():
    sys1 = one_state()
    with pytest.raises(dtcbf.ShapeError, match=r"^x has shape \(2,\), expected \(1,\)"):
        sys1.step([0.0, 1.0], [0.0])  # HEAD: a bare matmul ValueError
    with pytest.raises(dtcbf.ValidationError, match=r"^u must be an array of numbers, got 'a'"):
        sys1.step([0.0], "a")
    with pytest.raises(dtcbf.ShapeError, match=r"^U has shape \(3, 1\), expected \(2, 1\)"):
        sys1.step_batch(np.zeros((2, 1)), np.zeros((3, 1)))
    np.testing.assert_allclose(sys1.step(0.5, 0.25), [0.75])  # numbers for one-entry vectors
    two_args = dtcbf.DiscreteSystem(lambda x, u: x, nx=1, nu=1, name="p")
    with pytest.raises(
        dtcbf.ValidationError,
        match=r"^p\.step failed on arguments of shapes \(1,\), \(1,\) at k=0: TypeError",
    ) as info:
        two_args.step([0.0], [0.0])
    assert isinstance(info.value.__cause__, TypeError)
    with pytest.raises(dtcbf.ValidationError, match=r"^horizon = -1; it must be an integer >= 0"):
        sys1.rollout([0.0], np.zeros((2, 1)), 0, -1)


def test_system_step_returning_wrong_shape_or_nan():
    wrong = dtcbf.DiscreteSystem(lambda x, u, k: np.zeros(3), nx=2, nu=1, name="plant")
    with pytest.raises(
        dtcbf.ShapeError, match=r"^plant.step returned shape \(3,\), expected \(2,\)"
    ):
        wrong.step(np.zeros(2), np.zeros(1))
    nan = dtcbf.DiscreteSystem(lambda x, u, k: x * np.nan, nx=2, nu=1, name="plant")
    with pytest.raises(dtcbf.ValidationError, match=r"^plant.step returned a non-finite state"):
        nan.step(np.ones(2), np.zeros(1))
    batch = dtcbf.DiscreteSystem(
        lambda x, u, k: x, nx=2, nu=1, step_batch=lambda X, U, k: X[:, :1], name="plant"
    )
    with pytest.raises(dtcbf.ShapeError, match=r"^plant.step_batch returned shape \(4, 1\)"):
        batch.step_batch(np.zeros((4, 2)), np.zeros((4, 1)))


def test_step_batch_without_a_batch_form_checks_each_step():
    bad_step = dtcbf.DiscreteSystem(lambda x, u, k: np.zeros(3), nx=2, nu=1, name="bad")
    with pytest.raises(dtcbf.ShapeError, match=r"bad.step returned shape \(3,\), expected \(2,\)"):
        bad_step.step_batch(np.zeros((4, 2)), np.zeros((4, 1)))


@pytest.mark.parametrize(
    "ret, what",
    [
        ("abc", r"a string: 'abc'"),
        ("1.5", r"a string: '1.5'"),  # not read as the number 1.5
        (np.array([1.0 + 2.0j, 0.0]), r"complex values"),
        (np.array([CPLX, CPLX]), r"complex values"),
        (None, r"None"),
    ],
)
def test_step_returning_non_real_values_names_the_step_function(ret, what):
    sys_ = plant(lambda x, u, k: ret)
    pattern = rf"^plant\.step returned {what}.*it must return the next state as a vector of nx = 2"
    with pytest.raises(dtcbf.ValidationError, match=pattern):
        sys_.step(np.zeros(2), np.zeros(1))
    with pytest.raises(dtcbf.ValidationError, match=pattern):
        sys_.step_batch(np.zeros((3, 2)), np.zeros((3, 1)))
    with pytest.raises(dtcbf.ValidationError, match=pattern):
        sys_.rollout(np.zeros(2), np.zeros((3, 1)), 0, 2)
    with pytest.raises(dtcbf.ValidationError, match=pattern):
        dtcbf.simulate(sys_, None, [0.0, 0.0], steps=2, nominal=zero_nominal)


def test_complex_step_is_never_cut_to_its_real_part():
    sys_ = plant(lambda x, u, k: x + 1e-3j)
    with pytest.raises(dtcbf.ValidationError, match=r"complex values.*np\.real"):
        sys_.step(np.zeros(2), np.zeros(1))


@pytest.mark.parametrize("ret", ["abc", np.zeros((3, 2)) + 1j])
def test_step_batch_returning_non_real_values_names_step_batch(ret):
    sys_ = plant(lambda x, u, k: x, step_batch=lambda X, U, k: ret)
    with pytest.raises(
        dtcbf.ValidationError, match=r"^plant\.step_batch returned (a string|complex)"
    ):
        sys_.step_batch(np.zeros((3, 2)), np.zeros((3, 1)))
    with pytest.raises(dtcbf.ValidationError, match=r"^plant\.step_batch returned"):
        sys_.rollout(np.zeros(2), np.zeros((3, 1)), 0, 1)


def test_control_affine_returning_complex_values_names_control_affine():
    sys_ = plant(lambda x, u, k: x, control_affine=lambda x, k: (x, np.ones((2, 1)) * 1j))
    with pytest.raises(
        dtcbf.ValidationError, match=r"^plant\.control_affine \(G\) returned complex"
    ):
        sys_.rollout(np.zeros(2), np.zeros((3, 1)), 0, 1)
    with pytest.raises(dtcbf.ValidationError, match=r"^plant\.control_affine G holds complex"):
        sys_.affine_terms(np.zeros(2))


def test_affine_terms_errors():
    plain = dtcbf.DiscreteSystem(lambda x, u, k: x, nx=2, nu=1, name="plant")
    with pytest.raises(dtcbf.ValidationError, match=r"^plant does not expose a control-affine"):
        plain.affine_terms(np.zeros(2))
    bad_G = dtcbf.DiscreteSystem(
        lambda x, u, k: x, nx=2, nu=1, control_affine=lambda x, k: (x, np.zeros((2, 2))),
        name="plant",
    )  # fmt: skip
    with pytest.raises(dtcbf.ShapeError, match=r"^plant.control_affine G has shape \(2, 2\)"):
        bad_G.affine_terms(np.zeros(2))
    bad_f0 = dtcbf.DiscreteSystem(
        lambda x, u, k: x, nx=2, nu=1, control_affine=lambda x, k: (np.zeros(3), np.zeros((2, 1))),
        name="plant",
    )  # fmt: skip
    with pytest.raises(dtcbf.ShapeError, match=r"^plant.control_affine f0 has shape \(3,\)"):
        bad_f0.affine_terms(np.zeros(2))


def test_rollout_checks_the_shapes_of_control_affine():
    wrong_g = plant(lambda x, u, k: x, control_affine=lambda x, k: (x, np.ones((2, 2))))
    with pytest.raises(
        dtcbf.ShapeError, match=r"^plant\.control_affine G has shape \(2, 2\), expected \(2, 1\)"
    ):
        wrong_g.rollout(np.zeros(2), np.zeros((3, 1)), 0, 1)
    wrong_f0 = plant(lambda x, u, k: x, control_affine=lambda x, k: (np.zeros(3), np.ones((2, 1))))
    with pytest.raises(
        dtcbf.ShapeError, match=r"^plant\.control_affine f0 has shape \(3,\), expected \(2,\)"
    ):
        wrong_f0.rollout(np.zeros(2), np.zeros((2, 1)), 0, 2)
    not_a_pair = plant(lambda x, u, k: x, control_affine=lambda x, k: x)
    with pytest.raises(dtcbf.ValidationError, match=r"^plant\.control_affine returned .*pair"):
        not_a_pair.rollout(np.zeros(2), np.zeros((2, 1)), 0, 1)
    # and through the filter, which predicts with rollout
    flt = dtcbf.SafetyFilter(
        wrong_g, [dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.5,))], u_min=-1, u_max=1
    )
    with pytest.raises(dtcbf.ShapeError, match=r"control_affine G has shape \(2, 2\)"):
        flt.solve(np.zeros(2), np.zeros(1))


def test_rollout_with_a_correct_control_affine_still_agrees_with_step():
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    Bm = np.array([0.0, 0.1])  # one input column given as a vector
    sys_ = plant(
        lambda x, u, k: A @ x + Bm * u[0], control_affine=lambda x, k: (A @ x, Bm)
    )  # fmt: skip
    U = np.array([[0.0], [1.0], [-2.0]])
    xs = sys_.rollout(np.array([0.3, -0.2]), U, 0, 3)
    for b in range(3):
        x = np.array([0.3, -0.2])
        for i in range(3):
            x = sys_.step(x, U[b])
            np.testing.assert_allclose(xs[i + 1, b], x, rtol=1e-14, atol=1e-15)
    # the checked path runs in rollout: a G of the wrong shape is caught (fails on HEAD)
    bad = plant(lambda x, u, k: x, control_affine=lambda x, k: (A @ x, np.ones(3)))
    with pytest.raises(dtcbf.ShapeError, match=r"^plant\.control_affine G has shape \(3, 1\)"):
        bad.rollout(np.zeros(2), U, 0, 1)


def test_system_step_errors_surface_through_the_filter():
    """A step returning the wrong shape fails inside the filter's prediction too."""
    sys_ = dtcbf.DiscreteSystem(lambda x, u, k: np.zeros(3), nx=2, nu=1, name="plant")
    flt = dtcbf.SafetyFilter(sys_, [cbf1()], check_relative_degree=False)
    with pytest.raises(
        dtcbf.ShapeError, match=r"plant.step returned shape \(3,\), expected \(2,\)"
    ):
        flt.solve(np.zeros(2), np.zeros(1))


# -- barriers: construction and what fn returns ------------------------------------------------
def test_barrier_errors():
    with pytest.raises(dtcbf.ValidationError, match=r"^barrier 'h1': fn must be callable"):
        dtcbf.Barrier(1.0, name="h1")
    with pytest.raises(dtcbf.ValidationError, match=r"^barrier 'h1': fn_batch must be callable"):
        dtcbf.Barrier(lambda x: 1.0, fn_batch=2.0, name="h1")


def test_barrier_returning_a_vector_names_its_shape():
    vec = dtcbf.Barrier(lambda x: np.array([1.0, 2.0]), name="vec")
    with pytest.raises(dtcbf.ShapeError, match=r"barrier 'vec' returned shape \(2,\)"):
        vec(np.zeros(1))


@pytest.mark.parametrize(
    "ret, what",
    [("abc", r"a string: 'abc'"), (1.0 + 2.0j, r"complex values"), (CPLX, r"complex values")],
)
def test_barrier_returning_non_real_values_names_the_barrier(ret, what):
    bar = dtcbf.Barrier(lambda x: ret, name="hb")
    pattern = rf"^barrier 'hb' returned {what}.*it must return one real number h\(x\)"
    with pytest.raises(dtcbf.ValidationError, match=pattern):
        bar(np.zeros(2))
    with pytest.raises(dtcbf.ValidationError, match=pattern):
        bar.batch(np.zeros((3, 2)))


@pytest.mark.parametrize("ret", ["abc", np.zeros(3) + 1j])
def test_barrier_fn_batch_returning_non_real_values_names_the_barrier(ret):
    bar = dtcbf.Barrier(lambda x: 0.0, fn_batch=lambda X: ret, name="hb")
    with pytest.raises(dtcbf.ValidationError, match=r"^barrier 'hb' \(fn_batch\) returned"):
        bar.batch(np.zeros((3, 2)))


@pytest.mark.parametrize(
    "fn, cause",
    [
        (lambda x: x[3], IndexError),
        (lambda x: len(x[0]), TypeError),
        (lambda x: np.ones(3) @ x, ValueError),
        (lambda x: {"a": 1}["b"], KeyError),
    ],
)
def test_barrier_evaluation_errors_are_wrapped_and_chained(fn, cause):
    bar = dtcbf.Barrier(fn, name="hf")
    with pytest.raises(
        dtcbf.ValidationError,
        match=rf"^barrier 'hf' failed at a state of shape \(1,\): {cause.__name__}",
    ) as info:
        bar(np.zeros(1))
    assert isinstance(info.value.__cause__, cause)
    with pytest.raises(dtcbf.ValidationError, match=r"^barrier 'hf' failed at a state"):
        bar.batch(np.zeros((2, 1)))


def test_barrier_batch_accepts_lists_and_refuses_complex_states():
    bar = dtcbf.Barrier(lambda x: 1.0 - x[0], name="h")
    np.testing.assert_allclose(bar.batch([[0.5], [2.0]]), [0.5, -1.0])  # HEAD: AttributeError
    with pytest.raises(dtcbf.ValidationError, match=r"^X holds complex values"):
        bar.batch(np.zeros((2, 1)) + 1j)
    with pytest.raises(dtcbf.ShapeError, match=r"^X has shape \(\); batch evaluates the rows"):
        bar.batch(1.0)


# -- barriers: fn_batch must compute fn --------------------------------------------------------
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


# -- barriers: affine=True is checked ----------------------------------------------------------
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
    for b in bars:  # each declares affine=True: its first batch checks the claim
        assert b.batch(X).shape == (3, 8)


def test_affine_false_is_not_checked():
    b = dtcbf.Barrier(lambda x: 1.0 - x[0] ** 2, name="hq")
    assert_allclose(b.batch(np.array([[0.0], [1.0], [2.0]])), [1.0, 0.0, -3.0])


# -- barrier helpers, and the states a barrier reads -------------------------------------------
def test_barrier_helper_errors():
    with pytest.raises(dtcbf.ValidationError, match=r"^offset is nan"):
        dtcbf.half_space([1.0, 0.0], np.nan)
    with pytest.raises(dtcbf.ValidationError, match=r"^normal\[0\] is inf"):
        dtcbf.half_space([np.inf, 0.0], 1.0)
    for bad in (-1, 1.5, True, "0"):
        with pytest.raises(dtcbf.ValidationError, match=r"^index must be a non-negative integer"):
            dtcbf.upper_limit(bad, 1.0)
        with pytest.raises(dtcbf.ValidationError, match=r"^index must be a non-negative integer"):
            dtcbf.lower_limit(bad, 1.0)
    with pytest.raises(dtcbf.ValidationError, match=r"^value is inf; an upper limit"):
        dtcbf.upper_limit(0, np.inf)
    with pytest.raises(dtcbf.ValidationError, match=r"^value is nan; a lower limit"):
        dtcbf.lower_limit(0, np.nan)


def test_helper_barriers_bad_numbers_and_indices():
    with pytest.raises(
        dtcbf.ValidationError, match=r"^value is 'a'; an upper limit must be a finite"
    ):
        dtcbf.upper_limit(0, "a")
    with pytest.raises(
        dtcbf.ValidationError, match=r"^value is .*; a lower limit must be a finite"
    ):
        dtcbf.lower_limit(0, None)
    with pytest.raises(dtcbf.ValidationError, match=r"^offset must be a number, got 'a'"):
        dtcbf.half_space([1.0], "a")
    with pytest.raises(
        dtcbf.ValidationError, match=r"^indices\[0\] must be a non-negative integer"
    ):
        dtcbf.box([0.0], [1.0], indices=[0.5])  # HEAD: silently int(0.5) = 0
    with pytest.raises(
        dtcbf.ValidationError, match=r"^indices\[0\] must be a non-negative integer"
    ):
        dtcbf.box([0.0], [1.0], indices=["a"])
    with pytest.raises(dtcbf.ValidationError, match=r"^indices = 3; give a sequence"):
        dtcbf.box([0.0], [1.0], indices=3)
    with pytest.raises(
        dtcbf.ValidationError, match=r"^names = \('\{j\}', 'b'\): 'j'; the only field"
    ):
        dtcbf.box([0.0], [1.0], names=("{j}", "b"))
    with pytest.raises(dtcbf.ValidationError, match=r"^names = 'ab'; give two format strings"):
        dtcbf.box([0.0], [1.0], names="ab")


def test_box_errors():
    with pytest.raises(dtcbf.ValidationError, match=r"^lower\[1\] = 3.0 exceeds upper\[1\] = 2.0"):
        dtcbf.box([0.0, 3.0], [1.0, 2.0])
    with pytest.raises(dtcbf.ShapeError, match=r"^upper has shape \(3,\), expected \(2,\)"):
        dtcbf.box([0.0, 0.0], [1.0, 1.0, 1.0])
    with pytest.raises(dtcbf.ShapeError, match=r"^indices has 1 entries, expected 2"):
        dtcbf.box([0.0, 0.0], [1.0, 1.0], indices=[3])
    with pytest.raises(dtcbf.ValidationError, match=r"^lower\[0\] is nan"):
        dtcbf.joint_limits([np.nan], [1.0])


@pytest.mark.parametrize(
    "make, reads",
    [
        (lambda: dtcbf.upper_limit(5, 1.0), 5),
        (lambda: dtcbf.lower_limit(2, -1.0), 2),
        (lambda: dtcbf.box([-1.0, -1.0], [1.0, 1.0], indices=[0, 3])[-1], 3),
        (lambda: dtcbf.joint_limits([-1.0, -1.0], [1.0, 1.0])[-1], 1),
    ],
)
def test_limit_helpers_record_the_state_index_they_read(make, reads):
    bar = make()
    with pytest.raises(
        dtcbf.ValidationError,
        match=rf"^barrier '{bar.name}' reads x\[{reads}\] but the system has nx = 1 state",
    ):
        bar.check_state_size(1)
    bar.check_state_size(reads + 1)  # enough states: nothing raised
    # the blocks know the system only when given it
    with pytest.raises(dtcbf.ValidationError, match=rf"reads x\[{reads}\].*HighOrderCBF"):
        dtcbf.HighOrderCBF(bar, gammas=(0.5,)).check_system(one_state())
    with pytest.raises(dtcbf.ValidationError, match=rf"reads x\[{reads}\].*AdaptiveCBF"):
        dtcbf.AdaptiveCBF(bar, 1).check_system(one_state())
    # evaluating it on a short state: a ValidationError chained to the IndexError
    with pytest.raises(
        dtcbf.ValidationError, match=rf"^barrier '{bar.name}' failed at a state"
    ) as e:
        bar(np.zeros(1))
    assert isinstance(e.value.__cause__, IndexError)
    with pytest.raises(dtcbf.ValidationError, match=rf"^barrier '{bar.name}' failed at the batch"):
        bar.batch(np.zeros((3, 1)))


def test_half_space_records_the_length_of_its_normal():
    bar = dtcbf.half_space([1.0, 2.0, 3.0], 1.0, name="hs")
    with pytest.raises(
        dtcbf.ValidationError,
        match=r"^barrier 'hs' is a half-space with a normal of length 3, but the system has nx = 2",
    ):
        bar.check_state_size(2)
    with pytest.raises(dtcbf.ValidationError, match=r"normal of length 3.*nx = 4"):
        bar.check_state_size(4)
    bar.check_state_size(3)
    with pytest.raises(
        dtcbf.ValidationError, match=r"^barrier 'hs' failed at a state of shape \(2,\)"
    ):
        bar(np.zeros(2))
    with pytest.raises(dtcbf.ValidationError, match=r"^barrier 'hs' failed at the batch"):
        bar.batch(np.zeros((4, 2)))


@pytest.mark.parametrize(
    "bar", [dtcbf.upper_limit(5, 1.0), dtcbf.half_space([1.0, 1.0], 1.0)], ids=["limit", "half"]
)
def test_barrier_too_big_for_the_system_in_simulate_and_the_filter(bar):
    sys1 = one_state()
    with pytest.raises(dtcbf.ValidationError, match=r"simulate\(barriers=\.\.\.\), system 'one'"):
        dtcbf.simulate(sys1, None, [0.0], steps=3, nominal=zero_nominal, barriers=[bar])
    cbf = dtcbf.HighOrderCBF(bar, gammas=(0.5,))
    # the filter checks the barrier against the system when it is built
    for kw in ({}, {"check_relative_degree": False}):
        with pytest.raises(
            dtcbf.ValidationError, match=rf"^barrier '{bar.name}' (reads|is a half)"
        ):
            dtcbf.SafetyFilter(sys1, [cbf], u_min=-1.0, u_max=1.0, **kw)
    # a barrier that declares nothing still fails with the wrapped evaluation error
    opaque = dtcbf.HighOrderCBF(dtcbf.Barrier(bar.fn, name=bar.name), gammas=(0.5,))
    unchecked = dtcbf.SafetyFilter(
        sys1, [opaque], u_min=-1.0, u_max=1.0, check_relative_degree=False
    )  # fmt: skip
    with pytest.raises(dtcbf.ValidationError, match=rf"^barrier '{bar.name}' failed at"):
        unchecked.solve([0.0], [0.0])


# -- class-K functions -------------------------------------------------------------------------
@pytest.mark.parametrize("gamma", [0.0, -0.1, 1.0000001, 1.5, np.nan, np.inf, -np.inf])
def test_linear_gamma_outside_unit_interval(gamma):
    with pytest.raises(dtcbf.ClassKError, match=r"^gamma = .* is outside \(0, 1\]"):
        dtcbf.Linear(gamma)


def test_linear_gamma_not_a_number():
    with pytest.raises(dtcbf.ClassKError, match=r"^gamma must be a number in \(0, 1\]"):
        dtcbf.Linear("fast")
    with pytest.raises(dtcbf.ClassKError, match=r"^g1 = 2"):
        dtcbf.Linear(2, name="g1")


def test_linear_accepts_the_closed_end():
    assert dtcbf.Linear(1.0)(np.array([2.0]))[0] == 2.0, "Remark 2 admits gamma = 1"


@pytest.mark.parametrize(
    "fn, pattern",
    [
        (lambda r: 2 * r, r"is not below its argument"),
        (lambda r: r, r"is not below its argument"),
        (lambda r: r + 0 * r**2 + 1e-3 * np.minimum(r, 1.0), r"is not below its argument"),
        (lambda r: -0.5 * r, r"is not strictly increasing"),
        (lambda r: 0.5 * np.minimum(r, 1.0), r"is not strictly increasing"),
        (lambda r: 0.0 * r, r"is not strictly increasing"),
        (lambda r: 0.5 * r + 0.1, r"alpha\(0\) = 0"),
        (lambda r: np.full_like(r, np.nan), r"must return finite values"),
        (lambda r: np.zeros(3), r"must return finite values of the same shape"),
        (lambda r: float(r), r"failed when called on an array"),
    ],
)
def test_class_k_violations(fn, pattern):
    with pytest.raises(dtcbf.ClassKError, match=rf"^alpha_x.*{pattern}"):
        dtcbf.ClassK(fn, name="alpha_x")


def test_class_k_not_callable():
    with pytest.raises(dtcbf.ClassKError, match=r"^alpha_x must be callable"):
        dtcbf.ClassK(0.5, name="alpha_x")


def test_class_k_linear_gain_is_validated():
    """A declared linear gain skips the probes, so it must itself satisfy 0 < gain <= 1."""
    with pytest.raises(dtcbf.ClassKError, match=r"^alpha_x: linear_gain = 2.0 is outside \(0, 1\]"):
        dtcbf.ClassK(lambda r: 2 * r, name="alpha_x", linear_gain=2.0)
    with pytest.raises(dtcbf.ClassKError, match=r"^alpha_x: linear_gain = 0.0 is outside"):
        dtcbf.ClassK(lambda r: 0 * r, name="alpha_x", linear_gain=0.0)
    assert dtcbf.ClassK(lambda r: r, linear_gain=1.0).linear_gain == 1.0


def test_as_class_k_routes_each_kind():
    with pytest.raises(dtcbf.ClassKError, match=r"^a1 = 1.5"):
        as_class_k(1.5, "a1")
    with pytest.raises(dtcbf.ClassKError, match=r"^a1.*not below its argument"):
        as_class_k(lambda r: 3 * r, "a1")


def test_class_k_complex_and_non_numbers():
    with pytest.raises(dtcbf.ClassKError, match=r"^gamma = .* is complex"):
        dtcbf.Linear(CPLX)  # HEAD: silently 0.5
    with pytest.raises(dtcbf.ClassKError, match=r"^alpha returned complex values"):
        dtcbf.ClassK(lambda r: r * (0.5 + 0j))  # HEAD: cut to 0.5 r and accepted
    with pytest.raises(dtcbf.ClassKError, match=r"^alpha: linear_gain must be a number, got 'a'"):
        dtcbf.ClassK(lambda r: 0.5 * r, linear_gain="a")
    with pytest.raises(dtcbf.ClassKError, match=r"^alpha returned a string"):
        dtcbf.ClassK(lambda r: "abc")


# -- blocks: HighOrderCBF and the relative degree ----------------------------------------------
def test_high_order_cbf_argument_errors():
    h = dtcbf.upper_limit(0, 1.0, name="h")
    with pytest.raises(dtcbf.ValidationError, match=r"^barrier must be a Barrier or a callable"):
        dtcbf.HighOrderCBF(3.0, gammas=(0.5,))
    with pytest.raises(dtcbf.ValidationError, match=r"give exactly one of gammas"):
        dtcbf.HighOrderCBF(h)
    with pytest.raises(dtcbf.ValidationError, match=r"give exactly one of gammas"):
        dtcbf.HighOrderCBF(h, gammas=(0.5,), alphas=(0.5,))
    with pytest.raises(dtcbf.ValidationError, match=r"^gammas/alphas is empty"):
        dtcbf.HighOrderCBF(h, gammas=())
    with pytest.raises(dtcbf.ClassKError, match=r"^gamma_2 of h = 1.2"):
        dtcbf.HighOrderCBF(h, gammas=(0.5, 1.2))
    with pytest.raises(dtcbf.ClassKError, match=r"^alpha_1 of h.*not below its argument"):
        dtcbf.HighOrderCBF(h, alphas=(lambda r: 2 * r,))


def test_high_order_cbf_gammas_that_are_not_a_sequence():
    h = dtcbf.upper_limit(0, 1.0, name="h")
    with pytest.raises(
        dtcbf.ValidationError, match=r"gammas = 0.5; give one class-K gain per order"
    ):
        dtcbf.HighOrderCBF(h, gammas=0.5)


def test_relative_degree_too_high_and_unreachable():
    sys_ = lti(2, 1)  # x1 is never reached by u (A = I, B = e2)
    h = dtcbf.upper_limit(0, 1.0, name="h")
    with pytest.raises(dtcbf.RelativeDegreeError, match=r"^barrier 'h': the CBF was built with relative degree 1 \(len\(gammas\) = 1\), but u_k does not appear") as info:  # fmt: skip
        dtcbf.HighOrderCBF(h, gammas=(0.5,)).check_relative_degree(sys_, np.zeros(2))
    assert info.value.detected is None and info.value.declared == 1
    h2 = dtcbf.upper_limit(1, 1.0, name="v")  # x2 has relative degree 1
    with pytest.raises(dtcbf.RelativeDegreeError, match=r"^barrier 'v' has relative degree 1") as info:  # fmt: skip
        dtcbf.HighOrderCBF(h2, gammas=(0.5, 0.5)).check_relative_degree(sys_, np.zeros(2))
    assert info.value.detected == 1 and info.value.declared == 2 and info.value.barrier == "v"


def test_a_filters_relative_degree_check_rolls_the_system_once():
    """The blocks probed at one state share one rollout (the same inputs give the same
    states), and each block's verdict is its own: a wrong degree is still named."""
    calls = []

    def step(x, u, k):
        calls.append(1)
        return np.array([x[0] + 0.1 * x[1], x[1] + 0.1 * u[0]])

    sys_ = dtcbf.DiscreteSystem(step, nx=2, nu=1, name="di")
    blocks = [dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0, name=f"p{i}"), gammas=(0.5, 0.5))
              for i in range(3)]  # fmt: skip
    flt = dtcbf.SafetyFilter(sys_, blocks, u_min=-1, u_max=1)
    flt.check_relative_degree(np.zeros(2))  # the first also checks the step's vectorisation
    calls.clear()
    flt.check_relative_degree(np.zeros(2))
    once = len(calls)
    calls.clear()
    blocks[0].check_relative_degree(sys_, np.zeros(2), input_scale=1.0)  # D: half the range
    assert once == len(calls) > 0  # three blocks cost one block's rollout
    wrong = [*blocks, dtcbf.HighOrderCBF(dtcbf.upper_limit(1, 1.0, name="v"), gammas=(0.5, 0.5))]
    with pytest.raises(dtcbf.RelativeDegreeError, match=r"^barrier 'v' has relative degree 1"):
        dtcbf.SafetyFilter(sys_, wrong, u_min=-1, u_max=1).check_relative_degree(np.zeros(2))


def test_detect_relative_degree_bad_arguments():
    sys1 = one_state()
    with pytest.raises(dtcbf.ValidationError, match=r"^x must be an array of numbers, got 'a'"):
        dtcbf.detect_relative_degree(sys1, BAR, "a")
    with pytest.raises(dtcbf.ShapeError, match=r"^input_scale has shape \(2,\), expected \(1,\)"):
        dtcbf.detect_relative_degree(sys1, BAR, [0.0], input_scale=[1.0, 2.0])
    with pytest.raises(
        dtcbf.ValidationError, match=r"^max_degree = 'a'; it must be an integer >= 1"
    ):
        dtcbf.detect_relative_degree(sys1, BAR, [0.0], max_degree="a")
    with pytest.raises(dtcbf.ValidationError, match=r"^barrier must be a dtcbf\.Barrier"):
        dtcbf.detect_relative_degree(sys1, lambda x: 1.0, [0.0])
    with pytest.raises(dtcbf.ValidationError, match=r"reads x\[3\] .*probing its relative degree"):
        dtcbf.detect_relative_degree(sys1, dtcbf.upper_limit(3, 1.0), [0.0])
    assert dtcbf.detect_relative_degree(sys1, BAR, [0.0]) == 1


# -- blocks: AdaptiveCBF and GainCLF -----------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        ({"betas": (0.5,)}, r"^betas = \(0\.5,\) \(1 entry\); give a pair of two numbers"),
        ({"betas": 0.5}, r"^betas = 0\.5 \(not a sequence\); give a pair"),
        ({"betas": (0.5, 0.5, 0.5)}, r"^betas = .*\(3 entries\)"),
        (
            {"gamma_m_bounds": (0.1, 0.5, 0.9)},
            r"^gamma_m_bounds = \(0\.1, 0\.5, 0\.9\) \(3 entries\)",
        ),
        ({"gamma_m_bounds": None}, r"^gamma_m_bounds = None \(not a sequence\)"),
        ({"gamma_m_bounds": ("a", 0.5)}, r"^gamma_m_bounds\[0\] must be a number, got 'a'"),
        ({"clf": 3}, r"^clf = 3; give a dtcbf\.GainCLF"),
        ({"clf": {"targets": 0.5}}, r"^clf = \{'targets': 0\.5\}; give a dtcbf\.GainCLF"),
        ({"gamma0": CPLX}, r"^gamma0 holds complex values"),
        ({"gamma0": None}, r"^gamma0 must be a number or one per gain"),
        ({"gamma_min": CPLX}, r"^gamma_min = .* is complex"),
    ],
)
def test_adaptive_cbf_bad_arguments_name_the_argument(kwargs, pattern):
    with pytest.raises(dtcbf.ValidationError, match=pattern):
        dtcbf.AdaptiveCBF(BAR, 2, **kwargs)


def test_gain_clf_targets_are_checked_at_construction():
    with pytest.raises(dtcbf.ValidationError, match=r"^GainCLF targets must be a number"):
        dtcbf.GainCLF(targets="a")
    with pytest.raises(dtcbf.ValidationError, match=r"^GainCLF targets = nan; give a finite"):
        dtcbf.GainCLF(targets=float("nan"))


def test_gain_clf_stores_floats():
    g = dtcbf.GainCLF(c3="1.0", weight="2", targets=[0.1, 0.2])
    assert type(g.c3) is float and g.c3 == 1.0
    assert type(g.weight) is float and g.weight == 2.0
    assert isinstance(g.targets, np.ndarray) and g.targets.dtype == np.float64
    np.testing.assert_array_equal(g.targets, [0.1, 0.2])
    assert g == dtcbf.GainCLF(c3=1.0, weight=2.0, targets=(0.1, 0.2))
    assert g != dtcbf.GainCLF(c3=1.0, weight=2.0, targets=(0.1, 0.3))
    assert hash(g) == hash(dtcbf.GainCLF(c3=1.0, weight=2.0, targets=(0.1, 0.2)))
    # usable by an AdaptiveCBF (failed on HEAD with a UFuncTypeError when the rows were built)
    blk = dtcbf.AdaptiveCBF(BAR, 2, clf=dtcbf.GainCLF(c3="0.5", weight="1.0"))
    xs = np.zeros((3, 1, 1))
    rows = blk.rows(xs, np.array([[0.0, 0.5, 0.0]]), blk.initial_aux())
    assert np.isfinite(rows).all()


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


# -- blocks: CLF -------------------------------------------------------------------------------
def test_clf_errors():
    V = lambda x: x @ x
    with pytest.raises(dtcbf.ValidationError, match=r"^V must be callable"):
        dtcbf.CLF(np.eye(2), c3=1.0)
    with pytest.raises(dtcbf.ValidationError, match=r"^rate = 'fast'"):
        dtcbf.CLF(V, c3=1.0, rate="fast")
    for bad in (0.0, -1.0, np.nan, np.inf):
        with pytest.raises(dtcbf.ValidationError, match=r"^c3 = .*finite number > 0"):
            dtcbf.CLF(V, c3=bad)
        with pytest.raises(dtcbf.ValidationError, match=r"^weight = .*finite number > 0"):
            dtcbf.CLF(V, c3=1.0, weight=bad)
    with pytest.raises(dtcbf.ValidationError, match=r"^c3 must be a number"):
        dtcbf.CLF(V, c3="x")


def test_clf_bad_arguments():
    with pytest.raises(dtcbf.ValidationError, match=r"^V_batch must be callable"):
        dtcbf.CLF(lambda x: 0.0, c3=0.1, V_batch=3)
    with pytest.raises(dtcbf.ValidationError, match=r"^c3 = .* is complex"):
        dtcbf.CLF(lambda x: 0.0, c3=CPLX)
    with pytest.raises(dtcbf.ValidationError, match=r"^rate = \['norm'\]"):
        dtcbf.CLF(lambda x: 0.0, c3=0.1, rate=["norm"])


def test_clf_returning_a_vector_names_the_clf():
    sys1 = one_state()
    clf = dtcbf.CLF(lambda x: np.array([1.0, 2.0]), c3=0.1, name="Vv")
    with pytest.raises(
        dtcbf.ShapeError, match=r"^CLF 'Vv': V returned shape \(2,\); V must return"
    ):
        clf.rows(np.zeros((2, 3, 1)), np.zeros((3, 1)), None)
    with pytest.raises(dtcbf.ShapeError, match=r"^CLF 'Vv': V returned shape \(2,\)"):
        dtcbf.SafetyFilter(sys1, clf=clf).solve([0.0], [0.0])
    batch = dtcbf.CLF(lambda x: 0.0, V_batch=lambda X: np.zeros((X.shape[0], 2)), c3=0.1, name="Vb")
    with pytest.raises(dtcbf.ShapeError, match=r"^CLF 'Vb': V_batch returned shape \(1, 2\) for 1"):
        dtcbf.SafetyFilter(sys1, clf=batch).solve([0.0], [0.0])
    text = dtcbf.CLF(lambda x: "abc", c3=0.1, name="Vs")
    with pytest.raises(dtcbf.ValidationError, match=r"^CLF 'Vs' \(V\) returned a string"):
        text.report(np.zeros((2, 1, 1)), None)


# -- blocks: auxiliary states (check_aux) ------------------------------------------------------
@pytest.mark.parametrize(
    "aux, pattern",
    [
        ({1}, r"^aux = \{1\} \(set\); AdaptiveCBF 'h' \(m = 3\) expects .*shapes \(2,\), \(1,\)"),
        (b"x", r"^aux = b'x' \(bytes\)"),
        ("ab", r"^aux = 'ab' \(str\)"),
        ({0: 1}, r"^aux = \{0: 1\} \(dict\)"),
        (None, r"^aux = None"),
        ((np.zeros(2),), r"^aux has 1 entries"),
        ((np.array([np.nan, 1.0]), np.zeros(1)), r"^aux\[0\] = .* is not finite"),
        ((np.zeros(2), np.zeros(2)), r"^aux\[1\] has shape \(2,\), expected \(1,\)"),
        ((np.zeros(2), "a"), r"^aux\[1\] = 'a' is not real numbers"),
        ((np.zeros(2), np.ones(1) * 1j), r"^aux\[1\] = .* is not real numbers"),
    ],
)
def test_adaptive_check_aux_names_the_entry_and_the_shapes(aux, pattern):
    blk = dtcbf.AdaptiveCBF(BAR, 3)
    with pytest.raises(dtcbf.ValidationError, match=pattern):
        blk.check_aux(aux)
    with pytest.raises(dtcbf.ValidationError, match=r"^aux\[2\]"):
        blk.check_aux(aux, "aux[2]")


def test_adaptive_check_aux_normalises_a_good_state():
    blk = dtcbf.AdaptiveCBF(BAR, 3)
    init = blk.initial_aux()
    out = blk.check_aux(init)
    assert isinstance(out, tuple) and all(a.dtype == np.float64 for a in out)
    assert all(np.array_equal(a, b) and a is not b for a, b in zip(out, init))
    out = blk.check_aux([[0.5, 0], 0.1])
    np.testing.assert_array_equal(out[0], [0.5, 0.0])
    np.testing.assert_array_equal(out[1], [0.1])
    assert dtcbf.AdaptiveCBF(BAR, 1).check_aux(None) == ()
    assert dtcbf.AdaptiveCBF(BAR, 1).check_aux(()) == ()


@pytest.mark.parametrize(
    "blk",
    [dtcbf.HighOrderCBF(BAR, (0.5,)), dtcbf.CLF(lambda x: 0.0, c3=0.1, name="V")],
    ids=["hocbf", "clf"],
)
def test_stateless_blocks_accept_only_none_as_aux(blk):
    assert blk.check_aux(None) is None
    for bad in [(), 0.5, [np.zeros(1)]]:
        with pytest.raises(
            dtcbf.ValidationError,
            match=rf"^aux = .*block '{blk.name}' .*no auxiliary state; pass None",
        ):
            blk.check_aux(bad)


# -- the filter's arguments --------------------------------------------------------------------
def test_filter_system_and_blocks():
    with pytest.raises(dtcbf.ValidationError, match=r"^system must be a DiscreteSystem"):
        dtcbf.SafetyFilter(np.eye(2), [cbf1()])
    sys_ = lti()
    with pytest.raises(dtcbf.ValidationError, match=r"^cbfs\[1\] is .*expected a HighOrderCBF"):
        dtcbf.SafetyFilter(sys_, [cbf1(), dtcbf.upper_limit(0, 1.0)])
    with pytest.raises(dtcbf.ValidationError, match=r"^clf\[0\] is .*expected"):
        dtcbf.SafetyFilter(sys_, [cbf1()], clf=lambda x: x @ x)
    with pytest.raises(dtcbf.ValidationError, match=r"^cbfs\[0\] is Barrier\('h'\).*HighOrderCBF"):
        dtcbf.SafetyFilter(sys_, dtcbf.upper_limit(0, 1.0, name="h"))
    with pytest.raises(dtcbf.ValidationError, match=r"^the filter has no constraint"):
        dtcbf.SafetyFilter(sys_, [])


@pytest.mark.parametrize("name", ["u_min", "u_max"])
def test_filter_bound_shapes_and_values(name):
    sys_ = dtcbf.LinearSystem(np.eye(2), np.eye(2))
    with pytest.raises(dtcbf.ShapeError, match=rf"^{name} has shape \(3,\), expected \(2,\)"):
        dtcbf.SafetyFilter(sys_, [cbf1()], **{name: np.zeros(3)})
    with pytest.raises(dtcbf.ShapeError, match=rf"^{name} has shape \(2, 2\), expected \(2,\)"):
        dtcbf.SafetyFilter(sys_, [cbf1()], **{name: np.zeros((2, 2))})
    with pytest.raises(dtcbf.ValidationError, match=rf"^{name}\[1\] is nan"):
        dtcbf.SafetyFilter(sys_, [cbf1()], **{name: [0.0, np.nan]})


def test_filter_u_min_above_u_max():
    sys_ = dtcbf.LinearSystem(np.eye(2), np.eye(2))
    with pytest.raises(dtcbf.ValidationError, match=r"^u_min\[1\] = 2.0 exceeds u_max\[1\] = 1.0"):
        dtcbf.SafetyFilter(sys_, [cbf1()], u_min=[0.0, 2.0], u_max=[1.0, 1.0])


def test_filter_bounds_that_no_input_satisfies():
    sys_ = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    h = dtcbf.upper_limit(0, 1.0, name="h")
    with pytest.raises(dtcbf.ValidationError, match=r"u_min\[0\] = inf; no input satisfies"):
        dtcbf.SafetyFilter(sys_, [dtcbf.HighOrderCBF(h, gammas=(0.5,))], u_min=[np.inf])
    with pytest.raises(dtcbf.ValidationError, match=r"u_max\[0\] = -inf; no input satisfies"):
        dtcbf.SafetyFilter(sys_, [dtcbf.HighOrderCBF(h, gammas=(0.5,))], u_max=[-np.inf])


@pytest.mark.parametrize("policy", ["least_violation", "clip", "", None, "RAISE"])
def test_filter_bad_policy(policy):
    with pytest.raises(dtcbf.ValidationError, match=r"^infeasible = .*; choose one of least-violation, raise, nominal-clipped"):  # fmt: skip
        good_filter(infeasible=policy)


@pytest.mark.parametrize("tol", [0.0, -1e-9, np.nan, np.inf])
def test_filter_non_positive_tol(tol):
    with pytest.raises(dtcbf.ValidationError, match=r"^tol = .*finite number > 0"):
        good_filter(tol=tol)


@pytest.mark.parametrize("w", [0.0, -1.0, np.nan])
def test_filter_bad_input_weight(w):
    with pytest.raises(dtcbf.ValidationError, match=r"^input_weight = .*finite number > 0"):
        good_filter(input_weight=w)


def test_filter_input_weight_and_tol_that_are_not_numbers():
    sys_ = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    h = dtcbf.upper_limit(0, 1.0, name="h")
    with pytest.raises(dtcbf.ValidationError, match="input_weight must be a number, got 'a'"):
        dtcbf.SafetyFilter(sys_, [dtcbf.HighOrderCBF(h, gammas=(0.5,))], input_weight="a")
    with pytest.raises(dtcbf.ValidationError, match="tol must be a number, got 'a'"):
        dtcbf.SafetyFilter(sys_, [dtcbf.HighOrderCBF(h, gammas=(0.5,))], tol="a")


def test_filter_bad_input_scale():
    with pytest.raises(dtcbf.ShapeError, match=r"^input_scale has shape \(3,\)"):
        good_filter(input_scale=[1.0, 1.0, 1.0])
    with pytest.raises(dtcbf.ValidationError, match=r"^input_scale = .*every entry must be > 0"):
        good_filter(input_scale=[1.0, 0.0])


# -- solve's arguments, and rows that cannot be evaluated --------------------------------------
@pytest.mark.parametrize("method", ["solve", "build"])
def test_filter_x_and_u_nom_errors(method):
    flt = good_filter()
    call = getattr(flt, method)
    with pytest.raises(dtcbf.ShapeError, match=r"^x has shape \(3,\), expected \(2,\)"):
        call(np.zeros(3), np.zeros(2))
    with pytest.raises(dtcbf.ShapeError, match=r"^u_nom has shape \(1,\), expected \(2,\)"):
        call(np.zeros(2), np.zeros(1))
    with pytest.raises(dtcbf.ShapeError, match=r"^u_nom has shape \(2, 1\)"):
        call(np.zeros(2), np.zeros((2, 1)))
    for bad in (np.nan, np.inf, -np.inf):
        with pytest.raises(dtcbf.ValidationError, match=r"^x\[1\] is .*x must be finite"):
            call(np.array([0.0, bad]), np.zeros(2))
        with pytest.raises(dtcbf.ValidationError, match=r"^u_nom\[0\] is .*u_nom must be finite"):
            call(np.zeros(2), np.array([bad, 0.0]))


def test_filter_non_finite_rows():
    """A barrier that is NaN at the current state is reported with the row's name."""
    sys_ = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    h = dtcbf.Barrier(lambda x: np.sqrt(x[0]) - 1.0, name="sqrtb")
    flt = dtcbf.SafetyFilter(
        sys_, [dtcbf.HighOrderCBF(h, gammas=(0.5,))], check_relative_degree=False
    )
    with pytest.raises(dtcbf.ValidationError, match=r"^constraint rows \['psi1\[sqrtb\]'\] are not finite"):  # fmt: skip
        flt.solve(np.array([-1.0]), np.array([0.0]))


def test_filter_system_step_nan_inside_prediction():
    """A step that returns NaN makes the rows non-finite: a ValidationError, not a wrong u."""
    sys_ = dtcbf.DiscreteSystem(lambda x, u, k: x + u + np.nan, nx=1, nu=1, name="plant")
    flt = dtcbf.SafetyFilter(sys_, [cbf1()], check_relative_degree=False)
    with pytest.raises(dtcbf.ValidationError, match=r"^constraint rows .* are not finite"):
        flt.solve(np.zeros(1), np.zeros(1))


def test_filter_relative_degree_error_from_solve():
    sys_ = lti(2, 1)
    flt = dtcbf.SafetyFilter(sys_, [cbf1(0)])
    with pytest.raises(dtcbf.RelativeDegreeError, match=r"^barrier 'h'"):
        flt.solve(np.zeros(2), np.zeros(1))


def test_relative_degree_probe_outside_the_domain_says_so():
    sys_ = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    h = dtcbf.Barrier(lambda x: np.sqrt(1.0 - x[0]), name="sq")
    flt = dtcbf.SafetyFilter(sys_, [dtcbf.HighOrderCBF(h, gammas=(0.5,))], u_min=[-10], u_max=[10])
    with pytest.raises(dtcbf.ValidationError, match="'sq': h\\(x_\\(k\\+1\\)\\) is not finite"):
        with np.errstate(invalid="ignore"):
            flt.solve([0.5], [0.0])


# -- simulate's arguments ----------------------------------------------------------------------
def test_simulate_argument_errors():
    sys_ = lti()
    flt = dtcbf.SafetyFilter(sys_, [dtcbf.HighOrderCBF(dtcbf.upper_limit(1, 1.0), gammas=(0.5,))])
    nominal = lambda k, x: np.zeros(1)
    with pytest.raises(dtcbf.ValidationError, match=r"^system must be a DiscreteSystem"):
        dtcbf.simulate("plant", flt, np.zeros(2), steps=3, nominal=nominal)
    with pytest.raises(dtcbf.ValidationError, match=r"^filter must be a SafetyFilter or None"):
        dtcbf.simulate(sys_, "filter", np.zeros(2), steps=3, nominal=nominal)
    three = dtcbf.LinearSystem(np.eye(3), np.zeros((3, 1)), name="three states")
    with pytest.raises(dtcbf.ShapeError, match=r"^the plant 'three states' has nx = 3"):
        dtcbf.simulate(three, flt, np.zeros(3), steps=3, nominal=nominal)
    for bad in (-1, 2.5, True, "3"):
        with pytest.raises(dtcbf.ValidationError, match=r"^steps = .*non-negative integer"):
            dtcbf.simulate(sys_, flt, np.zeros(2), steps=bad, nominal=nominal)
    with pytest.raises(dtcbf.ValidationError, match=r"^nominal must be callable"):
        dtcbf.simulate(sys_, flt, np.zeros(2), steps=3, nominal=np.zeros(1))
    with pytest.raises(dtcbf.ShapeError, match=r"^x0 has shape \(3,\), expected \(2,\)"):
        dtcbf.simulate(sys_, flt, np.zeros(3), steps=3, nominal=nominal)
    with pytest.raises(dtcbf.ValidationError, match=r"^x0\[0\] is nan"):
        dtcbf.simulate(sys_, flt, [np.nan, 0.0], steps=3, nominal=nominal)


def test_simulate_nominal_meta_and_progress():
    sys1 = one_state()
    with pytest.raises(dtcbf.ValidationError, match=r"^nominal returned a string: 'abc'") as info:
        dtcbf.simulate(sys1, None, [0.0], steps=3, nominal=lambda k, x: "abc")
    assert info.value.trajectory.partial  # the partial run travels with the error
    with pytest.raises(dtcbf.ValidationError, match=r"^nominal returned complex values"):
        dtcbf.simulate(sys1, None, [0.0], steps=3, nominal=lambda k, x: [CPLX])
    with pytest.raises(dtcbf.ValidationError, match=r"^nominal failed at k=0, .*TypeError"):
        dtcbf.simulate(sys1, None, [0.0], steps=3, nominal=lambda x: [0.0])
    with pytest.raises(dtcbf.ValidationError, match=r"^meta must be a dict"):
        dtcbf.simulate(sys1, None, [0.0], steps=3, nominal=zero_nominal, meta=3)
    with pytest.raises(dtcbf.ValidationError, match=r"^progress must be callable"):
        dtcbf.simulate(sys1, None, [0.0], steps=3, nominal=zero_nominal, progress=3)
    # a recorded barrier that fails is reported before the run, not after it
    calls = []

    def nominal(k, x):
        calls.append(k)
        return [0.0]

    with pytest.raises(
        dtcbf.ValidationError, match=r"^barrier 'hx' failed at a state of shape \(1,\): IndexError"
    ):
        dtcbf.simulate(
            sys1,
            None,
            [0.0],
            steps=3,
            nominal=nominal,
            barriers=[dtcbf.Barrier(lambda x: x[4], name="hx")],
        )
    assert calls == []


def test_simulate_nominal_wrong_shape_carries_trajectory():
    sys_ = lti()
    nominal = lambda k, x: np.zeros(1) if k < 2 else np.zeros(2)
    with pytest.raises(dtcbf.ShapeError, match=r"^nominal returned shape \(2,\) at k=2, expected \(1,\)") as info:  # fmt: skip
        dtcbf.simulate(sys_, None, np.zeros(2), steps=5, nominal=nominal)
    traj = info.value.trajectory
    assert traj.partial and traj.steps == 2 and traj.x.shape == (3, 2)


def test_simulate_system_nan_carries_trajectory():
    sys_ = dtcbf.DiscreteSystem(
        lambda x, u, k: x + (np.nan if k == 3 else 1.0), nx=1, nu=1, name="plant"
    )
    with pytest.raises(dtcbf.ValidationError, match=r"^plant.step returned a non-finite state .* at k=3") as info:  # fmt: skip
        dtcbf.simulate(sys_, None, np.zeros(1), steps=10, nominal=lambda k, x: np.zeros(1))
    traj = info.value.trajectory
    assert traj.partial and traj.steps == 3
    np.testing.assert_allclose(traj.x[:, 0], [0, 1, 2, 3], rtol=0, atol=0, err_msg="x_0..x_3")


@pytest.mark.parametrize(
    "barriers, pattern",
    [
        ([3], r"^barriers\[0\] is 3 \(int\); every recorded barrier must be a dtcbf\.Barrier"),
        ([BAR, "h"], r"^barriers\[1\] is 'h' \(str\)"),
        (3, r"^barriers = 3; give a sequence of dtcbf\.Barrier"),
        ("h", r"^barriers = 'h'; give a sequence"),
    ],
)
def test_simulate_barriers_that_are_not_barriers(barriers, pattern):
    with pytest.raises(dtcbf.ValidationError, match=pattern):
        dtcbf.simulate(one_state(), None, [0.0], steps=5, nominal=zero_nominal, barriers=barriers)


def test_simulate_records_a_single_barrier_given_alone():
    traj = dtcbf.simulate(one_state(), None, [0.0], steps=2, nominal=zero_nominal, barriers=BAR)
    np.testing.assert_allclose(traj.barriers["h"], [1.0, 1.0, 1.0])
    with pytest.raises(dtcbf.ValidationError, match=r"^barriers\[0\]"):  # fails on HEAD
        dtcbf.simulate(one_state(), None, [0.0], steps=1, nominal=zero_nominal, barriers=[None])


def test_simulate_precheck_leaves_the_fn_batch_check_to_a_full_batch():
    """Non-regression guard (passes on HEAD too): the barriers are tried on x0 before the run
    with their scalar form, so the one-time comparison of fn_batch with fn still sees the first,
    middle and last rows of a real batch and catches a form wrong on the last row only."""

    def off_by_one(X):
        out = 1.0 - X[:, 0]
        out[-1] += 1.0
        return out

    bar = dtcbf.Barrier(lambda x: 1.0 - x[0], fn_batch=off_by_one, name="hob")
    with pytest.raises(dtcbf.ValidationError, match=r"^barrier 'hob': fn_batch disagrees with fn"):
        dtcbf.simulate(
            one_state(), None, [0.0], steps=4, nominal=lambda k, x: [0.1], barriers=[bar]
        )


def test_simulate_time_axis_beyond_the_float_range_names_dt_and_steps():
    s = dtcbf.LinearSystem(np.eye(2), np.ones((2, 1)), dt=1e308)
    with pytest.raises(dtcbf.ValidationError, match=r"^dt = 1e\+308 and steps = 3 .*float range"):
        dtcbf.simulate(s, None, [0.0, 0.0], steps=3, nominal=zero_nominal)
    tr = dtcbf.simulate(s, None, [0.0, 0.0], steps=1, nominal=zero_nominal)  # 1e308: finite
    assert np.isfinite(tr.t).all()


def test_simulate_too_many_steps_fails_fast_without_allocating():
    """Refused before the first step and before any of the trajectory's arrays exists: the
    bytes it needs (at least the states and the inputs, 24 a step here) against the memory the
    system reports (a positive number)."""
    calls = []

    def nominal(k, x):
        calls.append(k)
        return [0.0]

    system, simulate = one_state(), dtcbf.simulate  # (looked up first: no import is traced)
    tracemalloc.start()
    try:
        with pytest.raises(
            dtcbf.ValidationError,
            match=(
                r"^steps = 1000000000000 needs at least [0-9.]+ TB for the trajectory, more than "
                r"the [0-9.]+ [kMGTP]?B of memory available; simulate fewer steps \(e\.g\. in "
                r"chunks: pass the last state as x0\)"
            ),
        ) as info:
            simulate(system, None, [0.0], steps=10**12, nominal=nominal)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert calls == [], "no step is taken"
    assert peak < 2**20, f"{peak} bytes allocated by a run refused for its size"
    found = re.search(r"at least ([0-9.]+) TB .* the ([0-9.]+) [kMGTP]?B", str(info.value))
    assert found is not None
    need, have = (float(v) for v in found.groups())
    assert need >= 24.0, "(N + 1) x 8 bytes of states and 2 N x 8 bytes of inputs at least"
    assert have > 0, "the memory available is read from the system"


def test_simulate_memory_check_uses_the_available_memory(monkeypatch):
    monkeypatch.setattr(simulation, "available_memory", lambda: 50 * 10**6)
    with pytest.raises(dtcbf.ValidationError, match=r"more than the 50\.0 MB of memory available"):
        dtcbf.simulate(one_state(), None, [0.0], steps=10**7, nominal=zero_nominal)
    # a small run is not checked at all (whatever the memory reported)
    monkeypatch.setattr(simulation, "available_memory", lambda: 0)
    assert dtcbf.simulate(one_state(), None, [0.0], steps=3, nominal=zero_nominal).steps == 3


# -- Trajectory.save and Trajectory.load -------------------------------------------------------
@pytest.mark.parametrize("bad", [None, True, b"x", 1.5, ""])
def test_trajectory_save_and_load_need_a_path(tmp_path, bad):
    tr = dtcbf.simulate(one_state(), None, [0.0], steps=1, nominal=zero_nominal)
    with pytest.raises(
        dtcbf.ValidationError, match=r"^path = .*Trajectory\.load needs a file path"
    ):
        dtcbf.Trajectory.load(bad)
    with pytest.raises(
        dtcbf.ValidationError, match=r"^path = .*Trajectory\.save needs a file path"
    ):
        tr.save(bad)


def test_trajectory_save_nested_too_deeply(tmp_path):
    tr = dtcbf.simulate(one_state(), None, [0.0], steps=1, nominal=zero_nominal)
    deep = os.path.join(tmp_path, *["a"] * 2000, "t.npz")
    try:
        tr.save(deep)
    except dtcbf.ValidationError as exc:
        assert str(exc).startswith("path = ") and "nested too deeply" in str(exc)
        assert isinstance(exc.__cause__, RecursionError)
    except OSError:
        pass  # the file system's own answer (e.g. a path too long) may stay an OSError


def test_trajectory_save_meta_that_is_not_json(tmp_path):
    traj, _ = _saved(tmp_path)
    traj.meta = {"system": one_state()}
    with pytest.raises(dtcbf.ValidationError, match=r"^Trajectory\.meta cannot be saved: "):
        traj.save(tmp_path / "m.npz")


def _saved(tmp_path) -> tuple[dtcbf.Trajectory, os.PathLike]:
    traj = dtcbf.simulate(one_state(), None, [0.0], steps=3, nominal=zero_nominal, barriers=[BAR])
    return traj, traj.save(tmp_path / "ok.npz")


@pytest.mark.parametrize(
    "content, why",
    [
        (os.urandom(256), r"it is not a NumPy \.npz archive"),
        (b"x, u\n1, 2\n", r"it is not a NumPy \.npz archive"),
        (b"", r"it is not a NumPy \.npz archive"),
        (b"PK\x03\x04" + bytes(64), r"it is not a NumPy \.npz archive"),
    ],
    ids=["random", "text", "empty", "broken-zip"],
)
def test_trajectory_load_garbage_names_the_path(tmp_path, content, why):
    path = tmp_path / "bad.npz"
    path.write_bytes(content)
    with pytest.raises(
        dtcbf.ValidationError,
        match=rf"^'{path}' is not a trajectory written by Trajectory\.save: {why}",
    ):
        dtcbf.Trajectory.load(path)


def test_trajectory_load_npz_without_the_arrays(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(path, a=np.zeros(3))
    with pytest.raises(
        dtcbf.ValidationError,
        match=r"is not a trajectory written by Trajectory\.save: it has no t, x, u, u_nom, "
        r"feasible, status, policy, solve_time arrays",
    ):
        dtcbf.Trajectory.load(path)
    npy = tmp_path / "one.npy"
    np.save(npy, np.zeros(3))
    with pytest.raises(dtcbf.ValidationError, match=r"holds a single array of shape \(3,\)"):
        dtcbf.Trajectory.load(npy)


def test_trajectory_load_inconsistent_arrays_and_meta(tmp_path):
    traj, path = _saved(tmp_path)
    back = dtcbf.Trajectory.load(path)  # the round trip still works
    np.testing.assert_array_equal(back.x, traj.x)
    np.testing.assert_array_equal(back.barriers["h"], traj.barriers["h"])
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    cases = {
        "short-x": (dict(arrays, x=arrays["x"][:2]), r"t has shape \(4,\), x \(2, 1\) and u"),
        "status": (
            dict(arrays, status=arrays["status"][:1]),
            r"status has shape \(1,\), expected 3",
        ),
        "group": (dict(arrays, **{"barriers/h": np.zeros(2)}), r"barriers/h has shape \(2,\)"),
        "meta": (dict(arrays, meta=np.array("{not json")), r"JSONDecodeError"),
        "meta-list": (dict(arrays, meta=np.array("[1, 2]")), r"its meta is list, not a JSON"),
    }
    for label, (content, why) in cases.items():
        bad = tmp_path / f"{label}.npz"
        np.savez(bad, **content)
        with pytest.raises(dtcbf.ValidationError, match=rf"is not a trajectory .*{why}"):
            dtcbf.Trajectory.load(bad)


def test_trajectory_load_missing_file_stays_file_not_found(tmp_path):
    """A missing file is the operating system's error (an OSError), not a ValidationError."""
    with pytest.raises(FileNotFoundError):
        dtcbf.Trajectory.load(tmp_path / "nope.npz")


# -- an exception raised inside a user function is wrapped and chained -------------------------
class Boom(Exception):
    """A user's own exception class."""


def _boom(*args, **kwargs):
    raise Boom("bang")


def _raises_wrapped(call, pattern, cause=Boom):
    with pytest.raises(dtcbf.ValidationError, match=pattern) as info:
        call()
    assert isinstance(info.value.__cause__, cause), info.value.__cause__
    assert "Boom" in str(info.value) or cause is not Boom


@pytest.mark.parametrize("cause", [Boom, RuntimeError, AssertionError, Exception])
def test_any_exception_in_system_functions_is_wrapped(cause):
    def raiser(*args):
        raise cause("bang")

    _raises_wrapped(
        lambda: plant(raiser).step(np.zeros(2), np.zeros(1)), r"^plant\.step failed", cause
    )
    sys_b = plant(lambda x, u, k: x, step_batch=raiser)
    _raises_wrapped(
        lambda: sys_b.step_batch(np.zeros((2, 2)), np.zeros((2, 1))),
        r"^plant\.step_batch failed",
        cause,
    )
    sys_a = plant(lambda x, u, k: x, control_affine=raiser)
    _raises_wrapped(
        lambda: sys_a.affine_terms(np.zeros(2)), r"^plant\.control_affine failed", cause
    )
    _raises_wrapped(
        lambda: dtcbf.simulate(plant(raiser), None, [0.0, 0.0], steps=2, nominal=zero_nominal),
        r"^plant\.step failed",
        cause,
    )


def test_any_exception_in_barrier_clf_and_class_k_functions_is_wrapped():
    _raises_wrapped(lambda: dtcbf.Barrier(_boom, name="hb")(np.zeros(1)), r"^barrier 'hb' failed")
    fb = dtcbf.Barrier(lambda x: 0.0, fn_batch=_boom, name="hb")
    _raises_wrapped(lambda: fb.batch(np.zeros((2, 1))), r"^barrier 'hb' failed at the batch")
    clf = dtcbf.CLF(_boom, c3=0.1, name="Vb")
    _raises_wrapped(lambda: clf.report(np.zeros((2, 1, 1)), None), r"^CLF 'Vb': V failed")
    clf_b = dtcbf.CLF(lambda x: 0.0, c3=0.1, V_batch=_boom, name="Vb")
    _raises_wrapped(lambda: clf_b.report(np.zeros((2, 1, 1)), None), r"^CLF 'Vb': V_batch failed")
    with pytest.raises(dtcbf.ClassKError, match=r"^ak failed .*Boom") as info:
        dtcbf.ClassK(_boom, name="ak")
    assert isinstance(info.value.__cause__, Boom)

    def only_positive(r):  # passes the construction probes (r >= 0), fails below 0
        if np.any(r < 0):
            raise Boom("negative")
        return 0.5 * r

    ak = dtcbf.ClassK(only_positive, name="ak")
    with pytest.raises(dtcbf.ClassKError, match=r"^ak failed on an array .*Boom: negative") as info:
        ak(np.array([-1.0]))
    assert isinstance(info.value.__cause__, Boom)


def test_any_exception_in_nominal_and_progress_is_wrapped():
    sys1 = one_state()
    _raises_wrapped(
        lambda: dtcbf.simulate(sys1, None, [0.0], steps=2, nominal=_boom), r"^nominal failed at k=0"
    )
    with pytest.raises(dtcbf.ValidationError, match=r"^progress failed at k_done=1") as info:
        dtcbf.simulate(sys1, None, [0.0], steps=2, nominal=lambda k, x: [0.0], progress=_boom)
    assert isinstance(info.value.__cause__, Boom)
    assert info.value.trajectory.partial and info.value.trajectory.steps == 1


def test_a_dtcbf_error_raised_inside_a_user_function_passes_unchanged():
    err = dtcbf.InfeasibleError("mine")

    def raiser(*args):
        raise err

    with pytest.raises(dtcbf.InfeasibleError) as info:
        plant(raiser).step(np.zeros(2), np.zeros(1))
    assert info.value is err
    with pytest.raises(dtcbf.InfeasibleError) as info:
        dtcbf.Barrier(raiser)(np.zeros(1))
    assert info.value is err
    with pytest.raises(dtcbf.InfeasibleError) as info:
        dtcbf.simulate(one_state(), None, [0.0], steps=1, nominal=raiser)
    assert info.value is err


def test_keyboard_interrupt_in_a_user_function_is_not_wrapped():
    def interrupt(*args):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt) as info:
        dtcbf.Barrier(interrupt)(np.zeros(1))
    assert not isinstance(info.value, dtcbf.DTCBFError)
    with pytest.raises(dtcbf.SimulationInterrupted):
        dtcbf.simulate(one_state(), None, [0.0], steps=2, nominal=interrupt)


# -- across the API: names, flags, keyword arguments, huge integers ----------------------------
@pytest.mark.parametrize(
    "call",
    [
        lambda name: dtcbf.upper_limit(0, 1.0, name=name),
        lambda name: dtcbf.lower_limit(0, 1.0, name=name),
        lambda name: dtcbf.half_space([1.0], 1.0, name=name),
        lambda name: dtcbf.Barrier(lambda x: 0.0, name=name),
        lambda name: dtcbf.HighOrderCBF(BAR, (0.5,), name=name),
        lambda name: dtcbf.AdaptiveCBF(BAR, 2, name=name),
        lambda name: dtcbf.CLF(lambda x: 0.0, c3=0.1, name=name),
        lambda name: dtcbf.DiscreteSystem(lambda x, u, k: x, nx=1, nu=1, name=name),
        lambda name: dtcbf.LinearSystem(np.eye(1), np.eye(1), name=name),
        lambda name: dtcbf.ClassK(lambda r: 0.5 * r, name=name),
        lambda name: dtcbf.Linear(0.5, name=name),
    ],
)
@pytest.mark.parametrize("bad", [ARR2, [1, 2], 3, b"h"])
def test_names_must_be_strings(call, bad):
    with pytest.raises(dtcbf.ValidationError, match=r"^name = .*name must be a str"):
        call(bad)


@pytest.mark.parametrize("bad", [np.array([1, 0]), "False", None, 2, 0.5])
def test_flags_must_be_booleans(bad):
    with pytest.raises(dtcbf.ValidationError, match=r"^affine = .*must be True or False"):
        dtcbf.Barrier(lambda x: 0.0, affine=bad)
    with pytest.raises(dtcbf.ValidationError, match=r"^relaxed = .*must be True or False"):
        dtcbf.CLF(lambda x: 0.0, c3=0.1, relaxed=bad)


@pytest.mark.parametrize(
    "good, want", [(True, True), (np.bool_(False), False), (1, True), (0, False)]
)
def test_flags_accept_bools_and_zero_one(good, want):
    assert dtcbf.errors.as_flag(good, "f") is want
    assert dtcbf.CLF(lambda x: 0.0, c3=0.1, relaxed=good).relaxed is want
    assert dtcbf.Barrier(lambda x: 0.0, affine=good).affine is want


@pytest.mark.parametrize(
    "make, bad, hint",
    [
        (
            lambda **kw: dtcbf.SafetyFilter(
                dtcbf.LinearSystem(np.eye(1), np.eye(1)), u_min=[-1], **kw
            ),
            "umax",
            "u_max",
        ),
        (
            lambda **kw: dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.5,), **kw),
            "gamma",
            "gammas",
        ),
        (lambda **kw: dtcbf.LinearSystem(np.eye(1), np.eye(1), **kw), "Dt", "dt"),
        (lambda **kw: dtcbf.CLF(lambda x: x @ x, c3=0.1, **kw), "wieght", "weight"),
        (lambda **kw: dtcbf.Barrier(lambda x: x[0], **kw), "nam", "name"),
        (lambda **kw: dtcbf.AdaptiveCBF(dtcbf.upper_limit(0, 1.0), 2, **kw), "gamma_0", "gamma0"),
    ],
)
def test_unknown_keyword_is_named_with_a_suggestion(make, bad, hint):
    with pytest.raises(
        dtcbf.ArgumentError, match=rf"unknown keyword argument '{bad}'; did you mean '{hint}'"
    ) as info:
        make(**{bad: 1})
    assert isinstance(info.value, TypeError)


def test_unknown_keyword_in_solve_and_simulate():
    sys_ = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    flt = dtcbf.SafetyFilter(sys_, [dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.5,))])
    with pytest.raises(dtcbf.ArgumentError, match="'comit'; did you mean 'commit'"):
        flt.solve([0.0], [0.0], comit=False)
    with pytest.raises(dtcbf.ArgumentError, match="'step'; did you mean 'steps'"):
        dtcbf.simulate(sys_, flt, [0.0], step=3, nominal=lambda k, x: np.zeros(1))


def test_unknown_keyword_in_class_k_gain_clf_and_models():
    with pytest.raises(dtcbf.ArgumentError, match="did you mean 'name'"):
        dtcbf.Linear(0.5, nme="g")
    with pytest.raises(dtcbf.ArgumentError, match="did you mean 'targets'"):
        dtcbf.GainCLF(target=0.8)
    from dtcbf.models import ElbowArm3

    with pytest.raises(dtcbf.ArgumentError, match="did you mean 'masses'"):
        ElbowArm3(mass=(1.0, 1.0, 1.0))


@pytest.mark.parametrize(
    "call, pattern",
    [
        (lambda: as_vector(HUGE, "x", 2), r"^x = .* too large for a float"),
        (lambda: as_vector([HUGE, 1], "x"), r"^x = .* too large for a float"),
        (lambda: as_matrix([[HUGE]], "A", (1, 1)), r"^A = .* too large for a float"),
        (lambda: dtcbf.errors.as_real(HUGE, "a"), r"^a = .* too large for a float"),
        (lambda: dtcbf.half_space([1.0], HUGE), r"^offset = .* too large"),
        (lambda: dtcbf.half_space([HUGE], 1.0), r"^normal = .* too large"),
        (lambda: dtcbf.upper_limit(0, HUGE), r"^value is .*an upper limit"),
        (lambda: dtcbf.box([HUGE], [HUGE]), r"^lower = .* too large"),
        (lambda: dtcbf.joint_limits([0.0], [HUGE]), r"^upper = .* too large"),
        (lambda: dtcbf.GainCLF(targets=HUGE), r"^GainCLF targets = .* too large"),
        (lambda: dtcbf.GainCLF(c3=HUGE), r"^GainCLF c3 = .* too large"),
        (lambda: dtcbf.AdaptiveCBF(BAR, 2, gamma0=HUGE), r"^gamma0 = .* too large"),
        (lambda: dtcbf.AdaptiveCBF(BAR, 3, gamma0=[HUGE, 0.5]), r"^gamma0 = .* too large"),
        (lambda: dtcbf.AdaptiveCBF(BAR, 2, gamma_min=HUGE), r"^gamma_min = .* too large"),
        (lambda: dtcbf.AdaptiveCBF(BAR, 2, betas=(HUGE, 1)), r"^betas\[0\] = .* too large"),
        (lambda: dtcbf.CLF(lambda x: 0.0, c3=HUGE), r"^c3 = .* too large"),
        (lambda: dtcbf.HighOrderCBF(BAR, (HUGE,)), r"^gamma_1 of h must be a number"),
        (lambda: dtcbf.LinearSystem(np.eye(1), np.eye(1), dt=HUGE), r"^dt = "),
        (
            lambda: plant(lambda x, u, k: HUGE, nx=1).step([0.0], [0.0]),
            r"^plant\.step returned a number too large",
        ),
        (
            lambda: dtcbf.simulate(one_state(), None, [0.0], steps=2, nominal=lambda k, x: HUGE),
            r"^nominal returned a number too large",
        ),
        (
            lambda: dtcbf.simulate(one_state(), None, [0.0], steps=HUGE, nominal=zero_nominal),
            r"^steps = .* more than any trajectory can hold",
        ),
    ],
)
def test_huge_python_integers_are_validation_errors(call, pattern):
    with pytest.raises(dtcbf.ValidationError, match=pattern):
        call()
