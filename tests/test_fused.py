"""DAQP called from compiled code, and the compiled first pass of a step: the same numbers as
the Python path, bit for bit, whatever decides the step."""

from __future__ import annotations

import math
from dataclasses import replace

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
        case.filter.options = replace(case.filter.options, first_pass=on)
        case.filter.prepare(case.x0)  # compiles the paths the dry step wants
        steps = min(case.steps, 120)
        runs.append(_closed_loop(case.filter, case.system, case.x0, case.nominal, steps))
        # in use once a step was decided by the exact QP or by the search's first start
        assert (case.filter.paths["first-pass"] > 0) == on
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
        flt.options = replace(flt.options, first_pass=on)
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
    fast, slow = FilterResult.from_fields(**fields), FilterResult(**fields)
    assert repr(fast) == repr(slow)
    assert fast.starts == 0 and fast.search_budget_hit is False and fast.report == {}
    with pytest.raises(AttributeError):
        fast.u = z  # still frozen


# -- the SQP kernel, on either engine ---------------------------------------------------------


def _without_the_entry(flt):
    """The compiled engine with its kernel's C entry never made and the first pass off: the
    SQP kernel reads the rows through the Python rows entry (``CompiledEvaluator.rows``)."""
    flt.engine  # noqa: B018
    flt._ev.make_entry = lambda: None
    flt.options = replace(flt.options, first_pass=False)
    return flt


def _record_sqp(monkeypatch):
    """Every call of :func:`dtcbf.solvers.sqp.sqp` from the filter, as ``(ctx, z_start,
    row_scale, curved, result)``."""
    import sys

    import dtcbf.solvers.sqp as sqp_module

    real, calls = sqp_module.sqp, []

    def spy(ctx, ev, z, options, row_scale, *, curved=True):
        r = real(ctx, ev, z, options, row_scale, curved=curved)
        calls.append((ctx, np.array(z), np.array(row_scale), curved, r))
        return r

    for name, mod in list(sys.modules.items()):
        if (name == "dtcbf" or name.startswith("dtcbf.")) and getattr(mod, "sqp", None) is real:
            monkeypatch.setattr(mod, "sqp", spy)
    return real, calls


@pytest.mark.parametrize("name", ["adaptive", "unicycle"])
def test_host_and_compiled_engines_take_the_same_sqp_steps(monkeypatch, name):
    """Curved rows (the gain CLF, the obstacle): every SQP call of a compiled closed loop
    (the rows kernel's C entry) repeated on the host engine's rows (the Python rows entry)
    takes the same iterations to the same point and stops for the same reason -- one SQP, so
    the points differ only where the host's rows differ from the kernel's in rounding (to
    1e-12 scaled units: measured 1.5e-12 at worst, most calls bit for bit); and through the
    compiled evaluator's rows in Python (the entry hidden), bit for bit."""
    from dtcbf.engines.host import HostEvaluator

    monkeypatch.setenv("DTCBF_ENGINE", "compiled")
    sqp, calls = _record_sqp(monkeypatch)
    case = CASES[name]()
    flt = case.filter
    flt.options = replace(flt.options, first_pass=False)  # every start through sqp()
    flt.prepare(case.x0)
    ev = flt._ev
    assert ev.entry is not None
    _closed_loop(flt, case.system, case.x0, case.nominal, 150)
    assert len(calls) >= 150
    host = HostEvaluator(flt.system, flt.blocks)
    for ctx, z, row_scale, curved, r in calls:
        h = sqp(ctx, host, z, flt.options, row_scale, curved=curved)
        assert (h.iterations, h.converged, h.reason) == (r.iterations, r.converged, r.reason)
        np.testing.assert_allclose(h.z / ctx.D, r.z / ctx.D, rtol=0, atol=1e-11)
    monkeypatch.setattr(ev, "sqp_entry", lambda ctx: None)
    for ctx, z, row_scale, curved, r in calls:
        p = sqp(ctx, ev, z, flt.options, row_scale, curved=curved)
        np.testing.assert_array_equal(p.z, r.z)
        assert (p.iterations, p.converged, p.reason) == (r.iterations, r.converged, r.reason)


_OBSTACLE = dtcbf.Barrier(lambda x: (x[0] - 1.0) ** 2 + (x[1] - 0.2) ** 2 - 0.25, name="obs")
_UNICYCLE = unicycle_system()  # one structure for every example: compiled once


