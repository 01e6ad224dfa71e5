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
from typing import NoReturn

from ._version import __version__

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, no usage dump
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
    sub.add_parser("list", help="list the experiments")
    show = sub.add_parser("config", help="print an experiment's default settings as JSON")
    show.add_argument("experiment", choices=list(REGISTRY))
    return p


def _load_overrides(config_file: Path | None, items: Sequence[str]) -> dict:
    import json

    from .errors import ConfigError
    from .experiments.common import parse_assignments

    data: dict = {}
    if config_file is not None:
        try:
            data = json.loads(config_file.read_text())
        except OSError as exc:
            raise ConfigError(f"--config {config_file}: cannot read it ({exc.strerror})") from exc
        except json.JSONDecodeError as exc:
            raise ConfigError(f"--config {config_file}: not valid JSON ({exc})") from exc
        if not isinstance(data, dict):
            raise ConfigError(f"--config {config_file}: expected a JSON object of settings")

    def merge(a: dict, b: dict) -> dict:
        out = dict(a)
        for k, v in b.items():
            out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
        return out

    return merge(data, parse_assignments(items))


def _reproduce(names: Sequence[str], out: Path, fmt: str, overrides: dict) -> int:
    from .errors import ConfigError, DTCBFError, ValidationError
    from .experiments import get
    from .experiments.common import ExperimentInterrupted, apply_overrides, format_table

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
    configs = {}
    for name in names:
        module = get(name)
        try:
            configs[name] = (
                apply_overrides(module.Config(), overrides) if overrides else module.Config()
            )
        except ConfigError as exc:
            print(f"dtcbf: error: {name}: {exc}", file=sys.stderr)
            return EXIT_USAGE
    status = EXIT_OK
    for name in names:
        t0 = time.perf_counter()
        try:
            result = get(name).run(out, config=configs[name], fmt=fmt)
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
        except ValidationError as exc:
            print(f"dtcbf: error: {name}: invalid configuration: {exc}", file=sys.stderr)
            return EXIT_USAGE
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
    try:
        return _main(argv)
    except BrokenPipeError:  # e.g. piped into head
        return EXIT_OK


def _main(argv: Sequence[str] | None) -> int:
    args = _parser().parse_args(argv)
    if args.command is None:
        _parser().print_help()
        return EXIT_USAGE
    if args.command == "list":
        from .experiments import REGISTRY, get

        for name in REGISTRY:
            print(f"{name:<10} {getattr(get(name), 'DESCRIPTION', '')}")
        return EXIT_OK
    if args.command == "config":
        import dataclasses
        import json

        from .experiments import get
        from .experiments.common import finite_or_none

        cfg = get(args.experiment).Config()
        print(json.dumps(finite_or_none(dataclasses.asdict(cfg)), indent=2))
        return EXIT_OK
    from .errors import ConfigError
    from .experiments import REGISTRY

    names = list(REGISTRY) if args.experiment == "all" else [args.experiment]
    try:
        overrides = _load_overrides(args.config, args.overrides)
    except ConfigError as exc:
        print(f"dtcbf: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return _reproduce(names, args.out, args.format, overrides)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
