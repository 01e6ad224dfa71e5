"""The ``dtcbf`` command line.

Exit codes: 0 success; 1 an experiment failed (its reason on stderr); 2 bad arguments or
configuration (a one-line message, no traceback); 130 interrupted (partial results kept).

The interrupt handler is installed on the first line of :func:`main`, before NumPy, SciPy or
Matplotlib are imported (``import dtcbf`` itself is light): a Ctrl-C at any moment gives one
line and exit 130. A Ctrl-C that arrives while results are being written is deferred until the
write is complete; a further one while the partial results are saved is acknowledged (the save
completes) and said on the same line.
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Sequence
from typing import Any

from .. import _interrupts as _io

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing (mypy reads the name)

if TYPE_CHECKING:  # pragma: no cover
    import argparse
    from pathlib import Path
    from typing import Any

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
MAX_MESSAGE = 300  # characters of an error's text on its one line
_MAX_CONFIG_BYTES = 16 * 2**20

_LONG_ARRAY = r"\[[^\[\]]{60,}\]"


def one_line(text: object, limit: int = MAX_MESSAGE) -> str:
    """``text`` on a single line: whitespace collapsed, long array reprs elided, length capped."""
    import re

    s = " ".join(str(text).split())
    s = re.sub(_LONG_ARRAY, lambda m: m.group(0)[:40].rstrip() + " ...]", s)
    return s if len(s) <= limit else s[: limit - 3].rstrip() + "..."


def _reason(exc: BaseException) -> str:
    return one_line(f"{type(exc).__name__}: {exc}")


def check_writable(out: Path) -> str | None:
    """Create ``out`` and write (then remove) a file in it; the problem, or ``None``."""
    import tempfile

    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".dtcbf-write-test.", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        return exc.strerror or str(exc)
    except RecursionError:  # pathlib creates parents recursively: a path thousands deep
        return "the path is nested too deeply to create"
    return None


def _parser() -> argparse.ArgumentParser:
    import argparse
    from pathlib import Path

    from .._version import __version__
    from ..experiments import EXTRA, REGISTRY

    class _Parser(argparse.ArgumentParser):
        def error(self, message: str) -> Any:  # one line, no usage dump
            self.exit(EXIT_USAGE, f"dtcbf: error: {message} (see 'dtcbf --help')\n")

    p = _Parser(
        prog="dtcbf",
        description="Discrete-time control barrier functions: reproduce the experiments of "
        "Xiong et al., 'Discrete-time Control Barrier Function: High-order case and Adaptive "
        "case' (IEEE TCYB 2023).",
    )
    p.add_argument("--version", action="version", version=f"dtcbf {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    rep = sub.add_parser(
        "reproduce",
        help="run a paper experiment and write figures, trajectories and summary.json",
        description="Run experiments; outputs go to OUT/<experiment>/.",
    )
    rep.add_argument(
        "experiment",
        choices=[*REGISTRY, *EXTRA, "all"],
        help="experiment to run: " + ", ".join(REGISTRY) + ", or all",
    )
    rep.add_argument("--out", default="results", type=Path, help="output folder (default: results)")
    rep.add_argument(
        "--format", default="png", choices=["png", "pdf", "svg"], help="figure format (default png)"
    )
    rep.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a setting (JSON value), e.g. --set arm.steps=500 --set p1_reading='\"exp(-8)\"'",
    )
    rep.add_argument(
        "--config", type=Path, help="JSON file of settings to override (applied before --set)"
    )
    bench = sub.add_parser(
        "bench",
        help="time the filter step on the benchmark cases, side by side with DAQP alone and "
        "SciPy SLSQP; writes OUT/bench.json",
    )
    bench.add_argument("--out", default="results", type=Path, help="output folder")
    bench.add_argument(
        "--cases", default="hocbf,adaptive,example1,unicycle",
        help="comma-separated cases (default: all of hocbf,adaptive,example1,unicycle)",
    )  # fmt: skip
    bench.add_argument(
        "--states", default=200, type=int, help="states sampled for the side-by-side timings"
    )
    bench.add_argument(
        "--no-reproduce", action="store_true", help="skip timing 'dtcbf reproduce all'"
    )
    bench.add_argument(
        "--no-batch", action="store_true",
        help="skip the throughput of batched closed loops (one process per CPU)",
    )  # fmt: skip
    bench.add_argument(
        "--no-robots",
        action="store_true",
        help="skip the robots' steps (Panda, UR5: the [robots] extra)",
    )
    sw = sub.add_parser(
        "sweep",
        help="run an experiment over a grid or a random sample of its settings; writes "
        "OUT/sweep.parquet (or .csv) and OUT/rows/",
    )
    sw.add_argument(
        "spec", type=Path,
        help='JSON file: {"experiment": ..., "grid": {key: [values]} or "sample": {key: [lo, hi]}'
        ', "n": .., "seed": .., "runs": [..], "settings": {key: value}}',
    )  # fmt: skip
    sw.add_argument("--out", default="results/sweep", type=Path, help="output folder")
    sw.add_argument("--workers", type=int, default=None, help="processes (default: one per CPU)")
    sw.add_argument(
        "--resume", action="store_true", help="keep the rows already in OUT/rows, run the rest"
    )
    sw.add_argument(
        "--scheduler", default=None, metavar="ADDRESS",
        help="run the points on this Dask scheduler (e.g. tcp://host:8786) instead of locally",
    )  # fmt: skip
    warm = sub.add_parser("warmup", help="compile the library's kernels and the experiments' "
                          "filters ahead of time (once per machine)")  # fmt: skip
    warm.add_argument("--no-experiments", action="store_true", help="the library's kernels only")
    sub.add_parser("list", help="list the experiments")
    show = sub.add_parser("config", help="print an experiment's default settings as JSON")
    show.add_argument("experiment", choices=[*REGISTRY, *EXTRA])
    return p


def load_overrides(config_file: Path | None, items: Sequence[str], label: str = "--config") -> dict:
    import json

    from ..errors import ConfigError
    from ..experiments.common import merge_settings, parse_assignments

    data: dict = {}
    if config_file is not None:
        try:
            with open(config_file, "rb") as fh:  # bounded: --config /dev/zero must not hang
                raw = fh.read(_MAX_CONFIG_BYTES + 1)
        except OSError as exc:
            raise ConfigError(f"{label} {config_file}: cannot read it ({exc.strerror})") from exc
        if len(raw) > _MAX_CONFIG_BYTES:
            raise ConfigError(
                f"{label} {config_file}: larger than {_MAX_CONFIG_BYTES // 2**20} MiB; "
                "a settings file is a small JSON object"
            )
        try:
            data = json.loads(raw.decode())
        except (ValueError, RecursionError) as exc:  # JSONDecodeError, not UTF-8, too deep
            raise ConfigError(f"{label} {config_file}: not valid JSON ({exc})") from exc
        if not isinstance(data, dict):
            raise ConfigError(f"{label} {config_file}: expected a JSON object of settings")

    return merge_settings(data, parse_assignments(items))


def _reproduce(names: Sequence[str], out: Path, fmt: str, overrides: dict) -> int:
    """Run the experiments ``names``.

    Exit codes: 2 for a bad configuration, found before any step is simulated (a
    ``ConfigError`` from the settings, or a ``ValidationError`` while the experiment builds its
    systems and filters); 1 when a run fails while running (``ExperimentFailed``: its partial
    results are kept) or anything else goes wrong; 130 on Ctrl-C. Every message is one line.
    """
    code = _check_reproduce_output(out)
    if code is not None:
        return code
    configs = _reproduce_configs(names, overrides)
    if isinstance(configs, int):
        return configs
    problem = check_writable(out)
    if problem is not None:
        print(
            f"dtcbf: error: --out {one_line(out, 80)}: cannot create or write to it ({problem})",
            file=sys.stderr,
        )
        return EXIT_USAGE
    status = EXIT_OK
    for name in names:
        code = _reproduce_one(name, out, configs[name], fmt)
        if code == EXIT_FAILED:  # the next experiment still runs
            status = EXIT_FAILED
        elif code != EXIT_OK:
            return code
    return status


def _check_reproduce_output(out: Path) -> int | None:
    """Matplotlib installed and ``--out`` not a file; else the message printed, the exit code."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print(
            "dtcbf: error: reproduce needs matplotlib; install with pip install 'dtcbf[experiments]'",
            file=sys.stderr,
        )
        return EXIT_USAGE
    try:
        not_a_folder = out.exists() and not out.is_dir()
    except OSError as exc:  # e.g. a name too long for the file system
        print(f"dtcbf: error: --out {one_line(out, 80)}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_USAGE
    if not_a_folder:
        print(f"dtcbf: error: --out {out} exists and is not a folder", file=sys.stderr)
        return EXIT_USAGE
    return None


def _reproduce_configs(names: Sequence[str], overrides: dict) -> dict[str, Any] | int:
    """Each experiment's configuration with ``overrides`` applied; or, at the first that fails,
    its message printed and the exit code."""
    from ..errors import ConfigError
    from ..experiments import get
    from ..experiments.common import apply_overrides

    configs = {}
    for name in names:
        module = get(name)
        try:
            configs[name] = (
                apply_overrides(module.Config(), overrides) if overrides else module.Config()
            )
        except ConfigError as exc:
            print(f"dtcbf: error: {name}: {one_line(exc)}", file=sys.stderr)
            return EXIT_USAGE
        except Exception as exc:  # not a diagnosed configuration error: still one line
            print(f"dtcbf: {name} failed: {_reason(exc)}", file=sys.stderr)
            return EXIT_FAILED
    return configs


def _reproduce_one(name: str, out: Path, config: Any, fmt: str) -> int:
    """Run the experiment ``name``, print its report (or its failure, on one line); the exit
    code (:func:`_reproduce`)."""
    import time
    import warnings

    from ..errors import DTCBFError, ValidationError
    from ..experiments import get
    from ..experiments.common import ExperimentFailed, ExperimentInterrupted, format_table

    t0 = time.perf_counter()
    # Numerical warnings of a diverging run would break the one-line report: the failure,
    # if any, says what went wrong; a run that succeeds reports its warnings on one line each.
    with warnings.catch_warnings(record=True) as caught:
        try:
            result = get(name).run(out, config=config, fmt=fmt)
        except ExperimentInterrupted as exc:
            print(
                f"\ndtcbf: {name} interrupted; partial results kept in {out / name}"
                + _acknowledged(),
                file=sys.stderr,
            )
            for f in exc.files:
                print(f"  {f}", file=sys.stderr)
            return EXIT_INTERRUPTED
        except KeyboardInterrupt:
            print(f"\ndtcbf: {name} interrupted" + _acknowledged(), file=sys.stderr)
            return EXIT_INTERRUPTED
        except ExperimentFailed as exc:
            kept = f"; partial results kept in {out / name}" if exc.files else ""
            where = f"run {exc.run!r}" if exc.run is not None else "concluding"
            print(f"dtcbf: {name} failed: {where}: {_reason(exc.error)}{kept}", file=sys.stderr)
            return EXIT_FAILED
        except ValidationError as exc:  # raised while building, before any step
            print(f"dtcbf: error: {name}: invalid configuration: {one_line(exc)}", file=sys.stderr)
            return EXIT_USAGE
        except (DTCBFError, OSError, ValueError, ArithmeticError) as exc:
            print(f"dtcbf: {name} failed: {_reason(exc)}", file=sys.stderr)
            return EXIT_FAILED
        except Exception as exc:  # anything else: still one line, no traceback
            if _io.interrupts():  # an interrupt re-raised as another error (an import)
                print(f"\ndtcbf: {name} interrupted" + _acknowledged(), file=sys.stderr)
                return EXIT_INTERRUPTED
            print(f"dtcbf: {name} failed: {_reason(exc)}", file=sys.stderr)
            return EXIT_FAILED
    seen = set()
    for w in caught:
        text = one_line(f"{w.category.__name__}: {w.message}")
        if text not in seen:
            seen.add(text)
            print(f"dtcbf: warning: {name}: {text}", file=sys.stderr)
    s = result.summary
    print(f"== {name} ({time.perf_counter() - t0:.1f} s) -> {out / name}")
    print(format_table(s["runs"]))
    for c in s["claims"]:
        print(f"claim {c['id']}: {'HELD' if c['held'] else 'NOT HELD'} - {c['text']}")
        print(f"    {c['evidence']}")
    print()
    return EXIT_OK


def _bench(args: argparse.Namespace) -> int:
    from ..bench import CASES, format_bench, run_bench

    cases = [c.strip() for c in str(args.cases).split(",") if c.strip()]
    unknown = [c for c in cases if c not in CASES]
    if unknown or not cases:
        print(
            f"dtcbf: error: --cases {args.cases!r}: unknown case(s) {unknown}; choose from "
            + ", ".join(CASES),
            file=sys.stderr,
        )
        return EXIT_USAGE
    if args.states < 1:
        print(f"dtcbf: error: --states {args.states}: give at least 1", file=sys.stderr)
        return EXIT_USAGE
    problem = check_writable(args.out)
    if problem is not None:
        print(f"dtcbf: error: --out {one_line(args.out, 80)}: {problem}", file=sys.stderr)
        return EXIT_USAGE
    doc = run_bench(
        args.out, cases=cases, states=args.states, reproduce=not args.no_reproduce,
        batch=not args.no_batch, robots=not args.no_robots, progress=lambda name: print(f"dtcbf bench: {name} ...", file=sys.stderr, flush=True),
    )  # fmt: skip
    print(format_bench(doc))
    print(f"-> {args.out / 'bench.json'}")
    return EXIT_OK


_REDELIVER_S = 0.002  # how soon a postponed interrupt is tried again


def _on_interrupt(signum: int, frame: object) -> None:
    """SIGINT (or SIGTERM): the first raises ``KeyboardInterrupt`` (deferred while results are written);
    the second is acknowledged, so the partial results it would cut short are saved; a third
    outside a save raises again (a way out should anything swallow the first)."""
    n = _io.note_interrupt()
    if _io.is_saving():
        _io.defer_interrupt()
        return
    if n == 2:
        return
    if _io.compiling():
        _later()
        return
    raise KeyboardInterrupt


def _later() -> None:
    """Deliver the interrupt again shortly, by SIGALRM (:func:`_on_redeliver`): raised inside a
    garbage-collection callback it would be lost, raised inside Numba's compiler it could make
    LLVM free a module twice (:func:`dtcbf._interrupts.compiling`)."""
    _io.swallowed()
    signal.setitimer(signal.ITIMER_REAL, _REDELIVER_S)


def _unraisable(previous: Any) -> Any:
    """A ``sys.unraisablehook`` for the command: an interrupt raised inside a callback Python
    cannot propagate it from (garbage collection's weakref callbacks, finalizers) is not printed
    ("Exception ignored in ...") but delivered again; anything else goes to ``previous``."""

    def hook(unraisable: Any) -> None:
        if isinstance(unraisable.exc_value, KeyboardInterrupt):
            _later()  # delivered again shortly after, outside the callback
            return
        previous(unraisable)

    return hook


def _on_redeliver(signum: int, frame: object) -> None:
    """SIGALRM after a swallowed or postponed interrupt: raise it, or postpone it again while
    results are written or Numba compiles. (Not deferred to the end of the save: a save
    entered after the interrupt was counted would take it for an extra one and drop it.)"""
    if not _io.take_swallowed():
        return
    if _io.is_saving() or _io.compiling():
        _later()
        return
    raise KeyboardInterrupt


def _acknowledged() -> str:
    n = _io.interrupts()
    return f" ({n - 1} further interrupt(s) acknowledged; the save completed)" if n > 1 else ""


def _quiet_stdout() -> None:
    """Point file descriptor 1 at /dev/null, so the interpreter's last flush cannot fail."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass


def console_main() -> int:
    """The ``dtcbf`` executable: :func:`main`, then SIGINT ignored while the interpreter exits
    (a Ctrl-C after the last line must not turn exit status 0 into death by signal)."""
    return main(_restore_handler=False)


def main(argv: Sequence[str] | None = None, *, _restore_handler: bool = True) -> int:
    """Run the command line; returns the exit code (see the module docstring)."""
    try:  # SIGTERM (a scheduler's or `kill`'s stop) is handled like Ctrl-C
        previous = signal.signal(signal.SIGINT, _on_interrupt)
        previous_term = signal.signal(signal.SIGTERM, _on_interrupt)
    except ValueError:  # not the main thread (an embedding application): keep its handler
        previous = previous_term = None
    previous_hook = sys.unraisablehook
    previous_alarm = None
    if previous is not None and hasattr(signal, "SIGALRM"):
        previous_alarm = signal.signal(signal.SIGALRM, _on_redeliver)
        sys.unraisablehook = _unraisable(previous_hook)
    try:
        try:
            code = _main(argv)
            if _io.take_swallowed():  # postponed, and the command ended before its delivery
                raise KeyboardInterrupt
        except KeyboardInterrupt as exc:  # its text, if any, says what was kept
            detail = f"; {one_line(exc)}" if str(exc) else ""
            print("\ndtcbf: interrupted" + detail + _acknowledged(), file=sys.stderr)
            code = EXIT_INTERRUPTED
        except Exception:
            # an interrupt that arrived inside an import comes back as another error (NumPy's
            # C extensions turn it into ImportError, Matplotlib's classes into RuntimeError)
            if not _io.interrupts():
                raise
            print("\ndtcbf: interrupted" + _acknowledged(), file=sys.stderr)
            code = EXIT_INTERRUPTED
        try:
            if sys.stdout is not None:  # None when started with stdout closed (>&-)
                sys.stdout.flush()
        except BrokenPipeError:  # e.g. piped into head: not an error
            _quiet_stdout()
        except OSError as exc:  # e.g. stdout on a full disk
            _quiet_stdout()
            print(f"dtcbf: error: cannot write to standard output ({exc.strerror or exc})",
                  file=sys.stderr)  # fmt: skip
            code = code or EXIT_FAILED
        return code
    except BrokenPipeError:
        _quiet_stdout()
        return EXIT_OK
    except OSError as exc:
        if exc.errno is None or getattr(exc, "filename", None) is not None:
            raise
        _quiet_stdout()
        print(f"dtcbf: error: cannot write to standard output ({exc.strerror or exc})",
              file=sys.stderr)  # fmt: skip
        return EXIT_FAILED
    finally:
        sys.unraisablehook = previous_hook
        if previous_alarm is not None:
            signal.setitimer(signal.ITIMER_REAL, 0.0)
            signal.signal(signal.SIGALRM, previous_alarm)
        if previous is not None:
            signal.signal(signal.SIGINT, previous if _restore_handler else signal.SIG_IGN)
            signal.signal(signal.SIGTERM, previous_term if _restore_handler else signal.SIG_IGN)


def _main(argv: Sequence[str] | None) -> int:
    args = _parser().parse_args(argv)
    if args.command is None:
        _parser().print_help()
        return EXIT_USAGE
    if args.command == "list":
        from ..experiments import EXTRA, REGISTRY, get

        for name in [*REGISTRY, *EXTRA]:
            print(f"{name:<10} {getattr(get(name), 'DESCRIPTION', '')}")
        return EXIT_OK
    if args.command == "config":
        import dataclasses
        import json

        from ..experiments import get
        from ..experiments.common import finite_or_none

        cfg = get(args.experiment).Config()
        print(json.dumps(finite_or_none(dataclasses.asdict(cfg)), indent=2))
        return EXIT_OK
    if args.command == "warmup":
        from ..engines.compiled.warmup import warmup

        print("\n".join(warmup(experiments=not args.no_experiments).lines()))
        return EXIT_OK
    if args.command == "bench":
        return _bench(args)
    if args.command == "sweep":
        from .sweep import run_sweep

        return run_sweep(args)
    from ..errors import ConfigError
    from ..experiments import REGISTRY

    names = list(REGISTRY) if args.experiment == "all" else [args.experiment]
    try:
        overrides = load_overrides(args.config, args.overrides)
    except ConfigError as exc:
        print(f"dtcbf: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return _reproduce(names, args.out, args.format, overrides)
