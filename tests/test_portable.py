"""Filters, blocks and systems sent to other processes: the library's own parts pickle, a
filter arrives without its engine and compiles there, a user's lambda is named."""

from __future__ import annotations

import pickle
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

import dtcbf
from dtcbf.bench import CASES

BOTH_ENGINES = False  # each test picks its engine


def _solve_there(blob: bytes, x: np.ndarray, u_nom: np.ndarray):
    flt = pickle.loads(blob)
    r = flt.solve(x, u_nom)
    return r.z, r.feasible, flt.engine


@pytest.mark.parametrize("name", ["hocbf", "adaptive", "example1"])
def test_the_experiments_filters_pickle_and_solve_alike(name):
    """The paper's filters (manipulator, helpers, adaptive gains) pickle; the copy solves the
    same step to the bit, on the compiled engine, after its own compilation."""
    case = CASES[name]()
    x, un = case.x0, case.nominal(0, case.x0.copy())
    ref = case.filter.solve(x, un)
    copy = pickle.loads(pickle.dumps(case.filter))  # without its engine: built where it lands
    r = copy.solve(x, un)
    np.testing.assert_array_equal(r.z, ref.z)
    assert r.feasible == ref.feasible and copy.engine == case.filter.engine


def test_a_filter_solves_in_a_worker_process():
    case = CASES["example1"]()
    x, un = case.x0, case.nominal(0, case.x0.copy())
    ref = case.filter.solve(x, un)
    with ProcessPoolExecutor(max_workers=1) as pool:
        z, feasible, engine = pool.submit(_solve_there, pickle.dumps(case.filter), x, un).result()
    np.testing.assert_array_equal(z, ref.z)
    assert feasible and engine == "compiled"


@pytest.mark.parametrize(
    "barrier",
    [
        dtcbf.upper_limit(0, 1.0),
        dtcbf.lower_limit(1, -2.0),
        dtcbf.half_space([1.0, 2.0], 3.0),
        *dtcbf.box([-1.0, -1.0], [1.0, 1.0]),
    ],
    ids=lambda b: b.name,
)
def test_barrier_helpers_pickle_and_evaluate_alike(barrier, rng):
    X = rng.normal(size=(5, 2))
    copy = pickle.loads(pickle.dumps(barrier))
    np.testing.assert_array_equal(copy.batch(X), barrier.batch(X))
    assert copy(X[0]) == barrier(X[0])


def test_linear_class_k_pickles():
    alpha = dtcbf.Linear(0.3)
    assert pickle.loads(pickle.dumps(alpha)).fn(2.0) == alpha.fn(2.0) == 0.6


def test_a_users_lambda_is_named_with_its_path():
    system = dtcbf.LinearSystem(np.eye(2), np.eye(2))
    wall = dtcbf.Barrier(lambda x: 1.0 - x[0], name="wall")
    flt = dtcbf.SafetyFilter(system, [dtcbf.HighOrderCBF(wall, gammas=(0.5,))])
    with pytest.raises(dtcbf.ValidationError) as info:
        dtcbf.check_picklable(flt, "filter")
    text = str(info.value)
    assert text.startswith("filter.blocks[0].barrier.fn = test_a_users_lambda_is_named")
    assert "<lambda> (" in text
    assert "test_portable.py" in text and "def at module level" in text
    dtcbf.check_picklable(dtcbf.upper_limit(0, 1.0), "barrier")  # passes
