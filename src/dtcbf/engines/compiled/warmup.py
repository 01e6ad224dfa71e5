"""The library's generic kernels, compiled once per machine; ``dtcbf warmup``.

The decision kernels of :mod:`dtcbf.numerics`, DAQP's entry, the SQP, the first pass and the
batched step are the same for every filter: Numba compiles them the first time they run on a
machine (most of a minute on a small one) and keeps them in its cache. The SQP is the largest,
and the first pass calls it through its C entry rather than linking it, so the two compile
independently: when the SQP is not in the cache yet and the machine has a second CPU,
:func:`start_background` (called when a process builds its first filter) compiles it in a
second process while this one compiles the rest, and :func:`generic_kernels` waits for it and
loads it from the cache.

``dtcbf warmup`` (:func:`warmup`) does all of it ahead of time, then compiles the rows kernels
of the paper's experiments' filters into dtcbf's kernel cache
(:mod:`dtcbf.engines.compiled.kernel_cache`) by one dry step each, so that
``dtcbf reproduce all`` afterwards only loads. Running it again only loads (a second or so).
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Warmup", "warmup", "start_background", "generic_kernels"]

_BACKGROUND: list[Any] = []  # the process compiling the SQP, once started
_LOCK = threading.Lock()
_SQP_LOAD = "from dtcbf.solvers.sqp_compiled import load; load()"


def start_background() -> None:
    """Start compiling the SQP in a second process when it is not cached and a second CPU
    is there (module docstring); nothing otherwise, or once started."""
    from ...solvers import sqp_compiled
    from .kernel_cache import is_cached

    with _LOCK:
        if _BACKGROUND or (os.cpu_count() or 1) < 2 or is_cached(sqp_compiled.sqp_kernel):
            _BACKGROUND.append(None)
            return
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        try:
            proc: Any = subprocess.Popen(
                [sys.executable, "-c", _SQP_LOAD], env=env, stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            )  # fmt: skip
        except OSError:  # cannot start a process here: compiled in this one when needed
            proc = None
        _BACKGROUND.append(proc)


def generic_kernels(first_pass: bool = True) -> dict[str, float]:
    """Compile or load the generic kernels (the first pass only with ``first_pass``), the SQP
    last, after the second process compiling it (if any) has ended: seconds per part."""
    from ...numerics import warm_up
    from ...solvers import daqp_native, sqp_compiled
    from . import first_pass as fp

    start_background()
    parts: list[tuple[str, Any]] = [
        ("decision kernels", warm_up),
        ("DAQP entry", daqp_native.native),
    ]
    if first_pass:
        parts.append(("first pass", fp.load))
    seconds = {}
    for name, load in parts:
        t0 = time.perf_counter()
        load()
        seconds[name] = time.perf_counter() - t0
    t0 = time.perf_counter()
    proc = _BACKGROUND[0]
    if proc is not None and proc.poll() is None:
        proc.wait()
    sqp_compiled.load()
    seconds["SQP"] = time.perf_counter() - t0
    return seconds


@dataclass
class Warmup:
    """What :func:`warmup` did: seconds per part, and where the caches are."""

    seconds: dict[str, float] = field(default_factory=dict)
    kernel_cache: str | None = None

    def lines(self) -> list[str]:
        out = [f"{name:<28} {s:7.1f} s" for name, s in self.seconds.items()]
        where = self.kernel_cache or "none (DTCBF_CACHE_DIR is empty: kept in memory only)"
        return [*out, f"rows kernels cached in: {where}"]


def warmup(experiments: bool = True) -> Warmup:
    """Compile (or load) the generic kernels, then, with ``experiments``, the rows kernels of
    the paper's experiments' filters (module docstring)."""
    from .notice import silent

    with silent():
        return _warmup(experiments)


def _warmup(experiments: bool) -> Warmup:
    from . import first_pass
    from .kernel_cache import cache_dir

    report = Warmup()
    root = cache_dir()
    report.kernel_cache = None if root is None else str(root)
    report.seconds.update(generic_kernels())
    t0 = time.perf_counter()
    first_pass.load_batch()
    report.seconds["batched step"] = time.perf_counter() - t0
    if experiments:
        from ...experiments import REGISTRY, get

        for exp in REGISTRY:
            t0 = time.perf_counter()
            module = get(exp)
            for spec in module.run_specs(module.Config()):
                if spec.filter is not None:
                    spec.filter.prepare(spec.x0)
            report.seconds[f"experiment {exp}"] = time.perf_counter() - t0
    return report
