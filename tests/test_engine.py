"""The two engines: which one a filter uses, the fallback and its warning, the compiled rows
against the host's, one compilation per structure, and the reproduced results on both."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.special

import dtcbf
from conftest import unicycle_system
from dtcbf.bench import CASES
from dtcbf.engines import compiled
from dtcbf.experiments import adaptive, arm, hocbf

BOTH_ENGINES = False  # each test here picks its engines


@pytest.fixture
def no_default(monkeypatch):
    """No DTCBF_ENGINE: the filters choose their engine as a user's would."""
    monkeypatch.delenv("DTCBF_ENGINE", raising=False)


@pytest.mark.parametrize("name", list(CASES))
def test_shipped_cases_compile_without_an_argument(no_default, name):
    """The paper's arm (ElbowArm3 through discrete_manipulator), Example 1 (LinearSystem and
    upper_limit), the adaptive CBF with its gain CLF and a plain-math user system."""
    case = CASES[name]()
    with warnings.catch_warnings():
        warnings.simplefilter("error", dtcbf.EngineWarning)
        assert case.filter.engine == "compiled"


def test_clf_and_nonlinear_alpha_compile(no_default):
    system = unicycle_system()
    cbf = dtcbf.HighOrderCBF(
        dtcbf.Barrier(lambda x: 1.0 - x[0] ** 2, name="h"),
        alphas=(lambda r: 0.5 * r / (1.0 + abs(r)), 0.4),
    )
    clf = dtcbf.CLF(lambda x: x[0] ** 2 + x[1] ** 2, c3=0.1)
    flt = dtcbf.SafetyFilter(system, [cbf], clf=clf, check_relative_degree=False)
    assert flt.engine == "compiled"


def test_fallback_names_the_function_once(no_default):
    system = dtcbf.LinearSystem(np.eye(2), np.eye(2))
    h = dtcbf.Barrier(lambda x: float(scipy.special.expit(x[0])) - 0.2, name="sigmoid")
    flt = dtcbf.SafetyFilter(system, [dtcbf.HighOrderCBF(h, gammas=(0.5,))])
    with pytest.warns(dtcbf.EngineWarning, match=r"barrier 'sigmoid' did not compile.*<lambda>"):
        assert flt.engine == "host"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = flt.solve(np.zeros(2), np.ones(2))  # no second warning
    assert res.feasible


def test_bound_method_falls_back_naming_it(no_default):
    class Plant:
        def step(self, x, u, k):
            return x + u

    system = dtcbf.DiscreteSystem(Plant().step, nx=1, nu=1, name="plant")
    flt = dtcbf.SafetyFilter(system, [dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.5,))])
    with pytest.warns(
        dtcbf.EngineWarning, match=r"the step of system 'plant'.*bound method|method"
    ):
        assert flt.engine == "host"


