"""DAQP called from compiled code, and the compiled first pass of a step: the same numbers as
the Python path, bit for bit, whatever decides the step."""

from __future__ import annotations

import math

import daqp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import dtcbf
from conftest import unicycle_system
from dtcbf.bench import CASES
from dtcbf.engines.compiled import first_pass as fused
from dtcbf.filter import FilterResult, Status
from dtcbf.solvers import daqp_native, qp

BOTH_ENGINES = False  # the first pass is the compiled engine's; each test picks its engine


def _daqp_reference(H, f, A, b, lbs, ubs):
    n, m = f.shape[0], A.shape[0]
    bupper = np.concatenate([np.minimum(ubs, 1e30), np.full(m, 1e30)])
    blower = np.concatenate([np.maximum(lbs, -1e30), np.maximum(b, -1e30)])
    return daqp.solve(H, f, A, bupper, blower, np.zeros(n + m, dtype=np.int32), primal_tol=1e-11)


def test_the_native_entry_is_on_for_this_daqp():
    """The installed daqp is one of the verified versions and passes the self-test (CI
    installs the newest from the registry: a new layout shows here, not as a crash)."""
    assert daqp_native.native() is not None, daqp_native.REASON
    assert daqp_native.REASON is None


@given(
    n=st.integers(1, 6),
    m=st.integers(0, 8),
    seed=st.integers(0, 2**32 - 1),
    unbounded=st.floats(0.0, 1.0),
    spread=st.sampled_from([1e-3, 1.0, 1e3]),
)
def test_native_qp_equals_daqp_solve_exactly(n, m, seed, unbounded, spread):
    """Solution, multipliers, exit flag and iterations equal ``daqp.solve``'s to the bit, on
    solvable, infeasible and unbounded-variable problems."""
    nat = daqp_native.native()
    rng = np.random.default_rng(seed)
    H = np.diag(rng.uniform(1e-3, 1.0, n))
    f = rng.normal(size=n) * spread
    A = rng.normal(size=(m, n))
    b = rng.normal(size=m) * spread
    lbs = np.where(rng.uniform(size=n) < unbounded, -np.inf, -rng.uniform(0.1, 2.0, n) * spread)
    ubs = np.where(rng.uniform(size=n) < unbounded, np.inf, rng.uniform(0.1, 2.0, n) * spread)
    x, lam = np.empty(n), np.empty(n + m)
    flag, its = daqp_native.solve_ge(nat.address, nat.settings, H, f, A, b, lbs, ubs, x, lam)
    ref, _, ref_flag, info = _daqp_reference(H, f, A, b, lbs, ubs)
    assert (int(flag), int(its)) == (int(ref_flag), int(info["iterations"]))
    if int(flag) in (1, 2):
        np.testing.assert_array_equal(x, ref)
        np.testing.assert_array_equal(lam, info["lam"])


def test_solve_qp_without_the_native_entry_is_the_same(monkeypatch, rng):
    """With the native entry off (another DAQP version, a failed self-test) ``solve_qp`` runs
    ``daqp.solve`` and returns the same solution."""
    H = np.diag([1.0, 0.5])
    f, A, b = np.array([-1.0, 2.0]), rng.normal(size=(3, 2)), rng.normal(size=3) - 1.0
    lbs, ubs = np.array([-1.0, -np.inf]), np.array([1.0, 3.0])
    on = qp.solve_qp(H, f, A, b, lbs, ubs)
    monkeypatch.setattr(daqp_native, "_STATE", [None])
    off = qp.solve_qp(H, f, A, b, lbs, ubs)
    assert on.status == off.status
    np.testing.assert_array_equal(on.z, off.z)
    np.testing.assert_array_equal(on.lam, off.lam)


def test_an_unverified_daqp_version_leaves_the_native_entry_off(monkeypatch):
    monkeypatch.setattr(daqp_native.importlib.metadata, "version", lambda name: "9.1.0")
    monkeypatch.setattr(daqp_native, "_STATE", [])
    monkeypatch.setattr(daqp_native, "REASON", None)
    assert daqp_native.native() is None
    assert "daqp 9.1.0" in daqp_native.REASON and "not verified" in daqp_native.REASON


