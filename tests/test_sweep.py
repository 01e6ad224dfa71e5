"""Parameter sweeps: the rows are the runs' own summaries, a pool gives the same rows as one
process, an interrupted sweep resumes without redoing rows, and bad specs fail before any run."""

from __future__ import annotations

import builtins
import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from dtcbf import ConfigError
from dtcbf.experiments import example1
from dtcbf.experiments.common import apply_overrides, run_summary
from dtcbf.sim import sweeps
from dtcbf.sim.simulation import simulate

BOTH_ENGINES = False  # the sweep's workers choose their engine as a user's would
GRID = {"gamma1": [0.2, 0.3], "gamma2": [0.1, 0.25]}
FAST = {"steps": 30}


def _deterministic(rows):
    return [{k: v for k, v in r.items() if not k.startswith("solve_time")} for r in rows]


def test_rows_are_the_runs_summaries(tmp_path):
    res = sweeps.sweep("example1", grid=GRID, settings=FAST, out=tmp_path, workers=1, batch=False)
    assert res.computed == 4 and len(res.rows) == 8  # 4 points x (hocbf, unfiltered)
    assert [r["point"] for r in res.rows] == [0, 0, 1, 1, 2, 2, 3, 3]
    # the third point, run directly
    cfg = apply_overrides(example1.Config(), {"steps": 30, "gamma1": 0.3, "gamma2": 0.1})
    spec = example1.run_specs(cfg)[0]
    tr = simulate(spec.system, spec.filter, spec.x0, steps=spec.steps, nominal=spec.nominal)
    s = run_summary("hocbf", tr, u_min=spec.u_min, u_max=spec.u_max, adaptive=False)
    row = res.rows[4]
    assert (row["gamma1"], row["gamma2"], row["run"]) == (0.3, 0.1, "hocbf")
    assert row["infeasible_steps"] == s["infeasible_steps"]
    assert row["max_violation"] == s["max_violation"]
    assert row["min_barrier.M-y"] == s["min_barrier"]["M-y"]
    du = np.linalg.norm(tr.u - tr.u_nom, axis=1)
    assert row["max_intervention"] == pytest.approx(float(du.max()), rel=0, abs=0)
    table = pd.read_parquet(res.table)
    assert len(table) == 8 and list(table["gamma1"]) == [r["gamma1"] for r in res.rows]


def _close(a, b):
    """Rows equal, their floats to 1e-9 relative (a batched step's plant is the compiled
    prediction of the system's step: the same to rounding)."""
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], float) and isinstance(b[k], float):
            assert a[k] == pytest.approx(b[k], rel=1e-9, abs=1e-12), k
        else:
            assert a[k] == b[k], k


@pytest.mark.parametrize("experiment", ["example1", "hocbf"])
def test_batched_points_give_the_rows_of_points_run_alone(experiment):
    grid = GRID if experiment == "example1" else {"gammas.h1": [[0.9, 0.1], [0.5, 0.5], [0.3, 0.9]]}
    settings = FAST if experiment == "example1" else {"arm.steps": 400}
    alone = sweeps.sweep(experiment, grid=grid, settings=settings, workers=1, batch=False)
    together = sweeps.sweep(experiment, grid=grid, settings=settings, workers=1)
    for a, b in zip(_deterministic(alone.rows), _deterministic(together.rows)):
        _close(a, b)


def test_a_process_pool_gives_the_same_rows(tmp_path):
    one = sweeps.sweep("example1", grid=GRID, settings=FAST, runs=["hocbf"], workers=1)
    pool = sweeps.sweep(
        "example1", grid=GRID, settings=FAST, runs=["hocbf"], workers=2, out=tmp_path
    )
    assert _deterministic(pool.rows) == _deterministic(one.rows)


