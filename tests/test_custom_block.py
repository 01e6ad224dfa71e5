"""A block type written in one place: two new blocks defined here only (a high-order CBF on the
product of two barriers; a rate limit |u_k - u_(k-1)| <= r that keeps u_(k-1) in its
auxiliary state), each a description of its rows (emit_rows) that both engines evaluate. On
a closed loop the compiled and the host engine give the same verdicts and inputs."""

from __future__ import annotations

import warnings
from types import SimpleNamespace

import numpy as np
import pytest

import dtcbf
from dtcbf.constraints.blocks import ConstraintBlock

BOTH_ENGINES = False  # each test here runs both engines itself

T = 0.1


class ProductCBF(ConstraintBlock):
    """A high-order CBF on ``h = h1 h2`` (eq. (16) on the product): the interval
    ``lo <= x_0 <= hi`` as one constraint from its two limits."""

    def __init__(self, h1: dtcbf.Barrier, h2: dtcbf.Barrier, gammas, name: str = "prod"):
        self.h1, self.h2, self.name = h1, h2, name
        self.alphas = tuple(dtcbf.Linear(g) for g in gammas)

    @property
    def horizon(self) -> int:
        return len(self.alphas)

    @property
    def row_names(self) -> list[str]:
        return [f"psi{self.horizon}[{self.name}]"]

    def emit_rows(self, em) -> None:
        n = self.horizon + 1
        h = em.barrier(self.h1, n) * em.barrier(self.h2, n)
        em.row(em.chain(h, self.alphas)[0])

    def report(self, xs, aux, k=0):
        return {self.name: float(self.h1(xs[0, 0]) * self.h2(xs[0, 0]))}


class RateLimit(ConstraintBlock):
    """``|u_j(k) - u_j(k-1)| <= rate`` for every input, ``u(k-1)`` held in the auxiliary
    state. The filter hands ``next_aux`` the block's extras only, so the block mirrors ``u``
    in one extra per input (two rows hold it equal to ``u``) and keeps that."""

    def __init__(self, nu: int, rate: float, u0, name: str = "rate"):
        self.nu, self.rate, self.u0, self.name = nu, rate, np.asarray(u0, dtype=float), name

    @property
    def horizon(self) -> int:
        return 0  # reads no prediction

    @property
    def row_names(self) -> list[str]:
        out = []
        for j in range(self.nu):
            out += [f"du{j + 1}_max[{self.name}]", f"du{j + 1}_min[{self.name}]"]
        return out + [f"mirror{j + 1}_{s}[{self.name}]" for j in range(self.nu) for s in "+-"]

    @property
    def soft_rows(self) -> list[bool]:
        return [True] * (2 * self.nu) + [False] * (2 * self.nu)  # the mirror never gives way

    @property
    def n_extra(self) -> int:
        return self.nu

    @property
    def extra_names(self) -> list[str]:
        return [f"w{j + 1}[{self.name}]" for j in range(self.nu)]

    def extra_spec(self) -> dict[str, np.ndarray]:
        n = self.nu
        return {
            "lower": np.full(n, -np.inf), "upper": np.full(n, np.inf),
            "weight": np.full(n, 1e-6), "target": np.zeros(n), "scale": np.ones(n),
        }  # fmt: skip

    def emit_rows(self, em) -> None:
        rate = em.const(self.rate)
        for j in range(self.nu):
            du = em.let(em.u(j) - em.aux(j))
            em.row(rate - du)
            em.row(rate + du)
        for j in range(self.nu):
            em.row(em.extra(j) - em.u(j))
            em.row(em.u(j) - em.extra(j))

    def initial_aux(self) -> np.ndarray:
        return self.u0.copy()

    def check_aux(self, aux, label="aux"):
        return np.asarray(aux, dtype=float).reshape(self.nu)

    def next_aux(self, aux, extras) -> np.ndarray:
        return np.array(extras, dtype=float)  # the mirror of the applied input

    def report(self, xs, aux, k=0):
        return {f"u{j + 1}_prev[{self.name}]": float(aux[j]) for j in range(self.nu)}


def _system() -> dtcbf.LinearSystem:
    A = np.array([[1.0, T], [0.0, 1.0]])
    B = np.array([[0.0], [T]])  # Euler: the position has relative degree 2
    return dtcbf.LinearSystem(A, B, dt=T, name="double integrator")


def _blocks():
    interval = ProductCBF(
        dtcbf.lower_limit(0, -1.0, name="lo"), dtcbf.upper_limit(0, 1.0, name="hi"), (0.2, 0.2)
    )
    return [interval, RateLimit(1, 1.0, [0.0])]


def _nominal(k, x):
    return np.array([0.5 * (3.0 - x[0]) - x[1]])  # drives towards x = 3, outside


