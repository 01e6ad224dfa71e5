"""Shared fixtures and Hypothesis profiles for the dtcbf test-suite.

Profiles:
    ``ci``  -- loaded when the environment variable ``CI`` is set (.ci/run sets it): 600
               examples per property (300 per relative degree where split by m), for the
               thorough checks of the theorems' properties (the core suite stays under about
               five minutes on a 2-core machine).
    ``dev`` -- the default: fewer examples, for a quick local run.

``HYPOTHESIS_PROFILE=<name>`` overrides the choice. Both profiles disable the per-example
deadline: a closed-loop simulation is tens of milliseconds and its timing varies with load.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci",
    max_examples=1000,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    print_blob=True,
)
settings.register_profile(
    "dev",
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile(
    os.environ.get("HYPOTHESIS_PROFILE") or ("ci" if os.environ.get("CI") else "dev")
)


@pytest.fixture
def rng(request: pytest.FixtureRequest) -> np.random.Generator:
    """A NumPy generator seeded from the test's node id: reproducible, distinct per test."""
    seed = zlib.crc32(request.node.nodeid.encode())
    return np.random.default_rng(seed)


# -- the two engines ------------------------------------------------------------------------
# Every test of a module that builds a filter runs on both engines (ids [compiled] / [host]):
# the autouse fixture below sets DTCBF_ENGINE, which filters built without engine= read (and
# the CLI's subprocesses inherit). On the compiled engine, a property test whose every example
# builds new user functions compiles them per example (~0.4 s each), so it runs at most
# COMPILED_EXAMPLES examples there; the host copy runs the profile's full count.
ENGINES = ("compiled", "host")
COMPILED_EXAMPLES = 25 if os.environ.get("CI") else 5
_FILTER_WORDS = ("SafetyFilter", "simulate(", "reproduce", "run_bench", "experiments")


def _builds_filters(module) -> bool:
    try:
        text = open(module.__file__, encoding="utf-8").read()
    except OSError:
        return False
    return any(w in text for w in _FILTER_WORDS)


def pytest_generate_tests(metafunc):
    # a module choosing its engines itself says so with BOTH_ENGINES = False
    if (
        "engine" in metafunc.fixturenames
        and getattr(metafunc.module, "BOTH_ENGINES", True)
        and _builds_filters(metafunc.module)
    ):
        metafunc.parametrize("engine", ENGINES, indirect=True)


@pytest.fixture(autouse=True)
def engine(request, monkeypatch):
    """The engine this test runs on (``None`` for a test of a module without filters)."""
    value = getattr(request, "param", None)
    if value is None:
        return None
    # "auto": compiled wherever the test's functions compile (test_engine.py checks that the
    # shipped systems and a plain-math system do), host with an EngineWarning elsewhere
    monkeypatch.setenv("DTCBF_ENGINE", "auto" if value == "compiled" else value)
    fn = getattr(request, "function", None)
    current = getattr(fn, "_hypothesis_internal_use_settings", None)
    # a module whose examples each compile several filters sets a lower COMPILED_EXAMPLES
    cap = getattr(request.module, "COMPILED_EXAMPLES", COMPILED_EXAMPLES)
    if value == "compiled" and current is not None and current.max_examples > cap:
        monkeypatch.setattr(
            fn, "_hypothesis_internal_use_settings", settings(current, max_examples=cap)
        )
    return value


def unicycle_system(T: float = 0.05):
    """An Euler unicycle in plain ``math`` (state px, py, theta, v; inputs turn rate and
    acceleration), as a user writes one: the compiled engine's curved-row test system."""
    import math

    import dtcbf

    def step(x, u, k):
        return np.array(
            [x[0] + T * x[3] * math.cos(x[2]), x[1] + T * x[3] * math.sin(x[2]),
             x[2] + T * u[0], x[3] + T * u[1]]
        )  # fmt: skip

    return dtcbf.DiscreteSystem(step, nx=4, nu=2, name="unicycle")


FUZZ_TOOL = Path(__file__).resolve().parents[1] / "benchmarks" / "fuzz_verdicts.py"


@pytest.fixture(scope="module")
def fuzz():
    """The adversarial fuzzer ``benchmarks/fuzz_verdicts.py`` as a module (its problems are
    rebuilt from their seed and index)."""
    spec = importlib.util.spec_from_file_location("fuzz_verdicts", FUZZ_TOOL)
    module = importlib.util.module_from_spec(spec)
    sys.modules["fuzz_verdicts"] = module  # its dataclass resolves annotations there
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop("fuzz_verdicts", None)
