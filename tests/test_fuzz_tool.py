"""Smoke test of the adversarial verdict fuzzer ``benchmarks/fuzz_verdicts.py`` (issue 22): a
short run on both engines writes its JSON with every count, worst-case list and timing, and a
problem is rebuilt identically from its seed and index (the reproductions depend on it)."""

from __future__ import annotations

import json

import numpy as np
import pytest

# the fixture ``fuzz`` (conftest.py): the tool as a module


def test_a_short_run_writes_every_key(fuzz, tmp_path):
    out = tmp_path / "fuzz.json"
    assert fuzz.main(["--steps", "60", "--seed", "3", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    keys = {
        "steps", "code", "definitions", "problems", "verdicts", "feasible", "infeasible",
        "no_feasible_found", "disagreements", "library_errors", "foreign_exceptions", "worst",
        "timing",
    }  # fmt: skip
    assert keys <= data.keys()
    assert data["steps"] == 60
    assert set(data["verdicts"]) == {"compiled", "host"}
    # every step was solved on both engines and compared
    assert data["disagreements"]["steps_compared"] == 60
    for engine in ("compiled", "host"):
        assert sum(data["verdicts"][engine].values()) == 60
    assert data["feasible"]["verdicts_checked"] > 0
    assert data["feasible"]["evaluator_mismatch"] == 0  # the longdouble rows match the library's
    assert data["timing"]["per_step_ms"] > 0


def test_the_engines_agree_exactly_when_their_arithmetic_does(fuzz, tmp_path):
    """With the problems' tanh from the C library on both engines (``--libm-tanh``: NumPy's
    SIMD tanh rounds differently from the libm tanh Numba calls), every step has the same
    status, QP count, starts and u on both: each algorithm exists once, and the engines'
    differences in the default runs are the user functions' rounding, not the library's."""
    out = tmp_path / "fuzz.json"
    assert fuzz.main(["--steps", "80", "--seed", "404", "--libm-tanh", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["libm_tanh"] is True
    dis = data["disagreements"]
    assert dis["steps_compared"] == 80
    assert set(dis) == {"steps_compared", "max_du_scaled"}, dis  # no kind of difference counted
    assert dis["max_du_scaled"] == 0.0


def test_a_problem_is_rebuilt_from_its_seed_and_index(fuzz):
    a, b = fuzz.build_problem(7, 11), fuzz.build_problem(7, 11)
    assert a.family == b.family and a.features == b.features
    np.testing.assert_array_equal(a.x0, b.x0)  # bit for bit: the cases' x and u_nom replay
    np.testing.assert_array_equal(a.u_nom, b.u_nom)
    assert fuzz.build_problem(7, 12).x0.tobytes() != a.x0.tobytes()


def test_the_independent_rows_see_a_violation(fuzz):
    """The longdouble rows are not the library's: a psi chain written out by hand agrees."""
    p = next(q for q in (fuzz.build_problem(5, i) for i in range(40))
             if q.blocks[0]["type"] == "cbf" and len(q.blocks) == 1)  # fmt: skip
    rows = fuzz.Rows(p)
    s = p.blocks[0]
    z = np.clip(p.u_nom[0], p.lo, p.hi)[None]
    g = rows(p.x0, 0, (None,), z, float)[0][0, 0]
    xs = [p.x0]
    for t in range(len(s["gammas"])):
        xs.append(p.step(xs[-1], z[0], t))
    h = s["h"]
    hs = [h(xi, i) if h.__code__.co_argcount == 2 else h(xi) for i, xi in enumerate(xs)]
    for gam in s["gammas"]:  # psi_j(x_i) = psi_(j-1)(x_(i+1)) - (1 - gamma_j) psi_(j-1)(x_i)
        hs = [hs[i + 1] - (1 - gam) * hs[i] for i in range(len(hs) - 1)]
    assert g == pytest.approx(hs[0], rel=1e-9, abs=1e-12 * max(abs(v) for v in hs))
