"""Batched closed loops (dtcbf.simulate_batch) against the same scenarios run one at a time:
the same verdicts at every step, the same inputs and states to 1e-9 relative, whichever way a
step was decided (the compiled first pass or a filter's Python path); scenarios that cannot be
batched run alone with identical results; bad arguments fail before any step."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import dtcbf
from dtcbf import (
    AdaptiveCBF,
    HighOrderCBF,
    LinearSystem,
    SafetyFilter,
    ShapeError,
    ValidationError,
    half_space,
    simulate,
    simulate_batch,
)
from dtcbf.experiments import hocbf
from dtcbf.experiments.arm import PDNominal

BOTH_ENGINES = False  # the batch is the compiled engine's; host filters are tested as such


def _same_runs(batched, single, rel=1e-9):
    """The verdicts equal at every step; u and x equal to ``rel`` of their own size."""
    assert batched.steps == single.steps
    np.testing.assert_array_equal(batched.feasible, single.feasible)
    np.testing.assert_array_equal(batched.status, single.status)
    np.testing.assert_array_equal(batched.policy, single.policy)
    u_scale = max(float(np.abs(single.u).max(initial=0.0)), 1e-300)
    x_scale = max(float(np.abs(single.x).max(initial=0.0)), 1e-300)
    assert float(np.abs(batched.u - single.u).max(initial=0.0)) <= rel * u_scale
    assert float(np.abs(batched.x - single.x).max(initial=0.0)) <= rel * x_scale
    np.testing.assert_allclose(batched.u_nom, single.u_nom, rtol=rel, atol=rel * u_scale)
    for name, row in single.constraints.items():
        scale = max(float(np.abs(row).max(initial=0.0)), 1e-300)
        assert float(np.abs(batched.constraints[name] - row).max(initial=0.0)) <= 1e-6 * scale
    for name, h in single.barriers.items():
        np.testing.assert_allclose(batched.barriers[name], h, rtol=rel, atol=rel * x_scale)


def _arm_specs(gammas_h1, steps):
    out = []
    for g in gammas_h1:
        gammas = dict(hocbf.Config().gammas, h1=tuple(g))
        cfg = hocbf.Config(gammas=gammas)
        cfg = hocbf.Config(arm=type(cfg.arm)(**{**cfg.arm.__dict__, "steps": steps}), gammas=gammas)
        out.append(hocbf.run_specs(cfg)[0])
    return out


def test_the_arm_batched_is_the_arm_one_at_a_time():
    """Sec. V-D's filter at gains that make some steps infeasible (decided on the Python path)
    and others that keep every step feasible (decided by the compiled first pass)."""
    gains = [(0.9, 0.1), (0.3, 0.9), (0.7, 0.6), (1.0, 1.0), (0.2, 0.2)]
    steps = 900
    specs = _arm_specs(gains, steps)
    runs = simulate_batch(
        [s.filter for s in specs], [s.x0 for s in specs], steps=steps,
        nominal=[s.nominal for s in specs],
    )  # fmt: skip
    assert all(r.meta["batched"] for r in runs)
    assert [r.meta["scenario"] for r in runs] == list(range(len(gains)))
    infeasible = [int((~r.feasible).sum()) for r in runs]
    assert infeasible[0] == 0 and sum(infeasible) > 0, infeasible  # both kinds of step seen
    for spec, batched in zip(_arm_specs(gains, steps), runs):
        single = simulate(spec.system, spec.filter, spec.x0, steps=steps, nominal=spec.nominal)
        _same_runs(batched, single)


def test_the_stacked_pd_nominal_is_each_nominal():
    rng = np.random.default_rng(3)
    noms = [PDNominal(rng.uniform(1, 9, 3), rng.uniform(0, 2, 3), 0.01) for _ in range(4)]
    X = rng.normal(size=(4, 6))
    U = PDNominal.stack(noms)(17, X)
    for s, n in enumerate(noms):
        np.testing.assert_array_equal(U[s], n(17, X[s]))
    assert PDNominal.stack([PDNominal(1, 1, 0.01), PDNominal(1, 1, 0.02)]) is None


def _lti_filter(A, B, normal, offset, gammas, bound):
    system = LinearSystem(A, B, dt=0.1)
    cbf = HighOrderCBF(half_space(normal, offset), gammas=gammas)
    nu = B.shape[1]
    return SafetyFilter(system, [cbf], u_min=[-bound] * nu, u_max=[bound] * nu, engine="compiled")


@given(
    seed=st.integers(0, 2**32 - 1),
    S=st.integers(1, 5),
    bound=st.sampled_from([0.05, 0.5, 5.0, 500.0]),
    scale=st.sampled_from([1e-3, 1.0, 1e3]),
)
def test_random_lti_scenarios_batched_are_the_scenarios_alone(seed, S, bound, scale):
    """Random double integrators with random gains, bounds and barrier scales (the barrier
    multiplied by a constant must not change a verdict, batched or not)."""
    rng = np.random.default_rng(seed)
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.0], [0.1]])
    filters, x0, gamma1 = [], [], []
    for _ in range(S):
        g = (float(rng.uniform(0.05, 1.0)), float(rng.uniform(0.05, 1.0)))
        filters.append(_lti_filter(A, B, [scale, 0.0], scale * 1.0, g, bound))
        x0.append([float(rng.uniform(-1.0, 0.9)), float(rng.uniform(-1, 1))])
        gamma1.append(g[0])

    def nominal(k, x):
        return np.array([4.0 * (1.5 - x[0]) - 2.0 * x[1]])

    runs = simulate_batch(filters, x0, steps=60, nominal=nominal)
    for f, x, g1, batched in zip(filters, x0, gamma1, runs):
        assert batched.meta["batched"]
        single = simulate(f.system, f, x, steps=60, nominal=nominal)
        _same_runs(batched, single)
        # forward invariance (the theorem): every step feasible from a start inside both sets
        # of the chain (h >= 0 and psi_1 >= 0; h(x_1) does not depend on u_0) keeps h >= 0
        h = batched.barriers["h"]
        h1 = scale * (1.0 - f.system.step(np.asarray(x), np.zeros(1), 0)[0])
        psi1 = h1 - h[0] + g1 * h[0]
        if batched.feasible.all() and h[0] >= 0 and psi1 >= 0:
            assert h.min() >= -1e-9 * scale


def test_scenarios_that_cannot_be_batched_run_alone():
    """A host-engine filter and an adaptive (stateful) one beside a batchable one: the first
    two run through simulate, the results are exactly a single run's."""
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.0], [0.1]])
    batchable = _lti_filter(A, B, [1.0, 0.0], 1.0, (0.5, 0.5), 1.0)
    system = LinearSystem(A, B, dt=0.1)
    host = SafetyFilter(
        system, [HighOrderCBF(half_space([1.0, 0.0], 1.0), gammas=(0.5, 0.5))],
        u_min=[-1.0], u_max=[1.0], engine="host",
    )  # fmt: skip
    adaptive = SafetyFilter(
        system, [AdaptiveCBF(half_space([1.0, 0.0], 1.0), 2)],
        u_min=[-1.0], u_max=[1.0], engine="compiled",
    )  # fmt: skip

    def nominal(k, x):
        return np.array([4.0 * (1.5 - x[0]) - 2.0 * x[1]])

    x0 = np.zeros((3, 2))
    runs = simulate_batch([batchable, host, adaptive], x0, steps=40, nominal=nominal)
    assert [r.meta["batched"] for r in runs] == [True, False, False]
    for f, r in zip([host, adaptive], runs[1:]):
        single = simulate(f.system, f, np.zeros(2), steps=40, nominal=nominal)
        np.testing.assert_array_equal(r.u, single.u)
        np.testing.assert_array_equal(r.feasible, single.feasible)


