"""The cases of ``dtcbf bench`` as a script (not run by the test suite; timings depend on the
machine). Same as ``dtcbf bench --out OUT``; see ``dtcbf.bench`` for what is measured.

Run: python benchmarks/bench.py [OUT] [--no-reproduce]
"""

from __future__ import annotations

import sys
from pathlib import Path

from dtcbf.bench import format_bench, run_bench


def main() -> None:
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    out = Path(args[0]) if args else Path("results")
    doc = run_bench(out, reproduce="--no-reproduce" not in sys.argv[1:])
    print(format_bench(doc))
    print(f"-> {out / 'bench.json'}")


if __name__ == "__main__":
    main()
