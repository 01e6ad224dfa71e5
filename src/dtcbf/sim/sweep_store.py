"""A sweep's folder on disk: the spec it belongs to, and one row file per finished point.

``DIR/sweep.json`` (the manifest) records the sweep's identity: the experiment, the spec that
decides its rows (the grid, or the sample with its ``n`` and ``seed``; the runs kept; the fixed
settings), a digest of the points they give, the dtcbf version, and the hash of all of these.
``DIR/rows/NNNNNN.json`` holds point ``NNNNNN``'s rows with that hash. Both are written
atomically (a reader sees the old file or the new one).

``resume`` keeps the rows already there only when they are this sweep's: the manifest's hash
equals the new spec's (otherwise one :class:`~dtcbf.errors.ConfigError` naming what changed),
and every row file passes :func:`checked_rows` -- a regular file of plausible size, JSON, the
same hash, experiment, point and cells, one row per expected run in the runs' order, every
column the rows have and no other, each of its type. A file that fails is refused, naming it
and what is wrong (delete it to have that point run again): nothing stale, foreign or damaged
reaches the table. Files whose names are not row names (an interrupted write's temporary
``.NNNNNN.json.*.tmp``) are not read.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .._version import __version__
from ..errors import ConfigError, DTCBFError, short_repr
from ..io import atomic_write, write_json

__all__ = ["FORMAT", "SweepStore", "spec_identity", "checked_rows", "ROW_COLUMNS", "unwritable"]

FORMAT = 1  # the layout of the manifest and the row files
MAX_ROW_FILE_BYTES = 4 * 2**20  # a point's rows take a few kB: larger is not a row file
_ROW_NAME = re.compile(r"^(\d{6})\.json$")

#: Every row's columns (besides ``point``, the point's cells and ``min_barrier.<h>``) and the
#: types their values may have (``None``: not finite, or not defined for the run).
ROW_COLUMNS: dict[str, tuple[type, ...]] = {
    "run": (str,),
    "adaptive": (bool,),
    "steps": (int,),
    "infeasible_steps": (int,),
    "first_infeasible_step": (int, type(None)),
    "max_violation": (int, float, type(None)),
    "max_input_violation": (int, float, type(None)),
    "mean_intervention": (int, float, type(None)),
    "max_intervention": (int, float, type(None)),
    "solve_time_us.median": (int, float, type(None)),
    "solve_time_us.p99": (int, float, type(None)),
}
_NUMBER = (int, float, type(None))


def _plain(value: Any) -> Any:
    """``value`` as JSON data, dict keys sorted (NumPy arrays and scalars as lists, numbers)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "tolist"):  # a NumPy array or scalar
        return _plain(value.tolist())
    return value


def _digest(data: Any) -> str:
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), default=repr)
    return hashlib.sha256(text.encode()).hexdigest()


def spec_identity(
    experiment: str, grid: Any, sample: Any, n: Any, seed: Any, runs: Sequence[str] | None,
    settings: dict[str, Any], cells: list[dict[str, Any]],
) -> dict[str, Any]:  # fmt: skip
    """The manifest of a sweep (module docstring): what decides its rows, and their hash.
    ``settings`` nested (``{"arm": {"steps": 50}}`` however it was spelled); ``n`` and
    ``seed`` are kept with a sample only (a grid does not read them); ``cells`` are the
    points as table cells."""
    spec: dict[str, Any] = {"experiment": experiment, "settings": _plain(settings)}
    spec["runs"] = None if runs is None else list(runs)
    if grid is not None:
        spec["grid"] = _plain(grid)
    if sample is not None:
        spec.update(sample=_plain(sample), n=_plain(n), seed=_plain(seed))
    spec["points"] = {"count": len(cells), "digest": _digest(cells)}
    spec["dtcbf"] = __version__
    return {"format": FORMAT, "spec": spec, "spec_hash": _digest(spec)}


def _changes(old: Any, new: Any, prefix: str = "") -> list[str]:
    """What differs between two specs, key by key (``settings.arm.steps: 200 -> 50``)."""
    if isinstance(old, dict) and isinstance(new, dict):
        out: list[str] = []
        for k in sorted(set(old) | set(new)):
            a, b = old.get(k, "(none)"), new.get(k, "(none)")
            if a != b:
                out += _changes(a, b, f"{prefix}{k}.")
        return out
    return [f"{prefix.rstrip('.')}: {short_repr(old, 40)} -> {short_repr(new, 40)}"]


