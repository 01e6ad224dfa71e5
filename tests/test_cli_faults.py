"""The command line under faults: stale summaries, interrupts at any moment, odd arguments.

The invariants every test here asserts: an exit status in {0, 1, 2, 130}; at most one line on
stderr before the list of kept files (progress-bar refreshes aside) and never a traceback; and
an output folder whose ``summary.json`` matches the trajectories beside it (every run it lists
has its ``.npz`` with the same number of steps and the same partial flag).
"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import dtcbf
from dtcbf import _interrupts, cli
from dtcbf.experiments import hocbf

EXITS = {0, 1, 2, 130}


def message_lines(err: str) -> list[str]:
    """stderr without progress-bar refreshes and without the indented kept-files list."""
    out = []
    for line in err.replace("\r", "\n").split("\n"):
        if not line.strip() or line.startswith("  ") or "step/s" in line or "s/step" in line:
            continue
        if (
            line.startswith("hocbf ")
            or line.startswith("adaptive ")
            or line.startswith("example1 ")
        ):
            continue  # a progress bar's label cut by the interrupt
        out.append(line)
    return out


def check_folder(folder: Path) -> dict | None:
    """The summary matches the trajectories beside it; returns the summary (None if absent)."""
    assert not [p for p in os.listdir(folder) if p.endswith(".tmp")], "a temporary file was left"
    path = folder / "summary.json"
    if not path.exists():
        return None
    summary = json.loads(path.read_text())
    for run in summary["runs"]:
        tr = dtcbf.Trajectory.load(folder / f"{run['name']}.npz")
        assert tr.steps == run["steps"], (run["name"], tr.steps, run["steps"])
        assert tr.partial == run["partial"], run["name"]
    if not summary["partial"]:
        assert summary["claims"], "a complete summary carries the claims"
    else:
        assert summary.get("stopped"), "a partial summary says what stopped"
    return summary


@pytest.fixture(autouse=True)
def _fresh_interrupt_count(monkeypatch):
    monkeypatch.setattr(_interrupts, "_INTERRUPTS", [0])
    monkeypatch.setattr(_interrupts, "_PENDING", [False])
    monkeypatch.setattr(_interrupts, "_SAVING", [0])


def _reproduce(tmp_path: Path, steps: int) -> int:
    return cli.main(["reproduce", "hocbf", "--set", f"arm.steps={steps}", "--out", str(tmp_path)])


def test_a_failure_while_writing_figures_leaves_no_stale_summary(tmp_path, capsys):
    assert _reproduce(tmp_path, 30) == 0
    folder = tmp_path / "hocbf"
    assert check_folder(folder)["runs"][0]["steps"] == 30
    (folder / "fig1_joint_angles.png").unlink()
    (folder / "fig1_joint_angles.png").mkdir()  # the figure's path is now a folder
    capsys.readouterr()
    assert _reproduce(tmp_path, 40) == 1
    err = capsys.readouterr().err
    assert len(message_lines(err)) == 1 and "Traceback" not in err, err
    summary = check_folder(folder)
    assert summary["partial"] is True and "concluding failed" in summary["stopped"]
    assert [r["steps"] for r in summary["runs"]] == [40, 40], "the new runs, not the old"


def test_an_interrupt_while_writing_figures_leaves_no_stale_summary(tmp_path, capsys, monkeypatch):
    assert _reproduce(tmp_path, 30) == 0

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(hocbf, "save_figure", interrupted)
    capsys.readouterr()
    assert _reproduce(tmp_path, 40) == 130
    err = capsys.readouterr().err
    assert len(message_lines(err)) == 1 and "interrupted" in err, err
    summary = check_folder(tmp_path / "hocbf")
    assert summary["partial"] is True and "concluding" in summary["stopped"]
    assert [r["steps"] for r in summary["runs"]] == [40, 40]


def test_an_interrupt_inside_an_import_is_an_interrupt(tmp_path, capsys, monkeypatch):
    """Python re-raises a KeyboardInterrupt inside an import as another error (seen with
    Matplotlib: RuntimeError 'Error calling __set_name__'): it is reported as the interrupt."""

    def import_interrupted(*args, **kwargs):
        _interrupts.note_interrupt()
        raise RuntimeError("Error calling __set_name__ on '_Bbox' instance")

    monkeypatch.setattr(hocbf, "save_figure", import_interrupted)
    assert _reproduce(tmp_path, 20) == 130
    err = capsys.readouterr().err
    assert len(message_lines(err)) == 1 and "interrupted" in err and "RuntimeError" not in err
    summary = check_folder(tmp_path / "hocbf")
    assert summary["partial"] is True


def test_a_killed_invocation_leaves_an_in_progress_summary(tmp_path, monkeypatch, capsys):
    """Any stop the program cannot catch (here: an exception escaping a run, as a SIGKILL
    would) leaves the in-progress summary written at the start, never the previous one."""
    assert _reproduce(tmp_path, 30) == 0

    class Killed(BaseException):
        pass

    def killed(*args, **kwargs):
        raise Killed

    monkeypatch.setattr(dtcbf.Trajectory, "save", killed)
    with pytest.raises(Killed):
        _reproduce(tmp_path, 40)
    summary = check_folder(tmp_path / "hocbf")
    assert summary["partial"] is True and summary["stopped"].startswith("in progress")
    assert summary["runs"] == []


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--set", "a=" + "[" * 100000 + "]" * 100000], "nested too deeply"),
        (["--out", "x" * 300], "File name too long"),
    ],
)
def test_odd_arguments_exit_2_with_one_line(tmp_path, capsys, args, fragment):
    code = cli.main(
        ["reproduce", "example1", *args] + ([] if "--out" in args else ["--out", str(tmp_path)])
    )
    err = capsys.readouterr().err
    assert code == 2 and len(message_lines(err)) == 1 and fragment in err, err


@pytest.mark.skipif(
    not (os.path.exists("/dev/full") and stat.S_ISCHR(os.stat("/dev/full").st_mode)),
    reason="needs the /dev/full character device",
)
def test_stdout_on_a_full_device_is_one_line(tmp_path):
    with open("/dev/full", "w") as full:
        proc = subprocess.run(
            [sys.executable, "-m", "dtcbf.cli", "list"], stdout=full, stderr=subprocess.PIPE,
            text=True, timeout=120,
        )  # fmt: skip
    assert proc.returncode == 1, proc.stderr
    assert message_lines(proc.stderr) == [
        "dtcbf: error: cannot write to standard output (No space left on device)"
    ]


# -- interrupts at random moments, in a real process ---------------------------------------
# The handler is installed on the first line of main, ~25 ms after the interpreter starts here
# (the interpreter's own start-up is Python's: a signal there gets Python's traceback), so the
# earliest signal is sent at 80 ms.
# Both ways of starting the program: ``python -m dtcbf.cli`` and the ``dtcbf`` executable's
# entry point (what the console script runs).
STARTS = (
    [sys.executable, "-m", "dtcbf.cli"],
    [
        sys.executable,
        "-c",
        "import sys; from dtcbf.cli import console_main; sys.exit(console_main())",
    ],
)


def _interrupt_at(
    tmp_path: Path, delays: list[float], steps: int, start: list[str], sig: int = signal.SIGINT
) -> tuple[int, str]:
    proc = subprocess.Popen(
        [*start, "reproduce", "hocbf", "--set", f"arm.steps={steps}", "--out", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    t0 = time.perf_counter()
    for d in delays:
        time.sleep(max(0.0, t0 + d - time.perf_counter()))
        if proc.poll() is None:
            proc.send_signal(sig)
    _, err = proc.communicate(timeout=300)
    return proc.returncode, err


def _fuzz_cases() -> list[tuple[float, ...]]:
    rng = np.random.default_rng(20261215)
    n = 24 if os.environ.get("CI") else 8
    cases: list[tuple[float, ...]] = []
    for i in range(n):
        first = float(rng.uniform(0.08, 2.5))
        if i % 3 == 2:  # a second interrupt soon after the first
            cases.append((first, first + float(rng.uniform(0.0005, 0.05))))
        else:
            cases.append((first,))
    return cases


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
@pytest.mark.parametrize("delays", _fuzz_cases(), ids=lambda d: "+".join(f"{x:.3f}" for x in d))
def test_interrupt_at_any_moment_keeps_the_contract(tmp_path, delays):
    start = STARTS[int(delays[0] * 1000) % 2]
    sig = signal.SIGTERM if int(delays[0] * 1000) % 5 == 0 else signal.SIGINT
    # a first complete invocation, so that a stale summary would be there to be paired
    out = tmp_path / "out"
    assert cli.main(["reproduce", "hocbf", "--set", "arm.steps=25", "--out", str(out)]) == 0
    code, err = _interrupt_at(out, list(delays), steps=300, start=start, sig=sig)
    if code == -sig:
        # the signal came before the command's handler was installed, on the first line of
        # main(): during the interpreter's start-up (the default action, silent) or while the
        # cli module's first imports ran (Python's own KeyboardInterrupt; ~0.1 s alone, 0.14 s
        # seen on a loaded CI machine). No code of the command ran: nothing of the earlier
        # results may have been touched
        before_main = err == "" or (
            err.rstrip().endswith("KeyboardInterrupt") and ", in main" not in err
        )
        assert before_main, err
        summary = check_folder(out / "hocbf")
        assert summary is not None and summary["partial"] is False
        assert [r["steps"] for r in summary["runs"]] == [25, 25]
        return
    assert code in EXITS, (code, err)
    assert "Traceback" not in err, err
    lines = message_lines(err)
    assert len(lines) <= 1, lines
    if code == 130:
        assert lines and "interrupted" in lines[0], lines
    summary = check_folder(out / "hocbf")
    if code == 0:
        assert summary is not None and summary["partial"] is False
        assert [r["steps"] for r in summary["runs"]] == [300, 300]
    elif summary is not None and summary["partial"] is False:
        # interrupted before the new invocation touched the folder: the old, complete results
        assert [r["steps"] for r in summary["runs"]] == [25, 25]


def test_an_interrupt_turned_into_an_import_error_is_an_interrupt(tmp_path, capsys, monkeypatch):
    """NumPy's C extensions turn a KeyboardInterrupt during their import into ImportError
    ('PyCapsule_Import could not import module "datetime"', seen in CI): after an interrupt,
    any error out of the command is the interrupt, one line, exit 130."""
    import dtcbf.experiments as experiments

    def interrupted_import(name):
        _interrupts.note_interrupt()
        raise ImportError('PyCapsule_Import could not import module "datetime"')

    monkeypatch.setattr(experiments, "get", interrupted_import)
    assert cli.main(["reproduce", "hocbf", "--out", str(tmp_path)]) == 130
    err = capsys.readouterr().err
    assert message_lines(err) == ["dtcbf: interrupted"], err


def test_an_interrupt_swallowed_by_a_callback_is_delivered_again(tmp_path, capsys, monkeypatch):
    """A Ctrl-C that lands inside a weakref callback or a finalizer (garbage collection)
    cannot propagate: Python would print "Exception ignored in ..." and carry on. The command
    prints nothing of it and stops on the interrupt: one line, exit 130."""
    import weakref

    import dtcbf.experiments as experiments

    class Thing:
        pass

    def interrupted_in_a_finalizer(name):
        def callback():
            _interrupts.note_interrupt()
            raise KeyboardInterrupt

        thing = Thing()
        weakref.finalize(thing, callback)
        del thing  # the finalizer runs here; its KeyboardInterrupt is unraisable
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:  # the interrupt is delivered again within ms
            pass
        raise AssertionError("the swallowed interrupt was not delivered again")

    monkeypatch.setattr(experiments, "get", interrupted_in_a_finalizer)
    assert cli.main(["reproduce", "hocbf", "--out", str(tmp_path)]) == 130
    err = capsys.readouterr().err
    assert message_lines(err) == ["dtcbf: interrupted"], err


# -- an interrupt inside Numba's compiler ---------------------------------------------------
# llvmlite destroys a module in ``LLVMPY_LinkModules`` and detaches its ``ModuleRef`` on the
# next line: a KeyboardInterrupt raised in between makes the ``ModuleRef`` free the module a
# second time when it is collected (a double free or a segmentation fault at exit, seen once in
# CI). The script sends the signal from inside that C call's wrapper, so that its handler runs
# exactly there, in every run.
_IN_THE_LINKER = r"""
import os, signal, sys
import numba
from llvmlite.binding import ffi
from dtcbf import cli