@settings(max_examples=80)  # each example solves three filters (about 10 ms each)
@given(
    px=st.floats(-1.0, 0.4), py=st.floats(-1.0, 1.0), th=st.floats(-math.pi, math.pi),
    v=st.floats(0.0, 2.0), u1=st.floats(-5.0, 5.0), u2=st.floats(-5.0, 5.0),
    g1=st.floats(0.05, 0.95), g2=st.floats(0.05, 0.95), bound=st.floats(0.2, 4.0),
)  # fmt: skip
def test_sqp_verdicts_equal_whatever_entry_reads_the_rows(px, py, th, v, u1, u2, g1, g2, bound):
    """Random states, nominal inputs, gains and bounds of one structure (curved rows): with
    the first pass, the same result as the SQP alone on the rows kernel's C entry, bit for
    bit; and that the same as the SQP on the Python rows entry (the entry never made)."""
    x, un = np.array([px, py, th, v]), np.array([u1, u2])
    out = []
    for mode in ("first pass", "rows kernel's entry", "Python rows entry"):
        flt = dtcbf.SafetyFilter(
            _UNICYCLE, [dtcbf.HighOrderCBF(_OBSTACLE, gammas=(g1, g2))],
            u_min=[-bound, -bound], u_max=[bound, bound], engine="compiled",
        )  # fmt: skip
        if mode == "Python rows entry":
            _without_the_entry(flt)
        flt.prepare(x)
        flt.options = replace(flt.options, first_pass=mode == "first pass")
        r = flt.solve(x, un)
        out.append((r.u, r.feasible, r.status, r.policy, r.iterations, r.starts))
    assert flt._ev.entry is None  # the last filter read the rows through the Python entry
    # the first pass takes the Python path's decisions bit for bit, and the SQP is one
    # kernel whichever entry gives it the (same) rows
    np.testing.assert_array_equal(out[0][0], out[1][0])
    assert out[0][1:] == out[1][1:]
    np.testing.assert_array_equal(out[1][0], out[2][0])
    assert out[1][1:] == out[2][1:]


@pytest.mark.parametrize("engine", ["host", "compiled"])
def test_a_users_error_inside_the_sqp_is_raised_as_on_the_host(monkeypatch, engine):
    """An index past the state inside the SQP: the library's error naming the barrier, as the
    host raises it. On the host engine the Python rows entry keeps the exception and the SQP
    re-raises it; on the compiled engine the kernel's C entry returns a status, and the SQP
    repeats the start on the Python rows entry, which raises it."""
    import dtcbf.solvers.sqp as sqp_module

    def h(x):
        i = 0 if x[3] < 5.0 else 7  # index 7 of a 4-state vector past a speed of 5
        return (x[i] - 1.0) ** 2 + (x[1] - 0.2) ** 2 - 0.25

    flt = dtcbf.SafetyFilter(
        unicycle_system(), [dtcbf.HighOrderCBF(dtcbf.Barrier(h, name="bad"), gammas=(0.3, 0.3))],
        u_min=[-2.0, -20.0], u_max=[2.0, 20.0], engine=engine, check_relative_degree=False,
    )  # fmt: skip
    sqp, calls = _record_sqp(monkeypatch)
    x = np.array([0.0, 0.0, 0.0, 1.0])
    flt.options = replace(flt.options, first_pass=False)
    flt.prepare(x)
    assert flt.solve(x, np.array([0.0, 0.0])).feasible
    assert calls and (flt._ev.entry is not None) == (engine == "compiled")
    kernel, entries = sqp_module.sqp_kernel, []

    def spy(*args):
        entries.append(args[0])  # the rows entry's address
        return kernel(*args)

    monkeypatch.setattr(sqp_module, "sqp_kernel", spy)
    ctx, _, row_scale, _, _ = calls[-1]
    bad = replace(ctx, x=np.array([0.0, 0.0, 0.0, 4.99]))  # 5.99 one step on at u = (0, 20)
    with pytest.raises(dtcbf.DTCBFError, match="barrier 'bad' failed.*IndexError"):
        sqp(bad, flt._ev, np.array([0.0, 20.0]), flt.options, row_scale)
    assert len(set(entries)) == len(entries) == (2 if engine == "compiled" else 1)