def test_engine_host_forces_the_host_without_warning(no_default):
    case = CASES["example1"]
    system, barrier = case().system, dtcbf.upper_limit(0, 1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        flt = dtcbf.SafetyFilter(
            system, [dtcbf.HighOrderCBF(barrier, gammas=(0.5, 0.5))], engine="host"
        )
        assert flt.engine == "host"


def test_engine_compiled_is_strict(no_default):
    system = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    h = dtcbf.Barrier(lambda x: float(scipy.special.expit(x[0])), name="sig")
    flt = dtcbf.SafetyFilter(system, [dtcbf.HighOrderCBF(h, gammas=(0.5,))], engine="compiled")
    with pytest.raises(dtcbf.ValidationError, match=r"engine='compiled': barrier 'sig'"):
        flt.solve(np.zeros(1), np.zeros(1))


@pytest.mark.parametrize("value", ["gpu", 1, None.__class__])
def test_bad_engine_is_named(no_default, value):
    system = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    with pytest.raises(dtcbf.ValidationError, match=r"^engine = .*choose one of auto"):
        dtcbf.SafetyFilter(system, u_min=[-1.0], u_max=[1.0], engine=value)


def test_bad_environment_default_is_named(monkeypatch):
    monkeypatch.setenv("DTCBF_ENGINE", "fast")
    system = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    with pytest.raises(dtcbf.ValidationError, match=r"^DTCBF_ENGINE = 'fast'"):
        dtcbf.SafetyFilter(system, u_min=[-1.0], u_max=[1.0])


@pytest.mark.parametrize("name", list(CASES))
def test_compiled_rows_equal_the_hosts(monkeypatch, name, rng):
    """At random points of each case's box, rows and Jacobians agree to rounding."""
    monkeypatch.setenv("DTCBF_ENGINE", "compiled")
    case = CASES[name]()
    flt_c = case.filter
    monkeypatch.setenv("DTCBF_ENGINE", "host")
    flt_h = CASES[name]().filter
    assert flt_c.engine == "compiled" and flt_h.engine == "host"
    x = case.x0
    for _ in range(5):
        box = flt_c.build(x, np.zeros(flt_c.system.nu))  # the bounds of z = (u, extras)
        lo = np.where(np.isfinite(box.lower), box.lower, -1.0)
        hi = np.where(np.isfinite(box.upper), box.upper, 1.0)
        z = rng.uniform(lo, hi)
        gc, gh = flt_c.rows_at(x, z), flt_h.rows_at(x, z)
        np.testing.assert_allclose(gc, gh, rtol=1e-12, atol=1e-12 * np.abs(gh).max())
        (_, Jc), (_, Jh) = flt_c.jacobian_at(x, z), flt_h.jacobian_at(x, z)
        np.testing.assert_allclose(Jc, Jh, rtol=1e-6, atol=1e-6 * np.abs(Jh).max())
        x = flt_c.system.step(x, z[: flt_c.system.nu])


def test_a_sweep_over_numbers_compiles_once(no_default):
    """Gains, limits and bounds are data of the kernel: one compilation for all values."""
    system = dtcbf.LinearSystem(np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.0], [0.1]]))

    def make(g, limit, bound):
        cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, limit), gammas=(g, g))
        return dtcbf.SafetyFilter(system, [cbf], u_min=[-bound], u_max=[bound])

    make(0.3, 1.0, 2.0).engine  # noqa: B018
    before = compiled.cache_info()["kernels"]
    for g, limit, bound in [(0.1, 2.0, 1.0), (0.9, 0.5, 5.0), (0.5, 3.0, 0.1)]:
        assert make(g, limit, bound).engine == "compiled"
    assert compiled.cache_info()["kernels"] == before


GLOBAL_LIMIT = 1.0


def _reads_a_global(x):
    return GLOBAL_LIMIT - x[0]


def test_a_changed_global_is_caught_by_the_first_check(no_default):
    """Numba froze GLOBAL_LIMIT when it compiled; the next filter's first rows differ from the
    host's, so it warns and runs on the host (with the current value)."""
    global GLOBAL_LIMIT
    system = dtcbf.LinearSystem(np.eye(1), np.eye(1))

    def make():
        h = dtcbf.Barrier(_reads_a_global, name="g")
        return dtcbf.SafetyFilter(system, [dtcbf.HighOrderCBF(h, gammas=(0.5,))])

    assert make().solve(np.zeros(1), np.zeros(1)).feasible
    GLOBAL_LIMIT = 3.0
    try:
        flt = make()
        with pytest.warns(dtcbf.EngineWarning, match="differ from the host's"):
            res = flt.solve(np.zeros(1), np.array([2.5]))
        assert flt.engine == "host"
        assert res.feasible and res.u[0] == pytest.approx(1.5)  # 0.5 with the stale limit
    finally:
        GLOBAL_LIMIT = 1.0


def _simulate(flt, cfg_arm, steps):
    system = flt.system
    return dtcbf.simulate(
        system, flt, arm.initial_state(), steps=steps, nominal=arm.pd_nominal(cfg_arm)
    )


