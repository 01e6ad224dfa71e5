"""Interrupt bookkeeping shared by the command line and the experiments (no heavy imports).

The command line's SIGINT handler counts every interrupt and defers one that arrives inside a
:func:`saving` section (results being written), so a Ctrl-C never leaves a half-saved folder,
and one that arrives while Numba compiles (:func:`compiling`), so it never cuts LLVM's
bookkeeping in half.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator

__all__ = [
    "saving",
    "is_saving",
    "compiling",
    "reraise_interrupt",
    "defer_interrupt",
    "interrupts",
    "note_interrupt",
    "swallowed",
    "take_swallowed",
]

_SAVING = [0]  # depth of nested saving() sections
_PENDING = [False]  # an interrupt arrived inside a saving() section and was deferred
_INTERRUPTS = [0]
_SWALLOWED = [False]  # an interrupt raised inside a callback Python could not propagate


@contextlib.contextmanager
def saving() -> Iterator[None]:
    """Mark a section that writes results which must not be cut short.

    The command line's interrupt handler defers a Ctrl-C that arrives inside such a section
    (:func:`defer_interrupt`). When the outermost section ends, a deferred interrupt is raised
    as :class:`KeyboardInterrupt` — unless the process was already stopping on an earlier
    interrupt, in which case the extra one is only counted (acknowledged).
    """
    entered_with = _INTERRUPTS[0]
    _SAVING[0] += 1
    try:
        yield
    finally:
        _SAVING[0] -= 1
        pending = _PENDING[0] and _SAVING[0] == 0
        if pending:
            _PENDING[0] = False
    if pending and entered_with == 0:
        raise KeyboardInterrupt


def is_saving() -> bool:
    """Whether a :func:`saving` section is running."""
    return _SAVING[0] > 0


def compiling() -> bool:
    """Whether this thread is inside Numba's compiler (it holds Numba's global compiler lock:
    compiling, or loading a cached function).

    An exception raised there by a signal handler can land between one of llvmlite's C calls
    and the Python bookkeeping that follows it — e.g. after ``LLVMPY_LinkModules`` destroyed a
    module and before its ``ModuleRef`` is detached — and the module is then freed a second time
    (``free(): double free detected``, a segmentation fault at exit: seen once in CI, and made
    to happen every time by raising right after that call, see the tests). The command line's
    handler therefore delivers an interrupt only once the lock is released.
    """
    lock_module = sys.modules.get("numba.core.compiler_lock")
    if lock_module is None:  # Numba not imported: nothing compiles
        return False
    try:
        return bool(lock_module.global_compiler_lock.is_locked())
    except Exception:  # another Numba's lock: do not stand in the interrupt's way
        return False


def reraise_interrupt(exc: BaseException, before: int | None = None) -> None:
    """Raise the interrupt hidden in ``exc``, if there is one: a ``KeyboardInterrupt`` raised
    by a signal handler inside Python code that C code called (Numba's compiled code unpickles
    its constants through ``numba.core.serialize._numba_unpickle``) comes back out of that C
    code as another exception, which a handler of ``Exception`` would take for an ordinary
    failure and so lose the Ctrl-C (seen: a Sec. V-D run finished with exit 0 after its
    interrupt). A ``KeyboardInterrupt`` in ``exc``'s chain (``__cause__`` / ``__context__``) is
    raised again, and so is, given ``before`` (:func:`interrupts` when the call began), an
    interrupt the command line's handler counted since then."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            raise e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    if before is not None and _INTERRUPTS[0] > before:
        raise KeyboardInterrupt from exc


def defer_interrupt() -> None:
    """Called by an interrupt handler inside a :func:`saving` section instead of raising."""
    _PENDING[0] = True


def note_interrupt() -> int:
    """Count a Ctrl-C (the command line's handler calls this); returns the count so far."""
    _INTERRUPTS[0] += 1
    return _INTERRUPTS[0]


def interrupts() -> int:
    """How many Ctrl-C's this process received through the command line's handler.

    An interrupt that arrives inside an import is re-raised by Python as another exception
    (e.g. ``RuntimeError: Error calling __set_name__``): a caller that sees an exception after
    an interrupt treats it as the interrupt.
    """
    return _INTERRUPTS[0]


def swallowed() -> None:
    """An interrupt was raised where Python cannot propagate it (a weakref callback, a
    finalizer during garbage collection: "Exception ignored in ..."): the command line
    delivers it again (see :func:`take_swallowed`)."""
    _SWALLOWED[0] = True


def take_swallowed() -> bool:
    """Whether a swallowed interrupt waits to be delivered again (cleared)."""
    out = _SWALLOWED[0]
    _SWALLOWED[0] = False
    return out
