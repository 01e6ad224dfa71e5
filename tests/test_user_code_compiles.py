"""What users write compiles (issue 21, item 3): the parts of a filter reading closures,
globals, defaults and attributes of settings objects (a SimpleNamespace, dataclasses, a class
instance, a named tuple, nested attributes, arrays) run on the compiled engine -- no
EngineWarning -- with the host engine's rows and inputs; the NumPy functions common in barriers
compile; what cannot compile is named, with its fix, in the fallback's message."""

from __future__ import annotations

import math
import re
import warnings
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import NamedTuple

import numpy as np
import pytest
import scipy.special

import dtcbf
from dtcbf.engines.compiled.freeze import freeze, frozen_inputs

BOTH_ENGINES = False  # each test here builds a compiled and a host filter itself

T = 0.1
SYSTEM = dtcbf.LinearSystem(np.eye(2), T * np.eye(2))  # a single integrator in the plane
STATES = [np.array([0.2, -0.1]), np.array([1.0, 0.6]), np.array([-0.4, 0.9])]
U_NOM = np.array([1.0, 0.5])


@pytest.fixture(autouse=True)
def no_default(monkeypatch):
    monkeypatch.delenv("DTCBF_ENGINE", raising=False)


def _same_on_both(blocks, *, system=SYSTEM, clf=None, states=STATES, u_nom=U_NOM, rng=None):
    """The filter on the compiled engine (no warning of any kind) against the host's: the rows
    at random z and the solved inputs agree to rounding. Returns the compiled filter."""
    rng = np.random.default_rng(0) if rng is None else rng
    kw = dict(clf=clf, u_min=-2.0 * np.ones(system.nu), u_max=2.0 * np.ones(system.nu))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fast = dtcbf.SafetyFilter(system, blocks, engine="compiled", **kw)
        assert fast.engine == "compiled"
        solved = [fast.solve(x, u_nom, k) for k, x in enumerate(states)]
        assert fast.engine == "compiled"  # its first rows agreed with the host's
    host = dtcbf.SafetyFilter(system, blocks, engine="host", **kw)
    for k, (x, r) in enumerate(zip(states, solved)):
        z = rng.uniform(-2.0, 2.0, fast.nz)
        gh = host.rows_at(x, z, k)
        # reason: one computation in two engines, rounding apart
        np.testing.assert_allclose(fast.rows_at(x, z, k), gh, rtol=1e-12, atol=1e-12)
        h = host.solve(x, u_nom, k)
        assert r.feasible == h.feasible and r.status == h.status
        np.testing.assert_allclose(r.u, h.u, rtol=1e-9, atol=1e-12)  # reason: same QPs
    return fast


def _cbf(fn, name="h", gammas=(0.5,), **kw):
    return dtcbf.HighOrderCBF(dtcbf.Barrier(fn, name=name), gammas=gammas, **kw)


# -- settings objects of every kind -----------------------------------------------------------

NS = SimpleNamespace(ox=2.0, oy=0.1, r=0.5)


@dataclass(frozen=True)
class Obstacle:
    centre: np.ndarray = field(default_factory=lambda: np.array([1.5, 1.0]))
    radius: float = 0.4


@dataclass
class Settings:  # not frozen
    obstacle: Obstacle = field(default_factory=Obstacle)
    margin: float = 0.05
    names: list = field(default_factory=lambda: ["a", "b"])
    table: dict = field(default_factory=lambda: {"r": 0.5})


class Gains(NamedTuple):
    k: float
    w: np.ndarray


class Plant:
    """A plain class whose method makes the barrier: ``self.params.k`` read in a closure."""

    def __init__(self):
        self.params = SimpleNamespace(k=3.0, limit=1.5)

    def barrier(self):
        return lambda x: self.params.limit - x[0] / self.params.k


SETTINGS = Settings()
LIMIT = 1.8  # a global number
OFFSET = np.array([0.1, -0.2])  # a global array
CENTRE = np.array([2.0, 2.0])  # a default


