"""Reading a saved trajectory safely: every ``.npy`` header of an ``.npz`` archive is checked
before any array is decompressed.

:meth:`~dtcbf.Trajectory.load` calls :func:`check_members` on the archive's
:class:`zipfile.ZipFile`. It reads the header of each member the trajectory will use (a few
hundred bytes each) and refuses, with :class:`BadFile` naming the member:

- a dtype that is not the member's kind: real numbers (float, int or bool) for ``t``, ``x``,
  ``u``, ``u_nom``, ``solve_time`` and the ``barriers/``, ``values/``, ``constraints/`` and
  ``extras/`` arrays; bool for ``feasible``; text (``str``) for ``status``, ``policy``,
  ``diagnosis``, ``gave_way`` and ``meta`` -- so no complex, string or object array loads;
- shapes that do not make one trajectory of ``N`` steps (``t`` ``(N + 1,)``, ``x``
  ``(N + 1, nx)``, ``u`` ``(N, nu)``, the per-step arrays ``N`` rows, ``barriers/`` ``N + 1``);
- a size the member cannot hold: more bytes than its uncompressed size in the archive's
  directory, or than :data:`DEFLATE_RATIO` times its compressed size (deflate expands at most
  ~1032:1), or a compression other than stored or deflate (``Trajectory.save`` writes deflate);
- arrays whose declared bytes, all together, exceed the memory available.

A file written by ``Trajectory.save`` always passes: its headers are what NumPy wrote for the
arrays it holds. A member that passes can still be damaged further in (a checksum, a broken
stream): NumPy's error then says so while reading it, within the declared size.
"""

from __future__ import annotations

import math
import os
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["BadFile", "check_members", "DEFLATE_RATIO"]

# Deflate's ceiling is ~1032:1 (258 bytes per 2-bit code); 1100 leaves room for small streams.
DEFLATE_RATIO = 1100
# Below this many declared bytes in all, the memory available is not read.
_SMALL = 16 * 2**20

_NUMBERS = ("t", "x", "u", "u_nom", "solve_time")
_TEXT = ("status", "policy", "diagnosis", "gave_way", "meta")
_PER_STEP = ("u_nom", "feasible", "status", "policy", "solve_time", "diagnosis", "gave_way")
_KINDS = {"number": "biuf", "flag": "b", "text": "U"}
_WANT = {
    "number": "real numbers (float, int or bool); convert it (e.g. np.real or astype(float))",
    "flag": "bool, one True/False per step; convert it (e.g. astype(bool) where meaningful)",
    "text": "text (str); convert it (e.g. astype(str))",
}


class BadFile(Exception):
    """Internal: a file read by :meth:`Trajectory.load` is not a saved trajectory."""


@dataclass(frozen=True)
class _Header:
    """One member's ``.npy`` header: the array it declares and where its data starts."""

    name: str
    shape: tuple[int, ...]
    dtype: np.dtype
    offset: int

    @property
    def nbytes(self) -> int:
        return math.prod(self.shape) * self.dtype.itemsize  # Python ints: no overflow


def _role(key: str, groups: Sequence[str]) -> str | None:
    """What ``Trajectory.load`` reads member ``key`` as (``None``: not read at all)."""
    if key in _NUMBERS or ("/" in key and key.split("/", 1)[0] in groups):
        return "number"
    if key == "feasible":
        return "flag"
    return "text" if key in _TEXT else None


def _header(zf: zipfile.ZipFile, info: zipfile.ZipInfo) -> _Header:
    """The header of member ``info``, read without decompressing its data."""
    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
        raise BadFile(
            f"its member {info.filename} uses compression method {info.compress_type}, not "
            "deflate or none as Trajectory.save writes; re-save it with Trajectory.save"
        )
    try:
        with zf.open(info) as fh:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
            elif version == (2, 0):
                shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
            else:
                raise ValueError(f".npy format version {version[0]}.{version[1]}, not 1.0 or 2.0")
            if any(int(d) < 0 for d in shape):
                raise ValueError(f"negative dimension in shape {shape}")
            offset = fh.tell()
    except Exception as exc:  # noqa: BLE001 - whatever a damaged or foreign member raises
        raise BadFile(
            f"its member {info.filename} is not a readable .npy array "
            f"({type(exc).__name__}: {exc}); re-save the trajectory with Trajectory.save"
        ) from None
    return _Header(info.filename, tuple(int(d) for d in shape), dtype, offset)