@pytest.mark.parametrize("batch", [False, True])
def test_an_interrupted_sweep_resumes_without_redoing_rows(tmp_path, monkeypatch, batch):
    real = sweeps._run_points
    calls: list[int] = []

    stop_at = 1 if batch else 2  # batched: two tasks of two points

    def interrupted(experiment, overrides, runs, batch):
        if len(calls) == stop_at:
            raise KeyboardInterrupt
        calls.append(len(overrides))
        return real(experiment, overrides, runs, batch)

    monkeypatch.setattr(sweeps, "_run_points", interrupted)
    with pytest.raises(KeyboardInterrupt):
        sweeps.sweep("example1", grid=GRID, settings=FAST, out=tmp_path, workers=1, batch=batch)
    kept = sum(calls)  # the points of the two tasks that finished
    assert kept == 2
    assert len(list((tmp_path / "rows").glob("*.json"))) == kept  # the finished rows are kept
    with pytest.raises(ConfigError, match="resume"):
        sweeps.sweep("example1", grid=GRID, settings=FAST, out=tmp_path, workers=1)
    monkeypatch.setattr(sweeps, "_run_points", real)
    res = sweeps.sweep("example1", grid=GRID, settings=FAST, out=tmp_path, workers=1, resume=True)
    assert res.computed == 4 - kept
    fresh = sweeps.sweep("example1", grid=GRID, settings=FAST, workers=1)
    assert _deterministic(res.rows) == _deterministic(fresh.rows)


def test_resume_refuses_the_rows_of_another_sweep(tmp_path):
    sweeps.sweep("example1", grid={"gamma1": [0.2]}, settings=FAST, out=tmp_path, workers=1)
    with pytest.raises(ConfigError, match="another sweep"):
        sweeps.sweep(
            "example1", grid={"gamma1": [0.3]}, settings=FAST, out=tmp_path, workers=1,
            resume=True,
        )  # fmt: skip


def test_a_sample_is_seeded_and_inside_its_ranges():
    a = sweeps.points(sample={"gamma1": [0.1, 0.5], "kp": [1.0, 8.0]}, n=6, seed=3)
    b = sweeps.points(sample={"gamma1": [0.1, 0.5], "kp": [1.0, 8.0]}, n=6, seed=3)
    assert a == b and len(a) == 6
    assert all(0.1 <= p["gamma1"] <= 0.5 and 1.0 <= p["kp"] <= 8.0 for p in a)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"grid": {"gama1": [0.2]}}, r"point 0 \(gama1=0.2\): gama1 is not a setting"),
        ({"grid": {}}, "grid is empty"),
        ({"grid": {"gamma1": []}}, "non-empty list"),
        ({"grid": {"gamma1": 0.2}}, "non-empty list"),
        ({"sample": {"gamma1": [0.1, 0.5]}}, "number of points"),
        ({"sample": {"gamma1": [0.5, 0.1]}, "n": 2}, "finite lo < hi"),
        ({"grid": {"gamma1": [0.3, 2.0]}}, r"point 1 \(gamma1=2.0\): gamma_1 .* outside \(0, 1\]"),
        ({"grid": {"gamma1": [0.3]}, "runs": ["filtered"]}, "not runs of example1 at any point"),
        ({}, "a grid .* or a sample"),
        ({"grid": {"gamma1": [0.3]}, "seed": -1}, "seed = -1"),
        ({"grid": {"gamma1": [0.3]}, "workers": 0}, "workers = 0"),
        ({"grid": {"gamma1": [0.3]}, "runs": "hocbf"}, "list of run names"),
    ],
)
def test_bad_specs_fail_before_any_run(tmp_path, kwargs, match):
    out = tmp_path / "never"
    with pytest.raises(ConfigError, match=match):
        sweeps.sweep("example1", **{"settings": FAST, "out": out, "workers": 1, **kwargs})
    assert not out.exists()


def test_unknown_experiment():
    with pytest.raises(ConfigError, match="choose one of example1, hocbf, adaptive"):
        sweeps.sweep("example2", grid=GRID)


def test_csv_without_pyarrow(tmp_path, monkeypatch):
    real_import = builtins.__import__

    def no_pyarrow(name, *args, **kwargs):
        if name.startswith("pyarrow"):
            raise ImportError("no pyarrow here")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_pyarrow)
    res = sweeps.sweep("example1", grid={"gamma1": [0.2, 0.3]}, settings=FAST, out=tmp_path,
                      workers=1)  # fmt: skip
    assert res.table == tmp_path / "sweep.csv"
    monkeypatch.undo()  # pandas reads the file with whatever it has
    table = pd.read_csv(res.table)
    assert list(table["gamma1"]) == [0.2, 0.2, 0.3, 0.3]
    assert list(table["run"]) == ["hocbf", "unfiltered"] * 2