class SweepStore:
    """The folder ``folder`` of the sweep with manifest ``identity``, points ``cells`` and the
    runs expected at each point, ``runs_at[i]`` (in order)."""

    def __init__(
        self, folder: Path, identity: dict[str, Any], cells: list[dict[str, Any]],
        runs_at: list[list[str]],
    ) -> None:  # fmt: skip
        self.folder, self.identity, self.cells, self.runs_at = folder, identity, cells, runs_at
        self.rows_dir = folder / "rows"
        self.manifest = folder / "sweep.json"

    def path(self, i: int) -> Path:
        return self.rows_dir / f"{i:06d}.json"

    def open(self, resume: bool) -> dict[int, list[dict[str, Any]]]:
        """The folder made ready for this sweep; the rows of the points already finished
        (``resume``), each file checked. Refuses a folder with rows unless ``resume``, and
        rows of another spec or damaged ones (module docstring)."""
        try:
            self.rows_dir.mkdir(parents=True, exist_ok=True)
            found = self._row_files()
        except OSError as exc:
            raise ConfigError(f"cannot use {self.rows_dir}: {exc.strerror or exc}") from exc
        if found and not resume:
            first = self.path(min(found))
            raise ConfigError(
                f"{first} exists (a previous sweep's row); pass resume=True (--resume) to keep "
                "the rows there, or a new folder"
            )
        if found:
            self._same_spec()
        done = {}
        for i in sorted(found):
            done[i] = checked_rows(
                self.path(i), i, self.identity["spec_hash"], self.identity["spec"]["experiment"],
                self.cells[i], self.runs_at[i],
            )  # fmt: skip
        try:
            write_json(self.manifest, self.identity)
        except OSError as exc:
            raise ConfigError(f"cannot write {self.manifest}: {exc.strerror or exc}") from exc
        return done

    def _row_files(self) -> set[int]:
        """The indices of ``rows/``'s row files (refusing those beyond the sweep's points)."""
        found = set()
        for entry in self.rows_dir.iterdir():
            m = _ROW_NAME.match(entry.name)
            if m is None:
                continue  # not a row file's name (a temporary file of an interrupted write)
            i = int(m.group(1))
            if i >= len(self.cells):
                raise ConfigError(
                    f"{entry} is not a point of this sweep (it has {len(self.cells)} points, "
                    f"0 to {len(self.cells) - 1}): a row of another sweep; use a new folder"
                )
            found.add(i)
        return found

    def _same_spec(self) -> None:
        """Refuse rows without this sweep's manifest, naming what changed."""
        where = self.manifest
        if not where.exists():
            raise ConfigError(
                f"{self.rows_dir} holds rows but {where.name} is missing (rows of an older "
                "dtcbf or of another program): they cannot be told to be this sweep's; use a "
                "new folder"
            )
        old = _read_json(where, "the sweep's manifest")
        if not isinstance(old, dict) or not isinstance(old.get("spec"), dict):
            raise ConfigError(f"{where} is not a sweep manifest (no spec); use a new folder")
        if old.get("spec_hash") == self.identity["spec_hash"] and old.get("format") == FORMAT:
            if _digest(old["spec"]) == old["spec_hash"]:
                return
            raise ConfigError(f"{where} was edited (its spec does not match its hash); use a new folder")  # fmt: skip
        changed = _changes(old["spec"], self.identity["spec"]) or ["the manifest's format"]
        raise ConfigError(
            f"{self.folder} holds rows of another sweep spec ({'; '.join(changed[:6])}"
            f"{'; ...' if len(changed) > 6 else ''}); --resume keeps rows of the same spec "
            "only: rerun the same spec, or use a new folder for this one"
        )

    def write(self, i: int, rows: list[dict[str, Any]]) -> None:
        """Point ``i``'s rows, atomically."""
        doc = {
            "format": FORMAT, "spec_hash": self.identity["spec_hash"],
            "experiment": self.identity["spec"]["experiment"], "point": i,
            "cells": self.cells[i], "rows": rows,
        }  # fmt: skip
        text = json.dumps(doc)
        try:
            atomic_write(self.path(i), lambda fh: fh.write(text.encode()))
        except OSError as exc:
            raise unwritable(self.path(i), exc) from exc


