"""Resume integrity: ``--resume`` keeps only the rows of the same spec, every row file is
checked on read, and nothing stale, foreign or damaged reaches the table (issue 22, item 5)."""

from __future__ import annotations

import json
import os

import pytest

from dtcbf import ConfigError, cli
from dtcbf.sim import sweeps

BOTH_ENGINES = False  # the sweep's workers choose their engine as a user's would
GRID = {"gamma1": [0.2, 0.3]}
FAST = {"steps": 20}


def _sweep(out, **kw):
    args = dict(grid=GRID, settings=FAST, out=out, workers=1, progress=False)
    args.update(kw)
    return sweeps.sweep("example1", **args)


@pytest.fixture()
def done(tmp_path):
    """A finished two-point sweep in ``tmp_path`` (each point: runs hocbf, unfiltered)."""
    first = _sweep(tmp_path)
    assert first.computed == 2 and len(first.rows) == 4
    return tmp_path, first


def _edit(path, change):
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))


def test_the_same_spec_resumes_without_running_anything(done):
    out, first = done
    again = _sweep(out, resume=True)
    assert again.computed == 0 and again.rows == first.rows
    # the same settings spelled nested are the same spec
    nested = _sweep(out, resume=True, settings={"steps": 20})
    assert nested.computed == 0


@pytest.mark.parametrize(
    ("change", "named"),
    [
        ({"settings": {"steps": 10}}, r"settings\.steps: 20 -> 10"),
        ({"runs": ["hocbf"]}, r"runs: None -> \['hocbf'\]"),
        ({"settings": {"steps": 20, "gamma2": 0.3}}, r"settings\.gamma2: '\(none\)' -> 0\.3"),
        ({"grid": {"gamma1": [0.2, 0.4]}}, r"grid\.gamma1: \[0\.2, 0\.3\] -> \[0\.2, 0\.4\]"),
    ],
)
def test_resume_with_another_spec_refuses_naming_what_changed(done, change, named):
    out, _ = done
    with pytest.raises(ConfigError, match=r"holds rows of another sweep spec \(.*" + named):
        _sweep(out, resume=True, **change)


def _refused(out, match):
    with pytest.raises(ConfigError, match=match) as info:
        _sweep(out, resume=True)
    assert "\n" not in str(info.value)
    return str(info.value)


@pytest.mark.parametrize(
    ("damage", "match"),
    [
        (lambda d: d.update(rows=d["rows"] * 50), r"000000\.json has the runs .*; this point has"),
        (lambda d: d["rows"][0].update(point=999), r"has a row of point 999"),
        (lambda d: d["rows"][0].update(extra=1.0), r"a column 'extra' that sweep rows do not have"),
        (lambda d: d["rows"][1].pop("max_violation"), r"without the column \['max_violation'\]"),
        (
            lambda d: d["rows"][0].update(max_violation="0.0"),
            r"max_violation = '0\.0' \(expected int or float or null\)",
        ),
        (lambda d: d["rows"][0].update(steps=True), r"steps = True \(expected int\)"),
        (lambda d: d.pop("rows"), r"is not a row file of this dtcbf"),
        (lambda d: d.update(point=1), r"is not point 0's"),
        (lambda d: d["rows"][0].update(gamma1=0.9), r"with gamma1 = 0\.9, not 0\.2"),
        (lambda d: d.update(spec_hash="0" * 64), r"belongs to another sweep"),
    ],
)
def test_an_edited_row_file_is_refused_naming_it(done, damage, match):
    out, _ = done
    _edit(out / "rows" / "000000.json", damage)
    text = _refused(out, match)
    assert "delete it to run point 0 again" in text


@pytest.mark.parametrize("how", ["truncated", "flipped", "not json", "folder", "symlink", "huge"])
def test_a_damaged_row_file_is_one_line_naming_it(done, how):
    out, _ = done
    path = out / "rows" / "000001.json"
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "flipped":
        path.write_bytes(bytes([data[0] ^ 0xFF]) + data[1:])
    elif how == "not json":
        path.write_text("hello")
    elif how == "folder":
        path.unlink()
        path.mkdir()
    elif how == "symlink":
        path.unlink()
        os.symlink(out / "rows" / "000000.json", path)
    else:
        path.write_bytes(b" " * (5 * 2**20))
    match = {
        "folder": "is not a regular file", "symlink": "is a symbolic link",
        "huge": "too large for point 1's rows",
    }.get(how, r"000001\.json is damaged")  # fmt: skip
    _refused(out, match)


def test_rows_without_a_manifest_or_beyond_the_points_are_refused(done):
    out, _ = done
    (out / "rows" / "000007.json").write_text("{}")
    _refused(out, r"000007\.json is not a point of this sweep \(it has 2 points")
    (out / "rows" / "000007.json").unlink()
    (out / "sweep.json").unlink()
    _refused(out, r"holds rows but sweep\.json is missing")


def test_an_edited_manifest_is_refused(done):
    out, _ = done
    _edit(out / "sweep.json", lambda d: d["spec"].update(seed=5))
    _refused(out, r"sweep\.json was edited")


def test_an_interrupted_writes_temporary_file_is_not_read(done):
    out, first = done
    (out / "rows" / ".000001.json.abc.tmp").write_text("half a fi")
    (out / "rows" / "000001.json").unlink()
    again = _sweep(out, resume=True)
    assert again.computed == 1 and len(again.rows) == 4
    assert [r["run"] for r in again.rows] == [r["run"] for r in first.rows]


def test_the_cli_refuses_a_changed_spec_with_exit_2_and_one_line(tmp_path, capsys):
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"experiment": "example1", "grid": GRID, "settings": FAST}))
    out = tmp_path / "o"
    assert cli.main(["sweep", str(spec), "--out", str(out), "--workers", "1"]) == 0
    spec.write_text(json.dumps({"experiment": "example1", "grid": GRID, "settings": {"steps": 9}}))
    capsys.readouterr()
    assert cli.main(["sweep", str(spec), "--out", str(out), "--workers", "1", "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "settings.steps: 20 -> 9" in err[0], err
