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

import os
import zlib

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