def test_an_error_of_a_step_carries_every_partial_run():
    """The "raise" policy at scenario 1's first infeasible step (k = 110 at these gains)."""
    specs = _arm_specs([(0.9, 0.1), (1.0, 1.0)], 300)
    f = specs[1].filter
    strict = SafetyFilter(f.system, f.blocks, u_min=f.u_min, u_max=f.u_max, infeasible="raise")
    with pytest.raises(dtcbf.InfeasibleError) as info:
        simulate_batch(
            [specs[0].filter, strict], [s.x0 for s in specs], steps=300,
            nominal=[s.nominal for s in specs],
        )  # fmt: skip
    runs = info.value.trajectories  # type: ignore[attr-defined]
    assert len(runs) == 2 and all(r.partial for r in runs)
    assert runs[0].steps == runs[1].steps == 110
    assert runs[0].feasible.all() and runs[1].feasible.all()


def test_an_interrupt_keeps_every_partial_run():
    specs = _arm_specs([(0.9, 0.1), (0.5, 0.5)], 300)

    class Interrupting(PDNominal):
        def __call__(self, k, x):
            if k == 120:
                raise KeyboardInterrupt
            return super().__call__(k, x)

    noms = [Interrupting(s.nominal.kp, s.nominal.kd, s.nominal.T) for s in specs]
    with pytest.raises(dtcbf.BatchInterrupted) as info:
        simulate_batch([s.filter for s in specs], [s.x0 for s in specs], steps=300, nominal=noms)
    runs = info.value.trajectories
    assert [r.steps for r in runs] == [120, 120] and all(r.partial for r in runs)
    assert np.isfinite(runs[0].x).all()


