"""Every deliberate error path: the exception class, its builtin base, and a message that names
the argument at fault."""

from __future__ import annotations

import numpy as np
import pytest

import dtcbf
from dtcbf.constraints.classk import as_class_k
from dtcbf.errors import as_matrix, as_vector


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


# -- the hierarchy -------------------------------------------------------------------------------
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


# -- errors.as_vector / as_matrix --------------------------------------------------------------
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


# -- systems ---------------------------------------------------------------------------------------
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


def test_system_step_errors_surface_through_the_filter():
    """A step returning the wrong shape fails inside the filter's prediction too."""
    sys_ = dtcbf.DiscreteSystem(lambda x, u, k: np.zeros(3), nx=2, nu=1, name="plant")
    flt = dtcbf.SafetyFilter(sys_, [cbf1()], check_relative_degree=False)
    with pytest.raises(
        dtcbf.ShapeError, match=r"plant.step returned shape \(3,\), expected \(2,\)"
    ):
        flt.solve(np.zeros(2), np.zeros(1))


# -- barriers ------------------------------------------------------------------------------------
def test_barrier_errors():
    with pytest.raises(dtcbf.ValidationError, match=r"^barrier 'h1': fn must be callable"):
        dtcbf.Barrier(1.0, name="h1")
    with pytest.raises(dtcbf.ValidationError, match=r"^barrier 'h1': fn_batch must be callable"):
        dtcbf.Barrier(lambda x: 1.0, fn_batch=2.0, name="h1")
    b = dtcbf.Barrier(lambda x: 1.0, fn_batch=lambda X: np.zeros((X.shape[0], 2)), name="h1")
    with pytest.raises(dtcbf.ShapeError, match=r"^barrier 'h1' returned shape \(3, 2\)"):
        b.batch(np.zeros((3, 2)))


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


def test_box_errors():
    with pytest.raises(dtcbf.ValidationError, match=r"^lower\[1\] = 3.0 exceeds upper\[1\] = 2.0"):
        dtcbf.box([0.0, 3.0], [1.0, 2.0])
    with pytest.raises(dtcbf.ShapeError, match=r"^upper has shape \(3,\), expected \(2,\)"):
        dtcbf.box([0.0, 0.0], [1.0, 1.0, 1.0])
    with pytest.raises(dtcbf.ShapeError, match=r"^indices has 1 entries, expected 2"):
        dtcbf.box([0.0, 0.0], [1.0, 1.0], indices=[3])
    with pytest.raises(dtcbf.ValidationError, match=r"^lower\[0\] is nan"):
        dtcbf.joint_limits([np.nan], [1.0])


# -- class-K functions -------------------------------------------------------------------------------
@pytest.mark.parametrize("gamma", [0.0, -0.1, 1.0000001, 1.5, np.nan, np.inf, -np.inf])
def test_linear_gamma_outside_unit_interval(gamma):
    with pytest.raises(dtcbf.ClassKError, match=r"^gamma = .* is outside \(0, 1\]") as info:
        dtcbf.Linear(gamma)
    assert isinstance(info.value, ValueError)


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
    with pytest.raises(dtcbf.ClassKError, match=rf"^alpha_x.*{pattern}") as info:
        dtcbf.ClassK(fn, name="alpha_x")
    assert isinstance(info.value, ValueError)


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


# -- high-order CBF --------------------------------------------------------------------------------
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


# -- CLF ---------------------------------------------------------------------------------------------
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


# -- safety filter: construction -----------------------------------------------------------------------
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


def test_filter_bad_input_scale():
    with pytest.raises(dtcbf.ShapeError, match=r"^input_scale has shape \(3,\)"):
        good_filter(input_scale=[1.0, 1.0, 1.0])
    with pytest.raises(dtcbf.ValidationError, match=r"^input_scale = .*every entry must be > 0"):
        good_filter(input_scale=[1.0, 0.0])


# -- safety filter: per-step inputs ----------------------------------------------------------------------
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


# -- simulate ------------------------------------------------------------------------------------------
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


# -- unknown keyword arguments ------------------------------------------------------------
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


def test_relative_degree_probe_outside_the_domain_says_so():
    sys_ = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    h = dtcbf.Barrier(lambda x: np.sqrt(1.0 - x[0]), name="sq")
    flt = dtcbf.SafetyFilter(sys_, [dtcbf.HighOrderCBF(h, gammas=(0.5,))], u_min=[-10], u_max=[10])
    with pytest.raises(dtcbf.ValidationError, match="'sq': h\\(x_\\(k\\+1\\)\\) is not finite"):
        with np.errstate(invalid="ignore"):
            flt.solve([0.5], [0.0])


def test_messages_for_review_findings():
    sys_ = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    h = dtcbf.upper_limit(0, 1.0, name="h")
    with pytest.raises(
        dtcbf.ValidationError, match=r"gammas = 0.5; give one class-K gain per order"
    ):
        dtcbf.HighOrderCBF(h, gammas=0.5)
    with pytest.raises(dtcbf.ValidationError, match="input_weight must be a number, got 'a'"):
        dtcbf.SafetyFilter(sys_, [dtcbf.HighOrderCBF(h, gammas=(0.5,))], input_weight="a")
    with pytest.raises(dtcbf.ValidationError, match="tol must be a number, got 'a'"):
        dtcbf.SafetyFilter(sys_, [dtcbf.HighOrderCBF(h, gammas=(0.5,))], tol="a")
    with pytest.raises(dtcbf.ValidationError, match=r"u_min\[0\] = inf; no input satisfies"):
        dtcbf.SafetyFilter(sys_, [dtcbf.HighOrderCBF(h, gammas=(0.5,))], u_min=[np.inf])
    with pytest.raises(dtcbf.ValidationError, match=r"u_max\[0\] = -inf; no input satisfies"):
        dtcbf.SafetyFilter(sys_, [dtcbf.HighOrderCBF(h, gammas=(0.5,))], u_max=[-np.inf])
    vec = dtcbf.Barrier(lambda x: np.array([1.0, 2.0]), name="vec")
    with pytest.raises(dtcbf.ShapeError, match=r"barrier 'vec' returned shape \(2,\)"):
        vec(np.zeros(1))
    bad_step = dtcbf.DiscreteSystem(lambda x, u, k: np.zeros(3), nx=2, nu=1, name="bad")
    with pytest.raises(dtcbf.ShapeError, match=r"bad.step returned shape \(3,\), expected \(2,\)"):
        bad_step.step_batch(np.zeros((4, 2)), np.zeros((4, 1)))
    with pytest.raises(dtcbf.ArgumentError, match="did you mean 'name'"):
        dtcbf.Linear(0.5, nme="g")
    with pytest.raises(dtcbf.ArgumentError, match="did you mean 'targets'"):
        dtcbf.GainCLF(target=0.8)
    from dtcbf.models import ElbowArm3

    with pytest.raises(dtcbf.ArgumentError, match="did you mean 'masses'"):
        ElbowArm3(mass=(1.0, 1.0, 1.0))
