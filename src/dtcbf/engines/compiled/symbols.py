"""Numba's symbol names made unique across processes.

Numba names the machine code of every function it compiles after the function's qualified
name and an id (``FunctionIdentity``'s counter, 1, 2, ... in every process), and links a
function's callees into its library as weak (``linkonce_odr``) definitions. Loaded from the
cache, a library compiled by another process brings that process's names: where this process
compiled another function of the same qualified name (a closure of the same ``def`` with
other values: a user's barrier for other parameters) under the same id -- which two processes
doing the same work in the same order assign alike -- the loaded code's calls resolve to the
function already loaded, and a rows kernel computes another filter's barrier (numba/numba
#10486). The compiled engine's first comparison of its rows with the host's caught it (the
filter moved to the host with a misleading warning) only where the two functions differed at
that first point.

:func:`unique_ids` replaces the counter by random 63-bit ids, drawn anew for every function
(``secrets``: a forked worker draws its own), so that two different functions share a name
with probability ``2**-63`` per pair. The shipped kernels (:mod:`.shipped`) keep their names;
they load only for the sources they were built from.
"""

from __future__ import annotations

import secrets

from numba.core.bytecode import FunctionIdentity

__all__ = ["unique_ids"]


class _RandomIds:
    """An endless iterator of random 63-bit integers (what Numba calls ``next`` on)."""

    def __iter__(self) -> _RandomIds:
        return self

    def __next__(self) -> int:
        return secrets.randbits(63)


def unique_ids() -> None:
    """Numba's function ids drawn at random from now on in this process (module docstring)."""
    FunctionIdentity._unique_ids = _RandomIds()  # type: ignore[assignment]
