"""The search for nonlinear rows stops on a budget of QPs, not of time (issue 22, item 3).

A step's result -- ``u``, the verdict, the QPs, the starts, the diagnosis -- must not depend on
how fast the machine runs it: a "slow machine" is simulated by a user step function that
sleeps at every call (host engine), and compared with the same step without the sleep. The
wall clock (``FilterOptions.search_time``) is only a safety net, reported when it acts.
"""

from __future__ import annotations

import math
import re
import time

import numpy as np
import pytest
from numpy.testing import assert_array_equal

import dtcbf

# the engines are chosen per test: a sleeping step function only runs on the host engine
BOTH_ENGINES = False
ENGINE_NAMES = ("compiled", "host")


def _cubic_filter(sleep: float = 0.0, engine: str = "host", **options) -> dtcbf.SafetyFilter:
    """x+ = x + u^3 with h = x - 2 >= 0 and |u| <= 1: psi1 = u^3 - 1 <= 0, no feasible input,
    and the cubic's flat point at u = 0 stalls the starts: the search runs all 12 starts
    (64 QPs; test_filter.py's test_a_diagnosis_gives_one_number_per_quantity)."""

    def step(x, u, k):
        if sleep:
            time.sleep(sleep)
        return x + u**3

    system = dtcbf.DiscreteSystem(step, nx=1, nu=1, name="cubic")
    cbf = dtcbf.HighOrderCBF(dtcbf.lower_limit(0, 2.0, name="h"), gammas=(1.0,))
    return dtcbf.SafetyFilter(
        system, [cbf], u_min=[-1.0], u_max=[1.0], engine=engine,
        options=dtcbf.FilterOptions(**options),
    )  # fmt: skip


def _obstacle_filter(sleep: float = 0.0, engine: str = "host", **options) -> dtcbf.SafetyFilter:
    """x+ = x + u around the disc |x| >= 0.5; from x = (-1, 0) with nominal (1, 0) the clipped
    nominal lands on the disc's centre (a stationary start): a later start solves the step
    (test_verdict_regressions.py's test_the_result_says_what_the_search_used)."""

    def step(x, u, k):
        if sleep:
            time.sleep(sleep)
        return x + u

    system = dtcbf.DiscreteSystem(step, nx=2, nu=2)
    h = dtcbf.Barrier(lambda x: float(x @ x - 0.25), name="obst")
    return dtcbf.SafetyFilter(
        system, [dtcbf.HighOrderCBF(h, gammas=(0.5,))], u_min=[-1, -1], u_max=[1, 1],
        engine=engine, check_relative_degree=False, options=dtcbf.FilterOptions(**options),
    )  # fmt: skip


def _same_result(fast: dtcbf.FilterResult, slow: dtcbf.FilterResult) -> None:
    assert_array_equal(slow.z, fast.z, err_msg="the same arithmetic: the same input bit for bit")
    assert (slow.feasible, slow.status, slow.policy) == (fast.feasible, fast.status, fast.policy)
    assert (slow.iterations, slow.starts) == (fast.iterations, fast.starts)
    assert slow.search_budget_hit is fast.search_budget_hit is False
    assert slow.diagnosis == fast.diagnosis


@pytest.mark.parametrize(
    "make, x, u_nom, sleep",
    [
        # 82 step calls: 0.8 s asleep; the 0.25 s time budget cut this search after 5 starts
        (_cubic_filter, [0.0], [0.0], 0.01),
        # 22 step calls: 1.1 s asleep; the time budget cut it before its solving start
        (_obstacle_filter, [-1.0, 0.0], [1.0, 0.0], 0.05),
    ],
    ids=["no-feasible-after-12-starts", "solved-at-a-later-start"],
)
def test_a_slow_machine_gives_the_same_step(make, x, u_nom, sleep):
    """The same step with a step function that sleeps at every call (a machine tens of times
    slower) ends exactly as without the sleep: same z, verdict, QPs, starts and diagnosis."""
    fast_filter, slow_filter = make(), make(sleep=sleep)
    fast_filter.solve(x, u_nom)  # the one-time work of both filters outside the comparison
    slow_filter.solve(x, u_nom)
    fast = fast_filter.solve(x, u_nom)
    t0 = time.perf_counter()
    slow = slow_filter.solve(x, u_nom)
    asleep = time.perf_counter() - t0
    _same_result(fast, slow)
    assert fast.starts > 2, "a search of several starts (the case this test is about)"
    assert asleep > 0.5, f"the slow step took {asleep:.2f} s, not 'slow': twice the old budget"


