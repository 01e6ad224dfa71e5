"""``dtcbf bench``: the schema of bench.json and the command's arguments (timings are not
asserted: they depend on the machine)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dtcbf import cli
from dtcbf.bench import CASES, format_bench, run_bench


def test_bench_writes_its_schema(tmp_path):
    doc = run_bench(
        tmp_path, cases=["example1", "unicycle"], states=3, reps=1, reproduce=False, batch=False,
        robots=False,
    )  # fmt: skip
    on_disk = json.loads((tmp_path / "bench.json").read_text())
    assert on_disk == json.loads(json.dumps(doc))
    assert set(doc) >= {
        "machine", "dtcbf_version", "engines", "compile_s", "cases", "targets_median_us"
    }  # fmt: skip
    for name in ("example1", "unicycle"):
        case = doc["cases"][name]
        assert doc["compile_s"][name] >= 0
        for engine in ("compiled", "host"):
            run = case[engine]
            assert run["engine"] == engine and run["steps"] == CASES[name]().steps
            assert 0 < run["median_us"] <= run["p99_us"] <= run["max_us"]
            assert run["infeasible_steps"] == 0, "the bench cases are feasible along their runs"
        assert case["host"]["ratio"] > 0
        for method in ("daqp_only", "slsqp"):
            assert np.isfinite(case[method]["median_us"]) and case[method]["ratio"] > 0
        # where SLSQP succeeds it agrees with the filter (it fails on a feasible set thinner
        # than its resolution: "Inequality constraints incompatible"; counted, not compared)
        assert case["slsqp"]["failed"] < 3, "SLSQP solved at least one sampled state"
        assert case["slsqp"]["max_du_rel"] < 1e-3, "SLSQP and the filter agree on u"
        cv = case["cvxpy"]
        assert "missing" in cv or (cv["median_us"] > 0 and cv["ratio"] > 0)
    table = format_bench(doc)
    assert "compiled" in table and "host" in table and "compilation" in table


@pytest.mark.parametrize(
    "args, fragment", [(["--cases", "nope"], "unknown case"), (["--states", "0"], "at least 1")]
)
def test_bench_bad_arguments_exit_2(tmp_path, capsys, args, fragment):
    assert cli.main(["bench", "--out", str(tmp_path), *args]) == 2
    err = capsys.readouterr().err
    assert fragment in err and len(err.strip().splitlines()) == 1


def test_the_batch_throughput_entry(engine):
    """Two processes, a few scenarios: the schema, and the batched runs' inputs those of the
    same scenarios run one at a time."""
    from dtcbf.sim.throughput import measure_batch

    b = measure_batch(scenarios_per_process=3, processes=2, steps=120, check=2)
    assert b["scenarios"] == 6 and b["processes"] == 2 and b["steps"] == 120
    assert b["steps_per_s"] > 0 and b["wall_s"] > 0
    if engine == "compiled":  # the host engine's scenarios run one at a time
        assert b["batched_scenarios"] == 6 and b["first_pass_us"] > 0
    else:
        assert b["batched_scenarios"] == 0 and b["first_pass_us"] is None
    assert 0 <= b["python_path_share"] <= 1
    assert b["checked"] == 2 and b["max_du_vs_single"] <= 1e-9
    table = format_bench({"cases": {}, "targets_median_us": {}, "batch": {"hocbf": b}})
    assert "batched hocbf" in table


def test_the_robots_entries(monkeypatch):
    """The Panda's and the UR5's steps along their closed loops (shortened here), exact and by
    stencils, and the share of the step in Pinocchio; or why they are missing."""
    pytest.importorskip("pinocchio")
    from dtcbf import bench_robots
    from dtcbf.experiments import panda, ur5

    for exp in (panda, ur5):
        real = exp.Config
        monkeypatch.setattr(exp, "Config", lambda real=real: real(steps=40))
    doc = bench_robots.measure_robots()
    assert set(doc) == {"panda", "ur5"}
    for r in doc.values():
        for mode in ("exact", "stencil"):
            m = r[mode]
            assert m["engine"] == "host" and m["steps"] == 40 and m["infeasible_steps"] == 0
            assert 0 < m["median_us"] <= m["p99_us"] <= m["max_us"]
        assert 0 < r["pinocchio_share"] < 1 and r["exact"]["over_stencil"] > 0
        assert r["target_median_us"] == 1000 and r["target_p99_us"] == 3000
    table = format_bench({"cases": {}, "targets_median_us": {}, "robots": doc})
    assert "panda (exact tangents, host engine)" in table and "ur5 (stencil tangents" in table
    assert "% of the step in Pinocchio" in table
    missing = format_bench({"cases": {}, "targets_median_us": {}, "robots": {"missing": "x"}})
    assert "robots: missing (x)" in missing
