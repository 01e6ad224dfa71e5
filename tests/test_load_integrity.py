"""Loading a trajectory file safely (issue 22, item 7): ``Trajectory.load`` reads every member's
``.npy`` header before decompressing any array, and refuses a member that declares more data
than it can hold (a decompression bomb), shapes that do not make one trajectory, arrays that
would not fit in the memory available, and dtypes that are not the member's kind (complex,
strings or objects for numbers, anything but bool for ``feasible``). Files written by
``Trajectory.save`` load unchanged, also large and highly compressible ones.
"""

from __future__ import annotations

import io
import re
import time
import tracemalloc
import zipfile

import numpy as np
import pytest
from numpy.testing import assert_array_equal

import dtcbf
from dtcbf.sim import npz_guard, simulation

BOTH_ENGINES = False  # loading a file does not depend on the engine

BAR = dtcbf.upper_limit(0, 1.0, name="h")
# A member declaring 3.2 GB: float64 of shape (4, 10^8), for a trajectory of 3 steps.
HUGE = (4, 10**8)


def plant() -> dtcbf.LinearSystem:
    A = np.array([[0.9, 0.2], [-0.1, 0.95]])
    return dtcbf.LinearSystem(A, np.array([[0.0], [1.0]]), dt=0.05)


def wave(k, x):
    return np.array([np.sin(0.01 * k)])


def _arrays(tmp_path) -> dict[str, np.ndarray]:
    """The members of a small saved trajectory (3 steps, one barrier)."""
    tr = dtcbf.simulate(plant(), None, np.zeros(2), steps=3, nominal=wave, barriers=[BAR])
    with np.load(tr.save(tmp_path / "ok.npz")) as data:
        return {k: data[k] for k in data.files}


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.asarray(array), allow_pickle=True)
    return buf.getvalue()


