"""The ``dtcbf`` command line.

Exit codes: 0 success; 1 an experiment failed (its reason on stderr); 2 bad arguments or
configuration (a one-line message, no traceback); 130 interrupted (partial results kept).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from ._version import __version__

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        self.exit(EXIT_USAGE, f"dtcbf: error: {message} (see 'dtcbf --help')\n")


def _parser() -> argparse.ArgumentParser:
    from .experiments import REGISTRY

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
        choices=[*REGISTRY, "all"],
        help="experiment to run: " + ", ".join(REGISTRY) + ", or all",
    )
    rep.add_argument("--out", default="results", type=Path, help="output folder (default: results)")
    rep.add_argument(
        "--format", default="png", choices=["png", "pdf", "svg"], help="figure format (default png)"
    )
    sub.add_parser("list", help="list the experiments")
    return p


def _reproduce(names: Sequence[str], out: Path, fmt: str) -> int:
    from .errors import DTCBFError
    from .experiments import get
    from .experiments.common import ExperimentInterrupted, format_table

    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print(
            "dtcbf: error: reproduce needs matplotlib; install with pip install 'dtcbf[experiments]'",
            file=sys.stderr,
        )
        return EXIT_USAGE
    if out.exists() and not out.is_dir():
        print(f"dtcbf: error: --out {out} exists and is not a folder", file=sys.stderr)
        return EXIT_USAGE
    status = EXIT_OK
    for name in names:
        t0 = time.perf_counter()
        try:
            result = get(name).run(out, fmt=fmt)
        except ExperimentInterrupted as exc:
            print(
                f"\ndtcbf: {name} interrupted; partial results kept in {out / name}",
                file=sys.stderr,
            )
            for f in exc.files:
                print(f"  {f}", file=sys.stderr)
            return EXIT_INTERRUPTED
        except KeyboardInterrupt:
            print(f"\ndtcbf: {name} interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
        except (DTCBFError, OSError, ValueError, ArithmeticError) as exc:
            print(f"dtcbf: {name} failed: {type(exc).__name__}: {exc}", file=sys.stderr)
            status = EXIT_FAILED
            continue
        s = result.summary
        print(f"== {name} ({time.perf_counter() - t0:.1f} s) -> {out / name}")
        print(format_table(s["runs"]))
        for c in s["claims"]:
            print(f"claim {c['id']}: {'HELD' if c['held'] else 'NOT HELD'} - {c['text']}")
            print(f"    {c['evidence']}")
        print()
    return status


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command is None:
        _parser().print_help()
        return EXIT_USAGE
    if args.command == "list":
        from .experiments import REGISTRY, get

        for name in REGISTRY:
            print(f"{name:<10} {getattr(get(name), 'DESCRIPTION', '')}")
        return EXIT_OK
    from .experiments import REGISTRY

    names = list(REGISTRY) if args.experiment == "all" else [args.experiment]
    return _reproduce(names, args.out, args.format)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
