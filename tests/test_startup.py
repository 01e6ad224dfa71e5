"""The speed users get by default (issue 21): kernels kept between processes, the one-time work
done by the first step, the line said while compiling, ``dtcbf warmup``. Timings are the
bench's (``dtcbf bench``: ``startup``), not asserted here."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from types import SimpleNamespace

import numpy as np
import pytest

import dtcbf
from dtcbf.engines.compiled import notice
from dtcbf.engines.compiled.kernel_cache import cache_dir, fingerprint

SCRIPT = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    import dtcbf
    from types import SimpleNamespace

    cfg = SimpleNamespace(ox=OX, r=0.5)
    system = dtcbf.DiscreteSystem(
        lambda x, u, k: np.array([x[0] + 0.1 * u[0], x[1] + 0.1 * u[1]]), nx=2, nu=2)
    h = dtcbf.Barrier(lambda x: (x[0] - cfg.ox) ** 2 + x[1] ** 2 - cfg.r ** 2, name="disc")
    flt = dtcbf.SafetyFilter(system, [dtcbf.HighOrderCBF(h, gammas=[0.4])],
                             u_min=[-1, -1], u_max=[1, 1], engine="compiled")
    r = flt.solve(np.array([0.35, 0.05]), np.array([1.0, 0.0]))
    k = flt._ev.kernel
    print(json.dumps({"u": r.u.tolist(), "cached": k.cached,
                      "hits": sum(k.fn.stats.cache_hits.values()),
                      "misses": sum(k.fn.stats.cache_misses.values())}))
    """
)


def _run(tmp_path, ox: float) -> dict:
    script = tmp_path / f"user_{ox}.py"
    script.write_text(SCRIPT.replace("OX", repr(ox)))
    env = dict(os.environ, DTCBF_CACHE_DIR=str(tmp_path / "cache"), DTCBF_QUIET="1")
    env.pop("DTCBF_ENGINE", None)
    env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_new_process_loads_the_rows_kernel_of_a_structure_seen_before(tmp_path):
    """The generated kernel is kept in a file named by what it computes: a second process
    with the same filter loads it from Numba's cache (a hit, no compilation), with the same
    input; a changed constant (frozen into the code) is another kernel, compiled."""
    first = _run(tmp_path, 1.0)
    assert first["cached"] and (first["hits"], first["misses"]) == (0, 1)
    again = _run(tmp_path, 1.0)
    assert (again["hits"], again["misses"]) == (1, 0)
    assert again["u"] == first["u"]
    other = _run(tmp_path, 1.5)
    assert (other["hits"], other["misses"]) == (0, 1) and other["u"] != first["u"]
    files = sorted(p.name for p in (tmp_path / "cache" / "kernels").glob("*.py"))
    assert len(files) == 2  # one per distinct kernel


CLOSURES = textwrap.dedent(
    """
    import json, sys, warnings
    import numpy as np
    import dtcbf

    def barrier(c):  # a closure per value: one qualified name, bodies that differ in c
        def h(x):
            s = 0.0
            for i in range(40):  # long enough not to be inlined into the rows kernel
                s += np.tanh(x[0] * (i + 1)) * np.cos(x[0] + i) / (i + 1.0)
                s += np.exp(-x[0] * i) * np.sin(x[0] + i)
            return c - x[0] ** 2 + 1e-3 * s
        return h

    def step(x, u, k):
        return np.array([x[0] + 0.1 * x[1], x[1] + 0.1 * u[0]])

    out = []
    for c in map(float, sys.argv[1:]):
        u, ran = {}, {}
        for engine in ("compiled", "host"):
            flt = dtcbf.SafetyFilter(
                dtcbf.DiscreteSystem(step, nx=2, nu=1),
                [dtcbf.HighOrderCBF(dtcbf.Barrier(barrier(c)), [0.5, 0.5])],
                u_min=[-100], u_max=[100], engine=engine)
            with warnings.catch_warnings():
                warnings.simplefilter("error", dtcbf.EngineWarning)
                u[engine] = flt.solve(np.array([0.1, 0.0]), np.array([20.0])).u.tolist()
            ran[engine] = flt.engine
        out.append({"c": c, "engine": ran["compiled"], **u})
    print(json.dumps(out))
    """
)


