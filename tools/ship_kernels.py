"""Rebuild the shipped kernels (src/dtcbf/engines/compiled/shipped/).

    python tools/ship_kernels.py

Compiles the library's generic kernels and the paper's experiments' filters (``dtcbf warmup``)
in a fresh process for the baseline x86-64 CPU (``NUMBA_CPU_NAME=generic``) with empty caches
of its own, then replaces the shipped folder by what that process compiled and its manifest
(:mod:`dtcbf.engines.compiled.shipped`). Run it after changing any file the manifest lists
(``tests/test_shipped_kernels.py`` fails until then); it takes the time of one cold compile
(about a minute on 2 cores).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

_CHILD = """
import sys
from pathlib import Path
from dtcbf.engines.compiled import kernels  # noqa: F401 - the shipped models' kernels
from dtcbf.engines.compiled.warmup import warmup
from dtcbf.engines.compiled.shipped import export
report = warmup(experiments=True)
print("\\n".join(report.lines()))
print(export(Path(sys.argv[1])))
"""


def main() -> int:
    import dtcbf.engines.compiled.shipped as shipped

    target = shipped.FOLDER
    with tempfile.TemporaryDirectory() as tmp:
        staging = Path(tmp) / "shipped"
        staging.mkdir()
        env = dict(
            os.environ, NUMBA_CPU_NAME="generic", NUMBA_CACHE_DIR=str(Path(tmp) / "numba"),
            DTCBF_CACHE_DIR=str(Path(tmp) / "dtcbf"), DTCBF_NO_SHIPPED="1", DTCBF_QUIET="1",
        )  # fmt: skip
        env.pop("NUMBA_CPU_FEATURES", None)
        done = subprocess.run([sys.executable, "-c", _CHILD, str(staging)], env=env)
        if done.returncode != 0:
            return done.returncode
        old = target.with_name(target.name + ".old")
        if target.exists():
            target.rename(old)
        shutil.copytree(staging, target)
        shutil.rmtree(old, ignore_errors=True)
    size = sum(p.stat().st_size for p in target.rglob("*") if p.is_file())
    print(f"shipped kernels written to {target} ({size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