def _file_size(zf: zipfile.ZipFile) -> str:
    try:
        return f"{os.fstat(zf.fp.fileno()).st_size:,} bytes"  # type: ignore[union-attr]
    except (AttributeError, OSError, ValueError):
        return "unknown size"


def _check_size(zf: zipfile.ZipFile, info: zipfile.ZipInfo, head: _Header) -> None:
    """Refuse a member whose declared array is larger than the data it can hold."""
    ceiling = info.compress_size
    if info.compress_type == zipfile.ZIP_DEFLATED:
        ceiling *= DEFLATE_RATIO
    holds = min(info.file_size, ceiling) - head.offset
    if head.nbytes > holds:
        raise BadFile(
            f"its member {info.filename} declares shape {head.shape} of {head.dtype} "
            f"({head.nbytes:,} bytes) but can hold at most {max(holds, 0):,} bytes of data "
            f"({info.compress_size:,} bytes compressed, in a file of {_file_size(zf)}): it is "
            "damaged or crafted; re-save the trajectory with Trajectory.save"
        )


def _check_dtype(key: str, role: str, head: _Header) -> None:
    if head.dtype.kind not in _KINDS[role]:
        raise BadFile(f"{key} has dtype {head.dtype}; it must hold {_WANT[role]}")


def _check_shapes(heads: dict[str, _Header], groups: Sequence[str]) -> int:
    """The number of steps ``N`` the members' shapes agree on."""
    t, x, u = heads["t"].shape, heads["x"].shape, heads["u"].shape
    if len(x) != 2 or len(u) != 2:
        raise BadFile(f"x has shape {x} and u {u}; both must be 2-D")
    n = u[0]
    if x[0] != n + 1 or t != (n + 1,):
        raise BadFile(
            f"t has shape {t}, x {x} and u {u}: they must hold N + 1 times and states for N inputs"
        )
    for key in _PER_STEP:
        if key in heads and heads[key].shape[:1] != (n,):
            raise BadFile(f"{key} has shape {heads[key].shape}, expected {n} steps")
    for key, head in heads.items():
        g = key.split("/", 1)[0]
        want = n + 1 if g == "barriers" else n
        if "/" in key and g in groups and head.shape[:1] != (want,):
            raise BadFile(f"{key} has shape {head.shape}, expected {want} rows")
    return n


def check_members(
    zf: zipfile.ZipFile, groups: Sequence[str], available: Callable[[], int | None]
) -> int:
    """Check the headers of the trajectory's members in ``zf`` (the module's rules), without
    decompressing their data; return the number of steps ``N``.

    Args:
        zf: the archive (``NpzFile.zip``); it must hold ``t``, ``x`` and ``u``.
        groups: the group prefixes read as numbers (``"barriers"``, ...).
        available: the bytes of memory available now (``None``: unknown), called only when
            the arrays declare more than 16 MiB in all.

    Raises:
        BadFile: naming the member and what is wrong with it.
    """
    heads: dict[str, _Header] = {}
    # np.load reads key "x" from a member named "x" when there is one, else "x.npy"; of
    # members of one name, the last: check every candidate, keep the one that is read
    infos = sorted(zf.infolist(), key=lambda i: not i.filename.endswith(".npy"))
    for info in infos:
        key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
        role = _role(key, groups)
        if role is None:
            continue
        head = _header(zf, info)
        _check_dtype(key, role, head)
        _check_size(zf, info, head)
        heads[key] = head
    n = _check_shapes(heads, groups)
    total = sum(h.nbytes for h in heads.values())
    have = available() if total > _SMALL else None
    if have is not None and total > have:
        big = max(heads.values(), key=lambda h: h.nbytes)
        raise BadFile(
            f"its arrays declare {total:,} bytes in all ({big.name}: shape {big.shape} of "
            f"{big.dtype}), more than the {have:,} bytes of memory available; load it where "
            "more memory is free"
        )
    return n
