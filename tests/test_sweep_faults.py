"""A sweep's errors are one true line with the right exit code (issue 22, item 6): settings
that cannot run are refused before any run (exit 2), a full disk or a read-only folder names
the file, an interrupt names the rows and ``--resume``, pool workers print nothing on Ctrl-C,
and a cluster's long error keeps the fix on the line."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from dtcbf import DTCBFError, cli
from dtcbf.sim import sweep_store, sweeps

BOTH_ENGINES = False  # the sweep's workers choose their engine as a user's would


def _spec(tmp_path, **spec):
    path = tmp_path / "spec.json"
    path.write_text(json.dumps({"experiment": "example1", "grid": {"gamma1": [0.2]}, **spec}))
    return path


def _run(args, capsys):
    capsys.readouterr()
    code = cli.main(["sweep", *map(str, args)])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    return code, err


@pytest.mark.parametrize(
    ("spec", "fragment"),
    [
        ({"settings": {"steps": 10**9}}, "sweep point 0 (gamma1=0.2): steps = 1000000000 needs"),
        ({"runs": []}, "runs = []: the sweep would record nothing"),
        (
            {
                "grid": {
                    k: list(range(10))
                    for k in ("gamma1", "gamma2", "kp", "kd", "M", "steps", "y_ref", "a11")
                }
            },
            "the grid has 1e+08 points, more than",
        ),  # fmt: skip
    ],
)
def test_settings_that_cannot_run_exit_2_before_any_run(tmp_path, capsys, spec, fragment):
    t0 = time.perf_counter()
    code, err = _run([_spec(tmp_path, **spec), "--out", tmp_path / "o", "--workers", "1"], capsys)
    assert code == 2 and len(err) == 1 and fragment in err[0], err
    assert not list((tmp_path / "o").glob("rows/*.json"))  # nothing ran
    assert time.perf_counter() - t0 < 30  # the 1e8-point grid is refused without building it


def test_a_diverging_run_is_one_line_without_numpy_warnings(tmp_path, capsys):
    spec = _spec(tmp_path, settings={"kp": 1e308, "steps": 5})
    code, err = _run([spec, "--out", tmp_path / "o", "--workers", "1"], capsys)
    assert code == 1 and len(err) == 1 and "non-finite state" in err[0], err
    assert not any("RuntimeWarning" in line for line in err)


@pytest.mark.parametrize(
    ("error", "why"),
    [
        (OSError(errno.ENOSPC, "No space left on device"), "No space left on device"),
        (PermissionError(errno.EACCES, "Permission denied"), "Permission denied"),
    ],  # fmt: skip
)
def test_a_row_file_that_cannot_be_written_is_named(tmp_path, capsys, monkeypatch, error, why):
    def full(path, write):
        raise error

    monkeypatch.setattr(sweep_store, "atomic_write", full)
    code, err = _run([_spec(tmp_path), "--out", tmp_path / "o", "--workers", "1"], capsys)
    assert code == 1 and len(err) == 1, err
    assert f"cannot write {tmp_path / 'o' / 'rows' / '000000.json'} ({why})" in err[0], err
    assert "standard output" not in err[0] and "--resume" in err[0]


def test_an_unreadable_rows_folder_is_one_line(tmp_path, capsys, monkeypatch):
    def refused(self):
        raise PermissionError(errno.EACCES, "Permission denied", str(self))

    monkeypatch.setattr(sweep_store.Path, "iterdir", refused)
    code, err = _run([_spec(tmp_path), "--out", tmp_path / "o", "--workers", "1"], capsys)
    assert code == 2 and len(err) == 1 and "cannot use" in err[0] and "Permission denied" in err[0]


def test_an_interrupt_names_the_rows_and_resume(tmp_path, capsys, monkeypatch):
    real = sweeps._run_points
    calls = []

    def stop_second(*args):  # batched: one task per point here (two points, one worker)
        if calls:
            raise KeyboardInterrupt
        calls.append(1)
        return real(*args)

    monkeypatch.setattr(sweeps, "_run_points", stop_second)
    spec = _spec(tmp_path, grid={"gamma1": [0.2, 0.3]}, settings={"steps": 5})
    out = tmp_path / "o"
    code, err = _run([spec, "--out", out, "--workers", "1"], capsys)
    assert code == 130 and len(err) == 1, err
    assert f"the finished points' rows are in {out / 'rows'}" in err[0] and "--resume" in err[0]


def test_a_clusters_long_error_keeps_the_fix_on_the_line(tmp_path, monkeypatch):
    distributed = pytest.importorskip("distributed")

    class Client:
        def scheduler_info(self):
            return {"workers": {"a": {}}}

        def submit(self, *args, **kw):
            return object()

        def cancel(self, futures):
            pass

    def lost(futures):
        raise OSError("Timed out trying to connect to tcp://10.0.0.1:8786 after 30 s: " * 30)

    monkeypatch.setattr(distributed, "as_completed", lost)
    with pytest.raises(DTCBFError) as info:
        sweeps.sweep(
            "example1", grid={"gamma1": [0.2]}, settings={"steps": 5}, out=tmp_path,
            client=Client(), progress=False,
        )  # fmt: skip
    text = cli.one_line(info.value)  # what the command line prints: the fix is kept
    assert "run the sweep again with resume=True (--resume) to finish it" in text, text


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_ctrl_c_on_a_pooled_sweep_prints_one_line(tmp_path):
    """Ctrl-C reaches the whole process group: the workers leave quietly (no "Exception
    ignored ... KeyboardInterrupt" from a callback), the sweep says where its rows are."""
    spec = _spec(tmp_path, grid={"gammas.h1": [[0.5, 0.5]] * 8}, experiment="hocbf",
                 settings={"arm.steps": 3000})  # fmt: skip
    out = tmp_path / "o"
    proc = subprocess.Popen(
        [sys.executable, "-m", "dtcbf.cli", "sweep", str(spec), "--out", str(out),
         "--workers", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:  # the workers are running
        if len(os.listdir(out / "rows") if (out / "rows").is_dir() else []) >= 1:
            break
        time.sleep(0.2)
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    lines = [  # without the progress bar's refreshes (tqdm: "\r", "point/s" or "s/point")
        ln for ln in err.replace("\r", "\n").split("\n")
        if ln.strip() and "/point" not in ln and "point/" not in ln and not ln.startswith("sweep ")
    ]  # fmt: skip
    assert proc.returncode == 130, err
    assert "Exception ignored" not in err and "Traceback" not in err, err
    assert len(lines) == 1 and "--resume" in lines[0], lines