def _make_closure(scale, centre):
    return lambda x: scale * (np.sum((x - centre) ** 2) - 0.09)


def _helper(x):  # a plain function a barrier calls: frozen and compiled too
    return (x[0] - NS.ox) ** 2 + (x[1] - NS.oy) ** 2


BARRIERS = {
    "simple_namespace": lambda x: (x[0] - NS.ox) ** 2 + (x[1] - NS.oy) ** 2 - NS.r**2,
    "nested_dataclass": lambda x: (
        np.linalg.norm(x - SETTINGS.obstacle.centre) - SETTINGS.obstacle.radius - SETTINGS.margin
    ),
    "class_instance": Plant().barrier(),
    "named_tuple": (lambda g: lambda x: g.k - x[0] + g.w[1] * x[1])(
        Gains(2.0, np.array([1.0, -0.5]))
    ),
    "closure": _make_closure(2.0, np.array([1.5, 1.5])),
    "globals": lambda x: LIMIT - x[0] - OFFSET[1] * x[1],
    "default_object": lambda x, s=SETTINGS: s.obstacle.radius + 1.0 - x[1],
    "default_number_and_array": lambda x, c=CENTRE, r=0.3: (
        (x[0] - c[0]) ** 2 + (x[1] - c[1]) ** 2 - r * r
    ),
    "helper_function": lambda x: _helper(x) - NS.r**2,
}


@pytest.mark.parametrize("name", list(BARRIERS))
def test_a_barrier_reading_outside_values_compiles(name):
    _same_on_both([_cbf(BARRIERS[name], name=name)])


def test_the_step_the_class_k_function_and_the_clf_read_settings():
    """A user's step reading params.T and a closure's matrix, a nonlinear alpha reading a
    dataclass, a CLF's V reading a SimpleNamespace and a global array."""
    params = SimpleNamespace(T=0.05, drag=np.array([0.1, 0.2]))
    B = np.array([[1.0, 0.0], [0.2, 1.0]])

    def step(x, u, k):
        return x + params.T * (B @ u - params.drag * x)

    system = dtcbf.DiscreteSystem(step, nx=2, nu=2, name="plant")
    shape = SimpleNamespace(a=0.6)
    alpha = (lambda r: shape.a * r / (1.0 + abs(r)),)
    weights = SimpleNamespace(w=np.array([1.0, 2.0]))
    clf = dtcbf.CLF(lambda x: weights.w[0] * x[0] ** 2 + weights.w[1] * (x[1] - OFFSET[0]) ** 2,
                    c3=0.1)  # fmt: skip
    cbf = dtcbf.HighOrderCBF(dtcbf.Barrier(BARRIERS["simple_namespace"], name="o"), alphas=alpha)
    _same_on_both([cbf], system=system, clf=clf)


def test_a_time_varying_barrier_and_a_reference_read_settings():
    cfg = SimpleNamespace(speed=0.3, start=-1.0, goal=np.array([0.5, 1.0]))
    h = dtcbf.Barrier(lambda x, k: x[0] - (cfg.start + cfg.speed * T * k), name="moving")
    reference = lambda k: cfg.goal + cfg.speed * T * k * np.array([1.0, 0.0])  # noqa: E731
    clf = dtcbf.CLF(lambda e: e[0] ** 2 + e[1] ** 2, c3=0.1, goal=reference, rate="value")
    _same_on_both([dtcbf.HighOrderCBF(h, gammas=(0.5,))], clf=clf)


# -- NumPy functions common in barriers -------------------------------------------------------