original = ffi.lib.LLVMPY_LinkModules
sent = []

class SignalAfterTheCall:
    argtypes, restype = original.argtypes, original.restype

    def __call__(self, *args):
        out = original(*args)
        if not sent:
            sent.append(1)
            os.kill(os.getpid(), signal.SIG{sig})  # its handler runs before this returns
        return out

ffi.lib._fntab["LLVMPY_LinkModules"] = SignalAfterTheCall()

def compile_something(argv):
    numba.njit(lambda x: x + 1.0)(1.0)
    import gc, time
    gc.collect()  # a ModuleRef left attached would free its module again here
    time.sleep(5.0)  # the interrupt arrives here, ms after the compiler's lock is released
    print("not interrupted", file=sys.stderr)
    return 0

cli._main = compile_something
code = cli.main([])
import gc
gc.collect()
print("linker calls signalled:", len(sent), file=sys.stderr)
sys.exit(code)
"""


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
@pytest.mark.parametrize("sig", ["INT", "TERM"])
def test_an_interrupt_inside_numbas_compiler_waits_for_its_end(tmp_path, sig):
    """The interrupt is delivered once the compiler lock is released: one line, exit 130, and
    the process does not crash on the module llvmlite had already destroyed."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    proc = subprocess.run(
        [sys.executable, "-c", _IN_THE_LINKER.replace("{sig}", sig)],
        capture_output=True, text=True, timeout=300, env=env,
    )  # fmt: skip
    assert "linker calls signalled: 1" in proc.stderr, proc.stderr
    assert proc.returncode == 130, (proc.returncode, proc.stderr)
    assert message_lines(proc.stderr) == ["dtcbf: interrupted", "linker calls signalled: 1"]