def _run(engine: str):
    with warnings.catch_warnings():
        warnings.simplefilter("error", dtcbf.EngineWarning)  # no fallback, on either engine
        flt = dtcbf.SafetyFilter(_system(), _blocks(), u_min=[-2.0], u_max=[2.0], engine=engine)
        assert flt.engine == engine
        tr = dtcbf.simulate(_system(), flt, np.array([0.0, 0.0]), steps=100, nominal=_nominal)
    assert flt.engine == engine, "the compiled run stayed compiled (its rows agreed)"
    return tr


@pytest.fixture(scope="module")
def runs():
    return {e: _run(e) for e in ("compiled", "host")}


def test_the_new_blocks_run_compiled_and_on_the_host_alike(runs):
    c, h = runs["compiled"], runs["host"]
    np.testing.assert_array_equal(c.feasible, h.feasible)
    np.testing.assert_array_equal(c.status, h.status)
    np.testing.assert_allclose(c.u, h.u, rtol=0, atol=1e-12, err_msg="one description, two engines")
    np.testing.assert_allclose(c.x, h.x, rtol=0, atol=1e-12)


def test_the_new_blocks_do_what_they_say(runs):
    tr = runs["host"]
    assert tr.feasible.all()
    x0 = tr.x[:, 0]
    assert x0.max() <= 1.0 + 1e-9 and x0.max() > 0.9, "held inside the interval, near its edge"
    du = np.abs(np.diff(np.concatenate([[0.0], tr.u[:, 0]])))
    assert du.max() <= 1.0 + 1e-7, "the rate limit holds from u_(-1) = 0 on"
    assert du[0] >= 1.0 - 1e-7, "and it is active: the nominal jumps by 1.5 at k = 0"
    assert np.abs(tr.u[:, 0] - tr.u_nom[:, 0]).max() > 0.1, "the filter acted"


def test_the_rows_are_the_same_description_on_both_engines():
    """The compiled kernel's rows against the host's evaluation of the same description,
    at random candidates (the rate limit reads u and its auxiliary state)."""
    from dtcbf.engines.compiled.codegen import compile_rows
    from dtcbf.engines.host import HostEvaluator

    system, blocks = _system(), _blocks()
    kernel = compile_rows(system, blocks)
    assert "out[b, 4]" in kernel.source and "aux[0]" in kernel.source
    host = HostEvaluator(system, blocks)
    rng = np.random.default_rng(11)
    Z = rng.normal(size=(7, host.nz))
    x = np.array([0.3, -0.2])
    aux = (None, np.array([0.25]))
    ctx = SimpleNamespace(x=x, k=3, aux=aux)  # what the rows read of a step's context
    g_host = host.rows(ctx, Z)
    g_kernel, _ = kernel(ctx, np.ascontiguousarray(Z), kernel.flat_aux(aux))
    np.testing.assert_allclose(g_kernel, g_host, rtol=1e-13, atol=1e-13)
    want = 1.0 - (Z[:, 0] - 0.25)
    np.testing.assert_allclose(g_host[:, 1], want, rtol=1e-15)


def test_a_block_with_only_numpy_rows_runs_on_the_host_and_is_not_compiled():
    class OwnRows(ConstraintBlock):
        name = "own"
        horizon = 1
        row_names = ["own"]

        def rows(self, xs, extras, aux, k=0):
            return (0.8 - xs[1, :, 1])[:, None]  # v_(k+1) <= 0.8

        def report(self, xs, aux, k=0):
            return {}

    system = _system()
    with pytest.raises(dtcbf.ValidationError, match=r"'own'.*implements rows itself"):
        dtcbf.SafetyFilter(system, [OwnRows()], engine="compiled").engine  # noqa: B018
    with pytest.warns(dtcbf.EngineWarning, match=r"block 'own' did not compile"):
        flt = dtcbf.SafetyFilter(system, [OwnRows()], engine="auto")
        assert flt.engine == "host"
    res = flt.solve(np.array([0.9, 0.5]), np.array([5.0]))
    assert res.feasible
    np.testing.assert_allclose(res.u, [3.0], rtol=1e-9, err_msg="v_(k+1) = 0.5 + T u = 0.8")


def test_a_description_writing_too_few_rows_is_named_on_both_engines():
    class Short(ProductCBF):
        @property
        def row_names(self) -> list[str]:
            return ["one", "two"]  # but emit_rows writes one row

    block = Short(dtcbf.lower_limit(0, -1.0), dtcbf.upper_limit(0, 1.0), (0.2, 0.2), name="short")
    x, un = np.array([0.0, 0.0]), np.array([0.0])
    with pytest.raises(
        dtcbf.ValidationError, match=r"'short'.*emit_rows wrote 1 rows but row_names"
    ):
        dtcbf.SafetyFilter(_system(), [block], engine="compiled").engine  # noqa: B018
    with pytest.raises(
        dtcbf.ValidationError, match=r"'short'.*emit_rows wrote 1 rows but row_names"
    ):
        dtcbf.SafetyFilter(_system(), [block], engine="host").solve(x, un)
