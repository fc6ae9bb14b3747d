"""The bench runs and its output is well formed (its numbers are not asserted: no timed tests)."""

import json
import math

from conftest import run_cli


def test_bench_json_is_well_formed(tmp_path):
    proc = run_cli("bench", "--steps", 15, "--datagen-samples", 40, "--train-epochs", 2, "-o", tmp_path / "b", "--json",
                   check=True, timeout=900)
    r = json.loads(proc.stdout)
    assert set(r["closed_loops"]) == {"c_nh", "c_nh_fast", "c_nh_fast_mumps", "c_baseline", "c_baseline_fast",
                                      "c_baseline_mumps", "python_baseline"}
    for name, c in r["closed_loops"].items():
        s = c["solve_ms"]
        assert c["steps"] == 15 and 0 < s["median"] <= s["p95"] <= s["p99"] <= s["max"], name
        assert c["iterations"] > 0 and math.isfinite(c["cost"])
    # same controller and options: the closed loops agree whatever the timing
    assert abs(r["closed_loops"]["c_nh"]["cost"] - r["closed_loops"]["c_nh_fast"]["cost"]) < 1e-4 * r["closed_loops"]["c_nh"]["cost"]
    assert abs(r["closed_loops"]["c_baseline"]["cost"] - r["closed_loops"]["python_baseline"]["cost"]) < 1e-6
    # nhcodegen's KKT solver and MUMPS solve the same systems: same closed loops
    for a, b in (("c_nh_fast", "c_nh_fast_mumps"), ("c_baseline", "c_baseline_mumps")):
        assert abs(r["closed_loops"][a]["cost"] - r["closed_loops"][b]["cost"]) < 1e-8 * r["closed_loops"][b]["cost"], a
    assert all(v > 0 for v in r["ratios"].values())
    assert r["datagen"]["samples"] == 40 and r["datagen"]["projected"] and r["training"]["epochs"] == 2
    assert r["build_from_scratch_s"] > 0 and r["machine"]["cores"] >= 1
    text = run_cli("bench", "--steps", 0).stderr
    assert "--steps 0" in text