def test_reproduced_hocbf_trajectory_is_the_same_on_both_engines(monkeypatch):
    """Sec. V-D along 600 steps: the joint angles agree within 1e-9 rad."""
    cfg = hocbf.Config()
    trs = {}
    for engine in ("compiled", "host"):
        monkeypatch.setenv("DTCBF_ENGINE", engine)
        system = arm.build_system(cfg.arm)
        flt = hocbf.make_filter(cfg, system)
        assert flt.engine == engine
        trs[engine] = _simulate(flt, cfg.arm, 600)
    assert trs["compiled"].feasible.all() and trs["host"].feasible.all()
    dq = np.abs(trs["compiled"].x[:, :3] - trs["host"].x[:, :3]).max()
    assert dq <= 1e-9, dq


def test_reproduced_adaptive_counts_are_the_same_on_both_engines(monkeypatch):
    """Problem (31) with u1_min = -400, fixed gains and adaptive: the same infeasible steps."""
    cfg = adaptive.Config()
    for make in (adaptive.make_fixed, adaptive.make_adaptive):
        out = {}
        for engine in ("compiled", "host"):
            monkeypatch.setenv("DTCBF_ENGINE", engine)
            system = arm.build_system(cfg.arm)
            flt = make(cfg, system, -400.0)
            assert flt.engine == engine
            tr = _simulate(flt, cfg.arm, 1400)
            out[engine] = tr.infeasible_steps.tolist()
        assert out["compiled"] == out["host"], make.__name__


def test_prepare_does_the_one_time_work(no_default):
    """After prepare(x0) the first real step is decided by the compiled first pass (nothing
    left to compile, the compiled rows already checked against the host's), the relative
    degrees are not checked again, and prepare changed no state."""
    case = CASES["example1"]()
    flt = case.filter
    flt.prepare(case.x0)
    assert flt.engine == "compiled" and flt.fast_path == "ready"
    assert flt.aux == (None,)
    before = dict(flt.paths)

    def checked_again(*args, **kw):
        raise AssertionError("the relative degree was checked again")

    flt.check_relative_degree = checked_again
    res = flt.solve(case.x0, case.nominal(0, case.x0), 0)
    assert res.feasible and flt.paths["first-pass"] == before["first-pass"] + 1


@pytest.mark.parametrize("engine", ["compiled", "host"])
def test_sqp_stops_at_the_finite_difference_resolution(monkeypatch, engine):
    """Adaptive-400 at k = 106: SQP reaches the optimum to 1e-8 (scaled) in four QPs, then
    its steps are rounding the line search damps; it stops there instead of creeping along
    the gain CLF (it used to take 81 QPs, 36x the median step)."""
    monkeypatch.setenv("DTCBF_ENGINE", engine)
    cfg = adaptive.Config()
    system = arm.build_system(cfg.arm)
    flt = adaptive.make_adaptive(cfg, system, -400.0)
    nominal = arm.pd_nominal(cfg.arm)
    x = arm.initial_state()
    iterations = []
    for k in range(110):
        res = flt.solve(x, nominal(k, x.copy()), k)
        assert res.feasible, k
        iterations.append(res.iterations)
        x = system.step(x, res.u, k)
    assert max(iterations) <= 10, (int(np.argmax(iterations)), max(iterations))


def test_a_function_with_a_value_bound_as_a_default_compiles():
    """``lambda x, s=scale: ...`` (the idiom that binds a loop's value) compiles with its
    default (it did not: Numba was asked for a one-argument signature of a two-parameter
    function, and the filter warned and ran on the host)."""
    system = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    for scale in (1e-6, 3.0):
        cbfs = [dtcbf.HighOrderCBF(dtcbf.Barrier(lambda x, s=scale: s * (2.0 - x[0])),
                                   gammas=(0.5,))]  # fmt: skip
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            fast = dtcbf.SafetyFilter(system, cbfs, u_min=[-1.0], u_max=[1.0], engine="compiled")
            r = fast.solve(np.array([1.5]), np.ones(1))
        host = dtcbf.SafetyFilter(system, cbfs, u_min=[-1.0], u_max=[1.0], engine="host")
        h = host.solve(np.array([1.5]), np.ones(1))
        assert fast.engine == "compiled" and r.feasible and h.feasible
        np.testing.assert_allclose(r.u, h.u, rtol=1e-12)