def test_a_disagreeing_native_entry_is_refused(monkeypatch):
    """The self-test compares exactly: a call that returns anything else leaves it off."""
    real = daqp_native.solve_ge

    def off_by_a_bit(address, settings, H, f, A, b, lbs, ubs, x, lam):
        flag, its = real(address, settings, H, f, A, b, lbs, ubs, x, lam)
        x *= 1.0 + 1e-15
        return flag, its

    monkeypatch.setattr(daqp_native, "solve_ge", off_by_a_bit)
    monkeypatch.setattr(daqp_native, "_STATE", [])
    monkeypatch.setattr(daqp_native, "REASON", None)
    assert daqp_native.native() is None
    assert "disagreed with daqp.solve" in daqp_native.REASON


def _closed_loop(flt, system, x0, nominal, steps):
    x = np.asarray(x0, dtype=float)
    out = []
    for k in range(steps):
        un = np.asarray(nominal(k, x.copy()), dtype=float)
        r = flt.solve(x, un, k)
        out.append((r.z, r.feasible, r.status, r.policy, r.iterations, r.tol, r.constraints,
                    r.violation, r.input_violation, r.starts))  # fmt: skip
        x = system.step(x, r.u, k)
    return out


def _same(a, b):
    assert len(a) == len(b)
    for ra, rb in zip(a, b):
        np.testing.assert_array_equal(ra[0], rb[0])
        assert ra[1:5] == rb[1:5]
        np.testing.assert_array_equal(ra[5], rb[5])
        assert ra[6] == rb[6] and ra[7:] == rb[7:]


@pytest.mark.parametrize("name", list(CASES))
def test_first_pass_gives_the_python_paths_steps_bit_for_bit(monkeypatch, name):
    """Every bench case (affine rows decided in the pass: hocbf, example1; curved rows carried
    on from its probe: adaptive, unicycle): the same z, verdict, policy, iterations,
    tolerances, rows and violations as with the first pass switched off."""
    monkeypatch.setenv("DTCBF_ENGINE", "compiled")
    runs = []
    for on in (True, False):
        case = CASES[name]()
        assert case.filter.engine == "compiled"
        case.filter._fp_off = not on
        case.filter.prepare(case.x0)  # compiles the paths the dry step wants
        steps = min(case.steps, 120)
        runs.append(_closed_loop(case.filter, case.system, case.x0, case.nominal, steps))
        # in use once a step was decided by the exact QP or by the search's first start
        assert (case.filter._fp is not None) == on
    _same(*runs)


@settings(max_examples=200)  # two filters per example, each prepared and run 6 steps
@given(seed=st.integers(0, 2**32 - 1), nu=st.integers(1, 3), m=st.integers(1, 2))
def test_first_pass_on_random_linear_systems_is_the_python_path(seed, nu, m):
    """Random LTI systems with random half-space barriers of relative degree m, random
    bounds (some unbounded) and random nominal inputs: feasible, infeasible and unbounded
    steps alike give the same results with and without the first pass."""
    rng = np.random.default_rng(seed)
    nx = m * nu
    A = np.eye(nx) + 0.1 * rng.normal(size=(nx, nx))
    B = np.zeros((nx, nu))
    B[-nu:] = rng.normal(size=(nu, nu)) + 2.0 * np.eye(nu)
    system = dtcbf.LinearSystem(A, B)
    u_max = np.where(rng.uniform(size=nu) < 0.3, np.inf, rng.uniform(0.05, 3.0, nu))
    runs = []
    for on in (True, False):
        cbfs = [
            dtcbf.HighOrderCBF(
                dtcbf.half_space(rng2.normal(size=nx), float(rng2.uniform(0.5, 2.0))),
                gammas=tuple(rng2.uniform(0.1, 0.9, m)),
            )
            for rng2 in [np.random.default_rng(seed + j) for j in range(2)]
        ]
        flt = dtcbf.SafetyFilter(
            system, cbfs, u_min=-u_max, u_max=u_max, engine="compiled",
            check_relative_degree=False,  # the degree does not matter here: the same rows
        )  # fmt: skip
        flt._fp_off = not on
        flt.prepare(np.zeros(nx))  # compiles the paths the dry step wants
        r2 = np.random.default_rng(seed + 7)
        out = []
        for k in range(6):
            x = r2.normal(size=nx)
            un = r2.normal(size=nu) * 3.0
            res = flt.solve(x, un, k)
            out.append((res.z, res.feasible, res.status, res.policy, res.iterations, res.tol,
                        res.constraints, res.violation, res.input_violation, res.starts))  # fmt: skip
        runs.append(out)
    _same(*runs)