def test_list_values_are_json_cells(tmp_path):
    res = sweeps.sweep(
        "adaptive", grid={"u1_mins": [[-400.0]]}, settings={"arm.steps": 20},
        runs=["adaptive-400"], workers=1,
    )  # fmt: skip
    assert res.rows[0]["u1_mins"] == "[-400.0]" and res.rows[0]["run"] == "adaptive-400"
    assert res.rows[0]["adaptive"] is True


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "dtcbf.cli", *args], capture_output=True, text=True, timeout=300
    )


def test_cli_sweep_and_resume(tmp_path):
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"experiment": "example1", "grid": {"gamma1": [0.2, 0.3]},
                                "settings": FAST, "runs": ["hocbf"]}))  # fmt: skip
    out = tmp_path / "out"
    r = _cli("sweep", str(spec), "--out", str(out), "--workers", "1")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"2 rows (2 points run, 0 resumed) -> {out / 'sweep.parquet'}"
    r = _cli("sweep", str(spec), "--out", str(out), "--workers", "1", "--resume")
    assert r.returncode == 0 and "(0 points run, 2 resumed)" in r.stdout


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ({"experiment": "example1", "grid": {"gamma1": [2.0]}}, "gamma_1 of M-y = 2.0"),
        ({"experiment": "example1", "grid": {"gamma1": [0.2]}, "steps": 3}, "unknown keys"),
        ({"grid": {"gamma1": [0.2]}}, "no experiment"),
    ],
)
def test_cli_bad_spec_is_one_line_exit_2(tmp_path, spec, match):
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    r = _cli("sweep", str(path), "--out", str(tmp_path / "out"))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dtcbf: error: ") and match in lines[0]


def test_the_progress_bar_counts_points(monkeypatch):
    from dtcbf.experiments import common

    calls = []
    monkeypatch.setattr(common, "progress_bar", lambda label, total, unit: calls.append(
        (label, total, unit)) or (lambda done, n: calls.append((done, n))))  # fmt: skip
    sweeps.sweep("example1", grid={"gamma1": [0.2, 0.3, 0.4]}, settings=FAST, workers=1)
    # the points' check (shown only when it takes over a second), then the runs
    assert calls[0] == ("checking the example1 sweep's points", 3, "point")
    assert calls[1:4] == [(1, 3), (2, 3), (3, 3)]
    assert calls[4] == ("sweep example1", 3, "point")
    assert calls[5:8] == [(1, 3), (2, 3), (3, 3)] and calls[-1] == (3, 3)
    calls.clear()
    sweeps.sweep("example1", grid={"gamma1": [0.2]}, settings=FAST, workers=1, progress=False)
    assert calls == []


def test_the_same_sweep_on_a_dask_cluster(tmp_path, capsys):
    """A LocalCluster through dask.distributed: the rows one process gives, and the CLI's
    --scheduler reaches it."""
    distributed = pytest.importorskip("distributed")
    local = sweeps.sweep("example1", grid=GRID, settings=FAST, runs=["hocbf"], workers=1)
    with (
        distributed.LocalCluster(
            n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        remote = sweeps.sweep(
            "example1", grid=GRID, settings=FAST, runs=["hocbf"], client=client,
            out=tmp_path / "dask",
        )  # fmt: skip
        assert _deterministic(remote.rows) == _deterministic(local.rows)
        spec = tmp_path / "spec.json"
        spec.write_text(json.dumps({"experiment": "example1", "grid": {"gamma1": [0.2]},
                                    "settings": FAST, "runs": ["hocbf"]}))  # fmt: skip
        from dtcbf import cli

        code = cli.main(["sweep", str(spec), "--out", str(tmp_path / "cli"),
                         "--scheduler", cluster.scheduler_address])  # fmt: skip
        assert code == 0, capsys.readouterr().err
    assert "1 rows (1 points run, 0 resumed)" in capsys.readouterr().out


def test_an_unreachable_scheduler_is_one_line_exit_2(tmp_path, capsys, monkeypatch):
    pytest.importorskip("distributed")
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"experiment": "example1", "grid": {"gamma1": [0.2]}}))
    from dtcbf import cli
    from dtcbf.cli import sweep as sweep_command

    monkeypatch.setattr(sweep_command, "SCHEDULER_TIMEOUT_S", 2)

    code = cli.main(["sweep", str(spec), "--out", str(tmp_path / "o"),
                     "--scheduler", "tcp://127.0.0.1:9"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "cannot connect" in err[0]