def test_kernels_loaded_from_another_process_keep_their_own_functions(tmp_path):
    """Two processes doing the same work in the same order gave Numba's functions the same
    ids, so a rows kernel compiled by one (the barrier for c = 1) and loaded by the other
    after it compiled the same closure for c = 2 called the c = 2 barrier: its rows differed
    from the host's and the filter moved to the host (numba/numba #10486). With the ids drawn
    at random (engines.compiled.symbols) each kernel computes its own barrier."""
    script = tmp_path / "closures.py"
    script.write_text(CLOSURES)
    env = dict(os.environ, DTCBF_CACHE_DIR=str(tmp_path / "cache"), DTCBF_QUIET="1")
    env.pop("DTCBF_ENGINE", None)
    env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
    runs = []
    for cs in (["1"], ["2", "1"]):  # the second process loads the first's kernel for c = 1
        out = subprocess.run([sys.executable, str(script), *cs], capture_output=True, text=True,
                             env=env)  # fmt: skip
        assert out.returncode == 0, out.stderr
        runs += json.loads(out.stdout.strip().splitlines()[-1])
    assert [r["c"] for r in runs] == [1.0, 2.0, 1.0]
    for r in runs:
        assert r["compiled"] == pytest.approx(r["host"], rel=1e-9, abs=1e-12), r
    assert all(r["engine"] == "compiled" for r in runs)  # no EngineWarning: rows agreed


def test_the_fingerprint_describes_code_and_the_values_it_reads():
    scale = 2.0

    def make(c):
        return lambda x: c * x[0]

    assert fingerprint(make(1.0)) == fingerprint(make(1.0))
    assert fingerprint(make(1.0)) != fingerprint(make(2.0))
    assert fingerprint(lambda x: scale * x[0]) != fingerprint(lambda x: 3.0 * x[0])
    assert fingerprint(np.arange(3.0)) != fingerprint(np.arange(3.0) + 1e-300)
    assert fingerprint(np.zeros(2, dtype=np.float32)) != fingerprint(np.zeros(2))
    marker = object()
    assert fingerprint(lambda x: marker) is None  # a value it cannot describe: not keyed


def test_the_cache_directory_is_chosen_by_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("DTCBF_CACHE_DIR", str(tmp_path / "a"))
    assert cache_dir() == tmp_path / "a"
    monkeypatch.setenv("DTCBF_CACHE_DIR", "")
    assert cache_dir() is None  # memory only
    monkeypatch.delenv("DTCBF_CACHE_DIR")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "n"))
    assert cache_dir() == tmp_path / "n" / "dtcbf"
    monkeypatch.delenv("NUMBA_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert cache_dir() == tmp_path / "x" / "dtcbf"


def test_without_a_cache_directory_the_kernel_is_compiled_in_memory(monkeypatch):
    monkeypatch.setenv("DTCBF_CACHE_DIR", "")
    cfg = SimpleNamespace(top=0.75)  # a value no other test's kernel has
    system = dtcbf.DiscreteSystem(lambda x, u, k: np.array([x[0] + 0.1 * u[0]]), nx=1, nu=1)
    flt = dtcbf.SafetyFilter(
        system, [dtcbf.HighOrderCBF(dtcbf.Barrier(lambda x: cfg.top - x[0]), gammas=[0.5])],
        u_min=[-1], u_max=[1], engine="compiled",
    )  # fmt: skip
    assert flt.solve(np.zeros(1), np.ones(1)).feasible
    assert flt.engine == "compiled" and not flt._ev.kernel.cached


def _compile_something() -> None:
    """Numba compiles a new function (a fresh one each call: never cached)."""
    import numba

    offset = time.perf_counter()
    numba.njit(lambda v: v * 2.0 + offset)(1.0)


def test_compiling_for_longer_than_a_second_is_said_once_on_stderr(monkeypatch, capsys):
    """Said once per subject when the block runs past AFTER_S and Numba compiles in it; not
    for a slow block that compiles nothing (kernels loaded from a cache on a loaded machine:
    the line was a lie there), nor for a quick one."""
    monkeypatch.setattr(notice, "AFTER_S", 0.01)
    monkeypatch.setattr(notice, "_SAID", set())
    monkeypatch.delenv("DTCBF_QUIET", raising=False)
    with notice.compiling("the test's kernel"):
        time.sleep(0.2)
        _compile_something()
    with notice.compiling("the test's kernel"):
        time.sleep(0.2)
        _compile_something()
    with notice.compiling("a slow load"):
        time.sleep(0.2)
    with notice.compiling("a quick one"):
        pass
    err = capsys.readouterr().err
    assert err.count("dtcbf: compiling the test's kernel with Numba (once") == 1
    assert "quick" not in err and "slow load" not in err
    monkeypatch.setenv("DTCBF_QUIET", "1")
    with notice.compiling("a quiet one"):
        time.sleep(0.2)
        _compile_something()
    with notice.silent(), notice.compiling("a silenced one"):
        time.sleep(0.2)
        _compile_something()
    assert capsys.readouterr().err == ""


def test_simulate_does_the_one_time_work_before_its_first_step():
    """Every step of a compiled filter's closed loop goes through the compiled first pass:
    none waits for compilation or runs the slower Python path while it is made."""
    system = dtcbf.LinearSystem(np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.0], [0.1]]))
    flt = dtcbf.SafetyFilter(
        system, [dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.3, 0.3))],
        u_min=[-1.0], u_max=[1.0], engine="compiled",
    )  # fmt: skip
    # a nominal the first pass decides at every step (a PD law towards 0.5, inside the limit)
    nominal = lambda k, x: [2.0 * (0.5 - x[0]) - 2.0 * x[1]]  # noqa: E731
    traj = dtcbf.simulate(system, flt, np.zeros(2), steps=40, nominal=nominal)
    assert traj.steps == 40
    assert flt.paths == {"first-pass": 40, "python": 0}