def test_non_finite_inputs_are_still_named(monkeypatch):
    """The first pass does not check ``x`` and ``u_nom`` on the Python side; a NaN or inf in
    them is still an error naming the argument and the entry."""
    system = dtcbf.LinearSystem(np.eye(2), np.eye(2))
    flt = dtcbf.SafetyFilter(
        system, [dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.5,))], engine="compiled"
    )
    flt.prepare(np.zeros(2))
    with pytest.raises(dtcbf.ValidationError, match=r"x\[1\] is nan"):
        flt.solve(np.array([0.0, math.nan]), np.zeros(2))
    with pytest.raises(dtcbf.ValidationError, match=r"u_nom\[0\] is inf"):
        flt.solve(np.zeros(2), np.array([math.inf, 0.0]))
    assert flt.solve(np.zeros(2), np.zeros(2)).feasible


def test_the_layout_covers_the_buffer_without_overlap():
    L = fused.Layout(nz=4, nrows=3, horizon=2, nx=5, nu=2)
    spans = sorted((getattr(L, n).start, getattr(L, n).stop) for n in L.NAMES)
    assert spans[0][0] == 0 and spans[-1][1] == L.size
    assert all(a[1] == b[0] for a, b in zip(spans, spans[1:]))


def test_result_built_directly_equals_the_dataclass():
    z = np.arange(3.0)
    fields = dict(
        u=z[:2], feasible=True, status=Status.SOLVED, policy="optimal", z=z, extras={"v": 2.0},
        delta=z[:0], constraints={"h": 1.0}, violation=0.0, input_violation=0.0, tol=z,
        solve_time=1e-5, iterations=1, diagnosis=None, aux=(None,), aux_next=(None,),
    )  # fmt: skip
    fast, slow = FilterResult._of(**fields), FilterResult(**fields)
    assert repr(fast) == repr(slow)
    assert fast.starts == 0 and fast.search_budget_hit is False and fast.report == {}
    with pytest.raises(AttributeError):
        fast.u = z  # still frozen


# -- the compiled SQP -------------------------------------------------------------------------


def _with_python_sqp(flt):
    """The filter's SQP in Python: the kernel's C entry never made."""
    flt.engine  # noqa: B018
    flt._ev.make_entry = lambda: None
    flt._fp_off = True
    return flt


@pytest.mark.parametrize("name", ["adaptive", "unicycle"])
def test_compiled_sqp_takes_the_python_sqps_steps(monkeypatch, name):
    """Curved rows (the gain CLF, the obstacle): the compiled SQP takes the same iterations to
    the same points as the Python SQP (to rounding: its sums run in a fixed order)."""
    monkeypatch.setenv("DTCBF_ENGINE", "compiled")
    runs = []
    for compiled_sqp in (True, False):
        case = CASES[name]()
        flt = case.filter if compiled_sqp else _with_python_sqp(case.filter)
        flt.prepare(case.x0)
        assert (flt._ev.entry is not None) == compiled_sqp
        runs.append(_closed_loop(flt, case.system, case.x0, case.nominal, 150))
    for a, b in zip(*runs):
        np.testing.assert_allclose(a[0], b[0], rtol=1e-12, atol=1e-12)
        assert a[1:5] == b[1:5]


_OBSTACLE = dtcbf.Barrier(lambda x: (x[0] - 1.0) ** 2 + (x[1] - 0.2) ** 2 - 0.25, name="obs")
_UNICYCLE = unicycle_system()  # one structure for every example: compiled once


