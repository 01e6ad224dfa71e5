"""``dtcbf bench``: the schema of bench.json and the command's arguments (timings are not
asserted: they depend on the machine)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dtcbf import cli
from dtcbf.bench import CASES, run_bench


def test_bench_writes_its_schema(tmp_path):
    doc = run_bench(tmp_path, cases=["example1", "unicycle"], states=3, reps=1, reproduce=False)
    on_disk = json.loads((tmp_path / "bench.json").read_text())
    assert on_disk == json.loads(json.dumps(doc))
    assert set(doc) >= {"machine", "dtcbf_version", "engines", "cases", "targets_median_us"}
    for name in ("example1", "unicycle"):
        case = doc["cases"][name]
        host = case["host"]
        assert host["engine"] == "host" and host["steps"] == CASES[name]().steps
        assert 0 < host["median_us"] <= host["p99_us"] <= host["max_us"]
        assert host["infeasible_steps"] == 0, "the bench cases are feasible along their runs"
        for method in ("daqp_only", "slsqp"):
            assert np.isfinite(case[method]["median_us"]) and case[method]["ratio"] > 0
        assert case["slsqp"]["max_du_rel"] < 1e-3, "SLSQP and the filter agree on u"
        assert "missing" in case["cvxpy"] or "median_us" in case["cvxpy"]


@pytest.mark.parametrize(
    "args, fragment", [(["--cases", "nope"], "unknown case"), (["--states", "0"], "at least 1")]
)
def test_bench_bad_arguments_exit_2(tmp_path, capsys, args, fragment):
    assert cli.main(["bench", "--out", str(tmp_path), *args]) == 2
    err = capsys.readouterr().err
    assert fragment in err and len(err.strip().splitlines()) == 1