C = np.array([1.2, 0.8])
NUMPY_BARRIERS = {
    "norm": lambda x: np.linalg.norm(x - C) - 0.3,
    "dot": lambda x: 2.0 - np.dot(x, C),
    "sum": lambda x: 1.0 - np.sum((x - C) ** 2) / 4.0,
    "hypot": lambda x: np.hypot(x[0] - C[0], x[1] - C[1]) - 0.3,
    "clip_scalar": lambda x: 1.5 - np.clip(x[0], -1.0, 1.0) - 0.1 * x[1],
    "clip_array": lambda x: 1.5 - np.sum(np.clip(x, -1.0, 1.0)) / 2.0,
    "exp": lambda x: 2.0 - np.exp(0.5 * x[0]),
    "trig": lambda x: 1.5 - np.sin(x[0]) - np.cos(x[1]) * np.arctan2(x[1], 1.0 + x[0] ** 2),
    "sqrt": lambda x: np.sqrt(1.0 + (x[0] - C[0]) ** 2) - 0.5 * x[1],
    "maximum_minimum": lambda x: 1.5 - np.maximum(x[0], 0.0) + np.minimum(x[1], 0.5),
    "array": lambda x: 2.0 - np.sum(np.array([x[0], 0.5 * x[1], 0.1])),
    "math": lambda x: 1.5 - math.sin(x[0]) - math.sqrt(1.0 + x[1] ** 2) + math.pi / 4,
}


@pytest.mark.parametrize("name", list(NUMPY_BARRIERS))
def test_numpy_functions_compile(name):
    _same_on_both([_cbf(NUMPY_BARRIERS[name], name=name)])


# -- several lambdas on one line, and what "frozen" means --------------------------------------


def test_two_lambdas_on_one_line_are_told_apart():
    cfg = SimpleNamespace(lo=-1.0, hi=1.5)
    lower, upper = (lambda x: x[0] - cfg.lo), (lambda x: cfg.hi - x[0])
    assert frozen_inputs(lower) == {"cfg.lo": -1.0} and frozen_inputs(upper) == {"cfg.hi": 1.5}
    _same_on_both([_cbf(lower, name="lower"), _cbf(upper, name="upper")])
    one, two = (lambda x: 1.0 * cfg.hi - x[0]), (lambda x: 2.0 * cfg.hi - x[0])  # constants only
    x = np.array([0.5, 0.0])
    assert (freeze(one).fn(x), freeze(two).fn(x)) == (one(x), two(x)) == (1.0, 2.5)


def test_values_are_frozen_when_the_function_is_compiled():
    """The compiled function keeps the values read when it was compiled (documented): a later
    change is not seen by its filter, and a filter built later from the same function finds
    the difference at its first batch, warns and runs on the host. frozen_inputs follows the
    values and is deterministic; an array is frozen as a copy."""
    cfg = SimpleNamespace(limit=1.0, weights=np.array([1.0, 0.0]))
    fn = lambda x: cfg.limit - np.dot(cfg.weights, x)  # noqa: E731
    inputs = frozen_inputs(fn)
    assert list(inputs) == ["cfg.limit", "cfg.weights"] and inputs["cfg.limit"] == 1.0
    assert repr(frozen_inputs(fn)) == repr(inputs)
    flt = dtcbf.SafetyFilter(SYSTEM, [_cbf(fn)], engine="compiled")
    x, u = np.zeros(2), np.array([20.0, 0.0])  # pushes x[0] past the limit
    assert flt.solve(x, u).u[0] == pytest.approx(5.0)  # 0.5 * 1.0 / T
    cfg.limit = 3.0
    assert frozen_inputs(fn)["cfg.limit"] == 3.0
    assert flt.solve(x, u).u[0] == pytest.approx(5.0)  # still the value it was compiled with
    later = dtcbf.SafetyFilter(SYSTEM, [_cbf(fn)], engine="compiled")
    with pytest.warns(dtcbf.EngineWarning, match="differ from the host's"):
        assert later.solve(x, u).u[0] == pytest.approx(15.0)  # 0.5 * 3.0 / T, on the host
    assert later.engine == "host"
    cfg.weights[1] = 5.0
    assert inputs["cfg.weights"][1] == 0.0  # frozen as a copy


