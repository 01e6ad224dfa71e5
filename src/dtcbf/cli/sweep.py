"""``dtcbf sweep SPEC``: a parameter sweep from a JSON spec (:func:`dtcbf.sim.sweeps.sweep`).

Bad specs, settings and folders are one line and exit 2, before any run; a sweep that fails
while running is one line and exit 1; Ctrl-C is one line naming where the finished rows are
and the ``--resume`` that finishes the sweep (exit 130).
"""

from __future__ import annotations

import contextlib
import logging
import sys
from collections.abc import Iterator
from typing import TYPE_CHECKING

from . import (
    EXIT_FAILED,
    EXIT_OK,
    EXIT_USAGE,
    MAX_MESSAGE,
    check_writable,
    load_overrides,
    one_line,
)

if TYPE_CHECKING:  # pragma: no cover
    import argparse

__all__ = ["run_sweep", "SWEEP_KEYS", "SCHEDULER_TIMEOUT_S"]

SWEEP_KEYS = ("experiment", "grid", "sample", "n", "seed", "runs", "settings")
SCHEDULER_TIMEOUT_S = 30  # how long --scheduler waits to connect


def run_sweep(args: argparse.Namespace) -> int:
    """The ``sweep`` command (module docstring); its exit code."""
    from ..errors import ConfigError, DTCBFError
    from ..sim.sweeps import sweep

    try:
        spec = load_overrides(args.spec, [], label="sweep spec")
        unknown = [k for k in spec if k not in SWEEP_KEYS]
        if unknown or "experiment" not in spec:
            raise ConfigError(
                f"{args.spec}: "
                + (f"unknown keys {unknown}" if unknown else "no experiment")
                + f"; a sweep spec has {', '.join(SWEEP_KEYS)}"
            )
        if args.workers is not None and args.workers < 1:
            raise ConfigError(f"--workers {args.workers}: give at least 1")
        problem = check_writable(args.out)
        if problem is not None:
            raise ConfigError(f"--out {one_line(args.out, 80)}: {problem}")
        client = None
        if args.scheduler is not None:
            try:
                from distributed import Client
            except ImportError as exc:
                raise ConfigError(
                    "--scheduler needs dask.distributed: pip install 'dtcbf[dask]'"
                ) from exc
            try:
                client = Client(args.scheduler, timeout=SCHEDULER_TIMEOUT_S)
            except Exception as exc:  # noqa: BLE001 - unreachable, refused, a bad address
                raise ConfigError(
                    f"--scheduler {args.scheduler}: cannot connect ({type(exc).__name__}: {exc})"
                ) from exc
        try:
            with _quiet_dask(client is not None):
                result = sweep(
                    spec.pop("experiment"), **spec, out=args.out, workers=args.workers,
                    resume=args.resume, client=client,
                )  # fmt: skip
        except KeyboardInterrupt as exc:
            raise _interrupted(args) from exc
        finally:
            if client is not None:
                with _quiet_dask(True), contextlib.suppress(Exception):
                    client.close()
    except ConfigError as exc:
        print(f"dtcbf: error: {one_line(exc, MAX_MESSAGE)}", file=sys.stderr)
        return EXIT_USAGE
    except DTCBFError as exc:
        print(f"dtcbf: sweep failed: {one_line(exc, MAX_MESSAGE)}", file=sys.stderr)
        return EXIT_FAILED
    except TypeError as exc:  # a spec value of the wrong kind (e.g. "n": "ten")
        print(f"dtcbf: error: {args.spec}: {one_line(exc, MAX_MESSAGE)}", file=sys.stderr)
        return EXIT_USAGE
    print(
        f"{len(result.rows)} rows ({result.computed} points run, {result.resumed} resumed) "
        f"-> {result.table}"
    )
    return EXIT_OK


def _interrupted(args: argparse.Namespace) -> KeyboardInterrupt:
    """The interrupt, with where the finished rows are and how to finish the sweep (the
    command line prints it on its one line)."""
    rows = args.out / "rows"
    if not rows.is_dir():
        return KeyboardInterrupt()
    return KeyboardInterrupt(
        f"the finished points' rows are in {rows}; run the same command with --resume to "
        "finish the sweep"
    )


@contextlib.contextmanager
def _quiet_dask(on: bool) -> Iterator[None]:
    """``distributed``'s loggers silenced (``on``): a lost worker or scheduler is the sweep's
    one line, not the cluster's tracebacks on stderr."""
    if not on:
        yield
        return
    loggers = [logging.getLogger(n) for n in ("distributed", "tornado", "asyncio")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)