def test_the_cubic_search_runs_every_start_within_the_default_budget():
    """At the defaults the starts (``max_starts = 12``), not the QP budget, end the search."""
    res = _cubic_filter().solve([0.0], [0.0])
    assert res.status is dtcbf.Status.NO_FEASIBLE_FOUND, res.message
    assert res.starts == 12 and not res.search_budget_hit
    assert "QP budget" not in res.diagnosis and "search time" not in res.diagnosis


@pytest.mark.parametrize("engine", ENGINE_NAMES)
def test_the_qp_budget_decides_where_the_search_stops(engine):
    """With ``search_qps = b`` no start begins once the starts so far used ``b`` QPs (the
    first always runs): the search ends after the fewest starts whose QPs ``N`` reach ``b``
    (the QPs one start earlier are ``< b``), and the result says so (``search_budget_hit``,
    "QP budget of b used up (N QPs in s starts"); a budget above what 11 starts use leaves the
    whole search (12 starts) as at the defaults."""
    full = _cubic_filter(engine=engine).solve([0.0], [0.0])
    qps_after: dict[int, int] = {}  # starts -> the search's QPs after them
    stops, whole = [], []
    for budget in range(1, 70):
        res = _cubic_filter(engine=engine, search_qps=budget).solve([0.0], [0.0])
        assert res.status is dtcbf.Status.NO_FEASIBLE_FOUND, res.message
        found = re.search(r"QP budget of (\d+) used up \((\d+) QPs in (\d+) starts", res.diagnosis)
        stops.append(res.starts)
        if not res.search_budget_hit:  # the starts ran out first: the whole search
            assert found is None and res.starts == full.starts == 12, res.diagnosis
            assert (res.iterations, res.diagnosis) == (full.iterations, full.diagnosis)
            whole.append(budget)
            continue
        assert found is not None, res.diagnosis
        assert int(found[1]) == budget and int(found[3]) == res.starts < 12
        n = int(found[2])
        assert n >= budget, "a start begun with the budget used up"
        assert qps_after.setdefault(res.starts, n) == n, "the same starts use the same QPs"
        if res.starts - 1 in qps_after:
            assert qps_after[res.starts - 1] < budget, "the search stopped with budget left"
    assert stops == sorted(stops), "a larger budget never runs fewer starts"
    assert len(qps_after) > 6, "the budget moved the stopping point over many starts"
    assert whole and min(whole) == max(qps_after.values()) + 1, (whole, qps_after)


def test_the_wall_clock_safety_net_is_reported_when_it_acts():
    """``search_time`` only guards against a runaway function; when it cuts the search (here
    a cap of 1e-12 s), the diagnosis says that the result depends on the machine's speed."""
    res = _cubic_filter(search_time=1e-12).solve([0.0], [0.0])
    assert res.starts == 1 and res.search_budget_hit
    assert "wall-clock safety net" in res.diagnosis, res.diagnosis
    assert "depends on the machine's speed" in res.diagnosis
    off = _cubic_filter(search_time=math.inf).solve([0.0], [0.0])
    assert off.starts == 12 and not off.search_budget_hit


def test_the_defaults_and_their_meaning():
    opts = dtcbf.FilterOptions()
    assert opts.search_qps == 2000 and opts.search_time == 10.0
    doc = dtcbf.FilterOptions.__doc__
    assert "search_qps" in doc and "safety net" in doc and "runaway" in doc


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "10", None, 10**10, np.float64(3.0)])
def test_a_bad_qp_budget_is_refused_by_name(bad):
    with pytest.raises(dtcbf.ValidationError) as info:
        dtcbf.FilterOptions(search_qps=bad)
    text = str(info.value)
    assert text.startswith(f"search_qps = {bad!r}; "), text
    assert "an integer in [1, 1000000000]" in text


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), -math.inf, "1", None])
def test_a_bad_wall_clock_cap_is_refused_by_name(bad):
    with pytest.raises(dtcbf.ValidationError, match="search_time"):
        dtcbf.FilterOptions(search_time=bad)


def test_a_qp_budget_from_numpy_is_a_plain_int():
    opts = dtcbf.FilterOptions(search_qps=np.int32(50), search_time=math.inf)
    assert type(opts.search_qps) is int and opts.search_qps == 50
    assert opts.search_time == math.inf