def unwritable(path: Path, exc: OSError) -> DTCBFError:
    """The one-line error of a row file or table that could not be written (a full disk, a
    read-only folder): what, why, and that the rows written so far are kept."""
    return DTCBFError(
        f"cannot write {path} ({exc.strerror or exc}): free space or fix the folder's "
        "permissions, then run the sweep again with --resume (the rows written are kept)"
    )


def _read_json(path: Path, what: str) -> Any:
    """``path``'s JSON, refusing what is not a regular file of plausible size or not JSON."""
    if path.is_symlink():
        raise ConfigError(f"{path} is a symbolic link, not {what} written by dtcbf; delete it")
    if not path.is_file():
        raise ConfigError(f"{path} is not a regular file ({what}); delete it")
    size = path.stat().st_size
    if size > MAX_ROW_FILE_BYTES:
        raise ConfigError(f"{path} has {size} bytes, too large for {what}; delete it")
    try:
        return json.loads(path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        why = str(exc).splitlines()[0][:80]
        raise ConfigError(
            f"{path} is damaged ({what} that is not JSON: {why}); delete it to run its point again"
        ) from None


def checked_rows(
    path: Path, i: int, spec_hash: str, experiment: str, cells: dict[str, Any],
    runs: list[str],
) -> list[dict[str, Any]]:  # fmt: skip
    """The rows of point ``i`` in ``path``, refused (naming the file and what is wrong) unless
    the file is this sweep's and well formed (module docstring)."""
    doc = _read_json(path, f"point {i}'s rows")

    def bad(why: str) -> ConfigError:
        return ConfigError(f"{path} {why}; delete it to run point {i} again")

    keys = {"format", "spec_hash", "experiment", "point", "cells", "rows"}
    if not isinstance(doc, dict) or set(doc) != keys:
        got = sorted(doc) if isinstance(doc, dict) else type(doc).__name__
        raise bad(f"is not a row file of this dtcbf (its keys: {short_repr(got, 60)})")
    if doc["spec_hash"] != spec_hash or doc["experiment"] != experiment:
        raise bad("belongs to another sweep (its spec hash differs from sweep.json's)")
    if doc["point"] != i or type(doc["point"]) is not int or doc["cells"] != cells:
        raise bad(f"is not point {i}'s (point {short_repr(doc['point'], 20)})")
    rows = doc["rows"]
    if (
        not isinstance(rows, list)
        or [r.get("run") if isinstance(r, dict) else r for r in rows] != runs
    ):
        got = (
            [r.get("run") for r in rows if isinstance(r, dict)] if isinstance(rows, list) else rows
        )
        raise bad(f"has the runs {short_repr(got, 60)}; this point has {runs}")
    for r in rows:
        _check_row(r, i, cells, bad)
    return rows


def _check_row(r: dict[str, Any], i: int, cells: dict[str, Any], bad: Any) -> None:
    """One row's columns and types (:data:`ROW_COLUMNS`, the point's cells, minima)."""
    if r.get("point") != i or type(r.get("point")) is not int:
        raise bad(f"has a row of point {short_repr(r.get('point'), 20)} (run {r['run']!r})")
    for k, v in cells.items():
        if k not in r or r[k] != v:
            raise bad(f"has run {r['run']!r} with {k} = {short_repr(r.get(k), 30)}, not {v!r}")
    missing = [c for c in ROW_COLUMNS if c not in r]
    if missing:
        raise bad(f"has run {r['run']!r} without the column{'s' * (len(missing) > 1)} {missing}")
    for k, v in r.items():
        if k == "point" or k in cells:
            continue
        kinds = ROW_COLUMNS.get(k, _NUMBER if k.startswith("min_barrier.") else None)
        if kinds is None:
            raise bad(f"has run {r['run']!r} with a column {k!r} that sweep rows do not have")
        wrong = not isinstance(v, kinds) or (isinstance(v, bool) and bool not in kinds)
        if wrong or (isinstance(v, float) and not math.isfinite(v)):
            names = " or ".join("null" if t is type(None) else t.__name__ for t in kinds)
            raise bad(f"has run {r['run']!r} with {k} = {short_repr(v, 30)} (expected {names})")
