"""The ``dtcbf`` command line: exit codes, messages, outputs, interruption, fuzzing."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import dtcbf
from dtcbf import cli
from dtcbf.errors import ConfigError
from dtcbf.experiments import get
from dtcbf.experiments.common import apply_overrides, parse_assignments


def _run(*args: str, cwd=None, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "dtcbf.cli", *args],
        capture_output=True, text=True, cwd=cwd, timeout=timeout,
    )  # fmt: skip


def test_version_and_help():
    r = _run("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"dtcbf {dtcbf.__version__}"
    r = _run("--help")
    assert r.returncode == 0 and "reproduce" in r.stdout
    r = _run("reproduce", "--help")
    assert r.returncode == 0 and "--out" in r.stdout and "all" in r.stdout


def test_reproduce_example1_writes_figures_and_summary(tmp_path):
    r = _run("reproduce", "example1", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    folder = tmp_path / "example1"
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["experiment"] == "example1"
    assert {p.suffix for p in folder.iterdir()} == {".png", ".npz", ".json"}
    assert "claim 1" in r.stdout and "infeasible" in r.stdout


def test_pdf_format(tmp_path):
    r = _run(
        "reproduce", "hocbf", "--out", str(tmp_path), "--format", "pdf", "--set", "arm.steps=20"
    )
    assert r.returncode == 0, r.stderr
    pdfs = sorted(p.name for p in (tmp_path / "hocbf").glob("*.pdf"))
    assert pdfs == ["fig1_joint_angles.pdf", "fig2_torques.pdf"]


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["reproduce", "nope"], "invalid choice: 'nope'"),
        (["reproduce", "hocbf", "--format", "gif"], "invalid choice: 'gif'"),
        (["reproduce", "hocbf", "--set", "arm.stepz=3"], "arm.stepz is not a setting"),
        (["reproduce", "hocbf", "--set", "arm.steps=abc"], "arm.steps = 'abc'"),
        (["reproduce", "hocbf", "--set", "novalue"], "expected KEY=VALUE"),
        (
            ["reproduce", "example1", "--set", "gamma1=1.5"],
            "gamma_1 of M-y = 1.5 is outside (0, 1]",
        ),
        (["reproduce", "adaptive", "--set", 'p1_reading="e8"'], "p1_reading"),
        (["bogus"], "invalid choice: 'bogus'"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(tmp_path, args, fragment):
    r = _run(*args, "--out", str(tmp_path)) if args[0] == "reproduce" else _run(*args)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected one line, got {r.stderr!r}"
    assert fragment in lines[0]
    assert "Traceback" not in r.stderr


def test_bad_config_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    r = _run("reproduce", "hocbf", "--config", str(bad), "--out", str(tmp_path))
    assert r.returncode == 2 and "not valid JSON" in r.stderr
    r = _run(
        "reproduce", "hocbf", "--config", str(tmp_path / "missing.json"), "--out", str(tmp_path)
    )
    assert r.returncode == 2 and "cannot read it" in r.stderr
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"arm": {"steps": 15}}))
    r = _run("reproduce", "hocbf", "--config", str(good), "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "hocbf" / "summary.json").read_text())["runs"][0]["steps"] == 15


def test_out_is_a_file(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    r = _run("reproduce", "example1", "--out", str(f))
    assert r.returncode == 2 and "is not a folder" in r.stderr


def test_failed_experiment_exits_1(monkeypatch, capsys, tmp_path):
    mod = get("example1")

    def boom(*a, **k):
        raise dtcbf.SolverError("solver exploded")

    monkeypatch.setattr(mod, "run", boom)
    assert cli.main(["reproduce", "example1", "--out", str(tmp_path)]) == 1
    assert "example1 failed: SolverError: solver exploded" in capsys.readouterr().err


def test_config_command_prints_defaults():
    r = _run("config", "adaptive")
    assert r.returncode == 0
    cfg = json.loads(r.stdout)
    assert cfg["p1_reading"] == "1e-8" and cfg["arm"]["steps"] == 2000


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_ctrl_c_keeps_a_marked_partial_trajectory(tmp_path):
    err_file = tmp_path / "stderr.txt"
    with open(err_file, "w") as err_fh:
        proc = subprocess.Popen(
            [sys.executable, "-m", "dtcbf.cli", "reproduce", "hocbf", "--out", str(tmp_path),
             "--set", "arm.steps=100000"],
            stdout=subprocess.PIPE, stderr=err_fh, text=True,
        )  # fmt: skip
        target = tmp_path / "hocbf"
        # wait until the filtered run shows its progress bar (shown after one second of running)
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None and "step" not in err_file.read_text():
            time.sleep(0.2)
        assert proc.poll() is None, "the run ended before it could be interrupted"
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=120)
    err = err_file.read_text()
    assert proc.returncode == 130, (proc.returncode, err)
    assert "interrupted" in err and "Traceback" not in err
    summary = json.loads((target / "summary.json").read_text())
    assert summary["partial"] is True
    tr = dtcbf.Trajectory.load(target / "hocbf.npz")
    assert tr.partial and 0 < tr.steps < 100000
    assert summary["runs"][0]["steps"] == tr.steps and summary["runs"][0]["partial"] is True
    assert np.isfinite(tr.x).all()
    assert not [p for p in os.listdir(target) if p.endswith(".tmp")]


# -- fuzzing -------------------------------------------------------------------------------
_json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-5, 5)
    | st.floats(allow_nan=True)
    | st.text(max_size=5),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=3)
    ),
    max_leaves=8,
)
_keys = st.sampled_from(
    ["steps", "gamma1", "gamma2", "M", "u_min", "arm", "arm.steps", "arm.T", "arm.kp", "arm.a_policy",
     "gammas", "gammas.h1", "u1_mins", "p1_reading", "clf_rate", "betas", "nonsense", ""]
)  # fmt: skip


@settings(max_examples=300, deadline=None)
@given(
    name=st.sampled_from(["example1", "hocbf", "adaptive"]),
    items=st.lists(st.tuples(_keys, _json_values), max_size=4),
)
def test_fuzz_configuration_loading(name, items):
    """Any override either yields a valid configuration or a ConfigError naming the problem."""
    assignments = [f"{k}={json.dumps(v)}" for k, v in items]
    try:
        over = parse_assignments(assignments)
        cfg = apply_overrides(get(name).Config(), over)
    except ConfigError as exc:
        assert str(exc), "a configuration error must say what is wrong"
        return
    assert type(cfg) is type(get(name).Config())


@settings(
    max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(argv=st.lists(st.sampled_from(
    ["reproduce", "list", "config", "example1", "hocbf", "all", "--out", "x", "--format", "png",
     "svg", "--set", "arm.steps=1", "a=b", "--config", "--help", "--version", "-q", "zzz"]
), max_size=6))  # fmt: skip
def test_fuzz_arguments_never_trace_back(monkeypatch, capsys, argv):
    """Argument parsing: exit 0 or 2 (or a run), never an uncaught exception."""
    # the patch and capture are the same for every example: nothing to reset between them
    monkeypatch.setattr(cli, "_reproduce", lambda names, out, fmt, over: 0)
    try:
        code = cli.main(argv)
    except SystemExit as exc:  # --help / --version / parse errors
        code = exc.code
    assert code in (0, 2), (argv, code)
    err = capsys.readouterr().err
    assert "Traceback" not in err
