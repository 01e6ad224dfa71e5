"""Prioritised hard CBFs: when hard rows conflict, the least-violation policy keeps the higher
priorities and lets the lower ones give way (lexicographically), names the rows that gave way
(``result.gave_way``, ``Trajectory.gave_way``, the diagnosis), and stays invariant under a
scaling of a barrier; checked against the closed-form lexicographic optimum, on affine and on
nonlinear rows."""

from __future__ import annotations

import numpy as np
import pytest

import dtcbf
from dtcbf import AdaptiveCBF, Barrier, DiscreteSystem, HighOrderCBF, SafetyFilter, simulate

GAMMA = 0.5
X0 = np.array([0.5])
# x+ = x + u: psi1[lo] = u - 0.25 (needs u >= 0.25), psi1[hi] = -0.15 - u (needs u <= -0.15)
LINEAR = dtcbf.LinearSystem(np.eye(1), np.eye(1), name="integrator")
# x+ = x + u^3: the same limits on u^3, so u >= 0.25^(1/3), u <= -0.15^(1/3)
CUBIC = DiscreteSystem(lambda x, u, k: x + u**3, nx=1, nu=1, name="cubic integrator")


def _filter(system, lo=0, hi=0, scale_lo=1.0, scale_hi=1.0, **kw):
    a = HighOrderCBF(Barrier(lambda x: scale_lo * (x[0] - 1.0), name="lo"), gammas=(GAMMA,),
                     priority=lo)  # fmt: skip
    b = HighOrderCBF(Barrier(lambda x: scale_hi * (0.2 - x[0]), name="hi"), gammas=(GAMMA,),
                     priority=hi)  # fmt: skip
    return SafetyFilter(system, [a, b], u_min=[-1.0], u_max=[1.0], **kw)


def _exact(system, lo, hi):
    """The lexicographic least violation, in closed form: the higher row held exactly (the
    lower one gives way, here further than at the nominal u = 0)."""
    v = 0.25 if lo > hi else -0.15  # on v = u (linear) or v = u^3 (cubic)
    return v if system is LINEAR else np.cbrt(v)


@pytest.mark.parametrize("system", [LINEAR, CUBIC], ids=["affine", "nonlinear"])
@pytest.mark.parametrize(("lo", "hi"), [(1, 0), (0, 1), (0, -3), (-2, 5)])
def test_the_higher_priority_holds_and_the_lower_gives_way(system, lo, hi):
    flt = _filter(system, lo, hi)
    r = flt.solve(X0, np.zeros(1))
    assert not r.feasible and r.policy == "least-violation"
    kept, gave = ("psi1[lo]", "psi1[hi]") if lo > hi else ("psi1[hi]", "psi1[lo]")
    assert r.gave_way == (gave,)
    assert r.constraints[kept] >= -r.tol[flt.row_names.index(kept)]
    assert r.constraints[gave] < 0
    assert r.u[0] == pytest.approx(_exact(system, lo, hi), abs=1e-6)
    assert f"gave way: {gave} (priority {min(lo, hi)})" in r.diagnosis
    assert f"held: {kept} (priority {max(lo, hi)})" in r.diagnosis


def test_one_priority_makes_no_row_worse_than_the_nominal():
    # u = 0 violates both rows; moving u either way worsens one of them, so with one
    # priority the nominal is the least violation, and both rows gave way
    r = _filter(LINEAR).solve(X0, np.zeros(1))
    assert r.u[0] == pytest.approx(0.0, abs=1e-6)
    assert set(r.gave_way) == {"psi1[lo]", "psi1[hi]"}
    assert "By priority" not in r.diagnosis  # one level: nothing to say about priorities
    # from u_nom = 0.05 (the point of equal shortfall) nothing can be improved either
    r = _filter(LINEAR).solve(X0, np.full(1, 0.05))
    assert r.u[0] == pytest.approx(0.05, abs=1e-6)


@pytest.mark.parametrize("scale", [1e-6, 1e6])
@pytest.mark.parametrize(("lo", "hi"), [(0, 0), (1, 0), (0, 1)])
def test_scaling_a_barrier_does_not_change_which_gives_way(scale, lo, hi):
    base = _filter(LINEAR, lo, hi).solve(X0, np.zeros(1))
    scaled = _filter(LINEAR, lo, hi, scale_lo=scale).solve(X0, np.zeros(1))
    assert scaled.gave_way == base.gave_way
    assert scaled.u[0] == pytest.approx(base.u[0], abs=1e-7)


def test_a_feasible_step_gives_way_nowhere():
    ok = SafetyFilter(LINEAR, [HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.5,), priority=2)])
    r = ok.solve(np.array([0.0]), np.zeros(1))
    assert r.feasible and r.gave_way == ()


def test_the_trajectory_records_what_gave_way_and_keeps_it(tmp_path):
    flt = _filter(LINEAR, 1, 0)
    tr = simulate(LINEAR, flt, X0, steps=3, nominal=lambda k, x: np.zeros(1))
    assert (~tr.feasible).all()
    assert list(tr.gave_way) == ["psi1[hi]"] * 3
    back = dtcbf.Trajectory.load(tr.save(tmp_path / "run.npz"))
    assert list(back.gave_way) == list(tr.gave_way)
    free = simulate(LINEAR, None, X0, steps=2, nominal=lambda k, x: np.zeros(1))
    assert list(free.gave_way) == ["", ""]


def test_an_adaptive_cbf_takes_a_priority():
    keep = AdaptiveCBF(Barrier(lambda x: x[0] - 1.0, name="lo"), 1, priority=1)
    give = HighOrderCBF(Barrier(lambda x: 0.2 - x[0], name="hi"), gammas=(GAMMA,))
    flt = SafetyFilter(LINEAR, [keep, give], u_min=[-1.0], u_max=[1.0])
    r = flt.solve(X0, np.zeros(1))
    assert not r.feasible and "psi1[hi]" in r.gave_way
    assert all(not n.startswith("psi1[lo]") for n in r.gave_way)


@pytest.mark.parametrize("bad", [1.5, True, "high", None, np.array([1])])
def test_a_priority_is_an_integer(bad):
    with pytest.raises(dtcbf.ValidationError, match="priority = .* must be an integer"):
        HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.5,), priority=bad)
    with pytest.raises(dtcbf.ValidationError, match="priority = .* must be an integer"):
        AdaptiveCBF(dtcbf.upper_limit(0, 1.0), 1, priority=bad)


def test_a_soft_cbf_has_no_priority():
    with pytest.raises(dtcbf.ValidationError, match="not both"):
        HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.5,), soft=10.0, priority=1)
    HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.5,), soft=10.0, priority=np.int64(0))
