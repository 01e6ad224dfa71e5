"""Inputs a box does not confine (issue 22, item 3): their scale read off the rows when no
``input_scale`` is given (:mod:`dtcbf.filter.scaling`), and the search's starts far along them
(:func:`dtcbf.filter.search.far_candidates`), with a feasible start kept when SQP walks off it.

The rows are written out by hand and checked here independently of the library. Each plant
keeps its numbers in constant states (``x = (p, s)``), so that its functions compile once on the
compiled engine for every scale tried.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import dtcbf

EPS = np.finfo(float).eps
TOL = dtcbf.FilterOptions().tol
GAMMA, DT = 0.5, 0.1


def _saturating_step(x, u, k):
    """``p+ = p + dt tanh(u / s)``: an input whose real scale is ``s`` (the state's tail)."""
    return np.array([x[0] + DT * np.tanh(u[0] / x[1]), x[1]])


def _bent_step(x, u, k):
    """``p+ = p + dt (19 - (u / s - 2)^2)``: the row falls towards ``u = 2 s`` and rises past
    it, so the gradient at ``u = 0`` points away from the inputs that satisfy it."""
    return np.array([x[0] + DT * (19.0 - (u[0] / x[1] - 2.0) ** 2), x[1]])


def _limit(x):
    return 1.0 - x[0]


def _filter(step, bounds: str, s: float, **kw) -> dtcbf.SafetyFilter:
    system = dtcbf.DiscreteSystem(step, nx=2, nu=1, name=step.__name__)
    cbf = dtcbf.HighOrderCBF(dtcbf.Barrier(_limit, name="h"), gammas=(GAMMA,))
    lo = {"none": -np.inf, "lower": -0.5 * s, "upper": -np.inf}[bounds]
    hi = {"none": np.inf, "lower": np.inf, "upper": 1e3 * s}[bounds]
    return dtcbf.SafetyFilter(system, [cbf], u_min=[lo], u_max=[hi], **kw)


def _psi_saturating(p: float, u: float, s: float) -> float:
    return (1.0 - p - DT * math.tanh(u / s)) - (1.0 - GAMMA) * (1.0 - p)


SCALES = (1e-8, 1e-4, 1.0, 1e4, 1e8)


@pytest.mark.parametrize("bounds", ["none", "lower", "upper"])
@pytest.mark.parametrize("s", SCALES)
def test_an_unboxed_inputs_scale_is_read_off_its_rows(s, bounds):
    """tanh(u / s) is its tangent up to a move of about s / 10: the scale read is within a
    decade or two below s, whatever s, for an unbounded and for a one-sided input."""
    flt = _filter(_saturating_step, bounds, s)
    assert flt.scaling[0] == 1.0  # nothing read before the first step
    p = 0.9
    flt.solve([p, s], [2.0 * s])
    assert s / 1e3 <= flt.scaling[0] <= s, (s, flt.scaling)


@pytest.mark.parametrize("bounds", ["none", "lower", "upper"])
@pytest.mark.parametrize("s", SCALES)
def test_a_saturating_input_of_any_scale_is_solved_on_the_safe_side(s, bounds):
    """psi = 0.05 - 0.1 tanh(u / s) at p = 0.9, nominal 2 s: the answer is the boundary
    u = atanh(0.5) s, reported feasible with psi >= 0 up to rounding (with the scale fixed
    at 1, s = 1e-8 returned psi ~ -5e-4 inside a tolerance 1e6 times too wide)."""
    p = 0.9
    r = _filter(_saturating_step, bounds, s).solve([p, s], [2.0 * s])
    assert r.feasible, r.diagnosis
    u = float(r.u[0])
    psi = _psi_saturating(p, u, s)
    assert psi >= -64 * EPS, (s, u, psi)
    assert u == pytest.approx(math.atanh(0.5) * s, rel=1e-5)


def test_a_given_input_scale_is_kept():
    flt = _filter(_saturating_step, "none", 1e-8, input_scale=[2.5])
    flt.solve([0.9, 1e-8], [2e-8])
    assert flt.scaling[0] == 2.5


def test_the_scale_is_read_once_and_kept():
    """A later state where the rows look different does not change the scale."""
    flt = _filter(_saturating_step, "none", 1e-4)
    flt.solve([0.9, 1e-4], [2e-4])
    D = flt.scaling.copy()
    flt.solve([0.9, 1e-4], [5.0])  # far out in the saturation
    assert np.array_equal(flt.scaling, D)


@pytest.mark.parametrize("s", (1e-6, 1.0, 1e6))
def test_a_row_that_rises_past_a_fold_is_found_far_on_the_other_side(s):
    """psi = 0.5 - 0.1 (19 - (u / s - 2)^2) at p = 0, u >= -0.5 s, nominal 0: violated at
    the nominal and at the bound, its gradient pointing to the bound; it holds only for
    u >= (2 + sqrt(14)) s, beyond the random starts' reach (the search used to end in "no
    feasible input found"). The far starts against the gradient reach it."""
    r = _filter(_bent_step, "lower", s).solve([0.0, s], [0.0])
    assert r.feasible, r.diagnosis
    u = float(r.u[0]) / s
    psi = 0.5 - DT * (19.0 - (u - 2.0) ** 2)
    assert psi >= -1e-12, (u, psi)
    assert u == pytest.approx(2.0 + math.sqrt(14.0), rel=1e-6)


def test_prepare_reads_the_scale():
    flt = _filter(_saturating_step, "lower", 1e-6)
    flt.prepare([0.9, 1e-6])
    assert 1e-9 <= flt.scaling[0] <= 1e-6, flt.scaling


@pytest.mark.parametrize("s", (1e-8, 1e8))
def test_reading_the_scale_keeps_the_compiled_engine(s):
    """The compiled engine compares its first batch of rows with the host's once; the scale
    is read at moves up to 1e12, where the two round differently (NumPy's tanh against the C
    library's): the probe comes first, so that comparison is made at the step's own points
    and the filter stays on its engine, without a warning."""
    import warnings

    flt = _filter(_saturating_step, "none", s)
    engine = flt.engine
    with warnings.catch_warnings():
        warnings.simplefilter("error", dtcbf.EngineWarning)
        flt.solve([0.9, s], [2.0 * s])
        flt.solve([0.5, s], [-3.0 * s])
    assert flt.engine == engine


def test_a_clfs_squared_norm_is_the_same_bits_on_both_engines(rng):
    """The rate ``c3 ||x||^2`` is summed entry by entry on the host, in the compiled engine's
    order (a BLAS dot summed it in another, so the CLF rows differed in their last bits and
    the search could take another path on the other engine)."""
    nx = 40
    system = dtcbf.LinearSystem(np.eye(nx), np.eye(nx)[:, :1])
    clf = dtcbf.CLF(lambda x: x[0] * x[0] + x[1] * x[1], c3=0.37, rate="norm")
    filters = [dtcbf.SafetyFilter(system, [], clf=clf, engine=e) for e in ("host", "compiled")]
    for _ in range(20):
        x = rng.standard_normal(nx) * 10.0 ** rng.uniform(-3, 3, nx)
        g = [f.rows_at(x, np.array([0.3, 0.0])) for f in filters]
        assert np.array_equal(g[0], g[1]), (x, g)