@settings(max_examples=80)  # each example solves three filters (about 10 ms each)
@given(
    px=st.floats(-1.0, 0.4), py=st.floats(-1.0, 1.0), th=st.floats(-math.pi, math.pi),
    v=st.floats(0.0, 2.0), u1=st.floats(-5.0, 5.0), u2=st.floats(-5.0, 5.0),
    g1=st.floats(0.05, 0.95), g2=st.floats(0.05, 0.95), bound=st.floats(0.2, 4.0),
)  # fmt: skip
def test_compiled_sqp_verdicts_equal_the_python_sqps(px, py, th, v, u1, u2, g1, g2, bound):
    """Random states, nominal inputs, gains and bounds of one structure (curved rows): with
    the first pass, the same result as the compiled SQP alone, bit for bit; with the Python
    SQP, the same verdict, status and policy, and the input to SQP's resolution."""
    x, un = np.array([px, py, th, v]), np.array([u1, u2])
    out = []
    for mode in ("first pass", "compiled SQP", "Python SQP"):
        flt = dtcbf.SafetyFilter(
            _UNICYCLE, [dtcbf.HighOrderCBF(_OBSTACLE, gammas=(g1, g2))],
            u_min=[-bound, -bound], u_max=[bound, bound], engine="compiled",
        )  # fmt: skip
        if mode == "Python SQP":
            _with_python_sqp(flt)
        flt.prepare(x)
        flt._fp_off = mode != "first pass"
        r = flt.solve(x, un)
        out.append((r.u, r.feasible, r.status, r.policy, r.iterations, r.starts))
    # the first pass takes the Python path's decisions bit for bit; the compiled SQP's sums
    # run in another order, so its iterates equal the Python SQP's to rounding, which near
    # the end of a search can change where it stops within its resolution (1e-6 scaled)
    np.testing.assert_array_equal(out[0][0], out[1][0])
    assert out[0][1:] == out[1][1:]
    np.testing.assert_allclose(out[1][0], out[2][0], rtol=0, atol=1e-6 * bound)
    assert out[1][1:4] == out[2][1:4]


def test_a_kernel_raising_inside_the_compiled_sqp_is_reported():
    """An index past the state inside the compiled SQP: the kernel's C entry returns a
    status, the compiled SQP gives the start back, and the Python SQP repeats it on the host,
    whose error names the barrier."""
    from dtcbf.solvers.sqp import sqp

    def h(x):
        i = 0 if x[3] < 5.0 else 7  # index 7 of a 4-state vector past a speed of 5
        return (x[i] - 1.0) ** 2 + (x[1] - 0.2) ** 2 - 0.25

    flt = dtcbf.SafetyFilter(
        unicycle_system(), [dtcbf.HighOrderCBF(dtcbf.Barrier(h, name="bad"), gammas=(0.3, 0.3))],
        u_min=[-2.0, -20.0], u_max=[2.0, 20.0], engine="compiled", check_relative_degree=False,
    )  # fmt: skip
    x = np.array([0.0, 0.0, 0.0, 1.0])
    flt.prepare(x)
    ev = flt._ev
    assert ev.entry is not None  # the dry step ran SQP: the compiled SQP is in use
    assert flt.solve(x, np.array([0.0, 0.0])).feasible
    bad = flt._context(np.array([0.0, 0.0, 0.0, 4.99]), 0, flt.aux, np.array([0.0, 20.0]))
    scale = np.ones(flt.n_rows)
    assert ev.compiled_sqp(bad, bad.z0, flt.options, scale, True) is None
    with pytest.raises(dtcbf.DTCBFError, match="barrier 'bad' failed.*IndexError"):
        sqp(bad, ev, bad.z0, flt.options, scale)


def test_short_lived_filters_do_not_compile_the_paths_long_runs_do():
    """The compiled paths cost about 0.5 s to make: a filter compiles them once its steps
    that want them have spent that long on the Python path, or when prepare() asks."""
    system = dtcbf.LinearSystem(np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.0], [0.1]]))
    make = lambda: dtcbf.SafetyFilter(  # noqa: E731
        system, [dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.3, 0.3))],
        u_min=[-1.0], u_max=[1.0], engine="compiled",
    )  # fmt: skip
    short = make()
    for k in range(5):
        short.solve(np.zeros(2), np.ones(1), k)
    assert short._fp is None  # 5 steps of ~0.1 ms: not worth 0.5 s
    long = make()
    long._wanting_s = 0.49
    for k in range(200):
        long.solve(np.zeros(2), np.ones(1), k)
    assert long._fp is not None  # past the payback time
    asked = make()
    asked.prepare(np.zeros(2))
    assert asked._fp is not None
    lazy = make()
    lazy.prepare(np.zeros(2), compiled_paths=False)
    assert lazy._fp is None
