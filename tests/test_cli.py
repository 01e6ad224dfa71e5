"""The ``dtcbf`` command line: exit codes, messages, outputs, interruption, fuzzing."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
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
        (
            ["reproduce", "example1", "--set", "steps=0"],
            "example1: steps = 0; it must be an integer >= 1",
        ),
        (["reproduce", "example1", "--set", "dt=0"], "dt = 0.0; the sampling time must be > 0"),
        (["reproduce", "example1", "--set", "u_min=5"], "u_min = 5.0 > u_max = 2.0"),
        (["reproduce", "example1", "--set", "steps=NaN"], "steps = nan; expected a finite number"),
        (["reproduce", "example1", "--set", "steps=" + "9" * 5000], "steps = '99999"),
        (["reproduce", "example1", "--set", "a12=0"], "relative degree 2"),
        (["reproduce", "adaptive", "--set", "u1_mins=[-400.2,-399.9]"], "give the same run name"),
        (["reproduce", "adaptive", "--set", "u1_mins=[]"], "u1_mins = []"),
        (["reproduce", "hocbf", "--set", "gammas.h1=[0.5]"], "gammas.h1 has 1 entries"),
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


def _one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected one line, got {err!r}"
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize("where", ["/proc/nope", "under-a-file"])
def test_out_that_cannot_be_created_exits_2(tmp_path, capsys, where):
    if where == "/proc/nope" and not os.path.isdir("/proc/self"):
        pytest.skip("needs /proc")
    if where == "under-a-file":
        (tmp_path / "file").write_text("x")
        where = str(tmp_path / "file" / "sub")
    assert cli.main(["reproduce", "example1", "--set", "steps=3", "--out", where]) == 2
    line = _one_error_line(capsys.readouterr().err)
    # (a path over 80 characters is shortened on the line: pytest's tmp paths can be)
    shown = where if len(where) <= 80 else cli.one_line(where, 80)
    assert line.startswith(f"dtcbf: error: --out {shown}: cannot create or write to it (")


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="needs a non-root POSIX user")
def test_out_that_is_read_only_exits_2(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        assert cli.main(["reproduce", "example1", "--set", "steps=3", "--out", str(ro)]) == 2
    finally:
        ro.chmod(0o700)
    assert "cannot create or write to it" in _one_error_line(capsys.readouterr().err)
    assert not list(ro.iterdir()), "the write test leaves nothing behind"


def test_out_is_checked_without_leaving_anything(tmp_path, capsys):
    out = tmp_path / "new" / "folder"
    assert cli.main(["reproduce", "example1", "--set", "steps=3", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["example1"]


def test_a_run_that_diverges_exits_1_with_one_line_and_keeps_its_results(tmp_path):
    r = _run(
        "reproduce", "hocbf", "--out", str(tmp_path),
        "--set", "arm.steps=50", "--set", "arm.kp=[1e12,1e12,1e12]",
    )  # fmt: skip
    assert r.returncode == 1, (r.returncode, r.stderr)
    line = _one_error_line(r.stderr)
    assert line.startswith("dtcbf: hocbf failed: run 'unfiltered': ValidationError: ")
    assert "non-finite state" in line and line.endswith(
        f"partial results kept in {tmp_path / 'hocbf'}"
    )
    assert len(line) < cli.MAX_MESSAGE + 150, "the reason is capped"
    summary = json.loads((tmp_path / "hocbf" / "summary.json").read_text())
    assert summary["partial"] is True and summary["runs"][-1]["partial"] is True
    assert dtcbf.Trajectory.load(tmp_path / "hocbf" / "unfiltered.npz").partial


def test_experiment_failed_exits_1(monkeypatch, capsys, tmp_path):
    from dtcbf.experiments.common import ExperimentFailed

    def fail(*a, **k):
        err = dtcbf.ValidationError("x_5 is not finite:\n[" + " ".join(["1e300"] * 50) + "]")
        raise ExperimentFailed("example1", "hocbf", err, [tmp_path / "example1" / "hocbf.npz"])

    monkeypatch.setattr(get("example1"), "run", fail)
    assert cli.main(["reproduce", "example1", "--out", str(tmp_path)]) == 1
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith(
        "dtcbf: example1 failed: run 'hocbf': ValidationError: x_5 is not finite: ["
    )
    assert "..." in line and line.count("1e300") < 10
    assert line.endswith(f"partial results kept in {tmp_path / 'example1'}")


def test_validation_error_while_building_exits_2(monkeypatch, capsys, tmp_path):
    def bad(*a, **k):
        raise dtcbf.ClassKError("gamma_1 of h = 2 is outside (0, 1]")

    monkeypatch.setattr(get("example1"), "run", bad)
    assert cli.main(["reproduce", "example1", "--out", str(tmp_path)]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert (
        line == "dtcbf: error: example1: invalid configuration: gamma_1 of h = 2 is outside (0, 1]"
    )


@pytest.mark.parametrize(
    "exc", [RuntimeError("bad\n  thing"), KeyError("psi1[M-y]"), TypeError("x" * 1000)]
)
def test_any_other_error_is_one_line_exit_1(monkeypatch, capsys, tmp_path, exc):
    def boom(*a, **k):
        raise exc

    monkeypatch.setattr(get("example1"), "run", boom)
    assert cli.main(["reproduce", "example1", "--out", str(tmp_path)]) == 1
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith(f"dtcbf: example1 failed: {type(exc).__name__}: ")
    assert len(line) <= len("dtcbf: example1 failed: ") + cli.MAX_MESSAGE


def test_one_line():
    assert cli.one_line("a\n  b\tc ") == "a b c"
    arr = "[" + " ".join(f"{v:.8e}" for v in range(20)) + "]"
    short = cli.one_line(f"x = {arr} at k=3")
    assert short.startswith("x = [0.00000000e+00") and short.endswith(" ...] at k=3")
    assert cli.one_line("[1 2 3]") == "[1 2 3]"
    assert len(cli.one_line("y" * 1000)) == cli.MAX_MESSAGE and cli.one_line("y" * 1000).endswith(
        "..."
    )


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
    assert summary["stopped"] == "run 'hocbf' interrupted"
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


_example1_keys = st.sampled_from(
    ["a11", "a12", "a21", "a22", "b", "M", "gamma1", "gamma2", "u_min", "u_max", "y_ref", "kp",
     "kd", "dt", "steps", "steps.x", "nonsense", ""]
)  # fmt: skip
_example1_values = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(json.dumps),
    st.floats(-2.0, 2.0).map(json.dumps),
    st.integers(-3, 40).map(str),
    st.sampled_from(
        ["1e308", "-1e308", "1e-320", "0", "true", "null", "[]", "{}", '"x"', "abc", ""]
    ),
    st.sampled_from(["1e200", "-1e150", "1e100", "-30", "50"]),  # large: runs that diverge
    _json_values.map(json.dumps),
)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    items=st.lists(st.tuples(_example1_keys, _example1_values), max_size=3),
    steps=st.integers(-2, 30),
)
@example(items=[("a11", "1e200")], steps=30)  # diverges while running: exit 1
@example(items=[("dt", "0")], steps=5)  # a configuration error: exit 2
@example(items=[], steps=0)  # used to end in a KeyError traceback
def test_fuzz_example1_settings_through_the_real_path(capsys, items, steps):
    """The whole CLI path (configuration, building, running, plotting, saving) for example1:
    exit 0, 1 or 2, one-line errors, never a traceback."""
    argv = ["reproduce", "example1"]
    for key, raw in items:
        argv += ["--set", f"{key}={raw}"]
    argv += ["--set", f"steps={steps}"]  # last: keeps every run short (<= 30 steps)
    with tempfile.TemporaryDirectory() as out:
        code = cli.main([*argv, "--out", out])
    err = capsys.readouterr().err
    assert code in (0, 1, 2), (argv, code, err)
    assert "Traceback" not in err, (argv, err)
    if code != 0:
        errors = [line for line in err.splitlines() if line.startswith("dtcbf:")]
        assert len(errors) == 1, (argv, err)
        assert errors[0].startswith("dtcbf: error:" if code == 2 else "dtcbf: example1 failed:")