def test_compiling_is_numbas_compiler_lock():
    import numba.core.compiler_lock as lock

    assert not _interrupts.compiling()
    with lock.global_compiler_lock:
        assert _interrupts.compiling()
    assert not _interrupts.compiling()


# -- an interrupt that C code turned into another exception -----------------------------------
def _interrupt_reported_as(kind):
    def call(*args, **kwargs):
        try:
            raise KeyboardInterrupt  # a signal handler's, inside Python code C code called
        except KeyboardInterrupt as ki:
            raise kind("<built-in function> returned a result with an exception set") from ki

    return call


def test_an_interrupt_inside_the_compiled_first_pass_is_not_a_failure(monkeypatch):
    """Numba's compiled code calls Python to unpickle its constants; an interrupt raised there
    comes out as another exception. The filter's fallback for a first pass that failed must not
    take it for one (it did: a Sec. V-D run finished with exit 0 after its Ctrl-C)."""
    from dtcbf.filter import fast_path

    spec = hocbf.run_specs(hocbf.Config())[0]
    f = spec.filter  # on the compiled engine, whichever the test runs on
    flt = dtcbf.SafetyFilter(f.system, f.blocks, u_min=f.u_min, u_max=f.u_max, engine="compiled")
    flt.prepare(spec.x0)
    assert flt.fast_path == "ready"
    monkeypatch.setattr(fast_path, "first_pass", _interrupt_reported_as(SystemError))
    with pytest.raises(KeyboardInterrupt):
        flt.solve(spec.x0, np.zeros(3))


def test_an_interrupt_inside_a_users_function_is_not_its_error():
    bar = dtcbf.Barrier(_interrupt_reported_as(RuntimeError), name="h")
    with pytest.raises(KeyboardInterrupt):
        bar(np.zeros(2))


def test_an_interrupt_counted_during_a_call_is_raised_again():
    before = _interrupts.interrupts()
    _interrupts.reraise_interrupt(ValueError("ordinary"), before)  # nothing: an ordinary error
    _interrupts.note_interrupt()
    try:
        with pytest.raises(KeyboardInterrupt):
            _interrupts.reraise_interrupt(ValueError("after a Ctrl-C"), before)
    finally:
        _interrupts._INTERRUPTS[0] = before
