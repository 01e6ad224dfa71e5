"""The shipped kernels (dtcbf.engines.compiled.shipped): current with the sources, loaded on a
fresh machine instead of compiled, ignored where they do not apply, and computing bit for bit
what the same kernels compiled here for this CPU compute."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dtcbf.engines.compiled import shipped
from dtcbf.engines.compiled.shipped import FOLDER

PACKAGE = Path(shipped.__file__).resolve().parents[2]
#: the engine is chosen inside each subprocess (the compiled one is what is tested)
BOTH_ENGINES = False


def _built() -> dict:
    return json.loads((FOLDER / "manifest.json").read_text())


def _applies_here() -> None:
    target = _built()["target"]
    if target != shipped._target():
        pytest.skip(f"shipped for {target}, this is {shipped._target()}: kernels compile here")


def test_the_shipped_kernels_are_built_from_the_current_sources():
    """Fails after a change to any file the kernels' code comes from until
    ``python tools/ship_kernels.py`` has rebuilt them."""
    _applies_here()
    import dtcbf.engines.compiled.first_pass  # noqa: F401 - every kernel module imported
    import dtcbf.engines.compiled.kernels  # noqa: F401

    files = [str(p.relative_to(PACKAGE)) for p in shipped._closure_files()]
    data = _built()
    assert data["sources"] == files, "run python tools/ship_kernels.py (the closure changed)"
    assert data["sources_hash"] == shipped._sources_hash(files), (
        "the shipped kernels are stale: run python tools/ship_kernels.py"
    )
    assert data["data_files"] > 40
    shipped.manifest.cache_clear()
    assert shipped.manifest() == data


def _fresh_env(tmp_path: Path, **extra: str) -> dict[str, str]:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"),
               DTCBF_CACHE_DIR=str(tmp_path / "dtcbf"), DTCBF_QUIET="1", **extra)  # fmt: skip
    for name in ("DTCBF_NO_SHIPPED", "NUMBA_CPU_NAME", "NUMBA_CPU_FEATURES", "DTCBF_ENGINE"):
        if name not in extra:
            env.pop(name, None)
    return env


_LOADS = """
import json
from dtcbf.engines.compiled.warmup import generic_kernels
from dtcbf.engines.compiled import first_pass
from dtcbf.solvers import sqp_compiled
from dtcbf import numerics
from dtcbf.experiments import get
generic_kernels()
first_pass.load_batch()
spec = get("example1").run_specs(get("example1").Config())[0]
spec.filter.prepare(spec.x0)
out = {}
for name, d in [("first_pass", first_pass.first_pass), ("batch_step", first_pass.batch_step),
                ("sqp_kernel", sqp_compiled.sqp_kernel),
                ("affinity_kernel", numerics.affinity_kernel)]:
    out[name] = [sum(d.stats.cache_hits.values()), sum(d.stats.cache_misses.values())]
out["entry_hits"] = sqp_compiled._ENTRY[0].cache_hits
print(json.dumps(out))
"""


def test_a_fresh_machine_loads_the_library_kernels_instead_of_compiling(tmp_path):
    _applies_here()
    done = subprocess.run([sys.executable, "-c", _LOADS], env=_fresh_env(tmp_path),
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.strip().splitlines()[-1])
    for name in ("first_pass", "batch_step", "sqp_kernel", "affinity_kernel"):
        hits, misses = out[name]
        assert hits >= 1 and misses == 0, (name, out)
    assert out["entry_hits"] == 1
    # nothing was compiled, so nothing of the library's (nor example1's rows kernel, shipped)
    # was written to Numba's cache here
    written = [p.name for p in (tmp_path / "numba").rglob("*.nbi")]
    assert not any(
        n.startswith(("first_pass.", "sqp_compiled.", "dtcbf_rows_")) for n in written
    ), written


def test_shipped_kernels_are_ignored_where_they_do_not_apply(tmp_path, monkeypatch):
    _applies_here()
    shipped.manifest.cache_clear()
    try:
        monkeypatch.setenv("DTCBF_NO_SHIPPED", "1")
        assert shipped.manifest() is None
        monkeypatch.delenv("DTCBF_NO_SHIPPED")
        for change in ({"sources_hash": "0" * 64}, {"target": {**_built()["target"], "numba": "0.1"}},
                       {"sources": ["numerics.py"]}):  # fmt: skip
            folder = tmp_path / str(len(list(tmp_path.iterdir())))
            folder.mkdir()
            (folder / "manifest.json").write_text(json.dumps({**_built(), **change}))
            monkeypatch.setattr(shipped, "FOLDER", folder)
            shipped.manifest.cache_clear()
            assert shipped.manifest() is None, change
        (folder / "manifest.json").write_text("{not json")
        shipped.manifest.cache_clear()
        assert shipped.manifest() is None
    finally:
        monkeypatch.undo()
        shipped.manifest.cache_clear()
    assert shipped.manifest() is not None


_RUN = """
import hashlib, sys
import numpy as np
import dtcbf
from dtcbf.experiments import get

h = hashlib.sha256()
for exp, steps in (("adaptive", 60), ("hocbf", 60), ("example1", 60)):
    for spec in [s for s in get(exp).run_specs(get(exp).Config()) if s.filter][:2]:
        traj = dtcbf.simulate(spec.system, spec.filter, spec.x0, steps=steps,
                              nominal=spec.nominal)
        assert spec.filter.engine == "compiled", spec.name
        h.update(np.ascontiguousarray(traj.x).tobytes() + np.ascontiguousarray(traj.u).tobytes())
def step(x, u, k):
    return np.array([x[0] + 0.1 * x[3] * np.cos(x[2]), x[1] + 0.1 * x[3] * np.sin(x[2]),
                     x[2] + 0.1 * u[0], x[3] + 0.1 * u[1]])
system = dtcbf.DiscreteSystem(step, nx=4, nu=2)
flt = dtcbf.SafetyFilter(system, [dtcbf.HighOrderCBF(
    dtcbf.Barrier(lambda x: (x[0] - 2.0) ** 2 + (x[1] - 0.1) ** 2 - 0.25), gammas=[0.3, 0.3])],
    u_min=[-2, -2], u_max=[2, 2])
traj = dtcbf.simulate(system, flt, np.array([0.0, 0.0, 0.0, 0.5]), steps=120,
                      nominal=lambda k, x: np.array([-(x[2] - 0.05), 0.8 - x[3]]))
assert flt.engine == "compiled"
h.update(traj.x.tobytes() + traj.u.tobytes() + traj.status.astype(str).tobytes())
print(h.hexdigest())
"""


def test_shipped_kernels_compute_what_kernels_compiled_for_this_cpu_compute(tmp_path):
    """The baseline-CPU machine code and Numba's code for this CPU (compiled here, with the
    shipped folder ignored): the same closed loops bit for bit (SQP, curved rows, the
    adaptive gains, the arm's kernels, a user's unicycle)."""
    _applies_here()
    digests = []
    for name, extra in (("shipped", {}), ("native", {"DTCBF_NO_SHIPPED": "1"})):
        done = subprocess.run([sys.executable, "-c", _RUN], env=_fresh_env(tmp_path / name, **extra),
                              capture_output=True, text=True, timeout=900)  # fmt: skip
        assert done.returncode == 0, done.stderr[-3000:]
        digests.append(done.stdout.strip().splitlines()[-1])
    assert digests[0] == digests[1]