def _header_only(shape: tuple[int, ...], data: bytes = bytes(16)) -> bytes:
    """A ``.npy`` member declaring ``shape`` of float64 but holding only ``data``."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_2_0(
        buf, {"descr": "<f8", "fortran_order": False, "shape": shape}
    )
    return buf.getvalue() + data


def _write(path, members: dict[str, bytes | np.ndarray], *, method=zipfile.ZIP_DEFLATED):
    """An archive of ``members``: arrays as ``<key>.npy`` (as ``np.savez`` names them), bytes
    under their key as it is."""
    with zipfile.ZipFile(path, "w", method) as zf:
        for key, content in members.items():
            if isinstance(content, bytes):
                zf.writestr(key, content)
            else:
                zf.writestr(f"{key}.npy", _npy(content))
    return path


def _refused(path, pattern: str) -> str:
    """Load ``path``, expecting a one-line ValidationError matching ``pattern``; its text."""
    with pytest.raises(dtcbf.ValidationError) as info:
        dtcbf.Trajectory.load(path)
    text = str(info.value)
    assert text.startswith(f"'{path}' is not a trajectory written by Trajectory.save: "), text
    assert "\n" not in text, "the refusal must be one line"
    assert re.search(pattern, text), (pattern, text)
    return text


def _refused_small(path, pattern: str) -> str:
    """As :func:`_refused`, and in well under a second without the declared memory (NumPy's
    allocations are traced by tracemalloc; today's code allocates the declared 3.2 GB)."""
    tracemalloc.start()
    try:
        start = time.perf_counter()
        text = _refused(path, pattern)
        elapsed = time.perf_counter() - start
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 * 2**20, f"refusing took {peak / 1e6:.1f} MB of memory"
    assert elapsed < 0.5, f"refusing took {elapsed:.2f} s"
    return text


# -- decompression bombs -------------------------------------------------------------------------
def test_bomb_header_declares_more_than_the_member_holds(tmp_path):
    members = {k: v for k, v in _arrays(tmp_path).items() if k != "x"}
    path = _write(tmp_path / "bomb.npz", {**members, "x.npy": _header_only(HUGE)})
    text = _refused_small(
        path,
        r"its member x\.npy declares shape \(4, 100000000\) of float64 \(3,200,000,000 bytes\) "
        r"but can hold at most 16 bytes of data \(\d+ bytes compressed, in a file of [\d,]+ "
        r"bytes\): it is damaged or crafted; re-save the trajectory with Trajectory\.save",
    )
    assert f"{path.stat().st_size:,} bytes" in text, "the file's size"


def test_bomb_with_a_forged_uncompressed_size(tmp_path):
    """The archive's directory claims the member expands to the declared size: deflate's
    ceiling (~1032:1 of its compressed size) says it cannot."""
    path = tmp_path / "forged.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, arr in _arrays(tmp_path).items():
            if name != "x":
                zf.writestr(f"{name}.npy", _npy(arr))
        zf.writestr("x.npy", _header_only(HUGE))
        zf.filelist[-1].file_size = 3_200_000_128  # written into the central directory
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("x.npy")
        assert info.file_size == 3_200_000_128, "the forged size must be in the directory"
    ceiling = info.compress_size * npz_guard.DEFLATE_RATIO - 128
    _refused_small(
        path, rf"its member x\.npy declares .* but can hold at most {ceiling:,} bytes of data"
    )


def test_real_bomb_with_a_shape_that_is_not_a_trajectory(tmp_path):
    """80 MB of zeros (in ~80 kB) whose shape does not fit t and u: refused from the header,
    where today's code decompressed the whole array before checking its shape."""
    members = dict(_arrays(tmp_path), x=np.zeros((5, 2 * 10**6)))
    path = _write(tmp_path / "zeros.npz", members)
    assert path.stat().st_size < 200_000
    _refused_small(path, r"t has shape \(4,\), x \(5, 2000000\) and u \(3, 1\): they must hold")


def _constant_run(n: int) -> dict[str, np.ndarray]:
    """A consistent trajectory of ``n`` steps of constants (as compressible as data gets)."""
    return {
        "t": np.zeros(n + 1), "x": np.zeros((n + 1, 2)), "u": np.zeros((n, 1)),
        "u_nom": np.zeros((n, 1)), "feasible": np.ones(n, bool),
        "status": np.full(n, "solved"), "policy": np.full(n, "optimal"),
        "solve_time": np.zeros(n), "barriers/h": np.zeros(n + 1), "meta": np.array("{}"),
    }  # fmt: skip


def test_arrays_beyond_the_memory_available(tmp_path, monkeypatch):
    path = tmp_path / "big.npz"
    arrays = _constant_run(10**6)
    np.savez_compressed(path, **arrays)  # 109 MB declared in ~130 kB
    total = sum(a.nbytes for a in arrays.values())
    back = dtcbf.Trajectory.load(path)  # a legitimate file at ~1000:1 loads
    assert back.steps == 10**6 and back.feasible.all()
    monkeypatch.setattr(simulation, "available_memory", lambda: 10**8)
    _refused_small(
        path,
        rf"its arrays declare {total:,} bytes in all \(policy\.npy: shape \(1000000,\) of <U7\), "
        r"more than the 100,000,000 bytes of memory available; load it where more memory is free",
    )
    monkeypatch.setattr(simulation, "available_memory", lambda: total)  # just enough
    assert dtcbf.Trajectory.load(path).steps == 10**6
    monkeypatch.setattr(simulation, "available_memory", lambda: None)  # unknown: not capped
    assert dtcbf.Trajectory.load(path).steps == 10**6


@pytest.mark.parametrize(
    "member, content, pattern",
    [
        ("x", b"not an array", r"its member x is not a readable \.npy array \(ValueError: "),
        ("x.npy", b"PK" * 9, r"its member x\.npy is not a readable \.npy array"),
        ("x.npy", _header_only((4, 2), b""), r"x\.npy declares shape \(4, 2\) of float64 "),
        ("x.npy", _header_only((4, -2)), r"x\.npy is not a readable .*negative dimension"),
    ],
    ids=["raw-bytes", "npy-bytes", "truncated", "negative"],
)
def test_members_that_are_not_arrays(tmp_path, member, content, pattern):
    members = {k: v for k, v in _arrays(tmp_path).items() if k != "x"}
    _refused_small(_write(tmp_path / "bad.npz", {**members, member: content}), pattern)


def test_other_compression_methods_are_refused(tmp_path):
    path = _write(tmp_path / "bz2.npz", _arrays(tmp_path), method=zipfile.ZIP_BZIP2)
    _refused(path, r"its member \w+\.npy uses compression method 12, not deflate or none")


# -- dtypes --------------------------------------------------------------------------------------
NUMBERS = r"; it must hold real numbers \(float, int or bool\); convert it"


@pytest.mark.parametrize(
    "change, pattern",
    [
        (lambda a: {"x": a["x"] + 0.5j}, r"x has dtype complex128" + NUMBERS),
        (lambda a: {"u": a["u"].astype(str)}, r"u has dtype <U\d+" + NUMBERS),
        (lambda a: {"u_nom": a["u_nom"].astype("S8")}, r"u_nom has dtype \|S8" + NUMBERS),
        (lambda a: {"x": a["x"].astype(object)}, r"x has dtype object" + NUMBERS),
        (lambda a: {"t": a["t"].astype("datetime64[s]")}, r"t has dtype datetime64\[s\]"),
        (lambda a: {"x": np.zeros((4, 1), "f8,f8")}, r"x has dtype \[\('f0', '<f8'\)"),
        (lambda a: {"barriers/h": a["barriers/h"] + 1j}, r"barriers/h has dtype complex128"),
        (lambda a: {"values/v": np.zeros(3, object)}, r"values/v has dtype object" + NUMBERS),
        (
            lambda a: {"feasible": np.array(["True", "False", ""])},
            r"feasible has dtype <U5; it must hold bool, one True/False per step; convert it",
        ),
        (lambda a: {"feasible": np.array([1, 0, 1])}, r"feasible has dtype int64; it must hold"),
        (lambda a: {"feasible": np.ones(3, object)}, r"feasible has dtype object; it must hold"),
        (lambda a: {"status": np.zeros(3)}, r"status has dtype float64; it must hold text"),
        (lambda a: {"meta": np.array(b"{}")}, r"meta has dtype \|S2; it must hold text"),
    ],
    ids=[
        "complex-x", "string-u", "bytes-u_nom", "object-x", "datetime-t", "structured-x",
        "complex-barrier", "object-value", "string-feasible", "int-feasible",
        "object-feasible", "float-status", "bytes-meta",
    ],
)  # fmt: skip
def test_wrong_dtypes_are_refused_by_name(tmp_path, change, pattern):
    arrays = _arrays(tmp_path)
    path = _write(tmp_path / "bad.npz", {**arrays, **change(arrays)})
    _refused_small(path, pattern)


def test_real_dtypes_other_than_float64_still_load(tmp_path):
    """Keep what loads today: real numbers of any width (and bool) for the numeric arrays."""
    arrays = _arrays(tmp_path)
    changed = {"x": arrays["x"].astype(np.float32), "u": arrays["u"].astype(np.int16),
               "values/on": np.ones(3, bool), "barriers/h": arrays["barriers/h"].astype(">f8")}  # fmt: skip
    back = dtcbf.Trajectory.load(_write(tmp_path / "ok.npz", {**arrays, **changed}))
    assert back.x.dtype == np.float32 and back.u.dtype == np.int16
    assert_array_equal(back.barriers["h"], arrays["barriers/h"])
    assert back.values["on"].dtype == bool


# -- files written by Trajectory.save load unchanged --------------------------------------------
def _assert_same(back: dtcbf.Trajectory, tr: dtcbf.Trajectory) -> None:
    for name in ("t", "x", "u", "u_nom", "feasible", "status", "policy", "solve_time",
                 "diagnosis", "gave_way"):  # fmt: skip
        a, b = getattr(tr, name), getattr(back, name)
        assert_array_equal(b, a, err_msg=f"{name} changed in the round trip")
        assert b.shape == a.shape, name
    assert back.feasible.dtype == bool
    for group in ("barriers", "values", "constraints", "extras"):
        a, b = getattr(tr, group), getattr(back, group)
        assert set(a) == set(b), group
        for key in a:
            assert_array_equal(b[key], a[key], err_msg=f"{group}/{key} changed")
    assert back.meta == tr.meta and back.partial == tr.partial


def test_round_trip_of_a_filtered_run(tmp_path):
    sys_ = plant()
    cbf = dtcbf.HighOrderCBF(BAR, gammas=(0.3, 0.4))
    clf = dtcbf.CLF(lambda x: float(x @ x), c3=0.05, weight=10.0, name="V")
    flt = dtcbf.SafetyFilter(sys_, [cbf], clf=clf, u_min=-5.0, u_max=5.0)
    tr = dtcbf.simulate(sys_, flt, np.zeros(2), steps=20, nominal=lambda k, x: np.array([3.0]),
                        meta={"run": "round trip"})  # fmt: skip
    assert tr.constraints and tr.extras and tr.values, "a run that fills every group"
    _assert_same(dtcbf.Trajectory.load(tr.save(tmp_path / "run.npz")), tr)


def test_round_trip_of_a_long_compressible_run(tmp_path):
    """10^5 steps, with members that compress ~1000:1 (zero solve times, one long diagnosis
    padding 10^5 empty ones to 200 characters, all-True flags): all within deflate's ceiling."""
    n = 10**5
    tr = dtcbf.simulate(plant(), None, np.zeros(2), steps=n, nominal=wave, barriers=[BAR])
    diagnosis = np.full(n, "", dtype=object)
    diagnosis[n // 2] = "rows h conflict " * 12 + "(a long diagnosis)"
    tr.diagnosis = diagnosis.astype(str)
    tr.feasible = np.ones(n, bool)
    tr.feasible[::997] = False
    tr.values = {"psi1[h]": np.cos(np.arange(n) * 1e-3), "zero": np.zeros(n)}
    tr.constraints = {"psi1[h]": np.full(n, 0.25)}
    tr.partial = True
    path = tr.save(tmp_path / "long.npz")
    with zipfile.ZipFile(path) as zf:
        ratio = max(i.file_size / i.compress_size for i in zf.infolist())
    assert ratio > 800, f"the test needs a member near deflate's ceiling (largest ratio {ratio})"
    _assert_same(dtcbf.Trajectory.load(path), tr)