def test_the_rewritten_function_keeps_the_users_name_and_place():
    fn = BARRIERS["simple_namespace"]
    frozen = freeze(fn)
    assert frozen.note == "" and frozen.fn is not fn
    assert frozen.fn.__name__ == "<lambda>" and frozen.fn.__qualname__ == fn.__qualname__
    assert frozen.fn.__code__.co_filename == fn.__code__.co_filename
    assert frozen.fn.__code__.co_firstlineno == fn.__code__.co_firstlineno
    assert frozen.values == {"NS.ox": 2.0, "NS.oy": 0.1, "NS.r": 0.5}
    x = np.array([0.3, 0.7])
    assert frozen.fn(x) == fn(x)


def test_a_function_without_source_compiles_as_it_is():
    """Made by exec: no source to rewrite; Numba still freezes its global numbers."""
    namespace = {"np": np, "LIMIT": 1.25}
    exec("h = lambda x: LIMIT - x[0]", namespace)  # noqa: S102
    frozen = freeze(namespace["h"])
    assert frozen.fn is namespace["h"] and "not available" in frozen.note
    assert frozen_inputs(namespace["h"]) == {"LIMIT": 1.25}
    _same_on_both([_cbf(namespace["h"])])


def test_bad_arguments_are_named():
    with pytest.raises(dtcbf.ArgumentError, match=r"fn = 3 is a int; freeze takes"):
        freeze(3)
    with pytest.raises(dtcbf.ValidationError, match=r"nargs = -1"):
        frozen_inputs(lambda x: x[0], nargs=-1)


# -- what cannot compile is named, with its fix -----------------------------------------------


def _fallback_message(fn):
    flt = dtcbf.SafetyFilter(SYSTEM, [_cbf(fn, name="h")])
    with pytest.warns(dtcbf.EngineWarning) as record:
        assert flt.engine == "host"
    assert len(record) == 1
    text = str(record[0].message)
    assert text.startswith("barrier 'h' did not compile with Numba: <lambda> (")
    return text


TABLE = {"r": 0.5}


@pytest.mark.parametrize(
    ("fn", "expected"),
    [
        (
            lambda x: len(SETTINGS.names) - x[0],
            r": SETTINGS\.names \(a list attribute of a Settings object\) cannot be frozen: "
            r"make it a tuple or a NumPy array, or use engine='host'; this filter runs",
        ),
        (
            lambda x: SETTINGS.table["r"] - x[0],
            r": SETTINGS\.table \(a dict attribute of a Settings object\) cannot be frozen: put "
            r"its numbers in an object's attributes",
        ),
        (
            lambda x: TABLE["r"] - x[0],
            r": TABLE \(a dict global\) cannot be frozen: put its numbers",
        ),
        (
            lambda x: float(scipy.special.erf(x[0])) - 0.2,
            r": scipy\.special\.erf\(x\[0\]\) is not supported by Numba \(no scipy\.special\.erf "
            r"there\): use math\.erf, or use engine='host'",
        ),
        (
            lambda x: Plant().params.k - x[0],
            r": Plant\(\) \(a type\) is not supported by Numba",
        ),
    ],
    ids=["list_attribute", "dict_attribute", "dict_global", "scipy_call", "class_call"],
)
def test_what_cannot_compile_is_named_with_its_fix(fn, expected):
    text = _fallback_message(fn)
    assert "Failed in nopython mode" not in text
    assert re.search(expected, text), text


def test_engine_compiled_names_the_expression():
    fn = lambda x: len(SETTINGS.names) - x[0]  # noqa: E731
    with pytest.raises(dtcbf.ValidationError, match=r"SETTINGS\.names \(a list attribute"):
        dtcbf.SafetyFilter(SYSTEM, [_cbf(fn)], engine="compiled").engine  # noqa: B018


def test_a_function_that_says_it_runs_on_the_host_is_not_tried():
    fn = lambda x: 1.0 - x[0]  # noqa: E731
    fn.dtcbf_host_only = "it calls a C++ library"
    with pytest.warns(dtcbf.EngineWarning, match=r"barrier 'h' did not compile with Numba: it "
                      r"calls a C\+\+ library"):  # fmt: skip
        assert dtcbf.SafetyFilter(SYSTEM, [_cbf(fn)]).engine == "host"
