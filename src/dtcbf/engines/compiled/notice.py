"""One line on stderr when compiling takes a while: what compiles, and that it happens once.

Numba compiles the library's kernels the first time they run on a machine (tens of seconds
on a small machine) and a filter's rows kernel the first time its structure is seen; both are
then kept in a cache (:mod:`dtcbf.engines.compiled.kernel_cache`). So that a first run does
not look hung, :func:`compiling` prints ``dtcbf: compiling <what> ...`` once per process and
subject if the work is still running after :data:`AFTER_S` and Numba compiles meanwhile (its
``numba:compile`` events: loading from a cache, however slow on a loaded machine, is not
compiling). ``DTCBF_QUIET=1`` silences it.
``dtcbf warmup`` compiles the library's kernels ahead of time.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
from collections.abc import Iterator
from typing import Any

from numba.core import event

__all__ = ["AFTER_S", "compiling", "silent"]

#: Seconds of compiling after which the line is printed.
AFTER_S = 1.0

_SAID: set[str] = set()
_LOCK = threading.Lock()
_SILENT = threading.Event()  # set by silent(): a caller that reports its own progress


def _say(what: str) -> None:
    with _LOCK:
        if what in _SAID:
            return
        _SAID.add(what)
    try:
        print(
            f"dtcbf: compiling {what} with Numba (once: later runs load it from the cache; "
            "'dtcbf warmup' compiles the library's kernels ahead of time) ...",
            file=sys.stderr,
            flush=True,
        )
    except (OSError, ValueError):  # stderr closed: nothing to say it on
        pass


class _Watch(event.Listener):
    """Numba's ``numba:compile`` events during a block, and whether the block ran past
    :data:`AFTER_S`: the line is said once both hold."""

    def __init__(self, what: str) -> None:
        self.what, self.compiled, self.late = what, False, False

    def on_start(self, ev: Any) -> None:
        self.compiled = True
        if self.late:
            _say(self.what)

    def on_end(self, ev: Any) -> None:
        pass

    def timed_out(self) -> None:
        self.late = True
        if self.compiled:
            _say(self.what)


@contextlib.contextmanager
def compiling(what: str) -> Iterator[None]:
    """Say ``what`` is compiling (module docstring) if the block is still running after
    :data:`AFTER_S` and Numba compiles in it."""
    if os.environ.get("DTCBF_QUIET") or _SILENT.is_set() or what in _SAID:
        yield
        return
    watch = _Watch(what)
    timer = threading.Timer(AFTER_S, watch.timed_out)
    timer.daemon = True
    event.register("numba:compile", watch)
    timer.start()
    try:
        yield
    finally:
        timer.cancel()
        event.unregister("numba:compile", watch)


@contextlib.contextmanager
def silent() -> Iterator[None]:
    """No line from :func:`compiling` inside the block (``dtcbf warmup`` reports its own)."""
    _SILENT.set()
    try:
        yield
    finally:
        _SILENT.clear()