def test_an_interrupt_inside_the_sqp_is_an_interrupt(monkeypatch):
    """A Ctrl-C while the Python rows entry runs a user's function (the host engine) comes out
    of the step as :class:`KeyboardInterrupt` (not a status, not a library error); and so
    does another exception raised after the command line's handler counted an interrupt."""
    import dtcbf.solvers.sqp as sqp_module
    from dtcbf import _interrupts

    failing = []  # what the barrier raises, once set

    def h(x):
        if failing:
            raise failing[0]
        return (x[0] - 1.0) ** 2 + (x[1] - 0.2) ** 2 - 0.25

    flt = dtcbf.SafetyFilter(
        unicycle_system(), [dtcbf.HighOrderCBF(dtcbf.Barrier(h, name="bad"), gammas=(0.3, 0.3))],
        u_min=[-2.0, -20.0], u_max=[2.0, 20.0], engine="host", check_relative_degree=False,
    )  # fmt: skip
    x, un = np.array([0.0, 0.0, 0.0, 1.0]), np.array([0.0, 0.0])
    assert flt.solve(x, un).feasible
    kernel = sqp_module.sqp_kernel

    def arm(*args):  # the barrier fails once the SQP has started (its probe done)
        failing.append(make())
        return kernel(*args)

    monkeypatch.setattr(sqp_module, "sqp_kernel", arm)
    make: type[BaseException] = KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        flt.solve(x, un)
    failing.clear()
    monkeypatch.setattr(_interrupts, "_INTERRUPTS", [0])

    class Counted(RuntimeError):
        def __init__(self) -> None:
            _interrupts.note_interrupt()  # the handler counted a Ctrl-C meanwhile
            super().__init__("cut short")

    make = Counted
    with pytest.raises(KeyboardInterrupt):
        flt.solve(x, un)
    failing.clear()
    monkeypatch.setattr(sqp_module, "sqp_kernel", kernel)
    assert flt.solve(x, un).feasible  # nothing left behind


@pytest.mark.parametrize("engine", ["host", "compiled"])
def test_the_sqp_runs_with_daqps_c_entry_off(monkeypatch, engine):
    """An unverified DAQP version (``native()`` off): the SQP kernel solves its QPs through
    the Python QP entry (``daqp.solve``), taking the same steps as through DAQP's C entry,
    bit for bit (one solver; the self-test checks the two agree exactly)."""
    from dtcbf.solvers import entries

    monkeypatch.setenv("DTCBF_ENGINE", engine)
    made = []
    real = entries.PythonEntries.daqp

    def daqp_entry(self):
        made.append(True)
        return real(self)

    runs = []
    for off in (False, True):
        if off:
            monkeypatch.setattr(daqp_native, "_STATE", [None])
            monkeypatch.setattr(entries.PythonEntries, "daqp", daqp_entry)
        case = CASES["unicycle"]()
        case.filter.prepare(case.x0)
        runs.append(_closed_loop(case.filter, case.system, case.x0, case.nominal, 60))
        assert (case.filter._ev.entry is None) == (off or engine == "host")
    assert made  # the SQP ran on the Python QP entry
    _same(*runs)


def test_the_first_step_does_the_one_time_work_and_the_later_steps_take_the_first_pass():
    """No step after the first pays for compilation: the first solve (or prepare()) makes the
    compiled paths after its own result, so from the second step on every step is offered to
    the first pass; prepare() does it without counting a step."""
    system = dtcbf.LinearSystem(np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.0], [0.1]]))
    make = lambda: dtcbf.SafetyFilter(  # noqa: E731
        system, [dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.3, 0.3))],
        u_min=[-1.0], u_max=[1.0], engine="compiled",
    )  # fmt: skip
    plain = make()
    assert plain.fast_path == "idle"
    first = plain.solve(np.zeros(2), np.ones(1), 0)
    assert plain.fast_path == "ready" and plain.paths == {"first-pass": 0, "python": 1}
    for k in range(1, 5):
        plain.solve(np.zeros(2), np.ones(1), k)
    assert plain.paths == {"first-pass": 4, "python": 1}
    asked = make()
    asked.prepare(np.zeros(2))
    assert asked.fast_path == "ready" and asked.paths == {"first-pass": 0, "python": 0}
    again = asked.solve(np.zeros(2), np.ones(1), 0)
    assert asked.paths["first-pass"] == 1
    np.testing.assert_array_equal(again.u, first.u)  # the same arithmetic on both paths
    host = dtcbf.SafetyFilter(
        system, [dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.3, 0.3))],
        u_min=[-1.0], u_max=[1.0], engine="host",
    )  # fmt: skip
    host.solve(np.zeros(2), np.ones(1), 0)
    assert host.fast_path == "unavailable"