@pytest.mark.parametrize(
    ("call", "error", "match"),
    [
        (lambda f, x, n: simulate_batch([], x, steps=5, nominal=n), ValidationError, "empty"),
        (lambda f, x, n: simulate_batch(f[0], x, steps=5, nominal=n), ValidationError, "sequence"),
        (lambda f, x, n: simulate_batch([f[0], f[0]], x, steps=5, nominal=n), ValidationError,
         "more than once"),
        (lambda f, x, n: simulate_batch(f, x[:1], steps=5, nominal=n), ShapeError, r"\(2, 2\)"),
        (lambda f, x, n: simulate_batch(f, [[0, 0], [np.nan, 0]], steps=5, nominal=n),
         ValidationError, r"x0\[1\]"),
        (lambda f, x, n: simulate_batch(f, x, steps=-1, nominal=n), ValidationError, "steps"),
        (lambda f, x, n: simulate_batch(f, x, steps=5, nominal=[n]), ValidationError,
         "sequence of 2"),
        (lambda f, x, n: simulate_batch([f[0], "flt"], x, steps=5, nominal=n), ValidationError,
         r"filters\[1\]"),
    ],
)  # fmt: skip
def test_bad_arguments_are_named(call, error, match):
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.0], [0.1]])
    f = [_lti_filter(A, B, [1.0, 0.0], 1.0, (0.5, 0.5), 1.0) for _ in range(2)]

    def nominal(k, x):
        return np.zeros(1)

    with pytest.raises(error, match=match):
        call(f, np.zeros((2, 2)), nominal)


def test_a_failing_nominal_is_the_librarys_error():
    """Nominals called one by one are checked as simulate checks them (the error names the
    nominal, the user's exception is its cause)."""
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.0], [0.1]])
    f = [_lti_filter(A, B, [1.0, 0.0], 1.0, (0.5, 0.5), 1.0) for _ in range(2)]

    def broken(k, x):
        raise ZeroDivisionError("no")

    with pytest.raises(ValidationError, match=r"^nominal failed at k=0") as info:
        simulate_batch(f, np.zeros((2, 2)), steps=3, nominal=broken)
    assert isinstance(info.value.__cause__, ZeroDivisionError)
    with pytest.raises(ShapeError, match=r"nominal returned shape \(2,\) at k=0"):
        simulate_batch(f, np.zeros((2, 2)), steps=3, nominal=lambda k, x: np.zeros(2))