def test_warmup_compiles_the_library_kernels(capsys):
    from dtcbf.cli import main

    assert main(["warmup", "--no-experiments"], _restore_handler=True) == 0
    out = capsys.readouterr().out
    for part in ("decision kernels", "DAQP entry", "first pass", "SQP", "batched step"):
        assert part in out
    from dtcbf.engines.compiled.kernel_cache import is_cached
    from dtcbf.solvers.sqp_compiled import sqp_kernel

    assert is_cached(sqp_kernel)


@pytest.mark.parametrize("value", [np.float32(0.5), 7, True])
def test_fingerprints_of_scalars_keep_their_type(value):
    assert fingerprint(value) != fingerprint(float(value))


def test_a_cold_sqp_is_compiled_in_a_second_process_meanwhile(monkeypatch):
    """With the SQP not in Numba's cache and a second CPU, the first filter of a process starts
    one process compiling it (the same interpreter and path), once; generic_kernels waits for
    it before loading the SQP. Cached, or on one CPU, no process is started."""
    from dtcbf.engines.compiled import kernel_cache, warmup

    started = []

    class Proc:
        def __init__(self, args, **kwargs):
            started.append((args, kwargs["env"]["PYTHONPATH"]))
            self.waited = False

        def poll(self):
            return None if not self.waited else 0

        def wait(self):
            self.waited = True
            return 0

    monkeypatch.setattr(warmup.subprocess, "Popen", Proc)
    monkeypatch.setattr(warmup, "_BACKGROUND", [])
    monkeypatch.setattr(kernel_cache, "is_cached", lambda d: False)
    monkeypatch.setattr(warmup.os, "cpu_count", lambda: 2)
    warmup.start_background()
    warmup.start_background()  # once per process
    assert len(started) == 1
    args, path = started[0]
    assert args[0] == sys.executable and "sqp_compiled import load" in args[-1]
    assert all(p in path.split(os.pathsep) for p in sys.path if p)
    seconds = warmup.generic_kernels(first_pass=False)
    assert warmup._BACKGROUND[0].waited and set(seconds) == {
        "decision kernels",
        "DAQP entry",
        "SQP",
    }
    for cached, cpus in [(True, 2), (False, 1)]:
        monkeypatch.setattr(warmup, "_BACKGROUND", [])
        monkeypatch.setattr(kernel_cache, "is_cached", lambda d, c=cached: c)
        monkeypatch.setattr(warmup.os, "cpu_count", lambda n=cpus: n)
        warmup.start_background()
        assert warmup._BACKGROUND == [None] and len(started) == 1
